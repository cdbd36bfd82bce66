"""Alpha-expansion (Boykov, Veksler & Zabih 2001) for a Potts energy on a general graph, over
PyMaxflow's max-flow (Boykov-Kolmogorov, GPL-3.0).

The energy of a labeling ``l`` of ``n`` sites with ``L`` labels::

    E(l) = sum_s D[s, l_s] + sum_k w_k [l_{p_k} != l_{q_k}]

(``D`` the (n, L) data costs, ``(p_k, q_k)`` the neighbour pairs, ``w_k >= 0`` their weights: a
Potts model with per-edge weights, which is a metric, so every expansion move is a submodular
binary problem solved exactly by one minimum cut).

An expansion move on label ``a`` lets every site not labelled ``a`` either keep its label
(x = 1, the sink side) or take ``a`` (x = 0, the source side). Its binary energy, built with
numpy arrays and no loop over sites or pairs:

* a site's data term: ``D[s, a]`` for x = 0, ``D[s, l_s]`` for x = 1 (the same for a site
  already labelled ``a``: it pays nothing to stay, and stays);
* a pair with one end already ``a``: ``w`` for the other end's x = 1 (a unary term);
* a pair of two free sites with the same label: ``w [x_p != x_q]`` (an edge both ways);
* a pair of two free sites with different labels (0, w, w, w for 00, 01, 10, 11):
  ``w x_p + w (1 - x_p) x_q`` (a unary term on p and an edge p -> q).
  (Together: every pair across a label change pays ``w`` on its non-``a`` end's x = 1.)

Every site is a node and every pair an edge (capacity 0 where an end is already ``a``), so
one move is a few numpy operations over the pairs and one max-flow.

This is what GCO v3 (``GCoptimization::expansion``, the library behind ``gco-wrapper``) does, step
for step: labels tried in the order 0..L-1; a move applied only when it lowers the energy
strictly; ``n_iter`` sweeps, stopping early at a sweep that does not change the energy, or for
``n_iter = -1`` GCO's adaptive cycles (labels whose expansion failed leave the queue). Among the
equally good moves the cut keeps the one where the most sites take ``a`` (every site that cannot
reach the sink in the residual graph is on the source side; Boykov-Kolmogorov's ``what_segment``
default), which is unique, so with integer costs the labels are GCO's own.
Capacities are float64: integer costs are exact up to 2**53.
"""

from __future__ import annotations

import numpy as np


def potts_energy(unary: np.ndarray, pairs: np.ndarray, weights: np.ndarray, labels: np.ndarray):
    """``E(labels)`` of the Potts energy above (int for integer costs, else float)."""
    unary = np.asarray(unary)
    labels = np.asarray(labels, dtype=np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    data = unary[np.arange(len(labels)), labels].sum()
    cut = labels[pairs[:, 0]] != labels[pairs[:, 1]]
    total = data + np.asarray(weights)[cut].sum()
    return total.item()


class AlphaExpansion:
    """Alpha-expansion over one fixed neighbour graph: ``pairs`` (K, 2) site indices and their
    ``weights`` (K,) >= 0; data costs and labels come with each call."""

    def __init__(self, n_sites: int, n_labels: int, pairs: np.ndarray, weights: np.ndarray) -> None:
        import maxflow  # PyMaxflow

        self._maxflow = maxflow
        self.n_sites = int(n_sites)
        self.n_labels = int(n_labels)
        self.pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.weights = np.asarray(weights)
        if len(self.weights) != len(self.pairs):
            raise ValueError(f"{len(self.pairs)} pairs but {len(self.weights)} weights")
        if len(self.weights) and self.weights.min() < 0:
            raise ValueError("pair weights must be >= 0 (a Potts metric)")
        self._w = self.weights.astype(np.float64)
        self._p = np.ascontiguousarray(self.pairs[:, 0])
        self._q = np.ascontiguousarray(self.pairs[:, 1])
        self._tol = 0.0  # set per expansion(): exact comparison for integer costs

    def energy(self, unary: np.ndarray, labels: np.ndarray):
        return potts_energy(unary, self.pairs, self.weights, labels)

    def expand(self, unary: np.ndarray, labels: np.ndarray, alpha: int, data: np.ndarray | None = None) -> bool:
        """One expansion move on ``alpha``, applied to ``labels`` in place where it lowers the
        energy strictly. Returns whether it did. ``unary``: the (n, L) data costs, float64;
        ``data``: optional ``unary[s, labels[s]]``, kept up to date in place."""
        n = self.n_sites
        p, q, w = self._p, self._q, self._w
        lp, lq = labels[p], labels[q]
        same = lp == lq
        ap = lp != alpha
        both = ap & (lq != alpha)
        # a pair across a label change pays w when its non-alpha end keeps its label (p when
        # p is not alpha, else q): a unary term; a pair of two free ends pays w when they
        # end apart (the edges: p -> q for x_p = 0, x_q = 1; q -> p only for the same label)
        forward = w * both
        if data is None:
            data = unary[np.arange(n), labels]
        cost_keep = data + np.bincount(np.where(ap, p, q), weights=w * ~same, minlength=n)
        cost_alpha = unary[:, alpha]
        g = self._maxflow.GraphFloat(n, len(w))
        nodes = g.add_nodes(n)
        g.add_edges(p, q, forward, forward * same)
        # source capacity: paid when the site ends on the sink side (x = 1, keeps its label);
        # sites already labelled alpha pay the same either way and stay on the source side
        g.add_grid_tedges(nodes, cost_keep, cost_alpha)
        lowest = g.maxflow()  # the t-links' shared parts included: the move's minimal energy
        current = float(cost_keep.sum())  # everything keeps its label
        if not lowest < current - self._tol * max(1.0, abs(current)):
            return False
        take = ~g.get_grid_segments(nodes)
        labels[take] = alpha
        data[take] = cost_alpha[take]
        return True

    def expansion(self, unary: np.ndarray, labels: np.ndarray | None = None, n_iter: int = 2) -> np.ndarray:
        """Labels (n,) int64 after alpha-expansion from ``labels`` (default all 0), GCO's
        ``expansion(n_iter)``: ``n_iter`` sweeps over the labels (stopping at one that leaves the
        energy unchanged), or until no expansion helps for ``n_iter = -1``."""
        unary = np.asarray(unary)
        if unary.shape != (self.n_sites, self.n_labels):
            raise ValueError(f"data costs of shape {unary.shape}, expected {(self.n_sites, self.n_labels)}")
        labels = (np.zeros(self.n_sites, dtype=np.int64) if labels is None
                  else np.array(labels, dtype=np.int64).reshape(self.n_sites))
        if len(self.pairs) == 0:  # no pairwise term: each site's cheapest label (GCO's special case)
            return np.argmin(unary, axis=1).astype(np.int64)
        integral = np.issubdtype(unary.dtype, np.integer) and np.issubdtype(self.weights.dtype, np.integer)
        self._tol = 0.0 if integral else 1e-12
        unary = np.ascontiguousarray(unary, dtype=np.float64)
        data = unary[np.arange(self.n_sites), labels]
        # A move is determined by the labels and the costs: one that failed fails again until a
        # move succeeds (GCO would run it again and find the same cut; skipping it is exact).
        version, failed_at = 0, {}

        def expand(alpha: int) -> bool:
            nonlocal version
            if failed_at.get(alpha) == version:
                return False
            if self.expand(unary, labels, alpha, data):
                version += 1
                return True
            failed_at[alpha] = version
            return False

        L = self.n_labels
        if n_iter == -1:
            # GCO's adaptive cycles: labels whose expansion failed leave the queue; a pass with
            # no success goes back to the previous, longer queue
            table = list(range(L))
            queue_sizes = [L]
            nxt = 0
            while queue_sizes:
                size, start = queue_sizes[-1], nxt
                while True:
                    if not expand(table[nxt]):
                        size -= 1
                        table[nxt], table[size] = table[size], table[nxt]
                    else:
                        nxt += 1
                    if not nxt < size:
                        break
                if nxt == start:
                    nxt = queue_sizes.pop()
                elif size < queue_sizes[-1] // 2:
                    nxt = 0
                    queue_sizes.append(size)
                else:
                    nxt = 0
            return labels
        for _ in range(int(n_iter)):
            # a sweep leaves the energy as it was exactly when none of its moves succeeds
            # (each success lowers it strictly)
            if not sum(expand(alpha) for alpha in range(L)):
                break
        return labels


def alpha_expansion(unary: np.ndarray, pairs: np.ndarray, weights: np.ndarray, labels: np.ndarray | None = None,
                    n_iter: int = 2) -> np.ndarray:
    """Labels minimizing (locally, within one expansion move) the Potts energy above.

    Examples
    --------
    >>> import numpy as np
    >>> unary = np.array([[0, 5], [5, 0], [1, 2]])  # site 2 slightly prefers label 0
    >>> alpha_expansion(unary, np.array([[1, 2]]), np.array([10])).tolist()  # its neighbour wins
    [0, 1, 1]
    """
    unary = np.asarray(unary)
    return AlphaExpansion(unary.shape[0], unary.shape[1], pairs, weights).expansion(unary, labels, n_iter)

"""``graphcut``: polycube face labeling by alpha-expansion, with Evocube's costs.

The classic baseline of PolyCut / Evocube / validity-first: one label per face, chosen by
multi-label graph cut over the face adjacency graph (``gco-wrapper``'s alpha-expansion).

Costs, as in Evocube's ``graphcutFlagging`` (``src/graphcut_labeling.cpp``):

* data cost of label ``l`` at face ``f``: ``int(fidelity * 100 * (1 - exp(-0.5 ((n_f . a_l - 1) / 0.2)^2)))``;
* pairwise cost across the edge between faces ``p`` and ``q`` with different labels:
  ``int(compactness * 100 * exp(-0.5 ((n_p . n_q - 1) / 0.25)^2))`` (a Potts model; cheap
  to cut across sharp dihedral edges). Evocube sets every neighbour pair twice (once from
  each face's triangle-triangle adjacency row) and GCO adds both, so the pair weight is
  doubled; ``count_pairs_twice`` reproduces that.
* ``expansion(2)``: two alpha-expansion sweeps.

Evocube does not weight the pairwise term by edge length; ``edge_length_weighting`` offers
it (weight times edge length / mean edge length, which keeps the cost scale-free).
"""

from __future__ import annotations

import functools

import numpy as np
from pydantic import Field

from relupipe.stage import Stage, StageConfig


def data_costs(normals: np.ndarray, sigma: float = 0.2) -> np.ndarray:
    """(M, 6) Evocube data cost ``1 - exp(-0.5 ((n . a_l - 1) / sigma)^2)`` in [0, 1)."""
    from relupipe.state import LABEL_AXES

    dots = np.asarray(normals, dtype=np.float64) @ LABEL_AXES.T
    return 1.0 - np.exp(-0.5 * ((dots - 1.0) / sigma) ** 2)


def neighbour_weight(cos, sigma: float = 0.25) -> np.ndarray:
    """Evocube/PolyCut neighbour weight ``exp(-0.5 ((n_p . n_q - 1) / sigma)^2)`` from the cosine
    ``n_p . n_q`` of two faces' normals: 1 on flat regions, about exp(-8) across a right angle."""
    return np.exp(-0.5 * ((np.asarray(cos, dtype=np.float64) - 1.0) / sigma) ** 2)


def pair_weights(normals: np.ndarray, pairs: np.ndarray, sigma: float = 0.25) -> np.ndarray:
    """``neighbour_weight`` of each face pair."""
    n = np.asarray(normals, dtype=np.float64)
    return neighbour_weight(np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]]), sigma)


class GraphCut:
    """One alpha-expansion problem over a mesh's faces with Evocube's costs, kept open.

    The GCO graph (neighbours, weights, smooth cost) is built once; ``solve`` sets the data
    costs (plus optional ``extra_costs``) and runs the expansion from the current labels, the
    ones the last ``solve`` left (or ``init_labels``). A re-cut with changing costs, as the
    repair's penalized graph cut runs about a hundred times, pays for the graph once.
    Use as a context manager, or call ``close``.
    """

    def __init__(self, mesh, *, fidelity: float = 3.0, compactness: float = 1.0, data_sigma: float = 0.2,
                 pair_sigma: float = 0.25, n_iter: int = 2, count_pairs_twice: bool = True,
                 edge_length_weighting: bool = False, scale: float = 100.0, locked: np.ndarray | None = None,
                 forbidden: np.ndarray | None = None, init_labels: np.ndarray | None = None) -> None:
        normals = mesh.face_normals
        self.M = M = mesh.n_faces
        self.scale = scale
        self.n_iter = int(n_iter)
        unary = fidelity * scale * data_costs(normals, data_sigma)
        self.locked = self.forbidden = None
        if locked is not None:
            locked = np.asarray(locked).reshape(-1)
            self.locked = np.flatnonzero(locked >= 0), locked[locked >= 0]
        if forbidden is not None:
            forbidden = np.asarray(forbidden).reshape(-1)
            self.forbidden = np.flatnonzero(forbidden >= 0), forbidden[forbidden >= 0]
        self.unary = unary
        pairs = np.sort(mesh.face_adjacency, axis=1)
        keep = pairs[:, 0] != pairs[:, 1]
        pairs = pairs[keep]
        w = pair_weights(normals, pairs, pair_sigma) * compactness * scale
        if edge_length_weighting:
            length = mesh.edge_lengths[mesh.edge_faces[:, 1] >= 0][keep]
            w = w * length / max(mesh.mean_edge_length, 1e-300)
        w = w.astype(np.int64)
        if count_pairs_twice:
            w = 2 * w
        self.gc = None
        self.labels = None
        if M == 0 or len(pairs) == 0:
            return
        import gco

        # The low-level GCO object with integer energies: exactly Evocube's integer costs.
        # (gco.cut_general_graph divides integer energies by their maximum and truncates them
        # to zero, so it cannot be used with integer costs.)
        self.gc = gco.GCO()
        self.gc.create_general_graph(M, 6, energy_is_float=False)
        self.gc.set_all_neighbors(pairs[:, 0].astype(np.intc), pairs[:, 1].astype(np.intc),
                                  np.ascontiguousarray(w, dtype=np.intc))
        self.gc.set_smooth_cost((1 - np.eye(6)).astype(np.intc))
        if init_labels is not None:
            # the wrapper checks bounds per call in Python; its C function is half the cost
            c_init = getattr(getattr(getattr(gco, "pygco", None), "_cgco", None), "gcoInitLabelAtSite", None)
            set_label = functools.partial(c_init, self.gc.handle) if c_init is not None else self.gc.init_label_at_site
            for i, lab in enumerate(np.clip(np.asarray(init_labels, dtype=np.int64), 0, 5).tolist()):
                set_label(i, lab)

    def _data_cost(self, extra_costs) -> np.ndarray:
        unary = self.unary
        if extra_costs is not None:
            unary = unary + self.scale * np.asarray(extra_costs, dtype=np.float64).reshape(self.M, 6)
        unary = unary.astype(np.int64)
        big = 100_000
        if self.locked is not None:
            rows, lab = self.locked
            unary[rows] = big
            unary[rows, lab] = 0
        if self.forbidden is not None:
            rows, lab = self.forbidden
            unary[rows, lab] = big
        return unary

    def solve(self, extra_costs: np.ndarray | None = None) -> np.ndarray:
        """(M,) int64 labels minimizing the energy with ``extra_costs`` (M, 6) added to the
        data costs (in their units: ``fidelity`` is their range)."""
        unary = self._data_cost(extra_costs)
        if self.gc is None:
            return np.argmin(unary, axis=1).astype(np.int64) if self.M else np.zeros(0, dtype=np.int64)
        self.gc.set_data_cost(np.ascontiguousarray(unary, dtype=np.intc))
        self.gc.expansion(self.n_iter)
        self.labels = np.asarray(self.gc.get_labels(), dtype=np.int64)
        return self.labels

    def close(self) -> None:
        if self.gc is not None:
            self.gc.destroy_graph()
            self.gc = None

    def __enter__(self) -> "GraphCut":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def graphcut_labels(mesh, *, extra_costs: np.ndarray | None = None, **options) -> np.ndarray:
    """Per-face polycube labels (M,) int64 of ``mesh`` by alpha-expansion (one ``GraphCut``
    solve; ``options`` are its: ``fidelity``, ``compactness``, ``data_sigma``, ``pair_sigma``,
    ``n_iter``, ``count_pairs_twice``, ``edge_length_weighting``, ``scale``).

    ``locked`` / ``forbidden``: optional (M,) label per face (-1 for none) that must / must
    not be used, enforced through the data costs as Evocube does (cost 1e5). ``extra_costs``:
    optional (M, 6) costs added to the data costs (in their units: ``fidelity`` is their range).
    ``init_labels``: the labeling the expansion starts from.

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from relupipe.mesh import Mesh
    >>> m = Mesh.from_trimesh(trimesh.creation.box())
    >>> labels = graphcut_labels(m)
    >>> sorted(np.bincount(labels).tolist())
    [2, 2, 2, 2, 2, 2]
    """
    with GraphCut(mesh, **options) as problem:
        return problem.solve(extra_costs)


class GraphcutConfig(StageConfig):
    fidelity: float = Field(3.0, ge=0, description="weight of the normal-fidelity data cost (Evocube: 3)")
    compactness: float = Field(1.0, ge=0, description="weight of the pairwise (compactness) cost (Evocube: 1)")
    data_sigma: float = Field(0.2, gt=0, description="width of the Gaussian data cost in n.axis - 1")
    pair_sigma: float = Field(0.25, gt=0, description="width of the Gaussian neighbour weight in n_p.n_q - 1")
    n_iter: int = Field(2, ge=-1, le=10_000, description="alpha-expansion sweeps (Evocube: 2; -1 until convergence)")
    count_pairs_twice: bool = Field(
        True, description="double pair weights as Evocube does (it sets each neighbour pair from both faces)")
    edge_length_weighting: bool = Field(
        False, description="multiply pair weights by edge length / mean edge length (Evocube: no)")
    scale: float = Field(100.0, gt=0, description="cost scale before integer truncation (Evocube: 100)")


class Graphcut(Stage):
    """Per-face polycube labeling by alpha-expansion graph cut with Evocube's costs."""

    Config = GraphcutConfig
    reads = ("mesh",)
    writes = ("labels",)

    def run(self, state) -> None:
        import time

        mesh = state.require("mesh")
        c = self.config
        t0 = time.perf_counter()
        labels = graphcut_labels(
            mesh, fidelity=c.fidelity, compactness=c.compactness, data_sigma=c.data_sigma,
            pair_sigma=c.pair_sigma, n_iter=c.n_iter, count_pairs_twice=c.count_pairs_twice,
            edge_length_weighting=c.edge_length_weighting, scale=c.scale)
        state.labels = labels
        state.extras["labels"] = labels  # for the labels initializer of the field
        state.metrics.setdefault("graphcut", {}).update(
            {"seconds": time.perf_counter() - t0, "faces": int(mesh.n_faces),
             "label_counts": np.bincount(labels, minlength=6).tolist()})

"""Deform a labelled (cut) mesh into a polycube.

Every chart (connected region of one label) becomes exactly flat and perpendicular to its
label's axis; the rest of the geometry follows by a sparse least-squares solve that keeps the
triangles' shapes, one axis at a time.

The solve, per axis ``d`` (x, y, z):

* unknowns: one coordinate per chart of axis ``d`` (all its vertices share it, so the chart is
  planar *exactly*, by substitution, not by a penalty) and one per vertex in no such chart.
  A vertex on the boundary between a +X and a +Y chart thus has both its x and y fixed to
  the charts' heights, a corner all three; the heights themselves are unknowns, solved
  jointly with everything else;
* energy: the ARAP / gradient-matching energy ``sum_t sum_(i,j) w_ij (x_i - x_j - (R_t e_ij)_d)^2``
  over the three edges of every triangle ``t`` (cotangent weights of ``t``, clipped to stay
  positive, or uniform), with ``e_ij`` the input edge vector and ``R_t`` a per-triangle rotation;
* iteration 0 takes ``R_t`` as the smallest rotation that turns the triangle's normal onto its
  label's axis (so the targets are already flat); each later iteration is an ARAP local step
  (the best rotation fitting the current triangle, constrained to map the input normal onto
  the label axis) followed by the global solve again. The matrices do not change, so each
  axis is factorized once. Iterations go on past ``iterations`` while triangles are flipped,
  up to ``max_iterations``; triangles still flipped get a larger weight at each of these
  iterations (``flip_reweight``), and the iterate with the fewest bad triangles is kept.

Only the labeling can make some triangles degenerate: a face whose three vertices all lie on
one chart of another axis (a one-face "tooth" of a per-face labeling) has two coordinates
fixed for all three vertices and collapses onto a segment. Such faces are counted as
degenerate; a conforming cut along smooth boundaries has none.

Distortion and the flip / degenerate checks: ``relupipe.polycube.quality``.
"""

from __future__ import annotations

import numpy as np

from relupipe.parallel import batched_svd
from relupipe.polycube.charts import face_charts
from relupipe.polycube.quality import orientation_check


# ----------------------------------------------------------------------------------------------
# the deformation
# ----------------------------------------------------------------------------------------------
def _rotations_onto(n: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(M, 3, 3) smallest rotations taking unit vectors ``n`` onto unit vectors ``a``."""
    v = np.cross(n, a)
    c = np.einsum("ij,ij->i", n, a)
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -v[:, 2], v[:, 1]
    K[:, 1, 0], K[:, 1, 2] = v[:, 2], -v[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -v[:, 1], v[:, 0]
    opposite = c < -1.0 + 1e-9
    denom = np.where(opposite, 1.0, 1.0 + c)
    R = np.eye(3)[None] + K + (K @ K) / denom[:, None, None]
    if np.any(opposite):
        # half turn about an axis perpendicular to n
        no = n[opposite]
        helper = np.where(np.abs(no[:, [0]]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        u = np.cross(no, helper)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        R[opposite] = 2.0 * u[:, :, None] * u[:, None, :] - np.eye(3)[None]
    return R


def _fit_rotations(E0: np.ndarray, E: np.ndarray, w: np.ndarray, n0: np.ndarray, a: np.ndarray) -> np.ndarray:
    """ARAP local step: per face, the rotation R minimizing sum_k w_k |E_k - R E0_k|^2 and
    taking the input normal ``n0`` onto the label axis ``a`` (weighted like the edges)."""
    S = np.einsum("mk,mki,mkj->mij", w, E0, E)  # sum w e0 e^T
    scale = np.einsum("mk,mki,mki->m", w, E0, E0)
    S += scale[:, None, None] * n0[:, :, None] * a[:, None, :]
    U, _, Vt = batched_svd(S)  # (np.linalg.svd by blocks of faces on the cores: the same factors)
    R = np.einsum("mji,mkj->mik", Vt, U)  # V U^T
    # the sign of det R (+-1 to round-off: R is orthogonal) from the triple product, without LU
    det = np.einsum("mi,mi->m", R[:, 0], np.cross(R[:, 1], R[:, 2]))
    if np.any(det < 0):
        fix = det < 0
        Vt_fix = Vt[fix].copy()
        Vt_fix[:, 2, :] *= -1
        R[fix] = np.einsum("mji,mkj->mik", Vt_fix, U[fix])
    return R


def _edge_weights(V: np.ndarray, F: np.ndarray, kind: str) -> np.ndarray:
    """(M, 3) weight of edge k (corners k, k+1) of every face: half the cotangent of the angle
    at corner k+2, clipped to [1e-3, 1e3] times the mean, or 1 (uniform)."""
    if kind == "uniform":
        return np.ones((len(F), 3))
    P = V[F]
    w = np.zeros((len(F), 3))
    for k in range(3):
        o = P[:, (k + 2) % 3]
        u, v = P[:, k] - o, P[:, (k + 1) % 3] - o
        cr = np.linalg.norm(np.cross(u, v), axis=1)
        dt = np.einsum("ij,ij->i", u, v)
        w[:, k] = 0.5 * dt / np.maximum(cr, 1e-300)
    mean = np.mean(np.abs(w)) or 1.0
    return np.clip(w, 1e-3 * mean, 1e3 * mean)


def _axis_system(n_vertices: int, F: np.ndarray, labels: np.ndarray, charts: np.ndarray, d: int):
    """Variable map of axis ``d``: vertex -> unknown; chart groups of axis ``d`` share one.

    Charts of axis ``d`` that share a vertex (only in invalid labelings: opposite labels side
    by side) are merged into one group, so a vertex has exactly one unknown per axis.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    on = labels // 2 == d
    fv = F[on].ravel()
    fc = np.repeat(charts[on], 3)
    var = np.full(n_vertices, -1, dtype=np.int64)
    n_groups = 0
    if len(fv):
        uc, cidx = np.unique(fc, return_inverse=True)
        # charts joined through shared vertices: graph on (vertex nodes + chart nodes)
        g = coo_matrix((np.ones(len(fv)), (fv, n_vertices + cidx)),
                       shape=(n_vertices + len(uc),) * 2)
        _, comp = connected_components(g, directed=False)
        chart_comp = comp[n_vertices:]
        groups, chart_group = np.unique(chart_comp, return_inverse=True)
        n_groups = len(groups)
        var[fv] = chart_group[cidx]
    free = var < 0
    var[free] = n_groups + np.arange(int(free.sum()))
    return var, n_groups


class _AxisSolver:
    """Factorized least squares of one axis: minimize sum w (x_i - x_j - t_ij)^2, x = z[var]."""

    def __init__(self, var, n_vars, I, J, w, x0, reg, previous: "_AxisSolver | None" = None):
        from scipy.sparse import coo_matrix, csc_matrix, identity

        self.var = var
        n = n_vars
        if previous is not None:  # same unknowns and edges, new weights: the same matrix pattern
            for name in ("keep", "vi", "vj", "G", "z0", "_pattern", "_sum_at", "_sum_edge", "_sum_sign", "_diag_at"):
                setattr(self, name, getattr(previous, name))
            self.w = wk = w[self.keep]
            # A = G^T W G entry by entry, each a sum of +-w over the edges of its two unknowns in
            # ascending edge order, as scipy's sparse product adds them (each term is +-w exactly,
            # the rows of G being one +1 and one -1): the same doubles without the product
            # (0.35x its time per reweighting, 3 axes per flipped iteration)
            A = np.bincount(self._sum_at, weights=wk[self._sum_edge] * self._sum_sign, minlength=len(self._pattern[0]))
            diag = A[self._diag_at]
        else:
            vi, vj = var[I], var[J]
            self.keep = vi != vj  # edges inside one chart of this axis carry no unknown
            self.vi, self.vj = vi[self.keep], vj[self.keep]
            m = len(self.vi)
            self.G = coo_matrix((np.concatenate([np.ones(m), -np.ones(m)]),
                                 (np.tile(np.arange(m), 2), np.concatenate([self.vi, self.vj]))),
                                shape=(m, n_vars)).tocsr()
            self.w = wk = w[self.keep]
            A = (self.G.T.multiply(wk[None, :]) @ self.G).tocsc()
            diag = A.diagonal()
        # the energy sees only differences, so each connected component of unknowns is anchored
        # by lam * I alone; relative to the mean diagonal, lam is 0 when no edge joins two
        # unknowns (an open patch lying in one chart of this axis: one unknown, no energy), and
        # the matrix is exactly singular: such a component is anchored at unit scale instead
        scale = float(diag.mean()) if n and diag.size else 1.0
        self.lam = reg * (scale if scale > 0 else 1.0)
        if previous is None:
            # initial value of each unknown: mean coordinate of its vertices
            cnt = np.bincount(var, minlength=n).astype(float)
            self.z0 = np.bincount(var, weights=x0, minlength=n) / np.maximum(cnt, 1)
        # symmetric positive definite: an LDL^T factorization with an approximate minimum
        # degree ordering (qdldl). SuperLU's symmetric mode took 13 s on a 28k-unknown
        # icosphere axis (qdldl: 1 s) and grows faster than the unknowns; the flip
        # reweighting refactorizes the same pattern numerically only (update)
        if previous is not None:
            data = A.copy()
            data[self._diag_at] = data[self._diag_at] + self.lam  # A_ii + lam, as the sparse sum
            K = csc_matrix((data, *self._pattern), shape=(n, n))
        else:
            K = (A + self.lam * identity(n, format="csc")).tocsc()
            self._index_sums(K, n)
        if previous is not None and previous.nnz == K.nnz:  # positive weights: same pattern
            previous.factor.update(K)
            self.factor = previous.factor
        else:
            import qdldl

            self.factor = qdldl.Solver(K)
        self.nnz = K.nnz

    def _index_sums(self, K, n: int) -> None:
        """Where each edge's four terms of A (+w at (i, i) and (j, j), -w at (i, j) and (j, i))
        fall in the data of ``K`` (CSC, as stored), ordered by entry, then by edge."""
        self._pattern = (K.indices.copy(), K.indptr.copy())
        cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(K.indptr))
        keys = cols * n + K.indices  # column, then row
        by_key = np.argsort(keys, kind="stable")
        sorted_keys = keys[by_key]

        def position(k):
            return by_key[np.searchsorted(sorted_keys, k)]

        m = len(self.vi)
        a, b = self.vi.astype(np.int64), self.vj.astype(np.int64)
        rows = np.stack([a, b, a, b], axis=1).ravel()  # per edge, in edge order
        cols_ = np.stack([a, b, b, a], axis=1).ravel()
        at = position(cols_ * n + rows)
        order = np.argsort(at, kind="stable")  # by entry; each entry's terms in edge order
        self._sum_at = at[order]
        self._sum_edge = np.repeat(np.arange(m), 4)[order]
        self._sum_sign = np.tile([1.0, 1.0, -1.0, -1.0], m)[order]
        self._diag_at = position(np.arange(n, dtype=np.int64) * (n + 1))  # all in K (lam)

    def solve(self, t: np.ndarray) -> np.ndarray:
        rhs = self.G.T @ (self.w * t[self.keep]) + self.lam * self.z0
        z = self.factor.solve(rhs)
        return z[self.var]


def polycube_deform(
    mesh,
    labels: np.ndarray,
    charts: np.ndarray | None = None,
    *,
    iterations: int = 5,
    max_iterations: int = 30,
    weights: str = "cotan",
    init: str = "rotate",
    regularization: float = 1e-9,
    flip_reweight: float = 4.0,
    patience: int = 8,
) -> tuple[np.ndarray, dict]:
    """Polycube vertex positions (N, 3) of ``mesh`` for per-face ``labels`` and ``charts``.

    ``flip_reweight``: after each iteration that leaves triangles flipped, their energy weight
    is multiplied by this factor (up to 100 in all; the axes are refactorized), so they follow
    their rotated, correctly oriented targets more closely (1 disables). The iterate with the
    fewest flipped + degenerate triangles is returned; iterating stops after ``patience``
    iterations past ``iterations`` without fewer.

    Returns the positions and an info dict (``iterations`` run, flip/degenerate counts).
    """
    from relupipe.state import LABEL_AXES

    V0 = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    if charts is None:
        charts, _ = face_charts(mesh, labels)
    charts = np.asarray(charts, dtype=np.int64)
    M = len(F)
    diag = float(np.linalg.norm(V0.max(0) - V0.min(0))) or 1.0

    # half-edges of every face: edge k joins corners k and k+1
    I = F[:, [0, 1, 2]].ravel()
    J = F[:, [1, 2, 0]].ravel()
    F_next = J.reshape(-1, 3)
    E0 = V0[F_next] - V0[F]  # (M, 3, 3): edge k vector
    W = _edge_weights(V0, F, weights)
    w = W.ravel()
    n0 = mesh.face_normals
    axes = LABEL_AXES[labels]

    variables = [_axis_system(len(V0), F, labels, charts, d)[0] for d in range(3)]

    def make_solvers(w, previous=(None, None, None)):
        return [_AxisSolver(var, int(var.max()) + 1, I, J, w, V0[:, d], regularization, prev)
                for d, (var, prev) in enumerate(zip(variables, previous))]

    solvers = make_solvers(w)
    boost = np.ones(M)

    if init == "rotate":
        R = _rotations_onto(n0, axes)
    else:
        R = np.broadcast_to(np.eye(3), (M, 3, 3)).copy()

    def global_step(R):
        T = np.einsum("mij,mkj->mki", R, E0)  # rotated edge targets (M, 3, 3)
        T = T.reshape(-1, 3)
        # target for x_J - x_I ... our rows are x_I - x_J, so negate
        return np.stack([solvers[d].solve(-T[:, d]) for d in range(3)], axis=1)

    V = global_step(R)
    it = 0
    history = []
    best = None
    best_it = 0
    while True:
        chk = orientation_check(V, F, labels, diag)
        bad = int(chk["flipped"].sum() + chk["degenerate"].sum())
        history.append(bad)
        if best is None or bad < best[0]:
            best_it = it
        if best is None or bad <= best[0]:
            best = (bad, V, chk)
        # past ``iterations``: stop at no bad triangle, or after ``patience`` iterations without
        # fewer (faces with every corner on one polycube edge stay degenerate however long it runs)
        if it >= max_iterations or (it >= iterations and (bad == 0 or it - best_it >= patience)):
            break
        flipped = chk["flipped"]
        if flip_reweight > 1 and flipped.any():
            boost[flipped] = np.minimum(boost[flipped] * flip_reweight, 1e2)
            solvers = make_solvers((W * boost[:, None]).ravel(), solvers)
        E = V[F_next] - V[F]
        R = _fit_rotations(E0, E, W, n0, axes)
        V = global_step(R)
        it += 1
    _, V, chk = best
    return V, {"iterations": it, "bad_history": history,
               "flipped": int(chk["flipped"].sum()), "degenerate": int(chk["degenerate"].sum())}

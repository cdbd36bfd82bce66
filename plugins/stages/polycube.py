"""``polycube``: deform the cut mesh into a polycube, and measure the map's distortion.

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

Distortion, as Evocube's ``src/distortion.cpp`` and ``app/measurement.cpp`` measure it: the
polycube is scaled to the input's total area; per triangle, the 2x2 Jacobian between the two
triangles in their own local frames (first edge along the first axis, second axis = normal x
first edge) has singular values ``s1 >= s2``; area-weighted means over the input triangles of

* area distortion ``(s1 s2 + 1 / (s1 s2)) / 2`` (Tarini et al., PolyCube-Maps),
* angle distortion ``(s1 / s2 + s2 / s1) / 2`` (same),
* isometric distortion ``max(s1, 1 / s2)`` (Yang et al.),
* stretch ``(A_input / A_polycube) / mean((s1^2 + s2^2) / 2)^2`` (Praun & Hoppe; after the
  area scaling the first factor is 1);

all four are 1 for an isometry. Because both local frames use the triangle's own normal,
these never see an inversion: a triangle is counted as *flipped* when its polycube normal
points against its label's axis and as *degenerate* when its polycube area is ~0.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import Field

from relupipe.charts import face_charts
from relupipe.stage import Stage, StageConfig

#: Faces whose polycube area is below this fraction of (bbox diagonal)^2 are degenerate.
DEGENERATE_AREA = 1e-14


# ----------------------------------------------------------------------------------------------
# distortion
# ----------------------------------------------------------------------------------------------
def _local_frames(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(M, 2, 2) Evocube ``localTransfo``: columns are edges 0->1 and 0->2 in the face's own
    frame (axis 1 along edge 0->1, axis 2 = normal x axis 1)."""
    e1 = V[F[:, 1]] - V[F[:, 0]]
    e2 = V[F[:, 2]] - V[F[:, 0]]
    n = np.cross(e1, e2)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    l1 = np.linalg.norm(e1, axis=1)
    a1 = e1 / np.maximum(l1, 1e-300)[:, None]
    a2 = np.cross(n, a1)
    A = np.zeros((len(F), 2, 2))
    A[:, 0, 0] = l1
    A[:, 0, 1] = np.einsum("ij,ij->i", e2, a1)
    A[:, 1, 1] = np.einsum("ij,ij->i", e2, a2)
    return A


def singular_values_2x2(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form singular values ``s1 >= s2 >= 0`` of a stack of 2x2 matrices."""
    a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
    fro2 = a * a + b * b + c * c + d * d
    det = np.abs(a * d - b * c)
    root = np.sqrt(np.maximum(fro2 * fro2 - 4.0 * det * det, 0.0))
    s1 = np.sqrt(np.maximum(0.5 * (fro2 + root), 0.0))
    s2 = np.divide(det, s1, out=np.zeros_like(s1), where=s1 > 0)
    return s1, s2


def jacobian_singular_values(V1, V2, F) -> tuple[np.ndarray, np.ndarray]:
    """Per-face singular values of the map from triangle ``V1[F]`` to triangle ``V2[F]``."""
    A1 = _local_frames(np.asarray(V1, float), F)
    A2 = _local_frames(np.asarray(V2, float), F)
    det1 = A1[:, 0, 0] * A1[:, 1, 1]
    inv1 = np.zeros_like(A1)
    ok = np.abs(det1) > 0
    inv1[ok, 0, 0] = A1[ok, 1, 1] / det1[ok]
    inv1[ok, 0, 1] = -A1[ok, 0, 1] / det1[ok]
    inv1[ok, 1, 1] = A1[ok, 0, 0] / det1[ok]
    return singular_values_2x2(A2 @ inv1)


def map_distortion(V1, V2, F, *, cap: float = 1e8) -> dict[str, float]:
    """Evocube's area, angle, isometric distortion and stretch of the map ``V1 -> V2``.

    ``V2`` is first scaled to the total area of ``V1``. Input faces of zero area carry no
    weight; per-face values are capped at ``cap`` (as Evocube's ``integrateDistortion``) so a
    collapsed triangle gives a large, finite number.

    >>> import numpy as np
    >>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0]]); F = np.array([[0, 1, 2]])
    >>> d = map_distortion(V, V * [2.0, 1.0, 1.0], F)   # stretch x by 2, rescaled to area 1/2
    >>> round(d["angle"], 6), round(d["area"], 6)        # s1/s2 = 2 -> (2 + 1/2) / 2
    (1.25, 1.0)
    """
    V1 = np.asarray(V1, dtype=np.float64)
    V2 = np.asarray(V2, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)

    def areas(V):
        return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)

    A1 = areas(V1)
    A_m, A_d = A1.sum(), areas(V2).sum()
    if A_d <= 0 or A_m <= 0:
        nan = float("nan")
        return {"area": nan, "angle": nan, "isometric": nan, "stretch": nan}
    V2 = V2 * np.sqrt(A_m / A_d)
    s1, s2 = jacobian_singular_values(V1, V2, F)
    w = A1 / A1.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        p = s1 * s2
        area = np.minimum(np.where(p > 0, 0.5 * (p + 1.0 / p), np.inf), cap)
        angle = np.minimum(np.where(s2 > 0, 0.5 * (s1 / s2 + s2 / s1), np.inf), cap)
        iso = np.minimum(np.where(s2 > 0, np.maximum(s1, 1.0 / s2), np.inf), cap)
    mean_sq = float(np.sum(w * (s1 * s1 + s2 * s2) / 2.0))
    A_d2 = areas(V2).sum()
    return {
        "area": float(np.sum(w * area)),
        "angle": float(np.sum(w * angle)),
        "isometric": float(np.sum(w * iso)),
        "stretch": float((A_m / A_d2) / mean_sq**2) if mean_sq > 0 else float("nan"),
    }


# ----------------------------------------------------------------------------------------------
# charts and orientation checks
# ----------------------------------------------------------------------------------------------
def orientation_check(V: np.ndarray, F: np.ndarray, labels: np.ndarray, scale: float) -> dict:
    """Flipped (normal against the label axis) and degenerate (zero-area) faces of ``V``."""
    from relupipe.state import LABEL_AXES

    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    signed = np.einsum("ij,ij->i", cross, LABEL_AXES[labels])  # 2 * signed area along the axis
    tol = 2.0 * DEGENERATE_AREA * scale * scale
    degenerate = np.abs(signed) <= tol
    flipped = (signed < 0) & ~degenerate
    return {"flipped": flipped, "degenerate": degenerate}


def chart_flatness(V: np.ndarray, F: np.ndarray, labels: np.ndarray, charts: np.ndarray) -> float:
    """Max over charts of the spread of the chart's vertices along its axis (absolute)."""
    axis = labels // 2
    coord = V[F, axis[:, None]]  # (M, 3) coordinate of each corner along its face's axis
    cid = np.repeat(charts, 3)
    c = coord.ravel()
    n = int(charts.max()) + 1 if len(charts) else 0
    hi = np.full(n, -np.inf)
    lo = np.full(n, np.inf)
    np.maximum.at(hi, cid, c)
    np.minimum.at(lo, cid, c)
    return float(np.max(hi - lo)) if n else 0.0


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
    U, _, Vt = np.linalg.svd(S)
    R = np.einsum("mji,mkj->mik", Vt, U)  # V U^T
    det = np.linalg.det(R)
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

    def __init__(self, var, n_vars, I, J, w, x0, reg):
        from scipy.sparse import coo_matrix, identity
        from scipy.sparse.linalg import splu

        self.var = var
        vi, vj = var[I], var[J]
        keep = vi != vj  # edges inside one chart of this axis carry no unknown
        self.keep = keep
        vi, vj, wk = vi[keep], vj[keep], w[keep]
        self.vi, self.vj, self.w = vi, vj, wk
        n = n_vars
        G = coo_matrix((np.concatenate([np.ones(len(vi)), -np.ones(len(vi))]),
                        (np.tile(np.arange(len(vi)), 2), np.concatenate([vi, vj]))),
                       shape=(len(vi), n)).tocsr()
        self.G = G
        A = (G.T.multiply(wk[None, :]) @ G).tocsc()
        diag = A.diagonal()
        self.lam = reg * (float(diag.mean()) if n and diag.size else 1.0)
        # initial value of each unknown: mean coordinate of its vertices
        cnt = np.bincount(var, minlength=n).astype(float)
        self.z0 = np.bincount(var, weights=x0, minlength=n) / np.maximum(cnt, 1)
        # symmetric positive definite: SuperLU's symmetric mode (minimum degree on A + A^T, no
        # pivoting) factorizes in half the time of the default COLAMD (60 against 126 ms at 21k
        # unknowns), and the flip reweighting refactorizes up to 30 times per axis
        self.solve_ = splu((A + self.lam * identity(n, format="csc")).tocsc(), permc_spec="MMD_AT_PLUS_A",
                           diag_pivot_thresh=0.0, options={"SymmetricMode": True}).solve

    def solve(self, t: np.ndarray) -> np.ndarray:
        rhs = self.G.T @ (self.w * t[self.keep]) + self.lam * self.z0
        z = self.solve_(rhs)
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
) -> tuple[np.ndarray, dict]:
    """Polycube vertex positions (N, 3) of ``mesh`` for per-face ``labels`` and ``charts``.

    ``flip_reweight``: after each iteration that leaves triangles flipped, their energy weight
    is multiplied by this factor (up to 100 in all; the axes are refactorized), so they follow
    their rotated, correctly oriented targets more closely (1 disables). The iterate with the
    fewest flipped + degenerate triangles is returned.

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
    E0 = V0[F[:, [1, 2, 0]]] - V0[F[:, [0, 1, 2]]]  # (M, 3, 3): edge k vector
    W = _edge_weights(V0, F, weights)
    w = W.ravel()
    n0 = mesh.face_normals
    axes = LABEL_AXES[labels]

    variables = [_axis_system(len(V0), F, labels, charts, d)[0] for d in range(3)]

    def make_solvers(w):
        return [_AxisSolver(var, int(var.max()) + 1, I, J, w, V0[:, d], regularization)
                for d, var in enumerate(variables)]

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
    while True:
        chk = orientation_check(V, F, labels, diag)
        bad = int(chk["flipped"].sum() + chk["degenerate"].sum())
        history.append(bad)
        if best is None or bad <= best[0]:
            best = (bad, V, chk)
        if it >= max_iterations or (it >= iterations and bad == 0):
            break
        flipped = chk["flipped"]
        if flip_reweight > 1 and flipped.any():
            boost[flipped] = np.minimum(boost[flipped] * flip_reweight, 1e2)
            solvers = make_solvers((W * boost[:, None]).ravel())
        E = V[F[:, [1, 2, 0]]] - V[F[:, [0, 1, 2]]]
        R = _fit_rotations(E0, E, W, n0, axes)
        V = global_step(R)
        it += 1
    _, V, chk = best
    return V, {"iterations": it, "bad_history": history,
               "flipped": int(chk["flipped"].sum()), "degenerate": int(chk["degenerate"].sum())}


def polycube_metrics(V0, V, F, labels, charts) -> dict:
    """Distortion, flips, degenerate faces and chart flatness of a polycube ``V`` of ``V0``.

    Collapsed faces make the distortion huge (capped per face at 1e8, as Evocube caps it);
    when there are some, ``nondegenerate_distortion`` gives the four measures over the others.
    """
    diag = float(np.linalg.norm(V0.max(0) - V0.min(0))) or 1.0
    chk = orientation_check(V, F, labels, diag)
    d = map_distortion(V0, V, F)
    pdiag = float(np.linalg.norm(V.max(0) - V.min(0))) or 1.0
    extra = {}
    if chk["degenerate"].any() and not chk["degenerate"].all():
        keep = ~chk["degenerate"]
        dn = map_distortion(V0, V, F[keep])
        extra["nondegenerate_distortion"] = {k: dn[k] for k in ("area", "angle", "isometric", "stretch")}
    return {
        "area_distortion": d["area"],
        "angle_distortion": d["angle"],
        "isometric_distortion": d["isometric"],
        "stretch": d["stretch"],
        "flipped": int(chk["flipped"].sum()),
        "degenerate": int(chk["degenerate"].sum()),
        "chart_flatness": chart_flatness(V, F, labels, charts) / pdiag,
        "n_charts": int(len(np.unique(charts))),
        "n_faces": int(len(F)),
        **extra,
    }


def write_obj(path, V: np.ndarray, F: np.ndarray) -> None:
    """Plain OBJ (vertices, 1-based triangles), written atomically."""
    import io

    from relupipe.atomic import atomic_open

    buf = io.StringIO()
    np.savetxt(buf, V, fmt="v %.17g %.17g %.17g")
    np.savetxt(buf, np.asarray(F, dtype=np.int64) + 1, fmt="f %d %d %d")
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(buf.getvalue())


def source_mesh(state):
    """(mesh, labels, charts) to deform: the cut mesh when there is one, else the labelled mesh."""
    if state.cut_mesh is not None:
        mesh = state.cut_mesh
        if "label" not in mesh.face_attributes:
            from relupipe.errors import StageError

            raise StageError("cut_mesh has no 'label' face attribute", stage=state.current_stage,
                             field="cut_mesh")
        labels = np.asarray(mesh.face_attributes["label"], dtype=np.int64)
        charts = mesh.face_attributes.get("chart")
    else:
        mesh, labels = state.require("mesh", "labels")
        labels = np.asarray(labels, dtype=np.int64)
        charts = None
    if charts is None:
        charts, _ = face_charts(mesh, labels)
    return mesh, labels, np.asarray(charts, dtype=np.int64)


class Polycube(Stage):
    """Deform the cut mesh into a polycube (flat, axis-aligned charts) and measure distortion.

    Reads ``cut_mesh`` (face attributes 'label', optional 'chart'), or ``mesh`` + ``labels``
    when no cut mesh exists. Writes ``polycube`` (a Mesh with the same faces in the same
    order), ``polycube.obj`` and ``metrics['polycube']``: Evocube's area / angle / isometric
    distortion and stretch (1 = isometry), flipped and degenerate triangles, chart flatness
    (largest spread of a chart along its axis / polycube bbox diagonal).
    """

    class Config(StageConfig):
        iterations: int = Field(5, ge=0, description="ARAP local-global iterations after the first solve.")
        max_iterations: int = Field(30, ge=0, description="Keep iterating up to this many while triangles are flipped or degenerate.")
        weights: Literal["cotan", "uniform"] = Field("cotan", description="Edge weights of the shape energy: per-triangle cotangents (clipped positive) or uniform.")
        init: Literal["rotate", "identity"] = Field("rotate", description="First targets: triangles rotated so their normal meets their label axis, or the input edges (plain Laplacian).")
        regularization: float = Field(1e-9, ge=0, description="Tikhonov weight (relative to the mean matrix diagonal) pulling unknowns to their input values; fixes the translation.")
        flip_reweight: float = Field(4.0, ge=1, description="Factor on the energy weight of triangles still flipped after an iteration (at most 100 in all); 1 disables.")
        method: Literal["embed", "deform"] = Field("embed", description="'embed': a deformation that is not an embedding is the start of a foldover-free map onto a target polycube solved by LP (relupipe.polycube), kept when it measures better; 'deform': the deformation alone.")
        time_limit: float = Field(60.0, gt=0, description="Seconds after which the foldover-free optimization stops early (a safety: its budget is counted in iterations, so results do not depend on the machine's load).")
        theta: float = Field(0.5, ge=0, le=1, description="Weight of the area term against the angle term of the untangling energy.")
        self_intersections: bool = Field(True, description="Count self-intersecting face pairs (an exact test; part of 'embedding').")
        filename: str = Field("polycube.obj", description="Output file in the run folder ('' to skip the export); a .ply keeps the 'label' and 'chart' face properties.")

    reads = ("cut_mesh", "mesh", "labels")
    writes = ("polycube", "metrics", "cut_mesh")

    def run(self, state) -> None:
        from relupipe.mesh import Mesh

        cfg = self.config
        mesh, labels, charts = source_mesh(state)
        t0 = time.perf_counter()
        V, info = polycube_deform(mesh, labels, charts, iterations=cfg.iterations,
                                  max_iterations=cfg.max_iterations, weights=cfg.weights,
                                  init=cfg.init, regularization=cfg.regularization,
                                  flip_reweight=cfg.flip_reweight)
        from relupipe.polycube.quality import polycube_quality

        quality = polycube_quality(mesh.vertices, V, mesh.faces, labels, intersections=cfg.self_intersections)
        extra = {"method": "deform"}
        if cfg.method == "embed" and not quality["embedding"]:  # an embedding already is kept
            from relupipe.polycube.embed import build_polycube

            m2, l2, c2, V2, binfo = build_polycube(mesh, labels, charts, start=V, theta=cfg.theta,
                                                   time_limit=cfg.time_limit)
            extra = {"method": "deform", "feasible": binfo["feasible"], "splits": binfo["splits"],
                     "deform": {k: quality[k] for k in ("flipped", "collapsed", "self_intersections",
                                                       "area_distortion", "angle_distortion",
                                                       "isometric_distortion") if k in quality}}
            if not binfo["feasible"]:
                extra["reason"] = binfo["reason"]
            else:
                extra.update(edge_length_min=binfo["edge_length_min"], outer=binfo["outer"])
                q2 = polycube_quality(m2.vertices, V2, m2.faces, l2, intersections=cfg.self_intersections)

                def rank(q):
                    bad = q["flipped"] + q["collapsed"] + q.get("self_intersections", 0)
                    return (not q["embedding"], bad, q["area_distortion"] + q["angle_distortion"])

                if rank(q2) < rank(quality):
                    extra["method"] = "embed"
                    if m2 is not mesh:  # chords split: the cut mesh gains the new vertices
                        m2.face_attributes["chart"] = c2
                        state.cut_mesh = m2
                        _rewrite_cut(state, m2, l2)
                    mesh, labels, charts, V, quality = m2, l2, c2, V2, q2
        elapsed = time.perf_counter() - t0
        poly = mesh.copy(vertices=V, name=f"{mesh.name}_polycube")
        poly.face_attributes["label"] = labels
        poly.face_attributes["chart"] = charts
        state.polycube = poly
        metrics = polycube_metrics(mesh.vertices, V, mesh.faces, labels, charts)
        metrics.update(quality)  # flips, collapsed, self-intersections; distortion over all faces
        metrics.update(extra)
        metrics.update(iterations=info["iterations"], solve_s=round(elapsed, 4))
        state.metrics["polycube"] = metrics
        if cfg.filename:
            if cfg.filename.lower().endswith(".obj"):
                write_obj(state.path(cfg.filename), V, mesh.faces)
            else:
                from relupipe.io import write_mesh

                write_mesh(poly, state.path(cfg.filename))


def _rewrite_cut(state, cut, labels) -> None:
    """cut.ply and cut_labels.txt again, when the polycube refined the cut mesh (the polycube's
    faces stay those of cut.ply, in the same order)."""
    from relupipe.atomic import write_lines
    from relupipe.colors import label_colors_u8
    from relupipe.io import write_mesh

    from pathlib import Path

    if state.out_dir is None or not (Path(state.out_dir) / "cut.ply").exists():
        return
    write_mesh(cut, state.path("cut.ply"), face_colors=label_colors_u8(labels))
    write_lines(state.path("cut_labels.txt"), labels)

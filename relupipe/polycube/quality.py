"""Is a polycube map an embedding, and how distorted is it? Honest counts over all faces.

* **flipped**: the face's normal points against its label's axis (for a polycube, where every
  face lies in its chart's axis plane, this is an inversion relative to the input);
* **collapsed**: after scaling the polycube to the input's total area, the face keeps less than
  ``COLLAPSED_RATIO`` of its input area (or has float-noise area, below ``1e-14`` of the
  bounding-box diagonal squared);
* **self-intersecting pairs**: two faces whose *interiors* meet: a point of the relative
  interior of one lies in the other. Faces that merely touch along a shared edge or vertex, or
  coplanar neighbours side by side (a polycube is full of them), are not counted; coplanar
  faces count when their interiors overlap (a separating-axis test in their plane), others when
  the open chord of one across the other's plane meets the other (exact interval test on the
  planes' common line). Candidates come from a uniform-grid broad phase over bounding boxes;
* **distortion** (Evocube's ``distortion.cpp``): per face, the Jacobian singular values
  ``s1 >= s2`` between the input face and the polycube face (scaled to equal total area):
  area ``(s1 s2 + 1/(s1 s2)) / 2``, angle ``(s1/s2 + s2/s1) / 2``, isometric ``max(s1, 1/s2)``,
  area-weighted means over **all** faces, collapsed and flipped ones included (a flipped face
  has a negative determinant, which the per-face value treats as a collapse), each per-face
  value capped at ``CAP`` as Evocube caps it; the largest per-face values are reported too.

The deformation's own measures (``polycube_metrics``: Evocube's distortion in local frames,
orientation flips, degenerate faces, chart flatness) follow, as the deformation reports them.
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

import numpy as np

from relupipe.state import LABEL_AXES

#: a face keeping less than this fraction of its input area (after equal-area scaling) is collapsed
COLLAPSED_RATIO = 1e-6
#: per-face cap of the distortion measures (Evocube's integrateDistortion)
CAP = 1e8


def _cross(V, F):
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def face_jacobian_sv(V1, V2, F) -> tuple[np.ndarray, np.ndarray]:
    """(s1, s2): singular values of each face's map ``V1[F] -> V2[F]``, each triangle in its own
    2D frame (so an inversion is not seen here: :func:`flipped_collapsed` sees it)."""
    return jacobian_singular_values(V1, V2, F)


def face_distortion(V1, V2, F, bad=None) -> dict[str, np.ndarray]:
    """Per-face area, angle and isometric distortion of ``V1 -> V2`` (``V2`` scaled to the total
    area of ``V1``), capped at ``CAP``; faces in the boolean mask ``bad`` (flipped, collapsed)
    get ``CAP``. Also the per-face input weights (area fractions)."""
    V1 = np.asarray(V1, float)
    V2 = np.asarray(V2, float)
    F = np.asarray(F, np.int64)
    A1 = 0.5 * np.linalg.norm(_cross(V1, F), axis=1)
    A2 = 0.5 * np.linalg.norm(_cross(V2, F), axis=1)
    if A2.sum() > 0:
        V2 = V2 * np.sqrt(A1.sum() / A2.sum())
    s1, s2 = face_jacobian_sv(V1, V2, F)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p = s1 * s2
        area = np.where(p > 0, 0.5 * (p + 1.0 / p), np.inf)
        angle = np.where(s2 > 0, 0.5 * (s1 / s2 + s2 / s1), np.inf)
        iso = np.where(s2 > 0, np.maximum(s1, 1.0 / s2), np.inf)
    out = {"area": area, "angle": angle, "isometric": iso}
    for k in out:
        v = np.minimum(np.nan_to_num(out[k], nan=CAP, posinf=CAP), CAP)
        if bad is not None:
            v = np.where(bad, CAP, v)
        out[k] = v
    out["weight"] = A1 / A1.sum() if A1.sum() > 0 else np.full(len(F), 1.0 / max(len(F), 1))
    return out


def flipped_collapsed(V0, V, F, labels) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (flipped, collapsed) of the polycube ``V`` of ``V0`` (module docstring)."""
    V0 = np.asarray(V0, float)
    V = np.asarray(V, float)
    F = np.asarray(F, np.int64)
    c = _cross(V, F)
    signed = np.einsum("ij,ij->i", c, LABEL_AXES[np.asarray(labels, np.int64)])  # 2 A along the axis
    A0 = np.linalg.norm(_cross(V0, F), axis=1)
    A = np.linalg.norm(c, axis=1)
    scale = A0.sum() / A.sum() if A.sum() > 0 else 1.0
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 1.0
    collapsed = (A * scale <= COLLAPSED_RATIO * A0) | (A <= 2e-14 * diag * diag)
    flipped = (signed < 0) & ~collapsed
    return flipped, collapsed


# ----------------------------------------------------------------------------------------------
# self-intersections
# ----------------------------------------------------------------------------------------------
def candidate_pairs(V, F, max_pairs: int = 50_000_000) -> np.ndarray:
    """(P, 2) face pairs (i < j) whose bounding boxes overlap (uniform-grid broad phase)."""
    P = V[F]
    lo, hi = P.min(1), P.max(1)
    ext = (hi - lo).max(1)
    h = max(float(np.median(ext)), 1e-12 * float(np.linalg.norm(V.max(0) - V.min(0)) or 1.0))
    origin = lo.min(0)
    c0 = np.floor((lo - origin) / h).astype(np.int64)
    c1 = np.floor((hi - origin) / h).astype(np.int64)
    n = c1 - c0 + 1
    cnt = n.prod(1)
    face = np.repeat(np.arange(len(F)), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    nx, ny = n[face, 0], n[face, 1]
    ix = c0[face, 0] + k % nx
    iy = c0[face, 1] + (k // nx) % ny
    iz = c0[face, 2] + k // (nx * ny)
    dims = c1.max(0) + 2
    key = (ix * dims[1] + iy) * dims[2] + iz
    order = np.argsort(key, kind="stable")
    key, face = key[order], face[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    size = np.diff(np.r_[start, len(key)])
    grp_start = np.repeat(start, size)
    grp_end = grp_start + np.repeat(size, size)
    pos = np.arange(len(key))
    m = grp_end - pos - 1  # partners after this one in its cell
    total = int(m.sum())
    if total > max_pairs:
        raise MemoryError(f"{total} candidate pairs")
    a = np.repeat(pos, m)
    b = a + 1 + (np.arange(total) - np.repeat(np.cumsum(m) - m, m))
    fa, fb = face[a], face[b]
    i, j = np.minimum(fa, fb), np.maximum(fa, fb)
    ok = (i != j) & np.all(lo[i] <= hi[j], 1) & np.all(lo[j] <= hi[i], 1)
    u = np.unique(i[ok] * len(F) + j[ok])
    return np.stack([u // len(F), u % len(F)], 1)


def _max3(a):
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def _min3(a):
    return np.minimum(np.minimum(a[:, 0], a[:, 1]), a[:, 2])


def _coplanar_overlap(Pa, Pb, normal, tol):
    """Interiors of coplanar triangle pairs overlap (2D separating-axis test)."""
    drop = np.argmax(np.abs(normal), axis=1)
    u = np.array([1, 0, 0])[drop]
    w = np.array([2, 2, 1])[drop]
    r = np.arange(len(Pa))
    Au, Aw = Pa[r, :, u], Pa[r, :, w]  # (K, 3) in-plane coordinates
    Bu, Bw = Pb[r, :, u], Pb[r, :, w]
    separated = np.zeros(len(Pa), bool)
    for Tu, Tw in ((Au, Aw), (Bu, Bw)):
        for e in range(3):
            du = Tu[:, (e + 1) % 3] - Tu[:, e]
            dw = Tw[:, (e + 1) % 3] - Tw[:, e]
            ln = np.maximum(np.hypot(du, dw), 1e-300)
            xu, xw = -dw / ln, du / ln
            pa = Au * xu[:, None] + Aw * xw[:, None]
            pb = Bu * xu[:, None] + Bw * xw[:, None]
            separated |= (_max3(pa) <= _min3(pb) + tol) | (_max3(pb) <= _min3(pa) + tol)
    return ~separated


def _chord(P, s, D, tol):
    """Interval along ``D`` of each triangle ``P`` (K, 3, 3) cut by the plane where the signed
    distances ``s`` (K, 3) vanish: (lo, hi, crosses) where ``crosses`` says the plane strictly
    cuts the triangle's interior."""
    t = np.einsum("kvi,ki->kv", P, D)
    lo = np.full(len(P), np.inf)
    hi = np.full(len(P), -np.inf)
    on = np.abs(s) <= tol
    lo = np.minimum(lo, _min3(np.where(on, t, np.inf)))
    hi = np.maximum(hi, _max3(np.where(on, t, -np.inf)))
    for e in range(3):
        i, j = e, (e + 1) % 3
        si, sj = s[:, i], s[:, j]
        cut = ((si < -tol) & (sj > tol)) | ((si > tol) & (sj < -tol))
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = t[:, i] + si / (si - sj) * (t[:, j] - t[:, i])
        lo = np.where(cut, np.minimum(lo, tt), lo)
        hi = np.where(cut, np.maximum(hi, tt), hi)
    crosses = (_min3(s) < -tol) & (_max3(s) > tol)
    return lo, hi, crosses


def self_intersecting_pairs(V, F, skip=None, *, tol: float | None = None) -> np.ndarray:
    """(P, 2) face pairs whose interiors meet (module docstring); faces in ``skip`` (collapsed)
    are left out (they are counted on their own)."""
    V = np.asarray(V, float)
    F = np.asarray(F, np.int64)
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) or 1.0
    tol = 1e-9 * diag if tol is None else tol
    pairs = candidate_pairs(V, F)
    if skip is not None and len(pairs):
        pairs = pairs[~(skip[pairs[:, 0]] | skip[pairs[:, 1]])]
    if not len(pairs):
        return pairs
    if len(pairs):
        # two faces sharing an edge, coplanar and with the same orientation, lie on opposite
        # sides of that edge: their interiors cannot overlap
        fa, fb = F[pairs[:, 0]], F[pairs[:, 1]]
        shared = (fa[:, :, None] == fb[:, None, :]).sum((1, 2))
        nc = _cross(V, F)
        same = np.einsum("ij,ij->i", nc[pairs[:, 0]], nc[pairs[:, 1]])
        par = np.linalg.norm(np.cross(nc[pairs[:, 0]], nc[pairs[:, 1]]), axis=1) <= 1e-12 * np.abs(same)
        pairs = pairs[~((shared == 2) & (same > 0) & par)]
    n = _cross(V, F)
    nn = np.linalg.norm(n, axis=1)
    n = n / np.maximum(nn, 1e-300)[:, None]
    hits = np.zeros(len(pairs), bool)
    for s0 in range(0, len(pairs), 500_000):
        pr = pairs[s0:s0 + 500_000]
        i, j = pr[:, 0], pr[:, 1]
        Pa, Pb = V[F[i]], V[F[j]]
        na, nb = n[i], n[j]
        sb = np.einsum("kvi,ki->kv", Pb - Pa[:, :1], na)  # b's vertices against a's plane
        sa = np.einsum("kvi,ki->kv", Pa - Pb[:, :1], nb)
        cop = (_max3(np.abs(sb)) <= tol) & (_max3(np.abs(sa)) <= tol)
        h = np.zeros(len(pr), bool)
        if cop.any():
            h[cop] = _coplanar_overlap(Pa[cop], Pb[cop], na[cop], tol)
        g = ~cop
        if g.any():
            D = np.cross(na[g], nb[g])
            dn = np.linalg.norm(D, axis=1)
            par = dn < 1e-12
            D = D / np.maximum(dn, 1e-300)[:, None]
            loa, hia, cra = _chord(Pa[g], sa[g], D, tol)  # a cut by b's plane
            lob, hib, crb = _chord(Pb[g], sb[g], D, tol)
            hit = (cra & (lob < hia - tol) & (hib > loa + tol)) | (crb & (loa < hib - tol) & (hia > lob + tol))
            h[g] = hit & ~par & np.isfinite(loa) & np.isfinite(lob)
        hits[s0:s0 + 500_000] = h
    return pairs[hits]


def polycube_quality(V0, V, F, labels, *, intersections: bool = True, pairs=None) -> dict:
    """Embedding checks and distortion of the polycube ``V`` of ``V0`` over all faces
    (``pairs``: the crossing face pairs of this ``V`` when already found, as
    ``self_intersecting_pairs(V, F, skip=collapsed)`` finds them)."""
    F = np.asarray(F, np.int64)
    flipped, collapsed = flipped_collapsed(V0, V, F, labels)
    d = face_distortion(V0, V, F, bad=flipped | collapsed)
    w = d["weight"]
    out = {
        "flipped": int(flipped.sum()),
        "collapsed": int(collapsed.sum()),
    }
    if intersections:
        out["self_intersections"] = int(len(self_intersecting_pairs(V, F, skip=collapsed) if pairs is None else pairs))
    for k in ("area", "angle", "isometric"):
        out[f"{k}_distortion"] = float(np.sum(w * d[k]))
        out[f"{k}_distortion_max"] = float(d[k].max()) if len(F) else 0.0
    out["embedding"] = bool(out["flipped"] == 0 and out["collapsed"] == 0
                            and out.get("self_intersections", 0) == 0)
    return out


# ----------------------------------------------------------------------------------------------
# the deformation's measures
# ----------------------------------------------------------------------------------------------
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

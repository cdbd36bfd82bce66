"""Quality of a polycube map: distortion, flipped and degenerate triangles, chart flatness.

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

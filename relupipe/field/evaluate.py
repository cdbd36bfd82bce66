"""Evaluation of an optimized vertex field (thesis 4.4.10): area distribution, boundary and
field smoothness. Numpy only, vectorized; used by the ``optimize`` stage.

Area fractions are exact: each argmax region is clipped inside every triangle (the field is
linear there, so a region is the triangle cut by C - 1 half-planes) by
``relupipe.field.argmax_region_areas``.
"""

from __future__ import annotations

import numpy as np


def region_areas(mesh, field: np.ndarray) -> np.ndarray:
    """(M, C) exact area of each argmax region inside each face."""
    field = np.asarray(field, dtype=np.float64)
    if field.shape[1] == 1:  # two regions: f >= 0 and f < 0
        field = np.concatenate([field, -field], axis=1)
    from relupipe.field.ops import argmax_region_areas

    return np.asarray(argmax_region_areas(mesh.vertices, mesh.faces, field), dtype=np.float64)


def area_fractions(mesh, field: np.ndarray) -> np.ndarray:
    """(C,) exact fraction of the surface area where each channel is the argmax."""
    a = region_areas(mesh, field).sum(axis=0)
    return a / max(a.sum(), 1e-300)


def region_components(mesh, labels: np.ndarray, n_labels: int) -> np.ndarray:
    """(n_labels,) number of edge-connected face components carrying each label."""
    from relupipe.polycube.charts import face_charts

    labels = np.asarray(labels, dtype=np.int64)
    chart, n = face_charts(mesh, labels)
    chart_label = np.empty(n, dtype=np.int64)
    chart_label[chart] = labels
    return np.bincount(chart_label, minlength=n_labels)[:n_labels]


def boundary_crossings(mesh, field: np.ndarray):
    """Exact points where the argmax changes along mesh edges.

    Returns ``(points (K, 3), pair (K, 2) sorted labels, edge ids (K,))``: on each edge whose
    endpoints have different argmax labels i, j, the point where f_i = f_j.
    """
    field = np.asarray(field, dtype=np.float64)
    e = mesh.edges
    lab = np.argmax(field, axis=1)
    la, lb = lab[e[:, 0]], lab[e[:, 1]]
    sel = np.flatnonzero(la != lb)
    a, b = e[sel, 0], e[sel, 1]
    i, j = la[sel], lb[sel]
    da = field[a, i] - field[a, j]
    db = field[b, i] - field[b, j]
    t = np.clip(da / np.maximum(da - db, 1e-300), 0.0, 1.0)
    v = mesh.vertices
    pts = v[a] + t[:, None] * (v[b] - v[a])
    return pts, np.sort(np.stack([i, j], axis=1), axis=1), sel


def boundary_smoothness(mesh, field: np.ndarray) -> dict:
    """Straightness and planarity of the region boundaries.

    * ``turning_deg``: length-weighted mean angle between consecutive boundary segments
      (segments join the crossing points of a face whose two crossed edges carry the same
      label pair); 0 for perfectly straight boundaries (on a curved surface, geodesic
      curvature and discretization add a little).
    * ``planarity_rms``: per label pair, RMS distance of its crossing points to their
      best-fitting plane, over the bounding-box diagonal; mean and max over pairs.
    """
    pts, pair, eid = boundary_crossings(mesh, field)
    out: dict = {"n_crossings": int(len(pts))}
    if len(pts) < 3:
        out.update(turning_deg=0.0, planarity_rms_mean=0.0, planarity_rms_max=0.0)
        return out
    diag = max(mesh.bbox_diagonal, 1e-300)
    keys = pair[:, 0] * 64 + pair[:, 1]
    rms = []
    for key in np.unique(keys):  # loop over at most C(C-1)/2 label pairs (evaluation only)
        p = pts[keys == key]
        if len(p) < 3:
            continue
        q = p - p.mean(axis=0)
        s = np.linalg.svd(q, compute_uv=False)
        rms.append(s[-1] / np.sqrt(len(p)) / diag)
    out["planarity_rms_mean"] = float(np.mean(rms)) if rms else 0.0
    out["planarity_rms_max"] = float(np.max(rms)) if rms else 0.0
    # segments: faces with exactly two crossed edges of the same pair
    n_e = len(mesh.edges)
    slot = np.full(n_e, -1, dtype=np.int64)
    slot[eid] = np.arange(len(eid))
    fe = slot[mesh.face_edges]  # (M, 3) crossing index per face edge or -1
    crossed = fe >= 0
    two = np.flatnonzero(crossed.sum(axis=1) == 2)
    if len(two) == 0:
        out["turning_deg"] = 0.0
        return out
    ce = np.sort(np.where(crossed[two], fe[two], np.iinfo(np.int64).max), axis=1)[:, :2]
    same = keys[ce[:, 0]] == keys[ce[:, 1]]
    ce = ce[same]
    if len(ce) == 0:
        out["turning_deg"] = 0.0
        return out
    seg = pts[ce[:, 1]] - pts[ce[:, 0]]
    length = np.linalg.norm(seg, axis=1)
    # pair segments that share a crossing point (consecutive along a boundary)
    ends = np.concatenate([ce[:, 0], ce[:, 1]])
    sid = np.concatenate([np.arange(len(ce)), np.arange(len(ce))])
    order = np.argsort(ends, kind="stable")
    ends, sid = ends[order], sid[order]
    joint = np.flatnonzero(ends[1:] == ends[:-1])
    s1, s2 = sid[joint], sid[joint + 1]
    if len(s1) == 0:
        out["turning_deg"] = 0.0
        return out
    shared = ends[joint]
    # orient both segments away from / towards the shared point consistently
    d1 = np.where((ce[s1, 1] == shared)[:, None], seg[s1], -seg[s1])  # arrives at shared
    d2 = np.where((ce[s2, 0] == shared)[:, None], seg[s2], -seg[s2])  # leaves shared
    n1, n2 = np.linalg.norm(d1, axis=1), np.linalg.norm(d2, axis=1)
    ok = (n1 > 1e-12) & (n2 > 1e-12)
    cosang = np.einsum("ij,ij->i", d1[ok], d2[ok]) / (n1[ok] * n2[ok])
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    w = 0.5 * (length[s1] + length[s2])[ok]
    out["turning_deg"] = float((ang * w).sum() / max(w.sum(), 1e-300)) if len(ang) else 0.0
    out["boundary_length"] = float(length.sum())
    return out


def field_smoothness(mesh, field: np.ndarray) -> dict:
    """Mean over edges of ||F_i - F_j||^2 (the smoothness loss per edge) and of its root over the edge length."""
    field = np.asarray(field, dtype=np.float64)
    e = mesh.edges
    d2 = ((field[e[:, 0]] - field[e[:, 1]]) ** 2).sum(axis=1)
    grad = np.sqrt(d2) / np.maximum(mesh.edge_lengths, 1e-300) * mesh.bbox_diagonal
    return {"mean_sq_edge_difference": float(d2.mean()), "sum_sq_edge_difference": float(d2.sum()),
            "mean_gradient_times_diagonal": float(grad.mean())}


def evaluate_field(mesh, field: np.ndarray) -> dict:
    """All evaluation metrics of a field on ``mesh`` (JSON-ready)."""
    from relupipe.state import LABEL_NAMES

    field = np.asarray(field, dtype=np.float64)
    c = field.shape[1]
    frac = area_fractions(mesh, field)
    n_lab = max(c, 2)
    fc = field[mesh.faces].mean(axis=1)
    labels = (fc[:, 0] < 0).astype(np.int64) if c == 1 else np.argmax(fc, axis=1)
    comps = region_components(mesh, labels, n_lab)
    names = list(LABEL_NAMES) if n_lab == len(LABEL_NAMES) else [f"ch{k}" for k in range(n_lab)]
    return {
        "area_fractions": {n: round(float(f), 6) for n, f in zip(names, frac)},
        "max_area_deviation": float(np.max(np.abs(frac - 1.0 / n_lab))),
        "components": {n: int(k) for n, k in zip(names, comps)},
        "all_regions_connected": bool(np.all(comps == 1)),
        "boundary": boundary_smoothness(mesh, field) if c > 1 else {},
        "field": field_smoothness(mesh, field),
    }


def face_labels(field: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face argmax of the field at the centroid (C = 1: 0 where the field is >= 0, else 1)."""
    field = np.asarray(field)
    if not np.issubdtype(field.dtype, np.floating):
        field = field.astype(np.float64)
    fc = field[faces[:, 0]] + field[faces[:, 1]]  # the mean over the corners, as field[faces].mean(axis=1)
    fc += field[faces[:, 2]]  # sums in the same order, in half the time
    fc /= 3
    if fc.shape[1] == 1:
        return (fc[:, 0] < 0).astype(np.int64)
    return np.argmax(fc, axis=1).astype(np.int64)

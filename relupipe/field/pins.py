"""Pinned vertices of a field: the shape's extremes along its principal (or world) axes, the
deepest vertex of each label's largest chart, the three pins of the thesis's 2D partition."""

from __future__ import annotations

from itertools import permutations

import numpy as np

from relupipe.polycube.charts import face_charts
from relupipe.state import LABEL_AXES


def extreme_vertices(offsets: np.ndarray, axes: np.ndarray, band: float) -> np.ndarray:
    """Per axis, the vertex nearest the axis line among those within ``band`` of the extreme.

    On a box the extremes along -X, -Y and -Z are one corner; this picks each face's centre.
    """
    proj = offsets @ axes.T  # (N, C)
    top, low = proj.max(axis=0), proj.min(axis=0)
    near = proj >= top - band * (top - low)
    radial = np.maximum((offsets * offsets).sum(axis=1, keepdims=True) - proj * proj, 0.0)
    score = np.where(near, radial, np.inf)
    ids = np.argmin(score, axis=0)
    if len(np.unique(ids)) < len(ids):  # coarse meshes (a 12-triangle cube): distinct, greedily
        used: set[int] = set()
        for c in range(len(ids)):
            ranked = np.argsort(score[:, c], kind="stable")
            ids[c] = next(int(i) for i in ranked if int(i) not in used)
            used.add(int(ids[c]))
    return ids


def principal_axes(vertices: np.ndarray, faces: np.ndarray | None = None, degenerate_tol: float = 0.02):
    """Principal axes of a surface, matched to the world axes.

    Returns ``(axes, eigenvalues)`` with ``axes[k]`` the unit principal direction standing for
    world axis ``k`` (x, y, z), oriented so that ``axes[k, k] >= 0``. With ``faces`` the covariance
    is that of the surface (area-weighted face centroids), otherwise of the vertices.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if faces is not None and len(faces):
        tri = v[faces]
        pts = tri.mean(axis=1)
        w = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    else:
        pts, w = v, np.ones(len(v))
    w = w / max(w.sum(), 1e-300)
    mu = w @ pts
    x = pts - mu
    cov = (x * w[:, None]).T @ x
    evals, evecs = np.linalg.eigh(cov)  # ascending
    evals, evecs = evals[::-1], evecs[:, ::-1]
    scale = max(evals[0], 1e-300)
    # group (nearly) equal eigenvalues; inside a degenerate group use the world axes
    basis = evecs.T.copy()  # rows: principal directions, largest variance first
    groups: list[list[int]] = [[0]]
    for k in (1, 2):
        if (evals[k - 1] - evals[k]) / scale < degenerate_tol:
            groups[-1].append(k)
        else:
            groups.append([k])
    for g in groups:
        if len(g) == 1:
            continue
        sub = basis[g]  # orthonormal basis of the eigenspace
        proj = np.eye(3) @ sub.T @ sub  # world axes projected into it
        order = np.argsort(-np.linalg.norm(proj, axis=1))
        new = []
        for k in order:
            vec = proj[k].copy()
            for u in new:
                vec -= (vec @ u) * u
            n = np.linalg.norm(vec)
            if n > 1e-8:
                new.append(vec / n)
            if len(new) == len(g):
                break
        basis[g] = np.array(new)
    # match principal directions to world axes (max total |cosine|)
    best, best_score = None, -1.0
    for perm in permutations(range(3)):
        score = sum(abs(basis[perm[k], k]) for k in range(3))
        if score > best_score + 1e-12:
            best, best_score = perm, score
    axes = np.array([basis[best[k]] for k in range(3)])
    axes *= np.where(np.diag(axes) < 0, -1.0, 1.0)[:, None]
    return axes, np.array([evals[best[k]] for k in range(3)])


def pins_from_labels(mesh, labels: np.ndarray) -> np.ndarray:
    """(6,) vertex id per label: deepest vertex of the label's largest chart."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    labels = np.asarray(labels, dtype=np.int64)
    F, N, M = mesh.faces, mesh.n_vertices, mesh.n_faces
    chart, _ = face_charts(mesh, labels)
    area = np.bincount(chart, weights=mesh.face_areas)
    # vertex -> set of charts: a vertex is interior to chart k when all its faces are in k
    vc_min = np.full(N, np.iinfo(np.int64).max)
    vc_max = np.full(N, -1)
    np.minimum.at(vc_min, F.ravel(), np.repeat(chart, 3))
    np.maximum.at(vc_max, F.ravel(), np.repeat(chart, 3))
    interior = vc_min == vc_max
    e = mesh.edges
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(N, N)).tocsr()
    border = np.flatnonzero(~interior)
    depth = dijkstra(A, directed=False, indices=border, unweighted=True, min_only=True) if len(border) else np.zeros(N)
    vchart = np.where(interior, vc_min, -1)
    chart_label = np.zeros(chart.max() + 1, dtype=np.int64)
    chart_label[chart] = labels
    out = np.full(6, -1, dtype=np.int64)
    used = np.zeros(N, dtype=bool)
    for c in range(6):
        charts_c = np.flatnonzero(chart_label == c)
        if len(charts_c):
            best = charts_c[np.argmax(area[charts_c])]
            cand = np.flatnonzero((vchart == best) & ~used)
            if len(cand):
                out[c] = cand[np.argmax(depth[cand])]
        if out[c] < 0:  # label absent, or its chart has no interior vertex
            score = mesh.vertex_normals @ LABEL_AXES[c]
            score[used] = -np.inf
            out[c] = int(np.argmax(score))
        used[out[c]] = True
    return out


def choose_pins(vertices: np.ndarray, tie_tol: float = 1e-9) -> tuple[int, int, int]:
    """Vertex ids of A (leftmost), B (rightmost) and C (nearest the midpoint of A and B)."""
    V = np.asarray(vertices, dtype=float)[:, :2]
    ymid = 0.5 * (V[:, 1].min() + V[:, 1].max())
    x = V[:, 0]
    dy = np.abs(V[:, 1] - ymid)
    left = np.flatnonzero(x <= x.min() + tie_tol)
    right = np.flatnonzero(x >= x.max() - tie_tol)
    a = int(left[np.argmin(dy[left])])
    b = int(right[np.argmin(dy[right])])
    mid = 0.5 * (V[a] + V[b])
    d = ((V - mid) ** 2).sum(1)
    d[[a, b]] = np.inf
    c = int(np.argmin(d))
    return a, b, c

"""Open the needles and caps of a cut surface before it is tetrahedralized.

An exact cut leaves a few triangles whose corners are collinear to round-off (a boundary passing
1e-7 of the diagonal beside a vertex; a chord split at the midpoint of such a needle's long
edge). TetGen takes them for self-intersections and refuses the surface, and no collapse can
remove them where the polycube needs the vertex (a split chord). So the tets' surface moves
each corner of such a triangle a little in its tangent plane, towards the centroid of its
neighbours: at most ``tol`` of the diagonal (1e-4 by default), only while none of its faces is
flipped and the worst of them gets better. The connectivity and the polycube positions are
untouched; the tet mesh's boundary is the cut surface to within that distance.
"""

from __future__ import annotations

import numpy as np


def triangle_quality(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """4 sqrt(3) area / sum of squared edge lengths: 1 for an equilateral triangle, 0 degenerate."""
    a, b, c = V[F[..., 0]], V[F[..., 1]], V[F[..., 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)
    sq = ((b - a) ** 2).sum(-1) + ((c - b) ** 2).sum(-1) + ((a - c) ** 2).sum(-1)
    return 4.0 * np.sqrt(3.0) * area / np.maximum(sq, 1e-300)


def relax_slivers(V: np.ndarray, F: np.ndarray, *, quality: float = 1e-3, tol: float = 1e-4,
                  max_rounds: int = 10) -> tuple[np.ndarray, dict]:
    """Vertex positions of (V, F) with the corners of triangles of ``triangle_quality < quality``
    moved (module docstring). Returns (V', info): the slivers found and left, the vertices moved
    and the largest move as a fraction of the diagonal."""
    V = np.array(V, dtype=float)
    F = np.asarray(F, np.int64)
    q = triangle_quality(V, F)
    info = {"slivers": int(np.count_nonzero(q < quality)), "moved_vertices": 0, "move_max": 0.0}
    if info["slivers"] == 0:
        info["slivers_left"] = 0
        return V, info
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    step_max = tol * diag
    order = np.argsort(F.ravel(), kind="stable")
    start = np.searchsorted(F.ravel()[order], np.arange(len(V) + 1))
    V0 = V.copy()
    moved = set()
    for _ in range(max_rounds):
        bad = np.flatnonzero(triangle_quality(V, F) < quality)
        if len(bad) == 0:
            break
        progress = False
        for v in np.unique(F[bad]):
            faces = F[order[start[v]:start[v + 1]] // 3]  # the faces around v
            normals = np.cross(V[faces[:, 1]] - V[faces[:, 0]], V[faces[:, 2]] - V[faces[:, 0]])
            thin = triangle_quality(V, faces) < quality
            n = normals[~thin].sum(0) if (~thin).any() else normals.sum(0)
            n /= max(np.linalg.norm(n), 1e-300)
            normals[thin] = n  # a sliver's own normal is noise: it must end on its neighbours' side
            ring = np.unique(faces[faces != v])
            d = V[ring].mean(0) - V[v]
            d -= n * (d @ n)  # in the tangent plane
            budget = step_max - np.linalg.norm(V[v] - V0[v])
            length = np.linalg.norm(d)
            if budget <= 0 or length == 0:
                continue
            d *= min(1.0, budget / length)
            q_old = triangle_quality(V, faces).min()
            for s in (1.0, 0.5, 0.25, 0.125):
                W = V.copy()
                W[v] = V[v] + s * d
                n_new = np.cross(W[faces[:, 1]] - W[faces[:, 0]], W[faces[:, 2]] - W[faces[:, 0]])
                if np.all(np.einsum("ij,ij->i", normals, n_new) > 0) and triangle_quality(W, faces).min() > q_old:
                    V[v] = W[v]
                    moved.add(int(v))
                    progress = True
                    break
        if not progress:
            break
    info.update(slivers_left=int(np.count_nonzero(triangle_quality(V, F) < quality)), moved_vertices=len(moved),
                move_max=float(np.linalg.norm(V - V0, axis=1).max() / diag))
    return V, info

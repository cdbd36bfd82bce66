"""Closest-point queries and the transfers built on them: nearest vertices and faces, exact
closest points on triangles, labels and fields carried from one mesh to another."""

from __future__ import annotations

import numpy as np


def nearest_distinct_vertices(points: np.ndarray, targets: np.ndarray, k: int = 16) -> np.ndarray:
    """(P,) index of the nearest ``targets`` row per point, no two points sharing one.

    The pins are few: greedy in order, each pin taking the nearest of its ``k`` nearest that
    is still free (the nearest overall when all ``k`` are taken).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    k = int(min(k, len(targets)))
    _, idx = cKDTree(targets).query(points, k=k)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(points), k)
    out = idx[:, 0].copy()
    if len(np.unique(out)) == len(out):
        return out
    used: set[int] = set()
    for p in range(len(points)):  # one step per pin (a handful), not per vertex
        free = [int(j) for j in idx[p] if int(j) not in used]
        out[p] = free[0] if free else idx[p, 0]
        used.add(int(out[p]))
    return out


def nearest_face_labels(src_mesh, src_labels: np.ndarray, dst_mesh, vote: bool = True) -> np.ndarray:
    """Per-face labels of ``dst_mesh`` from the labels of ``src_mesh``'s faces.

    Nearest face centroid (scipy cKDTree); with ``vote``, a ``dst`` face that is the closest
    face of some ``src`` face centroids takes instead the label covering most of their area
    (long coarse slivers, on a cylinder say, have centroids far from the surface they stand for).
    """
    from scipy.spatial import cKDTree

    src_labels = np.asarray(src_labels, dtype=np.int64)
    src_c = src_mesh.vertices[src_mesh.faces].mean(axis=1)
    dst_c = dst_mesh.vertices[dst_mesh.faces].mean(axis=1)
    _, nearest = cKDTree(src_c).query(dst_c)
    out = src_labels[nearest]
    if vote and len(src_labels) and src_labels.min() >= 0:
        face, _, _ = closest_points(dst_mesh, src_c)
        votes = np.zeros((dst_mesh.n_faces, int(src_labels.max()) + 1))
        np.add.at(votes, (face, src_labels), src_mesh.face_areas)
        voted = votes.sum(axis=1) > 0
        out[voted] = np.argmax(votes[voted], axis=1)
    return out


def closest_points(mesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point of ``mesh``'s surface to each point: (face id (P,), barycentric weights (P, 3)
    of the face's corners, distance (P,)), by open3d's RaycastingScene."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    res = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    face = res["primitive_ids"].numpy().astype(np.int64)
    uv = res["primitive_uvs"].numpy().astype(np.float64)
    # open3d: point = (1 - u - v) v0 + u v1 + v v2
    w = np.clip(np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1), 0.0, None)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    closest = np.einsum("pk,pkd->pd", w, mesh.vertices[mesh.faces[face]])
    dist = np.linalg.norm(closest - np.asarray(points, dtype=np.float64), axis=1)
    return face, w, dist


def transfer_field(src_mesh, field: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``field`` (N_src, C) on ``src_mesh``'s vertices, interpolated barycentrically at the
    closest surface point of each of ``points``: ((P, C), distances (P,))."""
    face, w, dist = closest_points(src_mesh, points)
    field = np.asarray(field, dtype=np.float64)
    return np.einsum("pk,pkc->pc", w, field[src_mesh.faces[face]]), dist


def transfer_face_labels(source, labels, target, samples_per_face: int = 4):
    """Label of each face of ``target``: majority over points of the face of the label of the
    closest face of ``source`` (exact closest point, see ``closest_faces``). Ties go to the
    centroid's label.
    """
    labels = np.asarray(labels, dtype=np.int64)
    bary = [np.array([1 / 3, 1 / 3, 1 / 3])]
    if samples_per_face > 1:
        k = samples_per_face - 1
        rng = np.random.default_rng(0)
        fixed = [np.array([2 / 3, 1 / 6, 1 / 6]), np.array([1 / 6, 2 / 3, 1 / 6]), np.array([1 / 6, 1 / 6, 2 / 3])]
        extra = fixed[:k] + [w / w.sum() for w in rng.random((max(0, k - 3), 3)) + 0.05]
        bary += extra
    B = np.stack(bary)  # (S, 3)
    tri = target.vertices[target.faces]  # (M, 3, 3)
    pts = np.einsum("sk,mkd->msd", B, tri).reshape(-1, 3)
    fid = closest_faces(source.vertices, source.faces, pts)
    votes = labels[fid].reshape(len(target.faces), len(B))
    nl = max(int(labels.max()) + 1, 1)
    counts = np.zeros((len(votes), nl + 1))
    rows = np.repeat(np.arange(len(votes)), len(B))
    np.add.at(counts, (rows, np.where(votes.ravel() >= 0, votes.ravel(), nl)), 1.0)
    counts[np.arange(len(votes)), np.where(votes[:, 0] >= 0, votes[:, 0], nl)] += 0.5  # centroid breaks ties
    out = counts.argmax(axis=1)
    return np.where(out == nl, -1, out)


def closest_faces(vertices, faces, points, k: int = 16):
    """Index of the face of (vertices, faces) closest to each point, exactly.

    Candidates are the ``k`` faces with the nearest centroids (scipy KD-tree), measured
    exactly. A face outside the candidates is at least (k-th centroid distance - R) away,
    R the largest centroid-to-corner radius; where that bound does not rule them out, the
    point is retried with 4k candidates, and failing that against every face whose centroid
    lies within (best distance + R). trimesh's closest-point query is not used: it misses
    the closest face in near ties.
    """
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    tri = vertices[faces]
    cent = tri.mean(axis=1)
    radius = float(np.linalg.norm(tri - cent[:, None], axis=2).max()) if len(faces) else 0.0
    tree = cKDTree(cent)
    out = np.zeros(len(points), dtype=np.int64)
    best_d = np.zeros(len(points))
    todo = np.arange(len(points))
    for kk in (k, 4 * k):
        kk = min(kk, len(faces))
        dist_c, cand = tree.query(points[todo], k=kk)
        cand = np.asarray(cand).reshape(len(todo), kk)
        dist_c = np.asarray(dist_c).reshape(len(todo), kk)
        d2 = point_triangle_distance2(points[todo, None, :], tri[cand])  # (P, kk)
        rows = np.arange(len(todo))
        best = d2.argmin(axis=1)
        out[todo] = cand[rows, best]
        best_d[todo] = np.sqrt(d2[rows, best])
        if kk == len(faces):
            return out
        todo = todo[dist_c[:, -1] < best_d[todo] + radius]
        if len(todo) == 0:
            return out
    # every face that could still be closer, by the centroid bound
    lists = tree.query_ball_point(points[todo], best_d[todo] + radius * (1 + 1e-9))
    sizes = np.array([len(x) for x in lists])
    flat = np.fromiter((i for x in lists for i in x), dtype=np.int64, count=int(sizes.sum()))
    pid = np.repeat(np.arange(len(todo)), sizes)
    d2 = point_triangle_distance2(points[todo][pid], tri[flat])
    order = np.lexsort((d2, pid))
    first = np.ones(len(order), dtype=bool)
    first[1:] = pid[order][1:] != pid[order][:-1]
    hit = order[first]
    better = d2[hit] < best_d[todo][pid[hit]] ** 2
    out[todo[pid[hit][better]]] = flat[hit][better]
    return out


def point_triangle_distance2(p, tri, chunk: int = 4096):
    """Squared distance from points ``p`` (P, 1 | k, 3) to triangles ``tri`` (P, k, 3, 3).

    Inside the triangle's prism: the distance to its plane; outside: the nearest of its three
    edges (clamped segment distance). Degenerate triangles reduce to their edges. Chunked
    over points to keep temporaries small.
    """
    p = np.asarray(p, dtype=np.float64)
    tri = np.asarray(tri, dtype=np.float64)
    if p.ndim == 2:  # one triangle per point
        return point_triangle_distance2(p[:, None], tri[:, None], chunk)[:, 0]
    out = np.empty(tri.shape[:2])
    for s in range(0, len(tri), chunk):
        pp, tt = p[s:s + chunk], tri[s:s + chunk]
        a, b, c = tt[:, :, 0], tt[:, :, 1], tt[:, :, 2]
        ab, ac, ap = b - a, c - a, pp - a
        n = np.cross(ab, ac)
        nn = (n * n).sum(-1)
        # barycentric coordinates of the projection
        d00 = (ab * ab).sum(-1)
        d01 = (ab * ac).sum(-1)
        d11 = (ac * ac).sum(-1)
        d20 = (ap * ab).sum(-1)
        d21 = (ap * ac).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            v = (d11 * d20 - d01 * d21) / nn
            w = (d00 * d21 - d01 * d20) / nn
            plane = (ap * n).sum(-1) ** 2 / nn
        inside = (nn > 0) & (v >= 0) & (w >= 0) & (v + w <= 1)
        best = np.full(out[s:s + chunk].shape, np.inf)
        for e0, e1 in ((a, b), (b, c), (c, a)):
            e = e1 - e0
            q = pp - e0
            ee = (e * e).sum(-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.clip(np.where(ee > 0, (q * e).sum(-1) / ee, 0.0), 0.0, 1.0)
            r = q - e * t[..., None]
            np.minimum(best, (r * r).sum(-1), out=best)
        out[s:s + chunk] = np.where(inside, plane, best)
    return out

"""Graph helpers over a mesh's faces and vertices."""

from __future__ import annotations

import numpy as np


def touching(faces: np.ndarray, vertex_mask: np.ndarray) -> np.ndarray:
    """Whether each row of ``faces`` (faces, tets) has a vertex in ``vertex_mask``: the mask at
    its corners, or'ed column by column (``vertex_mask[faces].any(axis=1)`` is the same, about
    8x slower: numpy's reduction over a short last axis)."""
    out = vertex_mask[faces[:, 0]]
    for k in range(1, faces.shape[1]):
        out |= vertex_mask[faces[:, k]]
    return out


def ring_grow(mesh, seed_faces: np.ndarray, allowed: np.ndarray, rings: int) -> np.ndarray:
    """Faces reachable from ``seed_faces`` within ``rings`` vertex-rings, restricted to ``allowed``."""
    F = mesh.faces
    sel = np.zeros(mesh.n_faces, dtype=bool)
    sel[seed_faces] = True
    sel &= allowed
    for _ in range(max(0, rings - 1)):
        vmark = np.zeros(mesh.n_vertices, dtype=bool)
        vmark[F[sel].ravel()] = True
        sel = (sel | touching(F, vmark)) & allowed
    return np.flatnonzero(sel)


def vertex_labels(mesh, labels):
    """Per-vertex label: the label covering the largest area of the faces around the vertex."""
    labels = np.asarray(labels, dtype=np.int64)
    k = max(int(labels.max()) + 1, 1) if len(labels) else 1
    acc = np.zeros((mesh.n_vertices, k + 1))
    lab = np.where(labels >= 0, labels, k)
    for c in range(3):
        np.add.at(acc, (mesh.faces[:, c], lab), mesh.face_areas + 1e-300)
    out = acc.argmax(axis=1)
    return np.where(out == k, -1, out)


def sharp_vertices(mesh, angle_deg: float) -> np.ndarray:
    """Vertices of the edges whose two faces' normals differ by more than ``angle_deg``."""
    return np.unique(mesh.edges[mesh.edge_normal_cos < np.cos(np.radians(angle_deg))].ravel())

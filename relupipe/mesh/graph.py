"""Graph helpers over a mesh's faces and vertices."""

from __future__ import annotations

import numpy as np


def ring_grow(mesh, seed_faces: np.ndarray, allowed: np.ndarray, rings: int) -> np.ndarray:
    """Faces reachable from ``seed_faces`` within ``rings`` vertex-rings, restricted to ``allowed``."""
    F = mesh.faces
    sel = np.zeros(mesh.n_faces, dtype=bool)
    sel[seed_faces] = True
    sel &= allowed
    for _ in range(max(0, rings - 1)):
        vmark = np.zeros(mesh.n_vertices, dtype=bool)
        vmark[F[sel].ravel()] = True
        sel = (sel | vmark[F].any(axis=1)) & allowed
    return np.flatnonzero(sel)


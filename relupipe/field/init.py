"""Initial fields: from a per-face labeling (face votes averaged to the vertices), the pinned
Laplace solve, and the normals dotted with the channel axes."""

from __future__ import annotations

import numpy as np


def field_from_labels(mesh, labels: np.ndarray, C: int = 6, smooth: int = 2, ties: bool = False,
                      tie_offset: float = 1e-3, feature_aware: bool = False) -> np.ndarray:
    """(N, C) vertex field whose argmax reproduces a per-face labeling.

    Votes averaged to vertices reproduce it up to half an edge; with ``ties`` every label a
    vertex touches gets +1, so the argmax boundary lies exactly on the labeling's edges.
    """
    import scipy.sparse as sp

    labels = np.asarray(labels, dtype=np.int64)
    votes = -np.ones((mesh.n_faces, C))
    votes[np.arange(mesh.n_faces), labels] = 1.0
    N = mesh.n_vertices
    w = np.repeat(mesh.face_areas, 3)
    P = sp.coo_matrix((w, (mesh.faces.ravel(), np.repeat(np.arange(mesh.n_faces), 3))),
                      shape=(N, mesh.n_faces)).tocsr()
    deg = np.asarray(P.sum(axis=1)).ravel()
    f = (P @ votes) / np.maximum(deg, 1e-300)[:, None]
    if ties:
        # +1 on each label the vertex touches (mean vote above -1), less tie_offset times the
        # share of the vertex's area that label lacks: the boundary starts within about
        # tie_offset of an edge length from the labeling's edges, never in an exact tie
        share = (f + 1.0) / 2.0
        f = np.where(share > 1e-9, 1.0 - tie_offset * (1.0 - share), -1.0)
    if smooth:
        e = mesh.edges
        w = np.ones(len(e))
        fixed = np.zeros(N, dtype=bool)
        if feature_aware:
            w = feature_weights(mesh)
            sharp = w < 0.5
            fixed[e[sharp].ravel()] = True
        A = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(N, N)).tocsr() + sp.identity(N, format="csr")
        d = np.asarray(A.sum(axis=1)).ravel()
        keep = f[fixed]
        for _ in range(smooth):
            f = (A @ f) / d[:, None]
            f[fixed] = keep
    return f


def feature_weights(mesh, sigma: float = 0.25) -> np.ndarray:
    """(E,) Evocube's neighbour weight (``graphcut.neighbour_weight``) of each edge's two faces,
    0 on open boundary edges."""
    from relupipe.polycube.graphcut import neighbour_weight

    w = neighbour_weight(mesh.edge_normal_cos, sigma)
    w[mesh.edge_faces[:, 1] < 0] = 0.0
    return w


def laplacian(mesh, weights: str = "uniform"):
    """Sparse symmetric Laplacian L = D - W of the mesh (scipy CSR)."""
    import scipy.sparse as sp

    n = mesh.n_vertices
    if weights == "uniform":
        e = mesh.edges
        w = np.ones(len(e))
    else:
        v, f = mesh.vertices, mesh.faces
        rows, cols, vals = [], [], []
        for k in range(3):  # corner k's angle is opposite edge (k+1, k+2)
            i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
            a, b = v[i] - v[o], v[j] - v[o]
            cross = np.linalg.norm(np.cross(a, b), axis=1)
            cot = np.einsum("ij,ij->i", a, b) / np.maximum(cross, 1e-300)
            rows.append(i), cols.append(j), vals.append(0.5 * np.clip(cot, 0.0, None))
        i, j, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        e = np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1)
    W = sp.coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                 np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()
    return sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W


def pinned_laplace(mesh, pins, weights: str = "uniform", regularization: float = 1e-8) -> np.ndarray:
    """Solve L F = 0 on free vertices with F = pins.values on the pins; one factorization."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    n, c = mesh.n_vertices, pins.n_channels
    L = laplacian(mesh, weights).tocsr()
    pinned = np.zeros(n, dtype=bool)
    pinned[pins.vertices] = True
    free = np.flatnonzero(~pinned)
    f = np.zeros((n, c))
    f[pins.vertices] = pins.values
    if len(free) == 0:
        return f
    Lff = L[free][:, free]
    Lfp = L[free][:, pins.vertices]
    shift = regularization * max(float(L.diagonal().mean()), 1e-300)
    A = (Lff + shift * sp.identity(len(free))).tocsc()
    f[free] = splu(A).solve(np.ascontiguousarray(-(Lfp @ pins.values)))
    return f


def normal_field(mesh, axes: np.ndarray, smooth: int = 0) -> np.ndarray:
    """(N, C) vertex normals (area-weighted face normals, ``smooth`` rounds of neighbour
    averaging) dotted with the (C, 3) channel ``axes``."""
    n = mesh.vertex_normals.copy()
    if smooth:
        import scipy.sparse as sp

        e = mesh.edges
        N = mesh.n_vertices
        A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(N, N)).tocsr()
        A = A + sp.identity(N)
        deg = np.asarray(A.sum(axis=1)).ravel()
        for _ in range(smooth):
            n = (A @ n) / deg[:, None]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n @ axes.T

"""Orientation of triangle meshes: closed components outward (cavities inward), by signed
volume and generalized winding numbers."""

from __future__ import annotations

import numpy as np


def orient_outward(vertices, faces, max_nested: int = 64):
    """Orient each closed connected component outward; return (faces, number flipped).

    A closed component nested inside an odd number of other closed components bounds a
    cavity, so its normals must point into the cavity (negative signed volume); every other
    closed component gets a positive signed volume. Nesting is decided by the generalized
    winding number of one point of the component with respect to each other one (skipped,
    all taken as outer shells, when there are more than ``max_nested`` closed components).
    Open components are left as they are.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from relupipe.mesh import Mesh

    m = Mesh(vertices, faces)
    adj = m.face_adjacency
    n = m.n_faces
    g = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(n, n))
    ncomp, comp = connected_components(g, directed=False)
    v = vertices[faces]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) / 6.0
    comp_vol = np.bincount(comp, weights=vol, minlength=ncomp)
    # a component is closed when every edge of its faces is used exactly twice
    counts = m.edge_counts[m.face_edges]  # (M, 3)
    open_face = np.any(counts != 2, axis=1)
    comp_open = np.bincount(comp, weights=open_face, minlength=ncomp) > 0
    closed = np.flatnonzero(~comp_open)
    want_positive = np.ones(ncomp, dtype=bool)
    if 1 < len(closed) <= max_nested:
        first_face = np.full(ncomp, -1)
        first_face[comp[::-1]] = np.arange(n)[::-1]
        probe = v[first_face[closed]].mean(axis=1)  # a point on each closed component
        depth = np.zeros(len(closed), dtype=int)
        for j, c in enumerate(closed):
            w = np.abs(winding_number(v[comp == c], probe))
            inside = w > 0.5
            inside[j] = False
            depth += inside
        want_positive[closed] = depth % 2 == 0
    flip_comp = np.zeros(ncomp, dtype=bool)
    flip_comp[closed] = (comp_vol[closed] > 0) != want_positive[closed]
    flip = flip_comp[comp]
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces, int(np.count_nonzero(flip))


def winding_number(tri, points):
    """Generalized winding number of closed triangles ``tri`` (F, 3, 3) at ``points`` (P, 3).

    Sum of signed solid angles / 4 pi (Van Oosterom and Strackee): +-1 inside, 0 outside.
    """

    out = np.zeros(len(points))
    for s in range(0, len(points), 16):
        for t in range(0, len(tri), 20000):
            r = tri[None, t:t + 20000] - points[s:s + 16, None, None, :]  # (P, F, 3, 3)
            a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
            la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
            det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
            den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
                   + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
            out[s:s + 16] += 2 * np.arctan2(det, den).sum(axis=1) / (4 * np.pi)
    return out

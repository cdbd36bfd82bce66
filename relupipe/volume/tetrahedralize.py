"""Tetrahedralize a closed triangle surface, keeping its boundary exactly (TetGen).

TetGen (Hang Si, AGPL-3.0; bundled by the MIT-licensed ``tetgen`` PyPI package) with
boundary preservation (``-Y``): no Steiner point on the surface, so the tet mesh's boundary
is the input triangles and its first vertices are the input vertices, in order. The volume
polycube map needs exactly that: every boundary vertex of the tets is a vertex of the cut
mesh, whose polycube position is known.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from relupipe.errors import MeshError


def tet_volumes(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Signed volumes (positive when corner 3 lies on the side of the 0-1-2 normal... see below).

    ``det[v1 - v0, v2 - v0, v3 - v0] / 6``: positive for the usual right-handed tet order.
    """
    P = V[T]
    return np.einsum("ij,ij->i", np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), P[:, 3] - P[:, 0]) / 6.0


def tet_boundary(T: np.ndarray) -> np.ndarray:
    """Triangles used by exactly one tet, oriented outward for positive tets."""
    faces = np.concatenate([T[:, [1, 2, 3]], T[:, [0, 3, 2]], T[:, [0, 1, 3]], T[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[cnt[inv.reshape(-1)] == 1]


@contextmanager
def _quiet_stdout():
    """The process's file descriptor 1 onto /dev/null for the block (C libraries' prints; C
    stdio is flushed before it comes back, so nothing buffered leaks out later). Python's own
    output is flushed first and is not affected otherwise."""
    import ctypes
    import os
    import sys

    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):  # no descriptor 1: nothing to silence
        yield
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        try:
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):
            pass
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def tetrahedralize(V: np.ndarray, F: np.ndarray, *, quality: float = 1.5, max_volume: float | None = None,
                   ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Tets (K, 4) of the closed surface (V, F), boundary kept: returns (points, tets, info).

    ``points[:len(V)]`` equals ``V``; the tets are positively oriented. ``quality`` is TetGen's
    radius-edge bound (``-q``), ``max_volume`` its volume bound (``-a``; None: none).
    """
    import os
    import tempfile

    import tetgen

    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int32)
    if len(F) < 4:
        raise MeshError("tetrahedralize needs a closed surface of at least 4 triangles")
    switches = f"pq{quality:g}Y" + (f"a{max_volume:.17g}" if max_volume else "") + "Q"
    tg = tetgen.TetGen(V, F)
    # TetGen writes tetgen-tmpfile_skipped.node/.face (the faces it could not insert) into the
    # working directory when it fails: run it in a private folder, never the user's
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="relupipe-tetgen-") as tmp:
        os.chdir(tmp)
        try:
            with _quiet_stdout():  # the wrapper prints "parsing switches", "success" whatever the Q switch says
                nodes, elems, *_ = tg.tetrahedralize(switches=switches)
        except RuntimeError as exc:  # TetGen's self-intersection and other input errors
            raise MeshError(f"TetGen failed on the surface ({switches}): {' '.join(str(exc).split())}") from exc
        finally:
            os.chdir(cwd)
    nodes = np.asarray(nodes, dtype=np.float64)
    T = np.asarray(elems, dtype=np.int64)[:, :4]
    if len(T) == 0:
        raise MeshError("TetGen produced no tetrahedra (is the surface closed?)")
    if len(nodes) < len(V) or not np.array_equal(nodes[: len(V)], V):
        raise MeshError("TetGen did not keep the surface vertices first and in order")
    vol = tet_volumes(nodes, T)
    if np.sum(vol < 0) > len(T) // 2:
        T = T[:, [0, 2, 1, 3]]
        vol = -vol
    bnd = tet_boundary(T)
    info = {"tets": int(len(T)), "points": int(len(nodes)), "steiner_interior": int(len(nodes) - len(V)),
            "boundary_faces": int(len(bnd)), "surface_faces": int(len(F)),
            "boundary_kept": bool(len(bnd) == len(F) and bnd.max() < len(V)),
            "min_volume": float(vol.min()), "switches": switches}
    return nodes, T, info


_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def split_boundary_edges(P: np.ndarray, T: np.ndarray, n_boundary: int, *, max_rounds: int = 20,
                         ) -> tuple[np.ndarray, np.ndarray, int]:
    """Split every interior edge joining two boundary vertices (index < ``n_boundary``) at its
    midpoint, so that every tet has an interior vertex or a boundary face.

    With the boundary fixed by the surface polycube, a tet whose four corners are all on the
    boundary but not on one boundary face cannot move, and an interior edge between two
    boundary vertices ties two places of the polycube surface together; either may force an
    inverted tet. Each round splits a set of such edges no two of which share a tet (each tet
    on a split edge becomes two, orientation kept); returns (P, T, number of splits).
    """
    bnd_edges = tet_boundary(T)
    bkeys = np.unique(np.sort(np.concatenate([bnd_edges[:, [0, 1]], bnd_edges[:, [1, 2]],
                                              bnd_edges[:, [2, 0]]]), axis=1), axis=0)
    n_split = 0
    for _ in range(max_rounds):
        n = len(P)
        E = np.sort(T[:, _TET_EDGES], axis=2)  # (K, 6, 2)
        cand = (E[:, :, 0] < n_boundary) & (E[:, :, 1] < n_boundary)
        if not cand.any():
            break
        key = E[:, :, 0].astype(np.int64) * n + E[:, :, 1]
        bkey = bkeys[:, 0] * n + bkeys[:, 1]
        cand &= ~np.isin(key, bkey)
        if not cand.any():
            break
        # greedy: edges in order of key; take an edge if none of its tets is already taken
        tk, ek = np.nonzero(cand)
        ckeys = key[tk, ek]
        ukeys, inv = np.unique(ckeys, return_inverse=True)
        order = np.argsort(inv, kind="stable")
        starts = np.searchsorted(inv[order], np.arange(len(ukeys)))
        ends = np.append(starts[1:], len(order))
        used = np.zeros(len(T), bool)
        chosen = []
        for u in range(len(ukeys)):
            tets = tk[order[starts[u]:ends[u]]]
            if used[tets].any():
                continue
            used[tets] = True
            chosen.append(u)
        chosen = np.asarray(chosen, dtype=np.int64)
        a, b = ukeys[chosen] // n, ukeys[chosen] % n
        mids = n + np.arange(len(chosen))
        P = np.concatenate([P, 0.5 * (P[a] + P[b])])
        # every tet on a chosen edge: replace a by m in one copy, b by m in the other
        edge_of = {int(k): i for i, k in enumerate(ukeys[chosen])}
        split_tets, split_edge = [], []
        sel = np.isin(ckeys, ukeys[chosen])
        for t, k in zip(tk[sel], ckeys[sel]):
            split_tets.append(t)
            split_edge.append(edge_of[int(k)])
        split_tets = np.asarray(split_tets, dtype=np.int64)
        split_edge = np.asarray(split_edge, dtype=np.int64)
        T1 = T[split_tets].copy()
        T2 = T[split_tets].copy()
        m = mids[split_edge]
        T1[T1 == a[split_edge][:, None]] = np.broadcast_to(m[:, None], T1.shape)[T1 == a[split_edge][:, None]]
        T2[T2 == b[split_edge][:, None]] = np.broadcast_to(m[:, None], T2.shape)[T2 == b[split_edge][:, None]]
        keep = np.ones(len(T), bool)
        keep[split_tets] = False
        T = np.concatenate([T[keep], T1, T2])
        n_split += len(chosen)
    return P, T, n_split

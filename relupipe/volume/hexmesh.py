"""All-hex mesh from a volumetric polycube map: quantize the charts, fill the integer grid,
map it back, project onto the surface, smooth without inverting.

Steps (``hex_mesh``):

1. the cell size ``h`` (polycube units) comes from a target hex count or a fraction of the
   polycube's bbox diagonal;
2. every chart is flat along its label's axis at height ``z_c``; integer heights ``q_c``
   minimize ``sum area_c |q_c h - z_c|`` (``scipy.optimize.milp``) under: along each axis the
   order of the chart planes is kept (``z_a < z_b -> q_a <= q_b``, equal planes stay equal),
   and for every chart and every other axis, the charts of that axis around it stay at least
   one cell apart (each chart keeps at least one cell of extent);
3. the monotone piecewise-linear map of each axis through (z_c, q_c h) takes the polycube
   onto the quantized one (every chart plane onto its integer plane); its inverse takes the
   integer grid back into the polycube, point by point, so no tet of the volume map is
   deformed and none can invert (a slab whose two planes quantize to one goes to its middle);
4. the integer grid cells whose centres, mapped back, lie in the polycube's tets are the
   hexes; every grid vertex, mapped back, is located in a tet (cKDTree on tet centroids +
   barycentric test) and goes to the input by the same barycentric coordinates of the tet's
   input corners; boundary vertices lie on boundary tet faces, which are input surface triangles;
5. boundary hex vertices are projected onto the input surface; where a hex corner is then
   inverted (the map's distortion at the cell's scale, or the projection), the foldover-free
   energy of the hexes' corner tets untangles them (the interior first, then boundary
   vertices sliding in their tangent plane, feature ones kept); then vertices are smoothed
   (Laplacian; boundary ones tangentially and reprojected, feature ones, on two or three
   planes, kept), a move being undone on every hex whose scaled Jacobian it lowers below its
   previous value and below ``keep_above``, so no hex gets inverted;
6. padding (``pad_grid``): where the grid alone keeps inverted hexes (corners whose four
   vertices are all on the boundary, which the surface can fold), a layer of hexes between
   the grid and the surface gives every corner an inner vertex, and steps 4-5 run again;
   hexes still inverted then are opened, once, on the grid kept, with every vertex free, the
   boundary anchored to the surface, pulled back towards it under the barrier
   (``open_folds``) and moved the rest of the way as far as its hexes allow
   (``snap_to_surface``); a hex left nearly flat gets a barrier solve over the interior
   (``improve_quality``);
7. fidelity (``hex_mesh_to_tolerance``): while the hex boundary misses the surface by more
   than the targets (distance, volume), the extraction is redone with curved charts keeping
   more cells across them (``chart_min_cells``: a chart's bulge over one cell within a
   tolerance of the diagonal, each tolerance in turn), so a thin curved wall (a tube) gets
   cells around it without a smaller cell everywhere; then with more cells across the charts
   whose part of the surface is measured farthest from the hex boundary (``cells_for_error``:
   a chord over ``n`` cells is off by ``1 / n^2``), where the map shrinks a part; every try
   that misses is first fitted (``fit_to_surface``): its boundary vertices leave the surface
   where the hex boundary cuts across it (a bulge between vertices, a tip none reaches), by a
   weighted least squares of both directions' distances, so a bump's chord goes to about half
   its height; kept when nearer.

Hex corner order is VTK's (and Medit's): bottom 0-1-2-3 counter-clockwise seen from the
top, top 4-5-6-7 above them; a positive hex has positive corner Jacobians.
"""

from __future__ import annotations

import time

import numpy as np

from relupipe.errors import MeshError

#: corner -> its three edge neighbours, in right-handed order (VTK hexahedron)
HEX_CORNER_NEIGHBOURS = np.array([[1, 3, 4], [2, 0, 5], [3, 1, 6], [0, 2, 7],
                                  [7, 5, 0], [4, 6, 1], [5, 7, 2], [6, 4, 3]])
#: the six quad faces of a VTK hexahedron, outward
HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
HEX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                      [0, 4], [1, 5], [2, 6], [3, 7]])


# ----------------------------------------------------------------------------------------------
# hex quality
# ----------------------------------------------------------------------------------------------
class SameGrid(MeshError):
    """:func:`hex_mesh` would build the grid of a try before (``known_grids``)."""


def corner_jacobians(V: np.ndarray, H: np.ndarray, scaled: bool = True) -> np.ndarray:
    """(K, 8) corner Jacobian determinants of hexes ``H`` (edges normalized when ``scaled``)."""
    P = V[H]  # (K, 8, 3)
    nb = P[:, HEX_CORNER_NEIGHBOURS] - P[:, :, None, :]  # (K, 8, 3, 3): edge vectors
    if scaled:
        nb = nb / np.maximum(np.linalg.norm(nb, axis=3, keepdims=True), 1e-300)
    a, b, c = nb[..., 0, :], nb[..., 1, :], nb[..., 2, :]
    return np.einsum("kci,kci->kc", np.cross(a, b), c)


def scaled_jacobian(V: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Per-hex scaled Jacobian: the smallest normalized corner Jacobian (1 = cube, <= 0 inverted)."""
    if len(H) == 0:
        return np.zeros(0)
    return corner_jacobians(V, H).min(axis=1)


def hex_corner_tets(H: np.ndarray) -> np.ndarray:
    """(8 K, 4) tets (corner, its three edge neighbours) of the hexes: positive exactly where
    the corner Jacobian is."""
    return np.concatenate([np.column_stack([H[:, c], H[:, HEX_CORNER_NEIGHBOURS[c]]]) for c in range(8)])


def untangle_hexes(V: np.ndarray, H: np.ndarray, reference: np.ndarray, free: np.ndarray, *,
                   max_outer: int = 20, normals: np.ndarray | None = None, anchor=None,
                   final_iterations: int = 0, stall: int = 8, log=None):
    """Hex vertices with every corner Jacobian positive where the foldover-free energy of the
    corner tets (:mod:`relupipe.volume.volume_map`, reference: the same hexes at ``reference``,
    e.g. the integer grid) can get there moving only the ``free`` (mask) vertices. ``anchor``
    (vertices, targets, weight): those vertices are pulled towards their targets instead of
    held there; ``final_iterations``: a barrier solve once untangled (lower distortion, no
    corner inverted); ``stall``: epsilon steps with no fewer inverted corners before giving
    up. Returns (V, info)."""
    from .tetrahedralize import tet_volumes
    from .volume_map import reference_gradients, untangle_local

    T = hex_corner_tets(H)
    # corners flat in the reference (a padded vertex where the grid's boundary touches itself
    # has no inward direction) have no shape to restore: left out
    v_ref = tet_volumes(reference, T)
    T = T[v_ref > 1e-9 * np.abs(v_ref).max()]
    vol = float(tet_volumes(V, T).sum())
    vol_ref = float(tet_volumes(reference, T).sum())
    scale = np.cbrt(vol / vol_ref) if vol > 0 and vol_ref > 0 else 1.0
    G, w = reference_gradients(reference, T, scale)
    if normals is None:
        V, info = untangle_local(V, T, G, w, free, max_outer=max_outer, final_iterations=final_iterations,
                                 anchor=anchor, stall=stall, log=log)
        return V, {"outer": info["outer"]}
    # vertices with a normal slide in their tangent plane, the others move freely
    from scipy.sparse import coo_matrix

    from .volume_map import untangle

    idx = np.flatnonzero(free)
    nrm = normals[idx]
    has = np.linalg.norm(nrm, axis=1) > 0
    a = np.where(np.abs(nrm[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(nrm, a)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    v = np.cross(nrm, u)
    ncol = np.where(has, 2, 3)
    off = np.concatenate([[0], np.cumsum(ncol)[:-1]])
    D = np.where(has[:, None, None], np.stack([u, v, np.zeros_like(u)], 1), np.eye(3)[None])  # (k, col, xyz)
    k, j, i = np.nonzero(np.broadcast_to((np.arange(3)[None, :] < ncol[:, None])[:, :, None], D.shape))
    basis = coo_matrix((D[k, j, i], (3 * k + i, off[k] + j)), shape=(3 * len(idx), int(ncol.sum()))).tocsr()
    V, info = untangle(V, T, G, w, idx, max_outer=max_outer, final_iterations=0, basis=basis, stall=stall, log=log)
    return V, {"outer": info["outer"]}


def hex_boundary_quads(H: np.ndarray, owners: bool = False):
    """Quads used by one hex only, outward for positive hexes (and, with ``owners``, the index
    of the hex each belongs to)."""
    Q = H[:, HEX_FACES].reshape(-1, 4)
    key = np.sort(Q, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = cnt[inv.reshape(-1)] == 1
    if owners:
        return Q[once], np.flatnonzero(once) // len(HEX_FACES)
    return Q[once]


def quads_volume(V: np.ndarray, Q: np.ndarray) -> float:
    """Volume enclosed by outward quads (each split into two triangles)."""
    tris = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    p = V[tris]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


# ----------------------------------------------------------------------------------------------
# closest points on a triangle surface
# ----------------------------------------------------------------------------------------------
def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points of ``p`` on triangles (a, b, c), row by row (Ericson, vectorized)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[:, None] + ac * w[:, None]
        # edge regions
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = (a + ab * t_ab[:, None])[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = (a + ac * t_ac[:, None])[m]
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = (b + (c - b) * t_bc[:, None])[m]
    # vertex regions
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = a[bad]
    return out


class SurfaceProjector:
    """Closest points on a triangle mesh: candidates from a cKDTree of triangle centroids and
    vertices, exact point-triangle distances among them."""

    def __init__(self, V: np.ndarray, F: np.ndarray, k: int = 12) -> None:
        from scipy.spatial import cKDTree

        self.V, self.F, self.k = np.asarray(V, float), np.asarray(F, np.int64), k
        P = self.V[self.F]
        self.centroid_tree = cKDTree(P.mean(axis=1))
        # vertex -> one incident face, so a query near a vertex of a fan of slivers finds it
        self.vertex_face = np.zeros(len(self.V), np.int64)
        self.vertex_face[self.F.ravel()] = np.repeat(np.arange(len(self.F)), 3)
        self.vertex_tree = cKDTree(self.V)
        self.radius = float(np.linalg.norm(P - P.mean(axis=1, keepdims=True), axis=2).max())

    def project(self, X: np.ndarray, faces: bool = False):
        """(closest points, distances) of the rows of ``X``; with ``faces``, also the index of
        the triangle each closest point lies on."""
        X = np.asarray(X, float)
        if len(X) == 0:
            return (X.copy(), np.zeros(0)) + ((np.zeros(0, np.int64),) if faces else ())
        k = min(self.k, len(self.F))
        _, fi = self.centroid_tree.query(X, k=k)
        fi = fi.reshape(len(X), -1)
        _, vi = self.vertex_tree.query(X, k=min(4, len(self.V)))
        vi = vi.reshape(len(X), -1)
        cand = np.concatenate([fi, self.vertex_face[vi]], axis=1)
        n, m = cand.shape
        p = np.repeat(X, m, axis=0)
        tri = self.F[cand.ravel()]
        q = closest_on_triangles(p, self.V[tri[:, 0]], self.V[tri[:, 1]], self.V[tri[:, 2]])
        d = np.linalg.norm(q - p, axis=1).reshape(n, m)
        best = np.argmin(d, axis=1)
        out = q.reshape(n, m, 3)[np.arange(n), best], d[np.arange(n), best]
        return out + (cand[np.arange(n), best],) if faces else out


# ----------------------------------------------------------------------------------------------
# quantization
# ----------------------------------------------------------------------------------------------
def chart_planes(V: np.ndarray, F: np.ndarray, labels: np.ndarray, charts: np.ndarray):
    """Per chart: axis, height (mean coordinate of its vertices along the axis), area, and the
    set of neighbouring charts (sharing a surface edge)."""
    n = int(charts.max()) + 1
    axis = np.zeros(n, np.int64)
    axis[charts] = labels // 2
    coord = V[F, axis[charts][:, None]].mean(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    z = np.bincount(charts, weights=coord * np.maximum(area, 1e-300), minlength=n) / np.maximum(
        np.bincount(charts, weights=np.maximum(area, 1e-300), minlength=n), 1e-300)
    A = np.bincount(charts, weights=area, minlength=n)
    # chart adjacency from shared edges
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fc = np.tile(charts, 3)
    key = np.sort(E, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks, cs = key[order], fc[order]
    same = np.all(ks[1:] == ks[:-1], axis=1) & (cs[1:] != cs[:-1])
    pairs = np.unique(np.sort(np.stack([cs[:-1][same], cs[1:][same]], axis=1), axis=1), axis=0)
    nbrs = [set() for _ in range(n)]
    for a, b in pairs:
        nbrs[a].add(int(b))
        nbrs[b].add(int(a))
    return axis, z, A, nbrs


def chart_min_cells(P: np.ndarray, X: np.ndarray, F: np.ndarray, labels: np.ndarray, charts: np.ndarray,
                    tolerance: float, max_cells: int = 16) -> np.ndarray:
    """(charts, 3) cells each chart needs across it along each axis so that its curvature is
    resolved: a chart whose normals turn by ``theta`` along axis ``e`` over a length ``L`` bulges
    by ``S = L theta / 8`` from its chord (a circular arc), and ``n`` cells leave ``S / n^2``;
    ``n`` is the least with ``S / n^2 <= tolerance`` x the diagonal (1 along the chart's own
    axis and for flat charts, at most ``max_cells``).

    ``P``: the surface's vertices, ``X``: their polycube positions (faces ``F``). ``theta`` is
    the range (5th to 95th area percentile) of the normals' angle in the plane of the chart's
    axis and ``e``; ``L`` the chart's polycube extent along ``e`` times the chart's scale (the
    square root of its area over its polycube area)."""
    n = int(charts.max()) + 1
    nrm = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    area = 0.5 * np.linalg.norm(nrm, axis=1)
    nrm = nrm / np.maximum(2 * area, 1e-300)[:, None]
    area_pc = 0.5 * np.linalg.norm(np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]), axis=1)
    scale = np.sqrt(np.bincount(charts, weights=area, minlength=n)
                    / np.maximum(np.bincount(charts, weights=area_pc, minlength=n), 1e-300))
    d = labels // 2
    sign = np.where(labels % 2 == 0, 1.0, -1.0)
    along = sign * nrm[np.arange(len(F)), d]
    w = np.maximum(area, 1e-300)
    diag = float(np.linalg.norm(P.max(0) - P.min(0))) or 1.0
    need = np.ones((n, 3), np.int64)
    for e in range(3):
        m = d != e
        if not m.any():
            continue
        ang = np.arctan2(nrm[m, e], along[m])
        c, wm = charts[m], w[m]
        o = np.lexsort((ang, c))
        c, ang, wm = c[o], ang[o], wm[o]
        cum = np.cumsum(wm)
        start = np.searchsorted(c, np.arange(n))
        end = np.searchsorted(c, np.arange(n), side="right")
        has = end > start
        base = np.where(start > 0, cum[np.maximum(start - 1, 0)], 0.0)
        tot = np.where(has, cum[np.maximum(end - 1, 0)] - base, 0.0)
        # per chart: the angles at 5% and 95% of its area
        lo_i = np.searchsorted(cum, base + 0.05 * tot)
        hi_i = np.searchsorted(cum, base + 0.95 * tot)
        lo_i = np.clip(lo_i, start, np.maximum(end - 1, start))
        hi_i = np.clip(hi_i, start, np.maximum(end - 1, start))
        theta = np.where(has, np.clip(ang[np.minimum(hi_i, len(ang) - 1)] - ang[np.minimum(lo_i, len(ang) - 1)], 0, np.pi), 0.0)
        # polycube extent of each chart along e
        xe = X[F[m], e]
        cf = charts[m]
        ext = np.zeros(n)
        lo = np.full(n, np.inf)
        hi = np.full(n, -np.inf)
        np.minimum.at(lo, cf, xe.min(axis=1))
        np.maximum.at(hi, cf, xe.max(axis=1))
        ext[has] = (hi - lo)[has]
        bulge = ext * scale * theta / 8.0
        k = np.ceil(np.sqrt(bulge / (tolerance * diag)) - 1e-9)
        need[:, e] = np.clip(np.where(has, k, 1), 1, max_cells).astype(np.int64)
    return need


def quantize_planes(axis: np.ndarray, z: np.ndarray, area: np.ndarray, nbrs: list[set[int]], h: float,
                    *, min_cells: np.ndarray | None = None, tol: float = 1e-6,
                    time_limit: float = 20.0) -> tuple[np.ndarray, dict]:
    """Integer heights ``q`` (in cells of size ``h``) of the chart planes (module docstring);
    ``min_cells`` (charts, 3): cells each chart keeps between its outermost neighbours along
    each other axis (default 1)."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_matrix

    n = len(z)
    rows, cols, vals, lo = [], [], [], []

    def add(i, j, lb, r):  # q_j - q_i >= lb
        rows.extend([r, r])
        cols.extend([j, i])
        vals.extend([1.0, -1.0])
        lo.append(lb)

    r = 0
    eq_pairs = []
    scale = tol * max(float(np.ptp(z)) if n else 1.0, h)
    for d in range(3):
        idx = np.flatnonzero(axis == d)
        idx = idx[np.argsort(z[idx], kind="stable")]
        for a, b in zip(idx[:-1], idx[1:]):
            if z[b] - z[a] <= scale:
                eq_pairs.append((a, b))
            else:
                add(a, b, 0.0, r)
                r += 1
    extent = {}  # (a, b) -> cells at least between the planes a < b
    for c in range(n):
        for d in range(3):
            if d == axis[c]:
                continue
            around = sorted((z[o], o) for o in nbrs[c] if axis[o] == d)
            for (za, a), (zb, b) in zip(around[:-1], around[1:]):
                if zb - za > scale:
                    extent[a, b] = max(extent.get((a, b), 1), 1)
            if min_cells is not None and len(around) > 1 and around[-1][0] - around[0][0] > scale:
                a, b = around[0][1], around[-1][1]
                extent[a, b] = max(extent.get((a, b), 1), int(min_cells[c, d]))
    for (a, b), k in extent.items():
        add(a, b, float(k), r)
        r += 1
    n_ineq = r
    up = [np.inf] * n_ineq
    for a, b in eq_pairs:
        add(a, b, 0.0, r)
        up.append(0.0)
        r += 1
    # variables: q (n, integer), t (n, continuous) with t >= |q h - z|
    for c in range(n):
        rows.extend([r, r]); cols.extend([n + c, c]); vals.extend([1.0, -h]); lo.append(-z[c]); up.append(np.inf); r += 1
        rows.extend([r, r]); cols.extend([n + c, c]); vals.extend([1.0, h]); lo.append(z[c]); up.append(np.inf); r += 1
    Amat = coo_matrix((vals, (rows, cols)), shape=(r, 2 * n)).tocsr()
    c_obj = np.concatenate([np.zeros(n), area / max(area.sum(), 1e-300)])
    q0 = np.round(z / h)
    span = n + 2 + sum(extent.values())
    bounds = Bounds(np.concatenate([q0 - span, np.zeros(n)]), np.concatenate([q0 + span, np.full(n, np.inf)]))
    res = milp(c_obj, constraints=LinearConstraint(Amat, np.asarray(lo, float), np.asarray(up, float)),
               integrality=np.concatenate([np.ones(n), np.zeros(n)]), bounds=bounds,
               options={"time_limit": time_limit})
    if res.x is None:
        raise MeshError(f"chart quantization found no integer solution ({res.message})")
    q = np.round(res.x[:n]).astype(np.int64)
    return q, {"charts": int(n), "extent_constraints": len(extent), "order_constraints": n_ineq - len(extent),
               "max_shift": float(np.max(np.abs(q * h - z))) if n else 0.0, "status": int(res.status)}


def axis_maps(axis: np.ndarray, z: np.ndarray, q: np.ndarray, h: float):
    """Per axis, the knots (x, y) of the monotone piecewise-linear map z_c -> q_c h."""
    maps = []
    for d in range(3):
        idx = np.flatnonzero(axis == d)
        if len(idx) == 0:
            maps.append((np.array([0.0]), np.array([0.0])))
            continue
        zs, ys = z[idx], q[idx] * h
        o = np.argsort(zs, kind="stable")
        zs, ys = zs[o], ys[o]
        # merge equal heights (they have equal q)
        keep = np.ones(len(zs), bool)
        keep[1:] = np.diff(zs) > 0
        maps.append((zs[keep], ys[keep]))
    return maps


def invert_axis_maps(Y: np.ndarray, maps) -> np.ndarray:
    """Inverse of :func:`apply_axis_maps`: a point at a knot's height goes to the middle of the
    heights mapped there (one, unless planes were merged), between knots linearly."""
    X = np.empty_like(Y)
    for d, (xs, ys) in enumerate(maps):
        y = Y[:, d]
        u, first = np.unique(ys, return_index=True)
        last = np.append(first[1:], len(ys)) - 1
        lo_x, hi_x = xs[first], xs[last]
        j = np.clip(np.searchsorted(u, y, side="right") - 1, 0, len(u) - 1)
        nxt = np.minimum(j + 1, len(u) - 1)
        gap = u[nxt] - u[j]
        t = np.divide(y - u[j], gap, out=np.zeros_like(y), where=gap > 0)
        x = hi_x[j] + t * (lo_x[nxt] - hi_x[j])
        x = np.where(y == u[j], 0.5 * (lo_x[j] + hi_x[j]), x)
        x = np.where(y < u[0], lo_x[0] + (y - u[0]), x)
        x = np.where(y > u[-1], hi_x[-1] + (y - u[-1]), x)
        X[:, d] = x
    return X


def apply_axis_maps(X: np.ndarray, maps) -> np.ndarray:
    Y = np.empty_like(X)
    for d, (xs, ys) in enumerate(maps):
        x = X[:, d]
        y = np.interp(x, xs, ys)
        # beyond the end planes: slope 1
        y = np.where(x < xs[0], ys[0] + (x - xs[0]), y)
        y = np.where(x > xs[-1], ys[-1] + (x - xs[-1]), y)
        Y[:, d] = y
    return Y


# ----------------------------------------------------------------------------------------------
# point location
# ----------------------------------------------------------------------------------------------
def locate(points: np.ndarray, X: np.ndarray, T: np.ndarray, *, k: int = 24, tol: float = 1e-7):
    """Tet and barycentric coordinates of every point in the tet mesh (X, T).

    Returns (tet, bary (n, 4), inside): the tet with the largest smallest barycentric
    coordinate among the ``k`` (then 8 k) nearest by centroid; ``inside`` when that
    coordinate is >= -tol. Barycentrics are clamped to >= 0 and renormalized.
    """
    from scipy.spatial import cKDTree

    P = X[T]
    E = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=2)
    det = np.linalg.det(E)
    ok = det > 1e-14 * np.abs(det).max()
    Einv = np.zeros_like(E)
    Einv[ok] = np.linalg.inv(E[ok])
    tree = cKDTree(P.mean(axis=1))
    n = len(points)
    best_t = np.zeros(n, np.int64)
    best_b = np.zeros((n, 4))
    best_m = np.full(n, -np.inf)
    todo = np.arange(n)
    for kk in (k, 8 * k):
        if len(todo) == 0:
            break
        kk = min(kk, len(T))
        _, cand = tree.query(points[todo], k=kk)
        cand = cand.reshape(len(todo), -1)
        rel = points[todo][:, None, :] - P[cand, 0]  # (n, kk, 3)
        l123 = np.einsum("nkij,nkj->nki", Einv[cand], rel)
        bary = np.concatenate([1.0 - l123.sum(axis=2, keepdims=True), l123], axis=2)
        mins = np.where(ok[cand], bary.min(axis=2), -np.inf)
        j = np.argmax(mins, axis=1)
        r = np.arange(len(todo))
        better = mins[r, j] > best_m[todo]
        sel = todo[better]
        best_m[sel] = mins[r, j][better]
        best_t[sel] = cand[r, j][better]
        best_b[sel] = bary[r, j][better]
        todo = todo[best_m[todo] < -tol]
    inside = best_m >= -tol
    b = np.clip(best_b, 0.0, None)
    b /= np.maximum(b.sum(axis=1, keepdims=True), 1e-300)
    return best_t, b, inside


# ----------------------------------------------------------------------------------------------
# smoothing
# ----------------------------------------------------------------------------------------------
def smooth_hexes(V, H, movable, boundary, projector, *, iterations=20, step=0.5, keep_above=0.5):
    """Laplacian smoothing with rollback: no hex's scaled Jacobian drops below both its
    previous value and ``keep_above`` (so none gets inverted). Boundary vertices move along
    their boundary neighbours and are projected back; ``movable`` False ones stay."""
    from scipy.sparse import coo_matrix

    n = len(V)
    Eh = np.unique(np.sort(H[:, HEX_EDGES].reshape(-1, 2), axis=1), axis=0)
    Qb = hex_boundary_quads(H)
    Eb = np.unique(np.sort(np.concatenate([Qb[:, [0, 1]], Qb[:, [1, 2]], Qb[:, [2, 3]], Qb[:, [3, 0]]]), axis=1), axis=0)
    # interior vertices average over all hex edges; boundary ones over boundary edges
    def adjacency(E):
        A = coo_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)).tocsr()
        deg = np.asarray(A.sum(axis=1)).ravel()
        return A, deg
    Ai, di = adjacency(Eh)
    Ab, db = adjacency(Eb)
    q = scaled_jacobian(V, H)
    accepted = 0
    for _ in range(iterations):
        target = np.where(boundary[:, None], (Ab @ V) / np.maximum(db, 1)[:, None], (Ai @ V) / np.maximum(di, 1)[:, None])
        Vn = V.copy()
        mv = movable & ((boundary & (db > 0)) | (~boundary & (di > 0)))
        Vn[mv] = V[mv] + step * (target[mv] - V[mv])
        bm = mv & boundary
        if bm.any() and projector is not None:
            Vn[bm] = projector.project(Vn[bm])[0]
        moved = mv.copy()
        for _r in range(20):
            qn = scaled_jacobian(Vn, H)
            worse = (qn < q) & (qn < keep_above)
            if not worse.any():
                break
            back = np.zeros(n, bool)
            back[H[worse].ravel()] = True  # every corner of a hex made worse goes back
            back &= moved
            if not back.any():
                break
            Vn[back] = V[back]
            moved &= ~back
        qn = scaled_jacobian(Vn, H)
        if np.min(qn) < min(np.min(q), keep_above) - 1e-12:
            break
        accepted += int(moved.sum())
        V, q = Vn, qn
    return V, {"smoothing_iterations": iterations, "vertex_moves": accepted}


# ----------------------------------------------------------------------------------------------
# the whole extraction
# ----------------------------------------------------------------------------------------------
def hex_mesh(P: np.ndarray, T: np.ndarray, X: np.ndarray, n_boundary: int, F: np.ndarray, labels: np.ndarray,
             charts: np.ndarray, surface_V: np.ndarray, surface_F: np.ndarray, *, size: float = 0.04,
             cells: int = 0, min_cells: np.ndarray | None = None, padding: str = "auto", smooth_iterations: int = 20,
             keep_above: float = 0.5, anchor_weight: float = 100.0, projector: "SurfaceProjector | None" = None,
             known_grids: list | None = None, log=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Hex mesh (vertices, hexes) of the tet mesh (P, T) with polycube positions X.

    ``F``, ``labels``, ``charts``: the cut surface (its vertices are X[:n_boundary]);
    ``surface_V``, ``surface_F``: the surface to project onto and measure against.
    ``cells`` > 0: aim at that many hexes; else the cell is ``size`` x the polycube diagonal.
    ``min_cells`` (charts, 3): cells each chart keeps across it along each axis (:func:`cells_for_error`).
    ``padding``: a layer of hexes between the grid and the surface (:func:`pad_grid`):
    "always", "never", or "auto" (when the grid alone keeps inverted hexes, kept if it has fewer).
    ``anchor_weight``: of :func:`open_folds`, the last resort for hexes still inverted (0: none).
    ``projector``: the :class:`SurfaceProjector` of the surface, when the caller has it.
    ``known_grids``: integer chart heights of meshes made before; quantizing to one of them
    raises :class:`SameGrid` (the same grid gives the same mesh), else this one is appended.
    """
    times = {}
    t0 = time.perf_counter()
    Xb = X[:n_boundary]
    h, diag_pc, axis, z, q, qinfo = quantized_planes(T, X, n_boundary, F, labels, charts, size=size, cells=cells,
                                                     min_cells=min_cells)
    if known_grids is not None:
        if any(np.array_equal(q, g) for g in known_grids):
            raise SameGrid("the chart planes quantize as in a try before")
        known_grids.append(q)
    maps = axis_maps(axis, z, q, h)
    Xq = apply_axis_maps(Xb, maps)  # the quantized polycube's surface: its extent, its charts' cells
    times["quantize_s"] = time.perf_counter() - t0
    # the grid
    t1 = time.perf_counter()
    lo = np.floor(Xq.min(0) / h + 1e-9).astype(np.int64)
    hi = np.ceil(Xq.max(0) / h - 1e-9).astype(np.int64)
    dims = hi - lo  # cells per axis
    if np.prod(dims) > 5_000_000:
        raise MeshError(f"the grid has {int(np.prod(dims))} cells: use a larger cell size")
    ii, jj, kk = np.meshgrid(*[np.arange(d) for d in dims], indexing="ij")
    cidx = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    centres = (cidx + lo + 0.5) * h
    _, _, inside = locate(invert_axis_maps(centres, maps), X, T)
    cidx = cidx[inside]
    if len(cidx) == 0:
        raise MeshError("no grid cell lies inside the polycube: use a smaller cell size")
    corner_off = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
    corners = (cidx[:, None, :] + corner_off[None]).reshape(-1, 3)
    nd = dims + 1
    lin = (corners[:, 0] * nd[1] + corners[:, 1]) * nd[2] + corners[:, 2]
    ulin, inv = np.unique(lin, return_inverse=True)
    H = inv.reshape(-1, 8).astype(np.int64)
    gp = np.stack([ulin // (nd[1] * nd[2]), (ulin // nd[2]) % nd[1], ulin % nd[2]], axis=1)
    times["grid_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    proj = projector if projector is not None else SurfaceProjector(surface_V, surface_F)

    def fit(ref, H):
        """The grid (positions ``ref`` in cells, hexes ``H``) mapped back, its boundary projected,
        inverted corners untangled with the boundary on the surface."""
        tet, bary, ok = locate(invert_axis_maps((ref + lo) * h, maps), X, T)
        V = np.einsum("nk,nkd->nd", bary, P[T[tet]])
        V, boundary, feature, untangled = project_onto_surface(V, H, ref, proj, log)
        return V, H, boundary, feature, {"unlocated_vertices": int(np.sum(~ok)), "untangle": untangled}

    ref = gp.astype(float)
    if padding == "always":
        ref, H = pad_grid(ref, H)
    V, H, boundary, feature, finfo = fit(ref, H)
    finfo["padded"] = padding == "always"
    inverted = int(np.sum(scaled_jacobian(V, H) <= 0))
    if padding == "auto" and inverted:
        # hexes with all their corners on the boundary cannot be opened on the surface: a layer
        # of hexes between the grid and the surface gives every corner an inner vertex to move
        ref_p, H_p = pad_grid(ref, H)
        fitted = fit(ref_p, H_p)
        inv_p = int(np.sum(scaled_jacobian(fitted[0], fitted[1]) <= 0))
        finfo["padding"] = {"inverted_without": inverted, "inverted_with": inv_p}
        if inv_p < inverted:
            V, H, boundary, feature, pinfo = fitted
            ref = ref_p
            finfo.update(pinfo, padded=True)
    # once, on the grid kept: the anchored pass where hexes are still inverted (it lets the
    # boundary leave the surface a little), then the quality pass
    V, tail = open_and_improve(V, H, ref, boundary, proj, anchor_weight, log=log)
    finfo["untangle"].update(tail)
    sj0 = scaled_jacobian(V, H)
    times["fit_s"] = time.perf_counter() - t2  # mapped back, projected, untangled
    t2 = time.perf_counter()
    V, sinfo = smooth_hexes(V, H, ~feature, boundary, proj, iterations=smooth_iterations, keep_above=keep_above)
    times["smooth_s"] = time.perf_counter() - t2
    sj = scaled_jacobian(V, H)
    info = {"cell_size": float(h), "cell_size_rel": float(h / diag_pc) if diag_pc else float("nan"),
            "grid": [int(x) for x in dims], "quantization": qinfo, **finfo,
            "chart_cells": chart_cells(Xq, F, charts, h), "reference": ref,
            "scaled_jacobian_min_before_smoothing": float(sj0.min()),
            **sinfo, **{k: round(v, 3) for k, v in times.items()}}
    return V, H, info


def quantized_planes(T, X, n_boundary, F, labels, charts, *, size: float = 0.04, cells: int = 0,
                     min_cells: np.ndarray | None = None):
    """The cell size and the chart planes' integer heights :func:`hex_mesh` starts from:
    (h, polycube diagonal, chart axes, heights, integer heights, quantization info). Two
    calls with the same integer heights give the same grid, hence the same hex mesh."""
    from .tetrahedralize import tet_volumes

    Xb = X[:n_boundary]
    vol_pc = float(tet_volumes(X, T).sum())
    diag_pc = float(np.linalg.norm(Xb.max(0) - Xb.min(0)))
    h = (vol_pc / cells) ** (1.0 / 3.0) if cells > 0 else size * diag_pc
    axis, z, area, nbrs = chart_planes(Xb, F, labels, charts)
    q, qinfo = quantize_planes(axis, z, area, nbrs, h, min_cells=min_cells)
    return h, diag_pc, axis, z, q, qinfo


def fidelity_misses(m: dict, distance_max: float, distance_mean: float, volume: float) -> float:
    """How far the hex metrics ``m`` (:func:`hex_metrics`) are from the targets: the largest of
    distance max / mean over their targets and the volume error over its target (<= 1: met)."""
    return max(m["distance_max"] / distance_max, m["distance_mean"] / distance_mean,
               abs(m["volume_ratio"] - 1.0) / volume)


def chart_cells(Xq: np.ndarray, F: np.ndarray, charts: np.ndarray, h: float) -> np.ndarray:
    """(charts, 3) cells each chart spans along each axis in the quantized polycube ``Xq``."""
    n = int(charts.max()) + 1
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, charts, Xq[F].min(axis=1))
    np.maximum.at(hi, charts, Xq[F].max(axis=1))
    return np.maximum(np.round((hi - lo) / h), 0).astype(np.int64)


def cells_for_error(error: np.ndarray, F: np.ndarray, labels: np.ndarray, charts: np.ndarray, cells: np.ndarray,
                    distance_max: float, distance_mean: float, *, margin: float = 0.8,
                    max_factor: float = 2.0) -> np.ndarray:
    """(charts, 3) cells each chart should span so that the measured distances come within
    the targets: a chart whose vertices (cut surface, ``error``: their distance to the hex
    boundary over the diagonal) miss by up to ``e`` (their max over ``margin`` x
    ``distance_max``, or their mean over ``margin`` x ``distance_mean``) gets ``sqrt(e)`` times
    its ``cells`` across it (the chord of a curve over ``n`` cells is off by ``1 / n^2``), at
    most ``max_factor`` times; along its own axis, and where it meets the targets, 1."""
    n = len(cells)
    fe = error[F]
    e_max = np.zeros(n)
    np.maximum.at(e_max, charts, fe.max(axis=1))
    cnt = np.maximum(np.bincount(charts, minlength=n), 1)
    e_mean = np.bincount(charts, weights=fe.mean(axis=1), minlength=n) / cnt
    factor = np.sqrt(np.maximum(e_max / (margin * distance_max), e_mean / (margin * distance_mean)))
    factor = np.clip(factor, 1.0, max_factor)
    need = np.where(factor[:, None] > 1.0, np.ceil(np.maximum(cells, 1) * factor[:, None] - 1e-9), 1)
    axis = np.zeros(n, np.int64)
    axis[charts] = labels // 2
    need[np.arange(n), axis] = 1
    return need.astype(np.int64)


def hex_mesh_to_tolerance(P, T, X, n_boundary, F, labels, charts, surface_V, surface_F, input_volume: float, *,
                          distance_max: float = 0.01, distance_mean: float = 0.002, volume: float = 0.03,
                          chord_tolerances=(0.002, 0.001, 0.0005, 0.00025), refinements: int = 1,
                          min_gain: float = 0.25, fit_rounds: int = 6, fit_barrier_rounds: int = 12,
                          fit_floor: float = 0.1, log=None, **options):
    """:func:`hex_mesh` and its :func:`hex_metrics`; while the hex boundary misses the surface
    by more than the targets (fractions of the diagonal; volume: relative error), again with
    curved charts resolved to each of ``chord_tolerances`` in turn (:func:`chart_min_cells`:
    cheap, cells only across a bend, a tube's round), then up to ``refinements`` times with
    more cells across the charts of the best try whose cut-surface vertices are measured
    farthest from its hex boundary (:func:`cells_for_error`: a part the map shrinks, which
    the curvature does not tell). A try that misses the targets is fitted first
    (:func:`fit_to_surface`: ``fit_rounds`` rounds moving the boundary with rollback at
    ``fit_floor``, ``fit_barrier_rounds`` moving every vertex under the barrier), the fitted
    mesh kept when it misses by less. Each sequence stops at a try that came less than
    ``min_gain`` (a fraction of the miss) nearer than the best before it. The first mesh
    with no more inverted hexes than the plain grid's that meets the targets is kept, else the
    one nearest to them among those with the fewest inverted; a plain grid with inverted
    hexes is not refined (the cost of each try is then its untangling). ``input_volume``: the
    surface's enclosed volume, as :func:`hex_metrics` takes it. Returns (V, H, info,
    metrics); ``info['refinement']`` lists every try."""
    proj = SurfaceProjector(surface_V, surface_F)
    diag = float(np.linalg.norm(surface_V.max(0) - surface_V.min(0))) or 1.0
    tries, best = [], None  # best: (key, V, H, info, metrics, min_cells, chart cells)

    grids = []  # the integer chart heights of every try: one asking for the same grid is not run

    def attempt(need, how):
        """One try; True when the refinement should go on in this sequence."""
        nonlocal best
        try:
            V, H, info = hex_mesh(P, T, X, n_boundary, F, labels, charts, surface_V, surface_F,
                                  min_cells=need, projector=proj, log=log, known_grids=grids, **options)
        except SameGrid:
            tries.append({"refinement": how, "same_grid": True})
            return None  # the same grid as a try before: the same mesh
        except MeshError:
            if best is None:
                raise
            return False  # the refined grid is too large: the tries before stand
        cells = info.pop("chart_cells")
        reference = info.pop("reference", None)
        m = hex_metrics(V, H, surface_V, surface_F, input_volume, projector=proj)
        miss = fidelity_misses(m, distance_max, distance_mean, volume)
        fitted = None
        if miss > 1.0 and fit_rounds:
            # the boundary cuts across the surface: moved off it where that brings it nearer
            U, finfo = fit_to_surface(V, H, surface_V, proj, reference=reference, rounds=fit_rounds,
                                      barrier_rounds=fit_barrier_rounds, floor=fit_floor)
            mu = hex_metrics(U, H, surface_V, surface_F, input_volume, projector=proj)
            miss_u = fidelity_misses(mu, distance_max, distance_mean, volume)
            fitted = round(miss_u, 3)
            if miss_u < miss and mu["inverted"] <= m["inverted"]:
                info["fit"] = dict(finfo, misses_before=round(miss, 3), distance_max_before=round(m["distance_max"], 5))
                V, m, miss = U, mu, miss_u
        tries.append({"refinement": how, "hexes": m["hexes"], "inverted": m["inverted"], "misses": round(miss, 3),
                      "distance_max": round(m["distance_max"], 5), "fitted": fitted})
        key = (m["inverted"], max(miss, 1.0), m["hexes"])
        gain = best is None or m["inverted"] < best[0][0] or miss <= (1.0 - min_gain) * best[0][1]
        if best is None or key < best[0]:
            best = (key, V, H, info, m, need, cells)
        return gain

    def done():
        return tries[0]["inverted"] or (best[0][1] <= 1.0 and best[0][0] == 0)

    attempt(None, "plain")
    need = None
    for tol in chord_tolerances:
        if done():
            break
        more = chart_min_cells(P[:n_boundary], X[:n_boundary], F, labels, charts, tol)
        if need is not None and np.array_equal(more, need) or (more == 1).all():
            continue  # the same grid again
        need = more
        gain = attempt(need, f"chord {tol:g}")
        if gain is None:
            continue  # the same grid as a try before (its cells were there already): a finer tolerance may differ
        if not gain:
            break  # finer charts brought the surface hardly nearer: the next, finer still, cost more
    for _ in range(refinements):
        if done():
            break
        _, V, H, _, _, need, cells = best
        Qb = hex_boundary_quads(H)
        tris = np.concatenate([Qb[:, [0, 1, 2]], Qb[:, [0, 2, 3]]])
        error = SurfaceProjector(V, tris).project(P[:n_boundary])[1] / diag
        more = cells_for_error(error, F, labels, charts, cells, distance_max, distance_mean)
        more = more if need is None else np.maximum(more, need)
        if need is not None and np.array_equal(more, need) or (more == 1).all():
            break  # no chart asks for more cells
        if not attempt(more, "measured"):
            break  # hardly nearer, or the same grid as a try before
    _, V, H, info, m, _, _ = best
    info["refinement"] = tries
    return V, H, info, m


def project_and_untangle(V, H, ref, proj, log=None, anchor_weight: float = 100.0, improve_below: float = 0.5):
    """:func:`project_onto_surface`, then :func:`open_and_improve`.
    Returns (V, boundary mask, feature mask, info)."""
    V, boundary, feature, info = project_onto_surface(V, H, ref, proj, log)
    V, tail = open_and_improve(V, H, ref, boundary, proj, anchor_weight, improve_below, log)
    info.update(tail)
    return V, boundary, feature, info


def project_onto_surface(V, H, ref, proj, log=None, stall: int = 3, outer: tuple[int, int] = (12, 6)):
    """Boundary vertices projected onto the surface; where a hex corner is then inverted, the
    interior is untangled first, then the boundary too (feature vertices kept), boundary
    vertices sliding in the tangent plane of the hex boundary (quad normals summed) and
    projected back; each pass kept only when fewer hexes are inverted, and stopped when
    ``stall`` epsilon steps bring no fewer inverted corners (what is left is at a fold of the
    surface, which the boundary on it cannot open) or after ``outer`` (interior, boundary)
    steps: the anchored pass after them opens what they leave, faster than their last steps.
    Returns (V, boundary mask, feature mask, info)."""
    Qb = hex_boundary_quads(H)
    boundary = np.zeros(len(V), bool)
    boundary[Qb.ravel()] = True
    V = V.copy()
    V[boundary] = proj.project(V[boundary])[0]
    # feature vertices: on two or three boundary planes of the grid (polycube edges, corners)
    # -> the normals of their boundary quads in grid space span more than one axis
    qn_axis, _ = _quad_axes(ref, Qb)
    nax = np.zeros((len(V), 3), bool)
    for k in range(4):
        nax[Qb[:, k], qn_axis] = True
    feature = nax.sum(axis=1) >= 2
    sj0 = scaled_jacobian(V, H)
    untangled = {}
    if (sj0 <= 0).any():
        untangled = {"inverted_before": int(np.sum(sj0 <= 0))}
        Qn = np.cross(V[Qb[:, 2]] - V[Qb[:, 0]], V[Qb[:, 3]] - V[Qb[:, 1]])
        vn = np.zeros_like(V)
        for c in range(4):
            np.add.at(vn, Qb[:, c], Qn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
        for name, free, steps, nrm in (("interior", ~boundary, outer[0], None), ("boundary", ~feature, outer[1], vn)):
            if not free.any():
                continue
            U, _ = untangle_hexes(V, H, ref, free, max_outer=steps, normals=nrm, stall=stall, log=log)
            U[boundary] = proj.project(U[boundary])[0]
            sj_u = scaled_jacobian(U, H)
            untangled[f"inverted_after_{name}"] = int(np.sum(sj_u <= 0))
            if np.sum(sj_u <= 0) < np.sum(sj0 <= 0):
                V, sj0 = U, sj_u
            if not (sj0 <= 0).any():
                break
    return V, boundary, feature, untangled


def open_and_improve(V, H, ref, boundary, proj, anchor_weight: float = 100.0, improve_below: float = 0.5, log=None):
    """Hexes still inverted: :func:`open_folds` (``anchor_weight`` > 0); then
    :func:`improve_quality`. Returns (V, info)."""
    info = {}
    if anchor_weight > 0:
        V, oinfo = open_folds(V, H, ref, boundary, proj, anchor_weight, log=log)
        info.update(oinfo)
    V, qinfo = improve_quality(V, H, ref, boundary, improve_below, log=log)
    info.update(qinfo)
    return V, info


def open_folds(V, H, ref, boundary, proj, anchor_weight: float = 100.0, log=None):
    """Where hexes are still inverted (corners all on the boundary, at a fold of the projected
    surface), every vertex moves, the boundary ones anchored to their place on the surface
    (``anchor_weight`` x the mean squared offset over the squared mean hex edge, against the
    mean corner-tet energy, about 3), then pulled back onto it (:func:`pull_to_surface`); kept
    when fewer hexes are inverted. Returns (V, info)."""
    sj0 = scaled_jacobian(V, H)
    if not (sj0 <= 0).any():
        return V, {}
    b_idx = np.flatnonzero(boundary)
    h = float(np.linalg.norm(V[H[:, 1]] - V[H[:, 0]], axis=1).mean()) or 1.0
    weight = anchor_weight / (max(len(b_idx), 1) * h * h)
    U, _ = untangle_hexes(V, H, ref, np.ones(len(V), bool), max_outer=20, anchor=(b_idx, V[b_idx], weight), log=log)
    sj_u = scaled_jacobian(U, H)
    info = {"inverted_after_anchored": int(np.sum(sj_u <= 0))}
    if np.sum(sj_u <= 0) >= np.sum(sj0 <= 0):
        return V, info
    if not (sj_u <= 0).any():
        U = pull_to_surface(U, H, ref, b_idx, proj, weight)
        info["off_surface_pulled"] = float(proj.project(U[b_idx])[1].max())
        U, info["snap_moves"] = snap_to_surface(U, H, b_idx, proj)
        info["off_surface_max"] = float(proj.project(U[b_idx])[1].max())
    return U, info


def snap_to_surface(V, H, b_idx, proj, floor: float = 0.05, rounds: int = 8):
    """Boundary vertices ``b_idx`` left off the surface moved onto it, each as far as its
    hexes allow: all move to their projections at once; where a hex's scaled Jacobian drops
    below both its previous value and ``floor``, its corners' moves are undone and their step
    halves for the next round (so no hex gets inverted). Returns (V, accepted moves)."""
    V = V.copy()
    n = len(V)
    step = np.ones(len(b_idx))
    q = scaled_jacobian(V, H)
    accepted = 0
    for _ in range(rounds):
        target, dist = proj.project(V[b_idx])
        go = (dist > 0) & (step > 1e-3)
        if not go.any():
            break
        Vn = V.copy()
        Vn[b_idx[go]] += step[go, None] * (target[go] - V[b_idx[go]])
        moved = np.zeros(n, bool)
        moved[b_idx[go]] = True
        back_all = np.zeros(n, bool)
        while True:
            qn = scaled_jacobian(Vn, H)
            worse = (qn < q) & (qn < floor)
            back = np.zeros(n, bool)
            back[H[worse].ravel()] = True
            back &= moved
            if not back.any():
                break
            Vn[back] = V[back]
            moved &= ~back
            back_all |= back
        step[back_all[b_idx]] *= 0.5
        accepted += int(moved.sum())
        V, q = Vn, qn
    return V, accepted


def triangle_barycentrics(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, 3) barycentric coordinates of points ``p`` in triangles (a, b, c), row by row (of
    their projections onto the triangles' planes; a degenerate triangle gives its first corner)."""
    e0, e1, e2 = b - a, c - a, p - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((e0, e0), (e0, e1), (e1, e1)))
    d20, d21 = np.einsum("ij,ij->i", e2, e0), np.einsum("ij,ij->i", e2, e1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-300
    safe = np.where(ok, den, 1.0)
    v = np.where(ok, (d11 * d20 - d01 * d21) / safe, 0.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / safe, 0.0)
    return np.column_stack([1.0 - v - w, v, w])


def fit_to_surface(V, H, surface_V, proj, *, reference: np.ndarray | None = None, rounds: int = 6,
                   barrier_rounds: int = 12, floor: float = 0.1, power: float = 4.0, halvings: int = 6,
                   anchor_weight: float = 1000.0, iterations: int = 100, patience: int = 3,
                   min_gain: float = 0.01):
    """Boundary vertices moved off the surface where the hex boundary cuts across it (a bulge
    between its vertices, a tip none of them reaches), so that it passes nearer: the two-sided
    distance is lowered, not only the one from the hex vertices (0 once they are projected).

    Each round, every surface vertex ``s`` finds its closest point ``c_s`` on the hex boundary
    (quads as two triangles), a combination ``sum_v beta_sv x_v`` of boundary vertices; the
    moves ``d`` solve the weighted least squares

        sum_s w_s |sum_v beta_sv (x_v + d_v) - s|^2 + sum_v lambda_v |x_v + d_v - p_v|^2,

    ``p_v`` the closest surface point of ``x_v``, ``w_s = (|s - c_s| / max)^power`` (the far
    samples count), ``lambda_v = sum_s w_s beta_sv`` (the weight of data the vertex carries):
    where one far sample pulls, its vertices go about half way (the chord of a bump is moved
    to half its height, which halves the larger of the two distances).

    ``rounds`` rounds move the boundary alone, with rollback: where a hex's scaled Jacobian
    drops below both its previous value and ``floor``, its corners' moves are undone and tried
    again at half the step (``halvings`` times), so no hex gets inverted; the round with the
    least two-sided largest distance is kept (the rounds are not monotone). Then, with the
    hexes' ``reference`` (grid) positions, ``barrier_rounds`` rounds move every vertex: the
    foldover-free energy of the corner tets with the boundary anchored to its moved place
    (``anchor_weight`` x the mean squared offset over the squared mean hex edge), so the
    interior makes room where the rollback stopped a move; the best of all rounds is kept.
    The barrier rounds stop after ``patience`` rounds in a row that bring the largest distance
    less than ``min_gain`` (a fraction) below the best so far: each round gains less than the
    one before (knight: 2.35, 1.44, 1.11, 1.09, 1.03, 1.03, 0.95 ... 0.90 % of the diagonal at
    the 9th, then no lower), so a fixed count either stops while they still gain or runs on
    after they stopped. Returns (V, info)."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import splu

    Qb = hex_boundary_quads(H)
    b = np.unique(Qb)
    where = np.full(len(V), -1, np.int64)
    where[b] = np.arange(len(b))
    tris = np.concatenate([Qb[:, [0, 1, 2]], Qb[:, [0, 2, 3]]])
    tl = where[tris]
    info = {"rounds": 0, "moves": 0, "barrier_rounds": 0}

    def moves(V):
        """(the least-squares moves of the boundary vertices, the largest two-sided distance)."""
        c, d, f = SurfaceProjector(V, tris).project(surface_V, faces=True)
        pv, dv = proj.project(V[b])
        far = max(float(d.max()), float(dv.max()))
        if d.max() <= 0:
            return np.zeros((len(b), 3)), far
        beta = triangle_barycentrics(c, V[tris[f, 0]], V[tris[f, 1]], V[tris[f, 2]])
        beta = np.clip(beta, 0.0, None)
        beta /= np.maximum(beta.sum(axis=1, keepdims=True), 1e-300)
        ws = (d / d.max()) ** power
        rows = np.repeat(np.arange(len(surface_V)), 3)
        A = coo_matrix((beta.ravel(), (rows, tl[f].ravel())), shape=(len(surface_V), len(b))).tocsr()
        AtW = A.T.multiply(ws[None, :]).tocsr()
        lam = np.asarray(AtW.sum(axis=1)).ravel()
        lam = lam + 1e-6 * max(float(lam.max()), 1e-300)
        M = (AtW @ A + diags(lam)).tocsc()
        rhs = AtW @ (surface_V - A @ V[b]) + lam[:, None] * (pv - V[b])
        return splu(M).solve(np.ascontiguousarray(rhs)), far

    V = V.copy()
    q = scaled_jacobian(V, H)
    delta, far = moves(V)
    best = (far, V, delta)
    for _ in range(rounds):
        step = np.ones(len(b))
        for k in range(halvings + len(b) + 1):
            Vn = V.copy()
            Vn[b] += step[:, None] * delta
            qn = scaled_jacobian(Vn, H)
            worse = (qn < q) & (qn < floor)
            if not worse.any():
                break
            bad = np.zeros(len(V), bool)
            bad[H[worse].ravel()] = True
            bad = bad[b] & (step > 0)
            if not bad.any():
                break  # cannot happen: a hex none of whose corners moved keeps its quality
            # halved a few times, then undone (each later pass undoes at least one vertex)
            step[bad] = 0.5 * step[bad] if k < halvings else 0.0
        if worse.any():
            break
        info["rounds"] += 1
        info["moves"] += int(np.sum(np.linalg.norm(Vn[b] - V[b], axis=1) > 0))
        V, q = Vn, qn
        delta, far = moves(V)
        if far < best[0]:
            best = (far, V, delta)
    # the rounds are not monotone (a bump halved, the largest distance is elsewhere): the best
    far, V, delta = best
    if reference is None or not barrier_rounds:
        return V, info
    h = float(np.linalg.norm(V[H[:, 1]] - V[H[:, 0]], axis=1).mean()) or 1.0
    weight = anchor_weight / (max(len(b), 1) * h * h)
    idle = 0
    for _ in range(barrier_rounds):
        U, _ = untangle_hexes(V, H, reference, np.ones(len(V), bool), anchor=(b, V[b] + delta, weight),
                              final_iterations=iterations)
        if (scaled_jacobian(U, H) <= 0).any():  # the barrier keeps them positive; checked all the same
            break
        V, (delta, far_u) = U, moves(U)
        info["barrier_rounds"] += 1
        idle = 0 if far_u < (1.0 - min_gain) * best[0] else idle + 1
        if far_u < best[0]:
            best = (far_u, V, delta)
        if idle >= patience:
            break
    return best[1], info


def improve_quality(V, H, ref, boundary, improve_below: float = 0.5, log=None):
    """No hex inverted but the worst scaled Jacobian below ``improve_below``: a barrier solve
    over the interior lowers the corner tets' distortion (it cannot invert one); kept when the
    worst hex is better. Returns (V, info)."""
    sj0 = scaled_jacobian(V, H)
    if (sj0 <= 0).any() or sj0.min() >= improve_below or not (~boundary).any():
        return V, {}
    U, _ = untangle_hexes(V, H, ref, ~boundary, final_iterations=100, log=log)
    sj_u = scaled_jacobian(U, H)
    info = {"quality_pass": {"before": float(sj0.min()), "after": float(sj_u.min())}}
    return (U if sj_u.min() > sj0.min() else V), info


def pull_to_surface(V, H, ref, b_idx, proj, weight: float, rounds: int = 3, iterations: int = 50):
    """Boundary vertices ``b_idx`` that an anchored untangling left off the surface pulled back
    towards it: barrier solves (no corner can invert) with the anchor at their projections and
    its weight x10 each round."""
    free = np.ones(len(V), bool)
    for _ in range(rounds):
        weight *= 10.0
        U, _ = untangle_hexes(V, H, ref, free, anchor=(b_idx, proj.project(V[b_idx])[0], weight),
                              final_iterations=iterations)
        if (scaled_jacobian(U, H) <= 0).any():  # the barrier keeps them positive; checked all the same
            break
        V = U
    return V


def pad_grid(ref: np.ndarray, H: np.ndarray, depth: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """One layer of hexes between the grid's boundary and the surface (pillowing).

    Every boundary vertex of the grid (positions ``ref``, in cells) gets a copy at its place,
    which becomes the boundary; the vertex itself goes ``depth`` cells inward along each
    boundary axis it lies on (the signed sum of its boundary quads' distinct outward axes),
    and each boundary quad becomes a hex between the vertex and its copy. Returns
    (positions, hexes): the old vertices first, the copies after them; old hexes first."""
    Qb = hex_boundary_quads(H)
    b = np.unique(Qb)
    ax, sgn = _quad_axes(ref, Qb)
    pos = np.zeros((len(ref), 3), bool)
    neg = np.zeros((len(ref), 3), bool)
    for k in range(4):
        pos[Qb[sgn > 0, k], ax[sgn > 0]] = True
        neg[Qb[sgn < 0, k], ax[sgn < 0]] = True
    inner = ref - depth * (pos.astype(float) - neg)
    copy = np.full(len(ref), -1, np.int64)
    copy[b] = len(ref) + np.arange(len(b))
    # the boundary quad (outward) is the bottom, counter-clockwise seen from its copy on top
    Hp = np.concatenate([Qb, copy[Qb]], axis=1)
    return np.concatenate([inner, ref[b]]), np.concatenate([H, Hp])


def _quad_axes(gp: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis (0, 1, 2) each boundary quad of the integer grid is perpendicular to, and the sign
    (+1, -1) of its outward normal along it."""
    out = np.cross(gp[Q[:, 1]] - gp[Q[:, 0]], gp[Q[:, 3]] - gp[Q[:, 0]])
    ax = np.argmax(np.abs(out), axis=1)
    return ax, np.sign(out[np.arange(len(Q)), ax]).astype(np.int64)


def hex_metrics(V, H, surface_V, surface_F, input_volume: float, projector: SurfaceProjector | None = None) -> dict:
    """Hexes, scaled Jacobian min / mean / histogram, inverted hexes, two-sided distance of
    the hex boundary to the surface (over its bbox diagonal: max and mean of both directions,
    and each direction), volume ratio. ``projector``: the surface's, when the caller has it."""
    sj = scaled_jacobian(V, H)
    Qb = hex_boundary_quads(H)
    bverts = np.unique(Qb)
    diag = float(np.linalg.norm(surface_V.max(0) - surface_V.min(0))) or 1.0
    proj = projector if projector is not None else SurfaceProjector(surface_V, surface_F)
    _, d_hex = proj.project(V[bverts])
    # other way: input vertices to the hex boundary (quads as two triangles)
    tris = np.concatenate([Qb[:, [0, 1, 2]], Qb[:, [0, 2, 3]]])
    back = SurfaceProjector(V, tris)
    _, d_in = back.project(surface_V)
    edges = np.linspace(-1.0, 1.0, 21)
    hist, _ = np.histogram(np.clip(sj, -1, 1), bins=edges)
    vol = quads_volume(V, Qb)
    return {
        "hexes": int(len(H)), "vertices": int(len(V)),
        "scaled_jacobian_min": float(sj.min()), "scaled_jacobian_mean": float(sj.mean()),
        "scaled_jacobian_histogram": {"edges": [round(float(e), 2) for e in edges], "counts": [int(c) for c in hist]},
        "inverted": int(np.sum(sj <= 0)),
        "distance_max": float(max(d_hex.max(), d_in.max()) / diag),
        # the hex boundary's vertices are projected onto the surface, so the mean from them is
        # ~0 whatever the fit: the mean that says something is the larger of the two directions
        "distance_mean": float(max(d_hex.mean(), d_in.mean()) / diag),
        "distance_hex_to_input_mean": float(d_hex.mean() / diag),
        "distance_input_to_hex_max": float(d_in.max() / diag),
        "distance_input_to_hex_mean": float(d_in.mean() / diag),
        "volume_ratio": float(vol / input_volume) if input_volume else float("nan"),
    }

"""Move each boundary onto its least-squares plane where that costs little fidelity.

A valid labeling's boundaries follow where the normal turns from one axis to the next, or
the mesh edges of a per-face labeling: on an organic shape they wander. For each boundary
component between charts A and B (of the per-face labels' chart graph), the field in a band
of ``rings`` vertex rings on both sides is set to the signed distance to a plane (channel A
minus channel B = 2 h, h the distance over the band's width, clipped to [-1, 1]; the other
channels -1), so the field's cut there is the plane's section, straight inside the
triangles. Two planes are tried: the least-squares plane of the boundary's points (kept off
the surface's tangent planes: a wiggly boundary on a flat stretch would otherwise get the
surface itself as its plane) and, for a boundary between two corners, the plane through both
corners that fits the rest best (the band stops short of the corners, so only that one keeps
the whole boundary planar); of those the cost rule allows, the more planar one is used. The
band holds only vertices of A and B (not those at a corner), and a vertex changes side only
where the plane's other side reaches it from the boundary (not past the boundary's ends, nor
where the surface folds back across the plane); a boundary already planar (RMS under 0.1% of
the mean edge) is left alone; where the plane leaves the band, the band is widened by
``rings`` rings up to three times, and a boundary whose plane leaves even that is not tried.

Each boundary is tried alone on the faces its band touches: the fidelity it costs (area
weighted n . axis of the cut, over the mesh area) against the planarity it gains (RMS
distance of its points there to their plane, over the bbox diagonal). Where the whole way to
a plane costs more than half of ``max_cost`` per unit gained, the boundary is also tried a
quarter, half and three quarters of the way (the field's zero set between the boundary and
the plane): the fidelity lost grows faster than the distance moved, since the boundary sat
where the normals turn, so part of the way can pay where the whole cannot. Of each
boundary's moves the one of most planarity gained less fidelity lost at the rate ``max_cost``
is kept, when that is not negative (at most ``max_cost`` fidelity per unit of RMS gained);
the kept moves are applied together and the mesh is cut
again (the boundaries stage's cut options, ``snap`` at least ``snap``: the polycube squashes
sliver sub-faces). The result is kept only if it is a valid, conforming labeling with the
same charts and boundaries; if it is not, each half is tried in turn (then each quarter...),
in order of fidelity per planarity, so every boundary that does not break the labeling is kept
at a few cuts per one that does. With none left, the input stays.

With a field, the whole mesh is cut again (the field is unchanged away from the bands; the
larger ``snap`` there only moves boundary points that were within it of a vertex). Without
one (a labeling cut along its edges) the bands start from the labels' tie field, and only the
faces they touch are cut (``cut_where``): the other faces keep their labels exactly, since a
tie field loses one-face-wide strips; ``field`` stays unset, as no field's cut is the result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relupipe.mesh.graph import ring_grow, touching


TANGENCY_WEIGHT = 1.0  # squared mean edges of plane RMS that a plane tangent to the surface costs
PARTIAL_MOVES = (0.25, 0.5, 0.75)  # fractions of the way to the plane also tried for a dear boundary


def _plane_rms(points: np.ndarray) -> float:
    if len(points) < 3:
        return 0.0
    x = points - points.mean(axis=0)
    return float(np.sqrt(max(np.linalg.eigvalsh(x.T @ x / len(x))[0], 0.0)))


def _fidelity_and_rms(res, normals: np.ndarray, la: int, lb: int) -> tuple[float, float]:
    """Area-weighted sum of n . axis over a cut (``normals`` of its input faces), and the RMS
    of its A/B boundary points."""
    from relupipe.state import LABEL_AXES

    fid = float(np.sum(res.region_area[:, :6] * (normals @ LABEL_AXES.T)))
    cut = res.mesh
    lab = np.asarray(cut.face_attributes["label"], dtype=np.int64)
    ef = cut.edge_faces
    inner = (ef[:, 0] >= 0) & (ef[:, 1] >= 0)
    f0, f1 = ef[inner, 0], ef[inner, 1]
    pair = np.zeros(len(ef), dtype=bool)
    pair[inner] = (lab[f0] == la) & (lab[f1] == lb) | (lab[f0] == lb) & (lab[f1] == la)
    return fid, _plane_rms(cut.vertices[np.unique(cut.edges[pair])])


def cut_part(mesh, field: np.ndarray, where: np.ndarray, options: dict, grow: bool = True):
    """The cut of the faces ``where`` alone, as a mesh of their own: (``CutResult``, that mesh,
    ``where``, its faces' ids, its vertices' ids). With ``grow``, ``where`` first grows over
    every edge to the other faces that the field's cut puts a point on."""
    from relupipe.field.cut import cut_by_field
    from relupipe.mesh import Mesh

    n = mesh.n_vertices
    e, ef = mesh.edges, mesh.edge_faces
    where = where.copy()
    while True:
        idx = np.flatnonzero(where)
        used, local = np.unique(mesh.faces[idx], return_inverse=True)
        part = Mesh(mesh.vertices[used], local.reshape(-1, 3))
        res = cut_by_field(part, field[used], **options)
        if not grow:
            break
        inside = np.where(ef >= 0, where[np.maximum(ef, 0)], False)
        rim = np.flatnonzero((inside[:, 0] != inside[:, 1]) & (ef[:, 0] >= 0) & (ef[:, 1] >= 0))
        pts = res.vertex_key[res.vertex_kind == 1, 1]
        hit = np.sort(used[part.edges[pts]], axis=1)
        crossed = rim[np.isin(e[rim, 0] * n + e[rim, 1], hit[:, 0] * n + hit[:, 1])]
        if not len(crossed):
            break
        where[ef[crossed].ravel()] = True
    return res, part, where, idx, used


def cut_where(mesh, field: np.ndarray, labels: np.ndarray, where: np.ndarray, options: dict):
    """A cut by the field on the faces ``where``, the other faces whole with their ``labels``:
    a ``relupipe.field.cut.CutResult`` of the whole mesh, and the faces cut. ``where`` grows over
    every edge to the other faces that the field's cut puts a point on, so the parts meet.
    The keys of the new points (``vertex_key``) name the cut part's edges and faces."""
    from relupipe.field.cut import CutResult, count_nonconforming, cut_by_labels
    from relupipe.mesh import Mesh

    n = mesh.n_vertices
    res, _, where, idx, used = cut_part(mesh, field, where, options)
    whole = cut_by_labels(mesh, labels)  # the faces left whole, and the mesh vertices' keys
    sub = res.mesh
    kind = np.asarray(res.vertex_kind)
    new = np.flatnonzero(kind != 0)
    to_global = np.empty(sub.n_vertices, dtype=np.int64)
    to_global[kind == 0] = used[res.vertex_key[kind == 0, 1]]
    to_global[new] = n + np.arange(len(new))
    rest = np.flatnonzero(~where)
    faces = np.concatenate([mesh.faces[rest], to_global[sub.faces]])
    label = np.concatenate([labels[rest], sub.face_attributes["label"]])
    parent = np.concatenate([rest, idx[sub.face_attributes["parent"]]])
    cut = Mesh(np.concatenate([mesh.vertices, sub.vertices[new]]), faces,
               vertex_attributes={"kind": np.concatenate([np.zeros(n, np.int64), kind[new]])},
               face_attributes={"label": label, "parent": parent}, name=f"{mesh.name}_cut")
    face_labels = whole.face_labels
    face_labels[idx] = res.face_labels
    region_area = whole.region_area
    region_area[idx] = res.region_area
    key = np.concatenate([whole.vertex_key, res.vertex_key[new]])
    return CutResult(mesh=cut, vertex_kind=key[:, 0], vertex_key=key, face_labels=face_labels,
                     region_area=region_area, nonconforming_edges=count_nonconforming(mesh, cut)), where


def _past_ends(x: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Whether each point of ``x`` lies past an end of the open polyline ``line``: its nearest
    point on the polyline is an end, beyond the end segment."""
    a, s = line[:-1], np.diff(line, axis=0)  # (S, 3) segments
    t = np.einsum("psk,sk->ps", x[:, None] - a[None], s) / np.maximum(np.einsum("sk,sk->s", s, s), 1e-300)
    near = a[None] + np.clip(t, 0.0, 1.0)[..., None] * s[None]
    k = np.argmin(np.einsum("psk,psk->ps", x[:, None] - near, x[:, None] - near), axis=1)
    tk = t[np.arange(len(x)), k]
    return ((k == 0) & (tk < 0)) | ((k == len(s) - 1) & (tk > 1))


def _reached(mesh, vertices: np.ndarray, moved: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Which of ``vertices`` with ``moved`` connect, over mesh edges through moved vertices, to
    one of ``line`` (all three masks over ``vertices``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    local = np.full(mesh.n_vertices, -1)
    local[vertices] = np.arange(len(vertices))
    e = local[mesh.edges]
    on = moved | line
    e = e[(e[:, 0] >= 0) & (e[:, 1] >= 0)]
    e = e[on[e[:, 0]] & on[e[:, 1]]]
    n = len(vertices)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    comp = connected_components(graph, directed=False)[1]
    hit = np.zeros(n, dtype=bool)
    hit[np.unique(comp[line])] = True
    return moved & hit[comp]


@dataclass
class Band:
    """The band of one boundary: its vertices, their plane values h in [-1, 1], the two labels."""

    index: int  # the boundary, in the per-face labels' chart graph
    vertices: np.ndarray
    h: np.ndarray
    la: int
    lb: int
    current: np.ndarray | None = None  # the boundary where it is: side times distance, on the same scale
    fraction: float = 1.0  # of the way to the plane

    def partial(self, lam: float) -> "Band":
        """The boundary moved the fraction ``lam`` of the way to the plane."""
        return Band(self.index, self.vertices, lam * self.h + (1 - lam) * self.current, self.la, self.lb,
                    self.current, lam)


def boundary_bands(mesh, labels: np.ndarray, graph, rings: int, widen: int = 3) -> list[Band]:
    """One band per boundary whose plane stays inside it (see the module docstring); a band
    the plane leaves is widened by ``rings`` rings at a time, up to ``widen`` times as wide."""
    from scipy.spatial import cKDTree

    V = mesh.n_vertices
    fc = graph.face_chart
    # charts each vertex touches: count of distinct (vertex, chart) pairs
    keys = np.unique(mesh.faces.ravel().astype(np.int64) * (fc.max() + 1) + np.repeat(fc, 3))
    n_touch = np.bincount(keys // (fc.max() + 1), minlength=V)
    B = graph.boundaries

    def band_of(b, vb, normal, centre, r, touch_a, touch_b, seeds, allowed) -> Band | None:
        near = np.zeros(mesh.n_faces, dtype=bool)
        near[ring_grow(mesh, seeds, allowed, r)] = True
        mark = np.zeros(V, dtype=bool)
        mark[mesh.faces[near].ravel()] = True
        mark &= (touch_a.astype(np.int64) + touch_b) == n_touch
        band = np.flatnonzero(mark)
        if not len(band):
            return None
        side = touch_a[band].astype(np.float64) - touch_b[band]
        d = (mesh.vertices[band] - centre) @ normal
        if np.sum(d * side) < 0:
            d = -d
        h = np.clip(d / (r * mesh.mean_edge_length), -1.0, 1.0)
        # the plane moves the boundary over the vertices it puts on the other side, as far as they
        # reach from the boundary; elsewhere (past its ends, where the surface folds back across
        # the plane) each side keeps its own
        other = (np.sign(h) != side) & (side != 0)  # put on the other side by the plane
        flip = other & ~_past_ends(mesh.vertices[band], mesh.vertices[vb]) if not B.closed[b] else other
        keep = other & ~_reached(mesh, band, flip, side == 0)
        h[keep] = side[keep] * np.maximum(np.abs(h[keep]), 1e-3)
        # the band's rim (vertices also on faces outside it) must stay on its own side
        rim = np.zeros(V, dtype=bool)
        rim[mesh.faces[touching(mesh.faces, mark) & ~near].ravel()] = True
        on_rim = rim[band] & (side != 0)
        if np.any(np.sign(h[on_rim]) != side[on_rim]):
            return None
        la, lb = (int(l) for l in B.labels[b])
        current = side * np.clip(cKDTree(mesh.vertices[vb]).query(mesh.vertices[band])[0]
                                 / (r * mesh.mean_edge_length), 0.0, 1.0)
        return Band(b, band, h, la, lb, current)

    bands = []
    for b in range(len(B)):
        vb = B.vertices[B.offsets[b]:B.offsets[b + 1]]
        if B.axis[b] < 0 or len(vb) < 3:
            continue
        p = mesh.vertices[vb]
        centre = p.mean(axis=0)
        lam, vec = np.linalg.eigh((p - centre).T @ (p - centre) / len(p))
        if lam[0] <= (1e-3 * mesh.mean_edge_length) ** 2:  # planar already
            continue
        if lam[1] < (0.1 * mesh.mean_edge_length) ** 2:  # a straight line: the plane holds the normals too
            normal = np.cross(vec[:, 2], mesh.vertex_normals[vb].sum(axis=0))
            normal /= max(np.linalg.norm(normal), 1e-300)
        else:  # least squares, kept away from the surface's tangent planes (a wiggly line's plane
            # would lie along the surface, which it crosses far from the boundary)
            nv = mesh.vertex_normals[vb]
            normal = np.linalg.eigh((p - centre).T @ (p - centre) / len(p)
                                    + TANGENCY_WEIGHT * mesh.mean_edge_length ** 2 * nv.T @ nv / len(p))[1][:, 0]
        planes = [(normal, centre)]
        if not B.closed[b]:  # also the plane through both ends (corners) that fits the rest best
            t = p[-1] - p[0]
            t /= max(np.linalg.norm(t), 1e-300)
            q = (p - p[0]) - np.outer((p - p[0]) @ t, t)
            w, u = np.linalg.eigh(q.T @ q)
            u = u[:, np.argsort(np.abs(u.T @ t))[:2]]  # the two directions across the chord
            n2 = u[:, np.argmin(np.einsum("ij,jk,ik->i", u.T, q.T @ q, u.T))]
            planes.append((n2, p[0]))
        ca, cb = B.charts[b]
        touch_a = np.zeros(V, dtype=bool)
        touch_a[mesh.faces[fc == ca].ravel()] = True
        touch_b = np.zeros(V, dtype=bool)
        touch_b[mesh.faces[fc == cb].ravel()] = True
        at = np.zeros(V, dtype=bool)
        at[vb] = True
        seeds = np.flatnonzero(touching(mesh.faces, at))
        allowed = (fc == ca) | (fc == cb)
        for n_, c_ in planes:
            for r in range(rings, widen * rings + 1, rings):
                band = band_of(b, vb, n_, c_, r, touch_a, touch_b, seeds, allowed)
                if band is not None:
                    bands.append(band)
                    break
    return bands


def apply_bands(field: np.ndarray, bands: list[Band]) -> np.ndarray:
    """The field with every band's plane values (where bands overlap, the lowest value wins)."""
    if not bands:
        return field.copy()
    cand = np.full(field.shape, np.inf)
    for band in bands:
        np.minimum.at(cand, (band.vertices, np.full(len(band.vertices), band.la)), band.h + 1 - np.abs(band.h))
        np.minimum.at(cand, (band.vertices, np.full(len(band.vertices), band.lb)), -band.h + 1 - np.abs(band.h))
    touched = np.isfinite(cand).any(axis=1)
    out = field.copy()
    out[touched] = np.where(np.isfinite(cand[touched]), cand[touched], -1.0)
    return out


def score_bands(mesh, field: np.ndarray, labels: np.ndarray, bands: list[Band], options: dict,
                has_field: bool, workers=1) -> np.ndarray:
    """(K, 2) fidelity change and RMS change (over the diagonal) of each band applied alone, on
    the faces its band touches (cut as a part: the cut of a face depends on its own corners).
    ``workers``: processes scoring the bands (``relupipe.parallel.fork_map``: the same scores)."""
    from relupipe.field.cut import cut_by_labels
    from relupipe.parallel import fork_map

    out = np.zeros((len(bands), 2))
    normals = mesh.face_normals
    _ = (mesh.edges, mesh.edge_faces, mesh.area, mesh.bbox_diagonal)  # cached before the processes part

    def one(band):
        at = np.zeros(mesh.n_vertices, dtype=bool)
        at[band.vertices] = True
        # with a field, the faces around the band keep their own cut (the field changes only at
        # band vertices, which no rim edge has), so the part need not grow along the field's
        # other boundaries; a labels' tie field must, to meet the faces kept whole
        after, part, where, idx, _ = cut_part(mesh, apply_bands(field, [band]), touching(mesh.faces, at), options,
                                              grow=not has_field)
        if has_field:  # the input's own cut of those faces
            before = cut_part(mesh, field, where, options, grow=False)[0]
        else:  # the labels, whole faces
            before = cut_by_labels(part, labels[idx])
        fb = _fidelity_and_rms(before, normals[idx], band.la, band.lb)
        fa = _fidelity_and_rms(after, normals[idx], band.la, band.lb)
        return [(fa[0] - fb[0]) / mesh.area, (fa[1] - fb[1]) / mesh.bbox_diagonal]

    for k, row in enumerate(fork_map(one, bands, workers)):
        out[k] = row
    return out


def straighten_boundaries(mesh, labels: np.ndarray, cut, field: np.ndarray | None, *, options: dict,
                          rings: int, max_cost: float, workers=1) -> tuple[dict, tuple | None]:
    """Straighten the boundaries of ``labels`` (valid, with ``cut`` its cut mesh) as the module
    docstring says. ``field``: the field the cut came from, or None for a labeling cut along its
    edges (then the bands start from the labels' tie field). ``workers``: processes scoring
    the bands (the same result). Returns the report and, when some boundary was straightened,
    ``(field, cut result, chart graph)`` of the new cut."""
    from relupipe.field.cut import cut_by_field
    from relupipe.field.init import field_from_labels
    from relupipe.polycube.charts import chart_graph, labeling_metrics

    has_field = field is not None
    if has_field:
        field = np.asarray(field, dtype=np.float64)
    else:
        field = field_from_labels(mesh, labels, C=6, smooth=0, ties=True)
    graph0 = chart_graph(cut, cut.face_attributes["label"])
    m0 = labeling_metrics(cut, cut.face_attributes["label"], graph0)
    report = {"fidelity_before": m0["fidelity"], "planarity_before": m0["planarity_rms_mean"]}
    if not graph0.valid:
        report.update(tried=0, straightened=0, reason="the input cut is not a valid labeling")
        return report, None

    graph_in = chart_graph(mesh, labels)  # the per-face labels' charts: bands and chart planes
    bands = boundary_bands(mesh, labels, graph_in, rings)
    score = score_bands(mesh, field, labels, bands, options, has_field, workers)
    # a boundary moved part of the way: the fidelity lost grows faster than the distance moved
    # (the cut sits where the normals turn), so where the whole way costs over half the rule's
    # rate, a part of it may pay more planarity per fidelity
    dear = np.flatnonzero((score[:, 1] < 0) & (-score[:, 0] > 0.5 * max_cost * -score[:, 1]))
    partial = [bands[k].partial(lam) for k in dear for lam in PARTIAL_MOVES]
    if partial:
        bands = bands + partial
        score = np.concatenate([score, score_bands(mesh, field, labels, partial, options, has_field, workers)])
    dfid, drms = score[:, 0], score[:, 1]
    net = dfid - max_cost * drms  # planarity gained less fidelity lost, at the rule's rate
    move: dict[int, int] = {}  # one move per boundary: the one of most net gain, if it pays
    for k in np.flatnonzero((drms < 0) & (net >= 0)):
        b = bands[k].index
        if b not in move or net[k] > net[move[b]]:
            move[b] = k
    ks = np.array(sorted(move.values()), dtype=np.int64)
    ks = ks[np.argsort(dfid[ks] / np.minimum(drms[ks], -1e-300), kind="stable")]  # least fidelity per planarity first
    chosen = [bands[k] for k in ks]
    report.update(tried=len(bands), accepted=len(chosen))

    n_cuts = 0
    last = None  # the cut of the last set found valid: the set grow returns

    def attempt(bands):
        nonlocal n_cuts
        n_cuts += 1
        f = apply_bands(field, bands)
        if has_field:  # the field is unchanged away from the bands
            res = cut_by_field(mesh, f, **options)
        else:  # away from the bands the labels stay exact (a tie field loses one-face strips)
            at = np.zeros(mesh.n_vertices, dtype=bool)
            at[np.concatenate([band.vertices for band in bands])] = True
            res = cut_where(mesh, f, labels, touching(mesh.faces, at), options)[0]
        graph = chart_graph(res.mesh, res.mesh.face_attributes["label"])
        same = (len(graph.chart_label) == len(graph0.chart_label)
                and len(graph.boundaries) == len(graph0.boundaries))
        return (f, res, graph) if graph.valid and same and res.nonconforming_edges == 0 else None

    def grow(kept: list, more: list) -> list:
        """``kept`` and as many of ``more`` as keep the cut valid, in order: all at once, or
        each half in turn (a few cuts per band that breaks it)."""
        nonlocal last
        if not more:
            return kept
        res = attempt(kept + more)
        if res is not None:
            last = res
            return kept + more
        if len(more) == 1:
            return kept
        kept = grow(kept, more[:len(more) // 2])
        return grow(kept, more[len(more) // 2:])

    chosen = grow([], chosen)
    report.update(cuts=n_cuts, straightened=len(chosen), partly=sum(band.fraction < 1 for band in chosen),
                  method="boundary planes")
    best = m0["planarity_rms_mean"]  # the planarity to beat
    if last is not None:
        f, res, graph = last
        m1 = labeling_metrics(res.mesh, res.mesh.face_attributes["label"], graph)
        report.update(fidelity_after=m1["fidelity"], planarity_after=m1["planarity_rms_mean"])
        best = m1["planarity_rms_mean"]
    # one linear function per chart: planar up to the corners (kept when it is valid, keeps the
    # charts, beats the per-boundary planes and pays the same fidelity per planarity)
    for r in sorted({rings, rings + 1, 2 * rings}):
        planes = chart_plane_field(mesh, labels, graph_in, field, r)
        if planes is None:
            continue
        f2, band_faces = planes
        where = np.zeros(mesh.n_faces, dtype=bool)
        where[band_faces] = True
        res = cut_by_field(mesh, f2, **options) if has_field else cut_where(mesh, f2, labels, where, options)[0]
        n_cuts += 1
        graph = chart_graph(res.mesh, res.mesh.face_attributes["label"])
        if not (graph.valid and res.nonconforming_edges == 0 and len(graph.chart_label) == len(graph0.chart_label)
                and len(graph.boundaries) == len(graph0.boundaries)):
            continue
        m2 = labeling_metrics(res.mesh, res.mesh.face_attributes["label"], graph)
        gain = m0["planarity_rms_mean"] - m2["planarity_rms_mean"]
        cost = m0["fidelity"] - m2["fidelity"]
        if m2["planarity_rms_mean"] < best and gain > 0 and cost <= max_cost * gain:
            last = (f2, res, graph)
            best = m2["planarity_rms_mean"]
            report.update(method="chart planes", chart_plane_rings=r, fidelity_after=m2["fidelity"],
                          planarity_after=m2["planarity_rms_mean"])
    report["cuts"] = n_cuts
    return report, last


# ----------------------------------------------------------------------------------------------
# one linear function per chart: every boundary planar up to its corners
# ----------------------------------------------------------------------------------------------
def chart_linear_functions(mesh, graph, near) -> np.ndarray:
    """(K, 4) one linear function ``f_c(x) = a_c . x + b_c`` per chart, fitted by least squares
    so that across every boundary between charts A and B the difference ``f_A - f_B`` is the
    signed distance to the boundary's least-squares plane at the vertices near both (``near``:
    (N, K) bool). Boundaries are then the planes ``f_A = f_B``, and three of them meet where
    three functions are equal: planar up to their corners, where per-boundary planes cannot
    agree. A tiny ridge term fixes the gauge (a linear function added to every chart)."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve

    V = mesh.vertices
    B = graph.boundaries
    K = graph.n_charts
    rows, cols, vals, rhs = [], [], [], []
    r = 0
    for b in range(len(B)):
        vb = B.vertices[B.offsets[b]:B.offsets[b + 1]]
        if len(vb) < 3 or B.axis[b] < 0:
            continue
        ca, cb = (int(c) for c in B.charts[b])
        p = V[vb]
        centre = p.mean(axis=0)
        n = np.linalg.eigh((p - centre).T @ (p - centre))[1][:, 0]
        both = np.flatnonzero(near[:, ca] & near[:, cb])
        only_a = np.flatnonzero(near[:, ca] & ~near[:, cb])  # orient n towards A, where f_A wins
        if len(only_a) and np.mean((V[only_a] - centre) @ n) < 0:
            n = -n
        x = V[both]
        k = len(both)
        rr = r + np.arange(k)
        # (a_A - a_B) . x + (b_A - b_B) = n . (x - centre)
        for j in range(3):
            rows += [rr, rr]
            cols += [np.full(k, 4 * ca + j), np.full(k, 4 * cb + j)]
            vals += [x[:, j], -x[:, j]]
        rows += [rr, rr]
        cols += [np.full(k, 4 * ca + 3), np.full(k, 4 * cb + 3)]
        vals += [np.ones(k), -np.ones(k)]
        rhs.append((x - centre) @ n)
        r += k
    if not r:
        return np.zeros((K, 4))
    A = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r, 4 * K)).tocsr()
    y = np.concatenate(rhs)
    N = (A.T @ A).tocsc()
    ridge = 1e-9 * max(float(N.diagonal().max()), 1e-300)
    z = spsolve(N + diags(np.full(4 * K, ridge)), A.T @ y)
    return z.reshape(K, 4)


def chart_plane_field(mesh, labels: np.ndarray, graph, field: np.ndarray, rings: int):
    """``field`` with the vertices within ``rings`` rings of a boundary set to the chart linear
    functions (``chart_linear_functions``) of the charts near them, shifted per vertex so the top
    one is 0 and scaled by ``rings`` mean edges (clipped at -1): the differences between
    channels, hence the cut, are the functions' own. Returns ``(field, band faces)``, or None when
    a band vertex on the rim would change label (the planes leave the band)."""
    import scipy.sparse as sp

    F = mesh.faces
    N, M, K = mesh.n_vertices, mesh.n_faces, graph.n_charts
    fc = graph.face_chart
    inc = sp.coo_matrix((np.ones(3 * M), (F.ravel(), np.repeat(np.arange(M), 3))), shape=(N, M)).tocsr()
    touch = (inc @ sp.coo_matrix((np.ones(M), (np.arange(M), fc)), shape=(M, K)).tocsr()) > 0
    n_touch = np.asarray(touch.sum(axis=1)).ravel()
    on_boundary = n_touch >= 2
    seeds = np.flatnonzero(touching(F, on_boundary))
    band_faces = ring_grow(mesh, seeds, np.ones(M, dtype=bool), rings)
    in_band = np.zeros(N, dtype=bool)
    in_band[F[band_faces].ravel()] = True
    # charts near a vertex: those of the faces within ``rings`` rings of it
    adj = (inc @ inc.T) > 0
    near = touch.copy()
    for _ in range(rings - 1):
        near = (adj @ near) > 0
    near = np.asarray(near.todense()) & in_band[:, None]
    # and only charts that share a boundary with every chart the vertex touches (or touch it):
    # a linear function carried past its neighbours would win islands there
    pairs = np.asarray(graph.boundaries.charts, dtype=np.int64).reshape(-1, 2)
    nb = np.eye(K, dtype=bool)
    nb[pairs[:, 0], pairs[:, 1]] = nb[pairs[:, 1], pairs[:, 0]] = True
    t = np.asarray(touch.todense())
    ok = (t.astype(np.int64) @ (~nb).astype(np.int64)) == 0  # (N, K): no touched chart is not a neighbour
    near &= ok | t
    lin = chart_linear_functions(mesh, graph, near)
    V = mesh.vertices
    vals = np.where(near, V @ lin[:, :3].T + lin[:, 3][None], -np.inf)  # (N, K)
    chan = np.full((N, 6), -np.inf)
    lab = np.asarray(graph.chart_label, dtype=np.int64)
    for L in range(6):
        cs = np.flatnonzero(lab == L)
        if len(cs):
            chan[:, L] = vals[:, cs].max(axis=1)
    top = chan.max(axis=1, keepdims=True)
    g = np.clip((chan - np.where(np.isfinite(top), top, 0.0)) / (rings * mesh.mean_edge_length), -1.0, 0.0)
    g[~np.isfinite(g)] = -1.0
    # rim: band vertices on faces outside the band keep their own (single) chart's label
    outside = np.ones(M, dtype=bool)
    outside[band_faces] = False
    rim = np.zeros(N, dtype=bool)
    rim[F[outside].ravel()] = True
    rim &= in_band
    own = np.full(N, -1)
    own[F.ravel()] = np.repeat(np.asarray(labels, dtype=np.int64), 3)
    rv = np.flatnonzero(rim & (n_touch == 1))
    if len(rv) and (np.argmax(g[rv], axis=1) != own[rv]).any():
        return None
    out = np.asarray(field, dtype=np.float64).copy()
    out[in_band] = g[in_band]
    return out, band_faces

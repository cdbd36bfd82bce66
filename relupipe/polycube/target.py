"""The target polycube of a labeling: one plane position per chart, solved as a small LP.

Every chart of label ``+-d`` becomes part of the plane ``x_d = h``. Charts of one axis that
share a vertex (valence-4 ``XXYY`` corners) must share that plane, so the unknowns are the
positions of *groups* (charts of one axis connected through vertices). A boundary between
charts of axes ``a`` and ``b`` becomes a segment of the line ``x_a = h_a, x_b = h_b`` running
along the third axis ``e`` between its two corners, whose ``e`` coordinates are the positions
of the groups of axis ``e`` at those corners. The boundary keeps the direction it has on the
input (the sign of its end-to-end vector along ``e``: this is what fixes a convex edge against
a concave one), with a length of at least ``margin``:

    s_b (h[end group] - h[start group]) >= m_b,   m_b = max(shrink |input length along e|, floor)

Subject to these, the positions stay as close as possible to ``targets`` (default: each group's
area-weighted mean coordinate on the input) in the area-weighted L1 sense (HiGHS through
``scipy.optimize.linprog``). The constraints are difference constraints with positive right-hand
sides, so the LP is feasible exactly when they have no directed cycle, whatever the margins: an
infeasible LP means that *no* polycube with these charts, boundaries and corners and positive
edge lengths exists; ``info['cyclic']`` then lists the boundaries on such cycles. So does a
boundary that starts and ends on the same group, or a closed boundary between two charts of
different axes (it would have to lie on a line): ``info['degenerate']`` lists them.

A boundary with a *turning point* (its polyline runs beyond its two ends' interval along ``e``
by more than ``floor``: an arm that curls; Dumery et al.'s non-monotone boundary) has no
direction of its own: its end-to-end sign is an accident of where it turns. When the LP is
infeasible, or its solution turns a chart inside out, those of the boundaries involved get a
free direction in a MILP (``_orient``, HiGHS through ``scipy.optimize.milp``, each reversal
costing the boundary's monotone length); ``info['reversed']`` lists the ones it reverses.
Positive edge lengths alone do not make an embedding target: a chart's polygon can still be
mirrored (:func:`inverted_charts`), which every solution is checked for; a target with an
inside-out chart is no target (``info['inverted']``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Target:
    """Solved plane positions: ``var[d][v]`` is vertex ``v``'s group along axis ``d`` (-1: free),
    ``heights[d][g]`` the group's position; ``feasible`` False with ``reason`` when none exists."""

    var: list[np.ndarray]
    heights: list[np.ndarray]
    feasible: bool
    reason: str = ""
    n_constraints: int = 0
    edge_length_min: float = float("nan")  # smallest polycube boundary length / input bbox diagonal
    info: dict = field(default_factory=dict)

    def fixed(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) bool mask of coordinates fixed by a plane, and (N, 3) their values (0 elsewhere)."""
        n = len(self.var[0])
        mask = np.zeros((n, 3), bool)
        val = np.zeros((n, 3))
        for d in range(3):
            g = self.var[d]
            mask[:, d] = g >= 0
            if len(self.heights[d]):
                val[mask[:, d], d] = self.heights[d][g[mask[:, d]]]
        return mask, val


def axis_groups(n_vertices: int, F: np.ndarray, labels: np.ndarray, charts: np.ndarray, d: int):
    """(N,) group of each vertex along axis ``d`` (-1 when it touches no chart of that axis), the
    (K,) group of each chart (-1 for charts of other axes) and the number of groups."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    on = labels // 2 == d
    fv = F[on].ravel()
    fc = np.repeat(charts[on], 3)
    var = np.full(n_vertices, -1, dtype=np.int64)
    n_charts = int(charts.max()) + 1 if len(charts) else 0
    chart_group = np.full(n_charts, -1, dtype=np.int64)
    if not len(fv):
        return var, chart_group, 0
    uc, cidx = np.unique(fc, return_inverse=True)
    g = coo_matrix((np.ones(len(fv)), (fv, n_vertices + cidx)), shape=(n_vertices + len(uc),) * 2)
    _, comp = connected_components(g, directed=False)
    groups, grp = np.unique(comp[n_vertices:], return_inverse=True)
    var[fv] = grp[cidx]
    chart_group[uc] = grp
    return var, chart_group, len(groups)


def cyclic_boundaries(order, n: int) -> list[int]:
    """Boundaries whose order constraint lies on a directed cycle: ``order`` lists (lower group,
    higher group, boundary); a constraint is on a cycle exactly when both its groups fall in one
    strongly connected component of the graph lower -> higher (what makes the LP infeasible)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not order:
        return []
    lo, hi, bid = (np.array(x, dtype=np.int64) for x in zip(*order))
    g = coo_matrix((np.ones(len(lo)), (lo, hi)), shape=(n, n))
    _, comp = connected_components(g, directed=True, connection="strong")
    return sorted(set(bid[comp[lo] == comp[hi]].tolist()))


def label_frames(label):
    """The in-plane axes (u, w) of a face or chart of ``label`` (an int or an array of them):
    e_u x e_w is the label's outward axis."""
    d = np.asarray(label) // 2
    u, w = (d + 1) % 3, (d + 2) % 3
    neg = np.asarray(label) % 2 == 1
    return np.where(neg, w, u), np.where(neg, u, w)


def inverted_charts(mesh, labels, graph, target: Target) -> list[int]:
    """Charts whose polygon on ``target`` is inside out: a signed area <= 0 in their plane seen
    from outside. Positive edge lengths do not rule it out: boundaries whose directions mirror a
    chart (a turning point's free direction, or the input's own for a chart folded over itself
    in its plane's projection) leave every edge positive and the chart mirrored. The area is the
    shoelace sum over the chart's faces with the target's fixed coordinates (0 where free):
    interior edges cancel, and any point of a polygon edge's line gives the same sum."""
    F = np.asarray(mesh.faces, np.int64)
    labels = np.asarray(labels, np.int64)
    _, val = target.fixed()
    u, w = label_frames(labels)
    qu, qw = val[F, u[:, None]], val[F, w[:, None]]
    signed = 0.5 * ((qu[:, 1] - qu[:, 0]) * (qw[:, 2] - qw[:, 0]) - (qu[:, 2] - qu[:, 0]) * (qw[:, 1] - qw[:, 0]))
    area = np.bincount(graph.face_chart, weights=signed, minlength=len(graph.chart_label))
    V = np.asarray(mesh.vertices, float)
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) or 1.0
    return np.flatnonzero(area <= (1e-9 * diag) ** 2).tolist()


def stray_holes(mesh, labels, graph, target: Target) -> list[int]:
    """Charts with several outline loops (an annulus) whose polygon on ``target`` is not one
    outer loop around its holes: a second loop that runs the outer way, or a hole with a corner
    outside the outer loop (edges that do not cross, so :func:`_separating_orders` does not see
    it, but the chart's faces would have to overlap)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    fc = graph.face_chart
    ed, ef = mesh.edges, mesh.edge_faces
    inner = ef[:, 1] >= 0
    f0, f1 = ef[:, 0], np.maximum(ef[:, 1], 0)
    out = np.flatnonzero(inner & (fc[f0] != fc[f1]))
    if not len(out):
        return []
    F = np.asarray(mesh.faces, np.int64)
    # each outline edge on both its charts, directed as that chart's face winds it
    rows = []
    for f in (f0[out], f1[out]):
        a, b = ed[out, 0], ed[out, 1]
        slot = np.argmax((F[f] == a[:, None]) & (np.roll(F[f], -1, axis=1) == b[:, None]), axis=1)
        fwd = (F[f, slot] == a) & (F[f, (slot + 1) % 3] == b)
        rows.append((fc[f], np.where(fwd, a, b), np.where(fwd, b, a)))
    c, a, b = (np.concatenate(x) for x in zip(*rows))
    nodes, idx = np.unique(np.r_[c * mesh.n_vertices + a, c * mesh.n_vertices + b], return_inverse=True)
    ia, ib = idx[:len(c)], idx[len(c):]
    _, loop_of_node = connected_components(coo_matrix((np.ones(len(ia)), (ia, ib)), shape=(len(nodes),) * 2),
                                           directed=False)
    loop = loop_of_node[ia]
    per_chart = np.bincount(np.unique(np.stack([loop, c], 1), axis=0)[:, 1], minlength=len(graph.chart_label))
    multi = np.flatnonzero(per_chart > 1)
    if not len(multi):
        return []
    mask, val = target.fixed()
    bad = []
    for ch in multi:
        u, w = (int(x) for x in label_frames(int(graph.chart_label[ch])))
        sel = c == ch
        la, lb, lp = a[sel], b[sel], loop[sel]
        cross = val[la, u] * val[lb, w] - val[lb, u] * val[la, w]
        loops, li = np.unique(lp, return_inverse=True)
        area = np.bincount(li, weights=cross)
        if np.count_nonzero(area > 0) != 1:
            bad.append(int(ch))
            continue
        outer = np.argmax(area)
        # the outer polygon's edges: corner to corner, along each boundary of the outer loop
        seg = []
        bnds = graph.boundaries
        for i in np.flatnonzero((bnds.charts == ch).any(1)):
            pv = bnds.polyline_vertices(i)
            if not (mask[pv[0]].all() and mask[pv[-1]].all()):
                continue
            on = (la == pv[0]) | (lb == pv[0])
            if on.any() and li[np.flatnonzero(on)[0]] == outer:
                seg.append((val[pv[0], [u, w]], val[pv[-1], [u, w]]))
        if not seg:
            continue
        S = np.array(seg)  # (k, 2 ends, 2)
        for hole in np.flatnonzero(np.arange(len(loops)) != outer):
            vs = np.unique(np.r_[la[li == hole], lb[li == hole]])
            vs = vs[mask[vs].all(1)]
            if not len(vs):
                continue
            p = val[vs[0], [u, w]]
            # ray along +u: edges straddling p's w (half-open) whose crossing lies beyond p
            w0, w1 = S[:, 0, 1], S[:, 1, 1]
            straddle = (w0 > p[1]) != (w1 > p[1])
            t = (p[1] - w0) / np.where(w1 != w0, w1 - w0, 1.0)
            x = S[:, 0, 0] + t * (S[:, 1, 0] - S[:, 0, 0])
            if np.count_nonzero(straddle & (x > p[0])) % 2 == 0:
                bad.append(int(ch))
                break
    return bad


def _rigid_info(rigid, n: int, off) -> dict:
    """``rigid_cyclic``: the boundaries whose input order (no turning point) lies on a cycle of
    such orders, which no free direction breaks; ``rigid_orders``: those orders, each as (axis,
    lower group, higher group, boundary, corner on the lower group, corner on the higher one),
    groups numbered per axis as in ``Target.var``."""
    if not rigid:
        return {"rigid_cyclic": []}
    on = set(cyclic_boundaries([r[:3] for r in rigid], n))
    if not on:
        return {"rigid_cyclic": []}
    out = []
    for lo, hi, i, a, b in rigid:
        if i in on:
            d = int(np.searchsorted(off, lo, side="right") - 1)
            out.append((d, int(lo - off[d]), int(hi - off[d]), int(i), a, b))
    return {"rigid_cyclic": sorted(on), "rigid_orders": out}


def _orient(rows, evidence, flexible, h0, wt, diag, floor, check, free_ok, max_cuts: int = 40):
    """The LP with a free direction for the boundaries ``flexible`` (a MILP, HiGHS through
    ``scipy.optimize.milp``): boundary ``i`` keeps its input direction (its row ``rows[i]``:
    end group, start group, sign, margin) or runs the other way by at least ``floor`` at a cost
    of ``evidence[i]`` (how monotone it runs on the input) weighted 10 against the planes' L1 move.
    ``check(heights)`` lists the sets of boundaries that make a chart polygon of a solution
    inside out (:func:`inverted_charts`); each set's directions are then excluded
    (a no-good cut) and the MILP solved again, at most ``max_cuts`` times; a set with boundaries
    not yet free makes those of them that ``free_ok`` allows free too (and starts again).
    Returns (result with ``x`` the heights first, reversed boundary ids) or None."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_matrix

    n = len(h0)
    span = float(h0.max() - h0.min()) + 4.0 * diag  # no two heights differ by more (bounds below)
    big = span + max(r[3] for r in rows.values())
    bid = np.array(sorted(rows), np.int64)
    R = np.array([rows[i] for i in bid], float).reshape(-1, 4)
    ge, gs, sg, m = R[:, 0].astype(np.int64), R[:, 1].astype(np.int64), R[:, 2], R[:, 3]
    eye = np.arange(n)
    cuts = []  # (z columns, coefficients, bound) of the no-good cuts
    flexible = set(flexible)
    for _ in range(max_cuts + 1):
        fl = np.isin(bid, list(flexible))
        q = int(fl.sum())
        if not q:
            return None
        zc = np.full(len(bid), -1, np.int64)
        zc[fl] = 2 * n + np.arange(q)
        k = len(bid)
        # every boundary: -s (h_ge - h_gs) - big z <= -m; a free one also s (h_ge - h_gs) + big z <= big - floor
        r1 = np.arange(k)
        f = np.flatnonzero(fl)
        r2 = k + np.arange(q)
        rows_i = [r1, r1, r1[f], r2, r2, r2]
        cols_i = [ge, gs, zc[f], ge[f], gs[f], zc[f]]
        vals_i = [-sg, sg, np.full(q, -big), sg[f], -sg[f], np.full(q, big)]
        hi = [-m, big - floor + np.zeros(q)]
        # u >= |h - h0|
        r3 = k + q + eye
        r4 = k + q + n + eye
        rows_i += [r3, r3, r4, r4]
        cols_i += [eye, n + eye, eye, n + eye]
        vals_i += [np.ones(n), -np.ones(n), -np.ones(n), -np.ones(n)]
        hi += [h0, -h0]
        nr = k + q + 2 * n
        for cc, vv, bound in cuts:
            rows_i.append(np.full(len(cc), nr)), cols_i.append(cc), vals_i.append(vv)
            hi.append([bound])
            nr += 1
        A = coo_matrix((np.concatenate(vals_i), (np.concatenate(rows_i), np.concatenate(cols_i))),
                       shape=(nr, 2 * n + q)).tocsr()
        c = np.r_[np.zeros(n), wt, 10.0 * evidence[fl]]
        lo = np.r_[np.full(n, h0.min() - 2 * diag), np.zeros(n + q)]
        up = np.r_[np.full(n, h0.max() + 2 * diag), np.full(n, span), np.ones(q)]
        res = milp(c, constraints=LinearConstraint(A, -np.inf, np.concatenate(hi)), bounds=Bounds(lo, up),
                   integrality=np.r_[np.zeros(2 * n), np.ones(q)])
        if res.status != 0 or res.x is None:
            return None
        z = np.zeros(len(bid), bool)
        z[fl] = np.round(res.x[2 * n:]) > 0.5
        bad = check(res.x[:n])  # sets of boundaries whose directions together make a defect
        if not bad:
            return res, bid[z].tolist()
        more = {i for group in bad for i in group if i not in flexible and free_ok(i)}
        if more:  # free those too; the cuts were on fewer free directions: drop them
            flexible |= more
            cuts = []
            continue
        for group in bad:
            j = np.flatnonzero(np.isin(bid, list(group)) & fl)
            if not len(j):
                return None  # a defect no free direction is part of
            # no-good cut: not these directions again, sum_{z=1} z - sum_{z=0} z <= #(z=1) - 1
            cuts.append((zc[j], np.where(z[j], 1.0, -1.0), float(z[j].sum()) - 1.0))
    return None


def _ids(bs):
    return [i for i in bs if i >= 0]  # boundaries, not separating orders


def _separating_orders(b, rowof, cgroup, off, chart_label, h, h0, margin):
    """Orders that separate the edges of a chart polygon that cross or overlap on ``h``.

    Every edge of a chart's polygon lies on the plane of the chart across it and runs between
    two group positions along its axis: all are group heights, so two perpendicular edges
    ``i``, ``j`` cross where each one's line lies strictly between the other's ends, and four
    orders each undo it (``i``'s line below or above ``j``'s span, or the other way); two edges
    on one line overlap where their spans do (two orders). Of each pair's options, the one the
    input's group positions ``h0`` satisfy best (largest slack) is returned, as (higher group,
    lower group, ``margin``, chart); none when the polygons are simple."""
    ids = np.array([i for i in sorted(rowof) if i >= 0], np.int64)
    if len(ids) < 2:
        return []
    R = np.array([rowof[i] for i in ids])
    ga, gb = R[:, 0].astype(np.int64), R[:, 1].astype(np.int64)
    lo = np.where(h[ga] <= h[gb], ga, gb)
    hi = np.where(h[ga] <= h[gb], gb, ga)
    e = b.axis[ids]
    ch = b.charts[ids]
    # each edge on the side of each of its charts: the chart, the plane it lies on (the other's)
    CG = np.stack(cgroup)  # (3, charts): each chart's group along each axis
    side, line, line_axis, edge = [], [], [], []
    for k in (0, 1):
        c, other = ch[:, k], ch[:, 1 - k]
        ax = chart_label[other] // 2
        side.append(c), line.append(off[ax] + CG[ax, other]), line_axis.append(ax), edge.append(np.arange(len(ids)))
    side, line, line_axis, edge = (np.concatenate(x) for x in (side, line, line_axis, edge))
    order = np.argsort(side, kind="stable")
    side, line, line_axis, edge = side[order], line[order], line_axis[order], edge[order]
    cut = np.flatnonzero(np.diff(side)) + 1
    tol = 1e-12 * max(float(np.abs(h).max()), 1.0)
    out = []
    for part in np.split(np.arange(len(side)), cut):
        if len(part) < 2:
            continue
        chart = int(side[part[0]])
        i, j = np.triu_indices(len(part), 1)
        i, j = part[i], part[j]
        ei, ej = edge[i], edge[j]
        shared = (lo[ei] == lo[ej]) | (lo[ei] == hi[ej]) | (hi[ei] == lo[ej]) | (hi[ei] == hi[ej])
        li, lj = line[i], line[j]

        def inside(x, a, c):  # strictly between, up to tol
            return (h[x] > h[a] + tol) & (h[x] < h[c] - tol)

        perp = (e[ei] == line_axis[j]) & (e[ej] == line_axis[i])
        cross = perp & inside(lj, lo[ei], hi[ei]) & inside(li, lo[ej], hi[ej])
        same = (e[ei] == e[ej]) & (li == lj) & ~shared
        overlap = same & (h[lo[ei]] < h[hi[ej]] - tol) & (h[lo[ej]] < h[hi[ei]] - tol)
        for a in np.flatnonzero(cross):
            x, y = ei[a], ej[a]
            opts = [(lo[x], lj[a]), (lj[a], hi[x]), (lo[y], li[a]), (li[a], hi[y])]
            out.append(max(opts, key=lambda o: h0[o[0]] - h0[o[1]]) + (chart,))
        for a in np.flatnonzero(overlap):
            x, y = ei[a], ej[a]
            opts = [(lo[y], hi[x]), (lo[x], hi[y])]
            out.append(max(opts, key=lambda o: h0[o[0]] - h0[o[1]]) + (chart,))
    return list({(int(p), int(q)): (int(p), int(q), margin, c) for p, q, c in out}.values())


def solve_target(mesh, labels, charts, graph, *, targets=None, shrink: float = 0.5,
                 floor: float = 1e-3, separate: int = 8, _extra=()) -> Target:
    """Plane positions of the charts of ``graph`` (a :class:`relupipe.polycube.charts.ChartGraph` of
    ``mesh``/``labels``) for a polycube with every boundary of positive length (module docstring).

    ``targets``: optional (N, 3) positions whose group means the LP stays close to (default the
    input's); ``shrink`` and ``floor`` (a fraction of the bbox diagonal) set the margins;
    ``separate``: rounds of separating the edges of a chart polygon that cross (``_extra``: the
    orders added so far, (higher group, lower group, margin)).
    """
    from scipy.optimize import linprog
    from scipy.sparse import coo_matrix

    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    labels = np.asarray(labels, np.int64)
    charts = np.asarray(charts, np.int64)
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) or 1.0
    T = V if targets is None else np.asarray(targets, float)
    var, cgroup, ng = [], [], []
    for d in range(3):
        v, cg, n = axis_groups(len(V), F, labels, charts, d)
        var.append(v), cgroup.append(cg), ng.append(n)
    off = np.concatenate([[0], np.cumsum(ng)])
    n = int(off[-1])

    # targets and weights: area-weighted mean coordinate of each group's faces
    area = mesh.face_areas
    h0 = np.zeros(n)
    h_in = np.zeros(n)  # the same on the input (which side of a crossing edge to keep)
    wt = np.zeros(n)
    for d in range(3):
        on = labels // 2 == d
        if not on.any():
            continue
        g = var[d][F[on, 0]]
        w = np.bincount(g, weights=area[on], minlength=ng[d])
        for out, P in ((h0, T), (h_in, V)):
            c = P[F[on]][:, :, d].mean(1)
            out[off[d]:off[d + 1]] = np.bincount(g, weights=area[on] * c, minlength=ng[d]) / np.maximum(w, 1e-300)
        wt[off[d]:off[d + 1]] = w
    wt = wt / max(wt.sum(), 1e-300) + 1e-9

    b = graph.boundaries
    rows, reasons, degenerate = [], [], []
    order = []  # (lower group, higher group, boundary): the order each boundary sets
    rowof = {}  # boundary: its row
    over = {}  # boundary: how far its polyline runs beyond its ends' interval along its axis
    evidence = {}  # boundary: how far it runs monotonically (its end-to-end length less that)
    corners = {}  # boundary: its corner vertices on its lower group and on its higher group
    for i in range(len(b)):
        e = int(b.axis[i])
        if e < 0:
            reasons.append(f"boundary {i} separates opposite labels")
            break
        pv = b.polyline_vertices(i)
        if b.closed[i]:
            reasons.append(f"boundary {i} between charts {b.charts[i].tolist()} is a closed loop without corners")
            degenerate.append(i)
            continue
        gs, ge = var[e][pv[0]], var[e][pv[-1]]
        if gs < 0 or ge < 0:
            continue  # an end touching no chart of axis e: not a corner of the polycube
        if gs == ge:
            reasons.append(f"boundary {i} between charts {b.charts[i].tolist()} starts and ends on one plane")
            degenerate.append(i)
            continue
        x = V[pv, e]
        diff = float(x[-1] - x[0])
        s = 1.0 if diff >= 0 else -1.0
        m = max(shrink * abs(diff), floor * diag)
        rows.append((off[e] + ge, off[e] + gs, s, m))
        rowof[i] = rows[-1]
        order.append((off[e] + (gs if s > 0 else ge), off[e] + (ge if s > 0 else gs), i))
        corners[i] = (int(pv[0]), int(pv[-1])) if s > 0 else (int(pv[-1]), int(pv[0]))
        over[i] = float(max(x.max() - max(x[0], x[-1]), min(x[0], x[-1]) - x.min()))
        evidence[i] = max(abs(diff) - over[i], 0.0) + floor * diag
    # the orders the input fixes (no turning point), as (lower group, higher group, boundary, the
    # boundary's corner on the lower group, its corner on the higher one): on a cycle of these no
    # free direction helps (``info['rigid_cyclic']``); relupipe.polycube.realize splits a group there
    rigid = [(lo_g, hi_g, i) + corners[i] for lo_g, hi_g, i in order if over[i] <= floor * diag]
    for j, (hi_g, lo_g, mj, _) in enumerate(_extra):  # separating orders (crossing edges, below)
        rows.append((hi_g, lo_g, 1.0, mj))
        rowof[-1 - j] = rows[-1]
        order.append((lo_g, hi_g, -1 - j))
        over[-1 - j], evidence[-1 - j] = 0.0, floor * diag
    if reasons:  # every zero-length boundary is listed (info degenerate), the reason names the first
        return Target(var, [np.zeros(k) for k in ng], False, reasons[0],
                      info={"degenerate": degenerate, "cyclic": _ids(cyclic_boundaries(order, n)), "groups": ng,
                            **_rigid_info(rigid, n, off)})
    rows = sorted(set(rows))
    k = len(rows)
    # variables: h (n), u (n) with u >= |h - h0|; minimize sum wt u
    if k:
        r = np.arange(k)
        ge = np.array([x[0] for x in rows])
        gs = np.array([x[1] for x in rows])
        s = np.array([x[2] for x in rows])
        m = np.array([x[3] for x in rows])
        # -s (h_ge - h_gs) <= -m
        A1 = coo_matrix((np.r_[-s, s], (np.r_[r, r], np.r_[ge, gs])), shape=(k, 2 * n))
    eye = np.arange(n)
    A2 = coo_matrix((np.r_[np.ones(n), -np.ones(n)], (np.r_[eye, eye], np.r_[eye, n + eye])), shape=(n, 2 * n))
    A3 = coo_matrix((np.r_[-np.ones(n), -np.ones(n)], (np.r_[eye, eye], np.r_[eye, n + eye])), shape=(n, 2 * n))
    from scipy.sparse import vstack

    A = vstack([A1, A2, A3] if k else [A2, A3]).tocsr()
    ub = np.r_[-m if k else np.zeros(0), h0, -h0]
    c = np.r_[np.zeros(n), wt]
    res = linprog(c, A_ub=A, b_ub=ub, bounds=[(None, None)] * n + [(0, None)] * n, method="highs")
    graph_charts = b.charts

    def target_of(h):
        return Target(var, [h[off[d]:off[d + 1]] for d in range(3)], True)

    met = {}  # chart: how many solutions of the MILP turned it inside out

    def defects(h):  # the boundaries of each chart whose polygon is inside out, and the charts
        inv = inverted_charts(mesh, labels, graph, target_of(h))
        for c in inv:
            met[c] = met.get(c, 0) + 1
        return [set(np.flatnonzero((graph_charts == c).any(1)).tolist()) for c in inv], inv

    reversed_, poly = [], None
    flexible = set()
    if res.status == 2:  # infeasible: boundaries with a turning point may run the other way
        flexible = set(cyclic_boundaries(order, n))
    elif res.status == 0 and res.x is not None:
        bad, poly = defects(res.x[:n])
        flexible = set().union(*bad) if bad else set()
    if flexible:
        def turning(i):  # a turning point: the polyline runs beyond its ends' interval
            return over[i] > floor * diag

        sol = _orient(rowof, np.array([evidence[i] for i in sorted(rowof)]),
                      {i for i in flexible if i in rowof and turning(i)}, h0, wt, diag, floor * diag,
                      lambda h: defects(h)[0], turning)
        if sol is not None:
            (res, reversed_), poly = sol, None
        elif res.status == 0:  # the LP's solution stands, with its defects
            return Target(var, [np.zeros(kk) for kk in ng], False,
                          f"no embedding target: the polygons of charts {poly[:8]} are inside out "
                          "(their boundaries' directions mirror them)", n_constraints=k,
                          info={"inverted": poly, "groups": ng})
    if res.status != 0 or res.x is None:
        cyclic = _ids(cyclic_boundaries(order, n))
        if _extra:  # the separating orders close a cycle
            return Target(var, [np.zeros(kk) for kk in ng], False,
                          "no embedding target: chart polygons whose edges cross and cannot be separated",
                          n_constraints=k, info={"crossing": sorted({x[3] for x in _extra}), "cyclic": cyclic,
                                                 "groups": ng})
        info = {"cyclic": cyclic, "groups": ng, **_rigid_info(rigid, n, off)}
        if met:  # the charts the free directions turned inside out, most often first
            info["inverted"] = sorted(met, key=lambda c: (-met[c], c))
        return Target(var, [np.zeros(kk) for kk in ng], False,
                      "no polycube with positive edge lengths exists for this labeling (the LP is infeasible: "
                      f"boundaries {cyclic[:8]} order their planes in a cycle)"
                      if res.status == 2 else f"LP failed: {res.message}", n_constraints=k, info=info)
    h = res.x[:n]
    sep = _separating_orders(b, rowof, cgroup, off, graph.chart_label, h, h_in, floor * diag)
    # a target whose polygons still overlap is no target, but keeps its heights ("overlapping"):
    # a map onto it may fold less than the deformation (the polycube stage measures both)
    if sep:
        if separate > 0:
            deeper = solve_target(mesh, labels, charts, graph, targets=targets, shrink=shrink, floor=floor,
                                  separate=separate - 1, _extra=tuple(_extra) + tuple(sep))
            if deeper.feasible or deeper.info.get("overlapping"):
                return deeper
        return Target(var, target_of(h).heights, False,
                      "no embedding target: chart polygons whose edges cross and cannot be separated",
                      n_constraints=k, info={"crossing": sorted({x[3] for x in tuple(_extra) + tuple(sep)}),
                                             "overlapping": True, "groups": ng})
    stray = stray_holes(mesh, labels, graph, target_of(h))
    if stray:
        return Target(var, target_of(h).heights, False,
                      f"no embedding target: charts {stray[:8]} have a hole outside their outer loop",
                      n_constraints=k, info={"crossing": stray, "overlapping": True, "groups": ng})
    heights = [h[off[d]:off[d + 1]] for d in range(3)]
    lens = np.abs(h[ge] - h[gs]) / diag if k else np.zeros(0)
    info = {"moved": float(np.sum(wt * np.abs(h - h0))) / diag, "groups": ng}
    if _extra:
        info["separated"] = len(_extra)
    if reversed_:
        info["reversed"] = reversed_
    return Target(var, heights, True, "", n_constraints=k,
                  edge_length_min=float(lens.min()) if k else float("nan"), info=info)


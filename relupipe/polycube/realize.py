"""Make a valid labeling *realizable*: change it so that its target polycube exists.

The validity criteria (chart valence, corner types, no opposite labels) are necessary for a
polycube, not sufficient (Snoep, Speckmann, Verbeek, "Polycubes via dual loops", 2024, give a
complete characterization). The common failure on real shapes is a boundary between charts
``a`` and ``b`` (axes ``α``, ``β``) whose two ends lie on the same plane of the third axis ``e``
(``relupipe.polycube.target``: "starts and ends on one plane"): one chart of axis ``e`` touches
both ends, so on the polycube the boundary, an edge along ``e``, has length zero. It happens
where the surface climbs gently along that chart and steps back down across the boundary (a
tray's ledge whose top is tilted, an octopus's body between two arms): the chart ``c`` would
have to span two heights, and the step between them collapses.

``realize_labels`` removes such a boundary by folding the step onto that plane: a band of one of
the boundary's two charts (1 to 16 vertex rings wide, or the whole chart) takes the label of the
chart it collapses onto (the tray's riser band becomes ledge top), so the boundary is gone and
the chart meets the plane's chart along a longer boundary with distinct corner planes. Or the
chart ``c`` is split in two (``split_candidates``): a band across it, between the corners where
it must lie high and those where it must lie low, takes a label of another axis, a step between
two charts at their own heights. The split also breaks the LP's other way to be infeasible, a
cycle of plane orders that the input fixes (``info['rigid_cyclic']``: no boundary on it has a
turning point, so no free direction helps): the octopus's +Y chart runs over the top of one arm
and under the curl of another. A chart the free directions would turn inside out (a twisted arm
tip, ``info['inverted']``) is folded into a neighbour. A chart that climbs far enough along its
own axis to overlap itself in its plane (``info['crossing']``: the top of a helical tube) is
split between its highest and its lowest corners, into treads. Every candidate is made valid by the
repair's operators (``relupipe.polycube.repair.repair_labels``) and kept only when it is valid
and leaves fewer defects (zero-length boundaries, then rigid cycles, then inverted charts); of
those, a realizable one, then the fewest defects, then the fewest charts closed into an annulus,
then the most fidelity wins (the tray: the split, fidelity 0.9939, whose polycube has isometric
distortion 1.06, before the fold, 0.9972, which closes the ledge top around the recess: 1.24).
Returns the input unchanged when it is already realizable, invalid, or no candidate realizes it.
"""

from __future__ import annotations

import numpy as np

from relupipe.mesh.graph import ring_grow, touching
from relupipe.polycube.charts import chart_graph, label_fidelity
from relupipe.polycube.target import solve_target


def target_of(mesh, labels):
    """(chart graph, Target) of a per-face labeling; Target None when the labeling is invalid."""
    graph = chart_graph(mesh, labels)
    if not graph.valid:
        return graph, None
    return graph, solve_target(mesh, labels, graph.face_chart, graph)


def collapse_candidates(mesh, graph, labels, boundary, widths):
    """Relabelings that remove ``boundary`` (an id in ``graph.boundaries``) by folding a band of
    one of its charts into a chart of the third axis at its ends: for each of its two charts
    ``s``, each label of the third axis at its ends, and each ring count ``k`` in ``widths``
    (None: the whole chart), the faces of ``s`` within ``k`` vertex rings of the boundary take
    that label. Yields (side, label, k, labels)."""
    b = graph.boundaries
    pv = b.polyline_vertices(boundary)
    e = int(b.axis[boundary])
    F = mesh.faces
    chart = graph.face_chart
    ends = np.zeros(mesh.n_vertices, dtype=bool)
    ends[[pv[0], pv[-1]]] = True
    at_end = touching(F, ends) & (graph.chart_label[chart] // 2 == e)
    if not at_end.any():
        return
    # the labels the band can fold onto, the one covering most of the faces at the ends first
    w = np.bincount(labels[at_end], weights=mesh.face_areas[at_end], minlength=6)
    targets = [int(t) for t in np.argsort(-w, kind="stable") if w[t] > 0]
    on = np.zeros(mesh.n_vertices, dtype=bool)
    on[pv] = True
    for side in b.charts[boundary]:
        inside = chart == side
        seed = np.flatnonzero(touching(F, on) & inside)
        bands, last = [], -1
        for k in widths:
            faces = np.flatnonzero(inside) if k is None else ring_grow(mesh, seed, inside, k)
            if len(faces) != last:
                bands.append((k, faces))
                last = len(faces)
            if len(faces) == np.count_nonzero(inside):
                break  # the chart is used up
        for target in targets:
            for k, faces in bands:
                new = labels.copy()
                new[faces] = target
                yield int(side), target, k, new


def split_sites(graph, target):
    """Groups of charts that would have to lie at two heights, each as (axis, group, corners
    where it must lie above, corners where it must lie below).

    A cycle of the input's plane orders (``target.info['rigid_orders']``: boundaries without a
    turning point, so no free direction breaks it) enters each of its groups ``G`` (of axis
    ``d``) at corners where ``G`` must lie above the group below, and leaves it at corners where
    ``G`` must lie below the next: ``G`` is a chart spanning two heights (an octopus's +Y chart
    over the top of one arm and under the curl of another). A zero-length boundary (both ends on
    ``G``, ``target.info['degenerate']``) is the shortest such cycle: its two ends."""
    sites = []
    b = graph.boundaries
    for i in target.info.get("degenerate", []):
        e = int(b.axis[i])
        pv = b.polyline_vertices(i)
        if e >= 0 and not b.closed[i] and target.var[e][pv[0]] >= 0:
            sites.append((e, int(target.var[e][pv[0]]), np.array([pv[0]]), np.array([pv[-1]])))
    orders = target.info.get("rigid_orders") or []
    if orders:
        R = np.array(orders, np.int64)  # (axis, lower group, higher group, boundary, lower corner, higher corner)
        for d, grp in np.unique(np.r_[R[:, [0, 1]], R[:, [0, 2]]], axis=0):
            above = R[(R[:, 0] == d) & (R[:, 2] == grp), 5]
            below = R[(R[:, 0] == d) & (R[:, 1] == grp), 4]
            if len(above) and len(below):
                sites.append((int(d), int(grp), above, below))
    return sites


def crossing_sites(mesh, graph, target, fraction: float = 0.25):
    """Split sites (as :func:`split_sites`) of the charts whose polygon edges cross
    (``target.info['crossing']``): a chart that climbs along its own axis on the input far enough
    to overlap itself in its plane (the top of a helical tube, a spiral over more than one turn)
    must be cut into treads at different heights. Per chart: the corners on it in the top and
    the bottom ``fraction`` of its input height range along its axis (all its vertices there
    when it has fewer than two corners), the chart's group along that axis."""
    F = np.asarray(mesh.faces, np.int64)
    V = np.asarray(mesh.vertices, float)
    corner = np.zeros(len(V), bool)
    corner[graph.boundaries.corners] = True
    sites = []
    for c in target.info.get("crossing", []):
        faces = graph.face_chart == c
        if not faces.any():
            continue
        d = int(graph.chart_label[c]) // 2
        vs = np.unique(F[faces])
        grp = int(target.var[d][vs[0]])
        pick = vs[corner[vs]] if np.count_nonzero(corner[vs]) >= 2 else vs
        x = V[pick, d]
        lo, hi = float(x.min()), float(x.max())
        if hi <= lo:
            continue
        sites.append((d, grp, pick[x >= hi - fraction * (hi - lo)], pick[x <= lo + fraction * (hi - lo)]))
    return sites


def split_candidates(mesh, labels, target, site, widths=(1, 2)):
    """Relabelings that split a group of charts at a ``split_sites`` site into two, each free to
    lie at its own height, with a step between them.

    The cut is the bisector between the site's two sets of corners (geodesic distance over the
    group's faces): a band of the group's faces along it (``k`` vertex rings, for each ``k`` in
    ``widths``) takes a label of another axis (each of the four is tried: the step's side is
    whichever the target and the repair accept). Yields (rings, label, labels)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    d, grp, a, b = site
    a, b = np.unique(a), np.unique(b)
    if np.intersect1d(a, b).size:
        return
    F = np.asarray(mesh.faces, np.int64)
    V = np.asarray(mesh.vertices, float)
    E = mesh.edges
    inside = (labels // 2 == d) & (target.var[d][F[:, 0]] == grp)
    on = np.zeros(len(V), bool)
    on[F[inside].ravel()] = True
    em = on[E[:, 0]] & on[E[:, 1]]
    length = np.linalg.norm(V[E[em, 0]] - V[E[em, 1]], axis=1)
    W = coo_matrix((length, (E[em, 0], E[em, 1])), shape=(len(V), len(V))).tocsr()
    da = dijkstra(W, directed=False, indices=a, min_only=True)
    db = dijkstra(W, directed=False, indices=b, min_only=True)
    reach = np.isfinite(da) & np.isfinite(db)
    with np.errstate(invalid="ignore"):
        side = np.where(reach, np.sign(da - db), np.nan)  # nan: reached from one set only, or neither
    fs = np.where(np.isnan(side[F]), 0.0, side[F])
    band = inside & (((fs.max(1) > 0) & (fs.min(1) < 0)) | (reach[F].all(1) & (side[F] == 0).any(1)))
    if not band.any():
        return
    seed = np.flatnonzero(band)
    last = -1
    for k in widths:
        faces = ring_grow(mesh, seed, inside, k)
        if len(faces) == last or len(faces) == np.count_nonzero(inside):
            break
        last = len(faces)
        for lab in (2 * x + s for x in range(3) if x != d for s in (0, 1)):
            new = labels.copy()
            new[faces] = lab
            yield k, lab, new


def non_disk_charts(mesh, graph) -> int:
    """How many charts of ``graph`` are not disks (Euler characteristic V - E + F of the chart's
    faces other than 1: an annulus, a chart with a handle). A relabeling may close a chart
    around another (a band folded onto a chart that wraps around an arm); the map's start (a
    Tutte-like solve per chart) and the untangling need disks."""
    F = np.asarray(mesh.faces, np.int64)
    fc = graph.face_chart
    n = graph.n_charts
    nv = np.bincount(np.unique(fc[:, None] * mesh.n_vertices + F, axis=None) // mesh.n_vertices, minlength=n)
    ne = np.bincount(np.unique(fc[:, None] * len(mesh.edges) + mesh.face_edges, axis=None) // len(mesh.edges),
                     minlength=n)
    chi = nv - ne + np.bincount(fc, minlength=n)
    return int(np.count_nonzero(chi != 1))


def _defects(target) -> tuple[int, int, int]:
    """What keeps ``target`` from existing, in the order realize_labels removes it: zero-length
    boundaries, boundaries on cycles of the input's plane orders, charts the free directions turn
    inside out (1 for any other reason, 0 when the target exists)."""
    if target.feasible:
        return (0, 0, 0)
    i = target.info
    deg, rig = len(i.get("degenerate", [])), len(i.get("rigid_cyclic", []))
    return (deg, rig, len(i.get("inverted", [])) or int(not deg and not rig))


def realize_labels(mesh, labels, *, widths=(1, 2, 4, 8, 16, None), merge_area: float = 0.01,
                   rounds: int = 8, split_widths=(1, 2), max_evaluations: int = 300) -> tuple[np.ndarray, dict]:
    """A valid labeling whose target polycube exists, near ``labels`` (module docstring).

    Each round takes the first defect of the target (:func:`_defects`) and tries the relabelings
    that may remove it: for a zero-length boundary or a cycle of the input's plane orders, the
    ``split_candidates`` of the groups that would have to lie at two heights (``split_sites``,
    ``split_widths`` rings) and the ``collapse_candidates`` of the boundaries (``widths`` in
    vertex rings, None the whole chart; at most four sites and four boundaries a round); for a
    chart the free directions turn inside out, the collapse candidates of (four of) its
    boundaries (the octopus's 1% surface: the fold that realizes it is of the neighbour). Each
    is made valid by the repair's operators (``max_merge_area`` ``merge_area``); of those that
    are valid and leave fewer defects (zero-length boundaries first, then rigid cycles, then
    inverted charts), the one whose target exists, then with the fewest defects, then with the
    fewest charts closed into an annulus (:func:`non_disk_charts`), then with the most fidelity
    wins. At most ``max_evaluations`` candidates are evaluated in all (a count, so the result
    does not depend on the machine; the octopus's 7.5k-face surface counts 111, of which 48
    distinct labelings need a target: a labeling met again, before or after its repair, is
    solved once). A labeling whose chart polygons cross (``target.info['crossing']``: a chart
    overlapping itself in its plane, the top of a helical tube) gets the split candidates of
    those charts between their highest and lowest corners (:func:`crossing_sites`), a split
    that moves the crossing onto other charts split again there (up to three splits in one
    candidate: the tube's bottom spiral crosses once its top is cut). A labeling whose target is
    missing for another reason is left as it is (``reason`` says so). Returns
    labels and a report (``realized``, ``rounds``, ``degenerate`` / ``cyclic`` /
    ``rigid_cyclic`` before, fidelity before / after, ``changed_faces``, ``folded`` and
    ``split``: what each round changed).
    """
    from relupipe.polycube.repair import repair_labels

    labels = np.asarray(labels, dtype=np.int64).copy()
    graph, target = target_of(mesh, labels)
    report = {"valid": graph.valid, "realized": bool(target is not None and target.feasible)}
    if target is None or target.feasible:
        return labels, report

    report.update(degenerate=len(target.info.get("degenerate", [])), cyclic=len(target.info.get("cyclic", [])),
                  rigid_cyclic=len(target.info.get("rigid_cyclic", [])), reason=target.reason,
                  fidelity_before=label_fidelity(mesh, labels), rounds=0, evaluated=0)
    current, cur_graph, cur_target = labels, graph, target
    bad = _defects(target)
    holes = non_disk_charts(mesh, graph)

    def candidates(cur, g, t):
        info = t.info
        if info.get("degenerate") or info.get("rigid_cyclic"):
            for site in split_sites(g, t)[:4]:
                for k, lab, new in split_candidates(mesh, cur, t, site, split_widths):
                    yield {"split": {"axis": site[0], "group": site[1], "label": lab, "rings": k}}, new
            for bd in (info.get("degenerate") or info["rigid_cyclic"])[:4]:
                for side, lab, k, new in collapse_candidates(mesh, g, cur, bd, widths):
                    yield {"folded": {"chart": side, "label": lab, "rings": k}}, new
        elif info.get("crossing"):  # a chart overlapping itself in its plane: cut it into treads
            yield from crossing_splits(cur, g, t, [], 3)
        elif info.get("inverted"):  # fold the inside-out chart, or a neighbour, at (four of) its boundaries
            chart = info["inverted"][0]
            for bd in np.flatnonzero((g.boundaries.charts == chart).any(1))[:4]:
                for side, lab, k, new in collapse_candidates(mesh, g, cur, int(bd), widths):
                    yield {"folded": {"chart": side, "label": lab, "rings": k}}, new

    def crossing_splits(cur, g, t, done, depth):
        # a split that moves the crossing onto other charts (the helix's top spiral cut into
        # treads: its bottom spiral crosses next) is split again there, ``depth`` splits in all
        for site in crossing_sites(mesh, g, t)[:4]:
            for k, lab, new in split_candidates(mesh, cur, t, site, split_widths):
                what = done + [{"axis": site[0], "group": site[1], "label": lab, "rings": k}]
                yield {"split": what if len(what) > 1 else what[0]}, new
                if depth <= 1 or report["evaluated"] >= max_evaluations:
                    continue
                raw = key_of(new)
                if raw not in repaired:
                    repaired[raw] = repair_labels(mesh, new, max_merge_area=merge_area)[0].astype(np.int8)
                rep = repaired[raw].astype(np.int64)
                g2, t2 = target_of(mesh, rep)
                if (t2 is not None and not t2.feasible and t2.info.get("crossing")
                        and not set(t2.info["crossing"]) & set(t.info["crossing"])):
                    yield from crossing_splits(rep, g2, t2, what, depth - 1)

    # The repair and the target are functions of the labels alone: candidates that coincide
    # (before or after the repair, within a round or across rounds) are solved once. Labels are
    # kept as int8 bytes (0..5), and of a target only what ranks it, so the caches stay small
    # (a few MB at 20k faces and 300 evaluations).
    def key_of(lab):
        return lab.astype(np.int8).tobytes()

    repaired = {}  # key: repaired labels (int8)
    solved = {key_of(labels): (True, bad, False, holes)}  # key: (valid, defects, feasible, non-disk charts or None)
    for r in range(1, rounds + 1):
        best = None
        seen = set()  # repaired labelings of this round: one seen again has the same key, so cannot win
        for what, trial in candidates(current, cur_graph, cur_target):
            if report["evaluated"] >= max_evaluations:
                break
            raw = key_of(trial)
            if raw not in repaired:
                repaired[raw] = repair_labels(mesh, trial, max_merge_area=merge_area)[0].astype(np.int8)
            trial = repaired[raw].astype(np.int64)
            report["evaluated"] += 1
            h = key_of(trial)
            if h in seen:
                continue
            seen.add(h)
            fid = label_fidelity(mesh, trial)
            # a realizable best keeping every chart a disk loses only to a realizable candidate
            # with more fidelity: one with no more needs no target (the key's lower bound for
            # it, (False, (0, 0, 0), 0, -fid), is not below the best's)
            if best is not None and best[0][:3] == (False, (0, 0, 0), 0) and not -fid < best[0][3]:
                continue
            tg = tt = None
            if h not in solved:
                tg, tt = target_of(mesh, trial)
                solved[h] = (tt is not None, None if tt is None else _defects(tt),
                             tt is not None and tt.feasible, None)
            valid, left, feasible, nd = solved[h]
            if not valid:
                continue
            if not left < bad:
                continue  # no progress
            # a chart closed into an annulus (a band folded onto a chart that wraps around an
            # arm) ranks after one without: the map onto an annulus may fold (octopus: 14 flipped
            # faces, against none for the split that kept every chart a disk)
            if nd is None:
                if tg is None:  # solved in an earlier round: the graph again (the target is not needed yet)
                    tg = chart_graph(mesh, trial)
                nd = non_disk_charts(mesh, tg)
                solved[h] = (valid, left, feasible, nd)
            closed = max(nd - holes, 0)
            key = (not feasible, left, closed, -fid)
            if best is None or key < best[0]:
                if tt is None:  # solved in an earlier round: solve again (deterministic) for its graph and target
                    tg, tt = target_of(mesh, trial)
                best = (key, trial, tg, tt, what)
        if best is None:
            break
        _, current, cur_graph, cur_target, what = best  # (in ``solved`` already)
        bad = _defects(cur_target)
        report["rounds"] = r
        for k, v in what.items():
            report.setdefault(k, []).append(v)
        if cur_target.feasible:
            report.update(realized=True, fidelity_after=label_fidelity(mesh, current),
                          changed_faces=int(np.count_nonzero(current != labels)))
            return current, report
    return labels, report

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
the chart meets the plane's chart along a longer boundary with distinct corner planes. Every
candidate is made valid by the repair's operators (``relupipe.polycube.repair.repair_labels``)
and kept only when it is valid and has fewer zero-length boundaries without more boundaries on
cycles of plane orders (the LP's other way to be infeasible, ``info['cyclic']``, which this does
not fix); of those, a realizable one, then the one with the most fidelity wins. Returns the input
unchanged when it is already realizable, invalid, or no candidate realizes it.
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


def realize_labels(mesh, labels, *, widths=(1, 2, 4, 8, 16, None), merge_area: float = 0.01,
                   rounds: int = 8) -> tuple[np.ndarray, dict]:
    """A valid labeling whose target polycube exists, near ``labels`` (module docstring).

    Each round takes the first zero-length boundary and tries its ``collapse_candidates``
    (``widths`` in vertex rings, None the whole chart), each made valid by the repair's operators
    (``max_merge_area`` ``merge_area``); of those that are valid, leave fewer zero-length
    boundaries and put no more boundaries on cycles of plane orders, the one whose target exists,
    then with the fewest left, then with the most fidelity wins. A labeling whose LP is
    infeasible for a cycle alone is left as it is (``reason`` says so). Returns labels and a
    report (``realized``, ``rounds``, ``degenerate`` / ``cyclic`` before, fidelity before / after,
    ``changed_faces``, ``folded``: chart, label and rings of each change).
    """
    from relupipe.polycube.repair import repair_labels

    labels = np.asarray(labels, dtype=np.int64).copy()
    graph, target = target_of(mesh, labels)
    report = {"valid": graph.valid, "realized": bool(target is not None and target.feasible)}
    if target is None or target.feasible:
        return labels, report

    def counts(t):
        return len(t.info.get("degenerate", [])), len(t.info.get("cyclic", []))

    bad, cyc = counts(target)
    report.update(degenerate=bad, cyclic=cyc, reason=target.reason, fidelity_before=label_fidelity(mesh, labels),
                  rounds=0, evaluated=0)
    current, cur_graph, cur_target = labels, graph, target
    for r in range(1, rounds + 1):
        if not bad:
            break  # infeasible for a cycle of plane orders: not a zero-length boundary
        best = None
        for side, lab, k, trial in collapse_candidates(mesh, cur_graph, current,
                                                      cur_target.info["degenerate"][0], widths):
            trial, _ = repair_labels(mesh, trial, max_merge_area=merge_area)
            report["evaluated"] += 1
            tg, tt = target_of(mesh, trial)
            if tt is None:
                continue
            left, left_cyc = (0, 0) if tt.feasible else counts(tt)
            if not tt.feasible and (left >= bad or left_cyc > cyc):
                continue  # no progress
            key = (not tt.feasible, left, -label_fidelity(mesh, trial))
            if best is None or key < best[0]:
                best = (key, trial, tg, tt, side, lab, k)
        if best is None:
            break
        _, current, cur_graph, cur_target, side, lab, k = best
        bad, cyc = (0, 0) if cur_target.feasible else counts(cur_target)
        report["rounds"] = r
        report.setdefault("folded", []).append({"chart": side, "label": lab, "rings": k})
        if cur_target.feasible:
            report.update(realized=True, fidelity_after=label_fidelity(mesh, current),
                          changed_faces=int(np.count_nonzero(current != labels)))
            return current, report
    return labels, report

"""Make an invalid field cut valid by patching the field where it is wrong.

When the exact cut of the optimized field (``boundaries``) is not a valid polycube labeling
(a sliver chart, a chart with three neighbours, a bad corner), the usual way out is to
repair the per-face labels and drop the cut: every boundary then zig-zags along mesh edges,
also the ones the optimization had made straight. This stage keeps them:

1. the per-face labels of the cut are repaired (``repair`` stage operators) into a valid
   target labeling T (when they cannot be, T is the valid labeling an earlier repair stage
   left in ``extras['valid_labels']``);
2. the faces where the cut disagrees with T (some sub-face with another label) are found,
   and at their vertices (grown by ``rings``) the field is replaced by the tie field of T
   (``labels`` initializer with ``ties``: +1 on every label a vertex touches), so the argmax
   there is exactly T, with boundaries on T's edges;
3. the mesh is cut again (with the boundaries stage's cut options, ``extras['cut_options']``);
   while it is still invalid the patch grows by one ring of faces
   around the disagreements (at worst the whole field becomes T's tie field, whose cut is T).

Elsewhere the optimized boundaries, inside triangles, are kept. Metrics: whether the cut was
valid before, the rounds, the fraction of vertices patched, the repair operators used.
"""

from __future__ import annotations

import numpy as np


def _grow(mesh, faces_mask: np.ndarray, rings: int) -> np.ndarray:
    """Vertices of the marked faces, grown by ``rings`` vertex rings."""
    from relupipe.mesh.graph import ring_grow, touching

    faces = ring_grow(mesh, np.flatnonzero(faces_mask), np.ones(mesh.n_faces, dtype=bool), rings + 1)
    verts = np.zeros(mesh.n_vertices, dtype=bool)
    verts[mesh.faces[faces]] = True
    return verts


def faces_to_patch(mesh, cut, graph, face_labels: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(M,) bool: input faces whose label (the one covering most of the face) is not
    ``target``'s, or that hold part of an invalid chart of the cut (fewer than 4 neighbours, or
    the smaller of two opposite-label charts side by side) or touch an invalid corner."""
    bad = face_labels != target
    parent = np.asarray(cut.face_attributes["parent"], dtype=np.int64)
    n_nbr = np.array([len(n) for n in graph.chart_neighbors], dtype=np.int64)
    bad_chart = n_nbr < 4
    if len(graph.adjacency):
        lab = graph.chart_label[graph.adjacency]
        pairs = graph.adjacency[lab[:, 0] // 2 == lab[:, 1] // 2]  # +X/-X, +Y/-Y, +Z/-Z next to each other
        smaller = np.where(graph.chart_area[pairs[:, 0]] <= graph.chart_area[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
        bad_chart[smaller] = True
    bad[parent[bad_chart[graph.face_chart]]] = True
    corners = graph.corner_vertices[~graph.corner_valid]
    if len(corners):
        at = np.zeros(cut.n_vertices, dtype=bool)
        at[corners] = True
        bad[parent[touching(cut.faces, at)]] = True
    return bad


def repair_field_cut(mesh, field: np.ndarray, cut, labels: np.ndarray, *, fallback_labels=None,
                     cut_options: dict | None = None, rings: int = 1, max_rounds: int = 8,
                     tie_offset: float = 0.1) -> tuple[dict, tuple | None]:
    """Patch ``field`` where its ``cut`` is not a valid labeling, as the module docstring says.
    ``labels``: the cut's per-face labels on ``mesh``; ``fallback_labels``: a valid labeling of
    ``mesh`` to aim at when the repaired one is not valid. Returns the report and, when the
    patched field's cut is valid, ``(field, cut result, chart graph)``."""
    from relupipe.field.cut import cut_by_field
    from relupipe.field.init import field_from_labels
    from relupipe.polycube.charts import chart_graph
    from relupipe.polycube.repair import repair_with_schedule

    field = np.asarray(field, dtype=np.float64)
    graph = chart_graph(cut, cut.face_attributes["label"])
    report: dict = {"cut_valid_before": bool(graph.valid)}
    if report["cut_valid_before"]:
        report.update(rounds=0, patched_vertex_fraction=0.0, valid=True)
        return report, None
    labels = np.asarray(labels, dtype=np.int64)
    target, rep = repair_with_schedule(mesh, labels)
    report["repair"] = {"operators": rep["operators"], "max_merge_area": rep["max_merge_area"]}
    if not chart_graph(mesh, target).valid:
        last = fallback_labels  # an earlier repair stage's valid labeling
        if last is None or len(last) != mesh.n_faces or not chart_graph(mesh, np.asarray(last)).valid:
            report.update(rounds=0, valid=False, reason="the repaired face labeling is not valid either")
            return report, None
        target = np.asarray(last, dtype=np.int64)
        report["target"] = "last valid labeling (earlier repair stage)"
    tie = field_from_labels(mesh, target, C=field.shape[1], smooth=0, ties=True, tie_offset=tie_offset)
    patched = np.zeros(mesh.n_vertices, dtype=bool)
    bad = faces_to_patch(mesh, cut, graph, labels, target)
    valid = False
    rounds = 0
    res = None
    for rounds in range(1, max_rounds + 1):
        patched |= _grow(mesh, bad, rings + rounds - 1)
        f = np.where(patched[:, None], tie, field)
        res = cut_by_field(mesh, f, **(cut_options or {}))  # as the boundaries stage cut
        graph = chart_graph(res.mesh, res.mesh.face_attributes["label"])
        if graph.valid:
            valid = True
            break
        bad |= faces_to_patch(mesh, res.mesh, graph, res.face_labels, target)
    report.update(rounds=rounds, patched_vertex_fraction=float(patched.mean()), valid=valid)
    return report, ((f, res, graph) if valid else None)

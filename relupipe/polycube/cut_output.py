"""The state's cut: take a re-cut of the field into the state, and write the cut's files
(cut.ply, cut_labels.txt, boundaries.obj / .ply / .vtk, boundaries.json)."""

from __future__ import annotations

import numpy as np


def adopt_cut(state, res, graph) -> None:
    """Make a later re-cut (``relupipe.field.cut.CutResult`` and its chart graph) the state's cut, as
    the boundaries stage leaves one; its files are rewritten when that stage wrote them."""
    state.cut_mesh = res.mesh
    state.boundaries = graph.boundaries
    state.labels = res.face_labels
    state.extras["chart_graph"] = graph
    state.extras["cut_face_labels"] = res.face_labels.copy()
    if "boundaries" in state.metrics and state.metrics["boundaries"].get("files"):
        write_cut(state, res.mesh, graph.boundaries)


def write_cut(state, cut, boundaries) -> list[str]:
    """cut.ply (label colours on faces and vertices), cut_labels.txt, boundaries.obj / .ply /
    .vtk and boundaries.json."""
    from relupipe.atomic import write_json, write_lines

    labels = cut.face_attributes["label"]
    write_labelled_mesh(cut, labels, state.path("cut.ply"))
    write_lines(state.path("cut_labels.txt"), labels)
    write_boundaries_obj(state.path("boundaries.obj"), boundaries)
    write_boundary_edges(state.path("boundaries.ply"), boundaries)
    write_boundary_edges(state.path("boundaries.vtk"), boundaries)
    write_json(state.path("boundaries.json"), boundaries.to_json())
    return ["cut.ply", "cut_labels.txt", "boundaries.obj", "boundaries.ply", "boundaries.vtk", "boundaries.json"]


def write_labelled_mesh(mesh, labels, path) -> None:
    """``mesh`` with its attributes, faces coloured by label and vertices by the label with the
    largest incident area (open3d and other viewers read vertex colours only)."""
    from relupipe.mesh.graph import vertex_labels
    from relupipe.mesh.io import write_mesh
    from relupipe.render.colors import label_colors_u8

    labels = np.asarray(labels, dtype=np.int64)
    write_mesh(mesh, path, face_colors=label_colors_u8(labels),
               vertex_colors=label_colors_u8(vertex_labels(mesh, labels)))


def write_boundary_edges(path, boundaries) -> None:
    """Every boundary segment as a line (PLY ``edge`` element or VTK line cell) with properties
    ``boundary`` (its component), ``label_a`` / ``label_b`` (the two charts' labels), ``axis``
    and a colour (red where ``axis`` is -1, between opposite labels; black else)."""
    from relupipe.mesh.io import write_edges

    points = np.asarray(boundaries.points, dtype=np.float64).reshape(-1, 3)
    segs, comp = [], []
    for b in range(len(boundaries)):
        lo, hi = int(boundaries.offsets[b]), int(boundaries.offsets[b + 1])
        idx = np.arange(lo, hi)
        if boundaries.closed[b] and hi - lo > 2:
            idx = np.append(idx, lo)
        if len(idx) >= 2:
            segs.append(np.column_stack([idx[:-1], idx[1:]]))
            comp.append(np.full(len(idx) - 1, b))
    edges = np.concatenate(segs) if segs else np.zeros((0, 2), dtype=np.int64)
    comp = np.concatenate(comp) if comp else np.zeros(0, dtype=np.int64)
    labels = np.asarray(boundaries.labels, dtype=np.int64).reshape(-1, 2)[comp]
    axis = np.asarray(boundaries.axis, dtype=np.int64)[comp]
    color = np.zeros((len(edges), 3), dtype=np.uint8)
    color[axis < 0, 0] = 255
    write_edges(path, points, edges, {"boundary": comp, "label_a": labels[:, 0], "label_b": labels[:, 1],
                                      "axis": axis, "color": color})


def write_boundaries_obj(path, boundaries) -> None:
    """Boundaries as OBJ polylines: one object ``boundary_<id>_<label>_<label>`` with an ``l``
    line each (closed boundaries repeat their first vertex)."""
    from relupipe.atomic import write_text
    from relupipe.state import LABEL_NAMES

    lines = ["# relupipe boundaries: one polyline per boundary component between two charts"]
    lines += [f"v {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}" for p in boundaries.points]
    for b in range(len(boundaries)):
        lo, hi = int(boundaries.offsets[b]), int(boundaries.offsets[b + 1])
        idx = list(range(lo + 1, hi + 1))
        if boundaries.closed[b]:
            idx.append(lo + 1)
        la, lb = (LABEL_NAMES[int(x)] for x in boundaries.labels[b])
        lines.append(f"o boundary_{b}_{la}_{lb}")
        lines.append("l " + " ".join(map(str, idx)))
    write_text(path, "\n".join(lines) + "\n")


def rewrite_cut_mesh(state, cut, labels) -> None:
    """cut.ply and cut_labels.txt again, when the polycube refined the cut mesh (the polycube's
    faces stay those of cut.ply, in the same order); nothing when no cut.ply was written."""
    from pathlib import Path

    from relupipe.atomic import write_lines

    if state.out_dir is None or not (Path(state.out_dir) / "cut.ply").exists():
        return
    write_labelled_mesh(cut, labels, state.path("cut.ply"))
    write_lines(state.path("cut_labels.txt"), labels)

"""The state's cut: take a re-cut of the field into the state, and write the cut's files
(cut.ply, cut_labels.txt, boundaries.obj, boundaries.json)."""

from __future__ import annotations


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
    """cut.ply (label colours), cut_labels.txt, boundaries.obj and boundaries.json."""
    from relupipe.atomic import write_json, write_lines
    from relupipe.render.colors import label_colors_u8
    from relupipe.mesh.io import write_mesh

    labels = cut.face_attributes["label"]
    write_mesh(cut, state.path("cut.ply"), face_colors=label_colors_u8(labels))
    write_lines(state.path("cut_labels.txt"), labels)
    write_boundaries_obj(state.path("boundaries.obj"), boundaries)
    write_json(state.path("boundaries.json"), boundaries.to_json())
    return ["cut.ply", "cut_labels.txt", "boundaries.obj", "boundaries.json"]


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

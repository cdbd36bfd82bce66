"""The ``boundaries`` stage: exact argmax boundaries and the conforming cut mesh."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class BoundariesConfig(StageConfig):
    source: Literal["auto", "field", "labels"] = Field(
        "auto", description="What to cut along: 'field' (exact iso-lines f_i = f_j inside triangles), "
                            "'labels' (a per-face labeling: boundaries on mesh edges), or 'auto' "
                            "(the field when there is one, else the labels).")
    tie_break: float = Field(1e-9, ge=0, le=1e-3, description="Relative per-channel offset resolving exact "
                                                              "ties in favour of the lower channel (0: none).")
    snap: float = Field(1e-6, ge=0, le=0.1, description="Edge points closer than this fraction of their edge "
                                                       "to a vertex become that vertex (no sliver sub-faces).")
    snap_value: float = Field(1e-6, ge=0, le=0.1, description="Edge points next to a vertex with |f_i - f_j| "
                                                             "below this times max|field| become that vertex.")
    retries: int = Field(3, ge=1, le=10, description="Tie-break patterns tried when a cut is not conforming.")
    write: bool = Field(True, description="Write cut.ply, cut_labels.txt, boundaries.obj/.ply/.vtk and boundaries.json.")


class Boundaries(Stage):
    """Cut the mesh along the exact argmax boundaries of the field (or along a face labeling).

    With a field (N, C): every triangle is split into the argmax regions of the interpolated
    field (half-plane clipping ``f_l >= f_k``, ``relupipe.field.cut.cut_by_field``); split points are
    shared by the triangles on both sides, so a closed mesh gives a closed cut mesh of the same
    area. With labels only, the cut mesh is the mesh and boundaries follow its edges.

    Writes ``cut_mesh`` (face attributes ``label`` and ``parent``, vertex attribute ``kind``:
    0 mesh vertex, 1 edge point, 2 triple point), ``boundaries``
    (``relupipe.polycube.charts.Boundaries``: one polyline per boundary component between two charts)
    and ``labels`` (per face of ``mesh``: the label covering most of its area), and
    ``extras['cut_options']`` (tie_break, retries, snap, snap_value) for later field re-cuts.
    """

    Config = BoundariesConfig
    reads = ("mesh",)
    reads_optional = ("field", "labels")  # source auto: the field if any, else the labels
    writes = ("cut_mesh", "boundaries", "labels", "metrics", "files")

    def run(self, state) -> None:
        import numpy as np

        from relupipe.polycube.charts import chart_graph
        from relupipe.field.cut import cut_by_field, cut_by_labels
        from relupipe.errors import StageError
        from relupipe.polycube.cut_output import write_cut

        cfg = self.config
        mesh = state.require("mesh")
        source = cfg.source
        if source == "auto":
            source = "field" if state.field is not None else "labels"
        options = {"tie_break": cfg.tie_break, "retries": cfg.retries, "snap": cfg.snap,
                   "snap_value": cfg.snap_value}
        state.extras["cut_options"] = options  # for later re-cuts of a (patched) field: field_repair, straighten
        if source == "field":
            field = np.asarray(state.require("field"), dtype=np.float64)
            if field.ndim != 2 or field.shape[0] != mesh.n_vertices:
                raise StageError(f"field has shape {field.shape}, expected ({mesh.n_vertices}, C)",
                                 stage=state.current_stage, field="field")
            if field.shape[1] != 6:
                raise StageError(f"field has {field.shape[1]} channels; polycube labels need 6 "
                                 "(+X -X +Y -Y +Z -Z)", stage=state.current_stage, field="field")
            res = cut_by_field(mesh, field, **options)
        else:
            if state.labels is None:
                raise StageError("needs a 'field' or 'labels', which no earlier stage produced",
                                 stage=state.current_stage, field="labels")
            labels = np.asarray(state.labels, dtype=np.int64).reshape(-1)
            if len(labels) != mesh.n_faces or labels.min() < 0 or labels.max() > 5:
                raise StageError(f"labels must be {mesh.n_faces} integers in 0..5",
                                 stage=state.current_stage, field="labels")
            res = cut_by_labels(mesh, labels)
        cut = res.mesh
        graph = chart_graph(cut, cut.face_attributes["label"])
        state.cut_mesh = cut
        state.boundaries = graph.boundaries
        state.labels = res.face_labels
        state.extras["chart_graph"] = graph
        state.extras["cut_face_labels"] = res.face_labels.copy()  # charts: were labels changed since?
        kinds = np.bincount(res.vertex_kind, minlength=3)
        info = {
            "source": source,
            "cut_vertices": cut.n_vertices,
            "cut_faces": cut.n_faces,
            "edge_points": int(kinds[1]),
            "triple_points": int(kinds[2]),
            "n_boundaries": len(graph.boundaries),
            "n_boundary_segments": int(len(graph.boundaries.edges)),
            "cut_closed": bool(cut.is_closed),
            "input_closed": bool(mesh.is_closed),
            "cut_area_rel_error": float(abs(cut.area - mesh.area) / mesh.area) if mesh.area > 0 else 0.0,
            "cut_nonconforming_edges": int(res.nonconforming_edges),
            "tie_break_attempts": int(res.attempts),
            "zero_area_subfaces": int(np.count_nonzero(cut.face_areas <= 1e-14 * max(mesh.area, 1e-300))),
        }
        if cfg.write:
            info["files"] = write_cut(state, cut, graph.boundaries)
        state.metrics["boundaries"] = info

"""The ``charts`` stage: chart graph, polycube validity and labeling metrics."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class ChartsConfig(StageConfig):
    corner_rule: Literal["validity_first", "strict"] = Field(
        "validity_first", description="Valid corners: 'validity_first' (axis counts all even or all odd: "
                                      "XYZ valence 3, XXYY valence 4) or 'strict' (exactly 3 charts of 3 axes).")
    tiny_chart_fraction: float = Field(1e-3, ge=0, le=1, description="Charts with less than this fraction of "
                                                                     "the total area count as tiny.")
    write: bool = Field(True, description="Write charts.json (and cut.ply again, with a 'chart' face property).")
    polycube_target: bool = Field(True, description="Also solve the target polycube's LP (relupipe.polycube.target): "
                                                    "metrics polycube_target says whether a polycube with these charts "
                                                    "exists (best_of can rank on it), with the reason when not.")


class Charts(Stage):
    """Charts, boundaries, corners and validity of the labeling, with its metrics.

    Works on ``cut_mesh`` (its ``label`` face attribute) when there is one, else on ``mesh`` +
    ``labels`` (``relupipe.polycube.charts.chart_graph``); also on ``mesh`` + ``labels`` when a stage
    changed ``labels`` after the cut (a repair after ``boundaries``), the cut being stale then. Writes ``cut_mesh.face_attributes['chart']``
    (or a cut mesh equal to the mesh), ``charts`` (``relupipe.polycube.charts.ChartGraph``) and
    ``metrics['charts']``: fidelity (area-weighted mean of n . axis; Evocube's and
    validity-first's unweighted forms), chart / tiny chart / boundary / corner counts,
    validity counts and ``valid``, boundary planarity RMS per boundary component over the
    bounding-box diagonal, area fraction per label, and (``polycube_target``) whether the target
    polycube exists for a valid labeling (``polycube_target_reason`` when not).
    ``metrics['valid']`` repeats the flag.
    """

    Config = ChartsConfig
    reads = ("mesh", "labels")
    reads_optional = ("cut_mesh",)
    writes = ("cut_mesh", "charts", "boundaries", "metrics", "files")

    def run(self, state) -> None:
        import numpy as np

        from relupipe.polycube.charts import chart_graph, labeling_metrics
        from relupipe.field.cut import cut_by_labels
        from relupipe.errors import StageError

        cfg = self.config
        cut = state.cut_mesh
        source = "cut_mesh"
        seen = state.extras.get("cut_face_labels")
        if cut is not None and seen is not None and state.labels is not None and state.mesh is not None \
                and len(state.labels) == len(seen) and not np.array_equal(np.asarray(state.labels), seen):
            cut = None  # labels changed after the cut (e.g. a repair stage): chart the new labels
            source = "labels (changed after the cut)"
        if cut is None:
            if source == "cut_mesh":
                source = "labels"
            mesh, labels = state.require("mesh", "labels")
            labels = np.asarray(labels, dtype=np.int64).reshape(-1)
            if len(labels) != mesh.n_faces:
                raise StageError(f"labels has {len(labels)} entries for {mesh.n_faces} faces",
                                 stage=state.current_stage, field="labels")
            cut = cut_by_labels(mesh, labels).mesh
            state.cut_mesh = cut
        if "label" not in cut.face_attributes:
            raise StageError("cut_mesh has no 'label' face attribute", stage=state.current_stage, field="cut_mesh")
        labels = np.asarray(cut.face_attributes["label"], dtype=np.int64)
        graph = chart_graph(cut, labels, corner_rule=cfg.corner_rule)
        cut.face_attributes["chart"] = graph.face_chart
        state.charts = graph
        state.boundaries = graph.boundaries
        field_mesh, field_labels = state.mesh, state.labels
        if field_mesh is None or field_labels is None or len(field_labels) != field_mesh.n_faces:
            field_mesh, field_labels = cut, labels
        metrics = labeling_metrics(cut, labels, graph, field_mesh=field_mesh, field_labels=field_labels,
                                   tiny_chart_fraction=cfg.tiny_chart_fraction)
        metrics["source"] = source
        if cfg.polycube_target:
            from relupipe.polycube.target import solve_target

            target = solve_target(cut, labels, graph.face_chart, graph) if metrics["valid"] else None
            metrics["polycube_target"] = bool(target is not None and target.feasible)
            if target is None or not target.feasible:
                metrics["polycube_target_reason"] = target.reason if target is not None else "invalid labeling"
        if cfg.write:
            from relupipe.atomic import write_json
            from relupipe.polycube.cut_output import write_cut

            write_json(state.path("charts.json"), graph.to_json(cut))
            # the cut's files, always: after a re-cut of changed labels the boundaries stage's
            # cut_labels.txt and boundaries described another cut (4 lines too many on two conjoined boxes)
            metrics["files"] = ["charts.json"] + write_cut(state, cut, graph.boundaries)
        state.metrics["charts"] = metrics
        state.metrics["valid"] = metrics["valid"]

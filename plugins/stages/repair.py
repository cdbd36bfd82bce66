"""``repair``: make a per-face polycube labeling valid by local relabeling operators, or by a
penalized re-cut (``relupipe.polycube.repair``)."""

from __future__ import annotations


import numpy as np
from pydantic import Field

from relupipe.polycube.graphcut import Backend
from relupipe.polycube.repair import FaceChartGraph, recut_labels, repair_with_schedule
from relupipe.stage import Stage, StageConfig


class RepairConfig(StageConfig):
    max_rounds: int = Field(100, ge=0, le=1_000_000, description="at most this many operator applications")
    tiny_area: float = Field(0.002, ge=0, le=1, description="charts below this fraction of the total area are merged")
    max_merge_area: list[float] = Field(
        [0.01, 0.02, 0.05], min_length=1,
        description="charts with < 4 neighbours below this area fraction take a neighbour's label; "
                    "several values are tried in turn until the labeling is valid")
    min_faces: int = Field(0, ge=0, description="charts with fewer faces are merged too")
    strip_rings: int = Field(1, ge=1, le=1000, description="width in face rings of the strip inserted along an opposite-label boundary")
    corner_keep_labels: bool = Field(True, description="an invalid corner's new label is one already present around it")
    split_threshold: float | None = Field(
        None, ge=0, le=1, description="(off by default) large charts with < 4 neighbours: faces with n.a2 > t n.a1 take their second label a2")

    use_graphcut: bool = Field(
        False, description="first try re-running the graph cut on the invalid places with their labels forbidden")
    graphcut_rings: int = Field(2, ge=0, le=1000, description="graph-cut repair: free face rings around the invalid places")
    merge_always: bool = Field(False, description="accept chart merges even when the invalidity count does not drop")
    recut: bool = Field(
        False, description="also re-run the graph cut with growing costs on the invalid places' labels, put the "
                           "incoming charts back where validity allows, and keep whichever valid labeling fits the "
                           "normals better (for labels from the graph cut: penalized_graphcut, restore_charts)")
    backend: Backend = Field(
        "maxflow", description="the graph cut's max-flow (graph-cut repair, recut): maxflow (PyMaxflow, GPL) or gco "
                               "(GCO v3, research-only licence: pip install 'relupipe[gco]'); same energy, same labels")
    realize: bool = Field(
        False, description="also make the target polycube exist (relupipe.polycube.realize): a valid labeling "
                           "with a chart that would have to lie at two heights (a boundary of zero length, both its "
                           "ends on one plane of the third axis, or a cycle of plane orders the input fixes) has "
                           "that chart split by a step, or the collapsed step relabeled onto that plane, and a chart "
                           "turned inside out folded into a neighbour: of the changes that leave fewer such defects, "
                           "a realizable one, keeping every chart a disk, with the most fidelity")
    fallback: bool = Field(
        True, description="when the repaired labeling is still invalid, fall back to the last valid labeling of the "
                          "same mesh that an earlier repair stage produced (extras['valid_labels'])")


class Repair(Stage):
    """Make a per-face labeling valid: remove opposite-label boundaries, small charts, bad corners;
    with ``realize``, also split or fold the charts that keep its target polycube from existing."""

    Config = RepairConfig
    reads = ("mesh", "labels")
    reads_optional = ("cut_mesh", "extras")
    writes = ("labels", "cut_mesh", "boundaries", "extras", "metrics")

    def run(self, state) -> None:
        mesh, labels = state.require("mesh", "labels")
        c = self.config
        new, report = repair_with_schedule(
            mesh, labels, merge_areas=c.max_merge_area, max_rounds=c.max_rounds, tiny_area=c.tiny_area,
            min_faces=c.min_faces, strip_rings=c.strip_rings, corner_keep_labels=c.corner_keep_labels,
            split_threshold=c.split_threshold, use_graphcut=c.use_graphcut, graphcut_rings=c.graphcut_rings,
            merge_always=c.merge_always, graphcut_backend=c.backend)
        if c.recut:
            new, report = recut_labels(mesh, np.asarray(labels, dtype=np.int64), new, report,
                                       graphcut_backend=c.backend)
        from relupipe.polycube.charts import chart_graph

        if c.realize:
            from relupipe.polycube.realize import realize_labels

            new, report["realize"] = realize_labels(mesh, new)

        # the charts stage judges validity with relupipe.polycube.charts (validity-first corner rule);
        # judge the result the same way, and the cut mesh too when the field cut one
        cut = state.cut_mesh
        cut_valid = None
        if cut is not None and "label" in cut.face_attributes:
            cut_valid = bool(chart_graph(cut, np.asarray(cut.face_attributes["label"], dtype=np.int64)).valid)
            report["cut_valid"] = cut_valid
        valid = bool(chart_graph(mesh, new).valid)
        if valid:
            state.extras["valid_labels"] = new.copy()
        else:
            last = state.extras.get("valid_labels")
            if c.fallback and last is not None and len(last) == len(new):
                new = np.asarray(last, dtype=np.int64).copy()
                report["fallback"] = "last valid labeling (earlier repair stage)"
                report["after"] = FaceChartGraph(mesh, new).report()
        report["valid"] = valid or "fallback" in report
        changed = not np.array_equal(new, np.asarray(labels))
        if cut is not None and (changed or cut_valid is False):
            # the cut no longer matches the labels (or is invalid where the labels are not):
            # downstream stages (charts, polycube) use mesh + labels
            state.cut_mesh = None
            state.boundaries = None
            report["cut_dropped"] = True
        state.labels = new
        state.extras["labels"] = new  # for the labels initializer of the field
        # the field (if any) no longer matches the labels: stages downstream that need a field
        # must re-optimize it from the labels (labels initializer)
        # keyed by the stage's name, so that a second repair (repair_final) does not overwrite the first
        state.metrics.setdefault(self.name if self.name != type(self).__name__ else "repair", {}).update(report)

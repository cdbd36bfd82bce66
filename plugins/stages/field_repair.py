"""``field_repair``: make an invalid field cut valid by patching the field where it disagrees
with the repaired labels, so the optimized boundaries elsewhere survive
(``relupipe.polycube.field_repair``)."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.stage import Stage, StageConfig


class FieldRepairConfig(StageConfig):
    rings: int = Field(1, ge=0, le=1000, description="vertex rings added around the faces where the cut disagrees "
                                            "with the repaired labeling")
    max_rounds: int = Field(8, ge=1, le=10_000, description="re-cuts with a growing patch before giving up")
    tie_offset: float = Field(0.1, ge=0, lt=1, description="the tie field's offset (labels initializer); small "
                              "offsets leave near-ties at corners whose cut has sliver charts")


class FieldRepair(Stage):
    """Patch the field where its cut is invalid (tie field of the repaired labeling there), re-cut."""

    Config = FieldRepairConfig
    reads = ("mesh", "field", "cut_mesh")
    reads_optional = ("labels", "extras")
    writes = ("field", "cut_mesh", "boundaries", "labels", "extras", "metrics", "files")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.polycube.cut_output import adopt_cut
        from relupipe.polycube.field_repair import repair_field_cut

        cfg = self.config
        mesh, field, cut = state.require("mesh", "field", "cut_mesh")
        if "parent" not in cut.face_attributes or "label" not in cut.face_attributes:
            raise StageError("needs the cut of a field (run the boundaries stage on a field first)",
                             stage=state.current_stage, field="cut_mesh")
        report, result = repair_field_cut(
            mesh, field, cut, state.labels, fallback_labels=state.extras.get("valid_labels"),
            cut_options=state.extras.get("cut_options", {}), rings=cfg.rings, max_rounds=cfg.max_rounds,
            tie_offset=cfg.tie_offset)
        if result is not None:
            f, res, graph = result
            state.field = f.astype(np.float32)
            adopt_cut(state, res, graph)
        state.metrics[self.name] = report

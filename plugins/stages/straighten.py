"""``straighten``: move each boundary of a valid labeling onto a plane where that costs little
fidelity (``relupipe.polycube.straighten``: the bands, the planes tried, the cost rule)."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.stage import Stage, StageConfig, Workers


class StraightenConfig(StageConfig):
    rings: int = Field(2, ge=1, le=6, description="band half-width in vertex rings (widened by as many up to 3 "
                                                  "times when the plane leaves the band); the plane's distance "
                                                  "is scaled by the band's rings times the mean edge length")
    max_cost: float = Field(0.15, ge=0, description="fidelity given up per unit of boundary RMS (over the bbox "
                                                    "diagonal) gained, at most, for a boundary to be straightened")
    snap: float = Field(0.05, ge=0, le=0.2, description="edge points closer than this fraction of their edge to a "
                                                        "vertex become that vertex (at least the cut options' snap): "
                                                        "no sliver sub-faces for the polycube to squash")
    workers: Workers = Field(1, description="processes scoring the boundaries' moves, each alone "
                                            "('auto': one per core this process may use, at most "
                                            "RELUPIPE_WORKERS when set): the same scores, the same result")


class Straighten(Stage):
    """Set the field to each boundary's plane distance near it, where that costs little fidelity."""

    Config = StraightenConfig
    reads = ("mesh", "labels")
    reads_optional = ("field", "cut_mesh", "extras")
    writes = ("field", "cut_mesh", "boundaries", "labels", "extras", "metrics", "files")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.polycube.cut_output import adopt_cut
        from relupipe.polycube.straighten import straighten_boundaries

        cfg = self.config
        mesh, labels = state.require("mesh", "labels")
        labels = np.asarray(labels, dtype=np.int64)
        if len(labels) != mesh.n_faces:
            raise StageError(f"labels has {len(labels)} entries for {mesh.n_faces} faces",
                             stage=state.current_stage, field="labels")
        cut = state.cut_mesh
        if cut is None or "label" not in cut.face_attributes:
            raise StageError("needs a cut (run the boundaries stage first)", stage=state.current_stage,
                             field="cut_mesh")
        options = dict(state.extras.get("cut_options", {}))
        options["snap"] = max(options.get("snap", 0.0), cfg.snap)
        report, last = straighten_boundaries(mesh, labels, cut, state.field, options=options,
                                             rings=cfg.rings, max_cost=cfg.max_cost, workers=cfg.workers)
        if last is not None:
            f, res, graph = last
            if state.field is not None:  # without one, the cut is no field's: the labels' away from the bands
                state.field = f.astype(np.float32)
            adopt_cut(state, res, graph)
        state.metrics[self.name] = report

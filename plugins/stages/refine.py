"""``refine``: return from the ``coarsen`` stage's coarse mesh to the fine one, carrying the field.

For each fine vertex, the closest point of the coarse surface (open3d
``RaycastingScene.compute_closest_points``: face id and barycentric coordinates) gives the
field there by barycentric interpolation of the coarse field; a field linear in space is
reproduced up to the coarse mesh's distance to the fine vertices (times the field's
gradient). Vectorized, one closest-point query for all vertices.

The pins go back to the fine pin vertices (their original ids) and their values are imposed;
a pin set made on the coarse mesh (a ``pins`` stage between ``coarsen`` and ``refine``) moves
to the nearest fine vertices instead. ``state.labels`` becomes the per-face argmax of the
carried field (as ``optimize`` writes it), also left in ``extras["labels"]`` for a ``labels``
initializer; ``extras["valid_labels"]`` (the fine mesh's last valid labeling) is restored.
Metrics: vertices, the distances of the fine vertices to the coarse surface over the bbox
diagonal, seconds. A following ``optimize`` with ``initializer: field`` refines the field.
"""

from __future__ import annotations

import time

import numpy as np

from relupipe.stage import Stage, StageConfig


class Refine(Stage):
    """Restore the fine mesh kept by ``coarsen``; the field follows by closest-point barycentric interpolation."""

    Config = StageConfig
    reads = ("mesh",)
    reads_optional = ("pins", "field", "extras")
    writes = ("mesh", "pins", "field", "labels", "cut_mesh", "boundaries", "charts", "extras", "metrics", "files")

    def run(self, state) -> None:
        from plugins.stages.coarsen import nearest_distinct_vertices, transfer_field
        from plugins.stages.optimize import face_labels
        from relupipe.atomic import write_npy
        from relupipe.errors import StageError
        from relupipe.state import Pins

        fine = state.extras.get("fine_mesh")
        saved = state.extras.get("coarsen") or {}
        if fine is None:
            raise StageError("no fine mesh to return to; put a coarsen stage before refine",
                             stage=state.current_stage, field="mesh")
        coarse = state.require("mesh")
        t0 = time.perf_counter()
        field = state.field
        if field is not None:
            field = np.asarray(field, dtype=np.float64)
            if field.ndim != 2 or field.shape[0] != coarse.n_vertices:
                raise StageError(f"field has shape {field.shape}, expected ({coarse.n_vertices}, C) on the "
                                 "coarse mesh", stage=state.current_stage, field="field")

        # pins: the fine pins when the coarse ones are those coarsen made, else nearest fine vertices
        pins = state.pins
        coarse_pins = saved.get("coarse_pins")
        if pins is not None:
            same = coarse_pins is not None and np.array_equal(pins.vertices, coarse_pins.vertices) \
                and saved.get("pins") is not None and pins.values.shape == saved["pins"].values.shape
            if same:
                fine_pins = saved["pins"]
                pins = Pins(fine_pins.vertices.copy(), pins.values.copy(), tuple(pins.channel_names))
            else:
                ids = nearest_distinct_vertices(coarse.vertices[pins.vertices], fine.vertices)
                pins = Pins(ids, pins.values.copy(), tuple(pins.channel_names))

        info = {"vertices": [int(coarse.n_vertices), int(fine.n_vertices)],
                "faces": [int(coarse.n_faces), int(fine.n_faces)]}
        if field is not None:
            fine_field, dist = transfer_field(coarse, field, fine.vertices)
            if pins is not None and len(pins.vertices):
                if pins.values.shape[1] != fine_field.shape[1]:
                    raise StageError(f"pins have {pins.values.shape[1]} channels, the field {fine_field.shape[1]}",
                                     stage=state.current_stage, field="pins")
                fine_field[pins.vertices] = pins.values
            diag = max(fine.bbox_diagonal, 1e-300)
            info.update({"distance_max": float(dist.max() / diag), "distance_mean": float(dist.mean() / diag)})
            state.field = fine_field
            state.labels = face_labels(fine_field, fine.faces)
            state.extras["labels"] = state.labels
            write_npy(state.path("field_refined.npy"), fine_field)
        else:
            state.field = None
            state.labels = saved.get("labels")
            if saved.get("extras_labels") is not None:
                state.extras["labels"] = saved["extras_labels"]
        if saved.get("valid_labels") is not None:
            state.extras["valid_labels"] = saved["valid_labels"]
        elif len(state.extras.get("valid_labels", ())) != fine.n_faces:
            state.extras.pop("valid_labels", None)  # a repair on the coarse mesh: not this mesh's labeling
        state.pins = pins
        state.mesh = fine
        state.cut_mesh = state.boundaries = state.charts = None
        state.extras.pop("fine_mesh", None)
        state.extras.pop("coarsen", None)
        info["seconds"] = round(time.perf_counter() - t0, 4)
        state.metrics[self.name if self.name != type(self).__name__ else "refine"] = info

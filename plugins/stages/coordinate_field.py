"""The ``coordinate_field`` stage: the field [x, -x, y, -y, z, -z] (tests, demos, baselines)."""

from __future__ import annotations

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class CoordinateFieldConfig(StageConfig):
    center: bool = Field(True, description="Measure coordinates from the bounding-box centre.")
    normalize: bool = Field(True, description="Divide by half the bounding-box diagonal.")


class CoordinateField(Stage):
    """Set the field to the vertex coordinates, one channel per label: [x, -x, y, -y, z, -z].

    Its argmax regions are the six pyramids of a cube around the centre; on a sphere they give
    6 charts, 12 exactly planar boundaries and 8 corners: the reference labeling.
    """

    Config = CoordinateFieldConfig
    reads = ("mesh",)
    writes = ("field",)

    def run(self, state) -> None:
        import numpy as np

        mesh = state.require("mesh")
        X = mesh.vertices.copy()
        if self.config.center:
            X -= 0.5 * (X.min(axis=0) + X.max(axis=0))
        if self.config.normalize and mesh.bbox_diagonal > 0:
            X /= 0.5 * mesh.bbox_diagonal
        state.field = np.stack([X[:, 0], -X[:, 0], X[:, 1], -X[:, 1], X[:, 2], -X[:, 2]], axis=1)

"""Normal-driven initialization: each channel's value is the surface normal dotted with its axis.

Face normals are averaged to the vertices (area-weighted) and dotted with the channel axes
that the ``pins`` stage records in ``extras["channel_axes"]`` (the world label axes when it
is absent and C = 6), so argmax starts as the classic normal-based polycube labeling.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.errors import StageError
from relupipe.field.init import normal_field
from relupipe.stage import StageConfig
from relupipe.state import LABEL_AXES

from relupipe.initializer import Initializer


class NormalsInitConfig(StageConfig):
    scale: float = Field(1.0, gt=0, description="multiplies n . axis")
    smooth: int = Field(0, ge=0, le=100_000, description="rounds of neighbour averaging of the vertex normals")


class NormalsInit(Initializer):
    """Vertex normals (area-weighted face normals) dotted with the pins' channel axes."""

    Config = NormalsInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        axes = extras.get("channel_axes")
        if axes is None:
            if pins.n_channels != len(LABEL_AXES):
                raise StageError("initializer 'normals' needs extras['channel_axes'] (run the pins stage)",
                                 field="initializer")
            axes = LABEL_AXES
        axes = np.asarray(axes, dtype=np.float64)
        if axes.shape != (pins.n_channels, 3):
            raise StageError(f"channel_axes has shape {axes.shape}, expected ({pins.n_channels}, 3)",
                             field="initializer")
        f = self.config.scale * normal_field(mesh, axes, self.config.smooth)
        return self.impose(f, pins)

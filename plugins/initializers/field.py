"""Initialization from the current field (``state.field``): continue an earlier optimization.

The coarse-to-fine chain (``coarsen`` -> ``optimize`` -> ``refine`` -> ``optimize``) starts
its second optimization from the field ``refine`` carried to the fine mesh. ``optimize``
hands the state's field to initializers as ``extras["field"]``; it must have one row per
vertex of the mesh and one column per pin channel. The pins' values are imposed last.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.errors import StageError
from relupipe.stage import StageConfig

from relupipe.initializer import Initializer


class FieldInitConfig(StageConfig):
    scale: float = Field(1.0, gt=0, description="multiplies the field (before the pins are imposed)")


class FieldInit(Initializer):
    """Start from the current field (``state.field``), e.g. the one ``refine`` carried from a coarse mesh."""

    Config = FieldInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        field = extras.get("field") if extras else None
        if field is None:
            raise StageError("initializer 'field' needs a field, which no earlier stage produced "
                             "(run optimize, or coarsen/optimize/refine, first)", field="initializer")
        field = np.array(field, dtype=np.float64)
        C = pins.n_channels if pins is not None else field.shape[-1]
        if field.ndim != 2 or field.shape != (mesh.n_vertices, C):
            raise StageError(f"initializer 'field': the field has shape {field.shape}, expected "
                             f"{(mesh.n_vertices, C)} (vertices, channels); a refine stage must bring a "
                             "coarse field back to this mesh", field="initializer")
        if not np.all(np.isfinite(field)):
            raise StageError("initializer 'field': the field has non-finite values", field="initializer")
        field *= self.config.scale
        return self.impose(field, pins) if pins is not None else field

"""Smoothness loss: squared field differences along mesh edges."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.loss import Loss, LossContext
from relupipe.stage import StageConfig


class Smoothness(Loss):
    """Sum over edges (i, j) of ||F_i - F_j||^2 (thesis 3.4.3 and 4.3), any number of channels.

    ``reduction: sum`` is the thesis's loss; ``mean`` divides by the number of edges so the
    weight does not depend on the resolution. ``channels`` restricts it to some channels.
    """

    class Config(StageConfig):
        reduction: Literal["sum", "mean"] = Field("sum", description="sum over edges (thesis) or mean per edge")
        channels: list[int] | None = Field(None, description="channels to smooth (default: all)")

    def __call__(self, field, ctx: LossContext):
        import torch

        from relupipe.field import edge_difference_operator, edge_energy  # torch: not at import

        mt = ctx.mesh
        E = mt.edges
        f = field if field.ndim == 2 else field[:, None]
        if self.config.channels is not None:
            f = f[:, list(self.config.channels)]
        with torch.autocast(device_type=f.device.type, enabled=False):
            f = f.float() if f.dtype in (torch.float16, torch.bfloat16) else f
            key = ("edge_B", None, f.dtype)
            if key not in mt.cache:
                mt.cache[key] = edge_difference_operator(mt.n_vertices, E, dtype=f.dtype)
            total = edge_energy(f, *mt.cache[key])
        if self.config.reduction == "mean":
            total = total / max(int(E.shape[0]), 1)
        return total

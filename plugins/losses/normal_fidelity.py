"""``normal_fidelity``: the labeling should follow the surface normals.

For every face, channel probabilities are the softmax (temperature ``beta``) of the field at
the face centroid; the loss is the area-weighted expected label cost

    L = sum_f A_f sum_c p_fc cost(n_f, a_c) / sum_f A_f,

with ``cost = 1 - n . a`` (``measure: dot``, so ``1 - L`` is the soft version of the fidelity
metric), or the smoothed L1 distance of Huang et al. 2014's L1 polycube measure
(``measure: l1``): ``(sum_k sqrt((n_k - a_k)^2 + eps) - 3 sqrt(eps)) / 2``, which is 0 when
the normal is the axis and grows like ||n - a||_1 / 2 away from it. ``beta: null`` takes the
optimizer's current beta from the context.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.loss import Loss
from relupipe.stage import StageConfig


class NormalFidelityConfig(StageConfig):
    measure: Literal["dot", "l1"] = Field("dot", description="label cost: 1 - n.a, or Huang 2014's smoothed L1")
    eps: float = Field(1e-3, gt=0, description="smoothing of the L1 measure")
    beta: float | None = Field(None, gt=0, description="softmax temperature; null: the schedule's beta")


def label_costs(normals, axes, measure: str = "dot", eps: float = 1e-3):
    """(M, C) cost of giving each face each channel's axis."""
    import torch

    if measure == "dot":
        return 1.0 - normals @ axes.T
    diff = normals[:, None, :] - axes[None, :, :]
    return (torch.sqrt(diff * diff + eps).sum(-1) - 3.0 * eps ** 0.5) / 2.0


def channel_axes(ctx, C: int, device, dtype):
    import torch

    from relupipe.state import LABEL_AXES

    axes = ctx.extras.get("channel_axes") if ctx.extras else None
    if axes is None:
        axes = LABEL_AXES[:C]
    return torch.as_tensor(axes, dtype=dtype, device=device)


class NormalFidelity(Loss):
    """Area-weighted expected normal-to-axis cost under the softmax of the field."""

    Config = NormalFidelityConfig

    def __call__(self, field, ctx):
        import torch

        mt = ctx.mesh
        key = ("normal_fidelity_costs", self.config.measure, self.config.eps, field.shape[1])
        costs = mt.cache.get(key)
        if costs is None:
            axes = channel_axes(ctx, field.shape[1], field.device, mt.face_normals.dtype)
            costs = label_costs(mt.face_normals, axes, self.config.measure, self.config.eps)
            costs = costs * (mt.face_areas / mt.face_areas.sum())[:, None]
            mt.cache[key] = costs
        beta = self.config.beta if self.config.beta is not None else ctx.beta
        centroid = field[mt.F].mean(dim=1)  # (M, C)
        p = torch.softmax(beta * centroid, dim=1)
        return (p * costs.to(p.dtype)).sum()

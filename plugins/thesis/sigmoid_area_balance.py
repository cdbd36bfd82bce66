"""Area balance of a scalar field through a sharp sigmoid (thesis 3.4.1)."""

from __future__ import annotations

from pydantic import Field

from relupipe.loss import Loss, LossContext
from relupipe.stage import StageConfig


class SigmoidAreaBalance(Loss):
    """(area-weighted mean of sigmoid_beta(f) - target)^2: the soft positive-area fraction.

    The integral of ``sigmoid(beta f)`` over each triangle is estimated by the midpoint rule on
    a ``samples``-fold subdivision of the triangle (``samples**2`` equal-area points per face,
    see ``relupipe.field.triangle_samples``), so the error is small even when the sigmoid is
    sharp compared with a triangle. ``beta`` defaults to the optimizer's current beta.
    """

    class Config(StageConfig):
        target: float = Field(0.5, gt=0, lt=1, description="wanted fraction of the area where f >= 0")
        samples: int = Field(4, ge=1, le=32, description="subdivisions per triangle edge (samples**2 points per face)")
        beta: float | None = Field(None, gt=0, description="sigmoid slope; default: the optimizer's beta")
        channel: int = Field(0, ge=0, description="channel of the field to balance")

    def setup(self, ctx: LossContext) -> None:
        from relupipe.field.ops import triangle_samples

        m = ctx.mesh
        key = ("triangle_samples", self.config.samples)
        if key not in m.cache:
            m.cache[key] = triangle_samples(self.config.samples, dtype=m.dtype, device=m.device)

    def __call__(self, field, ctx: LossContext):
        import torch

        m = ctx.mesh
        key = ("triangle_samples", self.config.samples)
        if key not in m.cache:
            self.setup(ctx)
        bary = m.cache[key]  # (S, 3)
        f = field if field.ndim == 1 else field[:, self.config.channel]
        beta = self.config.beta if self.config.beta is not None else ctx.beta
        vals = f[m.F] @ bary.T  # (M, S): the field at every sample of every face
        per_face = torch.sigmoid(beta * vals).mean(1)
        frac = (per_face * m.face_areas).sum() / m.face_areas.sum()
        return (frac - self.config.target) ** 2

"""Gradient alignment across adjacent triangles crossed by the zero set (thesis 3.2, 3.4.2)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.loss import Loss, LossContext
from relupipe.stage import StageConfig


class GradientAlignment(Loss):
    """Sum over adjacent triangle pairs that both cross f = 0 of ||g1/|g1| - g2/|g2|||^2.

    ``g`` is the gradient of the linear field in each triangle (``relupipe.field.face_gradients``,
    in the triangle's plane on a surface). Which pairs count:

    * ``crossing: hard`` (the thesis): a triangle crosses when its corners have both signs
      (``f >= 0`` and ``f < 0``); the set is recomputed at every step and the loss is
      differentiable through the normalized gradients only.
    * ``crossing: soft``: each pair is weighted by ``w1 * w2`` with
      ``w = sigmoid(beta max f) * sigmoid(-beta min f)`` (``relupipe.field.face_crossing_weight``),
      which also lets the optimizer move the crossing set.

    ``reduction: mean`` divides by the number (or total weight) of pairs. ``start`` switches the
    term on only after that fraction of the run: on a nearly flat field (pins + noise) the
    normalized gradients are noise and aligning them freezes many small straight zero
    curves, so the 2D pipeline lets smoothness and area settle a single curve first, then
    straightens it.
    """

    class Config(StageConfig):
        crossing: Literal["hard", "soft"] = Field("hard", description="which pairs count: exact sign test or sigmoid weights")
        beta: float | None = Field(None, gt=0, description="slope of the soft crossing test; default: the optimizer's beta")
        reduction: Literal["sum", "mean"] = Field("sum", description="sum over pairs (thesis) or mean")
        eps: float = Field(1e-12, gt=0, description="guards the normalization of vanishing gradients")
        channel: int = Field(0, ge=0, description="channel of the field")
        start: float = Field(0.0, ge=0, lt=1, description="fraction of the run before which the term is off (0 at those steps)")

    def setup(self, ctx: LossContext) -> None:
        from relupipe.field.ops import face_gradient_operator

        m = ctx.mesh
        if "face_gradient_operator" not in m.cache:
            m.cache["face_gradient_operator"] = face_gradient_operator(m.V, m.F)

    def __call__(self, field, ctx: LossContext):
        import torch

        from relupipe.field.ops import face_crossing_weight, face_crossings, face_gradients

        m = ctx.mesh
        if ctx.progress < self.config.start:
            return field.sum() * 0.0
        if "face_gradient_operator" not in m.cache:
            self.setup(ctx)
        f = field if field.ndim == 1 else field[:, self.config.channel]
        g = face_gradients(m.V, m.F, f, operator=m.cache["face_gradient_operator"])
        ghat = g / torch.sqrt((g * g).sum(-1, keepdim=True) + self.config.eps)
        adj = m.face_adjacency
        d = ghat[adj[:, 0]] - ghat[adj[:, 1]]
        d2 = (d * d).sum(-1)
        if self.config.crossing == "hard":
            c = face_crossings(m.F, f.detach())
            w = (c[adj[:, 0]] & c[adj[:, 1]]).to(d2.dtype)
        else:
            beta = self.config.beta if self.config.beta is not None else ctx.beta
            cw = face_crossing_weight(m.F, f, beta)
            w = cw[adj[:, 0]] * cw[adj[:, 1]]
        total = (w * d2).sum()
        if self.config.reduction == "mean":
            total = total / w.sum().clamp_min(1.0 if self.config.crossing == "hard" else 1e-12)
        return total

"""Options and base class of the contour losses (light module: no torch, so validating a pipeline stays fast)."""

from __future__ import annotations

from pydantic import Field, model_validator

from relupipe.loss import Loss
from relupipe.stage import StageConfig


class ContourOptions(StageConfig):
    """Options shared by the contour losses."""

    visible: bool = Field(True, description="weight crossings by the soft test that the pair is the top two "
                                            "channels there (false: the thesis's raw weights)")
    active_set: bool = Field(True, description="compute only on edges/faces near the boundaries (needs visible)")
    active_tau: float = Field(12.0, gt=0, description="active set: dropped weights are below sigmoid(-tau) (6e-6)")
    active_every: int = Field(8, ge=1, le=10_000_000, description="active set: at most this many steps between refreshes")
    active_slack: float = Field(
        0.02, ge=0, description="active set: margin for values moving between refreshes; the set is refreshed "
                                "early once any value moved by more than this")
    normalize: bool = Field(True, description="measure distances in units of the bounding-box diagonal, "
                                              "from the centroid")
    weight_floor: float = Field(
        1.0, ge=0, description="added to each pair's total crossing weight in the loss's denominator (the "
                               "thesis's eps): a pair with less than about one crossing's weight fades out "
                               "instead of counting as much as a real boundary")
    reduction: str = Field("sum", pattern="^(sum|mean)$", description="over channel pairs: sum (thesis) | mean")

    @model_validator(mode="after")
    def _active_needs_visible(self):
        if self.active_set and not self.visible:
            raise ValueError("active_set needs visible: true (raw thesis weights are large far from the boundaries)")
        return self


class ContourLoss(Loss):
    """Base of the contour losses: an active set (when ``active_set``), and ``contour_loss(f,
    pairs, ctx)`` called with the float32 (N, C) field outside autocast (one channel becomes
    (f, -f)) and its channel pairs."""

    def setup(self, ctx) -> None:
        from relupipe.optim import contour as K

        self.active = K.ActiveSet(self.config) if self.config.active_set else None

    def __call__(self, field, ctx):
        import torch

        from relupipe.optim import contour as K

        with torch.autocast(device_type=field.device.type, enabled=False):
            f = K.prepare(field)
            return self.contour_loss(f, K.pair_index(f.shape[1], f.device), ctx)

    def contour_loss(self, f, pairs, ctx):
        raise NotImplementedError

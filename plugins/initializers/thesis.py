"""The thesis's initialization (eq. 4.49): pins, small seeded Gaussian noise elsewhere."""

from __future__ import annotations

from pydantic import Field

from relupipe.stage import StageConfig

from relupipe.initializer import Initializer


class ThesisInitConfig(StageConfig):
    sigma: float = Field(0.01, ge=0, description="standard deviation of the noise on free vertices")


class ThesisInit(Initializer):
    """Pinned values at the pins, N(0, sigma^2) noise elsewhere (thesis eq. 4.49)."""

    Config = ThesisInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        f = rng.normal(0.0, self.config.sigma, size=(mesh.n_vertices, pins.n_channels))
        return self.impose(f, pins)

"""Pinned Laplace initialization: the minimizer of the smoothness loss with the pins imposed.

From pins plus noise, Adam spreads values roughly one ring of neighbours per step, so most of
the thesis's iterations are slow diffusion; this one sparse solve lands where that diffusion
heads. The graph Laplacian (``uniform``, the Hessian of ``sum_edges ||F_i - F_j||^2``) or the
cotangent Laplacian is factorized once and solved for all channels together.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.field.init import pinned_laplace
from relupipe.stage import StageConfig

from relupipe.initializer import Initializer


class LaplaceInitConfig(StageConfig):
    weights: Literal["uniform", "cotangent"] = Field(
        "uniform", description="edge weights: uniform (the smoothness loss's Hessian) or cotangent")
    regularization: float = Field(
        1e-8, ge=0, description="diagonal shift (relative to the mean degree) keeping pin-free components solvable")
    sigma: float = Field(0.0, ge=0, description="standard deviation of seeded noise added to free vertices")




class LaplaceInit(Initializer):
    """Pinned Laplace (smoothness) solve with scipy sparse, one factorization for all channels."""

    Config = LaplaceInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        f = pinned_laplace(mesh, pins, self.config.weights, self.config.regularization)
        if self.config.sigma > 0:
            f += rng.normal(0.0, self.config.sigma, size=f.shape)
        return self.impose(f, pins)

"""Compact contour alignment (thesis 4.7.3): pairwise weighted covariance, smallest eigenvalue.

All channel pairs at once (``triu_indices``), edge crossings only, the weighted covariance of
each pair's crossing points from three batched moment sums, and the loss ``sum_pairs
lambda_min(Cov_ij)``, which *is* the weighted mean squared distance to the best plane. The
gradient flows through ``torch.linalg.eigvalsh`` (eigenvalue gradients ``v v^T`` need no
eigenvector derivatives, so no instability at near-equal eigenvalues). No per-point residual
pass: the cheapest contour term. Options as for ``contour`` (visibility gate, active set).
"""

from __future__ import annotations

from pydantic import model_validator

from relupipe.loss import Loss

from ._contour_options import ContourOptions


class ContourCompactConfig(ContourOptions):
    @model_validator(mode="after")
    def _check(self):
        if self.active_set and not self.visible:
            raise ValueError("active_set needs visible: true")
        return self


class ContourCompact(Loss):
    """Sum over channel pairs of the smallest eigenvalue of the weighted crossing-point covariance."""

    Config = ContourCompactConfig

    def setup(self, ctx) -> None:
        from . import _contour as K

        self.active = K.ActiveSet(self.config) if self.config.active_set else None
        self._pairs = None

    def __call__(self, field, ctx):
        import torch

        from . import _contour as K

        cfg = self.config
        with torch.autocast(device_type=field.device.type, enabled=False):
            f = K.prepare(field)
            c = f.shape[1]
            if self._pairs is None or int(self._pairs.max()) >= c:
                self._pairs = K.pair_index(c, f.device)
            mt = ctx.mesh
            geo = K.edge_geometry(mt, K.positions(mt, cfg.normalize))
            om = K.other_max(f, self._pairs) if cfg.visible and c > 2 else None
            W, S1, S2 = K.Crossings(f, mt, geo, self._pairs, ctx, self.active, cfg.visible, om).moments()
            _, cov = K.covariance(W, S1, S2)
            cov = 0.5 * (cov + cov.transpose(-1, -2))
            lam = torch.linalg.eigvalsh(cov)[:, 0].clamp_min(0.0)
            return K.reduce_pairs(lam * (W / K.denominator(W, cfg)), cfg.reduction)

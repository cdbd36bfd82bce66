"""Compact contour alignment (thesis 4.7.3): pairwise weighted covariance, smallest eigenvalue.

All channel pairs at once (``triu_indices``), edge crossings only, the weighted covariance of
each pair's crossing points from three batched moment sums, and the loss ``sum_pairs
lambda_min(Cov_ij)``, which *is* the weighted mean squared distance to the best plane. The
gradient flows through ``torch.linalg.eigvalsh`` (eigenvalue gradients ``v v^T`` need no
eigenvector derivatives, so no instability at near-equal eigenvalues). No per-point residual
pass: the cheapest contour term. Options as for ``contour`` (visibility gate, active set).
"""

from __future__ import annotations

from relupipe.optim.contour_base import ContourLoss, ContourOptions


class ContourCompactConfig(ContourOptions):
    """The shared contour options."""


class ContourCompact(ContourLoss):
    """Sum over channel pairs of the smallest eigenvalue of the weighted crossing-point covariance."""

    Config = ContourCompactConfig

    def contour_loss(self, f, pairs, ctx):
        from relupipe.optim import contour as K

        cfg = self.config
        W, S1, S2 = K.Crossings.of(f, ctx, pairs, self.active, cfg).moments()
        return K.reduce_pairs(K.plane_eigenvalues(W, S1, S2, cfg), cfg.reduction)

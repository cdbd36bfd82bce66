"""Adjacency direction alignment (thesis 4.7.2): straight boundaries from consistent gradients.

For every interior edge (its two triangles t1, t2) and channel pair (c, i), the gradient of
``f_c - f_i`` in each triangle (per-face gradient operator of ``relupipe.field``); the loss is
``sum_pairs sum_e w_e ||u(t1) - u(t2)||^2 / sum_e w_e`` with ``u`` the unit gradient direction
(``normalize_gradients``; else the raw gradients, eq. 4.82) and ``w_e`` the pair's soft crossing
weight on the shared edge, plus ``plane_weight`` times the plane term ``sum_pairs lambda_min``
of the weighted crossing covariance (eq. 4.84). Options as for ``contour``.
"""

from __future__ import annotations

from pydantic import Field

from relupipe.optim.contour_base import ContourLoss, ContourOptions


class AdjacencyDirectionConfig(ContourOptions):
    plane_weight: float = Field(1.0, ge=0, description="weight of the plane term sum_pairs lambda_min (eq. 4.84)")
    normalize_gradients: bool = Field(True, description="compare unit gradient directions (false: raw gradients)")


class AdjacencyDirection(ContourLoss):
    """Alignment of channel-difference gradients across adjacent triangles at soft crossings."""

    Config = AdjacencyDirectionConfig

    def setup(self, ctx) -> None:
        from relupipe.optim import contour as K

        from relupipe.field.ops import face_gradient_operator

        super().setup(ctx)
        mt = ctx.mesh
        V = K.positions(mt, self.config.normalize)
        self.G = face_gradient_operator(V, mt.F).float()  # (M, 3, 3)

    def contour_loss(self, f, pairs, ctx):
        import torch

        from relupipe.optim import contour as K

        cfg = self.config
        c = f.shape[1]
        mt = ctx.mesh
        cr = K.Crossings.of(f, ctx, pairs, self.active, cfg)
        if cr.sparse:
            e, p, w = cr.e, cr.p, cr.w
        else:  # flatten the (E, P) grid into entries
            eids = cr.eidx if cr.eidx is not None else torch.arange(len(mt.edges), device=f.device)
            e = eids.repeat_interleave(len(pairs))
            p = torch.arange(len(pairs), device=f.device).repeat(len(eids))
            w = cr.w.reshape(-1)
        ef = mt.edge_faces[e]  # (K, 2)
        interior = ef[:, 1] >= 0
        w = w * interior
        f1, f2 = ef[:, 0], torch.where(interior, ef[:, 1], ef[:, 0])
        # per-face gradients of every channel once: (M, C, 3), then per entry the pair's difference
        g = torch.einsum("mkc,mkd->mcd", f[mt.F], self.G)
        i, j = pairs[p, 0], pairs[p, 1]
        gf = g.reshape(-1, 3)
        g1 = gf[f1 * c + i] - gf[f1 * c + j]  # (K, 3)
        g2 = gf[f2 * c + i] - gf[f2 * c + j]
        if cfg.normalize_gradients:
            g1 = g1 / torch.sqrt((g1 * g1).sum(-1, keepdim=True) + 1e-12)
            g2 = g2 / torch.sqrt((g2 * g2).sum(-1, keepdim=True) + 1e-12)
        dd = g1 - g2
        # per-pair sums: the sparse entries' segment sums, or rows of the flattened grid
        # (index_add into P bins serializes on CPU)
        per_pair = cr.per_pair if cr.sparse else (lambda x: x.reshape(-1, len(pairs)).sum(0))
        W = per_pair(w)
        num = per_pair(w * (dd * dd).sum(-1))
        loss = K.reduce_pairs(num / K.denominator(W, cfg), cfg.reduction)
        if cfg.plane_weight > 0:
            lam = K.plane_eigenvalues(*cr.moments(), cfg)
            loss = loss + cfg.plane_weight * K.reduce_pairs(lam, cfg.reduction)
        return loss

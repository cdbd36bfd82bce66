"""Adjacency direction alignment (thesis 4.7.2): straight boundaries from consistent gradients.

For every interior edge (its two triangles t1, t2) and channel pair (c, i), the gradient of
``f_c - f_i`` in each triangle (per-face gradient operator of ``relupipe.field``); the loss is
``sum_pairs sum_e w_e ||u(t1) - u(t2)||^2 / sum_e w_e`` with ``u`` the unit gradient direction
(``normalize_gradients``; else the raw gradients, eq. 4.82) and ``w_e`` the pair's soft crossing
weight on the shared edge, plus ``plane_weight`` times the plane term ``sum_pairs lambda_min``
of the weighted crossing covariance (eq. 4.84). Options as for ``contour``.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from relupipe.loss import Loss

from ._contour_options import ContourOptions


class AdjacencyDirectionConfig(ContourOptions):
    plane_weight: float = Field(1.0, ge=0, description="weight of the plane term sum_pairs lambda_min (eq. 4.84)")
    normalize_gradients: bool = Field(True, description="compare unit gradient directions (false: raw gradients)")

    @model_validator(mode="after")
    def _check(self):
        if self.active_set and not self.visible:
            raise ValueError("active_set needs visible: true")
        return self


class AdjacencyDirection(Loss):
    """Alignment of channel-difference gradients across adjacent triangles at soft crossings."""

    Config = AdjacencyDirectionConfig

    def setup(self, ctx) -> None:
        import torch

        from . import _contour as K

        from relupipe.field import face_gradient_operator

        mt = ctx.mesh
        V = K.positions(mt, self.config.normalize)
        self.G = face_gradient_operator(V, mt.F).float()  # (M, 3, 3)
        self.interior = torch.nonzero(mt.edge_faces[:, 1] >= 0).reshape(-1)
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
            pairs = self._pairs
            mt = ctx.mesh
            geo = K.edge_geometry(mt, K.positions(mt, cfg.normalize))
            om = K.other_max(f, pairs) if cfg.visible and c > 2 else None
            eid = self.interior
            if self.active is not None:
                e_idx, _ = self.active.update(f, mt, ctx.beta, ctx.step, None, False, pairs, om)
                keep = torch.zeros(len(mt.edges), dtype=torch.bool, device=f.device)
                keep[e_idx] = True
                eid = eid[keep[eid]]
            edges = mt.edges[eid]
            w, alpha = K.edge_crossings(f, edges, pairs, ctx.beta, cfg.visible, om)
            W = w.sum(dim=0)
            ef = mt.edge_faces[eid]  # (E, 2)
            grads = []
            for side in (0, 1):  # the two faces of each edge (not a loop over faces or pairs)
                fid = ef[:, side]
                g = torch.einsum("ekc,ekd->ecd", f[mt.F[fid]], self.G[fid])  # (E, C, 3)
                gp = g[:, pairs[:, 0]] - g[:, pairs[:, 1]]  # (E, P, 3)
                if cfg.normalize_gradients:
                    gp = gp / torch.sqrt((gp * gp).sum(-1, keepdim=True) + 1e-12)
                grads.append(gp)
            dd = grads[0] - grads[1]
            adj = (w * (dd * dd).sum(-1)).sum(dim=0) / K.denominator(W, cfg)
            loss = K.reduce_pairs(adj, cfg.reduction)
            if cfg.plane_weight > 0:
                W_, S1, S2 = K.edge_moments(w, alpha, geo, eid)
                _, cov = K.covariance(W_, S1, S2)
                lam = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(-1, -2)))[:, 0].clamp_min(0.0)
                lam = lam * (W_ / K.denominator(W_, cfg))
                loss = loss + cfg.plane_weight * K.reduce_pairs(lam, cfg.reduction)
            return loss

"""Contour alignment (thesis 4.3.1): boundary points of every channel pair on one plane.

For every edge and channel pair i < j a soft crossing (weight ``sigmoid(-beta d_a d_b)``,
``d = f_i - f_j``, point by linear interpolation); for every face and channel triple (``triples:
all``; by default ``top``, only the face's three leading channels, 20x cheaper and the same
where triple points matter) the triple point by Cramer's rule (eq. 4.13-4.23), weighted by softmax probabilities and soft
inside-the-triangle tests (eq. 4.25) and counted for the triple's three pairs; per pair a plane
through the weighted mean with the normal of the smallest eigenvalue of the weighted
covariance (``torch.linalg.eigh`` on the batched 3 x 3 matrices); the loss is the sum over pairs
of the weighted mean squared distance to the plane (eq. 4.28).

The normal is taken without gradient (eigenvector gradients blow up at near-equal
eigenvalues, the "numerical instability in SVD" of thesis 4.7.4); the gradient is the same by
the envelope theorem, since the plane minimizes the weighted squared distance. Distances are in
bounding-box diagonals from the centroid (``normalize``), so weights do not depend on scale.
See ``relupipe/optim/contour.py`` for the visibility gate and the exact active set.
"""

from __future__ import annotations

from pydantic import Field

from relupipe.optim.contour_base import ContourLoss, ContourOptions


class ContourConfig(ContourOptions):
    triples: str = Field("top", pattern="^(all|top|none)$",
                         description="triple points inside triangles: all C(C,3) triples per face (thesis), "
                                     "top = the face's 3 leading channels only (20x cheaper), none")
    triple_beta: float | None = Field(
        None, gt=0, description="softmax sharpness of the triple weights (null: the schedule's beta; 1: thesis eq. 4.24)")
    inside_sharpness: float = Field(20.0, gt=0, description="k of the soft inside-triangle test sigmoid(k x)")
    symmetric_triples: bool = Field(True, description="sum the corner-channel assignment over all 6 orders "
                                                      "(false: the thesis's corner-ordered product)")


class Contour(ContourLoss):
    """Thesis contour alignment: edge crossings + triple points, weighted plane fit per channel pair."""

    Config = ContourConfig

    def contour_loss(self, f, pairs, ctx):
        from relupipe.field.ops import channels_first
        from relupipe.optim import contour as K
        from relupipe.optim.triple_points import TopTriples

        cfg = self.config
        c = f.shape[1]
        mt = ctx.mesh
        V = K.positions(mt, cfg.normalize)
        trip, tp = K.triple_index(c, f.device)
        beta_t = cfg.triple_beta if cfg.triple_beta is not None else ctx.beta
        use_triples = cfg.triples != "none" and c >= 3
        fcm = channels_first(f.detach())  # one channel-major copy for the maxima and the triples
        om = K.other_max(f, pairs, fcm) if cfg.visible and c > 2 else None
        faces = mt.F
        if self.active is not None and use_triples:
            self.active.update(f, mt, ctx.beta, ctx.step, beta_t, True, pairs, om)
            faces, cols, corners = self.active.face_rows(mt, V)  # cached until the set's next refresh
        elif use_triples and cfg.triples == "top":
            cols, corners = K.face_columns(faces), K.corner_rows(V, faces)
        cr = K.Crossings.of(f, ctx, pairs, self.active, cfg, V=V, om=om)
        # the planes: per pair the weighted mean and the normal of the smallest eigenvalue of the
        # scatter S2 - S1 S1^T / W (no gradient), of the crossings and the triple points
        W, S1, S2 = cr.plane_moments()  # float64
        tri = top = None
        if use_triples and cfg.triples == "top":
            # with the active set, faces whose point is far outside them (weight < sigmoid(-tau)) drop out
            top = TopTriples(f, cols, corners, K.top_triples(f, cols, c, fcm), beta_t, cfg.inside_sharpness,
                             cfg.symmetric_triples, tau=cfg.active_tau if self.active is not None else None, fcm=fcm)
            W, S1, S2 = (a + b for a, b in zip((W, S1, S2), top.moments(len(pairs))))
        elif use_triples:
            wt, qt = K.triple_crossings(f, V, faces, trip, beta_t, cfg.inside_sharpness, cfg.symmetric_triples)
            tri = K.add_triple_moments(*K.zero_moments(len(pairs), f.device), wt, qt, tp)
            W, S1, S2 = (a + b.detach() for a, b in zip((W, S1, S2), tri))
        mu, scatter = K.covariance(W, S1, S2, scatter=True)
        n = K.plane_normals(scatter)
        # sum_k w_k (n . (p_k - mu))^2 = n^T (S2 - S1 S1^T / W) n, with its gradient (the mean's
        # derivative vanishes; the normal's does by the envelope theorem)
        Wg, num = cr.plane_residuals(n, mu)
        if top is not None:
            Wt, Rt = top.residuals(n, mu)
            Wg, num = Wg + Wt.to(Wg.dtype), num + Rt.to(num.dtype)
        elif tri is not None:
            Wg, num = K.add_moment_residuals(Wg, num, *tri, n, mu)
        per_pair = num / K.denominator(Wg, cfg)
        return K.reduce_pairs(per_pair, cfg.reduction).float()

"""Shared, vectorized machinery of the contour losses (thesis 4.3.1 and 4.7); not a loss itself.

Everything runs over all edges (or faces) and all channel pairs (or triples) at once, with
index tensors of the pairs (``triu_indices``) and triples; there are no Python loops over
pairs, edges or faces.

Soft edge crossings (eq. 4.6-4.8): for edge (a, b) and pair (i, j), ``d = f_i - f_j``,
``w = sigmoid(-beta d_a d_b)``, the point ``p = v_a + |d_a| / (|d_a| + |d_b| + eps) (v_b - v_a)``.

Visibility: a crossing of f_i = f_j where some third channel is larger is not on any region
boundary (the thesis's loss counts it anyway). With ``visible`` the weight is multiplied by a
soft test that i and j are the top two channels at the crossing point (a lower bound of
``sigmoid(beta (f_i(p) - max_{k != i, j} f_k(p)))``, see ``edge_crossings``). Only then are the
weights concentrated near the boundaries, which is what makes the active set exact up to a
bound:

Active set (``active_set``): the (edge, pair) entries whose weight can exceed ``sigmoid(-tau)``.
An entry's weight is the product of the crossing factor ``sigmoid(-beta d_a d_b)`` and the gate
``sigmoid(beta g)`` with ``g <= max(g_a, g_b)``; an entry with ``d_a d_b > tau / beta`` or
``max(g_a, g_b) < -tau / beta`` is dropped, so every dropped weight is below ``sigmoid(-tau)``
(``tau = 16``: 1e-7). The kept entries (about 1.7 per edge at beta 40 on a partitioned
sphere, against 15 pairs) are computed sparsely; moments are scattered per pair. The
per-pair loss divides by ``W + weight_floor`` (about one crossing), so a pair whose total
weight is negligible contributes negligibly, and the active loss equals the dense one up to
the bound (checked in ``tests/test_losses3d.py``). Without visibility (C <= 2 or
``visible: false``) the edge-level rule is used: an edge whose endpoints share the argmax k
with a top-two gap >= m at both ends has, for pairs (k, j), ``d_a d_b >= m^2`` and otherwise a
gate ``<= sigmoid(-beta m)``, with ``m = max(sqrt(tau / beta), tau / beta)``. A triple weight
has a factor ``<= exp(-tau)`` unless each corner's channel is within ``tau / beta_t`` of that
corner's top, so faces with fewer than 3 such near-top channels around them are dropped. The
set is recomputed every ``active_every`` steps (one pass of cheap masks, no gradient), with
``active_slack`` (how far values may move in between) added to the margins.
"""

from __future__ import annotations

import math
from itertools import combinations, permutations

import torch

from ._contour_options import ContourOptions  # noqa: F401  (re-exported)

EPS = 1e-8


_INDEX: dict = {}  # (kind, C, device) -> index tensors; shared, never modified


def pair_index(c: int, device) -> torch.Tensor:
    """(P, 2) channel pairs i < j (cached per C and device)."""
    key = ("pairs", c, str(device))
    if key not in _INDEX:
        _INDEX[key] = torch.triu_indices(c, c, 1, device=device).T.contiguous()
    return _INDEX[key]


def triple_index(c: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, 3) channel triples c0 < c1 < c2 and (T, 3) the pair ids of (c0,c1), (c0,c2), (c1,c2)."""
    key = ("triples", c, str(device))
    if key not in _INDEX:
        pid = {p: k for k, p in enumerate(combinations(range(c), 2))}
        trip = list(combinations(range(c), 3))
        tp = [[pid[(a, b)], pid[(a, d)], pid[(b, d)]] for a, b, d in trip]
        t = torch.tensor(trip, dtype=torch.long, device=device).reshape(-1, 3)
        _INDEX[key] = (t, torch.tensor(tp, dtype=torch.long, device=device).reshape(-1, 3))
    return _INDEX[key]


def positions(mt, normalize: bool) -> torch.Tensor:
    """Vertex positions (float32), centred and scaled by the bbox diagonal when ``normalize``."""
    key = ("contour_positions", normalize)
    if key not in mt.cache:
        v = mt.V.float()
        if normalize:
            v = (v - v.mean(dim=0)) / max(float(mt.bbox_diagonal), 1e-30)
        mt.cache[key] = v
    return mt.cache[key]


def edge_margin(beta: float, tau: float) -> float:
    r = tau / max(beta, 1e-12)
    return max(math.sqrt(r), r)


class ActiveSet:
    """Edges (and faces) near the region boundaries, refreshed every few steps."""

    def __init__(self, opts: ContourOptions) -> None:
        self.opts = opts
        self.step = None
        self.edges = None
        self.faces = None
        self.entries = None

    def _top2(self, field):
        f = field.detach()
        if f.shape[1] < 2:
            return torch.zeros(len(f), dtype=torch.long, device=f.device), torch.zeros(len(f), device=f.device)
        top = f.topk(2, dim=1)
        return top.indices[:, 0], top.values[:, 0] - top.values[:, 1]

    def update(self, field, mt, beta: float, step: int, triple_beta: float | None, want_faces: bool,
               pairs=None, om=None):
        o = self.opts
        if self.step is not None and step - self.step < o.active_every and step >= self.step:
            return self.edges, self.faces
        slack = o.active_slack if o.active_every > 1 else 0.0
        f = field.detach()
        e = mt.edges
        if pairs is not None and om is not None and f.shape[1] > 2:
            # per (edge, pair): the crossing factor sigmoid(-beta da db) and the visibility gate
            # (<= sigmoid(beta max(g_a, g_b))) must both exceed sigmoid(-tau)
            with torch.no_grad():
                i, j = pairs[:, 0], pairs[:, 1]
                d = f[:, i] - f[:, j]  # (N, P)
                g = 0.5 * (f[:, i] + f[:, j]) - om.detach()
                lim = o.active_tau / max(beta, 1e-12)
                da, db = d[e[:, 0]], d[e[:, 1]]
                # values may move by `slack` before the next refresh: d by 2 slack, g by 2 slack
                cross = da * db <= lim + 2 * slack * (da.abs() + db.abs()) + 4 * slack * slack
                gate = torch.maximum(g[e[:, 0]], g[e[:, 1]]) >= -(lim + 2 * slack)
                mask = cross & gate
                act = mask.any(dim=1)
                ent = torch.nonzero(mask)  # (K, 2): edge id, pair id
                self.entries = (ent[:, 0].contiguous(), ent[:, 1].contiguous())
        else:
            self.entries = None
            lab, gap = self._top2(f)
            m = edge_margin(beta, o.active_tau) + slack
            act = (lab[e[:, 0]] != lab[e[:, 1]]) | (gap[e[:, 0]] < m) | (gap[e[:, 1]] < m)
        self.edges = torch.nonzero(act).reshape(-1)
        if want_faces:
            # a triple weight needs, at each corner, its channel within m of that corner's top
            # (else a factor <= exp(-beta_t m)); so at least 3 channels near-top around the face
            mt_ = o.active_tau / max(triple_beta, 1e-12) + slack
            cand = f >= (f.max(dim=1, keepdim=True).values - mt_)  # (N, C)
            union = cand[mt.F[:, 0]] | cand[mt.F[:, 1]] | cand[mt.F[:, 2]]
            self.faces = torch.nonzero(union.sum(dim=1) >= 3).reshape(-1)
        self.step = step
        return self.edges, self.faces


def other_max(field, pairs):
    """(N, P): per vertex, the largest value among the channels outside each pair (top-3 trick)."""
    k = min(3, field.shape[1])
    top = field.topk(k, dim=1)
    i, j = pairs[:, 0][None, :], pairs[:, 1][None, :]
    out = top.values[:, k - 1: k].expand(-1, len(pairs))
    for r in range(k - 2, -1, -1):  # at most 2 rounds: the first of the top 3 outside the pair
        idx = top.indices[:, r: r + 1]
        outside = (idx != i) & (idx != j)
        out = torch.where(outside, top.values[:, r: r + 1].expand(-1, len(pairs)), out)
    return out


_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def edge_geometry(mt, V):
    """Per edge: start point va, direction dv = vb - va, and the 6 unique entries of
    va va^T, va dv^T + dv va^T and dv dv^T (for the moments of p = va + alpha dv by GEMMs)."""
    key = ("contour_edge_geometry", id(V))
    if key not in mt.cache:
        va = V[mt.edges[:, 0]]
        dv = V[mt.edges[:, 1]] - va
        r, c = [a for a, _ in _SYM], [b for _, b in _SYM]
        A = va[:, r] * va[:, c]
        B = va[:, r] * dv[:, c] + dv[:, r] * va[:, c]
        D = dv[:, r] * dv[:, c]
        mt.cache[key] = (va, dv, torch.cat([A, B, D], dim=1))
    return mt.cache[key]


def edge_crossings(field, edges, pairs, beta: float, visible: bool, om=None):
    """Soft crossing weights and interpolation parameters (E, P) on ``edges`` (E, 2), all pairs.

    ``w = sigmoid(-beta d_a d_b)``, ``alpha = |d_a| / (|d_a| + |d_b| + eps)``, the point being
    ``v_a + alpha (v_b - v_a)``. The visibility gate is ``sigmoid(beta g)`` with ``g = (1 - alpha)
    g_a + alpha g_b``, ``g_v = (f_i + f_j) / 2 - max_{k != i, j} f_k`` at endpoint v: a lower bound
    of the exact margin at the crossing point (the max of linear functions is convex), equal to
    it when one channel is the runner-up along the whole edge, from an (N, P) table.
    """
    fa, fb = field[edges[:, 0]], field[edges[:, 1]]  # (E, C)
    i, j = pairs[:, 0], pairs[:, 1]
    fai, faj, fbi, fbj = fa[:, i], fa[:, j], fb[:, i], fb[:, j]  # (E, P)
    da = fai - faj
    db = fbi - fbj
    w = torch.sigmoid(-beta * da * db)
    ada, adb = da.abs(), db.abs()
    alpha = ada / (ada + adb + EPS)
    if visible and field.shape[1] > 2:
        if om is None:
            om = other_max(field, pairs)
        ga = 0.5 * (fai + faj) - om[edges[:, 0]]
        gb = 0.5 * (fbi + fbj) - om[edges[:, 1]]
        w = w * torch.sigmoid(beta * (ga + alpha * (gb - ga)))
    return w, alpha


def edge_moments(w, alpha, geo, eidx):
    """Per pair: total weight (P,), weighted sum (P, 3), weighted second moment (P, 3, 3), by GEMMs."""
    va, dv, ABD = geo
    if eidx is not None:
        va, dv, ABD = va[eidx], dv[eidx], ABD[eidx]
    wa = w * alpha
    wa2 = wa * alpha
    W = w.sum(dim=0)
    S1 = w.T @ va + wa.T @ dv
    S6 = w.T @ ABD[:, 0:6] + wa.T @ ABD[:, 6:12] + wa2.T @ ABD[:, 12:18]  # (P, 6)
    return W, S1, sym3(S6)


def sym3(s6):
    """(P, 6) unique entries -> (P, 3, 3) symmetric."""
    r0 = torch.stack([s6[:, 0], s6[:, 3], s6[:, 4]], dim=-1)
    r1 = torch.stack([s6[:, 3], s6[:, 1], s6[:, 5]], dim=-1)
    r2 = torch.stack([s6[:, 4], s6[:, 5], s6[:, 2]], dim=-1)
    return torch.stack([r0, r1, r2], dim=1)


_PERMS = list(permutations(range(3)))


def _cramer(h1, h2, sharpness: float):
    """Barycentric (a, b, g) where both linear functions vanish (corner values h (..., 3, ...) on
    dim 1), by Cramer's rule, and the soft inside-the-triangle test."""
    axy, bxy, xxy = h1[:, 0] - h1[:, 2], h1[:, 1] - h1[:, 2], -h1[:, 2]
    axz, bxz, xxz = h2[:, 0] - h2[:, 2], h2[:, 1] - h2[:, 2], -h2[:, 2]
    det = axy * bxz - bxy * axz
    det = det + torch.where(det >= 0, EPS, -EPS)
    a = (xxy * bxz - bxy * xxz) / det
    b = (axy * xxz - xxy * axz) / det
    g = 1 - a - b
    inside = torch.sigmoid(sharpness * a) * torch.sigmoid(sharpness * b) * torch.sigmoid(sharpness * g)
    return a, b, inside


def triple_crossings(field, V, faces, triples, beta_t: float, sharpness: float, symmetric: bool):
    """Triple points (M, T, 3) of all channel triples in ``faces`` (M, 3) by Cramer's rule, and weights (M, T).

    Weight (eq. 4.25): softmax probabilities of the three channels at the three corners times
    soft inside-triangle tests ``sigmoid(k alpha) sigmoid(k beta) sigmoid(k gamma)``. With
    ``symmetric`` the probability part is summed over the 6 assignments of channels to corners
    (the thesis's ``pi_0(c0) pi_1(c1) pi_2(c2)`` depends on the corner order).
    """
    fv = field[faces]  # (M, 3, C)
    c0, c1, c2 = triples[:, 0], triples[:, 1], triples[:, 2]
    a, b, inside = _cramer(fv[:, :, c0] - fv[:, :, c1], fv[:, :, c0] - fv[:, :, c2], sharpness)  # (M, T)
    pi = torch.softmax(beta_t * fv, dim=-1)  # (M, 3, C)
    pm = pi[:, :, triples]  # (M, 3 corners, T, 3 slots)
    if symmetric:
        perms = torch.tensor(_PERMS, device=field.device)  # (6, 3)
        terms = pm[:, 0][:, :, perms[:, 0]] * pm[:, 1][:, :, perms[:, 1]] * pm[:, 2][:, :, perms[:, 2]]
        prob = terms.sum(dim=-1)  # (M, T)
    else:
        prob = pm[:, 0, :, 0] * pm[:, 1, :, 1] * pm[:, 2, :, 2]
    w = prob * inside
    ac, bc = a.clamp(-1.0, 2.0), b.clamp(-1.0, 2.0)
    gc = 1 - ac - bc
    vf = V[faces]  # (M, 3, 3)
    pts = ac[..., None] * vf[:, None, 0] + bc[..., None] * vf[:, None, 1] + gc[..., None] * vf[:, None, 2]
    return w, pts


def top_triples(field, faces, c: int):
    """(M,) id (into ``triple_index``) of each face's most likely triple: its 3 channels with the
    largest corner maximum."""
    key = ("lut", c, str(field.device))
    lut = _LUT.get(key)
    if lut is None:
        lut = torch.full((c, c, c), -1, dtype=torch.long, device=field.device)
        for t, (a, b, d) in enumerate(combinations(range(c), 3)):
            lut[a, b, d] = t
        _LUT[key] = lut
    score = field.detach()[faces].amax(dim=1)  # (M, C)
    top = score.topk(3, dim=1).indices.sort(dim=1).values
    return lut[top[:, 0], top[:, 1], top[:, 2]]


_LUT: dict = {}


def triple_crossings_top(field, V, faces, triples, tid, beta_t: float, sharpness: float, symmetric: bool):
    """Like ``triple_crossings`` with one triple per face (``tid`` (M,)): weights and points (M, 1[, 3])."""
    fv = field[faces]  # (M, 3, C)
    ch = triples[tid]  # (M, 3)
    sel = fv.gather(2, ch[:, None, :].expand(-1, 3, -1))  # (M, 3 corners, 3 channels)
    a, b, inside = _cramer(sel[:, :, 0] - sel[:, :, 1], sel[:, :, 0] - sel[:, :, 2], sharpness)  # (M,)
    pi = torch.softmax(beta_t * fv, dim=-1).gather(2, ch[:, None, :].expand(-1, 3, -1))  # (M, 3, 3)
    if symmetric:
        perms = torch.tensor(_PERMS, device=field.device)
        prob = (pi[:, 0][:, perms[:, 0]] * pi[:, 1][:, perms[:, 1]] * pi[:, 2][:, perms[:, 2]]).sum(-1)
    else:
        prob = pi[:, 0, 0] * pi[:, 1, 1] * pi[:, 2, 2]
    w = prob * inside
    ac, bc = a.clamp(-1.0, 2.0), b.clamp(-1.0, 2.0)
    gc = 1 - ac - bc
    vf = V[faces]
    pts = ac[:, None] * vf[:, 0] + bc[:, None] * vf[:, 1] + gc[:, None] * vf[:, 2]
    return w[:, None], pts[:, None, :]


def add_triple_moments_top(W, S1, S2, wt, qt, tp_face):
    """Scatter one-triple-per-face moments into the triple's three pairs (``tp_face`` (M, 3))."""
    w, q = wt[:, 0], qt[:, 0]
    idx = tp_face.reshape(-1)
    W = W.index_add(0, idx, w.repeat_interleave(3))
    S1 = S1.index_add(0, idx, (w[:, None] * q).repeat_interleave(3, dim=0))
    S2 = S2.index_add(0, idx, (w[:, None, None] * q[:, :, None] * q[:, None, :]).repeat_interleave(3, dim=0))
    return W, S1, S2


def add_triple_moments(W, S1, S2, wt, qt, tp):
    """Scatter triple-point moments (per triple) into the three pairs of each triple."""
    Wt = wt.sum(dim=0)  # (T,)
    S1t = torch.einsum("mt,mtk->tk", wt, qt)
    S2t = torch.einsum("mtk,mtl->tkl", wt[..., None] * qt, qt)
    idx = tp.reshape(-1)
    W = W.index_add(0, idx, Wt.repeat_interleave(3))
    S1 = S1.index_add(0, idx, S1t.repeat_interleave(3, dim=0))
    S2 = S2.index_add(0, idx, S2t.repeat_interleave(3, dim=0))
    return W, S1, S2


def covariance(W, S1, S2):
    mu = S1 / (W[:, None] + EPS)
    cov = S2 / (W[:, None, None] + EPS) - mu[:, :, None] * mu[:, None, :]
    return mu, cov


def plane_normals(cov) -> torch.Tensor:
    """Unit normal of each pair's plane: eigenvector of the smallest eigenvalue (no gradient)."""
    c = cov.detach().double()
    c = 0.5 * (c + c.transpose(-1, -2))
    _, vecs = torch.linalg.eigh(c)
    return vecs[..., 0].to(cov.dtype)


def prepare(field):
    """Float32 (N, C) field; one channel becomes the pair (f, -f) so its zero set is the boundary."""
    f = field.float()
    if f.ndim == 1:
        f = f[:, None]
    if f.shape[1] == 1:
        f = torch.cat([f, -f], dim=1)
    return f


class Crossings:
    """Soft edge crossings of all channel pairs, on a dense (E, P) grid or as sparse entries.

    Dense (no active set, or C <= 2): ``w``, ``alpha`` are (E, P) over ``eidx`` (None: all edges)
    and moments are GEMMs. Sparse: only the (edge, pair) entries of the active set, ``w``,
    ``alpha`` (K,) with edge ids ``e`` and pair ids ``p``; every dropped entry has weight below
    ``sigmoid(-tau)`` (see ``ActiveSet``), so the sums are the dense sums up to that.
    """

    def __init__(self, f, mt, geo, pairs, ctx, active, visible: bool, om, sparse: bool = True):
        self.geo, self.P = geo, len(pairs)
        entries = None
        if active is not None:
            active.update(f, mt, ctx.beta, ctx.step, None, False, pairs, om)
            entries = active.entries if sparse else None
            self.eidx = active.edges
        else:
            self.eidx = None
        if entries is None:
            edges = mt.edges if self.eidx is None else mt.edges[self.eidx]
            self.w, self.alpha = edge_crossings(f, edges, pairs, ctx.beta, visible, om)
            self.e = self.p = None
            return
        self.e, self.p = entries
        c = f.shape[1]
        a, b = mt.edges[self.e, 0], mt.edges[self.e, 1]
        i, j = pairs[self.p, 0], pairs[self.p, 1]
        flat = f.reshape(-1)
        fai, faj, fbi, fbj = flat[a * c + i], flat[a * c + j], flat[b * c + i], flat[b * c + j]
        da, db = fai - faj, fbi - fbj
        w = torch.sigmoid(-ctx.beta * da * db)
        ada, adb = da.abs(), db.abs()
        alpha = ada / (ada + adb + EPS)
        if visible and c > 2:
            omf = om.reshape(-1)
            ga = 0.5 * (fai + faj) - omf[a * self.P + self.p]
            gb = 0.5 * (fbi + fbj) - omf[b * self.P + self.p]
            w = w * torch.sigmoid(ctx.beta * (ga + alpha * (gb - ga)))
        self.w, self.alpha = w, alpha

    @classmethod
    def of(cls, f, ctx, pairs, active, opts, V=None, om=None) -> "Crossings":
        """The crossings a contour loss with options ``opts`` sees: positions, edge geometry and
        the visibility maxima (``V`` and ``om`` when the caller already has them)."""
        mt = ctx.mesh
        if V is None:
            V = positions(mt, opts.normalize)
        if om is None and opts.visible and f.shape[1] > 2:
            om = other_max(f, pairs)
        return cls(f, mt, edge_geometry(mt, V), pairs, ctx, active, opts.visible, om)

    @property
    def sparse(self) -> bool:
        return self.e is not None

    def per_pair(self, x):
        """Sum of ``x`` (same shape as ``w``) per pair: (P,)."""
        if not self.sparse:
            return x.sum(dim=0)
        return torch.zeros(self.P, dtype=x.dtype, device=x.device).index_add(0, self.p, x)

    def moments(self):
        if not self.sparse:
            return edge_moments(self.w, self.alpha, self.geo, self.eidx)
        va, dv, ABD = self.geo
        va, dv, ABD = va[self.e], dv[self.e], ABD[self.e]
        w = self.w
        wa = w * self.alpha
        wa2 = wa * self.alpha
        W = self.per_pair(w)
        z3 = torch.zeros(self.P, 3, dtype=w.dtype, device=w.device)
        S1 = z3.index_add(0, self.p, w[:, None] * va + wa[:, None] * dv)
        s6 = w[:, None] * ABD[:, 0:6] + wa[:, None] * ABD[:, 6:12] + wa2[:, None] * ABD[:, 12:18]
        S6 = torch.zeros(self.P, 6, dtype=w.dtype, device=w.device).index_add(0, self.p, s6)
        return W, S1, sym3(S6)

    def project(self, normals):
        """``normals[p] . point`` for every crossing; ``normals`` (P, 3), one per pair."""
        va, dv, _ = self.geo
        if not self.sparse:
            if self.eidx is not None:
                va, dv = va[self.eidx], dv[self.eidx]
            return va @ normals.T + self.alpha * (dv @ normals.T)
        n = normals[self.p]
        return (va[self.e] * n).sum(-1) + self.alpha * (dv[self.e] * n).sum(-1)

    def pair_values(self, x):
        """Broadcast a per-pair (P,) tensor to the crossings' shape."""
        return x[None, :] if not self.sparse else x[self.p]


def plane_eigenvalues(W, S1, S2, opts):
    """Per pair: smallest eigenvalue of the weighted crossing covariance (the weighted mean squared
    distance to the best plane), scaled by W / (W + weight_floor); gradient through eigvalsh."""
    _, cov = covariance(W, S1, S2)
    lam = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(-1, -2)))[:, 0].clamp_min(0.0)
    return lam * (W / denominator(W, opts))


def denominator(W, opts):
    return W + max(opts.weight_floor, EPS)


def reduce_pairs(per_pair, reduction: str):
    return per_pair.sum() if reduction == "sum" else per_pair.mean()

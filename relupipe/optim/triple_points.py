"""Triple points of each face's leading channel triple (thesis eq. 4.13-4.25), for the contour
loss's ``triples: top``: the points and weights without gradient, their moments for the planes,
then their residuals about the planes with a written-out backward (``TripleResiduals``, the
counterpart of ``contour.PlaneResiduals``).

Per face with leading channels (c0, c1, c2) (``contour.top_triples``): the point where
f_c0 = f_c1 = f_c2, barycentric (a, b, g = 1 - a - b) by Cramer's rule; the weight
``w = prob * inside`` with ``prob`` the permanent of pi[corner k, slot s] (the softmax
probability, sharpness beta_t, of channel c_s at corner k; without ``symmetric`` the
corner-ordered product pi[0,0] pi[1,1] pi[2,2]) and ``inside = sig(k a) sig(k b) sig(k g)``; the
point ``q = a' v0 + b' v1 + (1 - a' - b') v2`` with a', b' clamped to [-1, 2]. It counts for the
triple's three pairs.

Everything is laid out in rows, (3, M) or (3 slots, 3 corners, M), so every operation is one
vectorized pass over the faces. Autograd over the same ~80 small operations cost 3x the forward
(each column ``select`` of a (M, 3, 3) tensor fills a zero tensor of its parent's shape in the
backward); the written-out backward is about as cheap as the forward.
"""

from __future__ import annotations

import torch

from relupipe.field.ops import channels_first
from relupipe.optim.contour import cramer_terms, triple_index, triple_rows


def _cramer(fcm, cols, ch):
    """Flat ids (9M,) into the channel-major field ``fcm`` (C, N) of (slot s, corner k) and the
    triple point's barycentric a, b by Cramer's rule, with the intermediates of the backward
    (``cols`` (3 corners, M) and ``ch`` (3 slots, M): the faces' corners and their triple's
    channels, int32 rows)."""
    idx = _corner_ids(fcm, cols, ch)
    sel = fcm.reshape(-1).index_select(0, idx).reshape(3, 3, cols.shape[1])
    h1, h2 = sel[0] - sel[1], sel[0] - sel[2]  # (3 corners, M): both vanish at the point
    return idx, cramer_terms(h1, h2, 0)


def _corner_ids(fcm, cols, ch):
    """Flat ids (9M,) into ``fcm`` (C, N) of channel ``ch[s]`` at corner ``cols[k]``, (slot, corner) order."""
    return torch.add(cols[None, :, :], ch[:, None, :], alpha=fcm.shape[1]).reshape(-1)


def _minors(P):
    """(3, 3, M): ``minor[s, k]``, the permanent of P (3 slots, 3 corners, M) without slot s and
    corner k: ``P[s+1, k+1] P[s+2, k+2] + P[s+2, k+1] P[s+1, k+2]`` (indices mod 3), its four
    shifted tables read by one gather of whole rows of the (9, M) view (``torch.roll`` of the
    (3, 3, M) table copies it element by element, 4x slower)."""
    m = P.shape[2]
    four = P.reshape(9, m).index_select(0, _minor_rows(P.device)).view(4, 3, 3, m)
    return four[0].mul_(four[1]).add_(four[2].mul_(four[3]))


def _minor_rows(device):
    """(36,) row ids into the (9, M) view: the tables P[s + a, k + b] for (a, b) = (1, 1), (2, 2),
    (2, 1), (1, 2)."""
    from relupipe.optim.contour import _INDEX

    key = ("minor_rows", str(device))
    if key not in _INDEX:
        _INDEX[key] = torch.tensor([((s + a) % 3) * 3 + (k + b) % 3 for a, b in ((1, 1), (2, 2), (2, 1), (1, 2))
                                    for s in range(3) for k in range(3)], dtype=torch.long, device=device)
    return _INDEX[key]


class TopTriples:
    """The leading triple's point and weight on every face of ``cols`` (3 corners, M: int32
    corner ids, ``contour.face_columns``), without gradient.

    ``f`` (N, C) field, ``corners`` (3 corners, 3 coordinates, M) positions of the faces'
    corners, ``tid`` (M,) each face's triple (``contour.top_triples``). ``moments()`` gives the
    per-pair sums for the planes, ``residuals(normals, centres)`` the differentiable part.

    With ``tau``, faces whose point lies farther than ``tau / sharpness`` outside the triangle
    (a barycentric coordinate below it) are dropped: their inside test, hence their weight, is
    below ``sigmoid(-tau)`` (the active set's bound). Along the sphere's run the kept share falls
    from 74% to under 1%, the dropped weight at ~1e-6 of the total. ``fcm``: the field's
    channel-major copy when the caller has one (``contour.other_max``)."""

    def __init__(self, f, cols, corners, tid, beta_t: float, sharpness: float, symmetric: bool,
                 tau: float | None = None, fcm=None) -> None:
        c = f.shape[1]
        trip, tp = triple_index(c, f.device)
        self.f, self.beta_t, self.k, self.symmetric, self.c = f, float(beta_t), float(sharpness), symmetric, c
        with torch.no_grad():
            fcm = channels_first(f.detach()) if fcm is None else fcm  # (C, N)
            ch = triple_rows(c, f.device).index_select(1, tid)  # (3 slots, M): each face's triple's channels
            idx, cr = _cramer(fcm, cols, ch)
            if tau is not None and cols.shape[1]:
                a, b = cr[1], cr[2]
                keep = torch.nonzero(torch.minimum(torch.minimum(a, b), 1 - a - b) >= -tau / self.k).reshape(-1)
                if len(keep) < cols.shape[1]:
                    # every term is per face: the kept faces' columns are their own, gathered as
                    # whole rows of (rows, M) tables (a (3, 3, M) table along its last dim is 10x slower)
                    cols, tid, ch = cols.index_select(1, keep), tid.index_select(0, keep), ch.index_select(1, keep)
                    corners = corners.reshape(9, -1).index_select(1, keep).view(3, 3, -1)
                    idx = _corner_ids(fcm, cols, ch)
                    cr = tuple(torch.stack(cr).index_select(1, keep).unbind(0))
            self.cols, self.corners, self.tid, self.idx = cols, corners, tid, idx
            self.pp = tp.T.contiguous().index_select(1, tid)  # (3, M): the triple's pairs
            m = cols.shape[1]
            det, a, b = cr[:3]
            sa, sb, sg = torch.sigmoid(self.k * a), torch.sigmoid(self.k * b), torch.sigmoid(self.k * (1 - a - b))
            inside = sa * sb * sg
            self.pi = torch.softmax(self.beta_t * fcm, dim=0)  # (C, N), the same at every corner of a vertex
            P = self.pi.reshape(-1).index_select(0, idx).reshape(3, 3, m)  # (slot, corner, M)
            if symmetric:
                minor = _minors(P)
                prob = P[0, 0] * minor[0, 0] + P[1, 0] * minor[1, 0] + P[2, 0] * minor[2, 0]
            else:
                minor = None
                prob = P[0, 0] * P[1, 1] * P[2, 2]
            self.w = prob * inside
            ac, bc = a.clamp(-1.0, 2.0), b.clamp(-1.0, 2.0)
            v0, v1, v2 = corners
            self.q = ac * v0 + bc * v1 + (1 - ac - bc) * v2  # (3, M)
            self._saved = (*cr, sa, sb, sg, inside, prob, P, minor)
            self.wd, self.qd = self.w.double(), self.q.double()

    def moments(self, n_pairs: int):
        """Per pair, float64: total weight (P,), weighted sum (P, 3), weighted second moment
        (P, 3, 3) of the triple points (each face's point counted for its triple's pairs)."""
        from relupipe.optim.contour import sym3

        wd, q = self.wd, self.qd
        wq = wd * q
        x = torch.stack([wd, wq[0], wq[1], wq[2], wq[0] * q[0], wq[1] * q[1], wq[2] * q[2],
                         wq[0] * q[1], wq[0] * q[2], wq[1] * q[2]])  # (10, M), contour._SYM order
        t = triple_index(self.c, wd.device)[0].shape[0]
        per_triple = torch.zeros(10, t, dtype=wd.dtype, device=wd.device).index_add_(1, self.tid, x)
        m = per_triple @ triple_pair_incidence(self.c, n_pairs, wd.device)  # (10, P)
        return m[0], m[1:4].T, sym3(m[4:10].T)

    def residuals(self, normals, centres):
        """Per pair, float64, with gradient: the triple points' total weight (P,) and
        ``sum w (n . (q - c))^2`` (P,) about planes through ``centres`` with unit ``normals``
        (P, 3), held fixed."""
        out = TripleResiduals.apply(self, normals.detach().double(), centres.detach().double(), self.f)
        return out[:, 0], out[:, 1]

    def field_gradient(self, lw, lq):
        """(N, C) gradient of the field from those of the weights ``lw`` (M,) and points ``lq``
        (3, M) (field precision)."""
        det, a, b, axy, bxy, xxy, axz, bxz, xxz, sa, sb, sg, inside, prob, P, minor = self._saved
        v0, v1, v2 = self.corners
        lprob = lw * inside
        lt = lw * prob * inside * self.k  # d inside / d a = k inside (sg - sa), through g = 1 - a - b
        la = (lq * (v0 - v2)).sum(0) * ((a >= -1) & (a <= 2)) + lt * (sg - sa)
        lb = (lq * (v1 - v2)).sum(0) * ((b >= -1) & (b <= 2)) + lt * (sg - sb)
        # Cramer's rule: a = A / det, b = B / det
        lA, lB = la / det, lb / det
        ld = -(lA * a + lB * b)
        l_axy, l_bxy, l_xxy = lB * xxz + ld * bxz, -lA * xxz - ld * axz, lA * bxz - lB * axz
        l_axz, l_bxz, l_xxz = -lB * xxy - ld * bxy, lA * xxy + ld * axy, -lA * bxy + lB * axy
        lh1 = torch.stack([l_axy, l_bxy, -(l_axy + l_bxy + l_xxy)])  # (3 corners, M)
        lh2 = torch.stack([l_axz, l_bxz, -(l_axz + l_bxz + l_xxz)])
        lsel = torch.stack([lh1 + lh2, -lh1, -lh2])  # (3 slots, 3 corners, M)
        if self.symmetric:
            lP = lprob * minor
        else:
            lP = torch.zeros_like(P)
            lP[0, 0], lP[1, 1], lP[2, 2] = lprob * P[1, 1] * P[2, 2], lprob * P[0, 0] * P[2, 2], lprob * P[0, 0] * P[1, 1]
        # softmax over the channels at each corner: d pi_c = pi_c (d z_c - sum_s pi_s d z_s), z = beta_t f
        dot = (lP * P).sum(0)  # (3 corners, M)
        n = self.pi.shape[1]
        D = torch.zeros(n, dtype=dot.dtype, device=dot.device).index_add_(0, self.cols.reshape(-1), dot.reshape(-1))
        vals = lsel.add_(lP.mul_(P), alpha=self.beta_t)
        g = torch.zeros(self.c * n, dtype=vals.dtype, device=vals.device).index_add_(0, self.idx, vals.reshape(-1))
        g = g.reshape(self.c, n).sub_(self.pi * D, alpha=self.beta_t)
        return g.T


def triple_pair_incidence(c: int, n_pairs: int, device):
    """(T, P) float64: 1 where pair p is one of triple t's three pairs."""
    from relupipe.optim.contour import _INDEX

    key = ("triple_pairs", c, str(device))
    if key not in _INDEX:
        tp = triple_index(c, device)[1]
        _INDEX[key] = torch.zeros(len(tp), n_pairs, dtype=torch.float64, device=device).scatter_(1, tp, 1.0)
    return _INDEX[key]


class TripleResiduals(torch.autograd.Function):
    """``TopTriples.residuals``: per pair ``[sum w, sum w r^2]`` (P, 2) with ``r = n . q - n . c``
    over the faces whose triple has the pair, float64; the backward's gradients of ``w`` and
    ``q`` go through ``TopTriples.field_gradient`` into the field."""

    @staticmethod
    def forward(ctx, tri, normals, centres, f):
        pp = tri.pp.reshape(-1)
        m = tri.pp.shape[1]
        off = (normals * centres).sum(1)  # (P,): n . c
        npp = normals.T.contiguous().index_select(1, pp).reshape(3, 3, m)  # (coordinate, pair k, M)
        r = (npp * tri.qd[:, None, :]).sum(0).sub_(off.index_select(0, pp).reshape(3, m))  # (3 pairs, M)
        wd3 = tri.wd.expand(3, m)
        zeros = torch.zeros(len(normals), dtype=r.dtype, device=r.device)
        W = zeros.index_add(0, pp, wd3.reshape(-1))
        R = zeros.index_add(0, pp, (wd3 * r * r).reshape(-1))
        ctx.tri = tri
        ctx.save_for_backward(r, npp)
        return torch.stack([W, R], dim=1)

    @staticmethod
    def backward(ctx, gout):
        tri = ctx.tri
        r, npp = ctx.saved_tensors
        pp = tri.pp.reshape(-1)
        gW, gN = (gout[:, k].index_select(0, pp).reshape(r.shape) for k in (0, 1))
        lw = (gN * r * r + gW).sum(0)  # (M,)
        lq = (npp * (2 * gN * r)[None]).sum(1).mul_(tri.wd)  # (3, M): w sum_k 2 gN_k r_k n_k
        dt = tri.f.dtype
        return None, None, None, tri.field_gradient(lw.to(dt), lq.to(dt))

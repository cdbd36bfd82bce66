"""Soft area fractions of a field's argmax regions (the area balance loss, thesis 4.3.2), with a
written-out backward.

``frac_c = sum_s w_s softmax(beta x_s)_c`` over samples ``x_s``, each the mean of the field at a
few vertices (face centroids: 3 corners, edge midpoints: 2 ends), with weights ``w_s`` (area
shares). The samples are formed channel-major, from whole rows of the (C, N) field, and the
softmax runs over the C rows of each (C, S) table (over rows of 6 values it does not
vectorize); the backward is ``A^T (beta w_s p_s (g - p_s . g))`` with ``A`` the samples'
averaging: one GEMV, three passes and an ``index_add`` of whole rows into the channel-major
gradient per end of a sample (faster on CPU than a sparse product, which needs the (S, C)
transpose), where autograd spent two transposed copies, a zero fill and the softmax backward.
"""

from __future__ import annotations

import torch


class SoftmaxAreas(torch.autograd.Function):
    """(C,) soft area fractions from the (N, C) field ``f``; ``samples`` from ``sample_groups``."""

    @staticmethod
    def forward(ctx, f, samples, beta: float):
        frac, probs = 0.0, []
        for ends, _, ws in samples:
            fcm = torch.mul(f.T, beta / len(ends), out=f.new_empty(f.shape[::-1]))  # (C, N): beta / k f
            x = fcm.index_select(1, ends[0])
            for k in ends[1:]:
                x.add_(fcm.index_select(1, k))
            p = torch.softmax(x, dim=0)  # (C, S)
            probs.append(p)
            frac = frac + p @ ws
        ctx.save_for_backward(*probs)
        ctx.samples, ctx.beta, ctx.n = samples, beta, f.shape[0]
        return frac

    @staticmethod
    def backward(ctx, g):
        probs = ctx.saved_tensors
        grad = probs[0].new_zeros(probs[0].shape[0], ctx.n)  # (C, N)
        for p, (ends, _, ws) in zip(probs, ctx.samples):
            g = g.to(p.dtype)
            # d frac_c / d x_{s,k} = beta w_s p_{s,c} (delta_ck - p_{s,k}); x_s the mean of its ends
            gx = (g[:, None] - (g @ p)[None, :]).mul_(p).mul_(ws * (ctx.beta / len(ends)))  # (C, S)
            for k in ends:  # whole rows of the channel-major table
                grad.index_add_(1, k, gx)
        return grad.T, None, None


def sample_groups(mt, samples: int):
    """The area balance's samples: per kind, the vertices averaged ((S,) ids each), the sparse
    (S, N) averaging and its transpose (``sparse_operator``) and the weights (S,): face centroids (area / 4 with 4
    samples, area with 1) and, with 4 samples, edge midpoints (a quarter of each adjacent face's
    area); the weights sum to 1."""
    from relupipe.field.ops import sparse_operator

    a = mt.face_areas / mt.face_areas.sum()
    n, e = mt.n_vertices, mt.edges

    def group(ends, ws):
        k, s = ends.shape[1], len(ends)
        rows = torch.arange(s, device=mt.device).repeat_interleave(k)
        vals = torch.full((k * s,), 1.0 / k, dtype=mt.dtype, device=mt.device)
        return tuple(ends[:, j].contiguous() for j in range(k)), sparse_operator(rows, ends.reshape(-1), vals, (s, n)), ws

    out = [group(mt.F, a / 4 if samples == 4 else a)]
    if samples == 4:
        ew = torch.zeros(len(e), dtype=mt.dtype, device=mt.device)
        ew.index_add_(0, mt.face_edges.reshape(-1), (a[:, None] / 4).expand(-1, 3).reshape(-1))
        out.append(group(e, ew))
    return out

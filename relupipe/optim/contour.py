"""Shared, vectorized machinery of the contour losses (thesis 4.3.1 and 4.7); not a loss itself
(their options and base class: ``relupipe.optim.contour_base``, which imports no torch).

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
(``tau = 12``: 6e-6; the loss then differs from the dense one by about 5e-6 relative, its
gradient by float32 rounding). The kept entries (about 1.3 per edge at beta 40 against 15
pairs) are computed sparsely, sorted by pair, so per-pair sums are segment sums. The per-pair
loss divides by ``W + weight_floor`` (about one crossing), so a pair whose total weight is
negligible contributes negligibly (checked against the dense loss in
``tests/test_losses3d.py``). When most entries are active (low beta) the dense (edge, pair) grid
of the active edges is computed instead: its GEMMs are faster. Without visibility (C <= 2 or
``visible: false``) the edge-level rule is used: an edge whose endpoints share the argmax k
with a top-two gap >= m at both ends has, for pairs (k, j), ``d_a d_b >= m^2`` and otherwise a
gate ``<= sigmoid(-beta m)``, with ``m = max(sqrt(tau / beta), tau / beta)``. A triple weight
has a factor ``<= exp(-tau)`` unless each corner's channel is within ``tau / beta_t`` of that
corner's top, so faces with fewer than 3 such near-top channels around them are dropped.

Refresh: the margins include ``active_slack`` (values moving by up to s change d and g by up to
2s), so the set stays a bound while no value has moved by more than s since it was computed;
it is recomputed after ``active_every`` steps, or as soon as some value moved by more than s or
beta dropped, whichever comes first (one max over the field per step to check).
"""

from __future__ import annotations

import math
import weakref
from itertools import combinations, permutations

import torch

from relupipe.field.ops import channels_first

EPS = 1e-8
DENSE_ABOVE = 3  # active entries above 1/3 of the active edges' (edge, pair) grid: compute the grid
WHOLE_ABOVE = 0.95  # active edges (faces) above this share of the mesh: take them all (see ActiveSet.update)


_INDEX: dict = {}  # (kind, C, device) -> index tensors; shared, never modified
_ZERO = torch.zeros(())  # the 0-dim input of an addcmul that is a product only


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


def triple_rows(c: int, device) -> torch.Tensor:
    """``triple_index``'s channel triples as contiguous int32 rows (3, T)."""
    key = ("triple_rows", c, str(device))
    if key not in _INDEX:
        _INDEX[key] = triple_index(c, device)[0].to(torch.int32).T.contiguous()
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


class Entries:
    """Active (edge, pair) entries, sorted by pair, with the flat indices their values are read at.

    Sums per pair are segment sums over the sorted runs: ``index_add`` into 15 bins serializes
    on CPU (14 ms against 2.5 ms for 127k entries, the largest cost of the loss)."""

    def __init__(self, e, p, edges, n: int, pairs) -> None:
        self.e, self.p, self.P = e, p, len(pairs)
        self.lengths = torch.bincount(p, minlength=self.P)
        self.n = n
        self.a, self.b = a, b = edges[e, 0], edges[e, 1]
        i, j = pairs[p, 0], pairs[p, 1]
        # flat ids into the channel-major (C, N) field: f_i, f_j at a, then at b
        self.pair_ids = torch.stack([i * n + a, j * n + a, i * n + b, j * n + b])  # (4, K)
        self.cache: dict = {}  # per-geometry gathers, valid while the entries are

    def other_ids(self, om):
        """(2, K) flat ids into the channel-major field of the other maximum's channel at a and b
        (``om`` (N, W) from ``other_max``)."""
        omf, w = om.reshape(-1), om.shape[1]
        key = ("other_rows", w)  # the entries' flat ids into the (N, W) table
        if key not in self.cache:
            self.cache[key] = (self.a * w + self.p, self.b * w + self.p)
        ap, bp = self.cache[key]
        return torch.stack([omf.index_select(0, ap) * self.n + self.a, omf.index_select(0, bp) * self.n + self.b])

    def geometry(self, geo):
        """Edge starts and directions of the entries as (3, K) float64 rows (cached)."""
        key = id(geo[0])
        if key not in self.cache:
            self.cache[key] = tuple(g.index_select(0, self.e).double().T.contiguous() for g in geo[:2])
        return self.cache[key]

    def per_pair(self, x):
        """(K, ...) -> (P, ...) sums per pair."""
        return torch.segment_reduce(x, "sum", lengths=self.lengths, axis=0)


class Scratch:
    """The dense grid's (E, P) buffers, kept from one step to the next for the ``Crossings`` that
    holds them. Each step's grid is a dozen fresh tables of the same shape; allocated anew, glibc
    hands some back to the kernel at the end of a step and every page faults in again at the next
    (1,600 faults and ~4 ms of system time per step on the 20k-face sphere). One holder at a time:
    a ``Crossings`` until its backward has run (while nothing else refers to it), or the active set
    during a refresh; while a ``Crossings`` waits for its backward, any other grid or refresh is
    computed in fresh tensors."""

    def __init__(self) -> None:
        self.buffers: dict = {}
        self._holder = None  # weakref to the Crossings holding the buffers

    def claim(self, owner) -> bool:
        """Take the buffers for ``owner`` (a ``Crossings``, or the ``ActiveSet`` for the tables of
        a refresh), unless another ``Crossings`` still waits for its backward."""
        held = self._holder() if self._holder is not None else None
        if held is not None and held is not owner and not getattr(held, "backward_done", True):
            return False
        self._holder = weakref.ref(owner)
        return True

    def holds(self, cr) -> bool:
        return self._holder is not None and self._holder() is cr

    def get(self, name: str, shape, like):
        t = self.buffers.get(name)
        if t is None or t.shape != shape or t.dtype != like.dtype or t.device != like.device:
            t = self.buffers[name] = like.new_empty(shape)
        return t

    def clear(self) -> None:
        self.buffers = {}


class ActiveSet:
    """Edges (and faces) near the region boundaries, refreshed every few steps."""

    def __init__(self, opts) -> None:  # a ContourOptions (relupipe.optim.contour_base)
        self.opts = opts
        self.step = None
        self.edges = None
        self.faces = None
        self.entries = None
        self.ref = self.betas = None
        self.whole = False  # the last refresh kept every edge (dense grid) and every face
        self.face_cache: dict = {}
        self.edge_cache: dict = {}  # per-refresh gathers of the active edges' rows
        self.scratch = Scratch()  # the dense grid's buffers (sparse entries need none)

    def _current(self, f, step: int, beta: float, triple_beta) -> bool:
        """Whether the set computed at ``self.step`` still bounds every dropped weight: same step,
        or fewer than ``active_every`` steps since and either nothing was left out (the whole
        mesh: no test needed) or no value moved by more than ``active_slack`` and no sharpness
        lowered (a lower beta widens the margins)."""
        o = self.opts
        if self.step is None or step < self.step:
            return False
        if step == self.step:
            return True
        if step - self.step >= o.active_every or o.active_every == 1:
            return False
        if self.whole:
            return True  # nothing left out: a bound whatever the values and sharpness
        if beta < self.betas[0] or (triple_beta is not None and self.betas[1] is not None and triple_beta < self.betas[1]):
            return False
        return bool((f - self.ref).abs().max() <= o.active_slack)

    def _top2(self, field):
        f = field.detach()
        if f.shape[1] < 2:
            return torch.zeros(len(f), dtype=torch.long, device=f.device), torch.zeros(len(f), device=f.device)
        top = f.topk(2, dim=1)
        return top.indices[:, 0], top.values[:, 0] - top.values[:, 1]

    def update(self, field, mt, beta: float, step: int, triple_beta: float | None, want_faces: bool,
               pairs=None, om=None):
        o = self.opts
        f = field.detach()
        if self._current(f, step, beta, triple_beta):
            return self.edges, self.faces
        slack = o.active_slack if o.active_every > 1 else 0.0
        e = mt.edges
        if pairs is not None and om is not None and f.shape[1] > 2:
            # per (edge, pair): the crossing factor sigmoid(-beta da db) and the visibility gate
            # (<= sigmoid(beta max(g_a, g_b))) must both exceed sigmoid(-tau)
            with torch.no_grad():
                # vertex-major (N, P) tables (gathering whole rows per edge is the fast direction):
                # differences and means of every pair by one small GEMM each
                Dm, Sm, pad = grid_operators(f.shape[1], pairs, f.dtype)
                d = torch.addmm(pad, f, Dm)  # (N, W): the padding columns never pass
                lim = o.active_tau / max(beta, 1e-12)
                # values may move by `slack` before the next refresh: d by 2 slack, g by 2 slack.
                # Both tests as float signs (x <= c as x - c <= 0: the same decisions; bool tensors
                # are 5-10x slower on CPU): the gate's margin per vertex, >= 0 where it passes
                gv = (f @ Sm - f.gather(1, om)).add_(lim + 2 * slack)
                a, b = mt.edge_ends
                shape = (len(e), om.shape[1])  # the (E, W) tables: in the scratch buffers when free
                buf = ((lambda name: self.scratch.get(name, shape, f)) if self.scratch.claim(self)
                       else (lambda name: f.new_empty(shape)))
                da, db = (torch.index_select(d, 0, k, out=buf(n)) for k, n in ((a, "da"), (b, "db")))
                prod = torch.mul(da, db, out=buf("w1"))
                if slack > 0:
                    prod.add_(da.abs_().add_(db.abs_()), alpha=-2 * slack)
                prod.sub_(lim + 4 * slack * slack)  # <= 0 where the crossing factor passes
                gate = torch.maximum(torch.index_select(gv, 0, a, out=buf("ga")),
                                     torch.index_select(gv, 0, b, out=buf("gb")), out=buf("s"))
                mask = torch.le(torch.maximum(prod, gate.neg_(), out=prod), 0.0, out=gate)  # 1.0: active
                per_edge = mask @ torch.ones(mask.shape[1], dtype=mask.dtype, device=mask.device)
                act = per_edge > 0
                self.entries = None
                if float(per_edge.sum()) * DENSE_ABOVE <= int(act.sum()) * len(pairs):
                    ent = torch.nonzero(mask.T)  # (K, 2): pair id, edge id; sorted by pair
                    self.entries = Entries(ent[:, 1].contiguous(), ent[:, 0].contiguous(), e, len(f), pairs)
                # else most pairs are active (low beta): the dense grid of the active edges is faster
        else:
            self.entries = None
            lab, gap = self._top2(f)
            m = edge_margin(beta, o.active_tau) + 2 * slack  # a gap moves by up to 2 slack
            act = (lab[e[:, 0]] != lab[e[:, 1]]) | (gap[e[:, 0]] < m) | (gap[e[:, 1]] < m)
        self.edges = torch.nonzero(act).reshape(-1)
        # nearly every edge on the dense grid: all of them (a superset is a bound too), so no
        # gathers or per-refresh caches, and the set is kept without slack tests while whole
        if len(self.edges) == len(e) or (self.entries is None and len(self.edges) >= WHOLE_ABOVE * len(e)):
            self.edges = None
        if want_faces:
            # a triple weight needs, at each corner, its channel within m of that corner's top
            # (else a factor <= exp(-beta_t m)); so at least 3 channels near-top around the face
            mt_ = o.active_tau / max(triple_beta, 1e-12) + 2 * slack
            cand = f >= (f.max(dim=1, keepdim=True).values - mt_)  # (N, C)
            self.faces = torch.nonzero(union_count(cand, mt.F) >= 3).reshape(-1)
            if len(self.faces) >= WHOLE_ABOVE * len(mt.F):
                self.faces = None  # every face (the triple points drop the far ones themselves)
        self.step, self.ref, self.betas = step, f.clone() if slack > 0 else None, (beta, triple_beta)
        # every edge on the dense grid and every face: kept until the next scheduled refresh
        self.whole = self.entries is None and self.edges is None and self.faces is None
        self.face_cache, self.edge_cache = {}, {}
        if self.entries is not None:
            self.scratch.clear()
        return self.edges, self.faces

    def face_rows(self, mt, V):
        """The active faces' corner ids (M, 3), the same as rows (3 corners, M) (``face_columns``)
        and corner positions as rows (3 corners, 3 coordinates, M) (``corner_rows``), kept until
        the next refresh (all faces when the set has none)."""
        key = id(V)
        if key not in self.face_cache:
            faces = mt.F if self.faces is None else mt.F.index_select(0, self.faces)
            self.face_cache = {key: (faces, face_columns(faces), corner_rows(V, faces))}
        return self.face_cache[key]


def face_columns(faces):
    """Corner ids of ``faces`` (M, 3) as contiguous int32 rows (3 corners, M), the triple
    points' form (int64 arithmetic on the transposed faces is 10x slower on CPU)."""
    return faces.to(torch.int32).T.contiguous()


def corner_rows(V, faces):
    """Corner positions of ``faces`` (M, 3) as (3 corners, 3 coordinates, M) rows."""
    return rows(V, faces).permute(1, 2, 0).contiguous()


def pair_operators(c: int, pairs, dtype):
    """(C, P) matrices with ``f @ D = f_i - f_j`` and ``f @ S = (f_i + f_j) / 2`` per pair."""
    key = ("pair_ops", c, str(pairs.device), dtype)
    if key not in _INDEX:
        D = torch.zeros(c, len(pairs), dtype=dtype, device=pairs.device)
        cols = torch.arange(len(pairs), device=pairs.device)
        D[pairs[:, 0], cols] = 1.0
        S = D.clone()
        D[pairs[:, 1], cols] = -1.0
        S[pairs[:, 1], cols] = 1.0
        _INDEX[key] = (D, 0.5 * S)
    return _INDEX[key]


#: the padding pairs' difference at every vertex: their crossing factor sigmoid(-beta d_a d_b) is 0
#: for any beta above 1e-28 (float32), so they add nothing forward or backward
PAD_DIFFERENCE = 1e15


def grid_width(n_pairs: int) -> int:
    """Columns of the dense grid's (E, W) tables for ``n_pairs`` pairs: the next multiple of 16 when
    that adds at most one column in 15 (6 channels: 15 pairs in 16 columns), else ``n_pairs``.
    MKL's GEMMs over the grid's long edge axis are 3x faster with 16 columns than with 15
    (0.19 against 0.55 ms for (10, E) @ (E, 15) at 30k edges) while the other passes cost 1/15
    more; the extra columns are padding pairs that never cross (``grid_operators``)."""
    w = -(-n_pairs // 16) * 16
    return w if 15 * (w - n_pairs) <= n_pairs else n_pairs


def grid_operators(c: int, pairs, dtype):
    """``pair_operators`` over the dense grid's ``grid_width`` columns, and the (1, W) row added
    to ``f @ D``: zero columns past the pairs, whose differences are then ``PAD_DIFFERENCE``
    everywhere (no crossing, weight 0) and whose margins are those of the other maximum."""
    key = ("grid_ops", c, str(pairs.device), dtype)
    if key not in _INDEX:
        D, S = pair_operators(c, pairs, dtype)
        p, w = len(pairs), grid_width(len(pairs))
        pad = torch.zeros(c, w - p, dtype=dtype, device=pairs.device)
        row = torch.zeros(1, w, dtype=dtype, device=pairs.device)
        row[0, p:] = PAD_DIFFERENCE
        _INDEX[key] = (torch.cat([D, pad], 1), torch.cat([S, pad], 1), row)
    return _INDEX[key]


def union_count(flags, faces):
    """Per face, how many channels are flagged at one of its corners at least ((N, C) bool)."""
    c = flags.shape[1]
    if c > 20:
        return (flags[faces[:, 0]] | flags[faces[:, 1]] | flags[faces[:, 2]]).sum(dim=1)
    bits = (flags.to(torch.int32) << torch.arange(c, dtype=torch.int32, device=flags.device)).sum(dim=1, dtype=torch.int32)
    u = bits[faces[:, 0]] | bits[faces[:, 1]] | bits[faces[:, 2]]
    key = ("popcount", c, str(flags.device))
    if key not in _INDEX:
        v = torch.arange(1 << c, device=flags.device)
        _INDEX[key] = sum(((v >> k) & 1) for k in range(c))
    return _INDEX[key][u.long()]


def top_channels(x, k: int, scratch: bool = False):
    """(k, K) long: per column of the channel-major ``x`` (C, K), its ``k`` largest channels,
    largest first, ties to the lower channel (as ``topk`` on distinct values). By max-reductions
    over the C rows with float masks: ``topk`` over rows of 6 values and bool tensors are slow on
    CPU (1.5 ms against 0.35 ms for 20k columns). ``scratch``: ``x`` is a contiguous table of the
    caller's own, overwritten here (else copied)."""
    c = x.shape[0]
    x = x.detach() if scratch else x.detach().clone(memory_format=torch.contiguous_format)
    rank = torch.arange(c, 0, -1, dtype=x.dtype, device=x.device)[:, None]  # the lower channel ranks higher
    hit, first = torch.empty_like(x), torch.empty_like(x)
    out = []
    for r in range(k):
        torch.eq(x, x.amax(dim=0), out=hit).mul_(rank)  # rank where maximal, else 0
        top = hit.amax(dim=0)
        out.append(top)
        if r < k - 1:  # drop the channel found (finite: -inf times the 0s of the mask is nan)
            x.add_(torch.eq(hit, top, out=first), alpha=-torch.finfo(x.dtype).max)
    return (c - torch.stack(out)).long().clamp_(0, c - 1)  # clamp: columns with a nan


def other_max(field, pairs, fcm=None):
    """(N, W) long channel ids, vertex-major: per vertex and pair, the channel with the largest
    value outside the pair (C >= 3; no gradient: the values are gathered where needed, with
    theirs; ``fcm``: the field's channel-major copy, ``channels_first``, when the caller has
    one). ``W = grid_width(P)``: the columns past the P pairs (the dense grid's padding) repeat
    the first pair's. Of the vertex's three leading channels the first outside the pair: a (C^3, W) table of
    which channel, read at each vertex's first three by one gather of whole rows (8x faster on
    CPU than gathering single entries of the leading three); up to 16 channels, then the first
    outside among the first two, else the third."""
    c = field.shape[1]
    key = ("other_max", c, str(pairs.device))
    if key not in _INDEX:  # (C^3, P) or (C^2, P, 2): k1 if outside the pair, else k2 if outside, else k3
        k = torch.arange(c, device=pairs.device)
        ks = [t.reshape(-1, 1) for t in torch.meshgrid(*(k,) * (3 if c <= 16 else 2), indexing="ij")]
        i, j = pairs[:, 0][None, :], pairs[:, 1][None, :]
        out1, out2 = ((t != i) & (t != j) for t in ks[:2])
        table = (torch.where(out1, ks[0], torch.where(out2, ks[1], ks[2])) if c <= 16
                 else torch.stack([torch.where(out1, ks[0], ks[1]), (~out1 & ~out2).long()], dim=2))
        pad = grid_width(len(pairs)) - len(pairs)
        _INDEX[key] = torch.cat([table, table[:, :1].expand(-1, pad, *table.shape[2:])], 1).contiguous()
    with torch.no_grad():
        top = (top_channels(channels_first(field.detach()), 3, scratch=True) if fcm is None
               else top_channels(fcm, 3))  # (3, N)
        if c <= 16:
            return _INDEX[key].index_select(0, (top[0] * c + top[1]) * c + top[2])
        first, third = _INDEX[key].index_select(0, top[0] * c + top[1]).unbind(2)
        return torch.where(third.bool(), top[2][:, None], first)


_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def edge_geometry(mt, V):
    """Per edge: start point va, direction dv = vb - va, and the 6 unique entries of
    va va^T, va dv^T + dv va^T and dv dv^T (for the moments of p = va + alpha dv by GEMMs)."""
    key = ("contour_edge_geometry", id(V))
    if key not in mt.cache:
        va = V[mt.edges[:, 0]]
        dv = V[mt.edges[:, 1]] - va
        r, c = [a for a, _ in _SYM], [b for _, b in _SYM]
        a, d = va.double(), dv.double()
        A = a[:, r] * a[:, c]
        B = a[:, r] * d[:, c] + d[:, r] * a[:, c]
        D = d[:, r] * d[:, c]
        mt.cache[key] = (va, dv, torch.cat([A, B, D], dim=1))  # products in float64 (for the moments)
    return mt.cache[key]


def scatter_matrix(idx, n: int, dtype):
    """Sparse CSR (n, K) matrix ``S`` with ``S @ x == zeros(n, ...).index_add_(0, idx, x)`` for
    ``x`` (K, ...): a 1 at (idx[k], k)."""
    import warnings

    order = torch.argsort(idx, stable=True)
    crow = torch.zeros(n + 1, dtype=torch.long, device=idx.device)
    crow[1:] = torch.cumsum(torch.bincount(idx, minlength=n), 0)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": products with a dense matrix are not
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, order, torch.ones(len(idx), dtype=dtype, device=idx.device),
                                       (n, len(idx)))


def edge_moment_rows(mt, geo):
    """``edge_geometry`` as float32 rows for the dense plane moments ``Y0 @ w + Y1 @ (w alpha) +
    Y2 @ (w alpha^2)``: ``Y0`` (10, E) = [1, va, va va^T (6)], ``Y1`` (9, E) = [dv, va dv^T + dv va^T],
    ``Y2`` (6, E) = dv dv^T. Float32 is enough there: the moments only place the planes (their
    normals move by ~1e-6 against float64 sums); the loss is the residuals about them."""
    key = ("contour_moment_rows", id(geo[0]))
    if key not in mt.cache:
        va, dv, abd = geo
        ones = torch.ones(len(va), 1, dtype=va.dtype, device=va.device)
        mt.cache[key] = (torch.cat([ones, va, abd[:, 0:6].to(va.dtype)], dim=1).T.contiguous(),
                         torch.cat([dv, abd[:, 6:12].to(va.dtype)], dim=1).T.contiguous(),
                         abd[:, 12:18].to(va.dtype).T.contiguous())
    return mt.cache[key]


def dense_values(da, db, ga, gb, beta: float, buf):
    """``crossing_values`` of the dense grid, computed in place on its gathered tables (no
    gradient; ``ga``, ``gb`` None without the gate, else the margins times ``beta``): ``(da, db,
    beta (gb - ga))`` for the backward and ``(w1, s, alpha, gate, w)``. ``buf(name)``: the table
    to write each new one into (``Crossings.buffer``)."""
    w1 = torch.addcmul(_ZERO, da, db, value=-beta, out=buf("w1")).sigmoid_()
    ada = torch.abs(da, out=buf("alpha"))
    s = torch.abs(db, out=buf("s")).add_(ada).add_(EPS)
    alpha = ada.div_(s)
    if ga is None:
        return (da, db, None), (w1, s, alpha, None, w1)
    gdiff = gb.sub_(ga)
    gt = ga.addcmul_(alpha, gdiff).sigmoid_()  # sigmoid(beta lerp(ga, gb, alpha))
    return (da, db, gdiff), (w1, s, alpha, gt, torch.mul(w1, gt, out=buf("w")))


class DenseResiduals(torch.autograd.Function):
    """``Crossings.plane_residuals`` on the dense grid: per column ``[sum w, sum w r^2]`` (W, 2)
    with ``r = (1 - alpha) z_a + alpha z_b`` from the vertex table ``z = n_p . v - n_p . c_p``
    (N, W) (the crossing point's distance to the plane), values from ``dense_values``. The
    backward is written out on the grid (16 passes over its (E, W) entries), added into the
    vertex tables of pair differences and margins by two sparse products each, then into the
    field (two small GEMMs and the other maxima's scatter)."""

    @staticmethod
    def forward(ctx, cr, z, *inputs):
        _, _, (_, _, alpha, _, w) = cr._vals
        a, b = cr.ends()
        buf = cr.buffer
        r = torch.index_select(z, 0, a, out=buf("r"))
        t = torch.index_select(z, 0, b, out=buf("t")).sub_(r)  # n . (v_b - v_a)
        r.addcmul_(alpha, t)
        # what the backward keeps: in the scratch buffers on the grid's first residuals only
        keep = buf if cr.residual_calls == 0 else None
        cr.residual_calls += 1
        wr = torch.mul(w, r, out=keep("wr")) if keep else w * r
        wrr = torch.mul(wr, r, out=keep("wrr")) if keep else wr * r
        ones = w.new_ones(1, len(w))  # column sums as GEMVs: 3x faster than sum(dim=0) on CPU
        out = torch.cat([ones @ w, ones @ wrr], dim=0).T
        ctx.cr = cr
        ctx.save_for_backward(wr.mul_(t), wrr)  # w r t, w r^2
        return out

    @staticmethod
    def backward(ctx, gout):
        cr = ctx.cr
        if cr.scratch is not None and not cr.scratch.holds(cr):
            raise RuntimeError("backward through a contour loss's dense grid after a later evaluation of "
                               "the same loss took over its buffers; evaluate it again")
        wrt, wrr = ctx.saved_tensors
        _, (da, db, gdiff), (w1, s, alpha, gt, w) = cr._vals
        beta = float(cr.beta)
        gw, gn = gout[:, 0].to(w.dtype), gout[:, 1].to(w.dtype)
        buf = cr.buffer  # the forward's r and t are free again
        # L = beta w dloss/dw = beta w (gw + gn r^2); the weight's factors: d w1 = -beta w1 (1 - w1) d(da db),
        # d gate = beta gate (1 - gate) d(ga + alpha (gb - ga))
        L = torch.mul(w, beta * gw, out=buf("r")).addcmul_(wrr, beta * gn)
        la = torch.mul(wrt, 2 * gn, out=buf("t"))  # dloss/dalpha through the point: 2 gn w r t (saved tensors stay as they are)
        Sa, Sb = cr._edge_scatter()
        if gt is not None:
            lh = torch.addcmul(L, L, gt, value=-1.0, out=buf("lh"))  # L (1 - gate)
            la.addcmul_(lh, gdiff, value=1.0 / beta)  # gdiff is beta (gb - ga)
            lgb = torch.mul(lh, alpha, out=buf("lgb"))
            lga = lh.sub_(lgb)
            Gg = torch.addmm(Sa @ lga, Sb, lgb)  # (N, W): of the margins' table
            del lh, lga, lgb
        m = L.addcmul_(L, w1, value=-1.0)  # L (1 - w1): dloss/d(da db) = -m
        # alpha = |da| / s, s = |da| + |db| + eps: d alpha / d|da| = (1 - alpha) / s, d alpha / d|db| = -alpha / s
        k = la.div_(s)
        ka = torch.mul(k, alpha, out=buf("lh"))
        sign = torch.sign(da, out=buf("lgb"))
        lda = k.sub_(ka).mul_(sign).addcmul_(m, db, value=-1.0)
        nldb = ka.mul_(torch.sign(db, out=sign)).addcmul_(m, da)  # minus dloss/d db
        Gd = torch.addmm(Sa @ lda, Sb, nldb, alpha=-1.0)  # (N, W): of the differences' table
        # the tables: d = f D, g = f S - f[om] (the other maximum's value)
        Dm, Sm, _ = grid_operators(cr.f.shape[1], cr.pairs, Gd.dtype)
        # channel-major products: (C, W) @ (W, N) is 5x faster on CPU than (N, W) @ (W, C)
        cr.backward_done = True
        if gt is None:
            return None, None, (Dm @ Gd.T).T
        grad = torch.addmm(Sm @ Gg.T, Dm, Gd.T).T.contiguous()
        return None, None, grad.scatter_add_(1, cr.om, Gg.neg_())


def crossing_values(da, db, ga, gb, beta: float):
    """``crossing_weights`` without gradient, with fewer temporaries (the same arithmetic)."""
    w1 = torch.mul(da, db).mul_(-beta).sigmoid_()
    ada = da.abs()
    s = db.abs().add_(ada).add_(EPS)
    alpha = ada.div_(s)
    if ga is None:
        return w1, s, alpha, None, w1
    gt = torch.lerp(ga, gb, alpha).mul_(beta).sigmoid_()
    return w1, s, alpha, gt, w1 * gt


def crossing_weights(da, db, ga, gb, beta: float):
    """The soft crossing of a pair on an edge from the pair differences ``da``, ``db`` at its ends
    and, with visibility, the margins ``ga``, ``gb`` (None: no gate); any matching shapes.

    Returns ``(w1, s, alpha, gate, w)``: the crossing factor ``sigmoid(-beta da db)``,
    ``s = |da| + |db| + eps``, ``alpha = |da| / s``, the gate ``sigmoid(beta (ga + alpha (gb - ga)))``
    (None without visibility) and the weight ``w = w1 gate``."""
    w1 = torch.sigmoid(-beta * da * db)
    ada = da.abs()
    s = ada + db.abs() + EPS
    alpha = ada / s
    if ga is None:
        return w1, s, alpha, None, w1
    gate = torch.sigmoid(beta * (ga + alpha * (gb - ga)))
    return w1, s, alpha, gate, w1 * gate


def entry_terms(flat, pair_ids, other_ids):
    """Pair differences ``da``, ``db`` and margins ``ga``, ``gb`` (None without ``other_ids``) of
    sparse entries, read from the flat channel-major field (``Entries.pair_ids`` / ``other_ids``)."""
    fai, faj, fbi, fbj = (flat.index_select(0, k) for k in pair_ids)
    if other_ids is None:
        return fai - faj, fbi - fbj, None, None
    foa, fob = (flat.index_select(0, k) for k in other_ids)
    return fai - faj, fbi - fbj, 0.5 * (fai + faj) - foa, 0.5 * (fbi + fbj) - fob


def edge_crossings(field, edges, pairs, beta: float, visible: bool, om=None):
    """Soft crossing weights and interpolation parameters (E, P) on ``edges`` (E, 2), all pairs.

    ``w = sigmoid(-beta d_a d_b)``, ``alpha = |d_a| / (|d_a| + |d_b| + eps)``, the point being
    ``v_a + alpha (v_b - v_a)``. The visibility gate is ``sigmoid(beta g)`` with ``g = (1 - alpha)
    g_a + alpha g_b``, ``g_v = (f_i + f_j) / 2 - max_{k != i, j} f_k`` at endpoint v: a lower bound
    of the exact margin at the crossing point (the max of linear functions is convex), equal to
    it when one channel is the runner-up along the whole edge, from the (N, P) ``other_max`` channels.
    """
    Dm, Sm = pair_operators(field.shape[1], pairs, field.dtype)
    d = field @ Dm  # (N, P) pair differences, then whole rows per edge end
    da, db = d.index_select(0, edges[:, 0]), d.index_select(0, edges[:, 1])
    ga = gb = None
    if visible and field.shape[1] > 2:
        if om is None:
            om = other_max(field, pairs)
        g = field @ Sm - field.gather(1, om[:, :len(pairs)])  # (N, P)
        ga, gb = g.index_select(0, edges[:, 0]), g.index_select(0, edges[:, 1])
    _, _, alpha, _, w = crossing_weights(da, db, ga, gb, beta)
    return w, alpha


def edge_moments(w, alpha, geo, eidx):
    """Per pair, float64: total weight (P,), weighted sum (P, 3), weighted second moment (P, 3, 3), by GEMMs."""
    va, dv, ABD = geo
    if eidx is not None:
        va, dv, ABD = va[eidx], dv[eidx], ABD[eidx]
    w, alpha = w.double(), alpha.double()
    wa = w * alpha
    wa2 = wa * alpha
    W = w.sum(dim=0)
    S1 = w.T @ va.double() + wa.T @ dv.double()
    S6 = w.T @ ABD[:, 0:6] + wa.T @ ABD[:, 6:12] + wa2.T @ ABD[:, 12:18]  # (P, 6)
    return W, S1, sym3(S6)


def sym3(s6):
    """(P, 6) unique entries -> (P, 3, 3) symmetric."""
    r0 = torch.stack([s6[:, 0], s6[:, 3], s6[:, 4]], dim=-1)
    r1 = torch.stack([s6[:, 3], s6[:, 1], s6[:, 5]], dim=-1)
    r2 = torch.stack([s6[:, 4], s6[:, 5], s6[:, 2]], dim=-1)
    return torch.stack([r0, r1, r2], dim=1)


_PERMS = list(permutations(range(3)))


def rows(x, idx):
    """``x[idx]`` for an integer index array, by ``index_select`` (its backward is an
    ``index_add``; advanced indexing's is a much slower accumulating ``index_put``)."""
    return x.index_select(0, idx.reshape(-1)).reshape(*idx.shape, *x.shape[1:])


def cramer_terms(h1, h2, dim: int):
    """Barycentric a, b where both linear functions vanish (their corner values ``h1``, ``h2``
    with the 3 corners along ``dim``), by Cramer's rule: (det, a, b, axy, bxy, xxy, axz, bxz,
    xxz), the intermediates too (``triple_points`` writes the backward with them)."""
    h10, h11, h12 = (h1.select(dim, k) for k in range(3))
    h20, h21, h22 = (h2.select(dim, k) for k in range(3))
    axy, bxy, xxy = h10 - h12, h11 - h12, -h12
    axz, bxz, xxz = h20 - h22, h21 - h22, -h22
    det = axy * bxz - bxy * axz
    det = det + torch.where(det >= 0, EPS, -EPS)
    a = (xxy * bxz - bxy * xxz) / det
    b = (axy * xxz - xxy * axz) / det
    return det, a, b, axy, bxy, xxy, axz, bxz, xxz


def _cramer(h1, h2, sharpness: float):
    """Barycentric (a, b, g) where both linear functions vanish (corner values h (..., 3, ...) on
    dim 1), by Cramer's rule, and the soft inside-the-triangle test."""
    a, b = cramer_terms(h1, h2, 1)[1:3]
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
    fv = rows(field, faces)  # (M, 3, C)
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


def top_triples(field, cols, c: int, fcm=None):
    """(M,) id (into ``triple_index``) of each face's most likely triple: its 3 channels with the
    largest corner maximum (``cols`` (3, M): the faces' corners, ``face_columns``; ``fcm`` as in
    ``other_max``)."""
    key = ("triple_lut", c, str(field.device))
    if key not in _INDEX:  # every order of a triple's channels -> its id
        lut = torch.full((c, c, c), -1, dtype=torch.long, device=field.device)
        for t, trip in enumerate(combinations(range(c), 3)):
            for a, b, d in permutations(trip):
                lut[a, b, d] = t
        _INDEX[key] = lut.reshape(-1)
    f = channels_first(field.detach()) if fcm is None else fcm
    # per channel and face the largest corner value, as whole (C, M) rows (a reduction over the
    # 3 corners of a (M, 3, C) gather is 4x slower)
    score = torch.maximum(torch.maximum(f.index_select(1, cols[0]), f.index_select(1, cols[1])),
                          f.index_select(1, cols[2]))
    top = top_channels(score, 3, scratch=True)
    return _INDEX[key].index_select(0, (top[0] * c + top[1]) * c + top[2])


def add_triple_moments(W, S1, S2, wt, qt, tp):
    """Scatter triple-point moments (per triple) into the three pairs of each triple (float64)."""
    wt, qt = wt.double(), qt.double()
    Wt = wt.sum(dim=0)  # (T,)
    S1t = torch.einsum("mt,mtk->tk", wt, qt)
    S2t = torch.einsum("mtk,mtl->tkl", wt[..., None] * qt, qt)
    idx = tp.reshape(-1)
    W = W.index_add(0, idx, Wt.repeat_interleave(3))
    S1 = S1.index_add(0, idx, S1t.repeat_interleave(3, dim=0))
    S2 = S2.index_add(0, idx, S2t.repeat_interleave(3, dim=0))
    return W, S1, S2


def covariance(W, S1, S2, scatter: bool = False):
    """Per pair the weighted mean and covariance of the moments (``scatter``: ``S2 - S1 S1^T / W``,
    the covariance times W, instead)."""
    mu = S1 / (W[:, None] + EPS)
    if scatter:
        return mu, S2 - S1[:, :, None] * mu[:, None, :]
    cov = S2 / (W[:, None, None] + EPS) - mu[:, :, None] * mu[:, None, :]
    return mu, cov


def zero_moments(n_pairs: int, device):
    """Empty per-pair moments (W, S1, S2), float64."""
    z = torch.zeros(n_pairs, dtype=torch.float64, device=device)
    return z, z.new_zeros(n_pairs, 3), z.new_zeros(n_pairs, 3, 3)


def add_moment_residuals(W, num, Wm, S1m, S2m, normals, centres):
    """``Crossings.plane_residuals``' ``W``, ``num`` plus those of points given by their moments
    (``Wm``, ``S1m``, ``S2m``, float64, with gradient): ``sum w (n . (q - c))^2 = n^T S2 n -
    2 (n . c) (n . S1) + (n . c)^2 W`` (float64: no cancellation worth the name)."""
    n, c = normals.detach().double(), centres.detach().double()
    off = (n * c).sum(1)
    r2 = torch.einsum("pk,pkl,pl->p", n, S2m, n) - 2 * off * (n * S1m).sum(1) + off * off * Wm
    return W + Wm.to(W.dtype), num + r2.to(num.dtype)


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

    Dense (no active set, most entries active, or C <= 2): ``w``, ``alpha`` are (E, P) over
    ``eidx`` (None: all edges) and moments are GEMMs. Sparse: only the (edge, pair) entries of
    the active set, ``w``, ``alpha`` (K,) with edge ids ``e`` and pair ids ``p``; every dropped
    entry has weight below ``sigmoid(-tau)`` (see ``ActiveSet``), so the sums are the dense sums
    up to that. ``w``, ``alpha`` and ``moments`` go through autograd; ``plane_moments`` and
    ``plane_residuals`` (a plane fit: its moments without gradient, then the residuals about
    it with a written-out backward) share one evaluation of the crossings.
    """

    def __init__(self, f, mt, V, pairs, ctx, active, visible: bool, om, sparse: bool = True):
        self.V, self.geo = V, edge_geometry(mt, V)
        self.pairs, self.P, self.mt, self.active = pairs, len(pairs), mt, active
        self.W = grid_width(self.P)  # the dense grid's columns
        self.f, self.om, self.beta = f, om, ctx.beta
        self.visible = visible and f.shape[1] > 2
        self._w = self._alpha = self._points = self._vals = None
        self.entries = None
        self.eidx = None
        self.scratch = None  # the active set's buffers for the dense grid, once claimed
        self.residual_calls, self.backward_done = 0, False
        if active is not None:
            active.update(f, mt, ctx.beta, ctx.step, None, False, pairs, om)
            self.entries = active.entries if sparse else None
            self.eidx = active.edges
        if self.entries is None:
            self.e = self.p = None
            self.edges = mt.edges if self.eidx is None else mt.edges.index_select(0, self.eidx)
            return
        self.e, self.p = self.entries.e, self.entries.p
        self.flat = channels_first(f).reshape(-1)
        self.oidx = self.entries.other_ids(om) if self.visible else None

    def _entry_values(self):
        """Per-entry weights and alphas (and, sparse, points) by autograd."""
        if not self.sparse:
            self._w, self._alpha = edge_crossings(self.f, self.edges, self.pairs, self.beta, self.visible, self.om)
            return
        _, _, alpha, _, w = crossing_weights(*entry_terms(self.flat, self.entries.pair_ids, self.oidx), self.beta)
        va, dv = self.geo[0].index_select(0, self.e), self.geo[1].index_select(0, self.e)
        self._w, self._alpha, self._points = w, alpha, va + alpha[:, None] * dv

    def _lazy(name: str):  # noqa: N805  (a property factory, used in the class body)
        def get(self):
            if getattr(self, name) is None:
                self._entry_values()
            return getattr(self, name)
        return property(get, doc=f"per-entry {name[1:]} (computed on first use, by autograd)")

    w, alpha, points = _lazy("_w"), _lazy("_alpha"), _lazy("_points")
    del _lazy

    @classmethod
    def of(cls, f, ctx, pairs, active, opts, V=None, om=None) -> "Crossings":
        """The crossings a contour loss with options ``opts`` sees: positions, edge geometry and
        the visibility maxima (``V`` and ``om`` when the caller already has them)."""
        mt = ctx.mesh
        if V is None:
            V = positions(mt, opts.normalize)
        if om is None and opts.visible and f.shape[1] > 2:
            om = other_max(f, pairs)
        return cls(f, mt, V, pairs, ctx, active, opts.visible, om)

    @property
    def sparse(self) -> bool:
        return self.e is not None

    def per_pair(self, x):
        """Sum of ``x`` (same shape as ``w``) per pair: (P,)."""
        if not self.sparse:
            return x.sum(dim=0)
        return self.entries.per_pair(x)

    def moments(self):
        """Per pair, in float64: total weight (P,), weighted sum (P, 3), weighted second moment
        (P, 3, 3) of the crossing points (float64 so that ``S2 - S1 S1^T / W`` keeps the spread
        of a nearly planar boundary, 1e-8 of S2)."""
        if not self.sparse:
            return edge_moments(self.w, self.alpha, self.geo, self.eidx)
        va, dv = self.entries.geometry(self.geo)
        m = SparseMoments.apply(self.flat, self.entries.pair_ids, self.oidx, self.p, va, dv,
                                self.entries.lengths, float(self.beta))
        return m[:, 0], m[:, 1:4], sym3(m[:, 4:10])

    def project(self, normals):
        """``normals[p] . point`` for every crossing; ``normals`` (P, 3), one per pair."""
        va, dv, _ = self.geo
        if not self.sparse:
            if self.eidx is not None:
                va, dv = va[self.eidx], dv[self.eidx]
            return va @ normals.T + self.alpha * (dv @ normals.T)
        return (self.points * normals.index_select(0, self.p)).sum(-1)

    def pair_values(self, x):
        """Broadcast a per-pair (P,) tensor to the crossings' shape."""
        return x[None, :] if not self.sparse else x.index_select(0, self.p)

    # -- plane fit: values without gradient, residuals with a written-out backward -------------

    def _values(self):
        """The differentiable tensors the entries are read from (dense: the field, through the
        (N, P) tables of pair differences and margins; sparse: the flat channel-major field), and per entry, without
        gradient, ``(da, db, ga, gb)`` (dense: ``(da, db, gb - ga)``, ``dense_values``) and
        ``crossing_weights``' ``(w1, s, alpha, gate, w)``."""
        if self._vals is None:
            if self.sparse:
                inputs = (self.flat,)
                with torch.no_grad():
                    terms = entry_terms(self.flat, self.entries.pair_ids, self.oidx)
            else:
                a, b = self.ends()
                beta = float(self.beta)
                if self.active is not None and self.active.scratch.claim(self):
                    self.scratch = self.active.scratch
                with torch.no_grad():  # DenseResiduals writes the tables' backward out too
                    Dm, Sm, pad = grid_operators(self.f.shape[1], self.pairs, self.f.dtype)
                    f = self.f.detach()
                    d = torch.addmm(pad, f, Dm)  # (N, W)
                    # the margins times beta (dense_values)
                    g = torch.addmm(f.gather(1, self.om), f, Sm, beta=-beta, alpha=beta) if self.visible else None
                    inputs = (self.f,)
                    buf = self.buffer
                    da, db = (torch.index_select(d, 0, k, out=buf(n)) for k, n in ((a, "da"), (b, "db")))
                    ga, gb = ((torch.index_select(g, 0, k, out=buf(n)) for k, n in ((a, "ga"), (b, "gb")))
                              if g is not None else (None, None))
                    self._vals = (inputs, *dense_values(da, db, ga, gb, beta, buf))
                return self._vals
            with torch.no_grad():
                self._vals = (inputs, terms, crossing_values(*terms, float(self.beta)))
        return self._vals

    def ends(self):
        """The dense grid's edges' end vertices as contiguous columns (all edges: the mesh's; else
        kept until the active set's next refresh)."""
        if self.eidx is None:
            return self.mt.edge_ends
        cache = self.active.edge_cache
        if "ends" not in cache:
            cache["ends"] = (self.edges[:, 0].contiguous(), self.edges[:, 1].contiguous())
        return cache["ends"]

    def buffer(self, name: str):
        """An (E, W) table of the dense grid to write into: the scratch buffer ``name`` while this
        grid holds the scratch, else a fresh one."""
        shape = (len(self.edges), self.W)
        if self.scratch is not None:
            return self.scratch.get(name, shape, self.f)
        return self.f.new_empty(shape)

    def plane_moments(self):
        """``moments()`` without gradient (float64), from the values ``plane_residuals`` uses."""
        _, _, (_, _, alpha, _, w) = self._values()
        with torch.no_grad():
            if not self.sparse:
                Y0, Y1, Y2 = self._edge_rows()
                wa = torch.mul(w, alpha, out=self.buffer("r"))  # the residuals' r is not yet written
                m = Y0 @ w  # (10, P): rows W, S1 (3), S2's 6 entries
                m[1:] += Y1 @ wa
                m[4:] += Y2 @ wa.mul_(alpha)
                m = m.T[:self.P].double()
                return m[:, 0], m[:, 1:4], sym3(m[:, 4:10])
            va, dv = self.entries.geometry(self.geo)
            m = moment_sums(w.double(), va + alpha.double()[None, :] * dv, self.entries.lengths)
            return m[:, 0], m[:, 1:4], sym3(m[:, 4:10])

    def _edge_rows(self):
        """The dense grid's edge geometry as float32 rows (``edge_moment_rows``), of the active
        edges (kept until the active set's next refresh)."""
        rows = edge_moment_rows(self.mt, self.geo)
        if self.eidx is None:
            return rows
        key = ("moment_rows", id(self.geo[0]))
        cache = self.active.edge_cache
        if key not in cache:
            cache[key] = tuple(r.index_select(1, self.eidx) for r in rows)
        return cache[key]

    def _edge_scatter(self):
        """Sparse (N, E) matrices adding rows of the grid into the vertices at the edges' ends
        (``scatter_matrix``; an ``index_add`` into rows of 15 is 10x slower on CPU), kept with the
        mesh (all edges) or until the active set's next refresh."""
        cache, key = (self.mt.cache, "contour_edge_scatter") if self.eidx is None else (self.active.edge_cache, "scatter")
        if key not in cache:
            n = self.f.shape[0]
            cache[key] = tuple(scatter_matrix(k, n, self.f.dtype) for k in self.ends())
        return cache[key]

    def plane_residuals(self, normals, centres):
        """Per pair: total weight ``W`` (P,) and ``sum w (n_p . (q - c_p))^2`` (P,) of the crossing
        points q about planes through ``centres`` (P, 3) with unit ``normals`` (P, 3), both held
        fixed (no gradient through them). With the weighted mean as centre and any normal this
        is ``n^T (S2 - S1 S1^T / W) n`` and has its gradient (the centre's derivative vanishes at
        the mean); one pass over the entries forward, one backward (``PlaneResiduals``)."""
        inputs, _, _ = self._values()
        n = normals.detach().to(self.f.dtype)
        off = (n * centres.detach().to(self.f.dtype)).sum(1)  # n_p . c_p
        if not self.sparse:  # n_p . v - n_p . c_p per vertex (N, W; 0 on the padding), read at the edges' ends
            if self.W > self.P:
                n, off = (torch.cat([x, x.new_zeros(self.W - self.P, *x.shape[1:])]) for x in (n, off))
            out = DenseResiduals.apply(self, torch.addmm(off[None, :], self.V.to(n.dtype), n.T, alpha=1.0, beta=-1.0), *inputs)
            return out[:self.P, 0], out[:self.P, 1]
        va, dv = self.geo[0].to(n.dtype), self.geo[1].to(n.dtype)
        flat_ids = self.e * self.P + self.p
        u = (va @ n.T).reshape(-1).index_select(0, flat_ids) - off.index_select(0, self.p)
        t = (dv @ n.T).reshape(-1).index_select(0, flat_ids)
        out = PlaneResiduals.apply(self, u, t, *inputs)
        return out[:, 0], out[:, 1]

    def _reduce(self, x):
        return self.per_pair(x)

    def _scatter(self, lda, ldb, lga, lgb):
        """Gradient of the sparse entries' flat field from those of their da, db, ga, gb."""
        return [scatter_entries(torch.zeros_like(self.flat), self.entries.pair_ids, self.oidx, lda, ldb, lga, lgb)]


def scatter_entries(grad, pair_ids, other_ids, lda, ldb, lga, lgb):
    """Add the gradients of sparse entries' ``da, db, ga, gb`` into ``grad``, the flat field's
    (``entry_terms``' flat ids; ``lga`` None without the gate)."""
    if lga is None:
        for ids, part in zip(pair_ids, (lda, -lda, ldb, -ldb)):
            grad.index_add_(0, ids, part)
        return grad
    for ids, part in zip(pair_ids, (lda + 0.5 * lga, -lda + 0.5 * lga, ldb + 0.5 * lgb, -ldb + 0.5 * lgb)):
        grad.index_add_(0, ids, part)
    grad.index_add_(0, other_ids[0], -lga)
    grad.index_add_(0, other_ids[1], -lgb)
    return grad


def crossing_backward(lw, la, terms, vals, beta: float):
    """Gradients of ``da, db, ga, gb`` (None without the gate) from those of the weight ``lw`` and
    of ``alpha`` ``la`` (``terms``, ``vals`` as ``Crossings._values``; ``lw`` and ``la`` are
    overwritten)."""
    da, db, ga, gb = terms
    w1, s, alpha, gt, _ = vals
    lga = lgb = None
    if gt is not None:
        lh = lw * w1  # then times d gate / d(ga + alpha (gb - ga)) = beta gt (1 - gt)
        lh.mul_(gt).addcmul_(lh, gt, value=-1.0).mul_(beta)
        la.addcmul_(lh, gb).addcmul_(lh, ga, value=-1.0)
        lgb = lh * alpha
        lga = lh.sub_(lgb)  # lh (1 - alpha)
        lw.mul_(gt)
    lx = lw.mul_(w1).addcmul_(lw, w1, value=-1.0).mul_(-beta)  # times d w1 / d(da db) = -beta w1 (1 - w1)
    # alpha = |da| / s, s = |da| + |db| + eps: d alpha / d|da| = (1 - alpha) / s, d alpha / d|db| = -alpha / s
    ks = la.div_(s)
    ka = ks * alpha
    lda = torch.mul(lx, db).addcmul_(ks.sub_(ka), torch.sign(da))
    ldb = lx.mul_(da).addcmul_(ka, torch.sign(db), value=-1.0)
    return lda, ldb, lga, lgb


class PlaneResiduals(torch.autograd.Function):
    """``Crossings.plane_residuals`` on sparse entries (the dense grid: ``DenseResiduals``): per
    pair ``[sum w, sum w r^2]`` (P, 2) with ``r = u + alpha t`` (``u = n . (v_a - c)``,
    ``t = n . (v_b - v_a)`` per entry, fixed), from the crossings' values computed without
    gradient; the backward is written out (about 30 passes over the entries, against twice as
    many when autograd records the forward), then the entries' gradients are added into the
    flat field they were read from."""

    @staticmethod
    def forward(ctx, cr, u, t, *inputs):
        _, _, (_, _, alpha, _, w) = cr._vals
        r = u.addcmul_(alpha, t)  # u is the caller's temporary
        out = torch.stack([cr._reduce(w), cr._reduce((w * r).mul_(r))], dim=1)
        ctx.cr = cr
        ctx.save_for_backward(r, t)
        return out

    @staticmethod
    def backward(ctx, gout):
        cr = ctx.cr
        r, t = ctx.saved_tensors
        _, terms, vals = cr._vals
        w = vals[4]
        gw, gn = cr.pair_values(gout[:, 0]), cr.pair_values(gout[:, 1])
        lw = (r * r).mul_(gn).add_(gw)
        la = (w * r).mul_(t).mul_(2 * gn)
        grads = cr._scatter(*crossing_backward(lw, la, terms, vals, float(cr.beta)))
        return (None, None, None, *grads)


def moment_sums(wd, q, lengths):
    """(P, 10) per-pair sums ``[w, w q, w qq (6)]`` of entries sorted by pair (float64 ``wd`` (K,),
    points ``q`` (3, K)), one (K,) row at a time: a stacked (10, K) float64 temporary is large
    enough (88 MB at 500k faces) for malloc to map fresh pages for it at every step."""
    wq = wd * q
    rows = (lambda: wd, lambda: wq[0], lambda: wq[1], lambda: wq[2], lambda: wq[0] * q[0],
            lambda: wq[1] * q[1], lambda: wq[2] * q[2], lambda: wq[0] * q[1], lambda: wq[0] * q[2],
            lambda: wq[1] * q[2])
    return torch.stack([torch.segment_reduce(r(), "sum", lengths=lengths) for r in rows], dim=1)


class SparseMoments(torch.autograd.Function):
    """Per-pair moments ``sum [w, w q, w q q^T]`` (P, 10) of the active crossings, forward and
    backward written out: autograd over the dozen (K,) intermediates of ``Crossings._entry_values``
    cost twice the forward; this backward is a few gathers of per-pair coefficients, (K,)
    vector arithmetic and ``index_add`` into the field. Entries are sorted by pair
    (``lengths``; ``pid`` the pair of each entry).

    Inputs: the flat channel-major field, flat ids ``pair_ids`` (4, K) of f_i, f_j at both ends
    and ``other_ids`` (2, K) of the other maximum at both ends (None: no visibility gate), edge
    starts ``va`` and directions ``dv`` (3, K) float64, one row per coordinate (products of
    whole rows vectorize; (K, 3) reductions over 3 values do not); ``w = sigmoid(-beta da db)``
    times, when visible, ``sigmoid(beta (ga + alpha (gb - ga)))``; ``q = va + alpha dv``.

    The sums are float64 (the plane's spread is ~1e-8 of the second moment). The backward
    works in the field's precision on points centred at their pair's mean, ``q - mu``: with
    the per-pair gradient rewritten about ``mu`` (in float64) nothing cancels per entry.
    """

    @staticmethod
    def forward(ctx, flat, pair_ids, other_ids, pid, va, dv, lengths, beta: float):
        visible = other_ids is not None
        da, db, ga, gb = entry_terms(flat, pair_ids, other_ids)
        w1, s, alpha, gt, w = crossing_weights(da, db, ga, gb, beta)
        q = va + alpha.double()[None, :] * dv  # (3, K)
        wd = w.double()
        m = moment_sums(wd, q, lengths)  # (P, 10)
        mu = m[:, 1:4] / (m[:, 0:1] + EPS)
        qc = (q - mu.T.index_select(1, pid)).to(da.dtype)  # (3, K) centred points
        ctx.save_for_backward(pair_ids, pid, dv.to(da.dtype), mu, da, db, w1, s, alpha, qc, w,
                              *((other_ids, ga, gb, gt) if visible else ()))
        ctx.beta, ctx.visible, ctx.numel = beta, visible, flat.numel()
        return m

    @staticmethod
    def backward(ctx, gm):
        pair_ids, pid, dv, mu, da, db, w1, s, alpha, qc, w, *vis = ctx.saved_tensors
        beta, dt = ctx.beta, da.dtype
        # per pair, the gradient g . [1, q, qq] rewritten about q = mu + qc:
        # a0 + a1 . qc + qc^T H qc, with a0 = g . [1, mu, mu mu], a1 = g1 + 2 H mu
        g = gm.double()
        H = sym3(g[:, 4:10] * torch.tensor([1, 1, 1, 0.5, 0.5, 0.5], dtype=g.dtype, device=g.device))
        a1 = g[:, 1:4] + 2 * (H @ mu[:, :, None])[:, :, 0]
        a0 = g[:, 0] + (g[:, 1:4] * mu).sum(1) + (mu[:, None, :] @ H @ mu[:, :, None])[:, 0, 0]
        coef = torch.cat([a0[:, None], a1, g[:, 4:10]], dim=1).to(dt)  # (P, 10)
        c = [col.index_select(0, pid) for col in coef.T]  # ten (K,) rows
        x, y, z = qc[0], qc[1], qc[2]
        lw = (c[0] + c[1] * x + c[2] * y + c[3] * z + c[4] * x * x + c[5] * y * y + c[6] * z * z
              + c[7] * x * y + c[8] * x * z + c[9] * y * z)
        lqx = c[1] + 2 * c[4] * x + c[7] * y + c[8] * z
        lqy = c[2] + 2 * c[5] * y + c[7] * x + c[9] * z
        lqz = c[3] + 2 * c[6] * z + c[8] * x + c[9] * y
        la = w * (lqx * dv[0] + lqy * dv[1] + lqz * dv[2])  # d/d alpha through q
        other_ids, ga, gb, gt = vis if ctx.visible else (None, None, None, None)
        parts = crossing_backward(lw, la, (da, db, ga, gb), (w1, s, alpha, gt, w), beta)
        grad = scatter_entries(torch.zeros(ctx.numel, dtype=dt, device=da.device), pair_ids, other_ids, *parts)
        return grad, None, None, None, None, None, None, None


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

"""A foldover-free map of the cut mesh onto its target polycube.

The target (:mod:`relupipe.polycube.target`) fixes, for every vertex, the coordinates along the
axes of the charts it touches: an interior vertex of a chart keeps two coordinates free (it moves
in the chart's plane), a boundary vertex one (it slides along its polycube edge), a corner none.
Every face then lies in its chart's plane and is measured there, in 2D coordinates ordered so
that a correctly oriented face (normal along its label's axis) has a positive determinant.

1. **start**: boundary vertices at their arc-length position between their two corners, chart
   interiors by a Tutte-like uniform Laplacian solve with those boundaries fixed (a convex chart
   is then embedded; a non-convex one may fold);
2. **untangle and smooth**: Garanzha et al. 2021 ("Foldover-free maps in 50 lines of code"):
   minimize over all free coordinates at once (boundary slides included) the area-weighted sum of

       f_eps(J) = ((1 - theta) tr(J^T J) + theta (det J^2 + 1)) / chi(det J, eps),
       chi(D, eps) = (D + sqrt(eps^2 + D^2)) / 2,

   ``J`` the 2x2 Jacobian from the input face (scaled to the polycube's total area) to its image,
   with L-BFGS, decreasing ``eps`` by their rule until no face is inverted; at ``eps -> 0`` the
   two terms are twice the angle and twice the area distortion that the metrics report, and the
   energy is a barrier: a step that would invert a face costs more than it could save;
   **order**: the faces' barrier does not keep a sliding boundary vertex between its corners
   (an interior vertex may follow it across the chart's outline, every face staying positive
   while the outline folds back: spot's boundary vertices passed their corners and left 5
   collapsed faces), so every segment ``a -> b`` of a polycube edge is an element too, of
   ``J = sign (x_b - x_a) / length`` (``length``: its arc-length start's) with the 1D energy
   ``(J^2 + 1) / chi(J, eps)`` under the same ``eps``, weighted 5% in all;
3. **apart**: the LP keeps every chart polygon simple, not the charts apart: parts far apart
   on the surface may be pressed through each other (a helical tube's turns onto one height).
   Faces of different charts that cross on the map give orders between the planes that bound
   them (:func:`separating_crossing_orders`: along the axis that separates them most on the
   input, the nearest plane above the lower face below the nearest one under the upper face);
   the target is solved with them and mapped again, a few rounds (``separate_rounds``);
4. the result is checked by :mod:`relupipe.polycube.quality` (flips, collapsed faces,
   self-intersections), never assumed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .target import Target, label_frames


def _reference_gradients(V0, F, scale):
    """(M, 3, 2) per-corner gradient rows g_k with J = sum_k q_k g_k^T, and (M,) reference areas."""
    e1 = V0[F[:, 1]] - V0[F[:, 0]]
    e2 = V0[F[:, 2]] - V0[F[:, 0]]
    n = np.cross(e1, e2)
    area2 = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area2, 1e-300)[:, None]
    l1 = np.linalg.norm(e1, axis=1)
    a1 = e1 / np.maximum(l1, 1e-300)[:, None]
    a2 = np.cross(n, a1)
    r00 = l1 * scale
    r01 = np.einsum("ij,ij->i", e2, a1) * scale
    r11 = np.einsum("ij,ij->i", e2, a2) * scale
    # slivers (the exact cuts leave some: thin and below 0.1% of the mean area) get an
    # equilateral reference of their area, floored at 1e-4 of the mean: they carry almost no
    # weight in the distortion, but must keep a finite inverse and a barrier against inversion.
    # A thin face of ordinary size keeps its own shape, which the metrics measure against (the
    # plate's needle fans made equilateral: angle distortion 3.5 where 1.02 is reachable)
    sq = (l1 ** 2 + np.einsum("ij,ij->i", e2, e2) + np.einsum("ij,ij->i", e2 - e1, e2 - e1)) * scale ** 2
    area = 0.5 * r00 * r11
    quality = 4.0 * np.sqrt(3.0) * area / np.maximum(sq, 1e-300)
    sliver = (quality < 0.05) & (area < 1e-3 * float(area.mean()))
    if sliver.any():
        a = np.maximum(area[sliver], 1e-4 * float(area.mean()))
        side = np.sqrt(4.0 * a / np.sqrt(3.0))
        r00[sliver], r01[sliver], r11[sliver] = side, 0.5 * side, 0.5 * np.sqrt(3.0) * side
    det = r00 * r11
    # Rinv = [[r11, -r01], [0, r00]] / det ; J = D Rinv, D = [q1 - q0, q2 - q0]
    g1 = np.stack([r11 / det, -r01 / det], 1)  # row 0 of Rinv
    g2 = np.stack([np.zeros_like(det), r00 / det], 1)  # row 1
    G = np.stack([-(g1 + g2), g1, g2], 1)
    return G, 0.5 * det


class _Energy:
    """Garanzha's f_eps summed over the faces, as a function of the free coordinates.

    The four Jacobian entries of every face are linear in the coordinates: ``J = A x + J0``
    with one sparse (4 M, n) operator ``A`` (the fixed coordinates folded into ``J0``), so an
    evaluation is two sparse products and a few elementwise passes.
    """

    def __init__(self, P_fixed, free, F, labels, G, weight, theta, segments=None):
        from scipy.sparse import csr_matrix

        self.P = P_fixed.copy()
        self.free = free
        u, w = label_frames(labels)
        M = len(F)
        self.n = int(free.sum())
        slots = np.flatnonzero(free.ravel())
        flat = np.full(P_fixed.size, -1, np.int64)
        flat[slots] = np.arange(self.n)
        iu = F * 3 + u[:, None]  # (M, 3) flat indices into P.ravel()
        iw = F * 3 + w[:, None]
        Pf = self.P.ravel()
        # rows: a = sum_k qu_k G[k, 0], b = sum_k qu_k G[k, 1], c, d the same with qw
        rows, cols, vals, J0 = [], [], [], np.zeros(4 * M)
        for r, (idx, gcol) in enumerate(((iu, 0), (iu, 1), (iw, 0), (iw, 1))):
            col = flat[idx]  # (M, 3)
            g = G[:, :, gcol]
            fixed = col < 0
            J0[r * M:(r + 1) * M] = np.sum(np.where(fixed, Pf[idx] * g, 0.0), 1)
            rr = np.broadcast_to(r * M + np.arange(M)[:, None], col.shape)
            rows.append(rr[~fixed]), cols.append(col[~fixed]), vals.append(g[~fixed])
        self.A = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                            shape=(4 * M, self.n))
        self.AT = self.A.T.tocsr()
        self.J0 = J0
        self.M = M
        self.wt = weight
        self.theta = theta
        self.eps = 1.0
        # boundary segments (module docstring, "order"): J1 = B x + B0, one row per segment
        self.B = None
        if segments is not None and len(segments.a):
            sg = segments
            ia, ib = sg.a * 3 + sg.axis, sg.b * 3 + sg.axis
            k = sg.sign / sg.length  # J1 = k (x_b - x_a)
            ca, cb = flat[ia], flat[ib]
            self.B0 = k * (np.where(cb < 0, Pf[ib], 0.0) - np.where(ca < 0, Pf[ia], 0.0))
            r = np.arange(len(ia))
            rr = np.r_[r[cb >= 0], r[ca >= 0]]
            self.B = csr_matrix((np.r_[k[cb >= 0], -k[ca >= 0]], (rr, np.r_[cb[cb >= 0], ca[ca >= 0]])),
                                shape=(len(ia), self.n))
            self.BT = self.B.T.tocsr()
            self.wb = sg.weight

    def positions(self, x):
        P = self.P.copy()
        P[self.free] = x
        return P

    def jac(self, x):
        J = self.A @ x + self.J0
        M = self.M
        return J[:M], J[M:2 * M], J[2 * M:3 * M], J[3 * M:]

    def det(self, x):
        """Every element's determinant: the faces', then the boundary segments' (their J)."""
        a, b, c, d = self.jac(x)
        D = a * d - b * c
        return D if self.B is None else np.concatenate([D, self.B @ x + self.B0])

    def __call__(self, x, grad=True):
        """f_eps(x), with its gradient when ``grad`` (else ``gradient()`` gives it afterwards)."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            E = self._energy(x)
            return (E, self._gradient()) if grad else E

    def gradient(self):
        """The gradient at the last point evaluated (its terms are kept: a line search pays for
        the gradient only at the step it accepts)."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return self._gradient()

    def _energy(self, x):
        a, b, c, d = self.jac(x)
        D = a * d - b * c
        eps, th = self.eps, self.theta
        r = np.sqrt(eps * eps + D * D)
        chi = 0.5 * (D + r)
        tr = a * a + b * b + c * c + d * d
        N = (1 - th) * tr + th * (D * D + 1.0)
        inv = self.wt / chi
        E = _dot(N, inv)
        self._terms = (a, b, c, d, D, r, chi, N, inv, None)
        if self.B is not None:  # the 1D analogue on the boundary segments: (J^2 + 1) / chi(J, eps)
            J1 = self.B @ x + self.B0
            r1 = np.sqrt(eps * eps + J1 * J1)
            chi1 = 0.5 * (J1 + r1)
            N1 = J1 * J1 + 1.0
            inv1 = self.wb / chi1
            E += _dot(N1, inv1)
            self._terms = (a, b, c, d, D, r, chi, N, inv, (J1, r1, chi1, N1, inv1))
        return E

    def _gradient(self):
        a, b, c, d, D, r, chi, N, inv, seg = self._terms
        th = self.theta
        dchi = 0.5 * (1.0 + D / r)
        k1 = inv * (2.0 * (1 - th))
        k2 = inv * (th * 2.0 * D - N * dchi / chi)
        dJ = np.concatenate([k1 * a + k2 * d, k1 * b - k2 * c, k1 * c - k2 * b, k1 * d + k2 * a])
        g = self.AT @ dJ
        if seg is not None:
            J1, r1, chi1, N1, inv1 = seg
            g = g + self.BT @ (inv1 * (2.0 * J1 - N1 * 0.5 * (1.0 + J1 / r1) / chi1))
        return g


def _dot(a, b) -> float:
    # not np.dot: BLAS threads spinning on a busy machine made a 30k-element dot take 28 ms
    return float(np.einsum("i,i->", a, b))


def lbfgs(fun, x, *, max_iter: int = 200, m: int = 10, gtol: float = 1e-8, ftol: float = 1e-10,
          deadline: float = float("inf")):
    """Plain L-BFGS with a backtracking Armijo line search that rejects non-finite energies
    (``fun(x) -> (E, grad)``; ``fun(x, grad=False) -> E`` then ``fun.gradient()`` at that x: a
    rejected step costs no gradient). Returns (x, E, iterations, evaluations)."""
    E, g = fun(x)
    S, Y, YS = [], [], []  # the pairs and their y . s
    evals = 1
    it = 0
    small = 0
    for it in range(1, max_iter + 1):
        q = g.copy()
        alpha = []
        for s_, y_, ys in zip(reversed(S), reversed(Y), reversed(YS)):
            a_ = _dot(s_, q) / ys
            alpha.append(a_)
            q -= a_ * y_
        if S:
            q *= YS[-1] / _dot(Y[-1], Y[-1])
        for (s_, y_, ys), a_ in zip(zip(S, Y, YS), reversed(alpha)):
            q += s_ * (a_ - _dot(y_, q) / ys)
        p = -q
        slope = _dot(p, g)
        if slope >= 0:  # not a descent direction: restart along the gradient
            S, Y, YS = [], [], []
            p, slope = -g, -_dot(g, g)
        t = 1.0
        while True:
            xn = x + t * p
            En = fun(xn, grad=False)
            evals += 1
            if np.isfinite(En) and En <= E + 1e-4 * t * slope:
                gn = fun.gradient()
                break
            t *= 0.5
            if t < 1e-20:
                return x, E, it, evals
        s_, y_ = xn - x, gn - g
        ys = _dot(y_, s_)
        if ys > 1e-300:
            S.append(s_), Y.append(y_), YS.append(ys)
            if len(S) > m:
                S.pop(0), Y.pop(0), YS.pop(0)
        # a barrier makes single steps tiny now and then: stop after 5 small ones in a row
        small = small + 1 if abs(E - En) <= ftol * max(abs(E), 1e-300) else 0
        done = small >= 5 or np.max(np.abs(gn)) <= gtol
        x, E, g = xn, En, gn
        if done or time.perf_counter() > deadline:
            break
    return x, E, it, evals


def _arc_segments(V0, pv):
    """Input lengths of the segments of boundary polyline ``pv``: coincident vertices along a
    boundary (an exact cut through a corner leaves some) get distinct positions, every segment
    counts at least 1% of the mean."""
    seg = np.linalg.norm(np.diff(V0[pv], axis=0), axis=1)
    return np.maximum(seg, 1e-2 * (seg.mean() if len(seg) else 0.0))


@dataclass
class BoundarySegments:
    """Consecutive vertices ``a -> b`` of the polycube edges, along ``axis`` in direction ``sign``,
    with their reference ``length`` (the arc-length start's) and energy ``weight``."""

    a: np.ndarray
    b: np.ndarray
    axis: np.ndarray
    sign: np.ndarray
    length: np.ndarray
    weight: np.ndarray


def boundary_segments(mesh, graph, mask, P, *, weight: float = 0.05) -> BoundarySegments:
    """The segments of every open boundary whose two ends are fixed along its axis (corners)."""
    V0 = np.asarray(mesh.vertices, float)
    b = graph.boundaries
    parts = []
    for i in range(len(b)):
        e = int(b.axis[i])
        if e < 0 or b.closed[i]:
            continue
        pv = b.polyline_vertices(i)
        if not (mask[pv[0], e] and mask[pv[-1], e]) or P[pv[-1], e] == P[pv[0], e]:
            continue
        seg = _arc_segments(V0, pv)
        span = P[pv[-1], e] - P[pv[0], e]
        parts.append((pv[:-1], pv[1:], np.full(len(seg), e), np.full(len(seg), np.sign(span)),
                      seg * abs(span) / seg.sum()))
    if not parts:
        z = np.zeros(0)
        return BoundarySegments(z.astype(np.int64), z.astype(np.int64), z.astype(np.int64), z, z, z)
    a, bb, ax, sg, ln = (np.concatenate(c) for c in zip(*parts))
    return BoundarySegments(a.astype(np.int64), bb.astype(np.int64), ax.astype(np.int64), sg, ln,
                            weight * ln / ln.sum())


def start_positions(mesh, target: Target, graph) -> np.ndarray:
    """(N, 3) start: fixed coordinates from the target, boundary vertices at their arc-length
    position between their corners, chart interiors by a uniform Laplacian (Tutte-like)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import spsolve

    V0 = np.asarray(mesh.vertices, float)
    mask, val = target.fixed()
    P = np.where(mask, val, V0)
    known = mask.copy()
    b = graph.boundaries
    for i in range(len(b)):
        e = int(b.axis[i])
        if e < 0 or b.closed[i]:
            continue
        pv = b.polyline_vertices(i)
        if not (mask[pv[0], e] and mask[pv[-1], e]):
            continue
        seg = _arc_segments(V0, pv)
        t = np.r_[0.0, np.cumsum(seg)]
        t = t / t[-1] if t[-1] > 0 else np.linspace(0, 1, len(pv))
        inner = pv[1:-1]
        free_e = ~mask[inner, e]
        P[inner[free_e], e] = (1 - t[1:-1][free_e]) * P[pv[0], e] + t[1:-1][free_e] * P[pv[-1], e]
        known[inner[free_e], e] = True
    n = len(V0)
    E = mesh.edges
    A = coo_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(1)).ravel()
    from scipy.sparse import diags

    L = (diags(deg) - A).tocsr()
    for d in range(3):
        unk = np.flatnonzero(~known[:, d])
        if not len(unk):
            continue
        kn = np.flatnonzero(known[:, d])
        rhs = -L[unk][:, kn] @ P[kn, d]
        Luu = L[unk][:, unk].tocsc()
        # a component with no known coordinate (should not happen) keeps its input position
        Luu = Luu + diags(np.full(len(unk), 1e-12 * max(deg.mean(), 1.0)))
        P[unk, d] = spsolve(Luu, rhs + 1e-12 * max(deg.mean(), 1.0) * V0[unk, d])
    return P, mask


def embed(mesh, labels, target: Target, graph, *, theta: float = 0.5, start=None,
          max_outer: int = 20, max_iter: int = 100, time_limit: float = 600.0,
          boundary_order: float = 0.05) -> tuple[np.ndarray, dict]:
    """(N, 3) polycube positions of ``mesh`` on ``target`` and an info dict (module docstring).

    ``start``: optional (N, 3) start positions for the free coordinates (default the Tutte-like
    start); ``theta`` weighs the area term against the angle term; ``time_limit`` (seconds)
    bounds the optimization (it stops between L-BFGS runs); ``boundary_order`` is the total
    weight of the boundary segments' order term (module docstring; 0: none).
    """
    t0 = time.perf_counter()
    V0 = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    labels = np.asarray(labels, np.int64)
    P_tutte, mask = start_positions(mesh, target, graph)
    P0 = P_tutte
    if start is not None:
        # chart interiors from ``start``; boundary vertices keep their arc-length position, in
        # order between their corners (vertices cannot pass each other along a line untangled)
        interior = (~mask).sum(1) == 2
        P0 = P_tutte.copy()
        P0[interior] = np.where(mask[interior], P0[interior], np.asarray(start, float)[interior])
    # polycube total area: every face's area in its plane, from the (straight) chart polygons;
    # the start has it exactly when no face is folded, so measure it there
    u, w = label_frames(labels)
    A_in = float(mesh.face_areas.sum())
    q = P0[F]
    r = np.arange(len(F))[:, None]
    qu, qw = q[r, np.arange(3)[None], u[:, None]], q[r, np.arange(3)[None], w[:, None]]
    signed = 0.5 * ((qu[:, 1] - qu[:, 0]) * (qw[:, 2] - qw[:, 0]) - (qu[:, 2] - qu[:, 0]) * (qw[:, 1] - qw[:, 0]))
    A_poly = float(signed.sum())  # exact polycube area: signed areas sum to the chart polygons'
    if A_poly <= 0:  # the target's charts are inverted (labels against the input's orientation)
        A_poly = float(np.abs(signed).sum()) or A_in
    scale = np.sqrt(max(A_poly, 1e-300) / A_in)
    G, ref_area = _reference_gradients(V0, F, scale)
    weight = ref_area / ref_area.sum()
    deadline = t0 + time_limit
    # phase 1: boundary vertices held at their arc-length positions (a fixed, simple outline
    # per chart: the classic untangling problem); phase 2: they slide along their edges too,
    # from the untangled map, where the barrier keeps every face positive
    onb = (~mask).sum(1) == 1
    segments = boundary_segments(mesh, graph, mask, P_tutte, weight=boundary_order) if boundary_order > 0 else None
    # budgets are counts of outer rounds and L-BFGS iterations (the result does not depend on
    # the machine's load); ``time_limit`` only stops a run that takes far too long

    def inverted(P):  # per element: the faces, then the boundary segments
        return _Energy(P, ~mask, F, labels, G, weight, theta, segments).det(P[~mask]) <= 0

    def n_inverted(P):
        return int(inverted(P).sum())

    # the start with fewer inverted faces first (a deformation folded at many places is a worse
    # start than the Tutte-like one); phase 1 on the next start only when it leaves faces
    # inverted, and phase 2 from the phase-1 result with fewer inverted faces first, from the
    # other when it leaves faces inverted (phase 1 is the cheaper one: a start it does not
    # untangle is not slid and smoothed before the other start is tried)
    starts = [("tutte", P_tutte)]
    if start is not None:
        starts.insert(0 if n_inverted(P0) < n_inverted(P_tutte) else 1, ("given", P0))
    firsts, evaluations = [], 0
    for name, S0 in starts:
        P1, info1 = _untangle_charts(S0, mask | onb[:, None], F, labels, G, weight, theta, max_outer, max_iter,
                                     deadline, graph.face_chart)
        evaluations += info1["evaluations"]
        firsts.append((info1["inverted"], len(firsts), name, P1))
        if not info1["inverted"] or time.perf_counter() > deadline:
            break
    P = info = None
    for inv1, _, name, P1 in sorted(firsts):
        P2, info2 = _untangle(P1, mask, F, labels, G, weight, theta, max_outer, max_iter, deadline,
                              segments=segments)
        evaluations += info2["evaluations"]
        if info is None or info2["inverted"] < info["inverted"]:
            P, info = P2, dict(info2, start=name, phase1_inverted=inv1)
        if not info["inverted"] or time.perf_counter() > deadline:
            break
    info["evaluations"] = evaluations
    # phase 3: faces still inverted are untangled locally, on a few rings around them only (the
    # same energy on a small problem: many more iterations for the same time)
    rings = 3
    local_rounds = stalled = 0
    bad = inverted(P) if info["inverted"] else None
    while info["inverted"] and time.perf_counter() < deadline and local_rounds < 12:
        local_rounds += 1
        region = np.zeros(len(P), bool)
        region[F[bad[:len(F)]].ravel()] = True
        if segments is not None:
            region[segments.a[bad[len(F):]]] = region[segments.b[bad[len(F):]]] = True
        for _ in range(rings):
            region[F[region[F].any(1)].ravel()] = True
        faces = np.flatnonzero(region[F].any(1))
        fixed = mask | ~region[:, None]
        Pn, li = _untangle(P, fixed, F[faces], labels[faces], G[faces], weight[faces], theta, 12,
                           2 * max_iter, deadline, segments=segments)
        info["evaluations"] += li["evaluations"]
        before = info["inverted"]
        bad_n = inverted(Pn)
        if bad_n.sum() <= before:  # a round that leaves more faces inverted is undone
            P, bad = Pn, bad_n
            info["inverted"] = int(bad.sum())
        stalled = stalled + 1 if info["inverted"] >= before else 0
        if stalled >= 2 or (len(faces) == len(F) and stalled):
            break  # two rounds (or the whole mesh) without fewer inverted faces: more rings do not help
        rings *= 2
    info["local_rounds"] = local_rounds
    info["seconds"] = time.perf_counter() - t0
    info["time_limit_reached"] = bool(time.perf_counter() > deadline)
    return P, info


def _untangle_charts(P0, fixed, F, labels, G, weight, theta, max_outer, max_iter, deadline, face_chart):
    """Phase 1 chart by chart: with every boundary vertex fixed, the charts are independent
    problems, and each is untangled with its own ``eps`` (Garanzha's rule sets one from the
    worst face: a chart folded far over its reflex corners gave the whole mesh eps 28, where
    the faces of charts already embedded lose their barrier and fold in turn; octopus,
    straightened: 275 inverted after phase 1, 40 at the end). Charts with no inverted face at
    the start are left as they are; a chart's rounds do not stop for want of progress (at a
    large eps the count of inverted faces says little: the octopus's +Y chart, its Tutte start
    folded far over reflex corners, went 53 -> 77 inverted in 5 rounds and 0 in 12). Returns
    (positions, info) as ``_untangle``."""
    P = P0.copy()
    free = ~fixed
    en = _Energy(P, free, F, labels, G, weight, theta)
    bad = en.det(P[free]) <= 0
    info = {"outer": 0, "evaluations": 0, "inverted": 0, "det_min": float("inf")}
    for c in np.unique(face_chart[bad]):
        faces = np.flatnonzero(face_chart == c)
        inside = np.zeros(len(P), bool)
        inside[F[faces].ravel()] = True
        Pc, ic = _untangle(P, fixed | ~inside[:, None], F[faces], labels[faces], G[faces], weight[faces], theta,
                           max_outer, max_iter, deadline, untangle_only=True, patience=max_outer)
        P = Pc
        info["outer"] = max(info["outer"], ic["outer"])
        info["evaluations"] += ic["evaluations"]
        info["inverted"] += ic["inverted"]
        info["det_min"] = min(info["det_min"], ic["det_min"])
        if time.perf_counter() > deadline:
            break
    return P, info


#: eps falls at least by this factor per outer round while faces stay inverted: Garanzha's rule
#: alone lowers it by ~5% a round when a few faces are far inverted (det_min << 0), and the rest
#: of the map waits for a small eps (knight: 20 rounds took eps from 1.5 to 0.12, 19 faces left)
EPS_FALL = 0.5


def _untangle(P0, fixed, F, labels, G, weight, theta, max_outer, max_iter, deadline, *,
              rtol: float = 1e-3, untangle_only: bool = False, patience: int = 4, segments=None):
    """Garanzha's loop: L-BFGS on f_eps, then eps by their rule, until untangled and converged
    (an outer round gains less than ``rtol`` of the energy), or only untangled."""
    free = ~fixed
    en = _Energy(P0, free, F, labels, G, weight, theta, segments)
    x = P0[free].copy()
    detmin = float(en.det(x).min()) if len(F) else 1.0
    # a start with nearly collapsed faces (det < 1e-3) is treated as tangled, with eps at least
    # 0.1 (a barrier at det ~ 1e-11 makes the first steps hopelessly small; a start with every
    # face at det 0, eps 1e-6, did not move), except one whose smallest determinant is still above
    # 1e-8, which starts at eps 1e-3: at 0.1 a phase-2 start whose charts phase 1 left alone
    # folded a face (octopus, straightened: 1 inverted at the end, 0 with this); eps then
    # decreases by the rule below
    if detmin < 1e-3:
        en.eps = 1e-3 if detmin > 1e-8 else max(0.2 * -detmin, 0.1)
    else:
        en.eps = 1e-10
    E_prev = en(x, grad=False)
    outer = 0
    evals = 0
    history = []
    best, since = np.inf, 0
    for outer in range(1, max_outer + 1):
        x, E, _, ne = lbfgs(en, x, max_iter=max_iter, deadline=deadline)
        evals += ne
        dets = en.det(x)
        detmin = float(dets.min())
        history.append((float(en.eps), float(E), detmin, int((dets <= 0).sum())))
        sigma = max(1.0 - E / E_prev, 1e-1) if E_prev > 0 else 1e-1
        chi = 0.5 * (detmin + np.sqrt(en.eps ** 2 + detmin ** 2))
        mu = (1.0 - sigma) * chi
        converged = detmin > 0 and (untangle_only or abs(E_prev - E) / max(E, 1e-300) < rtol)
        if detmin < mu:
            en.eps = min(float(2.0 * np.sqrt(mu * (mu - detmin))), EPS_FALL * en.eps)
        else:
            en.eps = 1e-10
        E_prev = en(x, grad=False)
        n_inv = history[-1][3]
        best, since = (n_inv, 0) if n_inv < best else (best, since + 1)
        if converged or (n_inv and since >= patience) or time.perf_counter() > deadline:
            break  # (or no fewer inverted faces in ``patience`` rounds: more of them do not help)
    P = en.positions(x)
    return P, {"outer": outer, "evaluations": evals, "inverted": int((en.det(x) <= 0).sum()),
               "det_min": detmin, "history": history[-5:]}


# ----------------------------------------------------------------------------------------------
# refinement: no face may have all its corners on chart boundaries
# ----------------------------------------------------------------------------------------------
def split_boundary_chords(mesh, face_chart, extra=None):
    """Split every edge inside a chart that joins two boundary vertices at its midpoint.

    Such an edge (a "chord") forces a face with three boundary corners, which the polycube pins
    onto its chart polygon's outline: degenerate when the three lie on one polycube edge, inverted
    at a reflex corner. Splitting gives each such face an interior vertex. The new vertices lie
    on the input surface (edge midpoints), new faces inherit their face's attributes, old faces
    keep their index (the second halves are appended). ``extra``: optional (N, k) per-vertex
    arrays (a start map) interpolated the same way. Returns (mesh, extra, number of splits).
    """
    from relupipe.mesh import Mesh

    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64).copy()
    fc = np.asarray(face_chart, np.int64).copy()
    fattr = {k: np.asarray(v).copy() for k, v in mesh.face_attributes.items()}
    X = None if extra is None else np.asarray(extra, float).copy()
    total = 0
    for _ in range(8):
        m = Mesh(V, F)
        ed, ef = m.edges, m.edge_faces
        nch = np.zeros(len(V), np.int64)
        pairs = np.unique(np.stack([F.ravel(), np.repeat(fc, 3)], 1), axis=0)
        np.add.at(nch, pairs[:, 0], 1)
        onb = nch >= 2
        inner = ef[:, 1] >= 0
        cand = inner & (fc[ef[:, 0]] == fc[np.maximum(ef[:, 1], 0)]) & onb[ed[:, 0]] & onb[ed[:, 1]]
        if not cand.any():
            break
        # one split per face per round: an edge goes when it is the lowest candidate of both faces
        fe = m.face_edges  # (M, 3) edge ids
        big = len(ed)
        ce = np.where(cand[fe], fe, big)
        low = ce.min(1)
        c_ids = np.flatnonzero(cand)
        sel = c_ids[(low[ef[c_ids, 0]] == c_ids) & (low[ef[c_ids, 1]] == c_ids)]
        nv = len(V)
        mid = np.arange(nv, nv + len(sel))
        a, b = ed[sel, 0], ed[sel, 1]
        V = np.concatenate([V, 0.5 * (V[a] + V[b])])
        if X is not None:
            X = np.concatenate([X, 0.5 * (X[a] + X[b])])
        new_faces, new_src = [], []
        for side in range(2):
            f = ef[sel, side]
            slot = np.argmax(fe[f] == sel[:, None], axis=1)  # edge k joins corners k, k+1
            p, q, r = F[f, slot], F[f, (slot + 1) % 3], F[f, (slot + 2) % 3]
            F[f] = np.stack([p, mid, r], 1)
            new_faces.append(np.stack([mid, q, r], 1))
            new_src.append(f)
        src = np.concatenate(new_src)
        F = np.concatenate([F] + new_faces)
        fc = np.concatenate([fc, fc[src]])
        for k in fattr:
            fattr[k] = np.concatenate([fattr[k], fattr[k][src]])
        total += len(sel)
    out = Mesh(V, F, face_attributes=fattr, name=mesh.name)
    if total == 0:
        out = mesh
    return out, fc, X, total


def build_polycube(mesh, labels, face_chart, *, start=None, theta: float = 0.5,
                   time_limit: float = 600.0, refine: bool = True, separate_rounds: int = 3):
    """The whole construction: refine chords, solve the target LP, map foldover-free.

    Returns ``(mesh, labels, charts, V, info)``: the (possibly refined) source mesh with its
    labels and charts, the polycube positions (None when no target exists; a map onto one whose
    chart polygons overlap, ``target.info['overlapping']``, when that is all there is) and an info dict
    (``feasible``, ``reason``, ``splits``, LP and optimizer figures).
    """
    from relupipe.polycube.charts import chart_graph

    from .target import solve_target

    labels = np.asarray(labels, np.int64)
    splits = 0
    if refine:
        src = mesh
        if not np.array_equal(np.asarray(mesh.face_attributes.get("label", [])), labels):
            src = mesh.copy()
            src.face_attributes["label"] = labels
        out, face_chart, start, splits = split_boundary_chords(src, face_chart, start)
        if splits:
            mesh, labels = out, np.asarray(out.face_attributes["label"], np.int64)
    graph = chart_graph(mesh, labels)
    target = solve_target(mesh, labels, graph.face_chart, graph, targets=start)
    info = {"splits": int(splits), "feasible": bool(target.feasible), "reason": target.reason,
            "lp_constraints": target.n_constraints, "edge_length_min": target.edge_length_min}
    if not target.feasible and not target.info.get("overlapping"):
        return mesh, labels, graph.face_chart, None, info
    # (a target whose chart polygons overlap is mapped onto all the same: it may fold less than
    # the deformation; ``feasible`` stays False)
    V, oinfo = embed(mesh, labels, target, graph, theta=theta, start=start, time_limit=time_limit)
    info.update({k: oinfo[k] for k in ("outer", "evaluations", "inverted", "det_min", "time_limit_reached", "start")})
    if separate_rounds > 0 and target.feasible:
        V, info = _separate_crossings(mesh, labels, graph, target, start, V, info, theta, time_limit,
                                      separate_rounds)
    return mesh, labels, graph.face_chart, V, info


def local_bounds(mesh, graph, target: Target, faces, d: int, below: bool):
    """For each face of ``faces``, the group of axis ``d`` that bounds its chart nearest to it on
    the side ``below`` (lower coordinates along ``d``) or above, on the polycube: its own plane's
    group for a chart of axis ``d``; else the group of the nearest vertex of the chart (on the
    input) that lies on a plane of axis ``d`` (a boundary or corner) on that side of the face.
    -1 where the chart has no such vertex."""
    V0 = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    fc = graph.face_chart
    var = target.var[d]
    out = np.full(len(faces), -1, np.int64)
    own = graph.chart_label[fc[faces]] // 2 == d
    out[own] = var[F[faces[own], 0]]
    cen = V0[F[faces]].mean(1)
    rest = np.flatnonzero(~own)
    charts = fc[faces[rest]]
    for c in np.unique(charts):
        vs = np.unique(F[fc == c])
        vs = vs[var[vs] >= 0]
        if not len(vs):
            continue
        sel = rest[charts == c]
        # (faces, vertices) distances by chunks of about a million pairs; off the side: inf
        for part in np.array_split(sel, -(-len(sel) * len(vs) // 1_000_000)):
            x, cx = V0[vs, d][None, :], cen[part, d][:, None]
            dist = np.linalg.norm(V0[vs][None, :, :] - cen[part][:, None, :], axis=2)
            dist[~(x < cx if below else x > cx)] = np.inf
            j = np.argmin(dist, axis=1)
            ok = np.isfinite(dist[np.arange(len(part)), j])
            out[part[ok]] = var[vs[j[ok]]]
    return out


def separating_crossing_orders(mesh, graph, target: Target, pairs, *, margin: float) -> list[tuple]:
    """Orders that keep apart two faces of different charts that cross on the polycube
    (``pairs``): along the axis ``d`` that separates their centroids most on the input, the face
    below must stay below: the nearest plane of axis ``d`` bounding its chart above it
    (:func:`local_bounds`) lies below the nearest one bounding the other face's chart below it,
    by ``margin``. (The target LP keeps each chart polygon simple, not the charts apart: a
    helical tube's turns pressed onto one height pass through each other.) Returns (higher group,
    lower group, margin, chart) tuples, groups numbered over all axes as ``solve_target``'s."""
    V0 = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    pairs = np.asarray(pairs, np.int64)
    fc = graph.face_chart
    pairs = pairs[fc[pairs[:, 0]] != fc[pairs[:, 1]]]
    if not len(pairs):
        return []
    off = np.concatenate([[0], np.cumsum([len(h) for h in target.heights])])
    diff = V0[F[pairs[:, 1]]].mean(1) - V0[F[pairs[:, 0]]].mean(1)
    d = np.argmax(np.abs(diff), axis=1)
    up = diff[np.arange(len(pairs)), d] > 0  # face 1 above face 0 along d
    lo_f = np.where(up, pairs[:, 0], pairs[:, 1])
    hi_f = np.where(up, pairs[:, 1], pairs[:, 0])
    out = {}
    for ax in range(3):
        m = d == ax
        if not m.any():
            continue
        a = local_bounds(mesh, graph, target, lo_f[m], ax, below=False)  # the lower face's upper bound
        b = local_bounds(mesh, graph, target, hi_f[m], ax, below=True)  # the upper face's lower bound
        ok = (a >= 0) & (b >= 0) & (a != b)
        for ga, gb, f in zip(a[ok], b[ok], lo_f[m][ok]):
            key = (int(off[ax] + gb), int(off[ax] + ga))
            n, _ = out.get(key, (0, None))
            out[key] = (n + 1, key + (margin, int(fc[f])))
    # the orders of the most crossing pairs first
    return [o for _, o in sorted(out.values(), key=lambda x: (-x[0], x[1][:2]))]


def _separate_crossings(mesh, labels, graph, target, start, V, info, theta, time_limit, rounds):
    """Rounds of: the face pairs of the map that cross, orders that keep them apart
    (:func:`separating_crossing_orders`) added to the target LP, the map again; it stops at a map without
    any, when the orders admit no target, or when they bring nothing new (a map with fewer
    inverted faces, then fewer crossing pairs, replaces the one before).
    ``info['intersecting_pairs']``: the kept map's crossing pairs (the polycube stage counts
    them from there)."""
    from .quality import flipped_collapsed, self_intersecting_pairs
    from .target import solve_target

    V0 = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64)
    diag = float(np.linalg.norm(V0.max(0) - V0.min(0))) or 1.0

    def crossing(P):
        _, collapsed = flipped_collapsed(V0, P, F, labels)
        return self_intersecting_pairs(P, F, skip=collapsed)

    pairs = crossing(V)
    info = dict(info, intersecting_pairs=pairs, separation_rounds=0)
    extra, seen = [], set()
    for r in range(rounds):
        if not len(pairs):
            break
        new = [o for o in separating_crossing_orders(mesh, graph, target, pairs, margin=1e-3 * diag)
               if o[:2] not in seen]
        if not new:
            break
        extra += new
        seen |= {o[:2] for o in new}
        t2 = solve_target(mesh, labels, graph.face_chart, graph, targets=start, _extra=tuple(extra))
        if not t2.feasible:
            break
        V2, oinfo = embed(mesh, labels, t2, graph, theta=theta, start=start, time_limit=time_limit)
        pairs = crossing(V2)
        if (oinfo["inverted"], len(pairs)) < (info["inverted"], len(info["intersecting_pairs"])):
            V = V2
            info.update({k: oinfo[k] for k in ("outer", "evaluations", "inverted", "det_min",
                                               "time_limit_reached", "start")})
            info.update(intersecting_pairs=pairs, separation_rounds=r + 1, lp_constraints=t2.n_constraints,
                        edge_length_min=t2.edge_length_min)
    return V, info

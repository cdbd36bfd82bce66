"""Volumetric polycube map: boundary fixed on the surface polycube, interior harmonic, then
untangled and made less distorted without inverting a tet.

The untangling is Garanzha, Kaporin, Kudryavtseva, Protais, Ray, Sokolov 2021, "Foldover-free
maps in 50 lines of code" (ACM TOG 40(4)): per tet with Jacobian ``J`` (deformed tet against
its reference shape), ``chi(D, eps) = (D + sqrt(eps^2 + D^2)) / 2`` with ``D = det J``,

    f(J) = (1 - theta) * tr(J^T J) / chi^(2/3)  +  theta * (D^2 + 1) / chi,

summed with the reference volumes as weights and minimized by L-BFGS over the interior
vertices; ``eps`` follows the paper's schedule (from the smallest determinant and the energy
decrease), so the minimizer is driven into the set of maps with every ``D > 0``. As
``eps -> 0`` the energy is a barrier: later iterations only reduce distortion (the first term
is the conformal distortion, the second the volume distortion) and cannot invert a tet.

Departures from the paper, for speed on 2 cores: the start is the harmonic extension of the
boundary (P1 stiffness matrix of the reference tets, :func:`harmonic_interior`: exact for an
affine boundary map, about a fifth of the inverted start tets of the uniform graph Laplacian);
only the interior vertices near inverted tets move while some are inverted (one tet ring,
doubled while inversions remain); eps decreases by at least 50% per step (the paper: 10%);
the schedule stops when 8 steps bring no fewer inverted tets (a folded surface polycube can
force some); once untangled, one barrier solve over every interior vertex lowers distortion;
an input tet flatter than mean ratio 1e-3 has the regular tet of its size as reference
(:func:`reference_gradients`: its own shape's gradients overflow the energy).

The reference shapes are the input tets scaled to the polycube's volume, so an isometry up to
one global scale has ``J = R`` and f = 1 per tet.
"""

from __future__ import annotations

import functools
import time

import numpy as np

from relupipe.mesh.graph import touching


def one_blas_thread(fn):
    """Run ``fn`` with BLAS limited to one thread (threadpoolctl): scipy's L-BFGS-B makes many
    small BLAS calls whose threads spin on a busy machine (on 2 shared cores, 12.6 ms against
    0.6 ms per iteration on 3600 variables; bunny's hexmesh 58.6 s -> 27.7 s)."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return run


#: corners of the regular tet with unit edges, positively oriented
REGULAR_TET = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, np.sqrt(3) / 2, 0.0],
                        [0.5, np.sqrt(3) / 6, np.sqrt(2.0 / 3.0)]])


def reference_gradients(V: np.ndarray, T: np.ndarray, scale: float = 1.0,
                        min_quality: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(K, 4, 3) gradients of the four linear basis functions of every tet of ``V * scale``,
    and the (K,) reference volumes. ``J = X^T G`` for the (4, 3) corner positions ``X``.

    A tet flatter than ``min_quality`` (:func:`mean_ratio`; a split of an interior edge lying
    along the boundary leaves some at 1e-10) is no shape to restore, and its gradients (the
    inverse of its heights, 1e17 there) overflow the energy: its reference is the regular tet
    of the same RMS edge length (the energy is invariant under rotations of the reference)."""
    P = V[T] * scale
    flat = mean_ratio(V, T) < min_quality
    if flat.any():
        Pf = P[flat]
        edges = Pf[:, [1, 2, 3, 2, 3, 3]] - Pf[:, [0, 0, 0, 1, 1, 2]]
        rms = np.sqrt((edges ** 2).sum(axis=2).mean(axis=1))
        P[flat] = Pf.mean(axis=1, keepdims=True) + rms[:, None, None] * (REGULAR_TET - REGULAR_TET.mean(0))
    E = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=2)  # columns
    vol = np.linalg.det(E) / 6.0
    Einv = np.linalg.inv(E)  # rows: gradients of barycentrics 1..3
    G = np.empty((len(T), 4, 3))
    G[:, 1:] = Einv
    G[:, 0] = -Einv.sum(axis=1)
    return G, vol


def jacobians(X: np.ndarray, T: np.ndarray, G: np.ndarray) -> np.ndarray:
    """(K, 3, 3) Jacobians of the maps of the reference tets onto ``X[T]``.

    ``J = [x1 - x0, x2 - x0, x3 - x0] G[:, 1:]`` (edge vectors as columns; ``G[:, 0]`` is minus
    the sum of the other rows)."""
    X0 = X[T[:, 0]]
    Ed = np.stack([X[T[:, 1]] - X0, X[T[:, 2]] - X0, X[T[:, 3]] - X0], axis=2)
    return np.matmul(Ed, G[:, 1:])


def det3(J: np.ndarray) -> np.ndarray:
    """Determinants of a (K, 3, 3) stack, closed form (faster than LAPACK for small blocks)."""
    return (J[:, 0, 0] * (J[:, 1, 1] * J[:, 2, 2] - J[:, 1, 2] * J[:, 2, 1])
            - J[:, 0, 1] * (J[:, 1, 0] * J[:, 2, 2] - J[:, 1, 2] * J[:, 2, 0])
            + J[:, 0, 2] * (J[:, 1, 0] * J[:, 2, 1] - J[:, 1, 1] * J[:, 2, 0]))


def _chi(D, eps):
    """``(D + sqrt(eps^2 + D^2)) / 2``, without the cancellation at D < 0."""
    r = np.sqrt(eps * eps + D * D)
    neg = D < 0
    return np.where(neg, eps * eps / (2.0 * np.where(neg, r - D, 1.0)), 0.5 * (D + r))


def _chi_d(D, eps):
    """d chi / d D = chi / sqrt(eps^2 + D^2)."""
    return _chi(D, eps) / np.sqrt(eps * eps + D * D)


class TetMapEnergy:
    """The foldover-free energy of the tets (T, G, w) as a function of the free vertices.

    The transposed Jacobians are linear in the positions: ``J^T = B x`` with one sparse
    (3K, n) matrix ``B`` (row ``j K + k``, column ``T[k, a]``: ``G[k, a, j]``), so an evaluation
    is one sparse product for the Jacobians (the fixed vertices' part precomputed) and one
    with ``B^T`` per coordinate for the gradient. The nine entries of the K Jacobians
    are then nine contiguous vectors, and the determinant, its cofactors and the energy are
    written out on them (np.cross and strided (K, 3, 3) views cost twice as much).
    ``f`` and the determinant are the same for ``J`` and ``J^T``.

    ``anchor``: optional (vertices, targets, weight): ``weight * sum |x_v - target_v|^2`` over
    those of the vertices that are free is added (a boundary held near the surface, not on it).
    """

    def __init__(self, X, T, G, w, free, theta, anchor=None):
        from scipy.sparse import csr_matrix

        K, n = len(T), len(X)
        rows = np.broadcast_to(np.arange(3)[None, None, :] * K + np.arange(K)[:, None, None], (K, 4, 3))
        cols = np.broadcast_to(T[:, :, None], (K, 4, 3))
        B = csr_matrix((G.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * K, n))
        fixed = np.ones(n, bool)
        fixed[free] = False
        self.Bf = B[:, free].tocsr()
        self.BfT = self.Bf.T.tocsr()
        # (3 coordinates, 3 K): the fixed vertices' part of each coordinate's product
        self.J0 = np.ascontiguousarray((B[:, np.flatnonzero(fixed)] @ X[fixed]).T)
        self.w, self.theta, self.K = w, theta, K
        self.anchor = None
        if anchor is not None:
            where = np.full(n, -1)
            where[free] = np.arange(len(free))
            v, targets, weight = anchor
            rows = where[np.asarray(v)]
            self.anchor = (rows[rows >= 0], np.asarray(targets)[rows >= 0], float(weight))

    def __call__(self, z, eps, grad=True):
        """(energy, gradient (len(free), 3) or None, determinants) at free positions ``z``."""
        K = self.K
        Z = z.reshape(-1, 3)
        # m[j][i]: entry (j, i) of J^T per tet, each a contiguous (K,) vector
        cols = (self.Bf @ Z).T + self.J0
        m = [[cols[i][j * K:(j + 1) * K] for i in range(3)] for j in range(3)]
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = m
        # cofactors (d det / d m[j][i]): row j is the cross product of the other two rows
        cof = [[b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0],
               [c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0],
               [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]]
        D = a0 * cof[0][0] + a1 * cof[0][1] + a2 * cof[0][2]
        r = np.sqrt(eps * eps + D * D)
        neg = D < 0
        c = np.where(neg, eps * eps / (2.0 * np.where(neg, r - D, 1.0)), 0.5 * (D + r))  # _chi
        tr = a0 * a0 + a1 * a1 + a2 * a2 + b0 * b0 + b1 * b1 + b2 * b2 + c0 * c0 + c1 * c1 + c2 * c2
        c23 = c ** (-2.0 / 3.0)
        theta, w = self.theta, self.w
        # not np.dot: its BLAS threads spin on a busy machine (a 30k-element dot took 28 ms)
        E = float(np.einsum("k,k->", w, (1 - theta) * tr * c23 + theta * (D * D + 1.0) / c))
        if self.anchor is not None:
            rows, targets, weight = self.anchor
            off = Z[rows] - targets
            E += weight * float(np.einsum("ij,ij->", off, off))
        if not grad:
            return E, None, D
        cd = c / r  # _chi_d
        a = w * (1 - theta) * 2.0 * c23
        b = w * ((1 - theta) * (-(2.0 / 3.0) * tr * c23 / c * cd) + theta * (2.0 * D / c - (D * D + 1.0) / (c * c) * cd))
        g = np.empty((self.BfT.shape[0], 3))
        for i in range(3):
            g[:, i] = self.BfT @ np.concatenate([a * m[j][i] + b * cof[j][i] for j in range(3)])
        if self.anchor is not None:
            g[rows] += 2.0 * weight * off
        return E, g, D


def harmonic_interior(P_ref: np.ndarray, T: np.ndarray, fixed: np.ndarray, X_fixed: np.ndarray,
                      scale: float = 1.0, weights: str = "fem", min_quality: float = 1e-3) -> np.ndarray:
    """Positions of every vertex: ``fixed`` ones given, the others ``scale * P_ref`` plus the
    harmonic extension of the boundary displacement ``X_fixed - scale * P_ref[fixed]``.

    ``weights="fem"``: the harmonic function of the tet mesh (the P1 stiffness matrix of the
    reference tets, :func:`reference_gradients`, cotangent weights): it reproduces linear
    maps, so the displacement and the position solve are one, and it does not depend on how
    the tets are graded; on the shared meshes it starts with about a fifth of the inverted tets
    of the graph one (knight 2030 -> 411, plate_holes 24044 -> 5385), whose uniform weights
    pull an interior vertex towards its neighbours' mean wherever the tets are anisotropic.
    ``weights="graph"``: the uniform graph Laplacian (every tet edge weight 1)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import splu

    n = len(P_ref)
    if weights == "fem":
        Gr, vol = reference_gradients(P_ref, T, 1.0, min_quality)
        loc = np.abs(vol)[:, None, None] * np.einsum("kai,kbi->kab", Gr, Gr)
        L = coo_matrix((loc.ravel(), (np.repeat(T, 4, axis=1).ravel(), np.tile(T, (1, 4)).ravel())),
                       shape=(n, n)).tocsr()
    elif weights == "graph":
        pairs = np.concatenate([T[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
        pairs = np.unique(np.sort(pairs, axis=1), axis=0)
        W = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        W = (W + W.T).tocsr()
        L = (coo_matrix((np.asarray(W.sum(axis=1)).ravel(), (np.arange(n), np.arange(n))), shape=(n, n)) - W).tocsr()
    else:
        raise ValueError(f"weights must be 'fem' or 'graph', not {weights!r}")
    X = np.zeros((n, 3))
    X[fixed] = X_fixed
    free = np.setdiff1d(np.arange(n), fixed)
    if len(free):
        Lff = L[free][:, free].tocsc()
        U_fixed = X_fixed - scale * P_ref[fixed]
        rhs = -(L[free][:, fixed] @ U_fixed)
        X[free] = scale * P_ref[free] + splu(Lff).solve(np.ascontiguousarray(rhs))
    return X


def boundary_forced(X: np.ndarray, T: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Tets the fixed vertices alone decide: all four corners fixed, or three fixed on a
    triangle of zero area (a collapsed face of the surface polycube): no interior position
    gives these a positive volume, so the untangling leaves them out (they are counted)."""
    nfix = fixed[T].sum(axis=1)
    forced = nfix == 4
    sel = np.flatnonzero(nfix == 3)
    if len(sel):
        Ts = T[sel]
        tri = Ts[fixed[Ts]].reshape(-1, 3)
        cr = np.linalg.norm(np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]]), axis=1)
        span = float(np.ptp(X, axis=0).max()) or 1.0
        forced[sel] = cr <= 1e-12 * span * span
    return forced


@one_blas_thread
def untangle(X0, T, G, w, free, *, theta=1.0 / 128, max_outer=40, inner_iterations=60,
             final_iterations=100, tol=1e-7, min_decrease=0.5, stall=8, basis=None, anchor=None, log=None):
    """Garanzha et al.'s untangling of ``X0`` (only rows ``free`` move): returns X and info.

    ``basis``: optional sparse (3 len(free), m) matrix: the free rows move only within its
    columns' span, ``X[free].ravel() = X0[free].ravel() + basis @ t`` (e.g. tangent planes).
    ``anchor``: (vertices, targets, weight), see :class:`TetMapEnergy`."""
    from scipy.optimize import minimize

    X = X0.copy()
    w = w / w.sum()
    energy = TetMapEnergy(X, T, G, w, free, theta, anchor)
    _, _, D = energy(X[free], 1.0, grad=False)
    mindet = float(D.min())
    eps = np.sqrt(1e-12 + 0.04 * min(mindet, 0.0) ** 2)
    E_prev = None
    history = []
    inner = inner_iterations
    for outer in range(max_outer):
        z0 = X[free].ravel().copy()
        if basis is None:
            def fun(z, eps=eps):
                E, g, _ = energy(z, eps)
                return E, g.ravel()
            x0 = z0
        else:
            def fun(t, eps=eps, z0=z0):
                E, g, _ = energy(z0 + basis @ t, eps)
                return E, basis.T @ g.ravel()
            x0 = np.zeros(basis.shape[1])
        res = minimize(fun, x0, jac=True, method="L-BFGS-B",
                       options={"maxiter": inner, "maxcor": 10, "gtol": 1e-12, "ftol": 1e-14})
        X[free] = (res.x if basis is None else z0 + basis @ res.x).reshape(-1, 3)
        E, _, D = energy(X[free], eps, grad=False)
        mindet = float(D.min())
        n_inv = int(np.sum(D <= 0))
        history.append({"eps": float(eps), "energy": E, "min_det": mindet, "inverted": n_inv, "iters": int(res.nit)})
        if log:
            log(f"untangle {outer}: eps {eps:.2e} E {E:.6g} min det {mindet:.3g} inverted {n_inv} "
                f"({res.nit} iterations)")
        if n_inv == 0 and (eps <= 1e-10 or (E_prev is not None and abs(E_prev - E) <= tol * abs(E))):
            break
        if len(history) > stall and n_inv >= min(h["inverted"] for h in history[:-stall]):
            break  # no fewer inverted tets for ``stall`` steps: what is left is not untangleable here
        if n_inv == 0:
            # untangled: the last solve, with the barrier (eps ~ 0), only lowers distortion
            eps = 1e-10
            inner = final_iterations
            continue
        sigma = max(1.0 - E / E_prev, min_decrease) if E_prev is not None and E_prev > 0 else min_decrease
        mu = (1.0 - sigma) * _chi(mindet, eps)
        eps = 2.0 * np.sqrt(mu * (mu - mindet)) if mindet < mu else 1e-10
        E_prev = E
    return X, {"outer": len(history), "history": history}


@one_blas_thread
def untangle_local(X, T, G, w, free_mask, *, rings=1, max_outer=40, final_iterations=100, log=None, **kw):
    """Untangle where it is needed: the interior vertices within ``rings`` tet rings of the
    inverted tets move (the ring count doubles while inversions remain, up to the whole mesh;
    ``max_outer`` epsilon steps in all),
    then one barrier solve (eps ~ 0) over every interior vertex lowers the distortion, which
    cannot invert a tet. Returns (X, info) with the schedule's history."""
    from scipy.optimize import minimize

    X = X.copy()
    history = []
    D = det3(jacobians(X, T, G))
    r = rings
    n_free = int(free_mask.sum())
    while (D <= 0).any():
        region = np.zeros(len(X), bool)
        region[T[D <= 0].ravel()] = True
        for _ in range(r):
            region[T[touching(T, region)].ravel()] = True
        fr = region & free_mask
        tets = touching(T, fr)
        budget = max_outer - len(history)  # epsilon steps over all rounds, not per round
        X, info = untangle(X, T[tets], G[tets], w[tets], np.flatnonzero(fr), final_iterations=0, log=log,
                           max_outer=budget, **kw)
        history.extend(dict(h, region_vertices=int(fr.sum())) for h in info["history"])
        D = det3(jacobians(X, T, G))
        if fr.sum() >= n_free or len(history) >= max_outer:
            break
        r *= 2
    if final_iterations and not (D <= 0).any() and n_free:
        free = np.flatnonzero(free_mask)
        energy = TetMapEnergy(X, T, G, w / w.sum(), free, kw.get("theta", 1.0 / 128), kw.get("anchor"))

        def fun(z):
            E, g, _ = energy(z, 1e-10)
            return E, g.ravel()

        res = minimize(fun, X[free].ravel().copy(), jac=True, method="L-BFGS-B",
                       options={"maxiter": final_iterations, "maxcor": 10, "gtol": 1e-12, "ftol": 1e-12})
        Xn = X.copy()
        Xn[free] = res.x.reshape(-1, 3)
        Dn = det3(jacobians(Xn, T, G))
        if not (Dn <= 0).any():  # the barrier keeps it so; checked all the same
            X, D = Xn, Dn
        history.append({"eps": 1e-10, "energy": float(res.fun), "min_det": float(D.min()),
                        "inverted": int(np.sum(D <= 0)), "iters": int(res.nit), "region_vertices": n_free})
        if log:
            log(f"untangle: barrier pass, {res.nit} iterations, min det {D.min():.3g}")
    return X, {"outer": len(history), "history": history}


def tet_quality(X: np.ndarray, T: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Conformal quality ``3 D^(2/3) / tr(J^T J)`` per tet (1: similarity, <= 0: inverted)."""
    J = jacobians(X, T, G)
    D = np.linalg.det(J)
    tr = np.einsum("kij,kij->k", J, J)
    q = 3.0 * np.cbrt(np.abs(D)) ** 2 / np.maximum(tr, 1e-300)
    return np.where(D > 0, q, -q)


def mean_ratio(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Mean-ratio shape quality of the tets ``X[T]`` (1: regular, <= 0: inverted / flat)."""
    P = X[T]
    E = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=2)
    # map from the regular tet with unit edges
    W = np.array([[1.0, 0.5, 0.5], [0.0, np.sqrt(3) / 2, np.sqrt(3) / 6], [0.0, 0.0, np.sqrt(2.0 / 3.0)]])
    J = E @ np.linalg.inv(W)
    D = np.linalg.det(J)
    tr = np.einsum("kij,kij->k", J, J)
    q = 3.0 * np.cbrt(np.abs(D)) ** 2 / np.maximum(tr, 1e-300)
    return np.where(D > 0, q, np.where(D < 0, -q, 0.0))


def volume_map(P: np.ndarray, T: np.ndarray, boundary: np.ndarray, X_boundary: np.ndarray, *,
               theta: float = 1.0 / 128, max_outer: int = 40, inner_iterations: int = 60,
               final_iterations: int = 100, harmonic: str = "fem", min_quality: float = 1e-3, stall: int = 8,
               log=None) -> tuple[np.ndarray, dict]:
    """Polycube positions of every vertex of the tet mesh (P, T) with ``boundary`` vertices
    fixed at ``X_boundary``; returns (X, info) with inversion counts and timings.
    ``harmonic``: the weights of the start (:func:`harmonic_interior`)."""
    from .tetrahedralize import tet_volumes

    t0 = time.perf_counter()
    vol_in = float(tet_volumes(P, T).sum())
    X_h = P.astype(float).copy()
    X_h[boundary] = X_boundary
    vol_pc = float(tet_volumes(X_h, T).sum())  # boundary fixed: the same for every interior
    scale = np.cbrt(vol_pc / vol_in) if vol_in > 0 and vol_pc > 0 else 1.0
    X_h = harmonic_interior(P, T, boundary, X_boundary, scale, weights=harmonic, min_quality=min_quality)
    t_h = time.perf_counter() - t0
    G, w = reference_gradients(P, T, scale, min_quality)
    free = np.setdiff1d(np.arange(len(P)), boundary)
    # tets with every corner on the boundary are fixed by the surface polycube: they take no
    # part in the solve (one the surface polycube collapses, at a degenerate triangle, would
    # hold the epsilon schedule for ever) and are counted apart
    on_b = np.zeros(len(P), bool)
    on_b[boundary] = True
    pinned = boundary_forced(X_h, T, on_b)
    moving = ~pinned
    D_h = det3(jacobians(X_h, T, G))
    X = X_h
    uinfo = {"outer": 0, "history": []}
    if moving.any():
        free_mask = ~on_b
        X, uinfo = untangle_local(X_h, T[moving], G[moving], w[moving], free_mask, theta=theta,
                                  max_outer=max_outer, inner_iterations=inner_iterations,
                                  final_iterations=final_iterations, stall=stall, log=log)
    D = det3(jacobians(X, T, G))
    q = tet_quality(X, T, G)
    info = {
        "tets": int(len(T)), "vertices": int(len(P)), "interior_vertices": int(len(free)),
        "harmonic_inverted": int(np.sum(D_h <= 0)),
        "inverted": int(np.sum(D <= 0)),
        "inverted_pinned": int(np.sum((D <= 0) & pinned)),
        "min_det": float(D.min()),
        "quality_min": float(q.min()), "quality_mean": float(q.mean()),
        "volume_ratio": float(vol_pc / vol_in) if vol_in > 0 else float("nan"),
        "untangle_outer": uinfo["outer"],
        "untangle_history": uinfo["history"],
        "harmonic_s": round(t_h, 3), "untangle_s": round(time.perf_counter() - t0 - t_h, 3),
    }
    return X, info

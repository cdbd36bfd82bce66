"""Planar domains for the thesis's 2D partition (ch. 3): a square, a square with a notch, an L;
seeded random points (the outline sampled, interior points kept off it), Delaunay-triangulated.
``cfg`` is any object with the ``domain2d`` stage's options (shape, n_points, boundary, margin,
notch_width, notch_depth)."""

from __future__ import annotations

import numpy as np

from relupipe.errors import StageError


def outline(cfg) -> np.ndarray:
    """(K, 2) counter-clockwise outline polygon of the domain."""
    if cfg.shape == "square":
        return np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    if cfg.shape == "lshape":
        return np.array([[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1]], dtype=float)
    a, b, y = 0.5 - cfg.notch_width / 2, 0.5 + cfg.notch_width / 2, 1 - cfg.notch_depth
    return np.array([[0, 0], [1, 0], [1, 1], [b, 1], [b, y], [a, y], [a, 1], [0, 1]], dtype=float)


def _removed(cfg) -> tuple[float, float, float, float] | None:
    if cfg.shape == "lshape":
        return (0.5, 1.0, 0.5, 1.0)
    if cfg.shape == "notch":
        return (0.5 - cfg.notch_width / 2, 0.5 + cfg.notch_width / 2, 1 - cfg.notch_depth, 1.0)
    return None


def inside(cfg, p: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Which points lie in the (closed) domain."""
    ok = np.all((p >= -tol) & (p <= 1 + tol), axis=-1)
    r = _removed(cfg)
    if r is not None:
        x0, x1, y0, y1 = r
        x, y = p[..., 0], p[..., 1]
        ok &= ~((x > x0 + tol) & (x < x1 - tol) & (y > y0 + tol) & (y < y1 + 1.0))
    return ok


def _dist_to_outline(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a  # (K, 2)
    ap = p[:, None, :] - a[None]  # (P, K, 2)
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    d = ap - t[..., None] * ab
    return np.sqrt((d * d).sum(-1)).min(1)


def make_domain(cfg, rng: np.random.Generator):
    """Vertices (N, 2) and counter-clockwise faces (M, 3) of the domain's mesh."""
    from scipy.spatial import Delaunay

    poly = outline(cfg)
    area = 0.5 * float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    h = np.sqrt(area / cfg.n_points)
    pts = []
    if cfg.boundary:
        a, b = poly, np.roll(poly, -1, axis=0)
        for p, q in zip(a, b):  # a handful of outline edges, not mesh elements
            k = max(int(np.ceil(np.linalg.norm(q - p) / h)), 1)
            s = np.arange(k)[:, None] / k
            pts.append(p + s * (q - p))
    bnd = np.concatenate(pts) if pts else np.zeros((0, 2))
    need = cfg.n_points - len(bnd)
    if need < 3:
        raise StageError(f"n_points={cfg.n_points} is too small for the outline ({len(bnd)} boundary points)",
                         field="n_points")
    inner = np.zeros((0, 2))
    while len(inner) < need:
        cand = rng.random((int(1.3 * (need - len(inner))) + 16, 2))
        ok = inside(cfg, cand, tol=0)
        if cfg.boundary and cfg.margin > 0:
            ok &= _dist_to_outline(cand, poly) > cfg.margin * h
        inner = np.concatenate([inner, cand[ok]])
    V = np.concatenate([bnd, inner[:need]])
    F = Delaunay(V).simplices.astype(np.int64)
    if _removed(cfg) is not None:
        tri = V[F]
        probes = np.concatenate([tri.mean(1, keepdims=True), 0.5 * (tri + np.roll(tri, -1, axis=1))], axis=1)
        F = F[inside(cfg, probes, tol=1e-9).all(1)]
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    F = F[cross != 0]
    F[cross[cross != 0] < 0] = F[cross[cross != 0] < 0][:, [0, 2, 1]]
    used = np.unique(F)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]

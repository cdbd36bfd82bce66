"""Planar test domains for the 2D partition (thesis 3.3): random points, Delaunay triangles.

Shapes
------
``square``
    The unit square (thesis 3.3).
``notch``
    The unit square with a slot cut from the top edge: ``[0.5 - w/2, 0.5 + w/2] x [1 - d, 1]``
    removed (w = ``notch_width``, d = ``notch_depth``). Non-convex (thesis fig. 3.3).
``lshape``
    The unit square without its top-right quarter ``[0.5, 1] x [0.5, 1]``. Non-convex.

Points: the domain's outline is sampled at the mean point spacing ``h = sqrt(area / n_points)``
(corners included) so the mesh covers the domain exactly; the rest of the ``n_points`` are
uniform random points inside, seeded by ``state.seed`` (points closer than ``margin * h`` to
the outline are redrawn so that no sliver triangles hug the boundary). scipy's Delaunay
triangulates them; for a non-convex shape the triangles outside it (centroid or an edge
midpoint outside) are removed and unused vertices dropped. Triangles are counter-clockwise.
``state.mesh`` gets z = 0.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from relupipe.errors import StageError
from relupipe.stage import Stage, StageConfig


class Domain2DConfig(StageConfig):
    shape: Literal["square", "notch", "lshape"] = Field("square", description="square | notch | lshape")
    n_points: int = Field(1200, ge=10, le=5_000_000, description="number of mesh vertices (boundary + random interior points)")
    boundary: bool = Field(True, description="sample the outline so the mesh covers the whole domain (false: random points only, convex hull)")
    margin: float = Field(0.3, ge=0, lt=1, description="interior points keep at least margin * spacing from the outline")
    notch_width: float = Field(0.2, gt=0, lt=1, description="notch: width of the slot")
    notch_depth: float = Field(0.35, gt=0, lt=1, description="notch: depth of the slot from the top edge (below 0.5 the midpoint of A and B stays inside)")

    @model_validator(mode="after")
    def _check(self) -> "Domain2DConfig":
        if self.shape != "square" and not self.boundary:
            raise ValueError(f"shape '{self.shape}' needs boundary: true (its outline is not convex)")
        return self


def outline(cfg: Domain2DConfig) -> np.ndarray:
    """(K, 2) counter-clockwise outline polygon of the domain."""
    if cfg.shape == "square":
        return np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    if cfg.shape == "lshape":
        return np.array([[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1]], dtype=float)
    a, b, y = 0.5 - cfg.notch_width / 2, 0.5 + cfg.notch_width / 2, 1 - cfg.notch_depth
    return np.array([[0, 0], [1, 0], [1, 1], [b, 1], [b, y], [a, y], [a, 1], [0, 1]], dtype=float)


def _removed(cfg: Domain2DConfig) -> tuple[float, float, float, float] | None:
    if cfg.shape == "lshape":
        return (0.5, 1.0, 0.5, 1.0)
    if cfg.shape == "notch":
        return (0.5 - cfg.notch_width / 2, 0.5 + cfg.notch_width / 2, 1 - cfg.notch_depth, 1.0)
    return None


def inside(cfg: Domain2DConfig, p: np.ndarray, tol: float = 1e-12) -> np.ndarray:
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


def make_domain(cfg: Domain2DConfig, rng: np.random.Generator):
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


class Domain2D(Stage):
    """A planar domain (square, notch, L-shape) of seeded random points, Delaunay-triangulated."""

    Config = Domain2DConfig
    reads = ("seed",)
    writes = ("input_mesh", "mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.mesh import Mesh

        cfg = self.config
        V, F = make_domain(cfg, state.rng(2))
        mesh = Mesh(V, F, name=f"domain2d_{cfg.shape}")
        mesh.validate()
        state.mesh = mesh
        state.input_mesh = mesh
        state.extras["domain2d"] = {"shape": cfg.shape, "outline": outline(cfg)}
        state.metrics[self.name] = {
            "shape": cfg.shape, "n_vertices": mesh.n_vertices, "n_faces": mesh.n_faces,
            "area": mesh.area, "boundary_edges": int(len(mesh.boundary_edges)),
        }

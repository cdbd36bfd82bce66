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

from pydantic import Field, model_validator

from relupipe.mesh.domain2d import make_domain, outline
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

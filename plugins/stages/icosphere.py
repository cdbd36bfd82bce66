"""The ``icosphere`` stage."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class IcosphereConfig(StageConfig):
    vertices: int = Field(
        5000, ge=1, le=10 * 4 ** 8 + 2, description="Target vertex count; levels have 10*4^k+2 vertices, so 'round' picks "
                                "one (5000 -> 10242 with 'up', 2562 with 'nearest').")
    subdivisions: int | None = Field(
        None, ge=0, le=8, description="Exact subdivision level k (10*4^k+2 vertices); overrides 'vertices'.")
    round: Literal["up", "nearest", "down"] = Field(
        "up", description="How 'vertices' picks a level: up = coarsest with at least the target (as the "
                          "thesis's generator), nearest = closest count, down = finest not above it.")
    radius: float = Field(1.0, gt=0, description="Sphere radius.")


class Icosphere(Stage):
    """Make a subdivided icosahedron as the input mesh (no file needed).

    Level k has exactly 10*4^k+2 vertices and 20*4^k faces. By default the thesis's
    5,000-vertex sphere: the coarsest level with at least 5,000 vertices, 10,242 (level 5).
    Sets ``input_mesh`` and a copy in ``mesh``.
    """

    Config = IcosphereConfig
    reads = ()
    writes = ("input_mesh", "mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.mesh.generators import icosphere, icosphere_level

        cfg = self.config
        level = cfg.subdivisions
        if level is None:
            level = icosphere_level(cfg.vertices, cfg.round)
        mesh = icosphere(subdivisions=level, radius=cfg.radius)
        state.input_mesh = mesh
        state.mesh = mesh.copy()
        state.metrics["input"] = {"generator": "icosphere", "subdivisions": level, "radius": cfg.radius,
                                  "target_vertices": cfg.vertices, "vertices": mesh.n_vertices,
                                  "faces": mesh.n_faces}

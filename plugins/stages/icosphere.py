"""The ``icosphere`` stage."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class IcosphereConfig(StageConfig):
    vertices: int | None = Field(
        None, ge=12, description="Target vertex count: the subdivision level with the closest count "
                                 "10*4^k+2 is used (5000 -> 2562; 'round: up' -> 10242).")
    subdivisions: int | None = Field(
        None, ge=0, le=8, description="Exact subdivision level k (10*4^k+2 vertices); overrides 'vertices'.")
    round: Literal["nearest", "up", "down"] = Field(
        "nearest", description="How 'vertices' picks a level: closest count, or the next level up / down.")
    radius: float = Field(1.0, gt=0, description="Sphere radius.")


class Icosphere(Stage):
    """Make a subdivided icosahedron as the input mesh (no file needed).

    Level k has exactly 10*4^k+2 vertices and 20*4^k faces; a target count picks the level
    with the closest count (default 2,562 vertices). Sets ``input_mesh`` and a copy in ``mesh``.
    """

    Config = IcosphereConfig
    reads = ()
    writes = ("input_mesh", "mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.generators import icosphere, icosphere_level

        cfg = self.config
        level = cfg.subdivisions
        if level is None:
            level = icosphere_level(cfg.vertices if cfg.vertices is not None else 2562, cfg.round)
        mesh = icosphere(subdivisions=level, radius=cfg.radius)
        state.input_mesh = mesh
        state.mesh = mesh.copy()
        state.metrics["input"] = {"generator": "icosphere", "subdivisions": level, "radius": cfg.radius,
                                  "target_vertices": cfg.vertices, "vertices": mesh.n_vertices,
                                  "faces": mesh.n_faces}

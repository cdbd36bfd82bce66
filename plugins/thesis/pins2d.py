"""Pins of the 2D partition (thesis 3.3): A = 1 leftmost, B = -1 rightmost, C = 0 between them.

A is the vertex of smallest x and B the one of largest x; ties (the straight left and right
edges of a sampled outline) go to the vertex nearest the middle height of the domain's
bounding box. C is the vertex nearest the midpoint of A and B. The field then has one
channel: ``Pins(vertices=[a, b, c], values=[[1], [-1], [0]])``.
"""

from __future__ import annotations

from pydantic import Field

from relupipe.errors import StageError
from relupipe.field.pins import choose_pins
from relupipe.stage import Stage, StageConfig
from relupipe.state import Pins


class Pins2DConfig(StageConfig):
    values: tuple[float, float, float] = Field((1.0, -1.0, 0.0), description="values pinned at A, B and C")
    ids: list[int] | None = Field(None, description="explicit vertex ids [A, B, C] instead of the automatic choice")
    tie_tol: float = Field(1e-9, ge=0, description="x distance within which vertices count as equally far left/right")




class Pins2D(Stage):
    """Pin A = 1 (leftmost vertex), B = -1 (rightmost), C = 0 (nearest their midpoint): one channel."""

    Config = Pins2DConfig
    reads = ("mesh",)
    writes = ("pins", "metrics", "extras")

    def run(self, state) -> None:
        cfg = self.config
        mesh = state.require("mesh")
        if cfg.ids is not None:
            if len(cfg.ids) != 3 or len(set(cfg.ids)) != 3:
                raise StageError("ids must be three different vertex ids [A, B, C]", field="ids")
            if min(cfg.ids) < 0 or max(cfg.ids) >= mesh.n_vertices:
                raise StageError(f"ids {cfg.ids} out of range for a mesh of {mesh.n_vertices} vertices", field="ids")
            a, b, c = cfg.ids
        else:
            a, b, c = choose_pins(mesh.vertices, cfg.tie_tol)
        state.pins = Pins(vertices=[a, b, c], values=[[cfg.values[0]], [cfg.values[1]], [cfg.values[2]]],
                          channel_names=("f",))
        named = {"A": a, "B": b, "C": c}
        state.extras["pins2d"] = named
        state.metrics[self.name] = {
            k: {"vertex": int(i), "position": mesh.vertices[i, :2].tolist(), "value": float(v)}
            for (k, i), v in zip(named.items(), cfg.values)
        }

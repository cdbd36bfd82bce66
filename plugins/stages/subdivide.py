"""``subdivide``: Loop or midpoint subdivision (``relupipe.mesh.meshlab.subdivide``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class SubdivideConfig(StageConfig):
    method: Literal["loop", "midpoint"] = Field(
        "loop", description="loop: smooth Loop subdivision; midpoint: split every edge at its midpoint "
                            "(geometry unchanged).")
    iterations: int = Field(1, ge=1, le=12, description="Times to subdivide; each multiplies the face count by "
                                                         "at most 4. With a threshold: the most times.")
    threshold: float = Field(
        0.0, ge=0, description="Only split edges longer than this (absolute length). 0 splits every edge; "
                               "pymeshlab's own default (1% of the diagonal) would silently skip short edges.")
    edge_percent: float | None = Field(
        None, gt=0, le=50, description="Threshold as a percentage of the bounding-box diagonal (overrides "
                                       "threshold); subdivides until no edge is longer, at most iterations times.")
    max_faces: int = Field(2_000_000, ge=1, le=1_000_000_000, description="Without a threshold: an error rather than more faces. "
                                                        "With one: a face budget; subdividing stops before it is "
                                                        "exceeded (metric budget_reached).")
    fit_budget: bool = Field(
        False, description="With a threshold: where the budget would stop the subdivision (leaving the last "
                           "iteration's edges, up to twice the threshold), raise the threshold instead, to the "
                           "lowest whose whole subdivision fits the budget (metric threshold: the one used).")


class Subdivide(Stage):
    """Subdivide triangles (Loop or midpoint), ``iterations`` times (pymeshlab).

    With the default ``threshold`` 0 every edge is split, so each iteration gives exactly 4x
    the faces of a closed mesh; attributes are dropped. With ``edge_percent`` only edges longer
    than that share of the diagonal are split, until none is: midpoint subdivision then refines
    a coarse CAD tessellation without moving a point or losing an edge (every input edge
    becomes a straight chain of edges), unlike an isotropic remesh.
    """

    Config = SubdivideConfig
    reads = ("mesh",)
    writes = ("mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.mesh.meshlab import subdivide, subdivide_within

        mesh = state.require("mesh")
        cfg = self.config
        threshold = cfg.threshold if cfg.edge_percent is None else cfg.edge_percent / 100 * mesh.bbox_diagonal
        if threshold == 0 and mesh.n_faces * 4 ** cfg.iterations > cfg.max_faces:
            raise StageError(f"{cfg.iterations} iterations would make {mesh.n_faces * 4 ** cfg.iterations} "
                             f"faces (max_faces {cfg.max_faces})", field="iterations")
        if cfg.fit_budget and threshold > 0:
            out, done, budget_reached, threshold = subdivide_within(
                mesh, method=cfg.method, iterations=cfg.iterations, threshold=threshold, max_faces=cfg.max_faces)
        else:
            out, done, budget_reached = subdivide(mesh, method=cfg.method, iterations=cfg.iterations,
                                                  threshold=threshold, max_faces=cfg.max_faces)
        out.validate()
        state.mesh = out
        state.metrics["subdivide"] = {"method": cfg.method, "iterations": done, "threshold": threshold,
                                      "budget_reached": budget_reached,
                                      "vertices": [mesh.n_vertices, out.n_vertices],
                                      "faces": [mesh.n_faces, out.n_faces]}

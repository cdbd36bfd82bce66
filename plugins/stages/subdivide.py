"""The ``subdivide`` stage."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class SubdivideConfig(StageConfig):
    method: Literal["loop", "midpoint"] = Field(
        "loop", description="loop: smooth Loop subdivision; midpoint: split every edge at its midpoint "
                            "(geometry unchanged).")
    iterations: int = Field(1, ge=1, le=6, description="Times to subdivide; each multiplies the face count by 4.")
    threshold: float = Field(
        0.0, ge=0, description="Only split edges longer than this (absolute length). 0 splits every edge; "
                               "pymeshlab's own default (1% of the diagonal) would silently skip short edges.")


class Subdivide(Stage):
    """Subdivide every triangle into four (Loop or midpoint), ``iterations`` times (pymeshlab).

    With the default ``threshold`` 0 every edge is split, so each iteration gives exactly 4x
    the faces of a closed mesh; attributes are dropped.
    """

    Config = SubdivideConfig
    reads = ("mesh",)
    writes = ("mesh", "metrics")

    def run(self, state) -> None:
        import pymeshlab

        from relupipe.errors import StageError
        from relupipe.mesh import Mesh

        mesh = state.require("mesh")
        cfg = self.config
        if mesh.n_faces * 4 ** cfg.iterations > 2e7:
            raise StageError(f"{cfg.iterations} iterations would make {mesh.n_faces * 4 ** cfg.iterations} "
                             "faces", field="iterations")
        ms = pymeshlab.MeshSet()
        ms.add_mesh(mesh.to_pymeshlab())
        thr = pymeshlab.PureValue(cfg.threshold)
        if cfg.method == "loop":
            ms.meshing_surface_subdivision_loop(iterations=cfg.iterations, threshold=thr)
        else:
            ms.meshing_surface_subdivision_midpoint(iterations=cfg.iterations, threshold=thr)
        out = Mesh.from_pymeshlab(ms.current_mesh(), name=mesh.name)
        out.validate()
        state.mesh = out
        state.metrics["subdivide"] = {"method": cfg.method, "iterations": cfg.iterations,
                                      "vertices": [mesh.n_vertices, out.n_vertices],
                                      "faces": [mesh.n_faces, out.n_faces]}

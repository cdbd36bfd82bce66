"""``clean``: repair the mesh with pymeshlab (``relupipe.mesh.meshlab.clean_mesh``)."""

from __future__ import annotations

from pydantic import Field

from relupipe.mesh.meshlab import clean_mesh
from relupipe.stage import Stage, StageConfig


class CleanConfig(StageConfig):
    merge_tolerance: float = Field(
        1e-6, ge=0, description="Merge vertices closer than this fraction of the bounding-box "
                                "diagonal (0: merge only identical positions).")
    repair_non_manifold: bool = Field(
        True, description="Remove faces on non-manifold edges and split non-manifold vertices.")
    orient: bool = Field(
        True, description="Orient faces coherently, then outward: positive signed volume per closed "
                          "component, negative for a cavity shell nested inside another.")


class Clean(Stage):
    """Repair the mesh with pymeshlab: merge close vertices, drop bad faces, orient outward.

    In order: merge duplicate / close vertices, remove duplicate faces, remove null (zero-area)
    faces, remove unreferenced vertices, remove faces that hang off a non-manifold edge with a
    boundary edge of their own (fins), repair remaining non-manifold edges (removing faces) and
    vertices (splitting them), orient faces coherently, then orient every closed component
    outward: positive signed volume, or negative for a shell nested inside another (a cavity,
    whose normals point into it). ``metrics["clean"]`` lists the vertex and face counts before and
    after each operation and what changed. When nothing changed the mesh (and its attributes)
    is kept as is; otherwise attributes are dropped, since vertex and face ids change.
    """

    Config = CleanConfig
    reads = ("mesh",)
    writes = ("mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError

        mesh = state.require("mesh")
        c = self.config
        cleaned, report = clean_mesh(mesh, merge_tolerance=c.merge_tolerance,
                                     repair_non_manifold=c.repair_non_manifold, orient=c.orient)
        if cleaned.n_faces == 0:
            raise StageError(f"no faces left after clean: all {mesh.n_faces} faces were degenerate (zero area), "
                             "duplicate or dangling", field="mesh")
        state.mesh = cleaned
        state.metrics["clean"] = report

"""The ``load`` stage."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from relupipe.stage import InputPath, Stage, StageConfig


class LoadConfig(StageConfig):
    path: InputPath() | None = Field(
        None, description="Mesh file to read (OBJ, OFF, PLY, STL, tet/hex .mesh/.vtk/.vtu); "
                          "default: the pipeline variable ${input}. Relative to the pipeline file's folder "
                          "when written in it, to the working directory when given on the command line.")


class Load(Stage):
    """Read a mesh file (surface, or boundary of a tet/hex volume mesh) as the input mesh.

    Volume meshes are reduced to their outward boundary surface, quads split into triangles,
    STL vertices welded. ``state.mesh`` is a copy of ``state.input_mesh`` that later stages
    may clean or remesh; ``input_mesh`` stays as read.
    """

    Config = LoadConfig
    reads = ("vars",)
    writes = ("input_path", "input_mesh", "mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.mesh.io import read_mesh

        path = self.config.path or state.vars.get("input")
        if not path:
            raise StageError("no mesh to load: set the option 'path' or the variable ${input} "
                             "(relupipe run --input MESH)", field="path")
        mesh = read_mesh(path)
        state.input_path = Path(str(path))
        state.input_mesh = mesh
        state.mesh = mesh.copy()
        state.metrics["input"] = {
            "file": str(path), "vertices": mesh.n_vertices, "faces": mesh.n_faces,
            "closed": mesh.is_closed, "bbox_diagonal": mesh.bbox_diagonal,
            "signed_volume": mesh.signed_volume,
        }

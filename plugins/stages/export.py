"""``export``: the mesh with its labels, and the labels carried back to the input mesh."""

from __future__ import annotations

from pydantic import Field

from relupipe.mesh.graph import vertex_labels
from relupipe.mesh.proximity import transfer_face_labels
from relupipe.polycube.charts import input_labeling_report
from relupipe.stage import MESH_SUFFIXES, OutputName, Stage, StageConfig


class ExportConfig(StageConfig):
    filename: OutputName(*MESH_SUFFIXES, allow_empty=False) = Field("surface.ply", description="Mesh file written in the run folder "
                                                    "(.ply keeps attributes and colours; .obj/.off/.stl geometry only).")
    labels_file: OutputName() = Field("labels.txt", description="One label per face of the mesh, one integer per "
                                                       "line (written when labels exist; '' to skip).")
    input_labels_file: OutputName() = Field(
        "input_labels.txt", description="Labels transferred to the faces of the input mesh by closest point, "
                                        "written when the mesh was cleaned or remeshed and labels exist ('' to skip); "
                                        "for a volume file, one label per face of its own Triangles / Quadrilaterals "
                                        "in its order (else per boundary face of its cells, quads whole, written "
                                        "as input_boundary.mesh beside it).")
    input_filename: OutputName(*MESH_SUFFIXES) = Field("", description="Also write the input mesh (coloured by the transferred labels) "
                                                "under this name, e.g. input.ply ('' to skip).")
    vertex_colors: bool = Field(True, description="Also colour vertices (by the label with the largest incident "
                                                  "area), for viewers such as open3d that ignore face colours.")
    samples_per_face: int = Field(4, ge=1, le=16, description="Points per input face voted over when "
                                                              "transferring labels (1: the centroid only).")


class Export(Stage):
    """Write the mesh with its attributes, coloured by face label when labels exist.

    ``surface.ply`` holds ``state.mesh`` with every vertex / face attribute, plus per-face
    properties ``label`` and ``red green blue alpha`` (palette ``relupipe.render.colors.LABEL_COLORS``)
    when ``state.labels`` is set, and vertex colours by the dominant label around each vertex
    (open3d and other viewers read vertex colours only). ``labels.txt`` has one label per
    face. When the mesh differs from the input mesh (cleaned, remeshed), each input face gets
    the label of the closest face of the labelled mesh (exact closest point), voted over a few
    points of the face: ``input_labels.txt``.
    """

    Config = ExportConfig
    reads = ("mesh",)
    reads_optional = ("labels", "input_mesh")
    writes = ("files", "metrics")

    def run(self, state) -> None:
        import numpy as np

        from relupipe.atomic import write_lines
        from relupipe.render.colors import label_colors_u8
        from relupipe.errors import StageError
        from relupipe.mesh.io import write_mesh

        mesh = state.require("mesh")
        cfg = self.config
        labels = state.labels
        out = mesh.copy()
        face_colors = None
        info = {"mesh_file": cfg.filename, "vertices": mesh.n_vertices, "faces": mesh.n_faces}
        if labels is not None:
            labels = np.asarray(labels, dtype=np.int64).reshape(-1)
            if len(labels) != mesh.n_faces:
                raise StageError(f"labels has {len(labels)} entries for {mesh.n_faces} faces", field="labels")
            out.face_attributes["label"] = labels
            face_colors = label_colors_u8(labels)
            if cfg.vertex_colors:
                out.vertex_attributes["color"] = label_colors_u8(vertex_labels(mesh, labels))
            info["label_counts"] = np.bincount(labels[labels >= 0], minlength=6).tolist()
        write_mesh(out, state.path(cfg.filename), face_colors=face_colors)
        if labels is not None and cfg.labels_file:
            write_lines(state.path(cfg.labels_file), labels)
            info["labels_file"] = cfg.labels_file
        inp = state.input_mesh
        ffaces = _file_faces(state, inp) if labels is not None and cfg.input_labels_file else None
        if inp is not None and (_differs(inp, mesh) or ffaces is not None):
            in_labels = None
            if labels is not None and (cfg.input_labels_file or cfg.input_filename):
                in_labels = (transfer_face_labels(mesh, labels, inp, cfg.samples_per_face)
                             if _differs(inp, mesh) else labels)
                if cfg.input_labels_file and ffaces is not None:
                    # the file's own faces, in its order: one label per Triangles / Quadrilaterals
                    # entry (a hex boundary quad gets one label, not one per triangle)
                    file_labels = ffaces.labels_from(inp, in_labels)
                    write_lines(state.path(cfg.input_labels_file), file_labels)
                    info["input_labels_file"] = cfg.input_labels_file
                    info["input_labels_faces"] = ffaces.n_faces
                    info["input_labels_order"] = ("the file's Triangles / Quadrilaterals" if ffaces.source == "file"
                                                  else "the boundary of the file's cells, written as input_boundary.mesh")
                    if ffaces.source == "boundary":
                        from relupipe.mesh.io import write_medit_surface

                        write_medit_surface(state.path("input_boundary.mesh"), ffaces.points, ffaces.blocks,
                                            refs=file_labels)
                        info["input_boundary_file"] = "input_boundary.mesh"
                    if len(ffaces.unmatched):
                        info["input_unmatched_faces"] = int(len(ffaces.unmatched))
                    info.update(input_labeling_report(inp, ffaces.report_labels(inp, file_labels, in_labels)))
                elif cfg.input_labels_file:
                    write_lines(state.path(cfg.input_labels_file), in_labels)
                    info["input_labels_file"] = cfg.input_labels_file
                    info.update(input_labeling_report(inp, in_labels))
            if cfg.input_filename:
                im = inp.copy()
                colors = None
                if in_labels is not None:
                    im.face_attributes["label"] = in_labels
                    colors = label_colors_u8(in_labels)
                write_mesh(im, state.path(cfg.input_filename), face_colors=colors)
                info["input_file"] = cfg.input_filename
        state.metrics["export"] = info


def _file_faces(state, inp):
    """The input file's own faces when they are not the input mesh's triangles in order
    (a volume file: its Triangles / Quadrilaterals, or its cells' boundary quads)."""
    from relupipe.mesh.io import file_faces

    path = state.input_path
    if inp is None or path is None:
        return None
    ff = file_faces(path, inp)
    if ff is None or (ff.is_identity() and ff.source == "file"):
        return None
    return ff


def _differs(a, b) -> bool:
    import numpy as np

    if a is b:
        return False
    return not (a.vertices.shape == b.vertices.shape and a.faces.shape == b.faces.shape
                and np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices))

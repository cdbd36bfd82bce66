"""``relupipe show RUN_DIR``: look at a run's result in Open3D's viewer.

Side by side: the labelled mesh (``cut.ply`` + ``cut_labels.txt``, else ``surface.ply`` +
``labels.txt``) with its boundaries (``boundaries.obj`` polylines, else the mesh edges between
differently labelled faces) and pins (``metrics.json`` ``pins.positions``), and the polycube
(``polycube.ply`` with its labels, else ``polycube.obj``, which has the cut mesh's faces and so
takes its labels).

Opening a window needs a display; without one (no ``DISPLAY`` / ``WAYLAND_DISPLAY``) ``show``
raises a one-line error before touching GLFW, which would otherwise abort or hang.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relupipe.errors import RelupipeError
from relupipe.render.scene import label_edges, polylines_to_segments


def has_display() -> bool:
    """True when an X11 or Wayland display is advertised in the environment."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass
class RunView:
    """What ``show`` draws, read from a run folder."""

    mesh: object = None  # relupipe.mesh.Mesh
    labels: np.ndarray | None = None
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))
    pins: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    polycube: object = None
    polycube_labels: np.ndarray | None = None
    sources: list[str] = field(default_factory=list)


def _read_labels(path: Path, n_faces: int) -> np.ndarray | None:
    if not path.exists():
        return None
    labels = np.loadtxt(path, dtype=np.int64, ndmin=1)
    if len(labels) != n_faces:
        raise RelupipeError(f"{len(labels)} labels for {n_faces} faces", file=str(path))
    return labels


def read_obj_polylines(path: Path) -> list[np.ndarray]:
    """Polylines (``l`` records) of an OBJ file as (n, 3) point arrays."""
    verts, lines = [], []
    with open(path, encoding="utf-8") as fh:
        for raw in fh:
            parts = raw.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "l":
                lines.append([int(x.split("/")[0]) for x in parts[1:]])
    V = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    return [V[np.asarray(idx) - 1] for idx in lines if len(idx) > 1]


def load_run(run_dir) -> RunView:
    """Read the pieces of a run folder that ``show`` draws; raise when there is nothing."""
    from relupipe.mesh.io import read_mesh

    run = Path(run_dir)
    if not run.is_dir():
        raise RelupipeError("run folder not found", file=str(run))
    view = RunView()
    for mesh_name, labels_name in (("cut.ply", "cut_labels.txt"), ("surface.ply", "labels.txt")):
        if (run / mesh_name).exists():
            view.mesh = read_mesh(run / mesh_name)
            view.labels = _read_labels(run / labels_name, view.mesh.n_faces)
            view.sources.append(mesh_name)
            break
    if (run / "polycube.ply").exists():  # the polycube with its own 'label' face property
        view.polycube = read_mesh(run / "polycube.ply")
        view.sources.append("polycube.ply")
        labels = view.polycube.face_attributes.get("label")
        view.polycube_labels = None if labels is None else np.asarray(labels, dtype=np.int64)
    elif (run / "polycube.obj").exists():
        view.polycube = read_mesh(run / "polycube.obj")
        view.sources.append("polycube.obj")
    if view.polycube is not None and view.polycube_labels is None and view.labels is not None \
            and view.mesh.n_faces == view.polycube.n_faces:  # same faces as the cut mesh
        view.polycube_labels = view.labels
    if view.mesh is None and view.polycube is None:
        raise RelupipeError("no cut.ply, surface.ply or polycube.obj in this folder; is it a relupipe run?",
                            file=str(run))
    if (run / "boundaries.obj").exists():
        view.segments = polylines_to_segments(read_obj_polylines(run / "boundaries.obj"))
        view.sources.append("boundaries.obj")
    elif view.mesh is not None and view.labels is not None:
        view.segments = label_edges(view.mesh, view.labels)
    metrics = run / "metrics.json"
    if metrics.exists():
        try:
            pins = json.loads(metrics.read_text(encoding="utf-8")).get("pins", {}).get("positions")
        except (ValueError, AttributeError):
            pins = None
        if pins:
            view.pins = np.asarray(pins, dtype=np.float64).reshape(-1, 3)
    return view


def geometries(view: RunView) -> list:
    """Open3D geometries: labelled mesh, boundary lines, pin spheres, polycube beside it."""
    import open3d as o3d

    from relupipe.render.colors import SURFACE_COLOR, label_colors

    def colored(mesh, labels, shift):
        V, F = mesh.vertices, mesh.faces
        tri = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(V[F].reshape(-1, 3) + shift),
            o3d.utility.Vector3iVector(np.arange(3 * len(F), dtype=np.int32).reshape(-1, 3)))
        cols = label_colors(labels) if labels is not None else np.tile(SURFACE_COLOR, (len(F), 1))
        tri.vertex_colors = o3d.utility.Vector3dVector(np.repeat(cols, 3, axis=0))
        tri.compute_triangle_normals()
        tri.compute_vertex_normals()
        return tri

    out = []
    shift = np.zeros(3)
    if view.mesh is not None:
        out.append(colored(view.mesh, view.labels, shift))
        diag = view.mesh.bbox_diagonal
        if len(view.segments):
            pts = view.segments.reshape(-1, 3)
            ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(pts),
                                      o3d.utility.Vector2iVector(np.arange(len(pts), dtype=np.int32).reshape(-1, 2)))
            ls.paint_uniform_color([0.0, 0.0, 0.0])
            out.append(ls)
        for p in view.pins:
            s = o3d.geometry.TriangleMesh.create_sphere(radius=0.01 * diag)
            s.translate(p)
            s.paint_uniform_color([0.1, 0.1, 0.1])
            s.compute_vertex_normals()
            out.append(s)
        lo, hi = view.mesh.vertices.min(0), view.mesh.vertices.max(0)
        if view.polycube is not None:
            plo, phi = view.polycube.vertices.min(0), view.polycube.vertices.max(0)
            shift = np.array([hi[0] - plo[0] + 0.15 * diag, 0.5 * (lo[1] + hi[1] - plo[1] - phi[1]),
                              0.5 * (lo[2] + hi[2] - plo[2] - phi[2])])
    if view.polycube is not None:
        out.append(colored(view.polycube, view.polycube_labels, shift))
    return out


def show(run_dir) -> None:
    """Open the run's result in Open3D's viewer; raise ``RelupipeError`` without a display."""
    view = load_run(run_dir)  # file problems first, so they are reported even headless
    if not has_display():
        raise RelupipeError("no display to open a window on (DISPLAY and WAYLAND_DISPLAY are unset); "
                            "look at the run's render_*.png instead, or run where a display exists")
    import open3d as o3d

    o3d.visualization.draw_geometries(geometries(view), window_name=f"relupipe: {Path(run_dir).name}",
                                      width=1400, height=800, mesh_show_back_face=True)

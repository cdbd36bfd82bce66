"""``render``: PNG pictures of the labelled mesh and of the polycube (``relupipe.render.scene``:
the scenes, the ray-cast / open3d / matplotlib backends)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from relupipe.render.scene import (
    boundary_polylines,
    decorate_scene,
    hex_scene,
    label_edges,
    polylines_to_segments,
    render_scenes,
    scene_arrays,
    view_bases,
    write_png,
)
from relupipe.stage import OutputName, Stage, StageConfig


def labelled_mesh(state):
    """(mesh, per-face labels) to draw: the cut mesh, else the mesh with its labels."""
    if state.cut_mesh is not None and "label" in state.cut_mesh.face_attributes:
        return state.cut_mesh, np.asarray(state.cut_mesh.face_attributes["label"], dtype=np.int64)
    if state.mesh is not None and state.labels is not None:
        return state.mesh, np.asarray(state.labels, dtype=np.int64)
    return None, None


def invalid_faces(state, mesh) -> np.ndarray | None:
    """Per face of ``mesh``: in a chart with fewer than 4 neighbours (``state.charts``, when
    its charts are this mesh's faces)."""
    graph = state.charts
    if graph is None or len(graph.face_chart) != mesh.n_faces:
        return None
    bad = np.array([len(n) < 4 for n in graph.chart_neighbors], dtype=bool)
    return bad[np.asarray(graph.face_chart, dtype=np.int64)] if len(bad) else None


def open_segments(mesh) -> np.ndarray:
    """The mesh's border edges (used by one face) as segments."""
    e = mesh.boundary_edges
    return mesh.vertices[e].reshape(-1, 2, 3)


def pin_points(state) -> np.ndarray | None:
    if state.pins is None or state.mesh is None or len(state.pins.vertices) == 0:
        return None
    return state.mesh.vertices[state.pins.vertices]


class Render(Stage):
    """PNG renders: the labelled mesh (boundaries, pins; three views) and the polycube.

    Writes ``render_labels.png`` when labels exist (cut mesh, or mesh + labels) and
    ``render_polycube.png`` when a polycube exists, ``render_hex.png`` when a ``hexmesh`` stage
    made a hex mesh (boundary quads coloured by scaled Jacobian, magenta when inverted); each holds three views side by side,
    in label colours (Lambert-shaded by default), invalid charts hatched, open boundaries red,
    with a legend and axis triads (``relupipe.render.overlay``). ``metrics['render']`` records which backend drew (and why an
    earlier one in 'auto' order did not).
    """

    class Config(StageConfig):
        width: int = Field(600, ge=16, le=4096, description="Width of one view in pixels (the PNG holds three side by side).")
        height: int = Field(600, ge=16, le=4096, description="Height of the PNG in pixels.")
        backend: Literal["auto", "raycast", "open3d", "matplotlib"] = Field("auto", description="raycast: open3d's CPU ray caster (exact colours, deterministic); open3d: its offscreen renderer (Filament, CPU Vulkan here; a child process with a time-out); matplotlib: mplot3d; auto: the first of these that works.")
        timeout: float = Field(60.0, gt=0, description="Seconds the offscreen renderer may take per picture before it counts as failed.")
        line_width: float = Field(3.0, gt=0, description="Boundary line width in pixels (open boundaries: 1.5 times).")
        shading: Literal["lambert", "flat"] = Field("lambert", description="raycast: Lambert shading from the hit normals under a head light (faces turned to the camera keep their exact label colour), or flat exact label colours.")
        legend: bool = Field(True, description="Draw the label colour legend (+X .. -Z), an axis triad per view and the key of the marks (hatched: invalid chart, red: open boundary).")
        pin_radius: float = Field(0.02, ge=0, description="Pin sphere radius as a fraction of the mesh's bounding-sphere radius (0: no pins).")
        labels_file: OutputName(".png") = Field("render_labels.png", description="PNG of the labelled mesh ('' to skip).")
        polycube_file: OutputName(".png") = Field("render_polycube.png", description="PNG of the polycube ('' to skip).")
        hex_file: OutputName(".png") = Field("render_hex.png", description="PNG of the hex mesh (after a hexmesh stage): its boundary quads coloured by their hex's scaled Jacobian ('' to skip).")

    reads = ()
    reads_optional = ("cut_mesh", "mesh", "labels", "boundaries", "pins", "polycube", "extras")
    writes = ("metrics",)

    def run(self, state) -> None:
        from relupipe.errors import StageError

        cfg = self.config
        jobs = []
        mesh, labels = labelled_mesh(state)
        if cfg.labels_file and mesh is not None:
            polylines = boundary_polylines(state.boundaries)
            segs = polylines_to_segments(polylines) if polylines is not None else label_edges(mesh, labels)
            pins = pin_points(state) if cfg.pin_radius > 0 else None
            jobs.append((cfg.labels_file, decorate_scene(scene_arrays(mesh.vertices, mesh.faces, labels, segs, pins),
                                                         cfg.shading == "lambert", invalid_faces(state, mesh),
                                                         open_segments(mesh))))
        poly = state.polycube
        if cfg.polycube_file and poly is not None:
            plabels = poly.face_attributes.get("label")
            if plabels is None and mesh is not None and mesh.n_faces == poly.n_faces:
                plabels = labels
            if plabels is not None:
                plabels = np.asarray(plabels, dtype=np.int64)
                jobs.append((cfg.polycube_file, decorate_scene(
                    scene_arrays(poly.vertices, poly.faces, plabels, label_edges(poly, plabels)),
                    cfg.shading == "lambert", invalid_faces(state, poly), open_segments(poly))))
        hexes = state.extras.get("hex_mesh")
        if cfg.hex_file and hexes is not None and len(hexes["hexes"]):
            jobs.append((cfg.hex_file, hex_scene(hexes["vertices"], hexes["hexes"], cfg.shading == "lambert")))
        if not jobs:
            raise StageError("nothing to render: no labels (cut_mesh, or mesh + labels) and no polycube",
                             stage=state.current_stage, field="labels")
        images, used, why = render_scenes([j[1] for j in jobs], cfg.backend, timeout=cfg.timeout, width=cfg.width,
                                          height=cfg.height, line_width=cfg.line_width,
                                          pin_radius=cfg.pin_radius)
        for (name, sc), img in zip(jobs, images):
            if cfg.legend:
                from relupipe.render.overlay import annotate

                marks = {"invalid": bool(np.asarray(sc.get("invalid", [])).any()),
                         "open": len(sc.get("open_segments", [])) > 0}
                bar = None
                if "scaled_jacobian" in sc:
                    from relupipe.render.colors import quality_colors

                    marks["inverted"] = bool((sc["scaled_jacobian"] <= 0).any())
                    bar = ("scaled Jacobian", 0.0, 1.0, quality_colors)
                img = annotate(img, view_bases(sc["vertices"]), marks, colorbar=bar)
            write_png(state.path(name), img)
        info = {"backend": used, "files": [j[0] for j in jobs]}
        if why:
            info["fallback_reason"] = why
        state.metrics["render"] = info

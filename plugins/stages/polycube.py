"""``polycube``: deform the cut mesh into a polycube (``relupipe.polycube.deform``) and measure
the map (``relupipe.polycube.quality``)."""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import Field

from relupipe.polycube.charts import face_charts
from relupipe.stage import MESH_SUFFIXES, OutputName, Stage, StageConfig


def source_mesh(state):
    """(mesh, labels, charts) to deform: the cut mesh when there is one, else the labelled mesh."""
    if state.cut_mesh is not None:
        mesh = state.cut_mesh
        if "label" not in mesh.face_attributes:
            from relupipe.errors import StageError

            raise StageError("cut_mesh has no 'label' face attribute", stage=state.current_stage,
                             field="cut_mesh")
        labels = np.asarray(mesh.face_attributes["label"], dtype=np.int64)
        charts = mesh.face_attributes.get("chart")
    else:
        mesh, labels = state.require("mesh", "labels")
        labels = np.asarray(labels, dtype=np.int64)
        charts = None
    if charts is None:
        charts, _ = face_charts(mesh, labels)
    return mesh, labels, np.asarray(charts, dtype=np.int64)


class Polycube(Stage):
    """Deform the cut mesh into a polycube (flat, axis-aligned charts) and measure distortion.

    Reads ``cut_mesh`` (face attributes 'label', optional 'chart'), or ``mesh`` + ``labels``
    when no cut mesh exists. Writes ``polycube`` (a Mesh with the same faces in the same
    order), ``polycube.obj`` (``filename``: its extension picks the format), ``polycube.ply``
    (``labelled_filename``: with ``label`` and ``chart`` face properties) and ``metrics['polycube']``: Evocube's area / angle / isometric
    distortion and stretch (1 = isometry), flipped and degenerate triangles, chart flatness
    (largest spread of a chart along its axis / polycube bbox diagonal).
    """

    class Config(StageConfig):
        iterations: int = Field(5, ge=0, le=10_000, description="ARAP local-global iterations after the first solve.")
        max_iterations: int = Field(30, ge=0, le=10_000, description="Keep iterating up to this many while triangles are flipped or degenerate.")
        weights: Literal["cotan", "uniform"] = Field("cotan", description="Edge weights of the shape energy: per-triangle cotangents (clipped positive) or uniform.")
        init: Literal["rotate", "identity"] = Field("rotate", description="First targets: triangles rotated so their normal meets their label axis, or the input edges (plain Laplacian).")
        regularization: float = Field(1e-9, gt=0, le=1, description="Tikhonov weight (relative to the mean matrix diagonal) pulling unknowns to their input values; fixes the translation.")
        flip_reweight: float = Field(4.0, ge=1, description="Factor on the energy weight of triangles still flipped after an iteration (at most 100 in all); 1 disables.")
        method: Literal["embed", "deform"] = Field("embed", description="'embed': a deformation that is not an embedding is the start of a foldover-free map onto a target polycube solved by LP (relupipe.polycube), kept when it measures better; 'deform': the deformation alone.")
        time_limit: float = Field(600.0, gt=0, description="Seconds after which the foldover-free optimization stops early (a safety against a runaway: its budget is counted in iterations, so results do not depend on the machine's load; metrics time_limit_reached says when it stopped a run).")
        theta: float = Field(0.5, ge=0, le=1, description="Weight of the area term against the angle term of the untangling energy.")
        separate_rounds: int = Field(3, ge=0, le=20, description="Rounds of keeping apart faces of different charts that cross on the map (orders between the planes bounding them added to the target LP, then mapped again; relupipe.polycube.embed.separating_crossing_orders); 0: none.")
        self_intersections: bool = Field(True, description="Count self-intersecting face pairs (an exact test; part of 'embedding').")
        filename: OutputName(*MESH_SUFFIXES) = Field("polycube.obj", description="Output file in the run folder, in the format its extension names (.obj: exact doubles, geometry only; .ply / .vtu / .vtk: with the 'label' and 'chart' face properties and label colours; '' to skip the export).")
        labelled_filename: OutputName(".ply", ".vtu", ".vtk") = Field("polycube.ply", description="Also the polycube with its 'label' and 'chart' face properties and label colours on faces and vertices ('' to skip).")

    reads = ("mesh", "labels")
    reads_optional = ("cut_mesh",)
    writes = ("polycube", "metrics", "cut_mesh")

    def run(self, state) -> None:
        from relupipe.mesh.io import write_mesh, write_obj
        from relupipe.polycube.cut_output import rewrite_cut_mesh, write_labelled_mesh
        from relupipe.polycube.deform import polycube_deform
        from relupipe.polycube.quality import polycube_metrics

        cfg = self.config
        mesh, labels, charts = source_mesh(state)
        t0 = time.perf_counter()
        V, info = polycube_deform(mesh, labels, charts, iterations=cfg.iterations,
                                  max_iterations=cfg.max_iterations, weights=cfg.weights,
                                  init=cfg.init, regularization=cfg.regularization,
                                  flip_reweight=cfg.flip_reweight)
        from relupipe.polycube.quality import polycube_quality

        quality = polycube_quality(mesh.vertices, V, mesh.faces, labels, intersections=cfg.self_intersections)
        extra = {"method": "deform"}
        if cfg.method == "embed" and not quality["embedding"]:  # an embedding already is kept
            from relupipe.polycube.embed import build_polycube

            m2, l2, c2, V2, binfo = build_polycube(mesh, labels, charts, start=V, theta=cfg.theta,
                                                   time_limit=cfg.time_limit, separate_rounds=cfg.separate_rounds)
            extra = {"method": "deform", "feasible": binfo["feasible"], "splits": binfo["splits"],
                     "deform": {k: quality[k] for k in ("flipped", "collapsed", "self_intersections",
                                                       "area_distortion", "angle_distortion",
                                                       "isometric_distortion") if k in quality}}
            if not binfo["feasible"]:
                extra["reason"] = binfo["reason"]
            if V2 is not None:  # (a target whose polygons overlap is mapped onto too: it may fold less)
                extra.update(edge_length_min=binfo["edge_length_min"], outer=binfo["outer"],
                             start=binfo["start"], time_limit_reached=binfo["time_limit_reached"])
                if "separation_rounds" in binfo:
                    extra["separation_rounds"] = binfo["separation_rounds"]
                q2 = polycube_quality(m2.vertices, V2, m2.faces, l2, intersections=cfg.self_intersections,
                                      pairs=binfo.get("intersecting_pairs"))

                def rank(q):
                    bad = q["flipped"] + q["collapsed"] + q.get("self_intersections", 0)
                    return (not q["embedding"], bad, q["area_distortion"] + q["angle_distortion"])

                if rank(q2) < rank(quality):
                    extra["method"] = "embed"
                    if m2 is not mesh:  # chords split: the cut mesh gains the new vertices
                        m2.face_attributes["chart"] = c2
                        state.cut_mesh = m2
                        rewrite_cut_mesh(state, m2, l2)
                    mesh, labels, charts, V, quality = m2, l2, c2, V2, q2
        elapsed = time.perf_counter() - t0
        poly = mesh.copy(vertices=V, name=f"{mesh.name}_polycube")
        poly.face_attributes["label"] = labels
        poly.face_attributes["chart"] = charts
        state.polycube = poly
        metrics = polycube_metrics(mesh.vertices, V, mesh.faces, labels, charts)
        metrics.update(quality)  # flips, collapsed, self-intersections; distortion over all faces
        metrics.update(extra)
        metrics.update(iterations=info["iterations"], solve_s=round(elapsed, 4))
        state.metrics["polycube"] = metrics
        for name in dict.fromkeys(n for n in (cfg.filename, cfg.labelled_filename) if n):
            if name.lower().endswith(".obj"):
                write_obj(state.path(name), V, mesh.faces)
            elif name.lower().endswith((".ply", ".vtu", ".vtk")):
                write_labelled_mesh(poly, labels, state.path(name))
            else:
                write_mesh(poly, state.path(name))

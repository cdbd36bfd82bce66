"""``coarsen``: simplify the mesh for a cheap first optimization (coarse-to-fine, issue #7).

Quadric edge collapse (pymeshlab ``meshing_decimation_quadric_edge_collapse``) with boundary,
normals and topology preserved and planar simplification on, to ``target_faces`` faces or to
``fraction`` of the current count (scale-free). The full-resolution mesh stays in
``state.extras["fine_mesh"]`` and what ``refine`` needs to return to it in
``state.extras["coarsen"]`` (the fine pins, labels and last valid labeling).

On the coarse mesh:

* ``state.pins`` (if any) move to the nearest coarse vertices (distinct ones: a pin whose
  nearest vertex is taken gets the next nearest free one);
* ``state.labels`` and ``state.extras["labels"]`` (the per-face labeling the ``graphcut`` /
  ``repair`` stages leave for the ``labels`` initializer) go to the coarse faces: each coarse
  face takes the label covering most of the area of the fine faces whose centroids it is the
  closest coarse face of, or, when it is no fine centroid's closest face, the label of the fine
  face with the nearest centroid (scipy cKDTree);
* ``state.field`` (if any) is sampled at the closest points of the fine surface
  (barycentric, as ``refine`` does the other way);
* ``state.extras["valid_labels"]`` (the fine mesh's last valid labeling, ``repair``'s
  fallback) is set aside until ``refine`` restores it; a cut mesh, boundaries and charts of
  the fine mesh are dropped.

Metrics: faces and vertices before/after, the coarse surface's distance to the fine
vertices over the bbox diagonal, seconds.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from relupipe.stage import Stage, StageConfig


class CoarsenConfig(StageConfig):
    fraction: float = Field(0.25, gt=0, le=1, description="target face count as a fraction of the current one "
                                                          "(ignored when target_faces is set)")
    target_faces: int | None = Field(None, ge=4, le=1_000_000_000, description="target face count (absolute); overrides fraction")
    quality_threshold: float = Field(0.3, ge=0, le=1, description="quadric collapse: penalize collapses making "
                                                                  "triangles worse than this quality")
    planar_weight: float = Field(1e-3, ge=0, description="quadric collapse: weight of the planar-simplification "
                                                        "quadric (keeps flat regions well shaped)")
    preserve_normals: bool = Field(True, description="forbid collapses that flip face normals")
    preserve_topology: bool = Field(True, description="forbid collapses that change the genus or split the mesh")
    preserve_boundary: bool = Field(True, description="keep open boundaries in place")


def simplify(mesh, target_faces: int, *, quality_threshold: float = 0.3, planar_weight: float = 1e-3,
             preserve_normals: bool = True, preserve_topology: bool = True, preserve_boundary: bool = True):
    """``mesh`` simplified by quadric edge collapse to about ``target_faces`` faces (a new Mesh)."""
    import pymeshlab

    from relupipe.mesh import Mesh

    ms = pymeshlab.MeshSet()
    ms.add_mesh(mesh.to_pymeshlab())
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), qualitythr=float(quality_threshold), preserveboundary=preserve_boundary,
        preservenormal=preserve_normals, preservetopology=preserve_topology, optimalplacement=True,
        planarquadric=True, planarweight=float(planar_weight), autoclean=True)
    ms.meshing_remove_unreferenced_vertices()
    return Mesh.from_pymeshlab(ms.current_mesh(), name=mesh.name)


def nearest_distinct_vertices(points: np.ndarray, targets: np.ndarray, k: int = 16) -> np.ndarray:
    """(P,) index of the nearest ``targets`` row per point, no two points sharing one.

    The pins are few: greedy in order, each pin taking the nearest of its ``k`` nearest that
    is still free (the nearest overall when all ``k`` are taken).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    k = int(min(k, len(targets)))
    _, idx = cKDTree(targets).query(points, k=k)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(points), k)
    out = idx[:, 0].copy()
    if len(np.unique(out)) == len(out):
        return out
    used: set[int] = set()
    for p in range(len(points)):  # one step per pin (a handful), not per vertex
        free = [int(j) for j in idx[p] if int(j) not in used]
        out[p] = free[0] if free else idx[p, 0]
        used.add(int(out[p]))
    return out


def nearest_face_labels(src_mesh, src_labels: np.ndarray, dst_mesh, vote: bool = True) -> np.ndarray:
    """Per-face labels of ``dst_mesh`` from the labels of ``src_mesh``'s faces.

    Nearest face centroid (scipy cKDTree); with ``vote``, a ``dst`` face that is the closest
    face of some ``src`` face centroids takes instead the label covering most of their area
    (long coarse slivers, on a cylinder say, have centroids far from the surface they stand for).
    """
    from scipy.spatial import cKDTree

    src_labels = np.asarray(src_labels, dtype=np.int64)
    src_c = src_mesh.vertices[src_mesh.faces].mean(axis=1)
    dst_c = dst_mesh.vertices[dst_mesh.faces].mean(axis=1)
    _, nearest = cKDTree(src_c).query(dst_c)
    out = src_labels[nearest]
    if vote and len(src_labels) and src_labels.min() >= 0:
        face, _, _ = closest_points(dst_mesh, src_c)
        votes = np.zeros((dst_mesh.n_faces, int(src_labels.max()) + 1))
        np.add.at(votes, (face, src_labels), src_mesh.face_areas)
        voted = votes.sum(axis=1) > 0
        out[voted] = np.argmax(votes[voted], axis=1)
    return out


def closest_points(mesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest point of ``mesh``'s surface to each point: (face id (P,), barycentric weights (P, 3)
    of the face's corners, distance (P,)), by open3d's RaycastingScene."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    res = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    face = res["primitive_ids"].numpy().astype(np.int64)
    uv = res["primitive_uvs"].numpy().astype(np.float64)
    # open3d: point = (1 - u - v) v0 + u v1 + v v2
    w = np.clip(np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1), 0.0, None)
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    closest = np.einsum("pk,pkd->pd", w, mesh.vertices[mesh.faces[face]])
    dist = np.linalg.norm(closest - np.asarray(points, dtype=np.float64), axis=1)
    return face, w, dist


def transfer_field(src_mesh, field: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``field`` (N_src, C) on ``src_mesh``'s vertices, interpolated barycentrically at the
    closest surface point of each of ``points``: ((P, C), distances (P,))."""
    face, w, dist = closest_points(src_mesh, points)
    field = np.asarray(field, dtype=np.float64)
    return np.einsum("pk,pkc->pc", w, field[src_mesh.faces[face]]), dist


class Coarsen(Stage):
    """Simplify the mesh (quadric edge collapse) keeping the fine one for ``refine``; pins and labels follow."""

    Config = CoarsenConfig
    reads = ("mesh",)
    reads_optional = ("pins", "labels", "field", "extras")
    writes = ("mesh", "pins", "labels", "field", "cut_mesh", "boundaries", "charts", "extras", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.state import Pins

        cfg = self.config
        fine = state.require("mesh")
        t0 = time.perf_counter()
        target = cfg.target_faces if cfg.target_faces is not None else int(round(cfg.fraction * fine.n_faces))
        target = max(int(target), 4)
        if "fine_mesh" in state.extras:
            raise StageError("the mesh is already coarse (an earlier coarsen stage has not been refined)",
                             stage=state.current_stage)
        if target >= fine.n_faces:
            coarse = fine.copy()
        else:
            coarse = simplify(fine, target, quality_threshold=cfg.quality_threshold,
                              planar_weight=cfg.planar_weight, preserve_normals=cfg.preserve_normals,
                              preserve_topology=cfg.preserve_topology, preserve_boundary=cfg.preserve_boundary)
        if coarse.n_faces == 0:
            raise StageError(f"simplification left no faces (target {target})", stage=state.current_stage,
                             field="target_faces" if cfg.target_faces is not None else "fraction")
        coarse.validate()

        saved = {"pins": state.pins, "labels": state.labels, "extras_labels": state.extras.get("labels"),
                 "valid_labels": state.extras.pop("valid_labels", None), "coarse_pins": None,
                 "coarse_mesh": coarse}
        if state.pins is not None:
            pins = state.pins
            ids = nearest_distinct_vertices(fine.vertices[pins.vertices], coarse.vertices)
            state.pins = Pins(ids, pins.values.copy(), tuple(pins.channel_names))
            saved["coarse_pins"] = state.pins
        lab = state.extras.get("labels")
        if lab is not None and len(lab) == fine.n_faces:
            state.extras["labels"] = nearest_face_labels(fine, lab, coarse)
        if state.labels is not None and len(state.labels) == fine.n_faces:
            if saved["extras_labels"] is not None and state.labels is saved["extras_labels"]:
                state.labels = state.extras["labels"]
            else:
                state.labels = nearest_face_labels(fine, state.labels, coarse)
        if state.field is not None and len(state.field) == fine.n_vertices:
            state.field, _ = transfer_field(fine, state.field, coarse.vertices)
            if state.pins is not None:
                state.field[state.pins.vertices] = state.pins.values
        state.cut_mesh = state.boundaries = state.charts = None
        state.extras["fine_mesh"] = fine
        state.extras["coarsen"] = saved
        state.mesh = coarse

        _, _, dist = closest_points(coarse, fine.vertices)
        diag = max(fine.bbox_diagonal, 1e-300)
        state.metrics[self.name if self.name != type(self).__name__ else "coarsen"] = {
            "faces": [int(fine.n_faces), int(coarse.n_faces)],
            "vertices": [int(fine.n_vertices), int(coarse.n_vertices)],
            "target_faces": int(target),
            "distance_max": float(dist.max() / diag) if len(dist) else 0.0,
            "distance_mean": float(dist.mean() / diag) if len(dist) else 0.0,
            "pins_moved": float(np.linalg.norm(fine.vertices[saved["pins"].vertices]
                                               - coarse.vertices[state.pins.vertices], axis=1).max() / diag)
            if state.pins is not None and len(state.pins.vertices) else 0.0,
            "seconds": round(time.perf_counter() - t0, 4),
        }

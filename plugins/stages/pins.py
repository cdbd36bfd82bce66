"""Pin one vertex per channel (thesis 4.2.4 and 4.5.2).

Each channel ``c`` gets one pinned vertex whose field value is ``+1`` on channel ``c`` and
``-1`` on every other channel. The channels are the polycube labels ``0:+X 1:-X 2:+Y 3:-Y
4:+Z 5:-Z``; the stage also records the unit axis each channel stands for, ``(C, 3)``, in
``state.extras["channel_axes"]`` and in the metrics (losses with fixed plane normals and the
``normals`` initializer read it).

Methods
-------
``pca``
    Extremes of the vertices along the principal axes of the shape (area-weighted
    covariance of the surface). Each principal axis is matched to the world axis it is
    closest to (so ``+X`` stays the principal direction nearest to world X) and oriented
    positively; a (nearly) degenerate eigenspace, as on a sphere, falls back to the world
    axes inside it.
``bbox``
    Extremes along the world axes.

For ``pca`` and ``bbox`` the pinned vertex of a channel is, among the vertices within
``extreme_band`` of the extreme along its axis, the one nearest the axis through the
centroid: the centre of a flat face rather than a corner that several channels would share.
``ids``
    User-given vertex ids, one per channel.
``points``
    User-given 3D points, one per channel, snapped to the nearest vertex.
"""

from __future__ import annotations

from itertools import permutations
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from relupipe.errors import StageError
from relupipe.stage import Stage, StageConfig
from relupipe.state import LABEL_AXES, LABEL_NAMES, Pins


class PinsConfig(StageConfig):
    method: Literal["pca", "bbox", "ids", "points"] = Field(
        "pca", description="how to choose the pinned vertices: pca | bbox | ids | points")
    ids: list[int] | None = Field(None, description="method ids: one vertex id per channel, in label order")
    points: list[list[float]] | None = Field(
        None, description="method points: one 3D point per channel, in label order, snapped to the nearest vertex")
    value: float = Field(1.0, gt=0, description="pinned value on the own channel (the others get -value)")
    extreme_band: float = Field(
        0.01, ge=0, lt=1, description="pca/bbox: vertices within this fraction of the extent from the extreme "
        "count as extreme; the one nearest the axis is pinned (the centre of a flat face, not a corner)")
    degenerate_tol: float = Field(
        0.02, ge=0, description="pca: relative eigenvalue gap below which principal axes count as degenerate")

    @model_validator(mode="after")
    def _check(self) -> "PinsConfig":
        if self.method == "ids" and not self.ids:
            raise ValueError("method 'ids' needs 'ids' (one vertex id per channel)")
        if self.method == "points":
            if not self.points:
                raise ValueError("method 'points' needs 'points' (one [x, y, z] per channel)")
            if any(len(p) != 3 for p in self.points):
                raise ValueError("each of 'points' must be [x, y, z]")
        return self


def extreme_vertices(offsets: np.ndarray, axes: np.ndarray, band: float) -> np.ndarray:
    """Per axis, the vertex nearest the axis line among those within ``band`` of the extreme.

    On a box the extremes along -X, -Y and -Z are one corner; this picks each face's centre.
    """
    proj = offsets @ axes.T  # (N, C)
    top, low = proj.max(axis=0), proj.min(axis=0)
    near = proj >= top - band * (top - low)
    radial = np.maximum((offsets * offsets).sum(axis=1, keepdims=True) - proj * proj, 0.0)
    score = np.where(near, radial, np.inf)
    ids = np.argmin(score, axis=0)
    if len(np.unique(ids)) < len(ids):  # coarse meshes (a 12-triangle cube): distinct, greedily
        used: set[int] = set()
        for c in range(len(ids)):
            ranked = np.argsort(score[:, c], kind="stable")
            ids[c] = next(int(i) for i in ranked if int(i) not in used)
            used.add(int(ids[c]))
    return ids


def principal_axes(vertices: np.ndarray, faces: np.ndarray | None = None, degenerate_tol: float = 0.02):
    """Principal axes of a surface, matched to the world axes.

    Returns ``(axes, eigenvalues)`` with ``axes[k]`` the unit principal direction standing for
    world axis ``k`` (x, y, z), oriented so that ``axes[k, k] >= 0``. With ``faces`` the covariance
    is that of the surface (area-weighted face centroids), otherwise of the vertices.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if faces is not None and len(faces):
        tri = v[faces]
        pts = tri.mean(axis=1)
        w = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    else:
        pts, w = v, np.ones(len(v))
    w = w / max(w.sum(), 1e-300)
    mu = w @ pts
    x = pts - mu
    cov = (x * w[:, None]).T @ x
    evals, evecs = np.linalg.eigh(cov)  # ascending
    evals, evecs = evals[::-1], evecs[:, ::-1]
    scale = max(evals[0], 1e-300)
    # group (nearly) equal eigenvalues; inside a degenerate group use the world axes
    basis = evecs.T.copy()  # rows: principal directions, largest variance first
    groups: list[list[int]] = [[0]]
    for k in (1, 2):
        if (evals[k - 1] - evals[k]) / scale < degenerate_tol:
            groups[-1].append(k)
        else:
            groups.append([k])
    for g in groups:
        if len(g) == 1:
            continue
        sub = basis[g]  # orthonormal basis of the eigenspace
        proj = np.eye(3) @ sub.T @ sub  # world axes projected into it
        order = np.argsort(-np.linalg.norm(proj, axis=1))
        new = []
        for k in order:
            vec = proj[k].copy()
            for u in new:
                vec -= (vec @ u) * u
            n = np.linalg.norm(vec)
            if n > 1e-8:
                new.append(vec / n)
            if len(new) == len(g):
                break
        basis[g] = np.array(new)
    # match principal directions to world axes (max total |cosine|)
    best, best_score = None, -1.0
    for perm in permutations(range(3)):
        score = sum(abs(basis[perm[k], k]) for k in range(3))
        if score > best_score + 1e-12:
            best, best_score = perm, score
    axes = np.array([basis[best[k]] for k in range(3)])
    axes *= np.where(np.diag(axes) < 0, -1.0, 1.0)[:, None]
    return axes, np.array([evals[best[k]] for k in range(3)])


class PinsStage(Stage):
    """Pin one vertex per channel at the shape's extremes (pca, bbox) or where the user says."""

    Config = PinsConfig
    reads = ("mesh",)
    writes = ("pins", "extras", "metrics")

    def run(self, state) -> None:
        mesh = state.require("mesh")
        cfg = self.config
        v = mesh.vertices
        centroid = v.mean(axis=0)
        if cfg.method in ("pca", "bbox"):
            if cfg.method == "pca":
                axes3, evals = principal_axes(v, mesh.faces, cfg.degenerate_tol)
            else:
                axes3, evals = np.eye(3), None
            channel_axes = np.repeat(axes3, 2, axis=0) * np.tile([1.0, -1.0], 3)[:, None]
            ids = extreme_vertices(v - centroid, channel_axes, cfg.extreme_band)
            names = LABEL_NAMES
        else:
            if cfg.method == "ids":
                ids = np.asarray(cfg.ids, dtype=np.int64)
                bad = ids[(ids < 0) | (ids >= mesh.n_vertices)]
                if len(bad):
                    raise StageError(f"vertex id {int(bad[0])} out of range (mesh has {mesh.n_vertices} vertices)",
                                     field="ids")
            else:
                pts = np.asarray(cfg.points, dtype=np.float64)
                from scipy.spatial import cKDTree

                _, ids = cKDTree(v).query(pts)
                ids = np.asarray(ids, dtype=np.int64)
            names = LABEL_NAMES if len(ids) == len(LABEL_NAMES) else tuple(f"ch{k}" for k in range(len(ids)))
            if len(ids) == len(LABEL_NAMES):
                channel_axes = LABEL_AXES.copy()
            else:
                d = v[ids] - centroid
                n = np.linalg.norm(d, axis=1, keepdims=True)
                channel_axes = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
            evals = None
        if len(np.unique(ids)) != len(ids):
            raise StageError(f"two channels got the same pinned vertex ({ids.tolist()}); "
                             "choose other pins (method ids or points)", field="method")
        c = len(ids)
        values = np.full((c, c), -cfg.value)
        np.fill_diagonal(values, cfg.value)
        state.pins = Pins(vertices=ids, values=values, channel_names=tuple(names))
        state.extras["channel_axes"] = np.asarray(channel_axes, dtype=np.float64)
        state.metrics["pins"] = {
            "method": cfg.method,
            "vertices": [int(i) for i in ids],
            "channel_names": list(names),
            "channel_axes": np.round(channel_axes, 6).tolist(),
            "positions": np.round(v[ids], 6).tolist(),
            **({"principal_variances": np.round(evals, 8).tolist()} if evals is not None else {}),
        }

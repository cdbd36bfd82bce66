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

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from relupipe.errors import StageError
from relupipe.field.pins import extreme_vertices, principal_axes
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

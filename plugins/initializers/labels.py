"""Initialization from a per-face labeling (graph cut, a repaired labeling, any labeler).

Each face votes +1 for its label's channel and -1 for the others; the votes are averaged to
the vertices (area-weighted), then ``smooth`` rounds of neighbour averaging (a few Jacobi
steps of the pin-free Laplace problem) round the staircase of face labels into a field whose
argmax boundaries run inside triangles. The pins' values are imposed last.

The labels are ``extras["labels"]`` when an earlier stage put them there (the ``graphcut``
and ``repair`` stages do); otherwise this initializer runs the graph cut itself (Evocube's
costs) followed, when ``repair`` is on, by the repair operators.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.stage import StageConfig

from . import Initializer


class LabelsInitConfig(StageConfig):
    smooth: int = Field(0, ge=0, description="rounds of neighbour averaging of the vertex votes (each costs some fidelity)")
    scale: float = Field(1.0, gt=0, description="multiplies the votes")
    repair: bool = Field(True, description="repair the graph-cut labeling when no labels are given")


def field_from_labels(mesh, labels: np.ndarray, C: int = 6, smooth: int = 2) -> np.ndarray:
    """(N, C) vertex field whose argmax reproduces a per-face labeling (up to half an edge)."""
    import scipy.sparse as sp

    labels = np.asarray(labels, dtype=np.int64)
    votes = -np.ones((mesh.n_faces, C))
    votes[np.arange(mesh.n_faces), labels] = 1.0
    N = mesh.n_vertices
    w = np.repeat(mesh.face_areas, 3)
    P = sp.coo_matrix((w, (mesh.faces.ravel(), np.repeat(np.arange(mesh.n_faces), 3))),
                      shape=(N, mesh.n_faces)).tocsr()
    deg = np.asarray(P.sum(axis=1)).ravel()
    f = (P @ votes) / np.maximum(deg, 1e-300)[:, None]
    if smooth:
        e = mesh.edges
        A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(N, N)).tocsr() + sp.identity(N, format="csr")
        d = np.asarray(A.sum(axis=1)).ravel()
        for _ in range(smooth):
            f = (A @ f) / d[:, None]
    return f


class LabelsInit(Initializer):
    """Field from a per-face labeling: +1/-1 face votes averaged to vertices, then smoothed."""

    Config = LabelsInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        labels = extras.get("labels") if extras else None
        if labels is None or len(labels) != mesh.n_faces:
            from plugins.stages.graphcut import graphcut_labels

            labels = graphcut_labels(mesh)
            if self.config.repair:
                from plugins.stages.repair import repair_labels

                labels, _ = repair_labels(mesh, labels)
        C = pins.n_channels if pins is not None else 6
        f = self.config.scale * field_from_labels(mesh, labels, C, self.config.smooth)
        return self.impose(f, pins) if pins is not None else f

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
    smooth: int = Field(0, ge=0, le=100_000, description="rounds of neighbour averaging of the vertex votes (each costs some fidelity)")
    scale: float = Field(1.0, gt=0, description="multiplies the votes")
    repair: bool = Field(True, description="repair the graph-cut labeling when no labels are given")
    ties: bool = Field(False, description="+1 on every label a vertex touches, -1 elsewhere: exact ties on chart "
                       "boundaries (less tie_offset x the label's missing area share), so the argmax "
                       "boundary starts on the labeling's edges")
    tie_offset: float = Field(1e-3, ge=0, lt=1, description="ties: breaks exact ties; the start boundary lies "
                              "within about this fraction of an edge from the labeling's edges")
    feature_aware: bool = Field(False, description="smooth only across smooth edges (Evocube's weight "
                                "exp(-0.5((n_p.n_q - 1)/0.25)^2)) and keep the values of vertices on sharp "
                                "edges: staircases on curved regions round off, boundaries on sharp edges stay")


def field_from_labels(mesh, labels: np.ndarray, C: int = 6, smooth: int = 2, ties: bool = False,
                      tie_offset: float = 1e-3, feature_aware: bool = False) -> np.ndarray:
    """(N, C) vertex field whose argmax reproduces a per-face labeling.

    Votes averaged to vertices reproduce it up to half an edge; with ``ties`` every label a
    vertex touches gets +1, so the argmax boundary lies exactly on the labeling's edges.
    """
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
    if ties:
        # +1 on each label the vertex touches (mean vote above -1), less tie_offset times the
        # share of the vertex's area that label lacks: the boundary starts within about
        # tie_offset of an edge length from the labeling's edges, never in an exact tie
        share = (f + 1.0) / 2.0
        f = np.where(share > 1e-9, 1.0 - tie_offset * (1.0 - share), -1.0)
    if smooth:
        e = mesh.edges
        w = np.ones(len(e))
        fixed = np.zeros(N, dtype=bool)
        if feature_aware:
            w = feature_weights(mesh)
            sharp = w < 0.5
            fixed[e[sharp].ravel()] = True
        A = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                          shape=(N, N)).tocsr() + sp.identity(N, format="csr")
        d = np.asarray(A.sum(axis=1)).ravel()
        keep = f[fixed]
        for _ in range(smooth):
            f = (A @ f) / d[:, None]
            f[fixed] = keep
    return f


def feature_weights(mesh, sigma: float = 0.25) -> np.ndarray:
    """(E,) Evocube's neighbour weight (``graphcut.neighbour_weight``) of each edge's two faces,
    0 on open boundary edges."""
    from plugins.stages.graphcut import neighbour_weight

    w = neighbour_weight(mesh.edge_normal_cos, sigma)
    w[mesh.edge_faces[:, 1] < 0] = 0.0
    return w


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
        f = self.config.scale * field_from_labels(mesh, labels, C, self.config.smooth, self.config.ties,
                                                  self.config.tie_offset, self.config.feature_aware)
        return self.impose(f, pins) if pins is not None else f

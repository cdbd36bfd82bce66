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

from pydantic import Field

from relupipe.field.init import field_from_labels
from relupipe.stage import StageConfig

from relupipe.initializer import Initializer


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


class LabelsInit(Initializer):
    """Field from a per-face labeling: +1/-1 face votes averaged to vertices, then smoothed."""

    Config = LabelsInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        labels = extras.get("labels") if extras else None
        if labels is None or len(labels) != mesh.n_faces:
            from relupipe.polycube.graphcut import graphcut_labels

            labels = graphcut_labels(mesh)
            if self.config.repair:
                from relupipe.polycube.repair import repair_labels

                labels, _ = repair_labels(mesh, labels)
        C = pins.n_channels if pins is not None else 6
        f = self.config.scale * field_from_labels(mesh, labels, C, self.config.smooth, self.config.ties,
                                                  self.config.tie_offset, self.config.feature_aware)
        return self.impose(f, pins) if pins is not None else f

"""``label_pins``: one pinned vertex per channel, taken from a per-face labeling.

Shape extremes (the ``pins`` stage's ``pca`` / ``bbox`` methods) tie on symmetric shapes (a
cube's +X and +Y extremes can be the same corner vertex). When a labeling exists (graph cut,
repaired), a better pin for label ``c`` is the vertex deepest inside the largest chart of that
label: the vertex of that chart farthest (in edge hops) from the chart's border, so the pin
agrees with the labeling that initializes the field. A label absent from the labeling gets
the vertex whose normal is closest to its axis among vertices not yet used.

Writes ``state.pins`` (``+1`` on the own channel and on every other label the pin vertex
touches, ``-1`` elsewhere, channel names ``LABEL_NAMES``) and ``state.extras["channel_axes"]``
(the world label axes). A pin deep inside its chart touches only its own label (the thesis's
+1 / -1); a pin on a chart border (a chart without interior vertices, such as a cylinder cap
triangulated from its rim) then agrees with the labeling there, as the ``labels``
initializer's tie field does, instead of pushing the neighbouring labels' boundary off it.
"""

from __future__ import annotations

import numpy as np

from relupipe.field.pins import pins_from_labels
from relupipe.stage import Stage, StageConfig


class LabelPins(Stage):
    """Pin one vertex per label, deepest inside the label's largest chart of ``state.labels``."""

    Config = StageConfig
    reads = ("mesh", "labels")
    writes = ("pins", "extras", "metrics")

    def run(self, state) -> None:
        from relupipe.state import LABEL_AXES, LABEL_NAMES, Pins

        mesh, labels = state.require("mesh", "labels")
        labels = np.asarray(labels, dtype=np.int64)
        ids = pins_from_labels(mesh, labels)
        touches = np.zeros((mesh.n_vertices, 6), dtype=bool)
        touches[mesh.faces.ravel(), np.repeat(labels, 3)] = True
        values = np.where(touches[ids], 1.0, -1.0)
        values[np.arange(6), np.arange(6)] = 1.0
        state.pins = Pins(ids, values, LABEL_NAMES)
        state.extras["channel_axes"] = LABEL_AXES.copy()
        state.metrics["pins"] = {"method": "labels", "vertices": ids.tolist(),
                                 "on_chart_borders": int(np.count_nonzero(touches[ids].sum(axis=1) > 1))}

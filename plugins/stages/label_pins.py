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

from relupipe.polycube.charts import face_charts
from relupipe.stage import Stage, StageConfig


def pins_from_labels(mesh, labels: np.ndarray) -> np.ndarray:
    """(6,) vertex id per label: deepest vertex of the label's largest chart."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    from relupipe.state import LABEL_AXES

    labels = np.asarray(labels, dtype=np.int64)
    F, N, M = mesh.faces, mesh.n_vertices, mesh.n_faces
    chart, _ = face_charts(mesh, labels)
    area = np.bincount(chart, weights=mesh.face_areas)
    # vertex -> set of charts: a vertex is interior to chart k when all its faces are in k
    vc_min = np.full(N, np.iinfo(np.int64).max)
    vc_max = np.full(N, -1)
    np.minimum.at(vc_min, F.ravel(), np.repeat(chart, 3))
    np.maximum.at(vc_max, F.ravel(), np.repeat(chart, 3))
    interior = vc_min == vc_max
    e = mesh.edges
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(N, N)).tocsr()
    border = np.flatnonzero(~interior)
    depth = dijkstra(A, directed=False, indices=border, unweighted=True, min_only=True) if len(border) else np.zeros(N)
    vchart = np.where(interior, vc_min, -1)
    chart_label = np.zeros(chart.max() + 1, dtype=np.int64)
    chart_label[chart] = labels
    out = np.full(6, -1, dtype=np.int64)
    used = np.zeros(N, dtype=bool)
    for c in range(6):
        charts_c = np.flatnonzero(chart_label == c)
        if len(charts_c):
            best = charts_c[np.argmax(area[charts_c])]
            cand = np.flatnonzero((vchart == best) & ~used)
            if len(cand):
                out[c] = cand[np.argmax(depth[cand])]
        if out[c] < 0:  # label absent, or its chart has no interior vertex
            score = mesh.vertex_normals @ LABEL_AXES[c]
            score[used] = -np.inf
            out[c] = int(np.argmax(score))
        used[out[c]] = True
    return out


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

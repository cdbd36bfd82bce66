"""Make a per-face polycube labeling valid by local relabeling operators.

Works on ``state.labels`` (one label per face of ``state.mesh``), whatever produced them
(graph cut, the argmax of a field). The field can then be re-optimized from the repaired
labeling with the ``labels`` initializer.

Validity (as the field uses it: Evocube ``labeling_individual.h``, validity-first
``labeling_graph.cpp``), on face charts = connected same-label face sets:

* no boundary between opposite labels (+X next to -X);
* every chart has at least 4 neighbouring charts;
* every corner (a vertex where three or more charts meet) joins exactly three charts of
  three different axes (validity-first's XXYY valence-4 corners are not accepted here).

Operators, applied in rounds until valid (each round recomputes the chart graph, which is
a few vectorized numpy/scipy calls):

1. **Tiny charts** (area below ``tiny_area`` of the total) and **charts with fewer than 4
   neighbours** whose area is below ``max_merge_area``: the chart takes the label of one of
   its neighbours: the one whose axis fits its normals best (area-weighted n . axis), with
   the shared boundary length as a tie-breaker. Like validity-first's
   ``remove_surrounded_charts`` but for any small chart, not only fully surrounded ones.
2. **Opposite-label boundaries**: as validity-first's ``fix_an_invalid_boundary``, a strip
   of a new label orthogonal to both sides (the one closest to the faces' mean normal) is
   inserted along the boundary, on the side whose normals fit the new label better; its
   width is ``strip_rings`` face rings.
3. **Invalid corners**: as validity-first's fix for cone-like corners, the faces around the
   corner vertex take the label closest to the vertex normal (among the labels present
   around it when ``corner_keep_labels``).
4. Large charts with fewer than 4 neighbours (a band around a cylinder, say) are split: the
   faces of the chart whose second-best label fits nearly as well as its own
   (n . a2 > ``split_threshold`` (n . a1)) are relabeled to that second-best label.

``recut`` (for labels from the graph cut) also tries another way, and keeps whichever valid
labeling fits the normals better: the graph cut is re-run with growing data costs on the
labels of the invalid places until it is valid (``penalized_graphcut``), then the incoming
charts are put back one at a time where validity allows (``restore_charts``). Merging loses
whole thin parts (an octopus's tentacle strips); the re-cut relabels them as the graph cut
would, with their current labels made dearer.
"""

from __future__ import annotations

import numpy as np

from relupipe.mesh.graph import ring_grow, touching
from relupipe.polycube.charts import label_fidelity


# ---------------------------------------------------------------------------------------
# Chart graph of a per-face labeling


def same_label_components(mesh, same: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the faces joined by the ``mesh.face_adjacency`` pairs where
    ``same`` (K,) holds: their number and (M,) int64 component per face, numbered by their
    lowest face (scipy's ``connected_components``, whatever the graph's storage).

    The graph is the mesh's CSR of the pairs by first face and its transpose (by second face),
    both cached on the mesh, masked by ``same``; a row's kept pairs end where the running
    count of kept pairs stands at its end. They go to scipy's undirected traversal itself:
    ``connected_components`` would check and convert the matrix and build the transpose
    itself (0.72x the time per chart graph on the 1% knight, the same labels)."""
    M = mesh.n_faces
    rows, cols = mesh.face_adjacency_csr
    order_t, rows_t, cols_t = mesh.face_adjacency_csr_by_second
    kept = np.zeros(len(same) + 1, dtype=np.int32)
    keep = same[mesh.face_adjacency_order]
    np.cumsum(keep, out=kept[1:])
    indices, indptr = cols[keep], kept[rows]
    keep = same[order_t]
    np.cumsum(keep, out=kept[1:])
    indices_t, indptr_t = cols_t[keep], kept[rows_t]
    try:  # scipy's private traversal; a scipy without it, or with another signature: the public function
        from scipy.sparse.csgraph._traversal import _connected_components_undirected

        comp = np.empty(M, dtype=np.int32)
        n = _connected_components_undirected(indices, indptr, indices_t, indptr_t, comp)
    except (ImportError, TypeError, ValueError):
        import scipy.sparse as sp
        from scipy.sparse.csgraph import connected_components

        n, comp = connected_components(sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=(M, M)),
                                       directed=False)
    return int(n), comp.astype(np.int64)


class FaceChartGraph:
    """Charts, chart adjacency, corners and validity of a per-face labeling (numpy only).

    Attributes: ``chart`` (M,) chart id per face, ``n_charts``, ``chart_label``,
    ``chart_area``, ``pairs`` (K, 2) adjacent chart pairs (a < b) with ``pair_length``,
    ``n_neighbours`` per chart, ``corner_vertices`` (vertices where >= 3 charts meet),
    ``invalid_pairs`` (pairs with opposite labels), ``invalid_charts`` (fewer than 4
    neighbours), ``invalid_corners`` (vertex ids), ``valid``.
    """

    def __init__(self, mesh, labels: np.ndarray) -> None:
        labels = np.asarray(labels, dtype=np.int64).reshape(-1)
        self.labels = labels
        M = mesh.n_faces
        fa = mesh.face_adjacency
        same = labels[fa[:, 0]] == labels[fa[:, 1]]
        # charts: components of the same-label pairs (numbered by their lowest face)
        self.n_charts, self.chart = same_label_components(mesh, same)
        C = self.n_charts
        self.chart_label = np.zeros(C, dtype=np.int64)
        self.chart_label[self.chart] = labels
        self.chart_area = np.bincount(self.chart, weights=mesh.face_areas, minlength=C)
        self.chart_faces = np.bincount(self.chart, minlength=C)

        cut = ~same
        self.cut_face_pairs = fa[cut]  # face pairs across chart boundaries
        ca, cb = self.chart[self.cut_face_pairs[:, 0]], self.chart[self.cut_face_pairs[:, 1]]
        lengths = mesh.face_adjacency_lengths[cut]
        lo, hi = np.minimum(ca, cb), np.maximum(ca, cb)
        key = lo * C + hi
        ukey, inv = np.unique(key, return_inverse=True)
        self.pairs = np.stack([ukey // C, ukey % C], axis=1) if len(ukey) else np.zeros((0, 2), np.int64)
        self.pair_length = np.bincount(inv, weights=lengths, minlength=len(ukey))
        self.n_neighbours = np.bincount(self.pairs.ravel(), minlength=C)
        la = self.chart_label[self.pairs[:, 0]]
        lb = self.chart_label[self.pairs[:, 1]]
        self.invalid_pairs = self.pairs[(la ^ 1) == lb]

        # corners: vertices touched by >= 3 charts
        # (vertex, chart) pairs, unique, sorted by vertex (one int64 key: far faster than rows;
        # sort + mask: numpy 2's hashing np.unique takes 7x as long here, 2.8 ms on 17.6k faces)
        # only at vertices whose faces are not all of one chart (one is not in its first face's)
        inc_v, inc_f, offs = mesh.vertex_incidence
        inc_c = self.chart[inc_f]
        counts = (np.diff(offs) > 0).astype(np.int64)
        mixed = np.zeros(mesh.n_vertices, dtype=bool)
        if len(inc_c):
            first = inc_c[np.minimum(offs[:-1], len(inc_c) - 1)]
            mixed[inc_v[inc_c != first[inc_v]]] = True
        at = mixed[inc_v]
        key = np.sort(inc_v[at] * C + inc_c[at])
        key = key[np.concatenate([[True], key[1:] != key[:-1]])] if len(key) else key
        vc = np.stack([key // C, key % C], axis=1)
        mixed_counts = np.bincount(vc[:, 0], minlength=mesh.n_vertices)
        counts[mixed] = mixed_counts[mixed]
        self.vertex_chart_count = counts
        self.corner_vertices = np.flatnonzero(counts >= 3)
        three = np.flatnonzero(counts == 3)
        bad = np.flatnonzero(counts > 3)
        if len(three):
            # rows of vc are sorted by vertex: the rows of vertex v start at start[v]
            start = np.concatenate([[0], np.cumsum(mixed_counts)[:-1]])
            rows = start[three][:, None] + np.arange(3)[None, :]
            axes = np.sort(self.chart_label[vc[rows, 1]] // 2, axis=1)
            ok = (axes[:, 0] != axes[:, 1]) & (axes[:, 1] != axes[:, 2])
            bad = np.concatenate([bad, three[~ok]])
        self.invalid_corners = np.sort(bad)
        self.invalid_charts = np.flatnonzero(self.n_neighbours < 4)

    @property
    def valid(self) -> bool:
        return len(self.invalid_pairs) == 0 and len(self.invalid_charts) == 0 and len(self.invalid_corners) == 0

    def report(self) -> dict:
        return {
            "charts": int(self.n_charts),
            "invalid_boundaries": int(len(self.invalid_pairs)),
            "invalid_charts": int(len(self.invalid_charts)),
            "invalid_corners": int(len(self.invalid_corners)),
            "valid": bool(self.valid),
        }


class ChartGraphs:
    """The chart graphs of the last ``size`` labelings of one mesh, by their labels: a
    ``FaceChartGraph`` built once per labeling while it is among them (least recently used
    out). ``restore_charts`` repairs one trial labeling after another, and the repair of a
    trial often passes through labelings an earlier trial's did (the restored chart merged
    back: the labeling the trials start from): 472 of the 1006 chart graphs of the knight's
    three restores are of one of the 4 labelings before them. The graphs are shared, so
    nobody may change one."""

    def __init__(self, mesh, size: int = 8) -> None:
        from collections import OrderedDict

        self.mesh, self.size = mesh, int(size)
        self._graphs: "OrderedDict[bytes, FaceChartGraph]" = OrderedDict()

    def __call__(self, labels: np.ndarray) -> FaceChartGraph:
        labels = np.asarray(labels, dtype=np.int64).reshape(-1)
        key = labels.tobytes()
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._graphs[key] = FaceChartGraph(self.mesh, labels)
            if len(self._graphs) > self.size:
                self._graphs.popitem(last=False)
        else:
            self._graphs.move_to_end(key)
        return graph


def _faces_by_chart(graph: FaceChartGraph) -> np.ndarray:
    """Face ids sorted by chart, each chart's in face order: numpy's stable sort is a radix
    sort on 16-bit integers, 7x its merge sort of int64 ids (0.08 against 0.6 ms, 17.6k faces)."""
    small = graph.n_charts <= np.iinfo(np.int16).max
    return np.argsort(graph.chart.astype(np.int16) if small else graph.chart, kind="stable")


def _badness(graph: FaceChartGraph, lexicographic: bool = False):
    """Invalidity count; lexicographic: (opposite boundaries, bad charts, bad corners, charts)."""
    if lexicographic:
        return (len(graph.invalid_pairs), len(graph.invalid_charts), len(graph.invalid_corners), graph.n_charts)
    return int(len(graph.invalid_pairs) + len(graph.invalid_charts) + len(graph.invalid_corners))


def _fit(normals: np.ndarray, areas: np.ndarray, faces: np.ndarray, label: int) -> float:
    from relupipe.state import LABEL_AXES

    return float((areas[faces] * (normals[faces] @ LABEL_AXES[label])).sum())


# ---------------------------------------------------------------------------------------
# Operators



def graphcut_relabel(mesh, labels, graph: FaceChartGraph, *, tiny_area: float, max_merge_area: float,
                     rings: int = 2, **gc_options) -> tuple[np.ndarray, int]:
    """Re-run the graph cut on the invalid places only, their current labels forbidden.

    Invalid places: faces of small charts (below ``tiny_area``, or below ``max_merge_area``
    with fewer than 4 neighbours) and the faces on both sides of opposite-label boundaries.
    Each such face may not keep its label; faces farther than ``rings`` vertex rings from
    them are locked; one alpha-expansion over the mesh (Evocube's costs) relabels the rest,
    so the replacement labels trade normal fidelity against compactness as graph cut does.
    """
    from relupipe.polycube.graphcut import graphcut_labels

    total = float(mesh.face_areas.sum())
    frac = graph.chart_area / max(total, 1e-300)
    bad_chart = (frac < tiny_area) | ((graph.n_neighbours < 4) & (frac < max_merge_area))
    target = bad_chart[graph.chart]
    if len(graph.invalid_pairs):
        fp = graph.cut_face_pairs
        la, lb = labels[fp[:, 0]], labels[fp[:, 1]]
        opp = (la ^ 1) == lb
        target[fp[opp].ravel()] = True
    if not target.any():
        return labels, 0
    free = np.zeros(mesh.n_faces, dtype=bool)
    free[ring_grow(mesh, np.flatnonzero(target), np.ones(mesh.n_faces, dtype=bool), rings + 1)] = True
    locked = np.where(free, -1, labels)
    forbidden = np.where(target, labels, -1)
    new = graphcut_labels(mesh, locked=locked, forbidden=forbidden, init_labels=labels, **gc_options)
    return new, int(np.count_nonzero(bad_chart)) + int(len(graph.invalid_pairs))


def relabel_small_charts(mesh, labels, graph: FaceChartGraph, *, tiny_area: float, max_merge_area: float,
                         min_faces: int = 0, only_invalid: bool = False) -> tuple[np.ndarray, int]:
    """Give tiny charts and small charts with < 4 neighbours the best-fitting neighbour label.

    Charts are processed from the smallest; a chart whose neighbour was already changed this
    round is left for the next round. ``only_invalid``: only charts with < 4 neighbours (tiny
    valid charts stay, for when merging them too makes things worse).
    """
    total = float(mesh.face_areas.sum())
    frac = graph.chart_area / max(total, 1e-300)
    small = (frac < tiny_area) | (graph.chart_faces < min_faces) | (
        (graph.n_neighbours < 4) & (frac < max_merge_area))
    if only_invalid:
        small &= graph.n_neighbours < 4
    cands = np.flatnonzero(small)
    if len(cands) == 0:
        return labels, 0
    cands = cands[np.argsort(graph.chart_area[cands], kind="stable")]
    normals, areas = mesh.face_normals, mesh.face_areas
    order = _faces_by_chart(graph)
    starts = np.concatenate([[0], np.cumsum(graph.chart_faces)])
    changed = np.zeros(graph.n_charts, dtype=bool)
    new = labels.copy()
    n = 0
    for c in cands:
        rows = (graph.pairs[:, 0] == c) | (graph.pairs[:, 1] == c)
        nb = np.where(graph.pairs[rows, 0] == c, graph.pairs[rows, 1], graph.pairs[rows, 0])
        if len(nb) == 0 or changed[nb].any():
            continue  # a neighbour changed this round: decide on a fresh chart graph
        faces = order[starts[c]:starts[c + 1]]
        length = graph.pair_length[rows]
        nb_labels = graph.chart_label[nb]
        options = np.unique(nb_labels)
        # a label whose opposite is also around would create an opposite-label boundary
        safe = options[~np.isin(options ^ 1, nb_labels)]
        best, best_score = None, -np.inf
        for lab in (safe if len(safe) else options):
            score = _fit(normals, areas, faces, int(lab)) + 1e-6 * length[nb_labels == lab].sum()
            if score > best_score:
                best, best_score = int(lab), score
        new[faces] = best
        changed[c] = True
        n += 1
    return new, n


def fix_opposite_boundaries(mesh, labels, graph: FaceChartGraph, *, strip_rings: int = 1) -> tuple[np.ndarray, int]:
    """Insert a strip of an orthogonal label along each boundary between opposite labels."""
    from relupipe.state import LABEL_AXES

    if len(graph.invalid_pairs) == 0:
        return labels, 0
    normals, areas = mesh.face_normals, mesh.face_areas
    fp = graph.cut_face_pairs
    ca, cb = graph.chart[fp[:, 0]], graph.chart[fp[:, 1]]
    new = labels.copy()
    touched = np.zeros(graph.n_charts, dtype=bool)
    n = 0
    for a, b in graph.invalid_pairs:
        if touched[a] or touched[b]:
            continue
        rows = ((ca == a) & (cb == b)) | ((ca == b) & (cb == a))
        side_faces = {a: np.unique(np.where(ca[rows] == a, fp[rows, 0], fp[rows, 1])),
                      b: np.unique(np.where(ca[rows] == b, fp[rows, 0], fp[rows, 1]))}
        both = np.concatenate([side_faces[a], side_faces[b]])
        mean_n = (areas[both, None] * normals[both]).sum(0)
        la = int(graph.chart_label[a])
        cand = np.array([lab for lab in range(6) if lab // 2 != la // 2])
        new_label = int(cand[np.argmax(LABEL_AXES[cand] @ mean_n)])
        best_side, best_faces, best_score = None, None, -np.inf
        for side in (a, b):
            # faces of that side sharing a vertex with the boundary (validity-first's distance 0 or 1),
            # so that the strip is edge-connected, then ``strip_rings - 1`` more vertex rings
            grown = ring_grow(mesh, side_faces[side], graph.chart == side, strip_rings + 1)
            score = float((areas[grown] * (normals[grown] @ LABEL_AXES[new_label])).sum() / max(areas[grown].sum(), 1e-300))
            if score > best_score:
                best_side, best_faces, best_score = side, grown, score
        new[best_faces] = new_label
        touched[[a, b]] = True
        n += 1
    return new, n


def fix_corners(mesh, labels, graph: FaceChartGraph, *, keep_labels: bool = True) -> tuple[np.ndarray, int]:
    """Relabel the one-ring of every invalid corner by the label closest to its vertex normal."""
    from relupipe.state import LABEL_AXES

    corners = graph.invalid_corners
    if len(corners) == 0:
        return labels, 0
    F = mesh.faces
    new = labels.copy()
    vn = mesh.vertex_normals[corners] @ LABEL_AXES.T  # (K, 6)
    mark = np.full(mesh.n_vertices, -1, dtype=np.int64)
    mark[corners] = np.arange(len(corners))
    inc = mark[F]  # (M, 3) corner index of each face corner, -1 if none
    fi, ki = np.nonzero(inc >= 0)
    ci = inc[fi, ki]
    if keep_labels:
        present = np.zeros((len(corners), 6), dtype=bool)
        present[ci, labels[fi]] = True
        vn = np.where(present, vn, -np.inf)
    target = np.argmax(vn, axis=1)
    new[fi] = target[ci]  # a face touching two corners takes one of them: fine for a repair step
    return new, len(corners)


def split_large_charts(mesh, labels, graph: FaceChartGraph, *, threshold: float) -> tuple[np.ndarray, int]:
    """Split charts with < 4 neighbours: faces whose second-best label nearly fits take it."""
    from relupipe.state import LABEL_AXES

    bad = graph.invalid_charts
    if len(bad) == 0:
        return labels, 0
    dots = mesh.face_normals @ LABEL_AXES.T
    own = np.take_along_axis(dots, labels[:, None], axis=1)[:, 0]
    masked = dots.copy()
    masked[np.arange(len(labels)), labels] = -np.inf
    masked[np.arange(len(labels)), labels ^ 1] = -np.inf
    second = np.argmax(masked, axis=1)
    sdot = masked[np.arange(len(labels)), second]
    in_bad = np.isin(graph.chart, bad)
    pick = in_bad & (sdot > threshold * own)
    new = labels.copy()
    new[pick] = second[pick]
    return new, int(np.count_nonzero(pick))


def repair_labels(mesh, labels, *, max_rounds: int = 100, tiny_area: float = 0.002, max_merge_area: float = 0.05,
                  min_faces: int = 0, strip_rings: int = 1, corner_keep_labels: bool = True,
                  split_threshold: float | None = None, merge_always: bool = False,
                  graphcut_rings: int = 2, use_graphcut: bool = False,
                  lexicographic: bool = False, graphcut_backend: str = "maxflow",
                  graphs: ChartGraphs | None = None) -> tuple[np.ndarray, dict]:
    """Apply the repair operators in rounds until the labeling is valid or nothing changes.
    ``graphcut_backend``: the graph cut's max-flow (``relupipe.polycube.graphcut.BACKENDS``).
    ``graphs``: optional ``ChartGraphs`` of ``mesh`` the chart graphs come from (the same graphs).

    Returns the repaired labels and a report (validity before/after, operator counts, rounds).
    """
    labels = np.asarray(labels, dtype=np.int64).copy()
    graph_of = graphs if graphs is not None else (lambda lab: FaceChartGraph(mesh, lab))
    graph = graph_of(labels)
    before = graph.report()
    ops = {"graphcut": 0, "small_charts": 0, "opposite_boundaries": 0, "corners": 0, "splits": 0}
    rounds = 0
    seen = {labels.tobytes()}
    for rounds in range(1, max_rounds + 1):
        if graph.valid:
            rounds -= 1
            break
        steps = (
            ("graphcut", lambda g, l: graphcut_relabel(mesh, l, g, tiny_area=tiny_area, max_merge_area=max_merge_area,
                                                       rings=graphcut_rings, backend=graphcut_backend)),
            ("small_charts", lambda g, l: relabel_small_charts(mesh, l, g, tiny_area=tiny_area,
                                                               max_merge_area=max_merge_area, min_faces=min_faces)),
            ("small_charts", lambda g, l: relabel_small_charts(mesh, l, g, tiny_area=tiny_area,
                                                               max_merge_area=max_merge_area, min_faces=min_faces,
                                                               only_invalid=True)),
            ("opposite_boundaries", lambda g, l: fix_opposite_boundaries(mesh, l, g, strip_rings=strip_rings)),
            ("corners", lambda g, l: fix_corners(mesh, l, g, keep_labels=corner_keep_labels)),
            ("splits", lambda g, l: split_large_charts(mesh, l, g, threshold=split_threshold)),
        )
        changed = False
        score = _badness(graph, lexicographic)
        for name, op in steps:
            if (name == "splits" and split_threshold is None) or (name == "graphcut" and not use_graphcut):
                continue
            new, count = op(graph, labels)
            if not count or np.array_equal(new, labels):
                continue
            new_graph = graph_of(new)
            # accept a step that lowers the invalidity count, or keeps it while removing charts
            # (merges make progress the count does not always show)
            merges = name == "small_charts" and merge_always
            new_score = _badness(new_graph, lexicographic)
            if merges or new_score < score or (
                    not lexicographic and new_score == score and new_graph.n_charts < graph.n_charts):
                ops[name] += count
                labels, graph = new, new_graph
                changed = True
                break  # one operator per round, on a fresh chart graph
        key = labels.tobytes()
        if not changed or key in seen:  # nothing to do, or a cycle
            break
        seen.add(key)
    after = graph.report()
    return labels, {"before": before, "after": after, "operators": ops, "rounds": rounds}


#: about the most restore_charts has added to a penalized re-cut's fidelity (octopus: 0.017)
RESTORE_GAIN = 0.02


def penalized_graphcut(mesh, labels, *, step: float = 0.02, iterations: int = 1000, corner_weight: float = 0.5,
                       growth: float = 0.03, stop_below: float | None = None, patience: int = 30,
                       rings: int | None = 6, **gc_options) -> tuple[np.ndarray, dict]:
    """Re-run the graph cut with growing data costs on the labels that make ``labels`` invalid.

    Before each alpha-expansion (started from the current labels) the invalid places get
    ``step`` (in units of the data cost, whose range is the graph cut's ``fidelity``, 3) more
    cost for the label they carry: every face of a chart with < 4 neighbours, the faces on
    both sides of an opposite-label boundary, and (times ``corner_weight``) the faces around an
    invalid corner; the step grows by ``growth`` per iteration. Like a Lagrangian relaxation
    of the validity constraints: the graph cut itself chooses the replacement labels, trading
    normal fidelity against compactness, and the rest of the labeling stays as it was
    (octopus, 1% remesh: valid at fidelity 0.786, against 0.61 for merging the invalid charts
    into their neighbours). Stops at the first valid labeling, after ``iterations``, when the
    fidelity falls below ``stop_below``, or when the invalidity count (boundaries + charts +
    corners) has not reached a new low for ``patience`` iterations. Returns the last labels
    and a report.

    Each solve frees only the faces within ``rings`` vertex rings of a face that carries a
    penalty (None: every face); the rest keep their labels, which the costs there give anyway.
    On the shared meshes' 18 re-cuts, 6 rings gave the same validity and fidelity to 1e-5 as
    the whole mesh; the re-cut took 0.44x the CPU seconds on the subdivided knight (70% of the
    faces free) and 0.35x on 7-connected.
    """
    from relupipe.polycube.graphcut import GraphCut

    F = mesh.faces
    labels = np.asarray(labels, dtype=np.int64)
    with GraphCut(mesh, init_labels=labels, **gc_options) as problem:  # each solve starts from the last
        penalty = np.zeros((mesh.n_faces, 6))
        rows = np.arange(mesh.n_faces)
        penalized = np.zeros(mesh.n_faces, dtype=bool)
        free = np.zeros(mesh.n_faces, dtype=bool)
        everywhere = np.ones(mesh.n_faces, dtype=bool)
        it, stopped, lowest, since = 0, None, None, 0
        for it in range(iterations + 1):
            graph = FaceChartGraph(mesh, labels)
            if graph.valid or it == iterations:
                break
            if stop_below is not None and it and label_fidelity(mesh, labels) < stop_below:
                stopped = "fidelity"
                break
            count = _badness(graph)
            lowest, since = (count, 0) if lowest is None or count < lowest else (lowest, since + 1)
            if since >= patience:
                stopped = "no progress"
                break
            s = step * (1.0 + growth * it)
            weight = np.zeros(mesh.n_faces)
            bad = np.zeros(graph.n_charts, dtype=bool)
            bad[graph.invalid_charts] = True
            weight[bad[graph.chart]] = s
            fp = graph.cut_face_pairs
            opp = (labels[fp[:, 0]] ^ 1) == labels[fp[:, 1]]
            weight[fp[opp].ravel()] += s
            if len(graph.invalid_corners):
                at = np.zeros(mesh.n_vertices, dtype=bool)
                at[graph.invalid_corners] = True
                weight[touching(F, at)] += s * corner_weight
            penalty[rows, labels] += weight
            if rings is not None:  # the rings of the faces penalized so far, grown from the new ones
                new = np.flatnonzero((weight > 0) & ~penalized)
                penalized[new] = True
                free[ring_grow(mesh, new, everywhere, rings)] = True
            labels = problem.solve(penalty, free=free if rings is not None else None)
    return labels, {"iterations": int(it), "stopped": stopped, **graph.report()}


def restore_charts(mesh, labels, reference, *, passes: int = 2, merge_area: float = 0.002,
                   min_gain: float = 1e-4) -> tuple[np.ndarray, int]:
    """Put charts of ``reference`` (an invalid labeling that fits the normals better) back.

    A valid ``labels`` is changed one reference chart at a time, from the one whose faces lost
    the most normal fidelity: the chart's faces take their reference labels, the small charts
    this leaves are repaired (``max_merge_area`` ``merge_area``; 0.002 merges only the tiny
    ones, which the repair merges anyway: octopus 0.786 -> 0.803, against 0.796 at 0.005), and
    the change is kept when the labeling stays valid and its fidelity grows. Returns the labels
    and the charts kept.
    """
    from relupipe.state import LABEL_AXES

    areas = mesh.face_areas
    total = max(float(areas.sum()), 1e-300)
    dots = mesh.face_normals @ LABEL_AXES.T
    rows = np.arange(mesh.n_faces)
    ref = FaceChartGraph(mesh, reference)
    order = _faces_by_chart(ref)
    starts = np.concatenate([[0], np.cumsum(ref.chart_faces)])
    current, score, kept = labels.copy(), label_fidelity(mesh, labels), 0
    graphs = ChartGraphs(mesh)  # the trials' repairs pass through the same labelings
    for _ in range(passes):
        lost = np.bincount(ref.chart, weights=areas * (dots[rows, reference] - dots[rows, current]),
                           minlength=ref.n_charts) / total
        n = 0
        for c in np.argsort(-lost, kind="stable"):
            if lost[c] < min_gain:
                break
            trial = current.copy()
            faces = order[starts[c]:starts[c + 1]]
            trial[faces] = reference[faces]
            # repair_labels returns a valid labeling unchanged after one chart graph
            trial, report = repair_labels(mesh, trial, max_merge_area=merge_area, graphs=graphs)
            if not report["after"]["valid"]:
                continue
            s = label_fidelity(mesh, trial)
            if s > score + 1e-9:
                current, score = trial, s
                n += 1
        kept += n
        if not n:
            break
    return current, kept


def repair_with_schedule(mesh, labels, merge_areas=(0.01, 0.02, 0.05), **options) -> tuple[np.ndarray, dict]:
    """``repair_labels`` with each ``max_merge_area`` in turn; the first valid result wins.

    Small merge areas keep fidelity (knight: 0.835 at 0.01 against 0.68 at 0.05) but leave
    some shapes invalid; trying them from the smallest costs a few sub-second repairs. Before
    a larger area is tried, the charts still invalid are relabeled by graph cut with their own
    label forbidden and the repair is run again (octopus: valid at 0.02 with fidelity 0.69,
    instead of 0.64 at 0.05). When none is valid, the least invalid result is returned.
    """
    best = None
    for k, area in enumerate(merge_areas):
        new, report = repair_labels(mesh, labels, max_merge_area=float(area), **options)
        if not report["after"]["valid"] and report["after"]["invalid_charts"]:
            # charts too large to merge at this area: relabel them by graph cut with their own
            # label forbidden (validity-first's remove_invalid_charts), then repair again
            graph = FaceChartGraph(mesh, new)
            relabeled, n = graphcut_relabel(mesh, new, graph, tiny_area=0.0, max_merge_area=1.0, rings=0,
                                            backend=options.get("graphcut_backend", "maxflow"))
            if n:
                again, rep2 = repair_labels(mesh, relabeled, max_merge_area=float(area), **options)
                if rep2["after"]["valid"]:
                    for op, count in report["operators"].items():
                        rep2["operators"][op] += count
                    rep2["operators"]["graphcut"] += n
                    rep2.update(before=report["before"], rounds=report["rounds"] + 1 + rep2["rounds"])
                    new, report = again, rep2
        report["max_merge_area"] = float(area)
        report["tries"] = k + 1
        a = report["after"]
        bad = a["invalid_boundaries"] + a["invalid_charts"] + a["invalid_corners"]
        if best is None or bad < best[0]:
            best = (bad, new, report)
        if a["valid"]:
            break
    return best[1], best[2]


def recut_labels(mesh, labels, repaired, report, *, graphcut_backend: str = "maxflow"):
    """The penalized re-cut of ``labels`` instead of ``repaired`` (and ``report``, the repair's,
    updated) when it is valid and fits the normals better."""
    if report["before"]["valid"]:
        return repaired, report
    fit = label_fidelity(mesh, repaired) if report["after"]["valid"] else None
    # restore_charts adds at most about RESTORE_GAIN: a re-cut further below cannot win
    cut, recut = penalized_graphcut(mesh, labels, stop_below=None if fit is None else fit - RESTORE_GAIN,
                                    backend=graphcut_backend)
    if recut["valid"]:
        cut, recut["restored_charts"] = restore_charts(mesh, cut, labels)
        recut["fidelity"] = label_fidelity(mesh, cut)
    report["recut"] = recut
    if recut["valid"] and (fit is None or recut["fidelity"] > fit):
        report["after"] = FaceChartGraph(mesh, cut).report()
        report["kept"] = "recut"
        return cut, report
    return repaired, report

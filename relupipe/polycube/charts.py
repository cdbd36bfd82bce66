"""Chart graph and polycube validity of any per-face labeling.

``chart_graph(mesh, labels)`` works on any triangle mesh with one label per face (the cut mesh
of the ``boundaries`` stage, or a plain face labeling from graph cut or any other labeler):

* **charts**: connected components of same-label faces (through shared edges);
* **boundaries**: maximal chains of mesh edges between the same two charts, split at corners,
  ordered into polylines (closed when a boundary has no corner);
* **corners**: vertices with at least three incident boundary edges (validity-first's
  ``valence >= 3``);
* **validity**: boundaries between opposite labels, charts with fewer than 4 neighbouring
  charts, and invalid corners.

Corner rules (``corner_rule``):

``"validity_first"`` (default)
    validity-first's ``Corner::compute_validity`` without its opposite-label masking: every
    boundary edge at the corner gets the axis its two labels leave free (+X|+Y -> Z); a corner
    touching a boundary between opposite labels is invalid; boundaries of a single axis are
    invalid; otherwise the per-axis counts must be all even or all odd. It accepts the
    valence-3 XYZ corner and the valence-4 ``XXYY`` corner of a polycube's concave edge
    meeting a convex one; it rejects valence-4 ``XYZX``.
``"strict"``
    exactly three boundary edges of three different axes (three charts of three axes).

The Evocube count (``evocube_invalid_corners``: corners where more than 3 boundaries end) is
reported beside them. Everything is vectorized numpy/scipy; no loop runs over faces or edges.

Example
-------
>>> g = chart_graph(mesh, labels)
>>> g.n_charts, len(g.boundaries), g.n_corners, g.valid
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relupipe.state import LABEL_NAMES

CORNER_RULES = ("validity_first", "strict")


@dataclass
class Boundaries:
    """Boundary polylines, one per boundary component between two charts.

    Polyline ``b`` visits mesh vertices ``vertices[offsets[b]:offsets[b + 1]]`` (positions in
    ``points``, same rows); a closed polyline does not repeat its first vertex.
    """

    vertices: np.ndarray  # (P,) int: vertex ids in the mesh the graph was built on
    points: np.ndarray  # (P, 3) float: their positions
    offsets: np.ndarray  # (B + 1,) int
    charts: np.ndarray  # (B, 2) int: (left chart, right chart), left < right
    labels: np.ndarray  # (B, 2) int: labels of those charts
    axis: np.ndarray  # (B,) int: axis the boundary runs along (0 X, 1 Y, 2 Z), -1 between opposite labels
    closed: np.ndarray  # (B,) bool
    edges: np.ndarray  # (S, 2) int: every boundary segment (mesh vertex ids)
    edge_boundary: np.ndarray  # (S,) int: boundary id of each segment
    corners: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (Q,) corner vertex ids
    corner_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (Q, 3): triple points & co

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def polyline(self, b: int) -> np.ndarray:
        """(n, 3) points of boundary ``b`` (first point repeated at the end when closed)."""
        p = self.points[self.offsets[b]:self.offsets[b + 1]]
        return np.concatenate([p, p[:1]]) if self.closed[b] else p

    def polyline_vertices(self, b: int) -> np.ndarray:
        v = self.vertices[self.offsets[b]:self.offsets[b + 1]]
        return np.concatenate([v, v[:1]]) if self.closed[b] else v

    @property
    def polylines(self) -> list[np.ndarray]:
        """Every boundary as an (n, 3) point array (closed ones repeat their first point)."""
        return [self.polyline(b) for b in range(len(self))]

    @property
    def boundary_of_point(self) -> np.ndarray:
        return np.repeat(np.arange(len(self)), np.diff(self.offsets))

    def to_json(self) -> dict[str, Any]:
        return {
            "count": len(self),
            "corners": self.corners.tolist(),
            "corner_points": self.corner_points.tolist(),
            "boundaries": [
                {
                    "id": b,
                    "charts": [int(c) for c in self.charts[b]],
                    "labels": [LABEL_NAMES[int(l)] for l in self.labels[b]],
                    "label_ids": [int(l) for l in self.labels[b]],
                    "axis": "XYZ"[int(self.axis[b])] if self.axis[b] >= 0 else None,
                    "closed": bool(self.closed[b]),
                    "vertices": self.vertices[self.offsets[b]:self.offsets[b + 1]].tolist(),
                    "points": self.points[self.offsets[b]:self.offsets[b + 1]].tolist(),
                }
                for b in range(len(self))
            ],
        }


@dataclass
class ChartGraph:
    """Charts, boundaries, corners and validity of a face labeling (see module docstring)."""

    face_chart: np.ndarray  # (M,) chart id of every face
    chart_label: np.ndarray  # (K,) label of every chart
    chart_area: np.ndarray  # (K,)
    chart_faces: np.ndarray  # (K,) number of faces
    chart_neighbors: list[np.ndarray]  # K sorted arrays of neighbouring chart ids
    adjacency: np.ndarray  # (A, 2) adjacent chart pairs (i < j)
    boundaries: Boundaries
    corner_vertices: np.ndarray  # (Q,) vertex ids
    corner_valence: np.ndarray  # (Q,) boundary edges at the corner
    corner_axis_counts: np.ndarray  # (Q, 4): boundary edges of axis X, Y, Z, and opposite-label ones
    corner_charts: list[np.ndarray]  # Q sorted arrays of chart ids around the corner
    corner_valid: np.ndarray  # (Q,) bool under ``corner_rule``
    corner_rule: str = "validity_first"
    validity: dict[str, Any] = field(default_factory=dict)

    @property
    def n_charts(self) -> int:
        return len(self.chart_label)

    @property
    def n_corners(self) -> int:
        return len(self.corner_vertices)

    @property
    def valid(self) -> bool:
        return bool(self.validity.get("valid", False))

    def to_json(self, mesh=None) -> dict[str, Any]:
        """charts.json content; corner positions when ``mesh`` is given."""
        charts = [
            {
                "id": k,
                "label": LABEL_NAMES[int(self.chart_label[k])],
                "label_id": int(self.chart_label[k]),
                "area": float(self.chart_area[k]),
                "faces": int(self.chart_faces[k]),
                "neighbors": self.chart_neighbors[k].tolist(),
                "valid": bool(len(self.chart_neighbors[k]) >= 4),
            }
            for k in range(self.n_charts)
        ]
        corners = []
        for q in range(self.n_corners):
            c = {
                "id": q,
                "vertex": int(self.corner_vertices[q]),
                "valence": int(self.corner_valence[q]),
                "charts": self.corner_charts[q].tolist(),
                "labels": [LABEL_NAMES[int(self.chart_label[k])] for k in self.corner_charts[q]],
                "valid": bool(self.corner_valid[q]),
            }
            if mesh is not None:
                c["point"] = mesh.vertices[self.corner_vertices[q]].tolist()
            corners.append(c)
        b = self.boundaries
        boundaries = [
            {
                "id": i,
                "charts": b.charts[i].tolist(),
                "labels": [LABEL_NAMES[int(l)] for l in b.labels[i]],
                "axis": "XYZ"[int(b.axis[i])] if b.axis[i] >= 0 else None,
                "closed": bool(b.closed[i]),
                "n_points": int(b.offsets[i + 1] - b.offsets[i]),
                "valid": bool(b.axis[i] >= 0),
            }
            for i in range(len(b))
        ]
        return {
            "corner_rule": self.corner_rule,
            "validity": self.validity,
            "charts": charts,
            "boundaries": boundaries,
            "corners": corners,
        }


def label_axis(labels) -> np.ndarray:
    """Axis (0 X, 1 Y, 2 Z) of each label."""
    return np.asarray(labels, dtype=np.int64) // 2


def face_charts(mesh, labels) -> tuple[np.ndarray, int]:
    """(M,) chart id of each face (connected same-label faces through edges) and the count.

    Chart ids are numbered by their lowest face index, so they are deterministic.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    labels = np.asarray(labels, dtype=np.int64)
    m = mesh.n_faces
    adj = mesh.face_adjacency
    same = adj[labels[adj[:, 0]] == labels[adj[:, 1]]]
    g = coo_matrix((np.ones(len(same)), (same[:, 0], same[:, 1])), shape=(m, m))
    n, comp = connected_components(g, directed=False)
    # renumber by first face so ids do not depend on scipy's traversal order
    first = np.full(n, m, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(m))
    order = np.argsort(first, kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    return rank[comp], n


def _list_rank(pred: np.ndarray) -> np.ndarray:
    """Distance of every node to the head of its chain (pointer doubling); ``pred`` -1 at heads."""
    r = (pred >= 0).astype(np.int64)
    p = pred.copy()
    while np.any(p >= 0):
        has = p >= 0
        r_new = r.copy()
        r_new[has] += r[p[has]]
        p_new = p.copy()
        p_new[has] = p[p[has]]
        r, p = r_new, p_new
    return r


def _split_ragged(keys: np.ndarray, values: np.ndarray, n: int) -> list[np.ndarray]:
    """Group ``values`` by ``keys`` in 0..n-1 into n sorted unique arrays."""
    if len(keys) == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(n)]
    pairs = np.unique(np.stack([keys, values], axis=1), axis=0)
    cuts = np.searchsorted(pairs[:, 0], np.arange(n + 1))
    return [pairs[cuts[i]:cuts[i + 1], 1] for i in range(n)]


def corner_validity(axis_counts: np.ndarray, rule: str = "validity_first") -> np.ndarray:
    """Validity of corners from their (Q, 4) counts of X, Y, Z and opposite-label boundary edges."""
    c = np.asarray(axis_counts, dtype=np.int64).reshape(-1, 4)
    xyz, opp = c[:, :3], c[:, 3]
    if rule == "strict":
        return (opp == 0) & np.all(xyz == 1, axis=1)
    if rule != "validity_first":
        raise ValueError(f"unknown corner rule {rule!r} (known: {', '.join(CORNER_RULES)})")
    nonzero = np.count_nonzero(xyz, axis=1)
    total = xyz.sum(axis=1)
    single_axis_ok = (nonzero == 1) & (total == 2)
    parity = xyz % 2
    parity_ok = np.all(parity == 0, axis=1) | np.all(parity == 1, axis=1)
    return (opp == 0) & ((nonzero == 0) | single_axis_ok | ((nonzero >= 2) & parity_ok))


def chart_graph(mesh, labels, corner_rule: str = "validity_first") -> ChartGraph:
    """Charts, boundaries, corners and validity of the face labeling ``labels`` of ``mesh``.

    Parameters
    ----------
    mesh : relupipe.mesh.Mesh
        Any triangle mesh (closed or not; non-manifold edges keep their first two faces).
    labels : (M,) int array
        One polycube label 0..5 per face (``relupipe.state.LABEL_NAMES``).
    corner_rule : {"validity_first", "strict"}
        Which corners count as valid (module docstring).

    Returns
    -------
    ChartGraph
        ``validity`` holds ``invalid_boundaries`` (between opposite labels),
        ``invalid_charts`` (fewer than 4 neighbouring charts), ``invalid_corners``
        (under ``corner_rule``), ``invalid_corners_strict``, ``evocube_invalid_corners``
        (corners with more than 3 boundary edges), ``evocube_invalid_charts_score``
        (sum of 4 - #neighbours), and ``valid`` (no invalid boundary, chart or corner).
    """
    if corner_rule not in CORNER_RULES:
        raise ValueError(f"unknown corner rule {corner_rule!r} (known: {', '.join(CORNER_RULES)})")
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if len(labels) != mesh.n_faces:
        raise ValueError(f"{len(labels)} labels for {mesh.n_faces} faces")
    face_chart, k = face_charts(mesh, labels)
    chart_label = np.zeros(k, dtype=np.int64)
    chart_label[face_chart] = labels
    chart_area = np.bincount(face_chart, weights=mesh.face_areas, minlength=k)
    chart_faces = np.bincount(face_chart, minlength=k)

    # --- boundary edges, oriented with the lower chart on their left ----------------------
    edges, ef, fe, faces = mesh.edges, mesh.edge_faces, mesh.face_edges, mesh.faces
    inner = ef[:, 1] >= 0
    c0 = np.where(inner, face_chart[ef[:, 0]], -1)
    c1 = np.where(inner, face_chart[np.maximum(ef[:, 1], 0)], -1)
    bnd = np.flatnonzero(inner & (c0 != c1))
    left_face = np.where(c0[bnd] < c1[bnd], ef[bnd, 0], ef[bnd, 1])
    cl = np.minimum(c0[bnd], c1[bnd])
    cr = np.maximum(c0[bnd], c1[bnd])
    slot = np.argmax(fe[left_face] == bnd[:, None], axis=1)
    start = faces[left_face, slot]
    end = faces[left_face, (slot + 1) % 3]
    nb = len(bnd)
    n_v = mesh.n_vertices
    lab_l, lab_r = chart_label[cl], chart_label[cr]
    ax_l, ax_r = label_axis(lab_l), label_axis(lab_r)
    edge_axis = np.where(ax_l == ax_r, -1, 3 - ax_l - ax_r)

    # --- corners: vertices with >= 3 boundary edges ----------------------------------------
    valence = np.bincount(np.concatenate([start, end]), minlength=n_v)
    is_corner = valence >= 3
    corner_vertices = np.flatnonzero(is_corner)
    corner_index = np.full(n_v, -1, dtype=np.int64)
    corner_index[corner_vertices] = np.arange(len(corner_vertices))
    q = len(corner_vertices)
    ends = np.concatenate([start, end])
    ax2 = np.concatenate([edge_axis, edge_axis])
    at = corner_index[ends] >= 0
    slot_ax = np.where(ax2[at] < 0, 3, ax2[at])
    axis_counts = np.bincount(corner_index[ends[at]] * 4 + slot_ax, minlength=4 * q).reshape(q, 4)
    corner_valid = corner_validity(axis_counts, corner_rule)
    strict_valid = corner_validity(axis_counts, "strict")
    fv = faces.ravel()
    fc = np.repeat(face_chart, 3)
    sel = corner_index[fv] >= 0
    corner_charts = _split_ragged(corner_index[fv[sel]], fc[sel], q)

    # --- chain boundary edges into polylines (successor = next edge of the same chart pair) --
    pair = cl * k + cr
    key_start = pair * n_v + start
    order = np.argsort(key_start, kind="stable")
    sorted_keys = key_start[order]
    key_end = pair * n_v + end
    pos = np.searchsorted(sorted_keys, key_end)
    pos_c = np.minimum(pos, max(nb - 1, 0))
    found = (pos < nb) & (sorted_keys[pos_c] == key_end) if nb else np.zeros(0, bool)
    succ = np.where(found & ~is_corner[end], order[pos_c] if nb else pos_c, -1)
    pred = np.full(nb, -1, dtype=np.int64)
    has = succ >= 0
    pred[succ[has]] = np.flatnonzero(has)
    succ[has] = np.where(pred[succ[has]] == np.flatnonzero(has), succ[has], -1)
    pred = np.full(nb, -1, dtype=np.int64)
    has = succ >= 0
    pred[succ[has]] = np.flatnonzero(has)
    if nb:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        src = np.flatnonzero(has)
        g = coo_matrix((np.ones(len(src)), (src, succ[has])), shape=(nb, nb))
        n_comp, comp = connected_components(g, directed=False)
        heads = np.bincount(comp[pred < 0], minlength=n_comp)
        cyclic = heads == 0
        first_edge = np.full(n_comp, nb, dtype=np.int64)
        np.minimum.at(first_edge, comp, np.arange(nb))
        pred[first_edge[cyclic]] = -1  # break every cycle at its lowest edge
        rank = _list_rank(pred)
        # number boundaries by their lowest edge for determinism
        comp_order = np.argsort(first_edge, kind="stable")
        comp_rank = np.empty(n_comp, dtype=np.int64)
        comp_rank[comp_order] = np.arange(n_comp)
        bid = comp_rank[comp]
        closed = cyclic[comp_order]
        eorder = np.lexsort((rank, bid))
        counts = np.bincount(bid, minlength=n_comp)
        n_pts = counts + (~closed)
        offsets = np.concatenate([[0], np.cumsum(n_pts)])
        last = np.concatenate([np.cumsum(counts) - 1])
        # points: start of every edge in order, plus the end of the last edge of open chains
        starts_sorted = start[eorder]
        bid_sorted = bid[eorder]
        ins_pos = np.arange(nb) + np.concatenate([[0], np.cumsum(~closed)[:-1]])[bid_sorted]
        verts = np.empty(int(offsets[-1]), dtype=np.int64)
        verts[ins_pos] = starts_sorted
        open_b = np.flatnonzero(~closed)
        verts[offsets[open_b + 1] - 1] = end[eorder[last[open_b]]]
        first_of_b = eorder[np.concatenate([[0], np.cumsum(counts)[:-1]])]
        b_charts = np.stack([cl[first_of_b], cr[first_of_b]], axis=1)
        b_axis = edge_axis[first_of_b]
    else:
        n_comp = 0
        bid = np.zeros(0, dtype=np.int64)
        closed = np.zeros(0, dtype=bool)
        offsets = np.zeros(1, dtype=np.int64)
        verts = np.zeros(0, dtype=np.int64)
        b_charts = np.zeros((0, 2), dtype=np.int64)
        b_axis = np.zeros(0, dtype=np.int64)
    boundaries = Boundaries(
        vertices=verts,
        points=mesh.vertices[verts],
        offsets=offsets.astype(np.int64),
        charts=b_charts.astype(np.int64),
        labels=chart_label[b_charts].reshape(-1, 2),
        axis=b_axis.astype(np.int64),
        closed=closed.astype(bool),
        edges=np.stack([start, end], axis=1) if nb else np.zeros((0, 2), dtype=np.int64),
        edge_boundary=bid.astype(np.int64),
        corners=corner_vertices,
        corner_points=mesh.vertices[corner_vertices],
    )

    # --- chart adjacency -------------------------------------------------------------------
    adjacency = np.unique(np.stack([cl, cr], axis=1), axis=0) if nb else np.zeros((0, 2), np.int64)
    nbr = _split_ragged(np.concatenate([adjacency[:, 0], adjacency[:, 1]]),
                        np.concatenate([adjacency[:, 1], adjacency[:, 0]]), k)
    n_nbr = np.array([len(a) for a in nbr], dtype=np.int64)

    validity = {
        "invalid_boundaries": int(np.count_nonzero(b_axis < 0)),
        "invalid_charts": int(np.count_nonzero(n_nbr < 4)),
        "invalid_corners": int(np.count_nonzero(~corner_valid)),
        "invalid_corners_strict": int(np.count_nonzero(~strict_valid)),
        "evocube_invalid_corners": int(np.count_nonzero(valence[corner_vertices] > 3)),
        "evocube_invalid_charts_score": int(np.maximum(4 - n_nbr, 0).sum()),
    }
    validity["valid"] = bool(validity["invalid_boundaries"] == 0 and validity["invalid_charts"] == 0
                             and validity["invalid_corners"] == 0)
    return ChartGraph(
        face_chart=face_chart,
        chart_label=chart_label,
        chart_area=chart_area,
        chart_faces=chart_faces,
        chart_neighbors=nbr,
        adjacency=adjacency,
        boundaries=boundaries,
        corner_vertices=corner_vertices,
        corner_valence=valence[corner_vertices],
        corner_axis_counts=axis_counts,
        corner_charts=corner_charts,
        corner_valid=corner_valid,
        corner_rule=corner_rule,
        validity=validity,
    )


def boundary_planarity(boundaries: Boundaries, diagonal: float) -> np.ndarray:
    """(B,) RMS distance of each boundary's points to its least-squares plane, over ``diagonal``.

    The plane of a component is fitted by SVD (smallest eigenvector of the point covariance);
    boundaries with fewer than 3 points are planar (0).
    """
    n_b = len(boundaries)
    if n_b == 0:
        return np.zeros(0)
    bid = boundaries.boundary_of_point
    p = boundaries.points
    cnt = np.bincount(bid, minlength=n_b).astype(np.float64)
    mean = np.stack([np.bincount(bid, weights=p[:, d], minlength=n_b) for d in range(3)], axis=1)
    mean /= np.maximum(cnt, 1)[:, None]
    x = p - mean[bid]
    cov = np.zeros((n_b, 3, 3))
    np.add.at(cov, bid, x[:, :, None] * x[:, None, :])
    w, vecs = np.linalg.eigh(cov)
    normal = vecs[:, :, 0]
    dist = np.einsum("ij,ij->i", x, normal[bid])
    rms = np.sqrt(np.bincount(bid, weights=dist * dist, minlength=n_b) / np.maximum(cnt, 1))
    rms[cnt < 3] = 0.0
    return rms / (diagonal if diagonal > 0 else 1.0)


def label_fidelity(mesh, labels) -> float:
    """Area-weighted mean of n . axis(label) over the faces (1 = every face faces its axis)."""
    from relupipe.state import LABEL_AXES

    areas = mesh.face_areas
    total = float(areas.sum())
    dots = np.einsum("ij,ij->i", mesh.face_normals, LABEL_AXES[np.asarray(labels, dtype=np.int64)])
    return float((dots * areas).sum() / total) if total > 0 else 0.0


def labeling_metrics(mesh, labels, graph: ChartGraph | None = None, *, field_mesh=None,
                     field_labels=None, tiny_chart_fraction: float = 1e-3) -> dict[str, Any]:
    """Fidelity, chart counts, validity and planarity of a labeling, as a flat JSON-able dict.

    ``mesh``/``labels``: the labeled mesh (the cut mesh with its sub-face labels, or a plain
    face labeling). ``field_mesh``/``field_labels``: the per-face labeling the unweighted
    Evocube / validity-first fidelities are computed on (default: ``mesh``/``labels``).

    * ``fidelity``: area-weighted mean of n . axis(label) (1 = every face faces its axis);
    * ``fidelity_evocube``: Evocube's ``fidelityScore``, mean over faces of 1 - n . axis
      (0 is best);
    * ``fidelity_validity_first``: validity-first's per-facet (n . axis + 1) / 2, averaged
      over faces (1 is best), with its min;
    * ``n_charts``, ``n_tiny_charts`` (area below ``tiny_chart_fraction`` of the total),
      ``n_boundaries``, ``n_corners``, the validity counts, ``valid``;
    * ``planarity_rms`` per boundary (over the bbox diagonal), with max and mean, and
      ``planarity_rms_mean_nontrivial``, the mean over the boundaries of at least 4 points
      (``n_boundaries_trivial`` have at most 3: planar whatever the labeling, so a mean
      counting them rewards many tiny charts);
    * ``area_fraction``: area fraction per label name.
    """
    from relupipe.state import LABEL_AXES

    labels = np.asarray(labels, dtype=np.int64)
    if graph is None:
        graph = chart_graph(mesh, labels)
    areas = mesh.face_areas
    total = float(areas.sum())
    fm = field_mesh if field_mesh is not None else mesh
    fl = np.asarray(field_labels if field_labels is not None else labels, dtype=np.int64)
    fdots = np.einsum("ij,ij->i", fm.face_normals, LABEL_AXES[fl])
    planarity = boundary_planarity(graph.boundaries, mesh.bbox_diagonal)
    nontrivial = np.diff(graph.boundaries.offsets) >= 4
    frac = np.bincount(labels, weights=areas, minlength=6) / (total if total > 0 else 1.0)
    tiny = graph.chart_area < tiny_chart_fraction * total
    out: dict[str, Any] = {
        "fidelity": label_fidelity(mesh, labels),
        "fidelity_evocube": float(np.mean(1.0 - fdots)) if len(fdots) else 0.0,
        "fidelity_validity_first": float(np.mean((fdots + 1.0) / 2.0)) if len(fdots) else 0.0,
        "fidelity_validity_first_min": float(np.min((fdots + 1.0) / 2.0)) if len(fdots) else 0.0,
        "n_charts": graph.n_charts,
        "n_tiny_charts": int(np.count_nonzero(tiny)),
        "tiny_chart_fraction": tiny_chart_fraction,
        "n_boundaries": len(graph.boundaries),
        "n_corners": graph.n_corners,
        "corner_rule": graph.corner_rule,
        **{k: v for k, v in graph.validity.items()},
        "planarity_rms_max": float(planarity.max()) if len(planarity) else 0.0,
        "planarity_rms_mean": float(planarity.mean()) if len(planarity) else 0.0,
        "planarity_rms_mean_nontrivial": float(planarity[nontrivial].mean()) if nontrivial.any() else 0.0,
        "n_boundaries_trivial": int(np.count_nonzero(~nontrivial)),
        "planarity_rms": planarity.tolist(),
        "area_fraction": {LABEL_NAMES[i]: float(frac[i]) for i in range(6)},
    }
    return out


def input_labeling_report(mesh, labels) -> dict:
    """Validity of the labels transferred to the input mesh (the labeling the user gets on their
    own mesh: a transfer can break what was valid on the remeshed one), as ``input_*`` keys."""
    from relupipe.field.cut import cut_by_labels

    cut = cut_by_labels(mesh, labels).mesh
    graph = chart_graph(cut, cut.face_attributes["label"])
    v = graph.validity
    return {"input_valid": bool(graph.valid), "input_fidelity": float(label_fidelity(cut, cut.face_attributes["label"])),
            "input_n_charts": int(graph.n_charts), "input_n_corners": int(graph.n_corners),
            **{f"input_{k}": int(v[k]) for k in ("invalid_boundaries", "invalid_charts", "invalid_corners") if k in v}}

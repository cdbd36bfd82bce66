"""The polycube as an embedding: target LP, foldover-free map, honest quality counts."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh

from conftest import SAMPLES, shared_mesh
from relupipe.polycube.charts import chart_graph, face_charts
from relupipe.mesh.io import read_mesh
from relupipe.mesh import Mesh
from relupipe.polycube.embed import build_polycube, split_boundary_chords
from relupipe.polycube.quality import flipped_collapsed, polycube_quality, self_intersecting_pairs
from relupipe.polycube.target import solve_target
from relupipe.state import LABEL_AXES


def argmax_labels(mesh):
    return np.argmax(mesh.face_normals @ LABEL_AXES.T, axis=1)


def subdivided_box(levels=2, extents=(1, 1, 1)):
    tm = trimesh.creation.box(extents=extents)
    for _ in range(levels):
        tm = tm.subdivide()
    return Mesh(tm.vertices, tm.faces)


def bent_box(m):
    """``m`` (a once-subdivided box) with the +X/+Z edge running from y = 1.5 down to y = 0.5."""
    V = m.vertices.copy()
    for y, to in ((-0.5, 1.5), (0.0, 1.0)):
        V[np.flatnonzero(np.all(np.isclose(V, [0.5, y, 0.5]), axis=1))[0], 1] = to
    return Mesh(V, m.faces)


def assert_embedding(q):
    assert q["flipped"] == 0 and q["collapsed"] == 0 and q["self_intersections"] == 0, q
    assert q["embedding"]


# --- quality -------------------------------------------------------------------------------
def test_quality_counts_a_fold_a_collapse_and_a_crossing():
    m = subdivided_box(1)
    labels = argmax_labels(m)
    V = m.vertices.copy()
    assert_embedding(polycube_quality(m.vertices, V, m.faces, labels))
    # pull one top vertex through the bottom: its faces flip and cross the bottom's faces
    top = np.flatnonzero(np.isclose(V[:, 2], 0.5) & (np.abs(V[:, 0]) < 0.4) & (np.abs(V[:, 1]) < 0.4))
    W = V.copy()
    W[top[0], 2] = -1.0
    q = polycube_quality(m.vertices, W, m.faces, labels)
    assert q["self_intersections"] > 0 and not q["embedding"]
    # collapse a face onto a segment: counted, and its distortion is in the mean (capped)
    f = 0
    W = V.copy()
    W[m.faces[f, 2]] = 0.5 * (W[m.faces[f, 0]] + W[m.faces[f, 1]])
    flipped, collapsed = flipped_collapsed(m.vertices, W, m.faces, labels)
    assert collapsed[f] and collapsed.sum() >= 1
    q = polycube_quality(m.vertices, W, m.faces, labels)
    assert q["collapsed"] >= 1 and q["area_distortion"] > 1e4 and not q["embedding"]


def test_coplanar_neighbours_that_touch_are_not_intersections_but_overlaps_are():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.2, 0.2, 0], [0.6, 0.2, 0], [0.2, 0.6, 0]])
    F = np.array([[0, 1, 2], [1, 3, 2]])
    assert len(self_intersecting_pairs(V, F)) == 0  # two halves of a square
    F2 = np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6]])  # a third triangle inside the first
    pairs = self_intersecting_pairs(V, F2)
    assert pairs.tolist() == [[0, 2]]
    # perpendicular faces meeting along an edge (a polycube's convex edge) touch only
    V3 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert len(self_intersecting_pairs(V3, np.array([[0, 1, 2], [0, 3, 1]]))) == 0
    # ... and a face piercing another through its interior is counted
    V4 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5]])
    assert len(self_intersecting_pairs(V4, np.array([[0, 1, 2], [3, 4, 5]]))) == 1


# --- target --------------------------------------------------------------------------------
def test_unit_cube_labeling_maps_to_the_cube():
    m = subdivided_box(2)
    labels = argmax_labels(m)
    charts = face_charts(m, labels)[0]
    mesh, lab, ch, V, info = build_polycube(m, labels, charts)  # Tutte-like start, no deformation
    assert info["feasible"] and V is not None
    q = polycube_quality(mesh.vertices, V, mesh.faces, lab)
    assert_embedding(q)
    assert q["area_distortion"] == pytest.approx(1.0, abs=1e-3) and q["angle_distortion"] == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(V.min(0), [-0.5] * 3, atol=1e-9)  # the planes stay where they were
    np.testing.assert_allclose(V.max(0), [0.5] * 3, atol=1e-9)


def test_a_labeling_whose_edge_runs_both_ways_has_no_polycube():
    # the +X/+Z and +X/-Z boundaries both run from the -Y to the +Y chart; move one corner and
    # the boundary's middle so that the first runs the other way, monotonically (no turning
    # point, which would leave its direction free): no polycube with positive edge lengths exists
    m = subdivided_box(1)
    labels = argmax_labels(m)
    g = chart_graph(m, labels)
    assert g.valid
    bent = bent_box(m)
    t = solve_target(bent, labels, g.face_chart, chart_graph(bent, labels))
    assert not t.feasible and "infeasible" in t.reason
    assert solve_target(m, labels, g.face_chart, g).feasible


def test_inverted_charts_are_the_ones_a_mirrored_target_turns_inside_out():
    from relupipe.polycube.target import inverted_charts

    m = subdivided_box(1)
    labels = argmax_labels(m)
    g = chart_graph(m, labels)
    t = solve_target(m, labels, g.face_chart, g)
    assert inverted_charts(m, labels, g, t) == []
    # the +X plane below the -X one: the four charts around the X axis are mirrored
    t.heights[0] = t.heights[0][::-1].copy()
    inv = inverted_charts(m, labels, g, t)
    assert sorted(g.chart_label[inv].tolist()) == [2, 3, 4, 5]


def test_a_target_whose_chart_polygons_are_inverted_is_no_target():
    # the box mirrored in X with the labels it had: every boundary keeps a direction, the LP
    # is feasible, but it puts the +X plane below the -X one and four charts inside out
    m = subdivided_box(1)
    labels = argmax_labels(m)
    V = m.vertices * [-1.0, 1.0, 1.0]
    mirrored = Mesh(V, m.faces)
    g = chart_graph(mirrored, labels)
    assert g.valid
    t = solve_target(mirrored, labels, g.face_chart, g)
    assert not t.feasible and "no embedding target" in t.reason
    assert len(t.info["inverted"]) == 4


def test_a_boundary_with_a_turning_point_may_run_the_other_way():
    # the +X/+Z boundary from the -Y to the +Y chart, its -Y corner pulled past the +Y end
    # (y = 0.5 -> 0.7) while its middle stays: it turns back, its ends alone give it the
    # direction that makes the LP infeasible; the MILP lets it run the other way, the cube
    m = subdivided_box(1)
    labels = argmax_labels(m)
    g = chart_graph(m, labels)
    V = m.vertices.copy()
    c = np.flatnonzero(np.all(np.isclose(V, [0.5, -0.5, 0.5]), axis=1))[0]
    V[c, 1] = 0.7
    bent = Mesh(V, m.faces)
    gb = chart_graph(bent, labels)
    t = solve_target(bent, labels, gb.face_chart, gb)
    assert t.feasible, t.reason
    b = gb.boundaries
    (i,) = t.info["reversed"]
    assert sorted(gb.chart_label[b.charts[i]].tolist()) == [0, 4] and b.axis[i] == 1
    from relupipe.polycube.target import inverted_charts

    y = {int(lab): t.heights[1][t.var[1][m.faces[labels == lab][0, 0]]] for lab in (2, 3)}
    assert y[3] < y[2]  # -Y below +Y: a box
    assert inverted_charts(bent, labels, gb, t) == []


def test_crossing_polygon_edges_get_the_order_the_input_keeps():
    # one +Z chart (0) with an edge along X at the +Y chart's plane (boundary 0, from x-group 0
    # to 1) and one along Y at the +X chart's plane (boundary 1, from y-group 3 to 4): on h each
    # line lies inside the other's span, so they cross; the input has the +X plane (group 2)
    # beyond the first edge's end (group 1): that order separates them
    from types import SimpleNamespace

    from relupipe.polycube.target import _separating_orders

    b = SimpleNamespace(axis=np.array([0, 1]), charts=np.array([[0, 1], [0, 2]]))
    chart_label = np.array([4, 2, 0, 1, 0, 3, 2])
    cgroup = [np.array([-1, -1, 2, 0, 1, -1, -1]), np.array([-1, 2, -1, -1, -1, 0, 1]),
              np.array([0, -1, -1, -1, -1, -1, -1])]
    off = np.array([0, 3, 6])
    rowof = {0: (1, 0, 1.0, 0.1), 1: (4, 3, 1.0, 0.1)}
    h = np.array([0.0, 1.0, 0.5, 0.0, 1.0, 0.5, 0.0])
    h_in = np.array([0.0, 1.0, 1.5, 0.0, 1.0, 0.5, 0.0])
    assert _separating_orders(b, rowof, cgroup, off, chart_label, h, h_in, 0.01) == [(2, 1, 0.01, 0)]
    h[2] = 1.2  # no longer crossing
    assert _separating_orders(b, rowof, cgroup, off, chart_label, h, h_in, 0.01) == []


def test_stray_holes_find_a_hole_moved_out_of_its_chart():
    from relupipe.polycube.target import stray_holes

    m = read_mesh(shared_mesh("cad_plate_holes.stl"))
    labels = argmax_labels(m)
    g = chart_graph(m, labels)
    t = solve_target(m, labels, g.face_chart, g)
    assert t.feasible and stray_holes(m, labels, g, t) == []
    # the walls of the five holes along X (all but the two outer X charts) far beyond the plate
    area = np.bincount(g.face_chart, weights=m.face_areas)
    xs = np.flatnonzero(g.chart_label // 2 == 0)
    outer = xs[np.argsort(-area[xs])[:2]]
    holes = np.setdiff1d(xs, outer)
    groups = t.var[0][m.faces[[np.flatnonzero(g.face_chart == c)[0] for c in holes], 0]]
    t.heights[0][groups] += 3 * np.ptp(m.vertices[:, 0])
    assert sorted(g.chart_label[stray_holes(m, labels, g, t)].tolist()) == [4, 5]


def test_a_target_with_a_stray_hole_is_none_but_still_mapped_onto():
    # the plate's five holes moved far out along X on the input (labels from the plate as it
    # was): the LP puts the holes' walls out there, outside the top and bottom charts' outer loop
    m = read_mesh(shared_mesh("cad_plate_holes.stl"))
    labels = argmax_labels(m)
    V = m.vertices.copy()
    lo, hi = V.min(0), V.max(0)
    inner = np.all((V[:, :2] > lo[:2] + 1e-6) & (V[:, :2] < hi[:2] - 1e-6), axis=1)
    V[inner, 0] += 3 * np.ptp(V[:, 0])
    moved = Mesh(V, m.faces)
    g = chart_graph(moved, labels)
    t = solve_target(moved, labels, g.face_chart, g)
    assert not t.feasible and "hole outside" in t.reason and t.info["overlapping"]
    assert sorted(g.chart_label[t.info["crossing"]].tolist()) == [4, 5]
    # no target, but a map onto these heights is made (the stage keeps it where it folds less)
    _, _, _, P, info = build_polycube(moved, labels, g.face_chart, refine=False, time_limit=5.0)
    assert P is not None and not info["feasible"]


def test_charts_stage_says_whether_the_target_polycube_exists(tmp_path):
    """metrics charts.polycube_target: what best_of ranks on, so that a labeling with no
    polycube loses to the next valid candidate."""
    from relupipe.pipeline import run_stages, stage_entries
    from relupipe.state import State

    m = subdivided_box(1)
    labels = argmax_labels(m)
    found = {}
    for name, mesh in (("box", m), ("bent", bent_box(m))):
        state = State(out_dir=tmp_path)
        state.mesh, state.labels = mesh, labels
        entries, problems = stage_entries([{"type": "charts", "write": False}])
        assert not problems
        run_stages(entries, state)
        found[name] = state.metrics["charts"]
    assert found["box"]["valid"] and found["box"]["polycube_target"]
    assert "polycube_target_reason" not in found["box"]
    assert found["bent"]["valid"] and not found["bent"]["polycube_target"]
    assert "infeasible" in found["bent"]["polycube_target_reason"]


# --- the map -------------------------------------------------------------------------------
def test_chord_splitting_leaves_no_face_with_three_boundary_corners():
    m = subdivided_box(0)  # 12 faces: every face has three corner vertices
    labels = argmax_labels(m)
    charts = face_charts(m, labels)[0]
    m.face_attributes["label"] = labels
    out, fc, _, n = split_boundary_chords(m, charts)
    assert n == 6 and out.n_faces == 24 and np.all(out.face_attributes["label"][:12] == labels)
    nch = np.zeros(out.n_vertices, int)
    pairs = np.unique(np.stack([out.faces.ravel(), np.repeat(fc, 3)], 1), axis=0)
    np.add.at(nch, pairs[:, 0], 1)
    assert not np.any((nch[out.faces] >= 2).all(1))
    np.testing.assert_allclose(out.area, m.area)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seeded_icosphere_labelings_give_embeddings(seed):
    from relupipe.field.cut import cut_by_field

    rng = np.random.default_rng(seed)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    s = Mesh.from_trimesh(trimesh.creation.icosphere(2))
    W = s.vertices @ R.T * [1.0, 0.8, 1.2]  # a rotated, stretched sphere: the cuts fall anywhere
    field = np.stack([W[:, 0], -W[:, 0], W[:, 1], -W[:, 1], W[:, 2], -W[:, 2]], 1)
    cut = cut_by_field(Mesh(W, s.faces), field).mesh
    labels = cut.face_attributes["label"]
    assert chart_graph(cut, labels).valid
    mesh, lab, ch, V, info = build_polycube(cut, labels, face_charts(cut, labels)[0], time_limit=20)
    assert info["feasible"]
    q = polycube_quality(mesh.vertices, V, mesh.faces, lab)
    assert_embedding(q)
    assert q["isometric_distortion"] < 2.0


@pytest.mark.parametrize("name", ["stepblock.obj", "lblock.obj"])
def test_bundled_samples_noisy_give_embeddings(name):
    m = read_mesh(SAMPLES / name)
    labels = argmax_labels(m)
    rng = np.random.default_rng(7)
    noisy = Mesh(m.vertices + rng.normal(scale=0.02, size=m.vertices.shape), m.faces)  # charts not flat
    mesh, lab, ch, V, info = build_polycube(noisy, labels, face_charts(noisy, labels)[0], time_limit=20)
    assert info["feasible"]
    q = polycube_quality(mesh.vertices, V, mesh.faces, lab)
    assert_embedding(q)
    assert q["area_distortion"] < 1.1 and q["angle_distortion"] < 1.1


def test_a_start_folded_at_many_places_is_not_the_one_untangled_first():
    """The deformation handed to the embedding can be folded all over (the bunny's: 85 faces
    inverted against the Tutte-like start's handful); untangling it first spent the budget in
    a trap (9 faces left collapsed). The start with fewer inverted faces goes first."""
    m = read_mesh(SAMPLES / "stepblock.obj")
    labels = argmax_labels(m)
    rng = np.random.default_rng(3)
    noisy = Mesh(m.vertices + rng.normal(scale=0.02, size=m.vertices.shape), m.faces)
    folded = noisy.vertices + rng.normal(scale=0.5, size=m.vertices.shape)  # a start folded everywhere
    mesh, lab, ch, V, info = build_polycube(noisy, labels, face_charts(noisy, labels)[0], start=folded,
                                            time_limit=20)
    assert info["feasible"] and info["start"] == "tutte" and info["inverted"] == 0
    assert_embedding(polycube_quality(mesh.vertices, V, mesh.faces, lab))


# --- the untangling ------------------------------------------------------------------------
def square_onto_an_l(n=16):
    """A square grid chart whose boundary is pinned, by arc length, onto an L-shaped polygon
    (its reflex corner lands on the middle of a side: input angle 180, target 270); interior
    vertices all start at one point inside the L. Returns the arguments of ``_untangle``."""
    from relupipe.polycube.embed import _reference_gradients

    xs = np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V0 = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(X.size).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    labels = np.full(len(F), 4)  # +Z: the chart's frame is (x, y)
    loop = np.r_[idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]]  # counterclockwise
    L = np.array([[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1], [0, 0]], float)
    seg = np.linalg.norm(np.diff(L, axis=0), axis=1)
    cum = np.r_[0, np.cumsum(seg)]
    t = np.arange(len(loop)) / len(loop) * cum[-1]
    k = np.searchsorted(cum, t, side="right") - 1
    P0 = V0.copy()
    P0[loop, :2] = L[k] + (t - cum[k])[:, None] * (L[k + 1] - L[k]) / seg[k][:, None]
    inner = np.ones(len(V0), bool)
    inner[loop] = False
    P0[inner, :2] = 0.25
    fixed = np.ones_like(P0, bool)
    fixed[inner, :2] = False
    G, area = _reference_gradients(V0, F, 1.0)
    return P0, fixed, F, labels, G, area / area.sum(), inner


def test_a_start_with_every_interior_vertex_at_one_point_untangles():
    """Every face starts with det 0 (a Tutte-like start can collapse faces exactly): eps must
    start large enough for the first steps to move (it started at 1e-6 and stayed stuck)."""
    from relupipe.polycube.embed import _untangle

    P0, fixed, F, labels, G, w, _ = square_onto_an_l()
    P, info = _untangle(P0, fixed, F, labels, G, w, 0.5, 10, 100, float("inf"), untangle_only=True)
    assert info["inverted"] == 0 and info["det_min"] > 0


def test_a_few_far_flung_vertices_do_not_hold_the_untangling_back():
    """Ten interior vertices thrown far out of the chart make det_min very negative, and
    Garanzha's eps rule then lowers eps by a few percent per round while the rest of the
    chart waits for a small eps: eps falls at least by half per round, and 10 rounds untangle
    it (they left 2 faces inverted)."""
    from relupipe.polycube.embed import _untangle

    P0, fixed, F, labels, G, w, inner = square_onto_an_l()
    P0[np.flatnonzero(inner)[:10], :2] = 10.0
    P, info = _untangle(P0, fixed, F, labels, G, w, 0.5, 10, 100, float("inf"), untangle_only=True)
    assert info["inverted"] == 0
    eps = [h[0] for h in info["history"]]
    assert all(b <= 0.5 * a + 1e-12 for a, b in zip(eps, eps[1:]))


def test_boundary_vertices_sliding_along_an_l_keep_their_order():
    """The L's outline slides (each side's vertices along its axis, the six corners fixed) while
    ten thrown-out vertices are pulled back: the faces' barrier alone untangled every face but
    left a boundary vertex past its neighbour (the outline folded back on itself, not an
    embedding); with the boundary segments as elements the order holds."""
    from relupipe.polycube.embed import BoundarySegments, _untangle

    n = 16
    P0, fixed, F, labels, G, w, inner = square_onto_an_l(n)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    loop = np.r_[idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]]
    corners = [[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1]]
    at = np.flatnonzero([np.any(np.all(np.isclose(P0[v, :2], corners), 1)) for v in loop])
    parts = []
    for s0, s1 in zip(at, np.r_[at[1:], at[0] + len(loop)]):
        side = loop[np.arange(s0, s1 + 1) % len(loop)]
        d = P0[side[-1], :2] - P0[side[0], :2]
        ax = int(np.argmax(np.abs(d)))
        fixed[side[1:-1], ax] = False
        k = len(side) - 1
        parts.append((side[:-1], side[1:], np.full(k, ax), np.full(k, np.sign(d[ax])), np.full(k, abs(d[ax]) / k)))
    a, b, ax, sg, ln = (np.concatenate(c) for c in zip(*parts))
    seg = BoundarySegments(a, b, ax, sg, ln, 0.05 * ln / ln.sum())
    P0[np.flatnonzero(inner)[:10], :2] = 3.0

    def order_violations(P):
        return int(np.sum(seg.sign * (P[seg.b, seg.axis] - P[seg.a, seg.axis]) <= 0))

    P, info = _untangle(P0, fixed, F, labels, G, w, 0.5, 20, 100, float("inf"))
    assert info["inverted"] == 0 and order_violations(P) > 0  # what the faces alone give
    P, info = _untangle(P0, fixed, F, labels, G, w, 0.5, 20, 100, float("inf"), segments=seg)
    assert info["inverted"] == 0 and order_violations(P) == 0


def test_boundary_segments_cover_every_polycube_edge_and_start_at_their_length():
    from relupipe.polycube.embed import _Energy, _reference_gradients, boundary_segments, start_positions

    m = subdivided_box(2)
    labels = argmax_labels(m)
    g = chart_graph(m, labels)
    t = solve_target(m, labels, g.face_chart, g)
    P, mask = start_positions(m, t, g)
    seg = boundary_segments(m, g, mask, P)
    assert len(seg.a) == len(g.boundaries.edges) == 12 * 4  # a cube's 12 edges, 4 segments each
    J = seg.sign * (P[seg.b, seg.axis] - P[seg.a, seg.axis]) / seg.length
    np.testing.assert_allclose(J, 1.0)
    assert seg.weight.sum() == pytest.approx(0.05)
    G, area = _reference_gradients(m.vertices, m.faces, 1.0)
    en = _Energy(P, ~mask, m.faces, labels, G, area / area.sum(), 0.5, seg)
    assert np.all(en.det(P[~mask]) > 0) and len(en.det(P[~mask])) == m.n_faces + len(seg.a)


def test_thin_faces_of_ordinary_size_keep_their_own_shape():
    """A 40 x 1 x 1 box, its long sides' centres moved 7 along it: every face is thin (quality
    < 0.05) but none is degenerate, and the box is its own polycube. With equilateral stand-ins
    for all thin faces the map moved the centres back (angle distortion 60); their own shapes
    keep the identity."""
    tm = trimesh.creation.box(extents=(40, 1, 1)).subdivide()
    V = tm.vertices.copy()
    on_edge = (np.abs(np.abs(V[:, 1]) - 0.5) < 1e-9) & (np.abs(np.abs(V[:, 2]) - 0.5) < 1e-9)
    V[(np.abs(V[:, 0]) < 19.9) & ~on_edge, 0] += 7.0
    m = Mesh(V, tm.faces)
    labels = argmax_labels(m)
    mesh, lab, ch, P, info = build_polycube(m, labels, face_charts(m, labels)[0])
    q = polycube_quality(mesh.vertices, P, mesh.faces, lab)
    assert_embedding(q)
    assert q["angle_distortion"] == pytest.approx(1.0, abs=1e-6) and q["area_distortion"] == pytest.approx(1.0, abs=1e-6)


# --- realize: a valid labeling whose target does not exist -----------------------------------
def tray_labeling():
    """The tray with a step (tilted ledge tops), midpoint-subdivided to 8% of its diagonal, labeled
    by graph cut and repaired: valid, but one boundary of its riser has both ends on the one +Y
    chart that spans both ledge heights (a zero-length polycube edge)."""
    from conftest import shared_mesh
    from relupipe.mesh.meshlab import subdivide
    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe.polycube.repair import repair_with_schedule

    m = read_mesh(shared_mesh("cad_nop_cuboid_tray_with_step.stl"))
    m = subdivide(m, method="midpoint", iterations=12, threshold=0.08 * m.bbox_diagonal)[0]
    labels, _ = repair_with_schedule(m, graphcut_labels(m))
    return m, labels


def test_realize_gives_the_tray_a_step_and_the_polycube_embeds():
    """The +Y chart spans both ledge heights: it is split by a step (a band of +X between the
    two heights), which keeps every chart a disk; folding the riser's band onto the ledge top
    (fidelity 0.9972 against 0.9939) would close that chart around the recess."""
    from relupipe.polycube.charts import label_fidelity
    from relupipe.polycube.realize import non_disk_charts, realize_labels, target_of

    m, labels = tray_labeling()
    g, t = target_of(m, labels)
    assert g.valid and not t.feasible and "starts and ends on one plane" in t.reason
    assert t.info["degenerate"] and not t.info["cyclic"]
    new, report = realize_labels(m, labels)
    g2, t2 = target_of(m, new)
    assert report["realized"] and g2.valid and t2.feasible
    assert report.get("split") and non_disk_charts(m, g2) == non_disk_charts(m, g) == 0
    assert label_fidelity(m, labels) - label_fidelity(m, new) < 0.01  # a band across one chart, no more
    m2, l2, c2, V2, info = build_polycube(m, new, g2.face_chart)
    assert info["feasible"]
    q = polycube_quality(m2.vertices, V2, m2.faces, l2)
    assert_embedding(q)
    assert q["isometric_distortion"] < 1.2


def test_realize_leaves_a_realizable_labeling_alone():
    from relupipe.polycube.realize import realize_labels

    m = subdivided_box(2)
    labels = argmax_labels(m)
    new, report = realize_labels(m, labels)
    assert report["realized"] and np.array_equal(new, labels)


def test_cyclic_boundaries_are_the_orders_on_a_cycle():
    from relupipe.polycube.target import cyclic_boundaries

    # groups 0 < 1 < 2 < 0 (boundaries 10, 11, 12) and 2 < 3 (boundary 13, on no cycle)
    order = [(0, 1, 10), (1, 2, 11), (2, 0, 12), (2, 3, 13)]
    assert cyclic_boundaries(order, 4) == [10, 11, 12]
    assert cyclic_boundaries(order[1:], 4) == []


def test_repair_stage_realize_option_gives_the_charts_stage_a_target(tmp_path):
    """repair realize: true (as polycube.yaml / hex.yaml run it) makes the tray's labeling
    realizable, and the charts stage then finds its target polycube."""
    from relupipe.pipeline import run_stages, stage_entries
    from relupipe.state import State

    m, labels = tray_labeling()
    found = {}
    for realize in (False, True):
        state = State(out_dir=tmp_path)
        state.mesh, state.labels = m, labels
        entries, problems = stage_entries([{"type": "repair", "realize": realize},
                                           {"type": "charts", "write": False}])
        assert not problems
        run_stages(entries, state)
        found[realize] = state.metrics
    assert found[False]["charts"]["valid"] and not found[False]["charts"]["polycube_target"]
    assert found[True]["repair"]["realize"]["realized"] and found[True]["repair"]["realize"]["degenerate"] == 1
    assert found[True]["charts"]["valid"] and found[True]["charts"]["polycube_target"]


@functools.lru_cache(maxsize=1)
def octopus_labeling():
    """The octopus remeshed at 2% of its diagonal, labeled by graph cut and repaired with the
    re-cut (the default pipeline's second surface): valid, but its curled arms leave a chart that
    would have to lie at two heights (a zero-length boundary, and a cycle of plane orders no free
    direction breaks), so no target polycube exists."""
    from conftest import shared_mesh
    from relupipe.mesh.meshlab import clean_mesh, isotropic_remesh
    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe.polycube.repair import recut_labels, repair_with_schedule

    m = clean_mesh(read_mesh(shared_mesh("tet_octopus_low.mesh")))[0]
    m = isotropic_remesh(m, edge_percent=2.0)
    cut = graphcut_labels(m)
    labels, report = repair_with_schedule(m, cut)
    labels, _ = recut_labels(m, cut, labels, report)
    return m, labels


def test_realize_splits_the_octopus_chart_that_spans_two_heights():
    """Folding a band at the zero-length boundary (the operator the tray needs) closes the +Y
    chart around an arm, or leaves the cycle; splitting the chart with a step between its two
    sides (split_candidates) and folding the inside-out arm tip gives a target."""
    from relupipe.polycube.realize import non_disk_charts, realize_labels, split_sites, target_of

    m, labels = octopus_labeling()
    g, t = target_of(m, labels)
    assert g.valid and not t.feasible
    assert t.info["rigid_cyclic"] and split_sites(g, t)
    new, report = realize_labels(m, labels)
    g2, t2 = target_of(m, new)
    assert report["realized"] and report.get("split") and g2.valid and t2.feasible
    assert non_disk_charts(m, g2) <= non_disk_charts(m, g)
    # without the split, the folds alone do not realize it
    from relupipe.polycube import realize as R

    orig = R.split_sites
    try:
        R.split_sites = lambda graph, target: []
        _, report_fold = realize_labels(m, labels)
    finally:
        R.split_sites = orig
    assert not report_fold["realized"]


def test_rigid_cycles_are_the_input_orders_on_a_cycle():
    """target info rigid_cyclic / rigid_orders: boundaries whose input order (no turning point)
    lies on a cycle; split_sites turns each group on one into (corners above, corners below)."""
    from relupipe.polycube.realize import split_sites, target_of

    m, labels = octopus_labeling()
    g, t = target_of(m, labels)
    assert set(t.info["rigid_cyclic"]) <= set(t.info["cyclic"]) | set(t.info.get("degenerate", []))
    for d, lo, hi, bd, a, b in t.info["rigid_orders"]:
        assert bd in t.info["rigid_cyclic"]
        assert t.var[d][a] == lo and t.var[d][b] == hi
    for d, grp, above, below in split_sites(g, t):
        assert (t.var[d][above] == grp).all() and (t.var[d][below] == grp).all()


def test_non_disk_charts_counts_an_annulus():
    """A box whose four side faces carry one label: that chart is an annulus (Euler 0)."""
    from relupipe.polycube.charts import chart_graph
    from relupipe.polycube.realize import non_disk_charts

    m = subdivided_box(2)
    labels = argmax_labels(m)
    assert non_disk_charts(m, chart_graph(m, labels)) == 0
    side = labels // 2 != 2
    labels[side] = 0
    assert non_disk_charts(m, chart_graph(m, labels)) == 1


def test_phase_one_untangles_each_chart_with_its_own_eps():
    """With every boundary vertex fixed the charts are independent: a chart whose start is
    folded far (its interior positions shuffled) is untangled alone, and the charts embedded at
    the start keep their positions exactly (one eps for the whole mesh, set by the folded
    chart, took their barrier away: the octopus's straightened labeling kept 40 faces inverted)."""
    from relupipe.polycube.embed import _reference_gradients, _untangle_charts, start_positions
    from relupipe.polycube.target import solve_target

    m = subdivided_box(3)
    labels = argmax_labels(m)
    g = chart_graph(m, labels)
    t = solve_target(m, labels, g.face_chart, g)
    P, mask = start_positions(m, t, g)
    fixed = mask | ((~mask).sum(1) == 1)[:, None]  # boundary vertices held, as phase 1 holds them
    interior = (~fixed).sum(1) == 2
    on0 = np.zeros(m.n_vertices, bool)
    on0[m.faces[g.face_chart == 0].ravel()] = True
    shuffled = np.flatnonzero(interior & on0)
    S = P.copy()
    S[shuffled] = P[np.random.default_rng(0).permutation(shuffled)]
    G, area = _reference_gradients(m.vertices, m.faces, 1.0)
    out, info = _untangle_charts(S, fixed, m.faces, labels, G, area / area.sum(), 0.5, 20, 100, np.inf,
                                 g.face_chart)
    folded = flipped_collapsed(m.vertices, S, m.faces, labels)[0]
    assert folded.sum() > 20 and set(g.face_chart[folded].tolist()) == {0}
    assert info["inverted"] == 0
    assert not flipped_collapsed(m.vertices, out, m.faces, labels)[0].any()
    others = ~on0
    np.testing.assert_array_equal(out[others], S[others])


def helical_tube(turns=1.25, rings=160, around=24, radius=0.25, pitch=0.25):
    """A closed tube along a helix of ``turns`` turns about Z (unit radius, rising ``pitch`` per
    radian), its ends capped: its top and bottom charts are spirals over more than a turn."""
    t = np.linspace(0, 2 * np.pi * turns, rings)
    c = np.stack([np.cos(t), np.sin(t), pitch * t], 1)
    T = np.gradient(c, axis=0)
    T /= np.linalg.norm(T, axis=1)[:, None]
    N = c * [1, 1, 0]
    N = N - T * np.sum(N * T, 1)[:, None]
    N /= np.linalg.norm(N, axis=1)[:, None]
    B = np.cross(T, N)
    th = np.linspace(0, 2 * np.pi, around, endpoint=False)
    V = (c[:, None] + radius * (np.cos(th)[None, :, None] * N[:, None] + np.sin(th)[None, :, None] * B[:, None]))
    V = np.vstack([V.reshape(-1, 3), c[0], c[-1]])
    k, j = np.meshgrid(np.arange(rings - 1), np.arange(around), indexing="ij")
    a0, a1 = k * around + j, k * around + (j + 1) % around
    F = [np.stack([a0, a1, a1 + around], -1).reshape(-1, 3), np.stack([a0, a1 + around, a0 + around], -1).reshape(-1, 3)]
    j = np.arange(around)
    n = len(V)
    F += [np.stack([np.full(around, n - 2), (j + 1) % around, j], 1),
          np.stack([np.full(around, n - 1), (rings - 1) * around + j, (rings - 1) * around + (j + 1) % around], 1)]
    tm = trimesh.Trimesh(V, np.concatenate(F), process=True)
    tm.fix_normals()
    return Mesh(tm.vertices, tm.faces)


def test_realize_cuts_a_spiral_chart_into_treads():
    """A helical tube's top and bottom charts overlap themselves in their planes (their polygon
    edges cross, whatever the heights): no target. realize cuts each into treads at their own
    heights (a split between the chart's highest and lowest corners, crossing_sites), the second
    where the first split moves the crossing; without those sites nothing realizes it."""
    from relupipe.polycube import realize as R
    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe.polycube.repair import repair_with_schedule

    m = helical_tube()
    labels, _ = repair_with_schedule(m, graphcut_labels(m))
    g, t = R.target_of(m, labels)
    assert g.valid and not t.feasible and t.info.get("crossing")
    assert R.crossing_sites(m, g, t)
    new, report = R.realize_labels(m, labels)
    g2, t2 = R.target_of(m, new)
    assert report["realized"] and report.get("split") and g2.valid and t2.feasible
    orig = R.crossing_sites
    try:
        R.crossing_sites = lambda mesh, graph, target: []
        _, without = R.realize_labels(m, labels)
    finally:
        R.crossing_sites = orig
    assert not without["realized"]


def test_faces_of_charts_that_cross_on_the_map_are_kept_apart():
    """Two boxes one above the other, mapped from targets that press the upper one down into
    the lower: every chart polygon is simple, so the LP alone gives a target whose boxes pass
    through each other. The crossing face pairs give orders (the lower box's top below the upper
    box's bottom, as on the input) and the map onto the target with them is an embedding."""
    from relupipe.polycube.embed import separating_crossing_orders

    a, b = subdivided_box(2), subdivided_box(2)
    V = np.r_[a.vertices, b.vertices + [0.0, 0.0, 1.5]]
    m = Mesh(V, np.r_[a.faces, b.faces + len(a.vertices)])
    labels = argmax_labels(m)
    charts = face_charts(m, labels)[0]
    pressed = V.copy()
    pressed[len(a.vertices):, 2] -= 1.0  # the upper box's bottom at z = 0.5, inside the lower one
    results = {}
    for rounds in (0, 3):
        mesh, lab, ch, P, info = build_polycube(m, labels, charts, start=pressed, separate_rounds=rounds)
        results[rounds] = (polycube_quality(mesh.vertices, P, mesh.faces, lab), info)
    q0, _ = results[0]
    assert q0["flipped"] == 0 and q0["collapsed"] == 0 and q0["self_intersections"] > 0
    q, info = results[3]
    assert_embedding(q)
    assert info["separation_rounds"] >= 1 and len(info["intersecting_pairs"]) == 0
    # the orders: planes along Z, the upper box's bottom group above the lower box's top group
    g = chart_graph(m, labels)
    t = solve_target(m, labels, g.face_chart, g, targets=pressed)
    P0 = build_polycube(m, labels, charts, start=pressed, separate_rounds=0)[3]
    from relupipe.polycube.quality import self_intersecting_pairs as sip

    orders = separating_crossing_orders(m, g, t, sip(P0, m.faces), margin=1e-3)
    top = t.var[2][np.flatnonzero(np.isclose(V[:, 2], 0.5))[0]]
    bottom = t.var[2][np.flatnonzero(np.isclose(V[:, 2], 1.0))[0]]
    off = len(t.heights[0]) + len(t.heights[1])
    assert (off + bottom, off + top) in {o[:2] for o in orders}

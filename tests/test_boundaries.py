"""boundaries stage and relupipe.field.cut: exact argmax boundaries, conforming cut mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_mesh
from relupipe.polycube.charts import boundary_planarity, chart_graph
from relupipe.field.cut import cut_by_field, tie_offsets
from relupipe.mesh.generators import icosphere
from relupipe.mesh.io import read_mesh
from relupipe.mesh import Mesh
from relupipe.state import State
from relupipe_builtins.stages.boundaries import Boundaries
from relupipe_builtins.stages.charts import Charts
from relupipe_builtins.stages.coordinate_field import CoordinateField


def coordinate_field(mesh: Mesh) -> np.ndarray:
    X = mesh.vertices
    return np.stack([X[:, 0], -X[:, 0], X[:, 1], -X[:, 1], X[:, 2], -X[:, 2]], axis=1)


def centroid_labels(mesh: Mesh) -> np.ndarray:
    """Each face labelled by the argmax of the coordinate field at its centroid."""
    c = mesh.vertices[mesh.faces].mean(axis=1)
    return np.stack([c[:, 0], -c[:, 0], c[:, 1], -c[:, 1], c[:, 2], -c[:, 2]], axis=1).argmax(axis=1)


def run_stages(mesh, tmp_path, field=None, labels=None):
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    state.field = field
    state.labels = labels
    for stage in (Boundaries(), Charts()):
        state.current_stage = type(stage).__name__.lower()
        stage.run(state)
    return state


def assert_conforming(mesh: Mesh, cut: Mesh):
    assert cut.is_closed
    assert abs(cut.area - mesh.area) <= 1e-9 * mesh.area
    # every sub-face keeps its parent's orientation
    par = cut.face_attributes["parent"]
    big = cut.face_areas > 1e-12 * mesh.area
    assert np.all(np.einsum("ij,ij->i", cut.face_normals[big], mesh.face_normals[par[big]]) > 0.999)
    # region areas add up to every parent face's area
    per_parent = np.bincount(par, weights=cut.face_areas, minlength=mesh.n_faces)
    np.testing.assert_allclose(per_parent, mesh.face_areas, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("subdivisions", [1, 2, 3])
def test_coordinate_field_on_icosphere_exact_vs_face_labels(subdivisions, tmp_path):
    mesh = icosphere(subdivisions=subdivisions)
    exact = run_stages(mesh, tmp_path / "field", field=coordinate_field(mesh))
    m = exact.metrics["charts"]
    assert m["n_charts"] == 6 and m["n_boundaries"] == 12 and m["n_corners"] == 8
    assert m["invalid_corners"] == 0 and m["invalid_corners_strict"] == 0 and m["valid"] is True
    assert m["planarity_rms_max"] < 1e-9
    assert_conforming(mesh, exact.cut_mesh)
    # the same sphere labelled per face (argmax at the centroid): boundaries on mesh edges zig-zag
    faces = run_stages(mesh, tmp_path / "faces", labels=centroid_labels(mesh))
    f = faces.metrics["charts"]
    assert f["n_charts"] == 6 and f["n_boundaries"] == 12 and f["n_corners"] == 8 and f["valid"] is True
    assert 1e-3 <= f["planarity_rms_max"] < 1e-1
    assert f["planarity_rms_max"] > 1e6 * max(m["planarity_rms_max"], 1e-16)
    assert faces.cut_mesh.n_faces == mesh.n_faces
    assert faces.metrics["boundaries"]["source"] == "labels"


def test_coordinate_field_geometry(tmp_path):
    """Edge points lie on the bisector planes, triple points on the cube diagonals."""
    mesh = icosphere(subdivisions=2)
    res = cut_by_field(mesh, coordinate_field(mesh), tie_break=0)
    cut, key = res.mesh, res.vertex_key
    V = cut.vertices
    axis_of = np.array([0, 0, 1, 1, 2, 2])
    sign_of = np.array([1, -1, 1, -1, 1, -1])
    edge = np.flatnonzero(key[:, 0] == 1)
    i, j = key[edge, 2], key[edge, 3]
    gi = sign_of[i] * V[edge, axis_of[i]]
    gj = sign_of[j] * V[edge, axis_of[j]]
    assert np.max(np.abs(gi - gj)) < 1e-15
    tri = np.flatnonzero(key[:, 0] == 2)
    assert len(tri) == 8
    a = np.abs(V[tri])
    assert np.max(np.abs(a - a[:, :1])) < 1e-15  # |x| = |y| = |z|
    assert set(np.unique(res.vertex_kind)) == {0, 1, 2}
    assert cut.vertex_attributes["kind"][:mesh.n_vertices].max() == 0


def test_polylines_follow_cut_edges_and_end_at_corners(tmp_path):
    mesh = icosphere(subdivisions=2)
    state = run_stages(mesh, tmp_path, field=coordinate_field(mesh))
    cut, b, g = state.cut_mesh, state.boundaries, state.charts
    edges = {tuple(e) for e in cut.edges.tolist()}
    corners = set(g.corner_vertices.tolist())
    assert len(b) == 12 and not b.closed.any()
    assert np.array_equal(b.corners, g.corner_vertices) and b.corner_points.shape == (8, 3)
    a = np.abs(b.corner_points)
    assert np.max(np.abs(a - a[:, :1])) < 1e-8  # triple points on the cube diagonals (tie-break: 1e-9)
    for k in range(len(b)):
        pv = b.polyline_vertices(k)
        assert all(tuple(sorted(e)) in edges for e in zip(pv[:-1].tolist(), pv[1:].tolist()))
        assert pv[0] in corners and pv[-1] in corners
        assert not (set(pv[1:-1].tolist()) & corners)
        la, lb = b.labels[k]
        assert la // 2 != lb // 2  # never opposite labels on a sphere's coordinate field
    # every boundary segment belongs to exactly one polyline
    assert len(b.edges) == sum(int(b.offsets[k + 1] - b.offsets[k]) - 1 for k in range(len(b)))
    # labels: the label covering most of each face
    assert state.labels.shape == (mesh.n_faces,)
    assert np.array_equal(state.labels, state.labels.astype(int))


def test_closed_loop_boundary():
    mesh = icosphere(subdivisions=2)
    z = mesh.vertices[:, 2]
    field = np.full((mesh.n_vertices, 6), -5.0)
    field[:, 4], field[:, 5] = z - 0.1, -(z - 0.1)
    cut = cut_by_field(mesh, field).mesh
    g = chart_graph(cut, cut.face_attributes["label"])
    assert g.n_charts == 2 and len(g.boundaries) == 1 and g.boundaries.closed[0]
    assert g.validity["invalid_boundaries"] == 1  # +Z next to -Z
    # the cut is the plane z = 0.1 (shifted by the 1e-9 relative tie-break, still a plane)
    assert np.max(np.abs(g.boundaries.points[:, 2] - 0.1)) < 1e-7
    assert boundary_planarity(g.boundaries, cut.bbox_diagonal)[0] < 1e-12


def test_exact_ties_stay_conforming():
    """Pinned vertices (one +1, five -1) and integer fields are full of exact ties."""
    mesh = icosphere(subdivisions=2)
    f = coordinate_field(mesh)
    f[:12] = -1.0
    f[np.arange(12), np.arange(12) % 6] = 1.0
    for field in (f, np.round(3 * f), np.round(10 * f)):
        res = cut_by_field(mesh, field)
        assert res.nonconforming_edges == 0
        assert_conforming(mesh, res.mesh)
    offs = tie_offsets(6)
    assert np.all(np.diff(offs) > 0) and np.ptp(np.diff(offs)) > 0  # increasing, not arithmetic


def test_a_triple_point_at_a_vertex_leaves_no_sliver():
    # three linear channels meeting 1e-13 from vertex 0 of a two-triangle square
    mesh = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    p = np.array([1e-13, 2e-13, 0.0])
    x = mesh.vertices - p
    field = np.zeros((4, 6)) - 5.0
    field[:, 0] = 0.0
    field[:, 2] = x @ [1.0, 0.3, 0]
    field[:, 4] = x @ [0.3, 1.0, 0]
    res = cut_by_field(mesh, field)
    assert 2 not in res.vertex_kind.tolist()  # the triple point became vertex 0
    assert res.mesh.face_areas.min() > 1e-6
    assert res.mesh.area == pytest.approx(1.0)
    assert sorted(set(res.mesh.face_attributes["label"].tolist())) == [2, 4]  # channel 0 held only the point


def test_value_snap_never_moves_a_crossing_onto_a_third_regions_vertex():
    # spot's face 242: channel 0 wins vertex 1, where channels 2 and 4 are within 1% of each
    # other; their crossing on edge (1, 0) must not snap onto vertex 1 (region polygons overlapped)
    mesh = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    field = np.array([[-0.80316, -0.93479, 0.80506, -0.94893, 0.81399, -0.96689],
                      [1.01121, -0.93686, 0.98591, -0.94704, 0.98334, -0.96493],
                      [-0.80348, -0.93645, 0.89174, -0.95118, -0.80487, -0.96759]])
    res = cut_by_field(mesh, field, snap_value=0.01)
    assert res.nonconforming_edges == 0 and res.attempts == 1
    assert np.all(res.mesh.edge_counts <= 2)
    assert res.mesh.area == pytest.approx(mesh.area, rel=1e-12)
    labels = res.mesh.face_attributes["label"]
    assert 0 in labels and 2 in labels  # vertex 1 stays channel 0's, vertex 2 channel 2's


def test_random_smooth_field_on_mambo_b0():
    mesh = read_mesh(shared_mesh("cad_mambo_B0_surface.obj"))
    X = (mesh.vertices - mesh.vertices.mean(0)) / mesh.bbox_diagonal
    rng = np.random.default_rng(3)
    field = np.sin(X @ rng.normal(scale=4.0, size=(3, 6)) + rng.uniform(0, 6, 6))
    res = cut_by_field(mesh, field)
    assert res.nonconforming_edges == 0
    assert_conforming(mesh, res.mesh)
    assert res.mesh.n_faces > mesh.n_faces
    # quantized: many exact ties
    res = cut_by_field(mesh, np.round(field * 5))
    assert_conforming(mesh, res.mesh)


def test_random_smooth_field_on_tet_boundary(tmp_path):
    mesh = read_mesh(shared_mesh("tet_mambo_B0.mesh"))
    X = (mesh.vertices - mesh.vertices.mean(0)) / mesh.bbox_diagonal
    rng = np.random.default_rng(5)
    field = np.sin(X @ rng.normal(scale=6.0, size=(3, 6)))
    state = run_stages(mesh, tmp_path, field=field)
    assert_conforming(mesh, state.cut_mesh)
    info = state.metrics["boundaries"]
    assert info["cut_closed"] and info["cut_nonconforming_edges"] == 0
    # majority labels agree with the region areas
    par, lab = state.cut_mesh.face_attributes["parent"], state.cut_mesh.face_attributes["label"]
    area = np.zeros((mesh.n_faces, 6))
    np.add.at(area, (par, lab), state.cut_mesh.face_areas)
    assert np.array_equal(state.labels, area.argmax(1))


def test_exports(tmp_path):
    mesh = icosphere(subdivisions=1)
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    for stage in (CoordinateField(), Boundaries(), Charts()):
        stage.run(state)
    for name in ("cut.ply", "cut_labels.txt", "boundaries.obj", "boundaries.json", "charts.json"):
        assert (tmp_path / name).exists() and name in state.files
    cut = read_mesh(tmp_path / "cut.ply")
    assert cut.n_faces == state.cut_mesh.n_faces
    np.testing.assert_array_equal(cut.face_attributes["label"], state.cut_mesh.face_attributes["label"])
    np.testing.assert_array_equal(cut.face_attributes["chart"], state.cut_mesh.face_attributes["chart"])
    labels = np.loadtxt(tmp_path / "cut_labels.txt", dtype=int)
    np.testing.assert_array_equal(labels, state.cut_mesh.face_attributes["label"])
    obj = (tmp_path / "boundaries.obj").read_text().splitlines()
    assert sum(line.startswith("l ") for line in obj) == 12
    assert sum(line.startswith("v ") for line in obj) == len(state.boundaries.points)
    bj = json.loads((tmp_path / "boundaries.json").read_text())
    assert bj["count"] == 12 and len(bj["boundaries"][0]["points"][0]) == 3
    cj = json.loads((tmp_path / "charts.json").read_text())
    assert len(cj["charts"]) == 6 and len(cj["corners"]) == 8 and cj["validity"]["valid"] is True
    assert all(len(c["neighbors"]) == 4 for c in cj["charts"])


def test_region_areas_match_relupipe_field():
    """Two independent clippers agree: the cut's region areas and relupipe.field's."""
    from relupipe.field.ops import argmax_region_areas

    mesh = icosphere(subdivisions=2)
    rng = np.random.default_rng(11)
    field = np.sin(mesh.vertices @ rng.normal(scale=3.0, size=(3, 6)) + rng.uniform(0, 6, 6))
    res = cut_by_field(mesh, field, tie_break=0, snap=0, snap_value=0)
    ref = argmax_region_areas(mesh.vertices, mesh.faces, field)
    np.testing.assert_allclose(res.region_area, ref, atol=1e-12 * mesh.area)

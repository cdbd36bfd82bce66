"""straighten: boundaries moved onto their planes where that costs little fidelity (plugins/stages/straighten.py)."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe_builtins.stages.boundaries import Boundaries, BoundariesConfig
from relupipe_builtins.stages.straighten import Straighten, StraightenConfig
from relupipe.polycube.straighten import cut_where
from relupipe.polycube.charts import chart_graph, labeling_metrics
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, State


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    import trimesh

    return Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3))


def normal_labels(mesh: Mesh) -> np.ndarray:
    """Per-face argmax of n . axis: six charts whose boundaries zig-zag along the mesh edges."""
    return np.argmax(mesh.face_normals @ LABEL_AXES.T, axis=1)


def labels_state(mesh, labels, tmp_path, **cut) -> State:
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = mesh, labels
    state.current_stage = "boundaries"
    Boundaries(BoundariesConfig(write=False, **cut)).run(state)
    return state


def test_every_sphere_boundary_becomes_planar_up_to_its_corners(tmp_path):
    """The fine sphere's six charts meet on exact planes (only the cut's snapping left)."""
    import trimesh

    fine = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4))
    state = labels_state(fine, normal_labels(fine), tmp_path, snap=0.001, snap_value=0.01)
    state.current_stage = "straighten"
    Straighten(name="straighten").run(state)
    report = state.metrics["straighten"]
    cut = state.cut_mesh
    after = labeling_metrics(cut, cut.face_attributes["label"])
    assert after["valid"] and (after["n_charts"], after["n_boundaries"]) == (6, 12)
    assert after["planarity_rms_mean"] < 1e-4  # of the diagonal; the staircase: 5.9e-3
    assert report["planarity_after"] == pytest.approx(after["planarity_rms_mean"])


def test_chart_planes_meet_at_the_corners(tmp_path):
    """One linear function per chart: three charts' boundaries meet where the three functions are
    equal, so each boundary is planar up to its corners."""
    import trimesh

    from relupipe.field.init import field_from_labels
    from relupipe.polycube.straighten import chart_plane_field

    fine = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4))
    labels = normal_labels(fine)
    state = labels_state(fine, labels, tmp_path, snap=0.001, snap_value=0.01)
    before = labeling_metrics(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    field, band_faces = chart_plane_field(fine, labels, chart_graph(fine, labels),
                                          field_from_labels(fine, labels, C=6, smooth=0, ties=True), 3)
    where = np.zeros(fine.n_faces, dtype=bool)
    where[band_faces] = True
    res = cut_where(fine, field, labels, where, {"snap": 0.05, "snap_value": 0.01})[0]
    after = labeling_metrics(res.mesh, res.mesh.face_attributes["label"])
    assert after["valid"] and (after["n_charts"], after["n_boundaries"]) == (6, 12)
    assert after["planarity_rms_mean"] < 1e-4  # the staircase: 5.9e-3


def test_zig_zag_boundaries_become_planar_and_the_labeling_stays_valid(sphere, tmp_path):
    labels = normal_labels(sphere)
    state = labels_state(sphere, labels, tmp_path, snap=0.001, snap_value=0.01)
    before = labeling_metrics(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    assert before["valid"] and before["planarity_rms_mean"] > 1e-3
    state.current_stage = "straighten"
    Straighten(name="straighten").run(state)
    report = state.metrics["straighten"]
    assert report["straightened"] > 0
    cut = state.cut_mesh
    after = labeling_metrics(cut, cut.face_attributes["label"])
    assert after["valid"]
    assert (after["n_charts"], after["n_boundaries"]) == (before["n_charts"], before["n_boundaries"])
    # the sphere's boundaries x = y & co. are planes; the fidelity given up is at most max_cost
    # per unit of the boundaries' RMS sum gained
    # (the planes through each boundary's two corners: least-squares planes alone leave 0.12 of it)
    assert after["planarity_rms_mean"] < 0.08 * before["planarity_rms_mean"]
    gained = (before["planarity_rms_mean"] - after["planarity_rms_mean"]) * before["n_boundaries"]
    assert 0 <= before["fidelity"] - after["fidelity"] <= StraightenConfig().max_cost * gained
    assert report["planarity_after"] == pytest.approx(after["planarity_rms_mean"])
    # the boundaries now run inside triangles, and the cut is closed with the sphere's area
    assert np.count_nonzero(cut.vertex_attributes["kind"] == 1) > 0
    assert cut.is_closed and cut.area == pytest.approx(sphere.area, rel=1e-9)
    assert state.field is None  # labels in, labels out: the cut away from the bands is the labeling's


def test_workers_score_the_moves_with_the_same_result(sphere, tmp_path, monkeypatch, request):
    """The moves scored by forked processes: the same report, labels and cut as in turn."""
    import sys

    monkeypatch.delenv("RELUPIPE_WORKERS", raising=False)
    torch = sys.modules.get("torch")
    if torch is not None:  # (forks only where torch runs on one thread: relupipe.parallel.workers)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        request.addfinalizer(lambda: torch.set_num_threads(threads))
    out = []
    for workers in (1, 2):
        state = labels_state(sphere, normal_labels(sphere), tmp_path / str(workers), snap=0.001, snap_value=0.01)
        state.current_stage = "straighten"
        Straighten(StraightenConfig(workers=workers), name="straighten").run(state)
        out.append(state)
    assert out[0].metrics["straighten"] == out[1].metrics["straighten"]
    assert out[0].metrics["straighten"]["straightened"] > 0
    assert np.array_equal(out[0].cut_mesh.vertices, out[1].cut_mesh.vertices)
    assert np.array_equal(out[0].cut_mesh.faces, out[1].cut_mesh.faces)
    assert np.array_equal(out[0].cut_mesh.face_attributes["label"], out[1].cut_mesh.face_attributes["label"])


def test_max_cost_zero_keeps_only_free_straightenings(sphere, tmp_path):
    state = labels_state(sphere, normal_labels(sphere), tmp_path)
    before = labeling_metrics(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    state.current_stage = "straighten"
    Straighten(StraightenConfig(max_cost=0.0), name="straighten").run(state)
    after = labeling_metrics(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    assert after["fidelity"] >= before["fidelity"] - 1e-6


def test_an_invalid_input_cut_is_left_as_it_is(sphere, tmp_path):
    labels = normal_labels(sphere)
    labels[0] = labels[0] ^ 1  # one face of the opposite label: an invalid boundary
    state = labels_state(sphere, labels, tmp_path)
    cut = state.cut_mesh
    state.current_stage = "straighten"
    Straighten(name="straighten").run(state)
    assert state.cut_mesh is cut
    assert state.metrics["straighten"]["straightened"] == 0
    assert "not a valid labeling" in state.metrics["straighten"]["reason"]


def test_cut_where_keeps_faces_away_from_the_region_whole(sphere):
    from relupipe.field.init import field_from_labels

    labels = normal_labels(sphere)
    field = field_from_labels(sphere, labels, C=6, smooth=0, ties=True)
    field[:, 0] += 0.3 * sphere.vertices[:, 1]  # move the +X boundaries off the mesh edges
    where = sphere.face_normals[:, 0] > 0.5
    res, cut_faces = cut_where(sphere, field, labels, where, {"snap": 0.001, "snap_value": 0.01})
    assert cut_faces[where].all()
    cut = res.mesh
    parent = cut.face_attributes["parent"]
    away = ~cut_faces[parent]
    # a face not cut is one sub-face: itself, with its label
    assert np.array_equal(np.sort(parent[away]), np.flatnonzero(~cut_faces))
    assert np.array_equal(cut.face_attributes["label"][away], labels[parent[away]])
    assert np.array_equal(cut.faces[away], sphere.faces[parent[away]])
    # the two parts meet: the cut is closed, with the sphere's area, and some boundary moved
    assert res.nonconforming_edges == 0 and cut.is_closed
    assert cut.area == pytest.approx(sphere.area, rel=1e-9)
    assert np.count_nonzero(cut.vertex_attributes["kind"] == 1) > 0
    assert chart_graph(cut, cut.face_attributes["label"]).n_charts >= 6


def wavy_sheet(amplitude: float) -> tuple[Mesh, np.ndarray]:
    """A gently bent sheet (z = 0.03 (y - 1)^2) with a +X chart and a +Y chart that meet along a
    staircase wiggling by ``amplitude`` about x = 0.5."""
    nx, ny = 25, 50
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 2, ny), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), 0.03 * (y.ravel() - 1) ** 2], axis=1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    cen = V[F].mean(axis=1)
    labels = np.where(cen[:, 0] < 0.5 + amplitude * np.sign(np.sin(3 * np.pi * cen[:, 1])), 0, 2)
    return Mesh(V, F), labels


def test_a_wiggly_boundary_on_a_flat_surface_gets_a_plane_across_the_surface():
    """The boundary's points all lie near the sheet, so their least-squares plane is the sheet
    itself (it would cross the surface nowhere near the boundary): the plane tried is the one
    across the sheet, x = const, and the band's values change sign with x."""
    from relupipe.polycube.straighten import boundary_bands

    mesh, labels = wavy_sheet(0.03)
    graph = chart_graph(mesh, labels)
    assert len(graph.boundaries) == 1
    bands = boundary_bands(mesh, labels, graph, rings=2)
    assert len(bands) == 1
    x = mesh.vertices[bands[0].vertices, 0]
    assert np.corrcoef(bands[0].h, x)[0, 1] < -0.95  # +X (x < 0.5) on the positive side


def test_past_ends_and_reached():
    from relupipe.polycube.straighten import _past_ends, _reached

    line = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0.5, 0]])
    x = np.array([[-0.5, 0.2, 0], [0.5, 1, 0], [2.5, 1, 0], [1.5, -1, 0]])
    assert _past_ends(x, line).tolist() == [True, False, True, False]
    # a strip of 5 vertices in a row: 0 is on the line; 1, 2 and 4 moved; 3 not
    mesh = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [0, 1, 0], [2, 1, 0], [4, 1, 0]]),
                np.array([[0, 1, 5], [1, 2, 6], [2, 3, 6], [3, 4, 7]]))
    verts = np.arange(5)
    moved = np.array([False, True, True, False, True])
    line_ = np.array([True, False, False, False, False])
    assert _reached(mesh, verts, moved, line_).tolist() == [False, True, True, False, False]


def test_a_partial_move_puts_the_boundary_between_where_it_was_and_its_plane():
    """Band.partial(lam): the boundary moved the fraction lam of the way to its plane (x = 0.5
    across the sheet): the spread of its points in x falls from the staircase's at 0 (the
    labeling as it is) to about half of it at 0.5, and less at 1."""
    from relupipe.field.init import field_from_labels
    from relupipe.polycube.straighten import apply_bands, boundary_bands

    mesh, labels = wavy_sheet(0.03)
    band = boundary_bands(mesh, labels, chart_graph(mesh, labels), rings=2)[0]
    field = field_from_labels(mesh, labels, C=6, smooth=0, ties=True)
    where = np.zeros(mesh.n_vertices, dtype=bool)
    where[band.vertices] = True
    spread = []
    for lam in (0.0, 0.5, 1.0):
        cut = cut_where(mesh, apply_bands(field, [band.partial(lam)]), labels, where[mesh.faces].any(axis=1),
                        {"snap": 0.001})[0].mesh
        lab = np.asarray(cut.face_attributes["label"])
        ef = cut.edge_faces[(cut.edge_faces >= 0).all(axis=1)]
        e = cut.edges[(cut.edge_faces >= 0).all(axis=1)][lab[ef[:, 0]] != lab[ef[:, 1]]]
        spread.append(cut.vertices[np.unique(e), 0].std())
    assert spread[0] > 1.5 * spread[1] and spread[1] > 1.5 * spread[2]
    assert abs(spread[1] - 0.5 * (spread[0] + spread[2])) < 0.25 * spread[0]


def test_a_fields_wiggly_boundaries_become_planar(tmp_path):
    """With a field (not a labeling), the boundaries are the field's own cut: straighten moves
    them onto planes as well, the charts kept, the field changed only near the boundaries."""
    import trimesh

    fine = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4))
    x = fine.vertices
    wiggle = 0.08 * np.sin(5 * x[:, [0]] + np.arange(6)) * np.cos(4 * x[:, [1]] - np.arange(6))  # smooth
    field = (fine.vertex_normals @ LABEL_AXES.T + wiggle).astype(np.float32)
    state = State(out_dir=tmp_path)
    state.mesh, state.field = fine, field
    state.labels = np.argmax(fine.face_normals @ LABEL_AXES.T, axis=1)
    state.current_stage = "boundaries"
    Boundaries(BoundariesConfig(write=False)).run(state)
    before = labeling_metrics(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    assert before["valid"] and before["n_charts"] == 6 and before["planarity_rms_mean"] > 1e-3
    state.current_stage = "straighten"
    Straighten(name="straighten").run(state)
    after = labeling_metrics(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    assert after["valid"] and (after["n_charts"], after["n_boundaries"]) == (6, before["n_boundaries"])
    assert after["planarity_rms_mean"] < 0.2 * before["planarity_rms_mean"]
    moved = np.abs(state.field - field).max(axis=1) > 0
    centre = (fine.vertex_normals @ LABEL_AXES.T).max(axis=1) > 0.97  # far from every boundary
    assert moved.any() and not moved[centre].any()

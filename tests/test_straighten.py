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


def test_chart_planes_make_every_sphere_boundary_planar_up_to_its_corners(sphere, tmp_path):
    """One linear function per chart: the sphere's six charts meet on exact planes (only the
    cut's snapping left), which per-boundary planes cannot give at the corners."""
    import trimesh

    fine = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4))
    state = labels_state(fine, normal_labels(fine), tmp_path, snap=0.001, snap_value=0.01)
    state.current_stage = "straighten"
    Straighten(name="straighten").run(state)
    report = state.metrics["straighten"]
    assert report["method"] == "chart planes"
    cut = state.cut_mesh
    after = labeling_metrics(cut, cut.face_attributes["label"])
    assert after["valid"] and (after["n_charts"], after["n_boundaries"]) == (6, 12)
    assert after["planarity_rms_mean"] < 1e-4  # of the diagonal; per-boundary planes: ~1e-3
    assert report["planarity_after"] == pytest.approx(after["planarity_rms_mean"])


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

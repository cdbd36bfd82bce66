"""field_repair: an invalid field cut is made valid by patching the field locally (plugins/stages/field_repair.py)."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe_builtins.stages.boundaries import Boundaries, BoundariesConfig
from relupipe_builtins.stages.field_repair import FieldRepair
from relupipe.polycube.charts import chart_graph
from relupipe.mesh import Mesh
from relupipe.state import State


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    import trimesh

    return Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=4))


def coordinate_field(mesh: Mesh) -> np.ndarray:
    X = mesh.vertices
    return np.stack([X[:, 0], -X[:, 0], X[:, 1], -X[:, 1], X[:, 2], -X[:, 2]], axis=1)


def cut_state(mesh, field, tmp_path) -> State:
    state = State(out_dir=tmp_path)
    state.mesh, state.field = mesh, field
    state.current_stage = "boundaries"
    Boundaries(BoundariesConfig(write=False)).run(state)
    return state


def test_island_of_the_opposite_label_is_patched_away_and_the_rest_kept(sphere, tmp_path):
    field = coordinate_field(sphere)
    top = int(np.argmax(sphere.vertices[:, 2]))
    bumped = field.copy()
    bumped[top, 5] = 2.0  # a -Z island around the +Z pole: opposite labels, one neighbour
    state = cut_state(sphere, bumped, tmp_path)
    assert not chart_graph(state.cut_mesh, state.cut_mesh.face_attributes["label"]).valid
    before = state.cut_mesh
    state.current_stage = "field_repair"
    FieldRepair(name="field_repair").run(state)
    report = state.metrics["field_repair"]
    assert report["cut_valid_before"] is False and report["valid"] is True
    graph = chart_graph(state.cut_mesh, state.cut_mesh.face_attributes["label"])
    assert graph.valid and graph.n_charts == 6
    # only a neighbourhood of the island changed: the field elsewhere is the input field
    changed = np.any(np.abs(state.field - bumped) > 1e-6, axis=1)
    assert 0 < changed.mean() < 0.05
    assert np.allclose(state.field[~changed], bumped[~changed], atol=1e-6)
    # the boundaries away from the pole are still the exact ones inside triangles (edge points)
    kinds = state.cut_mesh.vertex_attributes["kind"]
    assert np.count_nonzero(kinds == 1) > 0.9 * np.count_nonzero(before.vertex_attributes["kind"] == 1) - 40


def test_the_re_cut_uses_the_boundaries_stage_cut_options(sphere, tmp_path, monkeypatch):
    import relupipe.field.cut

    field = coordinate_field(sphere)
    bumped = field.copy()
    bumped[int(np.argmax(sphere.vertices[:, 2])), 5] = 2.0
    state = State(out_dir=tmp_path)
    state.mesh, state.field = sphere, bumped
    state.current_stage = "boundaries"
    Boundaries(BoundariesConfig(write=False, snap=1e-3, snap_value=0.01)).run(state)
    assert state.extras["cut_options"] == {"tie_break": 1e-9, "retries": 3, "snap": 1e-3, "snap_value": 0.01}
    seen = []
    real = relupipe.field.cut.cut_by_field
    monkeypatch.setattr(relupipe.field.cut, "cut_by_field", lambda *a, **k: seen.append(k) or real(*a, **k))
    state.current_stage = "field_repair"
    FieldRepair(name="field_repair").run(state)
    assert state.metrics["field_repair"]["valid"] and seen
    assert all(k == state.extras["cut_options"] for k in seen)


def test_valid_cut_is_left_alone(sphere, tmp_path):
    field = coordinate_field(sphere)
    state = cut_state(sphere, field, tmp_path)
    cut = state.cut_mesh
    state.current_stage = "field_repair"
    FieldRepair(name="field_repair").run(state)
    assert state.metrics["field_repair"] == {"cut_valid_before": True, "rounds": 0,
                                             "patched_vertex_fraction": 0.0, "valid": True}
    assert state.cut_mesh is cut and state.field is field


def test_needs_a_field_cut(sphere, tmp_path):
    from relupipe.errors import RelupipeError

    state = State(out_dir=tmp_path)
    state.mesh = sphere
    state.current_stage = "field_repair"
    with pytest.raises(RelupipeError, match="field"):
        FieldRepair(name="field_repair").run(state)

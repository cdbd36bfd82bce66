"""Coarse-to-fine (issue #7): coarsen -> optimize -> refine -> optimize (initializer: field).

Closed forms: a field linear in space carried coarse -> fine is exact at the closest coarse
surface point, so its error at a fine vertex is at most that vertex's distance to the coarse
surface; pins survive the round trip exactly; labels follow by nearest centroid; the field
initializer fails with one clear error; the shipped pipeline gives a valid labeling.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from conftest import PIPELINES, ROOT, shared_mesh
from relupipe_builtins.initializers.field import FieldInit
from relupipe_builtins.stages.coarsen import Coarsen
from relupipe.mesh.proximity import closest_points, nearest_distinct_vertices
from relupipe_builtins.stages.refine import Refine
from relupipe.cli import main
from relupipe.errors import StageError
from relupipe.mesh import Mesh
from relupipe.state import LABEL_NAMES, Pins, State


def sphere(subdivisions: int = 4) -> Mesh:
    return Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=subdivisions, radius=2.0))


def six_pins(mesh: Mesh) -> Pins:
    ids = np.array([np.argmax(mesh.vertices[:, a] * s) for a in range(3) for s in (1, -1)])
    values = -np.ones((6, 6))
    values[np.arange(6), np.arange(6)] = 1.0
    return Pins(ids, values, LABEL_NAMES)


def test_linear_field_reproduced_within_the_geometric_error(tmp_path):
    fine = sphere(4)  # 5120 faces, curved: the coarse surface lies inside the sphere
    state = State(out_dir=tmp_path)
    state.mesh = fine
    Coarsen(Coarsen.Config(fraction=0.25)).run(state)
    coarse = state.mesh
    assert state.extras["fine_mesh"] is fine
    assert abs(coarse.n_faces - fine.n_faces / 4) <= 0.02 * fine.n_faces
    # f = (x, y, z, 2x - y + 3): linear, three independent directions
    def lin(V):
        return np.c_[V, 2 * V[:, 0] - V[:, 1] + 3.0]

    state.field = lin(coarse.vertices)
    Refine().run(state)
    assert state.mesh is fine and "fine_mesh" not in state.extras
    assert state.field.shape == (fine.n_vertices, 4)
    _, _, dist = closest_points(coarse, fine.vertices)
    assert dist.max() > 1e-4 * fine.bbox_diagonal  # a real geometric error to stay within
    err = np.abs(state.field - lin(fine.vertices))
    grad = np.array([1.0, 1.0, 1.0, np.sqrt(5.0)])  # |grad f| per channel
    assert np.all(err <= dist[:, None] * grad + 1e-5 * fine.bbox_diagonal)
    m = state.metrics["refine"]
    assert m["distance_max"] == pytest.approx(dist.max() / fine.bbox_diagonal, rel=1e-6)
    # the labels are the argmax of the carried field
    assert state.labels.shape == (fine.n_faces,)


def test_coarse_vertices_at_fine_positions_give_the_exact_values(tmp_path):
    """Refine of a field sampled from a linear function on an unchanged (fraction 1) mesh is the identity."""
    fine = sphere(2)
    state = State(out_dir=tmp_path)
    state.mesh = fine
    Coarsen(Coarsen.Config(fraction=1.0)).run(state)
    state.field = state.mesh.vertices.copy()
    Refine().run(state)
    assert np.allclose(state.field, fine.vertices, atol=1e-6 * fine.bbox_diagonal)


def test_pins_survive_the_round_trip_exactly(tmp_path):
    fine = sphere(4)
    pins = six_pins(fine)
    state = State(out_dir=tmp_path)
    state.mesh, state.pins = fine, pins
    Coarsen(Coarsen.Config(fraction=0.2)).run(state)
    coarse, cp = state.mesh, state.pins
    assert len(np.unique(cp.vertices)) == 6 and cp.vertices.max() < coarse.n_vertices
    assert np.array_equal(cp.values, pins.values)
    # the coarse pin is the nearest coarse vertex (distinct here)
    nearest = np.argmin(((fine.vertices[pins.vertices][:, None] - coarse.vertices[None]) ** 2).sum(-1), axis=1)
    assert np.array_equal(cp.vertices, nearest)
    state.field = state.rng(1).normal(size=(coarse.n_vertices, 6))
    state.field[cp.vertices] = cp.values
    Refine().run(state)
    assert np.array_equal(state.pins.vertices, pins.vertices)
    assert np.array_equal(state.pins.values, pins.values)
    assert np.array_equal(state.field[pins.vertices], pins.values)


def test_distinct_pins_when_two_share_a_nearest_vertex():
    targets = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    points = np.array([[0.01, 0, 0], [0.0, 0.02, 0], [0.9, 0, 0]])
    ids = nearest_distinct_vertices(points, targets)
    assert ids.tolist() == [0, 2, 1]


def test_labels_follow_to_the_coarse_faces_and_back(tmp_path):
    from relupipe.polycube.graphcut import graphcut_labels

    fine = Mesh.from_trimesh(trimesh.creation.box(extents=(1.0, 2.0, 3.0)).subdivide().subdivide().subdivide())
    labels = graphcut_labels(fine)
    state = State(out_dir=tmp_path)
    state.mesh = fine
    state.labels = labels
    state.extras["labels"] = labels
    state.extras["valid_labels"] = labels.copy()
    Coarsen(Coarsen.Config(fraction=0.1)).run(state)
    coarse = state.mesh
    assert coarse.n_faces < fine.n_faces / 5
    # flat faces of a box: every coarse face gets the label of its side
    from relupipe.state import LABEL_AXES

    expect = np.argmax(coarse.face_normals @ LABEL_AXES.T, axis=1)
    assert np.array_equal(state.labels, expect)
    assert np.array_equal(state.extras["labels"], expect)
    assert "valid_labels" not in state.extras  # the fine one is set aside, not mislabeled
    Refine().run(state)  # no field: the fine labels come back
    assert np.array_equal(state.labels, labels)
    assert np.array_equal(state.extras["valid_labels"], labels)


def test_labels_on_coarse_slivers_follow_the_surface_they_stand_for(tmp_path):
    """The CAD round rod simplifies into long slivers; their labels must still fit their normals
    (nearest centroid alone gave 0.57 of the fine labeling's fit 0.90 there)."""
    from relupipe_builtins.stages.load import Load
    from relupipe_builtins.stages.remesh import Remesh
    from relupipe.state import LABEL_AXES

    state = State(out_dir=tmp_path)
    Load(Load.Config(path=str(shared_mesh("cad_round_rod.stl")))).run(state)
    Remesh(Remesh.Config(edge_percent=2.0)).run(state)
    fine = state.mesh
    state.labels = np.argmax(fine.face_normals @ LABEL_AXES.T, axis=1)
    Coarsen().run(state)
    coarse = state.mesh

    def fit(mesh, labels):
        return float(((mesh.face_normals * LABEL_AXES[labels]).sum(1) * mesh.face_areas).sum() / mesh.area)

    assert fit(coarse, state.labels) > fit(fine, np.argmax(fine.face_normals @ LABEL_AXES.T, axis=1)) - 0.03


def test_refine_without_coarsen_and_with_a_wrong_field(tmp_path):
    state = State(out_dir=tmp_path)
    state.mesh = sphere(1)
    with pytest.raises(StageError, match="coarsen"):
        Refine().run(state)
    Coarsen(Coarsen.Config(fraction=0.5)).run(state)
    state.field = np.zeros((3, 6))
    with pytest.raises(StageError, match="shape"):
        Refine().run(state)


def test_field_initializer_errors_cleanly_and_imposes_pins():
    mesh = sphere(1)
    pins = six_pins(mesh)
    init = FieldInit()
    rng = np.random.default_rng(0)
    with pytest.raises(StageError, match="needs a field"):
        init(mesh, pins, rng=rng, extras={})
    with pytest.raises(StageError, match="shape"):
        init(mesh, pins, rng=rng, extras={"field": np.zeros((mesh.n_vertices, 5))})
    with pytest.raises(StageError, match="shape"):
        init(mesh, pins, rng=rng, extras={"field": np.zeros((mesh.n_vertices + 1, 6))})
    f = np.full((mesh.n_vertices, 6), 0.25)
    out = init(mesh, pins, rng=rng, extras={"field": f})
    assert np.array_equal(out[pins.vertices], pins.values)
    assert np.all(f == 0.25)  # the state's field is not modified in place
    free = np.setdiff1d(np.arange(mesh.n_vertices), pins.vertices)
    assert np.all(out[free] == 0.25)


@pytest.fixture
def runner(monkeypatch):
    monkeypatch.chdir(ROOT)
    return CliRunner()


def test_field_initializer_without_a_field_is_a_one_line_cli_error(runner, tmp_path):
    spec = tmp_path / "p.yaml"
    spec.write_text(f"stages:\n  - {{type: load, path: {ROOT / 'samples' / 'lblock.obj'}}}\n  - {{type: graphcut}}\n"
                    "  - {type: label_pins}\n  - {type: optimize, iterations: 1, initializer: field}\n")
    r = runner.invoke(main, ["run", str(spec), "--out", str(tmp_path / "runs"), "-q"])
    assert r.exit_code != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error")]
    assert len(lines) == 1 and "needs a field" in lines[0] and "Traceback" not in r.output


def test_coarse_pipeline_end_to_end_is_valid(runner, tmp_path):
    out = tmp_path / "runs"
    r = runner.invoke(main, ["run", str(PIPELINES / "polycube_coarse.yaml"), "--input", "samples/stepblock.obj",
                             "--out", str(out), "-q"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    m = json.loads((out / "stepblock" / "metrics.json").read_text())
    before, after = m["coarsen"]["faces"]
    assert abs(after - before / 4) <= 0.02 * before
    assert m["refine"]["vertices"][1] == m["remesh"]["vertices"][1]  # back on the full mesh
    assert m["optimize_fine"]["initializer"] == "field"
    assert m["charts"]["valid"] is True and m["valid"] is True
    assert m["charts"]["fidelity"] > 0.9


def test_two_optimize_stages_keep_their_own_files(tmp_path):
    from relupipe.cli import main
    from click.testing import CliRunner

    from conftest import ROOT

    out = tmp_path / "runs"
    r = CliRunner().invoke(main, ["run", str(ROOT / "pipelines" / "polycube_coarse.yaml"), "--input",
                                  str(ROOT / "samples" / "stepblock.obj"), "--out", str(out), "-q",
                                  "--set", "optimize_coarse.iterations=5", "--set", "optimize_fine.iterations=3"])
    assert r.exit_code == 0, r.output
    run = out / "stepblock"
    for name in ("optimize_coarse_field.npy", "optimize_coarse_losses.csv",
                 "optimize_fine_field.npy", "optimize_fine_losses.csv"):
        assert (run / name).is_file(), name
    assert len((run / "optimize_coarse_losses.csv").read_text().splitlines()) == 6  # header + 5

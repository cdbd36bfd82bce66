"""Graph-cut labeling with Evocube's costs (plugins/stages/graphcut.py)."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, State
from relupipe_builtins.stages.graphcut import Graphcut
from relupipe.polycube.graphcut import data_costs, graphcut_labels, pair_weights
from relupipe.polycube.repair import FaceChartGraph
from tests.conftest import shared_mesh


def _load(path) -> Mesh:
    import trimesh

    return Mesh.from_trimesh(trimesh.load(str(path), process=True, force="mesh"))


def test_costs_closed_form():
    n = np.array([[1.0, 0, 0], [0, 0, -1.0]])
    d = data_costs(n)
    assert d[0, 0] == 0 and d[1, 5] == 0
    # orthogonal axis: n.a = 0 -> 1 - exp(-0.5 (1/0.2)^2)
    assert d[0, 2] == pytest.approx(1 - np.exp(-12.5))
    assert d[0, 1] == pytest.approx(1 - np.exp(-0.5 * (2 / 0.2) ** 2))
    w = pair_weights(np.array([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]]), np.array([[0, 1], [0, 2]]))
    assert w[0] == pytest.approx(np.exp(-0.5 * (1 / 0.25) ** 2)) and w[1] == 1.0


def test_unit_cube_six_charts():
    m = _load(shared_mesh("cad_unit_cube.stl"))
    labels = graphcut_labels(m)
    # every face takes the label of its own normal
    expected = np.argmax(m.face_normals @ LABEL_AXES.T, axis=1)
    assert np.array_equal(labels, expected)
    g = FaceChartGraph(m, labels)
    assert g.n_charts == 6 and g.valid
    assert sorted(np.bincount(labels, minlength=6).tolist()) == [2] * 6


def test_seven_eighths_cube_nine_charts():
    m = _load(shared_mesh("cad_7_8ths_cube.stl"))
    labels = graphcut_labels(m)
    g = FaceChartGraph(m, labels)
    assert g.n_charts == 9 and g.valid
    assert len(g.corner_vertices) == 14  # every vertex of the L-shape is a valid corner


def test_cuts_are_cheap_across_sharp_edges():
    # the cube's charts are kept even with a large compactness: the pairwise weight across a
    # 90-degree edge is exp(-8) ~ 3e-4 of a flat one
    m = _load(shared_mesh("cad_unit_cube.stl"))
    assert FaceChartGraph(m, graphcut_labels(m, compactness=20.0)).n_charts == 6


def test_stage_writes_labels(tmp_path):
    m = _load(shared_mesh("cad_7_8ths_cube.stl"))
    state = State(out_dir=tmp_path)
    state.mesh = m
    Graphcut().run(state)
    assert state.labels.shape == (m.n_faces,) and state.labels.dtype == np.int64
    assert state.metrics["graphcut"]["faces"] == m.n_faces


def test_organic_mesh_runs():
    m = _load(shared_mesh("org_decimated_knight.off"))
    labels = graphcut_labels(m)
    fid = float((m.face_areas * np.einsum("ij,ij->i", m.face_normals, LABEL_AXES[labels])).sum() / m.area)
    assert fid > 0.7


def test_label_pins_distinct_and_inside_their_charts():
    import trimesh

    from relupipe.field.pins import pins_from_labels

    m = Mesh.from_trimesh(trimesh.creation.box().subdivide().subdivide())
    labels = graphcut_labels(m)
    ids = pins_from_labels(m, labels)
    assert len(set(ids.tolist())) == 6
    # each pin is a vertex all of whose faces carry the pin's label (the cube face centre)
    for c, v in enumerate(ids):
        faces = np.flatnonzero((m.faces == v).any(axis=1))
        assert np.all(labels[faces] == c)
    # the 12-face cube has no interior vertex: pins fall back to distinct best-normal vertices
    m = _load(shared_mesh("cad_unit_cube.stl"))
    assert len(set(pins_from_labels(m, graphcut_labels(m)).tolist())) == 6


def test_label_pins_on_chart_borders_agree_with_the_labeling(tmp_path):
    """The 12-triangle cube has no interior vertex: every pin is a corner touching 3 labels. Its
    values are +1 on all of them, so pins imposed on the labels initializer's tie field leave
    its cut as it was."""
    import trimesh

    from relupipe.field.init import field_from_labels
    from relupipe_builtins.stages.label_pins import LabelPins
    from relupipe.field.cut import cut_by_field

    m = Mesh.from_trimesh(trimesh.creation.box())
    labels = np.argmax(m.face_normals @ LABEL_AXES.T, axis=1)
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    LabelPins().run(state)
    pins = state.pins
    assert state.metrics["pins"]["on_chart_borders"] == 6
    assert np.all((pins.values == 1.0).sum(axis=1) == 3) and np.all(np.diag(pins.values) == 1.0)
    start = field_from_labels(m, labels, smooth=0, ties=True)

    def mislabelled_area(f):
        cut = cut_by_field(m, f).mesh
        sub = cut.face_attributes
        return cut.face_areas[sub["label"] != labels[sub["parent"]]].sum() / m.area

    f = start.copy()
    f[pins.vertices] = pins.values
    # on this coarse cube every vertex is a corner and the start's tie offsets leave ~1e-4 of the
    # area to other labels; the border pins (exact ties) add nothing to that
    assert mislabelled_area(f) <= mislabelled_area(start) + 1e-12
    thesis = start.copy()  # +1 own / -1 elsewhere at the same vertices moves the boundaries
    thesis[pins.vertices] = 2 * np.eye(6) - 1
    assert mislabelled_area(thesis) > 1e-2


def test_extra_costs_and_start_labels():
    import trimesh

    m = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2))
    plain = graphcut_labels(m)
    extra = np.zeros((m.n_faces, 6))
    extra[:, 4] = 10.0  # +Z costs more than any data cost (range: fidelity = 3) everywhere
    labels = graphcut_labels(m, extra_costs=extra)
    assert 4 in plain and 4 not in labels
    assert np.mean(labels[plain != 4] == plain[plain != 4]) > 0.95
    # starting from the plain cut's labels, the expansion has nothing to change
    assert np.array_equal(graphcut_labels(m, init_labels=plain), plain)

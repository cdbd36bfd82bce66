"""relupipe.polycube.charts (chart graph, validity, metrics) and the charts stage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import SAMPLES, shared_mesh
from relupipe.polycube.charts import boundary_planarity, chart_graph, corner_validity, labeling_metrics
from relupipe.mesh.generators import icosphere
from relupipe.mesh.io import read_mesh
from relupipe.state import LABEL_AXES, State
from relupipe_builtins.stages.charts import Charts


def normal_labels(mesh) -> np.ndarray:
    return np.argmax(mesh.face_normals @ LABEL_AXES.T, axis=1)


def test_corner_rules():
    # counts of boundary edges of axis X, Y, Z, and between opposite labels
    xyz = [1, 1, 1, 0]
    xxyy = [2, 2, 0, 0]
    xyzx = [2, 1, 1, 0]
    xxx = [3, 0, 0, 0]
    opp = [1, 1, 0, 1]
    six = [2, 2, 2, 0]
    vf = corner_validity([xyz, xxyy, xyzx, xxx, opp, six], "validity_first")
    assert vf.tolist() == [True, True, False, False, False, True]
    strict = corner_validity([xyz, xxyy, xyzx, xxx, opp, six], "strict")
    assert strict.tolist() == [True, False, False, False, False, False]
    with pytest.raises(ValueError):
        corner_validity([xyz], "nope")


def test_unit_cube_by_normals():
    mesh = read_mesh(shared_mesh("cad_unit_cube.stl"))
    labels = normal_labels(mesh)
    g = chart_graph(mesh, labels)
    assert g.n_charts == 6 and len(g.boundaries) == 12 and g.n_corners == 8
    assert g.valid and np.all(g.corner_valence == 3)
    assert all(len(n) == 4 for n in g.chart_neighbors)
    assert sorted(g.chart_label.tolist()) == [0, 1, 2, 3, 4, 5]
    m = labeling_metrics(mesh, labels, g)
    assert m["fidelity"] == pytest.approx(1.0)
    assert m["fidelity_evocube"] == pytest.approx(0.0, abs=1e-12)
    assert m["fidelity_validity_first"] == pytest.approx(1.0)
    assert m["planarity_rms_max"] < 1e-12  # cube edges are straight
    assert m["area_fraction"]["+X"] == pytest.approx(1 / 6)
    assert m["n_tiny_charts"] == 0 and m["valid"] is True


def test_lblock_by_normals_is_valid():
    mesh = read_mesh(SAMPLES / "lblock.obj")
    g = chart_graph(mesh, normal_labels(mesh))
    assert g.n_charts == 8  # top, bottom, 6 sides of the L prism
    assert g.valid, g.validity
    assert g.n_corners == 12  # 6 top + 6 bottom corners of the L
    assert np.all(g.corner_valence == 3)


def test_invalid_charts_boundaries_and_fidelity_forms():
    mesh = icosphere(subdivisions=3)
    c = mesh.vertices[mesh.faces].mean(axis=1)
    labels = np.stack([c[:, 0], -c[:, 0], c[:, 1], -c[:, 1], c[:, 2], -c[:, 2]], axis=1).argmax(1)
    # an island of -Z inside +Z: one neighbour only, and opposite to it
    near_pole = np.linalg.norm(c - np.array([0, 0, 1.0]), axis=1) < 0.25
    labels = labels.copy()
    labels[near_pole] = 5
    g = chart_graph(mesh, labels)
    assert g.n_charts == 7 and len(g.boundaries) == 13
    assert g.validity["invalid_boundaries"] == 1 and g.validity["invalid_charts"] == 1
    assert not g.valid
    island = g.face_chart[np.flatnonzero(near_pole)[0]]
    assert g.chart_neighbors[island].tolist() == [g.face_chart[np.flatnonzero(labels == 4)[0]]]
    b = int(np.flatnonzero((g.boundaries.charts == island).any(1))[0])
    assert g.boundaries.closed[b] and g.boundaries.axis[b] == -1
    m = labeling_metrics(mesh, labels, g, tiny_chart_fraction=0.02)
    assert m["n_tiny_charts"] == 1  # the island covers < 2% of the sphere
    # the three fidelity forms agree on their definitions
    dots = np.einsum("ij,ij->i", mesh.face_normals, LABEL_AXES[labels])
    assert m["fidelity"] == pytest.approx(np.sum(dots * mesh.face_areas) / mesh.area)
    assert m["fidelity_evocube"] == pytest.approx(np.mean(1 - dots))
    assert m["fidelity_validity_first"] == pytest.approx(np.mean((dots + 1) / 2))


def test_planarity_of_known_polylines():
    from relupipe.polycube.charts import Boundaries

    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    circle = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], axis=1)
    wavy = circle.copy()
    wavy[:, 2] = 0.01 * np.where(np.arange(50) % 2 == 0, 1.0, -1.0)
    pts = np.concatenate([circle, wavy])
    b = Boundaries(vertices=np.arange(100), points=pts, offsets=np.array([0, 50, 100]),
                   charts=np.zeros((2, 2), int), labels=np.array([[0, 2], [0, 2]]), axis=np.array([2, 2]),
                   closed=np.array([True, True]), edges=np.zeros((0, 2), int), edge_boundary=np.zeros(0, int))
    rms = boundary_planarity(b, diagonal=2.0)
    assert rms[0] < 1e-15
    assert rms[1] == pytest.approx(0.01 / 2.0, rel=1e-6)


def test_trivial_boundaries_are_left_out_of_the_nontrivial_planarity_mean():
    mesh = icosphere(subdivisions=3)
    labels = normal_labels(mesh)
    base = labeling_metrics(mesh, labels)
    # one face relabelled inside a chart: a 3-point closed boundary, planar whatever its shape
    f = int(np.argmax(mesh.face_normals[:, 2]))  # at the +Z pole
    adj = mesh.face_adjacency
    nbrs = adj[(adj == f).any(axis=1)].ravel()
    assert (labels[nbrs] == 4).all()
    speckled = labels.copy()
    speckled[f] = 0
    m = labeling_metrics(mesh, speckled)
    assert m["n_boundaries"] == base["n_boundaries"] + 1
    assert m["n_boundaries_trivial"] == base["n_boundaries_trivial"] + 1
    rms = np.asarray(m["planarity_rms"])
    assert rms[np.diff(chart_graph(mesh, speckled).boundaries.offsets) < 4].max() < 1e-15
    # the plain mean drops (one more zero), the mean over boundaries of >= 4 points does not
    assert m["planarity_rms_mean"] < base["planarity_rms_mean"]
    assert m["planarity_rms_mean_nontrivial"] == pytest.approx(base["planarity_rms_mean_nontrivial"])
    assert base["planarity_rms_mean_nontrivial"] > 0


def test_charts_stage_on_face_labels(tmp_path):
    mesh = read_mesh(SAMPLES / "lblock.obj")
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    state.labels = normal_labels(mesh)
    Charts().run(state)
    assert state.cut_mesh.n_faces == mesh.n_faces
    assert state.cut_mesh.face_attributes["chart"].max() == 7
    m = state.metrics["charts"]
    assert m["valid"] is True and state.metrics["valid"] is True and m["n_charts"] == 8
    data = json.loads((tmp_path / "charts.json").read_text())
    assert data["corner_rule"] == "validity_first" and len(data["charts"]) == 8
    assert all(c["valid"] for c in data["corners"])
    json.dumps(state.metrics)  # JSON-able


def test_strict_rule_option(tmp_path):
    mesh = icosphere(subdivisions=2)
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    state.labels = normal_labels(mesh)
    Charts(Charts.Config(corner_rule="strict", write=False)).run(state)
    assert state.charts.corner_rule == "strict"
    assert state.metrics["charts"]["invalid_corners"] == state.metrics["charts"]["invalid_corners_strict"]
    assert not (tmp_path / "charts.json").exists()


def test_labels_changed_after_the_cut_are_charted(tmp_path):
    from relupipe_builtins.stages.boundaries import Boundaries

    mesh = icosphere(subdivisions=2)
    X = mesh.vertices
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    state.field = np.stack([X[:, 0], -X[:, 0], X[:, 1], -X[:, 1], X[:, 2], -X[:, 2]], axis=1)
    Boundaries(Boundaries.Config(write=False)).run(state)
    state.labels = normal_labels(mesh) * 0 + 4  # a "repair" relabels everything +Z
    Charts(Charts.Config(write=False)).run(state)
    m = state.metrics["charts"]
    assert m["source"] == "labels (changed after the cut)" and m["n_charts"] == 1
    assert state.cut_mesh.n_faces == mesh.n_faces

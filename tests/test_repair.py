"""Validity repair of per-face labelings (plugins/stages/repair.py)."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, State
from relupipe_builtins.stages.repair import Repair
from relupipe.polycube.repair import FaceChartGraph, fix_opposite_boundaries, repair_labels


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    import trimesh

    return Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3))


def centroid_labels(m: Mesh) -> np.ndarray:
    c = m.vertices[m.faces].mean(axis=1)
    return np.argmax(c @ LABEL_AXES.T, axis=1)


def cap(m: Mesh, direction, cos_min: float) -> np.ndarray:
    c = m.vertices[m.faces].mean(axis=1)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    return np.flatnonzero(c @ np.asarray(direction, float) > cos_min)


def test_graph_of_a_valid_labeling(sphere):
    g = FaceChartGraph(sphere, centroid_labels(sphere))
    assert g.n_charts == 6 and g.valid
    assert len(g.pairs) == 12 and np.all(g.n_neighbours == 4)
    assert len(g.corner_vertices) == 8


def test_valid_labeling_is_left_alone(sphere):
    labels = centroid_labels(sphere)
    new, report = repair_labels(sphere, labels)
    assert np.array_equal(new, labels) and report["rounds"] == 0


def test_opposite_island_is_removed(sphere):
    labels = centroid_labels(sphere)
    bad = labels.copy()
    bad[cap(sphere, [0, 0, 1], 0.97)] = 5  # a -Z island inside +Z: opposite boundary, 1 neighbour
    g = FaceChartGraph(sphere, bad)
    assert len(g.invalid_pairs) == 1 and not g.valid
    new, report = repair_labels(sphere, bad)
    assert report["after"]["valid"] and np.array_equal(new, labels)


def test_chart_with_three_neighbours_is_merged(sphere):
    labels = centroid_labels(sphere)
    bad = labels.copy()
    # a small +X patch at the corner of -X, +Y and +Z touches three charts
    corner = np.array([-1.0, 1.0, 1.0]) / np.sqrt(3)
    patch = cap(sphere, corner, 0.985)
    bad[patch] = 0  # +X next to -X: also an opposite boundary
    g = FaceChartGraph(sphere, bad)
    assert not g.valid
    assert g.n_neighbours[g.chart[patch[0]]] == 3
    new, report = repair_labels(sphere, bad)
    assert report["after"]["valid"] and report["after"]["charts"] == 6


def test_tiny_chart_is_merged(sphere):
    labels = centroid_labels(sphere)
    bad = labels.copy()
    f = np.argmax(sphere.vertices[sphere.faces].mean(axis=1)[:, 0])  # one face of +X relabeled +Y
    bad[f] = 2
    assert FaceChartGraph(sphere, bad).n_charts == 7
    new, report = repair_labels(sphere, bad)
    assert report["after"]["valid"] and np.array_equal(new, labels)
    assert report["operators"]["small_charts"] >= 1


def test_opposite_boundary_gets_an_orthogonal_strip(sphere):
    # two hemispheres +X / -X: one long boundary between opposite labels
    c = sphere.vertices[sphere.faces].mean(axis=1)
    labels = np.where(c[:, 0] > 0, 0, 1)
    g = FaceChartGraph(sphere, labels)
    assert len(g.invalid_pairs) == 1
    new, n = fix_opposite_boundaries(sphere, labels, g)
    assert n == 1
    g2 = FaceChartGraph(sphere, new)
    assert len(g2.invalid_pairs) == 0
    strip = new != labels
    assert strip.any() and np.all(new[strip] // 2 != 0)  # strip label is a Y or Z label


def test_stage(tmp_path, sphere):
    state = State(out_dir=tmp_path)
    state.mesh = sphere
    labels = centroid_labels(sphere)
    labels[cap(sphere, [0, 0, 1], 0.97)] = 5
    state.labels = labels
    Repair().run(state)
    assert state.metrics["repair"]["after"]["valid"]
    assert not state.metrics["repair"]["before"]["valid"]


def test_schedule_tries_merge_areas_in_turn(sphere):
    from relupipe.polycube.repair import repair_with_schedule

    labels = centroid_labels(sphere)
    bad = labels.copy()
    bad[cap(sphere, [0, 0, 1], 0.97)] = 5
    new, report = repair_with_schedule(sphere, bad, merge_areas=(0.0, 0.05))
    assert report["after"]["valid"] and np.array_equal(new, labels)
    assert report["tries"] >= 1


def test_stage_options_validate():
    from relupipe_builtins.stages.repair import RepairConfig

    assert RepairConfig().max_merge_area == [0.01, 0.02, 0.05]
    with pytest.raises(Exception):
        RepairConfig(max_merge_area=[])


def test_stage_falls_back_to_last_valid_labeling(tmp_path, sphere):
    state = State(out_dir=tmp_path)
    state.mesh = sphere
    good = centroid_labels(sphere)
    state.labels = good.copy()
    Repair().run(state)  # valid: remembered
    c = sphere.vertices[sphere.faces].mean(axis=1)
    state.labels = np.where(c[:, 0] > 0, 0, 1)  # hopeless with no rounds allowed
    Repair(Repair.Config(max_rounds=0)).run(state)
    assert state.metrics["repair"].get("fallback") and np.array_equal(state.labels, good)


def test_only_invalid_charts_are_merged_when_merging_all_small_ones_breaks_validity(sphere):
    from relupipe.polycube.repair import relabel_small_charts

    labels = centroid_labels(sphere)
    bad = labels.copy()
    bad[cap(sphere, [0, 0, 1], 0.97)] = 0  # a +X island inside +Z: one neighbour
    g = FaceChartGraph(sphere, bad)
    # with tiny_area 0.5 all seven charts count as tiny; only the island is invalid
    merged_all, n_all = relabel_small_charts(sphere, bad, g, tiny_area=0.5, max_merge_area=0.01)
    assert n_all > 1 and not FaceChartGraph(sphere, merged_all).valid
    merged, n = relabel_small_charts(sphere, bad, g, tiny_area=0.5, max_merge_area=0.01, only_invalid=True)
    assert n == 1 and np.array_equal(merged, labels)
    # the repair loop falls back to that when the full merge makes things worse
    new, report = repair_labels(sphere, bad, tiny_area=0.5, max_merge_area=0.01)
    assert report["after"]["valid"] and np.array_equal(new, labels)


def test_subdivided_spot_graph_cut_is_repaired(tmp_path):
    """Spot, subdivided to 2% edges: merging its tiny charts all at once made two opposite
    boundaries; merging only its one surrounded chart is valid."""
    from conftest import shared_mesh
    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe_builtins.stages.subdivide import Subdivide, SubdivideConfig
    from relupipe.mesh.io import read_mesh

    state = State(out_dir=tmp_path)
    state.mesh = read_mesh(shared_mesh("org_spot.obj"))
    Subdivide(SubdivideConfig(method="midpoint", edge_percent=2.0, iterations=12)).run(state)
    labels = graphcut_labels(state.mesh)
    assert not FaceChartGraph(state.mesh, labels).valid
    new, report = repair_labels(state.mesh, labels, max_merge_area=0.01)
    assert report["after"]["valid"]
    assert report["after"]["charts"] >= report["before"]["charts"] - 3


def test_chart_too_large_to_merge_is_relabeled_by_graph_cut(sphere):
    """A -X island covering the +Z cap (5% of the area, one neighbour) is above the merge
    area: the schedule relabels it by graph cut with -X forbidden, which gives +Z back."""
    from relupipe.polycube.repair import repair_with_schedule

    labels = centroid_labels(sphere)
    bad = labels.copy()
    bad[cap(sphere, [0, 0, 1], 0.9)] = 1
    g = FaceChartGraph(sphere, bad)
    island = g.chart[cap(sphere, [0, 0, 1], 0.9)[0]]
    assert g.n_neighbours[island] == 1 and g.chart_area[island] / g.chart_area.sum() > 0.04
    plain, _ = repair_labels(sphere, bad, max_merge_area=0.01)
    assert not FaceChartGraph(sphere, plain).valid
    new, report = repair_with_schedule(sphere, bad, merge_areas=(0.01,))
    assert report["after"]["valid"] and report["operators"]["graphcut"] >= 1
    assert np.mean(new == labels) > 0.99


# --- the penalized re-cut (repair recut) ------------------------------------------------------


def noisy_sphere(noise: float = 0.02, seed: int = 1) -> Mesh:
    """An icosphere (5,120 faces) with radial noise: graph cut leaves ~140 charts, most invalid."""
    from relupipe.mesh.generators import icosphere

    s = icosphere(1000)
    r = 1.0 + noise * np.random.default_rng(seed).standard_normal((len(s.vertices), 1))
    return Mesh(s.vertices * r, s.faces)


def test_recut_is_kept_when_it_fits_the_normals_better(tmp_path):
    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe_builtins.stages.repair import RepairConfig
    from relupipe.polycube.repair import repair_with_schedule
    from relupipe.polycube.charts import label_fidelity

    m = noisy_sphere()
    labels = graphcut_labels(m)
    assert not FaceChartGraph(m, labels).valid
    merged, _ = repair_with_schedule(m, labels)
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    Repair(RepairConfig(recut=True)).run(state)
    report = state.metrics["repair"]
    assert report["kept"] == "recut" and report["recut"]["valid"] and FaceChartGraph(m, state.labels).valid
    assert label_fidelity(m, state.labels) > label_fidelity(m, merged) + 0.003  # 0.765 against 0.760


def test_recut_stops_without_progress_and_the_repair_stays(tmp_path):
    """A 45-degree L-block: the re-cut never gets below its first invalidity count."""
    from scipy.spatial.transform import Rotation

    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe_builtins.stages.repair import RepairConfig
    from relupipe.polycube.repair import penalized_graphcut, repair_with_schedule
    from relupipe.mesh.generators import lblock

    b = lblock()
    m = Mesh(b.vertices @ Rotation.from_euler("x", 45, degrees=True).as_matrix().T, b.faces)
    labels = graphcut_labels(m)
    _, report = penalized_graphcut(m, labels, patience=10)
    assert report["stopped"] == "no progress" and not report["valid"] and report["iterations"] < 60
    merged, _ = repair_with_schedule(m, labels)
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    Repair(RepairConfig(recut=True)).run(state)
    assert "kept" not in state.metrics["repair"] and np.array_equal(state.labels, merged)


def test_restore_charts_puts_a_better_fitting_chart_back(sphere):
    from relupipe.polycube.repair import restore_charts
    from relupipe.polycube.charts import label_fidelity

    labels = centroid_labels(sphere)
    worse = labels.copy()
    c = sphere.vertices[sphere.faces].mean(axis=1)
    worse[(labels == 4) & (c[:, 0] > 0.45 * np.linalg.norm(c, axis=1))] = 0  # +X grows into +Z: valid, fits worse
    assert FaceChartGraph(sphere, worse).valid and label_fidelity(sphere, worse) < label_fidelity(sphere, labels)
    new, kept = restore_charts(sphere, worse, labels)
    assert kept == 1 and np.array_equal(new, labels)
    # a reference chart that would break validity (an island) is not put back
    island = labels.copy()
    island[cap(sphere, [1, 0, 0], 0.99)] = 2
    new, kept = restore_charts(sphere, labels, island)
    assert kept == 0 and np.array_equal(new, labels)


def test_octopus_recut_keeps_the_tentacles(tmp_path):
    """Octopus, as loaded (898 faces): merging its invalid charts loses whole tentacles."""
    from conftest import shared_mesh
    from relupipe.polycube.graphcut import graphcut_labels
    from relupipe_builtins.stages.repair import RepairConfig
    from relupipe.polycube.repair import repair_with_schedule
    from relupipe.polycube.charts import label_fidelity
    from relupipe.mesh.io import read_mesh

    m = read_mesh(shared_mesh("tet_octopus_low.mesh"))
    labels = graphcut_labels(m)
    merged, _ = repair_with_schedule(m, labels)
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    Repair(RepairConfig(recut=True)).run(state)
    assert FaceChartGraph(m, state.labels).valid
    assert label_fidelity(m, merged) < 0.55 and label_fidelity(m, state.labels) > 0.75  # 0.519 -> 0.774


def test_chart_graphs_keeps_the_last_labelings_graphs(sphere):
    from relupipe.polycube.repair import ChartGraphs

    graphs = ChartGraphs(sphere, size=2)
    a, b, c = centroid_labels(sphere), np.zeros(sphere.n_faces, dtype=np.int64), np.ones(sphere.n_faces, dtype=np.int64)
    ga = graphs(a)
    assert graphs(a.copy()) is ga  # by the labels, not the array
    assert ga.n_charts == FaceChartGraph(sphere, a).n_charts == 6
    gb = graphs(b)
    graphs(a)  # a used last: b is the least recently used
    graphs(c)  # b out
    assert graphs(a) is ga
    assert graphs(b) is not gb  # rebuilt; c out
    graphs(c)  # a out
    assert graphs(a) is not ga

def test_repair_with_chart_graphs_gives_the_same_labels(sphere):
    from relupipe.polycube.repair import ChartGraphs

    rng = np.random.default_rng(3)
    graphs = ChartGraphs(sphere, size=4)
    for _ in range(4):
        labels = centroid_labels(sphere)
        for direction in rng.normal(size=(3, 3)):
            labels[cap(sphere, direction / np.linalg.norm(direction), 0.97)] = rng.integers(0, 6)
        plain, plain_report = repair_labels(sphere, labels, max_merge_area=0.02)
        shared, shared_report = repair_labels(sphere, labels, max_merge_area=0.02, graphs=graphs)
        assert np.array_equal(plain, shared) and plain_report == shared_report


def test_chart_components_match_scipys_public_function_with_or_without_its_private_traversal(sphere, monkeypatch):
    """Charts come from scipy's private undirected traversal when it is there; a scipy without
    it (or with another signature) gets the public ``connected_components``: the same charts,
    numbered by their lowest face, on random labelings."""
    import sys

    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from relupipe.polycube.repair import same_label_components

    fa = sphere.face_adjacency
    rng = np.random.default_rng(3)
    for _ in range(5):
        labels = rng.integers(0, 3, sphere.n_faces)
        same = labels[fa[:, 0]] == labels[fa[:, 1]]
        g = sp.coo_matrix((np.ones(int(same.sum())), (fa[same, 0], fa[same, 1])), shape=(sphere.n_faces,) * 2)
        n_ref, comp_ref = connected_components(g, directed=False)
        n, comp = same_label_components(sphere, same)
        assert n == n_ref and np.array_equal(comp, comp_ref)
        monkeypatch.setitem(sys.modules, "scipy.sparse.csgraph._traversal", None)  # import fails
        n2, comp2 = same_label_components(sphere, same)
        monkeypatch.undo()
        assert n2 == n_ref and np.array_equal(comp2, comp_ref)

"""The polycube stage: exact chart planarity, no flips, Evocube's distortion measures."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import shared_mesh
from relupipe_builtins.stages.polycube import Polycube
from relupipe.polycube.deform import _axis_system, polycube_deform
from relupipe.polycube.quality import map_distortion, orientation_check, polycube_metrics, singular_values_2x2
from relupipe.polycube.charts import face_charts as chart_ids_and_count
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, State


def face_charts(mesh, labels):
    return chart_ids_and_count(mesh, labels)[0]


def coordinate_field(V):
    return np.stack([V[:, 0], -V[:, 0], V[:, 1], -V[:, 1], V[:, 2], -V[:, 2]], axis=1)


def icosphere_cut(level: int) -> Mesh:
    """Icosphere cut along the exact boundaries of the coordinate field (6 charts)."""
    from relupipe.field.cut import cut_by_field

    m = Mesh.from_trimesh(trimesh.creation.icosphere(level))
    return cut_by_field(m, coordinate_field(m.vertices)).mesh


def cube_sphere(level: int) -> tuple[Mesh, np.ndarray]:
    """A subdivided cube projected on the unit sphere; each face labelled by the argmax of
    its centroid's coordinates (the cube face it came from), so boundaries follow edges."""
    tm = trimesh.creation.box(extents=(2, 2, 2))
    for _ in range(level):
        tm = tm.subdivide()
    V = tm.vertices / np.linalg.norm(tm.vertices, axis=1, keepdims=True)
    m = Mesh(V, tm.faces)
    return m, np.argmax(m.vertices[m.faces].mean(1) @ LABEL_AXES.T, axis=1)


def argmax_labels(mesh: Mesh) -> np.ndarray:
    return np.argmax(mesh.face_normals @ LABEL_AXES.T, axis=1)


def assert_polycube(mesh: Mesh, labels: np.ndarray, V: np.ndarray, tol: float = 1e-6):
    """Every chart planar and perpendicular to its axis; no flipped or degenerate face."""
    charts = face_charts(mesh, labels)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    axis = labels // 2
    coord = V[mesh.faces, axis[:, None]]  # (M, 3) coordinate of each corner along the axis
    for c in np.unique(charts):
        vals = coord[charts == c]
        assert np.ptp(vals) <= tol * diag, f"chart {c} not planar: spread {np.ptp(vals) / diag:.2e}"
    poly = Mesh(V, mesh.faces)
    dots = np.einsum("ij,ij->i", poly.face_normals, LABEL_AXES[labels])
    assert np.all(dots > 1 - tol), f"min n.axis {dots.min()}"
    chk = orientation_check(V, mesh.faces, labels, diag)
    assert chk["flipped"].sum() == 0 and chk["degenerate"].sum() == 0


# --- distortion formulas -------------------------------------------------------------------
def test_singular_values_2x2_match_numpy():
    J = np.random.default_rng(0).normal(size=(200, 2, 2))
    s1, s2 = singular_values_2x2(J)
    ref = np.linalg.svd(J, compute_uv=False)
    np.testing.assert_allclose(s1, ref[:, 0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(s2, ref[:, 1], rtol=1e-9, atol=1e-12)


def test_identity_and_similarity_have_distortion_one():
    m = Mesh.from_trimesh(trimesh.creation.icosphere(2))
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(1).random(3))[:3, :3]
    for V2 in (m.vertices, 3.7 * m.vertices @ R.T + 5.0):  # identity; rotation + scale + shift
        d = map_distortion(m.vertices, V2, m.faces)
        for key in ("area", "angle", "isometric", "stretch"):
            assert d[key] == pytest.approx(1.0, abs=1e-9), key


def test_distortion_of_an_affine_map_matches_closed_form():
    # a planar grid mapped by a general linear map L: every triangle has J = L restricted to the
    # plane, whose singular values (after scaling to equal area) give the four measures
    tm = trimesh.creation.box().subdivide()
    grid = Mesh(tm.vertices, tm.faces)
    top = grid.face_normals[:, 2] > 0.99
    V = grid.vertices.copy()
    V[:, 2] = 0.0
    F = grid.faces[top]
    L = np.array([[2.0, 0.7, 0.0], [0.1, 0.8, 0.0], [0.3, -0.4, 1.0]])
    s = np.linalg.svd(L[:, :2], compute_uv=False)  # the plane z = 0 is spanned by e_x, e_y
    s = s / np.sqrt(s[0] * s[1])  # equal total area: s1 s2 = 1
    s1, s2 = s
    d = map_distortion(V, V @ L.T, F)
    assert d["area"] == pytest.approx(0.5 * (s1 * s2 + 1 / (s1 * s2)), rel=1e-10)  # = 1
    assert d["angle"] == pytest.approx(0.5 * (s1 / s2 + s2 / s1), rel=1e-10)
    assert d["isometric"] == pytest.approx(max(s1, 1 / s2), rel=1e-10)
    assert d["stretch"] == pytest.approx(1.0 / (0.5 * (s1**2 + s2**2)) ** 2, rel=1e-10)
    assert d["angle"] > 1.1


def test_area_distortion_of_a_nonuniform_map():
    # two triangles of equal area, one scaled by 2 (area x4), one kept: after rescaling to
    # equal total area (factor k^2 = 2/5) the area ratios are 8/5 and 2/5
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [11, 0, 0], [10, 1, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    V2 = V.copy()
    V2[3:] = V[3] + 2.0 * (V[3:] - V[3])
    d = map_distortion(V, V2, F)
    expected = np.mean([0.5 * (r + 1 / r) for r in (2 / 5, 8 / 5)])
    assert d["area"] == pytest.approx(expected, rel=1e-12)
    assert d["angle"] == pytest.approx(1.0, abs=1e-12)


def test_orientation_check_sees_a_flipped_triangle():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]])
    F = np.array([[0, 1, 2], [0, 2, 1], [0, 1, 3]])
    chk = orientation_check(V, F, np.array([4, 4, 4]), 1.0)  # all +Z
    assert chk["flipped"].tolist() == [False, True, False]
    assert chk["degenerate"].tolist() == [False, False, True]


# --- the deformation -----------------------------------------------------------------------
@pytest.mark.parametrize("level", [2, 3])
def test_icosphere_coordinate_field_cut_gives_a_flip_free_cube(level):
    cut = icosphere_cut(level)
    labels = cut.face_attributes["label"]
    V, info = polycube_deform(cut, labels)
    assert_polycube(cut, labels, V)
    m = polycube_metrics(cut.vertices, V, cut.faces, labels, face_charts(cut, labels))
    assert m["n_charts"] == 6 and m["flipped"] == 0
    assert 1.0 <= m["area_distortion"] < 1.02 and 1.0 <= m["angle_distortion"] < 1.03


def test_cube_sphere_gives_a_flip_free_cube():
    m, labels = cube_sphere(3)
    V, _ = polycube_deform(m, labels)
    assert_polycube(m, labels, V)


def test_icosphere_face_argmax_labeling_no_flips_degenerate_only_where_forced():
    # with a per-face labeling, a face whose three vertices all touch one chart of another
    # axis (a zig-zag "tooth") must collapse: its vertices share two coordinates. Those and
    # only those are degenerate; nothing flips.
    m = Mesh.from_trimesh(trimesh.creation.icosphere(3))
    labels = argmax_labels(m)
    charts = face_charts(m, labels)
    forced = np.zeros(m.n_faces, dtype=bool)
    for d in range(3):
        var, n_groups = _axis_system(m.n_vertices, m.faces, labels, charts, d)
        fv = var[m.faces]
        forced |= (fv < n_groups).all(1) & (fv[:, 0] == fv[:, 1]) & (fv[:, 1] == fv[:, 2]) & (labels // 2 != d)
    V, _ = polycube_deform(m, labels, charts)
    chk = orientation_check(V, m.faces, labels, m.bbox_diagonal)
    assert chk["flipped"].sum() == 0
    np.testing.assert_array_equal(chk["degenerate"], forced)
    assert forced.sum() > 0
    met = polycube_metrics(m.vertices, V, m.faces, labels, charts)
    assert met["degenerate"] == forced.sum() and met["area_distortion"] > 1e3  # capped collapse
    assert 1.0 <= met["nondegenerate_distortion"]["area"] < 1.05


def test_axis_solve_is_the_least_squares_minimizer_and_a_refactorization_matches_a_fresh_one():
    """One axis's factorized solve against a dense solve of the same normal equations, and the
    numeric refactorization after reweighting (same pattern) against a fresh factorization."""
    from relupipe.polycube.deform import _AxisSolver, _edge_weights

    m = Mesh.from_trimesh(trimesh.creation.icosphere(2))
    labels = argmax_labels(m)
    charts = face_charts(m, labels)
    F, V0 = m.faces, m.vertices
    I, J = F[:, [0, 1, 2]].ravel(), F[:, [1, 2, 0]].ravel()
    w = _edge_weights(V0, F, "cotan").ravel()
    var, _ = _axis_system(m.n_vertices, F, labels, charts, 0)
    n = int(var.max()) + 1
    t = np.random.default_rng(0).normal(size=len(I))

    def dense(w):  # minimize sum w (z_vi - z_vj - t)^2 + lam |z - z0|^2
        keep = var[I] != var[J]
        G = np.zeros((keep.sum(), n))
        G[np.arange(keep.sum()), var[I][keep]] = 1
        G[np.arange(keep.sum()), var[J][keep]] -= 1
        A = G.T @ (w[keep, None] * G)
        lam = 1e-3 * np.diag(A).mean()
        z0 = np.bincount(var, weights=V0[:, 0], minlength=n) / np.bincount(var, minlength=n)
        return np.linalg.solve(A + lam * np.eye(n), G.T @ (w[keep] * t[keep]) + lam * z0)[var]

    first = _AxisSolver(var, n, I, J, w, V0[:, 0], 1e-3)
    np.testing.assert_allclose(first.solve(t), dense(w), rtol=1e-9, atol=1e-9)
    w2 = w * np.random.default_rng(1).uniform(1, 100, size=len(w))
    again = _AxisSolver(var, n, I, J, w2, V0[:, 0], 1e-3, first)
    assert again.factor is first.factor  # refactorized in place
    np.testing.assert_allclose(again.solve(t), dense(w2), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(again.solve(t), _AxisSolver(var, n, I, J, w2, V0[:, 0], 1e-3).solve(t),
                               rtol=1e-12, atol=1e-12)


def test_unit_cube_is_its_own_polycube():
    from relupipe.mesh.io import read_mesh

    m = read_mesh(shared_mesh("cad_unit_cube.stl"))
    labels = argmax_labels(m)
    V, _ = polycube_deform(m, labels)
    assert_polycube(m, labels, V)
    np.testing.assert_allclose(V, m.vertices, atol=1e-9)
    d = map_distortion(m.vertices, V, m.faces)
    assert d["area"] == pytest.approx(1.0) and d["angle"] == pytest.approx(1.0)


def test_mambo_b0_polycube_flat_and_flip_free():
    from relupipe.mesh.io import read_mesh

    m = read_mesh(shared_mesh("cad_mambo_B0_surface.obj"))
    assert m.n_faces == 19964
    labels = argmax_labels(m)
    V, _ = polycube_deform(m, labels)
    assert_polycube(m, labels, V)
    met = polycube_metrics(m.vertices, V, m.faces, labels, face_charts(m, labels))
    # fastbndpolycube on a valid B0 labeling: area 1.0069, angle 1.0072, 4 flips
    assert met["flipped"] == 0 and met["degenerate"] == 0
    assert met["area_distortion"] < 1.01 and met["angle_distortion"] < 1.01


def test_invalid_labeling_with_opposite_neighbours_still_planar():
    # +Z and -Z side by side on a flat strip: both charts share a vertex row, so they are
    # merged into one plane (the labeling is invalid, the solve must not break)
    tm = trimesh.creation.box(extents=(2, 1, 1)).subdivide().subdivide()
    m = Mesh(tm.vertices, tm.faces)
    labels = argmax_labels(m)
    top = labels == 4
    labels[top & (m.vertices[m.faces].mean(1)[:, 0] > 0)] = 5
    V, _ = polycube_deform(m, labels, max_iterations=3)
    assert np.all(np.isfinite(V))
    z = V[m.faces[labels // 2 == 2], 2]
    tops = V[m.faces[top], 2]
    assert np.ptp(tops) <= 1e-9 * m.bbox_diagonal and z.size


# --- the stage -----------------------------------------------------------------------------
def test_stage_on_a_cut_mesh_writes_polycube_obj_with_the_same_faces(tmp_path):
    from relupipe.mesh.io import read_mesh

    cut = icosphere_cut(2)
    cut.face_attributes["chart"] = face_charts(cut, cut.face_attributes["label"])
    state = State(out_dir=tmp_path)
    state.cut_mesh = cut
    Polycube().run(state)
    poly = state.polycube
    np.testing.assert_array_equal(poly.faces, cut.faces)
    np.testing.assert_array_equal(poly.face_attributes["label"], cut.face_attributes["label"])
    met = state.metrics["polycube"]
    for key in ("area_distortion", "angle_distortion", "isometric_distortion", "stretch",
                "flipped", "degenerate", "chart_flatness", "n_charts"):
        assert key in met
    assert met["flipped"] == 0 and met["chart_flatness"] <= 1e-6 and met["n_charts"] == 6
    back = read_mesh(tmp_path / "polycube.obj")
    np.testing.assert_array_equal(back.faces, cut.faces)
    np.testing.assert_allclose(back.vertices, poly.vertices, atol=1e-12)
    assert "polycube.obj" in state.files


def test_stage_falls_back_to_mesh_and_labels(tmp_path):
    m, labels = cube_sphere(2)
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    Polycube(Polycube.Config(filename="")).run(state)
    assert state.polycube.n_faces == m.n_faces
    assert state.metrics["polycube"]["flipped"] == 0
    assert not (tmp_path / "polycube.obj").exists()


def test_stage_without_labels_says_what_is_missing(tmp_path):
    from relupipe.errors import StageError

    state = State(out_dir=tmp_path)
    state.mesh = Mesh.from_trimesh(trimesh.creation.icosphere(1))
    with pytest.raises(StageError, match="labels"):
        Polycube().run(state)

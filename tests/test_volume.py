"""Tets, volumetric polycube map and hex extraction (relupipe.volume), on small meshes."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe.polycube.charts import face_charts
from relupipe.mesh import Mesh
from relupipe.mesh.io import read_mesh
from relupipe.state import LABEL_AXES
from relupipe.volume.hexmesh import apply_axis_maps, axis_maps, hex_mesh, hex_metrics, invert_axis_maps, scaled_jacobian
from relupipe.volume.io import write_cells
from relupipe.volume.tetrahedralize import split_boundary_edges, tet_boundary, tet_volumes, tetrahedralize
from relupipe.volume.volume_map import volume_map

from conftest import SAMPLES


def _axis_aligned(mesh):
    labels = np.argmax(mesh.face_normals @ LABEL_AXES.T, axis=1)
    charts, _ = face_charts(mesh, labels)
    return labels, np.asarray(charts)


def _pipeline(V, F, labels, charts, Xb, size):
    P, T, info = tetrahedralize(V, F)
    assert info["boundary_kept"] and np.array_equal(P[: len(V)], V)
    P, T, _ = split_boundary_edges(P, T, len(V))
    assert len(tet_boundary(T)) == len(F)
    X, vinfo = volume_map(P, T, np.arange(len(V)), Xb)
    assert vinfo["inverted"] == 0
    Vh, H, hinfo = hex_mesh(P, T, X, len(V), F, labels, charts, V, F, size=size)
    return Vh, H, vinfo, hinfo


def _box(ex=(2.0, 1.0, 1.0)):
    import trimesh

    from relupipe.mesh import Mesh

    m = trimesh.creation.box(extents=ex).subdivide().subdivide()
    return Mesh(m.vertices, m.faces)


def test_box_gives_a_perfect_grid():
    mesh = _box()
    labels, charts = _axis_aligned(mesh)
    Vh, H, vinfo, hinfo = _pipeline(mesh.vertices, mesh.faces, labels, charts, mesh.vertices, 0.1)
    assert vinfo["quality_min"] > 0.999999
    m = hex_metrics(Vh, H, mesh.vertices, mesh.faces, abs(mesh.signed_volume))
    assert m["hexes"] == 8 * 4 * 4
    assert m["scaled_jacobian_min"] == pytest.approx(1.0, abs=1e-9)
    assert m["inverted"] == 0
    assert m["volume_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert m["distance_max"] < 1e-9


def test_lblock_through_a_stretched_polycube_has_only_positive_jacobians():
    mesh = read_mesh(SAMPLES / "lblock.obj")
    labels, charts = _axis_aligned(mesh)
    V = mesh.vertices
    # a polycube that is not the shape: stretched and shifted, so the volume map is not the identity
    Xb = V * np.array([1.3, 0.8, 1.1]) + np.array([0.2, -0.1, 0.05])
    Vh, H, vinfo, hinfo = _pipeline(V, mesh.faces, labels, charts, Xb, 0.05)
    sj = scaled_jacobian(Vh, H)
    assert len(H) > 100
    assert sj.min() > 0.0
    m = hex_metrics(Vh, H, V, mesh.faces, abs(mesh.signed_volume))
    assert m["inverted"] == 0
    assert m["distance_max"] < 0.01
    assert abs(m["volume_ratio"] - 1.0) < 0.03
    assert hinfo["quantization"]["extent_constraints"] > 0


def test_tetrahedralize_keeps_the_surface():
    mesh = _box((1.0, 1.0, 1.0))
    P, T, info = tetrahedralize(mesh.vertices, mesh.faces)
    assert np.array_equal(P[: mesh.n_vertices], mesh.vertices)
    assert (tet_volumes(P, T) > 0).all()
    assert tet_volumes(P, T).sum() == pytest.approx(1.0)
    bnd = np.sort(tet_boundary(T), axis=1)
    assert {tuple(f) for f in bnd} == {tuple(f) for f in np.sort(mesh.faces, axis=1)}


def test_tetrahedralize_prints_nothing(capfd):
    """TetGen's wrapper prints "parsing switches" and "success" from C on the process's stdout,
    which a quiet run (-q) and a script reading the CLI's last line must not see."""
    box = _box((1.0, 1.0, 1.0))
    print("before", flush=True)
    tetrahedralize(box.vertices, box.faces)
    print("after", flush=True)
    out, err = capfd.readouterr()
    assert out.split() == ["before", "after"] and not err


def _medit_hexahedra(path):
    """Independent parse of a Medit file's Vertices and Hexahedra (1-based, with a ref column)."""
    tokens = path.read_text().split()
    i = tokens.index("Vertices")
    n = int(tokens[i + 1])
    verts = np.array(tokens[i + 2: i + 2 + 4 * n], float).reshape(n, 4)[:, :3]
    j = tokens.index("Hexahedra")
    k = int(tokens[j + 1])
    hexes = np.array(tokens[j + 2: j + 2 + 9 * k], int).reshape(k, 9)[:, :8] - 1
    return verts, hexes


@pytest.mark.parametrize("fmt,suffix", [("medit", ".mesh"), ("vtk", ".vtk")])
def test_hex_files_round_trip_through_meshio(tmp_path, fmt, suffix):
    import meshio

    # two unit cubes side by side, VTK/Medit order
    V = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1, 2)], float)
    idx = lambda x, y, z: x + 3 * y + 6 * z  # noqa: E731
    H = np.array([[idx(x, 0, 0), idx(x + 1, 0, 0), idx(x + 1, 1, 0), idx(x, 1, 0),
                   idx(x, 0, 1), idx(x + 1, 0, 1), idx(x + 1, 1, 1), idx(x, 1, 1)] for x in (0, 1)])
    assert (scaled_jacobian(V, H) == 1.0).all()
    path = tmp_path / f"hex{suffix}"
    write_cells(path, V, "hexahedron", H, file_format=fmt)
    m = meshio.read(str(path), file_format=fmt)
    blocks = [c for c in m.cells if c.type == "hexahedron"]
    assert len(blocks) == 1
    np.testing.assert_array_equal(blocks[0].data, H)
    np.testing.assert_allclose(m.points, V)
    if fmt == "medit":
        pv, ph = _medit_hexahedra(path)
        np.testing.assert_allclose(pv, V)
        np.testing.assert_array_equal(ph, H)
        assert (scaled_jacobian(pv, ph) > 0).all()


def test_medit_hex_convention_matches_a_published_hex_mesh(shared_meshes_dir):
    """The HexaLab-style hex_mambo_B0.mesh reads with positive corner Jacobians in our order."""
    import meshio

    m = meshio.read(str(shared_meshes_dir / "hex_mambo_B0.mesh"), file_format="medit")
    H = next(c.data for c in m.cells if c.type == "hexahedron")
    assert (scaled_jacobian(np.asarray(m.points, float), np.asarray(H, np.int64)) > 0).all()


def test_volume_stages_write_hex_files(tmp_path):
    """tetrahedralize -> volume_map -> hexmesh as stages on a box whose polycube is itself."""
    import meshio

    from relupipe.pipeline import run_stages, stage_entries
    from relupipe.state import State

    mesh = _box()
    labels, charts = _axis_aligned(mesh)
    cut = mesh.copy()
    cut.face_attributes.update(label=labels, chart=charts)
    state = State(out_dir=tmp_path)
    state.mesh, state.cut_mesh, state.polycube = mesh, cut, cut.copy()
    state.metrics["polycube"] = {"flipped": 0, "degenerate": 0}
    # the stages alone, on a state prepared here (a whole pipeline would need its earlier stages)
    entries, problems = stage_entries([{"type": "tetrahedralize"}, {"type": "volume_map"},
                                       {"type": "hexmesh", "size": 0.1}])
    assert not problems
    run_stages(entries, state)
    hm = state.metrics["hexmesh"]
    assert hm["hexes"] == 128 and hm["inverted"] == 0 and hm["valid"]
    assert state.metrics["volume_map"]["inverted"] == 0
    pv, ph = _medit_hexahedra(tmp_path / "hex.mesh")
    assert len(ph) == 128 and (scaled_jacobian(pv, ph) > 0.999).all()
    vt = meshio.read(str(tmp_path / "hex.vtk"))
    assert vt.cells[0].type == "hexahedron" and len(vt.cells[0].data) == 128
    tets = meshio.read(str(tmp_path / "volume_map.vtk"))
    assert tets.cells[0].type == "tetra"
    # the hex render: boundary quads in the colour of a perfect hex (viridis at 1), none inverted
    entries, problems = stage_entries([{"type": "render", "backend": "raycast", "labels_file": "",
                                        "polycube_file": "", "width": 200, "height": 200,
                                        "shading": "flat"}])
    assert not problems
    run_stages(entries, state)
    from PIL import Image

    from relupipe.render.colors import INVERTED_COLOR, quality_colors

    img = np.asarray(Image.open(tmp_path / "render_hex.png").convert("RGB")).astype(int)
    assert img.shape == (200, 600, 3) and state.metrics["render"]["files"] == ["render_hex.png"]
    near = lambda rgb, tol: (np.abs(img - np.round(np.asarray(rgb) * 255)).max(axis=2) <= tol)  # noqa: E731
    assert near(quality_colors([1.0])[0], 8).mean() > 0.2  # unshaded: the exact colour
    assert not near(INVERTED_COLOR, 8)[:160].any()  # above the legend strip: no inverted hex


def test_a_folded_surface_polycube_is_reported_not_hidden():
    mesh = _box((1.0, 1.0, 1.0))
    V = mesh.vertices
    Xb = V.copy()
    top = np.flatnonzero(np.isclose(V[:, 2], 0.5) & (np.abs(V[:, 0]) < 0.3) & (np.abs(V[:, 1]) < 0.3))
    Xb[top, 2] = -0.9  # pushed through the bottom face: the boundary folds over itself
    P, T, _ = tetrahedralize(V, mesh.faces)
    P, T, _ = split_boundary_edges(P, T, len(V))
    X, info = volume_map(P, T, np.arange(len(V)), Xb, max_outer=4, inner_iterations=20, final_iterations=0)
    assert info["inverted"] > 0
    assert info["untangle_outer"] >= 1


def test_tetgen_failure_is_one_error_and_writes_nothing_in_the_working_directory(tmp_path, monkeypatch):
    """TetGen leaves tetgen-tmpfile_skipped.* in the working directory when it fails: it runs
    in a private folder, and the failure is one MeshError."""
    import trimesh

    from relupipe.errors import MeshError
    from relupipe.volume.tetrahedralize import tetrahedralize

    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([0.5, 0.3, 0.2])
    both = trimesh.util.concatenate([a, b])  # two closed boxes through each other
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    with pytest.raises(MeshError, match="TetGen failed"):
        tetrahedralize(np.asarray(both.vertices), np.asarray(both.faces))
    assert list(cwd.iterdir()) == []


def test_a_collinear_cap_of_the_cut_is_opened_so_tetgen_takes_the_surface():
    """An exact cut can leave a triangle whose corners are collinear (a chord split at the
    midpoint of a needle's long edge): TetGen refuses it as a self-intersection; the corners are
    moved at most 1e-4 of the diagonal and the surface is tetrahedralized, connectivity kept."""
    from relupipe.errors import MeshError
    from relupipe.volume.slivers import relax_slivers, triangle_quality

    mesh = _box((1.0, 1.0, 1.0))
    V, F = mesh.vertices.copy(), mesh.faces.copy()
    a, b, c = F[0]  # face (a, b, c) becomes (a, m, c) + (m, b, c) and the cap (m, a, b) closes it
    m = len(V)
    V = np.vstack([V, 0.5 * (V[a] + V[b])])
    F = np.vstack([F[1:], [[a, m, c], [m, b, c], [m, a, b]]])
    assert Mesh(V, F).is_closed
    with pytest.raises(MeshError, match="TetGen failed"):
        tetrahedralize(V, F)
    W, info = relax_slivers(V, F)
    assert info["slivers"] == 1 and info["slivers_left"] == 0
    assert info["move_max"] <= 1e-4 + 1e-12
    assert triangle_quality(W, F).min() >= 1e-3
    P, T, tinfo = tetrahedralize(W, F)
    assert tinfo["boundary_kept"] and (tet_volumes(P, T) > 0).all()
    assert tet_volumes(P, T).sum() == pytest.approx(1.0, rel=1e-3)


def test_hex_distance_mean_sees_surface_the_hex_boundary_misses():
    """The hex boundary's vertices can all lie on the surface while the surface bulges away from
    it: the mean distance is over both directions, not only hex -> surface (which is ~0 after the
    boundary projection, whatever the fit)."""
    import trimesh

    cube = trimesh.creation.box(extents=(1, 1, 1))
    cube.apply_translation([0.5, 0.5, 0.5])
    V = np.array(cube.vertices)
    H = np.array([[np.flatnonzero((V == c).all(1))[0] for c in
                   [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]]])
    bump = cube.subdivide()
    SV = np.array(bump.vertices)
    top = np.flatnonzero(np.isclose(SV[:, 2], 1) & np.isclose(SV[:, 0], 0.5) & np.isclose(SV[:, 1], 0.5))
    SV[top, 2] = 1.5  # the top face's centre raised: the surface leaves the hex by 0.5
    m = hex_metrics(V, H, SV, np.array(bump.faces), 1.0)
    assert m["scaled_jacobian_min"] == pytest.approx(1.0)
    assert m["distance_hex_to_input_mean"] < 1e-12  # every hex vertex is on the surface
    assert m["distance_input_to_hex_mean"] > 1e-3
    assert m["distance_mean"] == m["distance_input_to_hex_mean"]
    assert m["distance_max"] == pytest.approx(0.5 / np.linalg.norm(SV.max(0) - SV.min(0)))


def test_the_grid_goes_back_through_the_inverse_of_the_quantization():
    """The hex grid is mapped back point by point through the inverse of the per-axis
    quantization map (no tet of the volume map is re-deformed): a round trip is the identity,
    planes go onto their integer planes, and a slab whose two planes merge goes to its middle."""
    axis = np.array([0, 0, 0, 1, 1, 2, 2])
    z = np.array([0.0, 0.37, 1.0, -0.2, 0.9, 0.1, 0.14])
    q = np.array([0, 2, 5, -1, 4, 1, 1])  # the two z planes (0.1, 0.14) merge at height 1
    h = 0.2
    maps = axis_maps(axis, z, q, h)
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 1.5, (200, 3))
    X[:, 2] = np.where(np.abs(X[:, 2] - 0.12) < 0.02, 0.3, X[:, 2])  # off the merged slab
    Y = apply_axis_maps(X, maps)
    assert np.allclose(invert_axis_maps(Y, maps), X)
    planes = np.array([[0.37, 0.9, 0.5]])
    assert np.allclose(apply_axis_maps(planes, maps)[0, :2], [2 * h, 4 * h])
    assert np.allclose(invert_axis_maps(np.array([[2 * h, 4 * h, 1 * h]]), maps), [[0.37, 0.9, 0.12]])


def test_untangle_hexes_removes_an_inverted_corner():
    from relupipe.volume.hexmesh import untangle_hexes

    n = 4  # 3 x 3 x 3 cells
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    idx = lambda i, j, k: (i * n + j) * n + k  # noqa: E731
    H = np.array([[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                   idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                  for i in range(3) for j in range(3) for k in range(3)])
    assert scaled_jacobian(g, H).min() == pytest.approx(1.0)
    V = g.copy()
    V[idx(1, 1, 1)] = [2.4, 1.2, 0.9]  # past its +x neighbour: corners fold
    assert (scaled_jacobian(V, H) <= 0).any()
    free = np.zeros(len(V), bool)
    free[[idx(1, 1, 1), idx(2, 1, 1), idx(1, 2, 1), idx(2, 2, 2), idx(1, 1, 2)]] = True
    U, info = untangle_hexes(V, H, g, free)
    assert scaled_jacobian(U, H).min() > 0
    assert np.array_equal(U[~free], V[~free])


def test_untangle_hexes_slides_boundary_vertices_in_their_tangent_plane():
    """A hex layer has no interior vertex: the untangling moves boundary vertices, only within
    the plane their normal gives, so the surface stays where it was."""
    from relupipe.volume.hexmesh import untangle_hexes

    nx, ny = 4, 4  # 3 x 3 x 1 cells
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(2), indexing="ij"), -1).reshape(-1, 3).astype(float)
    idx = lambda i, j, k: (i * ny + j) * 2 + k  # noqa: E731
    H = np.array([[idx(i, j, 0), idx(i + 1, j, 0), idx(i + 1, j + 1, 0), idx(i, j + 1, 0),
                   idx(i, j, 1), idx(i + 1, j, 1), idx(i + 1, j + 1, 1), idx(i, j + 1, 1)]
                  for i in range(3) for j in range(3)])
    V = g.copy()
    top = idx(1, 1, 1)
    V[top] = [2.3, 1.1, 1.0]  # slid past its +x neighbour in the top plane
    assert (scaled_jacobian(V, H) <= 0).any()
    free = np.zeros(len(V), bool)
    free[[top, idx(2, 1, 1)]] = True
    normals = np.zeros_like(V)
    normals[free] = [0.0, 0.0, 1.0]
    U, _ = untangle_hexes(V, H, g, free, normals=normals)
    assert scaled_jacobian(U, H).min() > 0
    assert np.allclose(U[free, 2], 1.0)  # still in the top plane
    assert np.array_equal(U[~free], V[~free])


def _grid(n):
    """(positions, hexes) of an n x n x n block of unit cells, VTK corner order."""
    m = n + 1
    g = np.stack(np.meshgrid(*[np.arange(m)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    idx = lambda i, j, k: (i * m + j) * m + k  # noqa: E731
    H = np.array([[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                   idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                  for i in range(n) for j in range(n) for k in range(n)])
    return g, H


def test_padding_puts_a_layer_of_hexes_between_the_grid_and_the_boundary():
    from relupipe.volume.hexmesh import hex_boundary_quads, pad_grid

    g, H = _grid(2)
    ref, Hp = pad_grid(g, H)
    assert len(Hp) == 8 + 24 and len(ref) == 27 + 26  # one hex per boundary quad, one copy per boundary vertex
    assert scaled_jacobian(ref, Hp).min() > 0.5
    boundary = np.zeros(len(ref), bool)
    boundary[hex_boundary_quads(Hp).ravel()] = True
    assert np.array_equal(np.flatnonzero(boundary), np.arange(27, 53))  # the copies are the boundary
    assert (~boundary[Hp]).any(axis=1).all()  # every hex has a vertex off the boundary
    assert np.allclose(ref[27:], g[np.unique(hex_boundary_quads(H))])  # at the grid's old boundary


def test_padding_opens_a_corner_the_surface_folds():
    """One hex whose corner sits at a dent of the surface: all its vertices are on the boundary
    (and features), so only the anchored pass opens it, its corners a little off the surface;
    padded, the old vertices are interior and the untangling opens every corner, the boundary
    still on the surface."""
    import trimesh

    from relupipe.volume.hexmesh import SurfaceProjector, pad_grid, project_and_untangle

    g, H = _grid(1)
    dent = np.array([0.3, 0.3, 0.3])
    box = trimesh.creation.box(extents=(1, 1, 1))
    box.apply_translation((0.5, 0.5, 0.5))
    SV = np.asarray(box.vertices).copy()
    SV[np.all(np.isclose(SV, 1.0), axis=1)] = dent  # the corner (1, 1, 1) pushed in
    proj = SurfaceProjector(SV, np.asarray(box.faces))
    V = g.copy()
    V[6] = dent
    U, boundary, _, _ = project_and_untangle(V, H, g, proj, anchor_weight=0.0)
    assert boundary.all() and scaled_jacobian(U, H).min() < 0
    U, _, _, info = project_and_untangle(V, H, g, proj)
    assert info["inverted_after_anchored"] == 0 and scaled_jacobian(U, H).min() > 0
    assert proj.project(U)[1].max() < 1e-3  # pulled back onto it (0.07 off without pull_to_surface)
    ref, Hp = pad_grid(g, H)
    Vp = ref.copy()
    Vp[8 + 6] = dent  # the copy of corner 6 is on the surface at the dent
    assert (scaled_jacobian(Vp, Hp) <= 0).any()
    U, boundary, _, _ = project_and_untangle(Vp, Hp, ref, proj)
    assert scaled_jacobian(U, Hp).min() > 0
    assert proj.project(U[boundary])[1].max() < 1e-9


def test_a_chart_the_hex_boundary_misses_asks_for_more_cells_across_it():
    """Cells from measured distances: a chart missing the max target by 2.25x (over the margin)
    gets 1.5 times its cells across it, one missing the mean target 9x twice (the cap),
    one within both targets none; along a chart's own axis, always one."""
    from relupipe.volume.hexmesh import cells_for_error

    F = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    labels = np.array([0, 2, 5])  # charts of axes x, y, z
    charts = np.array([0, 1, 2])
    cells = np.array([[0, 5, 3], [4, 0, 2], [6, 6, 0]])
    error = np.zeros(9)
    error[1] = 2.25 * 0.8 * 0.004  # chart 0: one vertex 2.25x over the max target (with the margin)
    error[3:6] = 9 * 0.8 * 0.002  # chart 1: every vertex 9x over the mean target
    error[6:] = 0.5 * 0.002  # chart 2: within both
    need = cells_for_error(error, F, labels, charts, cells, 0.004, 0.002)
    assert need.tolist() == [[1, 8, 5], [8, 1, 4], [1, 1, 1]]


def test_a_curved_chart_asks_for_cells_enough_to_resolve_its_bulge():
    """A quarter cylinder (normals turning by 90 degrees around z) needs n cells across with
    bulge / n^2 within the tolerance; along its axis, and for a flat chart, one."""
    from relupipe.volume.hexmesh import chart_min_cells

    R, L, k = 2.0, 6.0, 64
    phi = np.linspace(-np.pi / 4, np.pi / 4, k + 1)
    zz = np.array([0.0, L])
    P = np.array([[R * np.cos(p), R * np.sin(p), z] for p in phi for z in zz])
    X = np.array([[R, R * p, z] for p in phi for z in zz])  # unrolled onto the plane x = R
    i = np.arange(k)
    F = np.concatenate([np.stack([2 * i, 2 * i + 2, 2 * i + 3], 1), np.stack([2 * i, 2 * i + 3, 2 * i + 1], 1)])
    labels = np.zeros(len(F), np.int64)  # +x
    charts = np.zeros(len(F), np.int64)
    diag = np.linalg.norm(P.max(0) - P.min(0))
    bulge = R * (np.pi / 2) * (np.pi / 2) * 0.9 / 8  # arc length x turning (5th-95th percentile) / 8
    for tol in (1e-3, 1e-2):
        need = chart_min_cells(P, X, F, labels, charts, tol)
        assert need[0, 0] == 1 and need[0, 2] == 1
        assert need[0, 1] == pytest.approx(np.sqrt(bulge / (tol * diag)), abs=1.0)
    flat = chart_min_cells(X, X, F, labels, charts, 1e-3)
    assert (flat == 1).all()



def test_min_cells_keep_a_chart_that_many_cells_across():
    from relupipe.volume.hexmesh import chart_planes, quantize_planes

    mesh = _box((1.0, 1.0, 1.0))
    labels, charts = _axis_aligned(mesh)
    axis, z, area, nbrs = chart_planes(mesh.vertices, mesh.faces, labels, charts)
    q, _ = quantize_planes(axis, z, area, nbrs, 0.5)
    spread = lambda q, d: np.ptp(q[axis == d])  # noqa: E731
    assert [spread(q, d) for d in range(3)] == [2, 2, 2]
    need = np.ones((len(z), 3), np.int64)
    need[np.flatnonzero(axis == 0), 1] = 5  # the x charts want 5 cells along y
    q, _ = quantize_planes(axis, z, area, nbrs, 0.5, min_cells=need)
    assert [spread(q, d) for d in range(3)] == [2, 5, 2]


def test_padding_where_the_grid_touches_itself_along_an_edge_still_untangles():
    """Two cells sharing only an edge: the edge's vertices have no inward direction along x and
    y, so some padded corners are flat in the reference; the untangling leaves them out
    instead of failing on a singular reference."""
    from relupipe.volume.hexmesh import pad_grid, untangle_hexes

    g, H = _grid(2)
    H = H[[0, 6]]  # cells (0, 0, 0) and (1, 1, 0)
    used = np.unique(H)
    remap = np.full(len(g), -1)
    remap[used] = np.arange(len(used))
    g, H = g[used], remap[H]
    ref, Hp = pad_grid(g, H)
    assert (scaled_jacobian(ref, Hp) <= 1e-12).any()  # flat corners at the shared edge
    V = ref.copy()
    V[0] += [0.6, 0.0, 0.0]  # an inner vertex pushed across its cell
    free = np.zeros(len(V), bool)
    free[: len(g)] = True
    U, _ = untangle_hexes(V, Hp, ref, free)
    assert np.isfinite(U).all() and np.array_equal(U[~free], V[~free])


def test_untangling_runs_lbfgs_with_one_blas_thread(monkeypatch):
    # scipy's L-BFGS-B makes many small BLAS calls; their threads spin on a busy machine
    import scipy.optimize
    from threadpoolctl import threadpool_info

    from relupipe.volume.hexmesh import untangle_hexes

    seen = []
    real = scipy.optimize.minimize

    def recording(*a, **k):
        seen.extend(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
        return real(*a, **k)

    monkeypatch.setattr(scipy.optimize, "minimize", recording)
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    idx = lambda i, j, k: (i * 3 + j) * 3 + k  # noqa: E731
    H = np.array([[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                   idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                  for i in range(2) for j in range(2) for k in range(2)])
    V = g.copy()
    V[idx(1, 1, 1)] = [1.9, 1.1, 1.0]
    free = np.zeros(len(V), bool)
    free[idx(1, 1, 1)] = True
    U, _ = untangle_hexes(V, H, g, free)
    assert scaled_jacobian(U, H).min() > 0
    assert seen and set(seen) == {1}


def test_anchored_untangling_opens_a_hex_whose_corners_are_all_on_the_boundary():
    # no interior vertex: the corners may leave their places (pulled back towards them) a little
    from relupipe.volume.hexmesh import untangle_hexes

    ref = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    H = np.arange(8)[None]
    V = ref.copy()
    V[6] = [0.4, 0.4, 0.6]  # the top corner pushed inside, past the bottom-near corners' planes
    assert scaled_jacobian(V, H)[0] <= 0
    free = np.ones(8, bool)
    U, _ = untangle_hexes(V, H, ref, free, anchor=(np.arange(8), V.copy(), 1.0))
    assert scaled_jacobian(U, H)[0] > 0
    moved = np.linalg.norm(U - V, axis=1)
    assert moved.max() < 1.0 and moved[6] == moved.max()


@pytest.mark.parametrize("misses, kept", [([3.0, 4.0, 2.0, 1.5], [3.0, 4.0]),  # farther: stop
                                          ([3.0, 2.8, 1.0, 0.5], [3.0, 2.8]),  # hardly nearer: stop
                                          ([3.0, 2.0, 1.5, 0.5], [3.0, 2.0, 1.5, 0.5])])
def test_measured_refinement_stops_when_finer_charts_come_hardly_nearer(monkeypatch, misses, kept):
    import relupipe.volume.hexmesh as hm

    class Projector:
        def __init__(self, V, F):
            pass

        def project(self, X):
            return X, np.ones(len(X))

    it = iter(misses)
    monkeypatch.setattr(hm, "hex_mesh", lambda *a, **k: (np.eye(8, 3), np.arange(8)[None], {"chart_cells": None}))
    monkeypatch.setattr(hm, "hex_metrics", lambda *a, **k: {"hexes": 1, "inverted": 0, "distance_max": next(it),
                                                             "distance_mean": 0.0, "volume_ratio": 1.0})
    monkeypatch.setattr(hm, "SurfaceProjector", Projector)
    calls = iter(range(2, 10))
    monkeypatch.setattr(hm, "cells_for_error", lambda *a, **k: np.full((1, 3), next(calls)))
    z = np.zeros((1, 3))
    _, _, info, m = hm.hex_mesh_to_tolerance(z, None, z, 1, None, None, None, z, None, 1.0,
                                              distance_max=1.0, chord_tolerances=(), refinements=3, min_gain=0.1,
                                              fit_rounds=0)
    assert [t["misses"] for t in info["refinement"]] == kept
    assert m["distance_max"] == min(kept)


def test_a_nearly_flat_hex_is_opened_by_the_quality_pass():
    import trimesh

    from relupipe.volume.hexmesh import SurfaceProjector, project_and_untangle

    n = 4  # 3 x 3 x 3 cells, 8 interior vertices
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    idx = lambda i, j, k: (i * n + j) * n + k  # noqa: E731
    H = np.array([[idx(i, j, k), idx(i + 1, j, k), idx(i + 1, j + 1, k), idx(i, j + 1, k),
                   idx(i, j, k + 1), idx(i + 1, j, k + 1), idx(i + 1, j + 1, k + 1), idx(i, j + 1, k + 1)]
                  for i in range(3) for j in range(3) for k in range(3)])
    box = trimesh.creation.box(extents=(3, 3, 3))
    box.apply_translation((1.5, 1.5, 1.5))
    proj = SurfaceProjector(np.asarray(box.vertices), np.asarray(box.faces))
    V = g.copy()
    V[idx(1, 1, 1)] = [0.52, 1.0, 0.52]  # nearly on the x-z diagonal: nearly flat hexes, none inverted
    sj = scaled_jacobian(V, H)
    assert 0 < sj.min() < 0.1
    U, boundary, _, info = project_and_untangle(V, H, g, proj)
    assert scaled_jacobian(U, H).min() > 0.5
    assert np.allclose(U[boundary], V[boundary])
    U, _, _, _ = project_and_untangle(V, H, g, proj, improve_below=0.0)
    assert scaled_jacobian(U, H).min() == pytest.approx(sj.min())


def test_tet_map_energy_gradient_matches_finite_differences():
    """The written-out determinant, cofactors and energy of TetMapEnergy: its gradient is the
    energy's (central differences), with inverted tets, an anchor and fixed vertices."""
    from relupipe.volume.volume_map import TetMapEnergy, det3, jacobians, reference_gradients

    rng = np.random.default_rng(3)
    X = rng.random((12, 3))
    T = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5], [4, 5, 6, 7], [6, 7, 8, 9], [8, 9, 10, 11]])
    ref = X.copy()
    ref[T[:, 3]] += 0.5  # a reference shape different from X
    G, w = reference_gradients(ref, T)
    G *= np.sign(w)[:, None, None]
    w = np.abs(w)
    free = np.arange(2, 12)
    Y = X + 0.3 * rng.standard_normal(X.shape)
    e = TetMapEnergy(Y, T, G, w, free, 1.0 / 128, anchor=(np.array([0, 5, 7]), rng.random((3, 3)), 2.0))
    z = Y[free].ravel()
    E, g, D = e(z, 0.05)
    assert np.allclose(D, det3(jacobians(Y, T, G)))
    assert (D < 0).any()  # the inverted branch of chi is exercised
    num = np.array([(e(z + dz, 0.05, grad=False)[0] - e(z - dz, 0.05, grad=False)[0]) / 2e-6
                    for dz in 1e-6 * np.eye(len(z))])
    assert np.allclose(g.ravel(), num, rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_snap_moves_boundary_vertices_onto_the_surface_as_far_as_their_hexes_allow():
    """A 3 x 3 x 3 block in its box: a side vertex pushed out goes back onto the surface; a
    top vertex, above an interior vertex that sticks out of the box, would invert its hexes
    at the surface, so it stops part way, nearer than it was; no hex gets inverted."""
    import trimesh

    from relupipe.volume.hexmesh import SurfaceProjector, hex_boundary_quads, snap_to_surface

    g, H = _grid(3)
    idx = lambda i, j, k: (i * 4 + j) * 4 + k  # noqa: E731
    box = trimesh.creation.box(extents=(3, 3, 3))
    box.apply_translation((1.5, 1.5, 1.5))
    proj = SurfaceProjector(np.asarray(box.vertices), np.asarray(box.faces))
    V = g.copy()
    V[idx(3, 2, 1)] = [3.4, 2, 1]
    V[idx(1, 1, 3)] = [1, 1, 3.6]
    V[idx(1, 1, 2)] = [1, 1, 3.3]
    assert scaled_jacobian(V, H).min() > 0
    b = np.unique(hex_boundary_quads(H))
    U, moves = snap_to_surface(V, H, b, proj)
    assert moves > 0 and scaled_jacobian(U, H).min() > 0
    assert np.allclose(U[idx(3, 2, 1)], [3, 2, 1])
    assert 3.3 < U[idx(1, 1, 3), 2] < 3.6
    assert np.allclose(U[idx(1, 1, 2)], V[idx(1, 1, 2)])  # interior: not moved


def test_sliding_passes_leave_what_they_do_not_open_soon_to_the_anchored_pass(monkeypatch):
    """The interior and boundary passes get 12 and 6 epsilon steps (stopped after 3 with no
    fewer inverted corners): on bunny and spot their later steps cost 3/4 of hexmesh and
    opened nothing the anchored pass after them does not."""
    import trimesh

    import relupipe.volume.hexmesh as hm

    seen = []

    def fake(V, H, ref, free, **kw):
        seen.append((kw["max_outer"], kw["stall"]))
        return V, {"outer": 0}

    monkeypatch.setattr(hm, "untangle_hexes", fake)
    g, H = _grid(2)
    box = trimesh.creation.box(extents=(2, 2, 2))
    box.apply_translation((1, 1, 1))
    proj = hm.SurfaceProjector(np.asarray(box.vertices), np.asarray(box.faces))
    V = g.copy()
    V[13] = [1.9, 1.9, 1.9]  # the centre vertex past a corner: inverted hexes
    assert (scaled_jacobian(V, H) <= 0).any()
    hm.project_onto_surface(V, H, g, proj)
    assert seen == [(12, 3), (6, 3)]


def test_chord_refinement_comes_first_and_the_measured_one_starts_from_the_best_try(monkeypatch):
    """Chord tries while they gain (a chord try asking for the same cells is skipped), then the
    measured refinement from the best try's cells (at least what that try asked for)."""
    import relupipe.volume.hexmesh as hm

    class Projector:
        def __init__(self, V, F):
            pass

        def project(self, X):
            return X, np.ones(len(X))

    it = iter([4.0, 2.0, 1.9, 1.5])
    asked = []

    def fake_hex_mesh(*a, min_cells=None, **k):
        asked.append(None if min_cells is None else min_cells.tolist())
        return np.eye(8, 3), np.arange(8)[None], {"chart_cells": np.ones((1, 3), np.int64)}

    monkeypatch.setattr(hm, "hex_mesh", fake_hex_mesh)
    monkeypatch.setattr(hm, "hex_metrics", lambda *a, **k: {"hexes": 1, "inverted": 0, "distance_max": next(it),
                                                             "distance_mean": 0.0, "volume_ratio": 1.0})
    monkeypatch.setattr(hm, "SurfaceProjector", Projector)
    chord = iter([2, 2, 3, 4])
    monkeypatch.setattr(hm, "chart_min_cells", lambda *a, **k: np.full((1, 3), next(chord)))
    monkeypatch.setattr(hm, "cells_for_error", lambda *a, **k: np.array([[1, 1, 5]]))
    z = np.zeros((1, 3))
    _, _, info, m = hm.hex_mesh_to_tolerance(z, None, z, 1, None, None, None, z, None, 1.0, distance_max=1.0,
                                              chord_tolerances=(1e-3, 5e-4, 2e-4, 1e-4), refinements=1,
                                              fit_rounds=0)
    assert [t["refinement"] for t in info["refinement"]] == ["plain", "chord 0.001", "chord 0.0002", "measured"]
    # chord 0.0002 (1.9) gained too little to go on but is the best: the measured try asks
    # for what it measured, and at least that try's cells
    assert asked == [None, [[2, 2, 2]], [[3, 3, 3]], [[3, 3, 5]]]
    assert m["distance_max"] == 1.5


def _bumped_box(n, height, subdivisions=4):
    """The surface of the box [0, n]^3, finely triangulated, with a bump of ``height`` on its
    top face inside the square [1, 2]^2 (zero on the square's edges)."""
    import trimesh

    box = trimesh.creation.box(extents=(n, n, n))
    box.apply_translation((n / 2, n / 2, n / 2))
    for _ in range(subdivisions):
        box = box.subdivide()
    V = np.asarray(box.vertices, float).copy()
    x, y = V[:, 0] - 1.0, V[:, 1] - 1.0
    inside = (np.abs(V[:, 2] - n) < 1e-9) & (x > 0) & (x < 1) & (y > 0) & (y < 1)
    V[inside, 2] += height * np.sin(np.pi * x[inside]) * np.sin(np.pi * y[inside])
    return V, np.asarray(box.faces)


def test_fit_moves_the_boundary_off_the_surface_to_halve_a_bump_it_cuts_across():
    """A 3 x 3 x 3 block whose boundary vertices are on the surface, which bulges by 0.3 inside
    one top quad: the quad misses the bump's top by 0.3. The fit lifts that quad (its
    vertices leave the flat surface) so the larger of the two distances comes near half of
    it; no hex gets inverted, and with the reference grid the barrier rounds bring it nearer
    still."""
    from relupipe.volume.hexmesh import SurfaceProjector, fit_to_surface

    g, H = _grid(3)
    SV, SF = _bumped_box(3, 0.3)
    proj = SurfaceProjector(SV, SF)

    diag = np.linalg.norm(SV.max(0) - SV.min(0))

    def two_sided(V):
        return hex_metrics(V, H, SV, SF, 27.0, projector=proj)["distance_max"] * diag  # back to lengths

    assert two_sided(g) == pytest.approx(0.3, abs=1e-3)
    U, info = fit_to_surface(g, H, SV, proj, barrier_rounds=0)
    assert info["rounds"] > 0 and info["moves"] > 0
    assert scaled_jacobian(U, H).min() > 0
    assert two_sided(U) < 0.2
    lifted = U[[_grid_index(1, 1, 3), _grid_index(2, 2, 3)], 2]
    assert (lifted > 3.05).all()  # the quad's corners left the (flat) surface upwards
    W, winfo = fit_to_surface(g, H, SV, proj, reference=g)
    assert scaled_jacobian(W, H).min() > 0
    assert two_sided(W) <= two_sided(U) + 1e-12


def _grid_index(i, j, k, n=3):
    return (i * (n + 1) + j) * (n + 1) + k


def test_the_fit_runs_only_where_the_targets_are_missed_and_is_kept_when_nearer():
    """hex_mesh_to_tolerance on a box: the grid meets the targets, no fit; on the box with a
    bump inside one cell of its top the plain grid misses the distance target, and the fitted
    mesh is kept (nearer, no hex inverted)."""
    from relupipe.volume.hexmesh import hex_mesh_to_tolerance
    from relupipe.volume.tetrahedralize import split_boundary_edges, tetrahedralize

    mesh = _box((1.0, 1.0, 1.0))
    labels, charts = _axis_aligned(mesh)
    V, F = mesh.vertices, mesh.faces
    P, T, _ = tetrahedralize(V, F)
    P, T, _ = split_boundary_edges(P, T, len(V))
    X, _ = volume_map(P, T, np.arange(len(V)), V)
    _, _, info, m = hex_mesh_to_tolerance(P, T, X, len(V), F, labels, charts, V, F, 1.0, size=0.25,
                                          chord_tolerances=(), refinements=0)
    assert "fit" not in info and m["distance_max"] < 1e-9
    # the same volume map against a surface with a bump of 4% of the diagonal in one top cell
    # (the grid has 4 cells of 0.25 along each side, the bump inside [0.25, 0.5]^2 of the top)
    SV, SF = _bumped_box(4, 0.04 * np.sqrt(48.0))
    SV = SV / 4.0 - 0.5
    vol = abs(Mesh(SV, SF).signed_volume)
    _, H, info, m = hex_mesh_to_tolerance(P, T, X, len(V), F, labels, charts, SV, SF, vol, size=0.25 / np.sqrt(3),
                                          chord_tolerances=(), refinements=0)
    plain = info["refinement"][0]
    assert "fit" in info and info["fit"]["misses_before"] > 1.0
    assert plain["misses"] < info["fit"]["misses_before"]
    assert m["inverted"] == 0


def test_a_flat_input_tet_gets_a_regular_reference_so_the_energy_stays_finite():
    """A tet of mean ratio 1e-10 (a split interior edge along the boundary leaves such) has
    gradients of 1e10 over its size; as a reference it overflows the untangling energy. It
    gets the regular tet of its RMS edge length instead; a well-shaped tet keeps its own."""
    from relupipe.volume.volume_map import REGULAR_TET, TetMapEnergy, mean_ratio, reference_gradients

    good = REGULAR_TET * 2.0 + 1.0
    flat = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, 0.3, 1e-15]])
    V = np.concatenate([good, flat])
    T = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])
    assert mean_ratio(V, T)[1] < 1e-8
    G, w = reference_gradients(V, T)
    assert np.abs(G).max() < 10.0 and (w > 0).all()
    # the good tet's reference is its own shape: at its own positions the energy is 1
    G0, w0 = reference_gradients(good, np.array([[0, 1, 2, 3]]))
    assert np.allclose(G[0], G0[0]) and np.isclose(w[0], w0[0])
    # the flat tet, opened to the regular shape of its size, has the least energy: J a rotation,
    # f = (1 - theta) 3 + theta 2
    X = V.copy()
    rms = np.sqrt(np.mean([np.sum((flat[i] - flat[j]) ** 2) for i in range(4) for j in range(i + 1, 4)]))
    X[4:] = rms * REGULAR_TET
    E, _, D = TetMapEnergy(X, T[1:], G[1:], np.ones(1), np.arange(4, 8), 0.5)(X[4:].ravel(), 1e-12)
    assert D[0] > 0 and E == pytest.approx(3.0 - 0.5, rel=1e-6)


def test_a_try_that_quantizes_to_a_grid_made_before_is_not_run_again():
    """hex_mesh with known_grids: the box's grid is recorded, and asking for it again (the
    min cells a chart has already) raises SameGrid instead of building the same mesh."""
    from relupipe.volume.hexmesh import SameGrid

    mesh = _box()
    labels, charts = _axis_aligned(mesh)
    V, F = mesh.vertices, mesh.faces
    P, T, _ = tetrahedralize(V, F)
    P, T, _ = split_boundary_edges(P, T, len(V))
    X, _ = volume_map(P, T, np.arange(len(V)), V)
    grids = []
    _, H, _ = hex_mesh(P, T, X, len(V), F, labels, charts, V, F, size=0.1, known_grids=grids)
    assert len(grids) == 1 and len(H) == 8 * 4 * 4
    with pytest.raises(SameGrid):
        hex_mesh(P, T, X, len(V), F, labels, charts, V, F, size=0.1, min_cells=np.ones((charts.max() + 1, 3), np.int64),
                 known_grids=grids)
    _, H2, _ = hex_mesh(P, T, X, len(V), F, labels, charts, V, F, size=0.05, known_grids=grids)
    assert len(grids) == 2 and len(H2) == 8 * len(H)


def test_the_harmonic_start_reproduces_an_affine_map_on_a_graded_tet_mesh():
    """The start of volume_map is the harmonic extension of the tet mesh (P1 stiffness,
    cotangent weights): a boundary moved by an affine map takes the interior with it exactly,
    however the tets are graded, so no tet starts inverted; the uniform graph Laplacian pulls
    each interior vertex to its neighbours' mean and does not (knight: 2030 inverted start
    tets with it, 411 with the stiffness matrix)."""
    from relupipe.volume.volume_map import det3, harmonic_interior, jacobians, reference_gradients

    mesh = _box((1.0, 1.0, 1.0))
    P, T, _ = tetrahedralize(mesh.vertices, mesh.faces, quality=1.2, max_volume=2e-4)  # irregular interior
    nb = len(mesh.vertices)
    assert len(P) > 5 * nb
    A = np.array([[3.0, 0.4, 0.0], [0.0, 0.5, 0.2], [0.1, 0.0, 1.5]])
    target = P @ A.T + [1.0, -2.0, 0.5]
    fixed = np.arange(nb)
    X = harmonic_interior(P, T, fixed, target[fixed])
    assert np.abs(X - target).max() < 1e-9 * np.abs(target).max()
    Xg = harmonic_interior(P, T, fixed, target[fixed], weights="graph")
    assert np.abs(Xg - target).max() > 1e-3


def test_a_stalled_untangling_round_stops_after_stall_steps():
    """A boundary folded through itself cannot be untangled: a region round stops once its
    inverted count is no lower than ``stall`` epsilon steps before (volume_map's option)."""
    mesh = _box((1.0, 1.0, 1.0))
    V = mesh.vertices
    Xb = V.copy()
    top = np.flatnonzero(np.isclose(V[:, 2], 0.5) & (np.abs(V[:, 0]) < 0.3) & (np.abs(V[:, 1]) < 0.3))
    Xb[top, 2] = -0.9
    P, T, _ = tetrahedralize(V, mesh.faces)
    P, T, _ = split_boundary_edges(P, T, len(V))
    kw = dict(max_outer=40, inner_iterations=10, final_iterations=0)
    _, info4 = volume_map(P, T, np.arange(len(V)), Xb, stall=4, **kw)
    _, info8 = volume_map(P, T, np.arange(len(V)), Xb, stall=8, **kw)
    for info, stall in ((info4, 4), (info8, 8)):
        assert info["inverted"] > 0
        hist = info["untangle_history"]
        first = [h["inverted"] for h in hist if h["region_vertices"] == hist[0]["region_vertices"]]
        assert first[-1] >= min(first[:-stall])
    assert info4["untangle_outer"] < info8["untangle_outer"] < kw["max_outer"]


def test_the_fit_barrier_rounds_stop_when_they_no_longer_bring_the_boundary_nearer(monkeypatch):
    """The barrier rounds of fit_to_surface go on while they gain: after ``patience`` rounds
    in a row that bring the largest distance less than ``min_gain`` below the best, they stop
    (here, an untangling that moves nothing: 3 rounds of the 12 allowed), and the best round
    is kept."""
    import relupipe.volume.hexmesh as hm

    g, H = _grid(3)
    SV, SF = _bumped_box(3, 0.3)
    proj = hm.SurfaceProjector(SV, SF)
    calls = []

    def still(V, H, ref, free, **kw):
        calls.append(1)
        return V.copy(), {"outer": 0}

    monkeypatch.setattr(hm, "untangle_hexes", still)
    U, info = hm.fit_to_surface(g, H, SV, proj, reference=g, barrier_rounds=12)
    assert info["barrier_rounds"] == len(calls) == 3
    W, _ = hm.fit_to_surface(g, H, SV, proj, barrier_rounds=0)
    np.testing.assert_allclose(U, W)

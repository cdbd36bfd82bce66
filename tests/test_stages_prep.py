"""The mesh preparation stages on real meshes: load, icosphere, clean, remesh, subdivide, export."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SAMPLES, shared_mesh, shared_mesh_names
from relupipe_builtins.stages.clean import Clean, CleanConfig
from relupipe_builtins.stages.export import Export, ExportConfig
from relupipe.mesh.graph import vertex_labels
from relupipe.mesh.meshlab import clean_mesh
from relupipe.mesh.proximity import closest_faces, point_triangle_distance2, transfer_face_labels
from relupipe_builtins.stages.icosphere import Icosphere, IcosphereConfig
from relupipe_builtins.stages.load import Load, LoadConfig
from relupipe_builtins.stages.remesh import Remesh, RemeshConfig
from relupipe_builtins.stages.subdivide import Subdivide, SubdivideConfig
from relupipe.render.colors import LABEL_COLORS
from relupipe.errors import StageError
from relupipe.mesh.generators import icosphere, lblock
from relupipe.mesh.io import read_mesh
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, State


def coherent(mesh: Mesh) -> bool:
    he = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return len(np.unique(he, axis=0)) == len(he)


def normal_labels(mesh: Mesh) -> np.ndarray:
    """The label of the axis closest to each face normal."""
    return np.argmax(mesh.face_normals @ LABEL_AXES.T, axis=1)


def state_with(tmp_path, mesh: Mesh | None = None) -> State:
    st = State(out_dir=tmp_path)
    if mesh is not None:
        st.input_mesh, st.mesh = mesh, mesh.copy()
    return st


# --- load / icosphere -----------------------------------------------------------------------


def test_load_volume_mesh(tmp_path):
    path = shared_mesh("tet_mambo_B0.mesh")
    st = state_with(tmp_path)
    Load(LoadConfig(path=str(path))).run(st)
    assert st.input_mesh.n_faces == 992 and st.mesh.n_faces == 992
    assert st.mesh is not st.input_mesh
    st.mesh.vertices[0] += 1.0  # a copy: later stages may change it freely
    assert not np.array_equal(st.mesh.vertices, st.input_mesh.vertices)
    assert st.input_path == path
    assert st.metrics["input"]["closed"] is True


def test_load_uses_input_variable(tmp_path):
    st = state_with(tmp_path)
    st.vars["input"] = str(SAMPLES / "lblock.obj")
    Load(LoadConfig()).run(st)
    assert st.mesh.n_faces == 1792 and st.input_path.name == "lblock.obj"


def test_load_without_any_path(tmp_path):
    with pytest.raises(StageError, match="no mesh to load"):
        Load(LoadConfig()).run(state_with(tmp_path))


@pytest.mark.parametrize("options, n_vertices", [
    ({}, 10242),  # the thesis's 5,000-vertex sphere
    ({"vertices": 5000, "round": "nearest"}, 2562),
    ({"vertices": 600}, 642),
    ({"subdivisions": 3, "vertices": 5000}, 642),
])
def test_icosphere_stage(tmp_path, options, n_vertices):
    st = state_with(tmp_path)
    Icosphere(IcosphereConfig(**options, radius=3.0)).run(st)
    assert st.mesh.n_vertices == n_vertices and st.mesh.n_faces == 2 * n_vertices - 4
    np.testing.assert_allclose(np.linalg.norm(st.mesh.vertices, axis=1), 3.0)
    assert st.mesh.signed_volume > 0 and st.input_mesh is not st.mesh


# --- clean ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", shared_mesh_names() or ["cad_unit_cube.stl"])
def test_every_shared_mesh_cleans_outward(tmp_path, name):
    mesh = read_mesh(shared_mesh(name))
    st = state_with(tmp_path, mesh)
    Clean(CleanConfig()).run(st)
    out = st.mesh
    rep = st.metrics["clean"]
    assert out.is_closed and coherent(out) and out.signed_volume > 0
    assert rep["faces"] == [mesh.n_faces, out.n_faces] and rep["non_manifold_edges"] == 0
    # the shared meshes are clean already: nothing changes, attributes stay
    assert rep["changed"] is False and rep["changes"] == {}
    # inverted: every face flipped back, geometry untouched
    flipped = mesh.copy(faces=mesh.faces[:, ::-1])
    fixed, rep2 = clean_mesh(flipped)
    assert fixed.signed_volume == pytest.approx(mesh.signed_volume)
    assert coherent(fixed) and rep2["changes"]["orient_outward"]["faces_flipped"] == mesh.n_faces
    np.testing.assert_array_equal(np.sort(fixed.faces, axis=1), np.sort(mesh.faces, axis=1))


def test_clean_repairs_a_messy_sphere(tmp_path):
    s = icosphere(subdivisions=2)
    # unwelded corners (STL-like), half the faces flipped, duplicates, a null face,
    # an unreferenced vertex and a fin hanging off one edge
    V = s.vertices[s.faces].reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    flip = np.random.default_rng(1).random(len(F)) < 0.5
    F[flip] = F[flip][:, ::-1]
    a, b = (np.flatnonzero((V == s.vertices[k]).all(axis=1))[0] for k in s.edges[0])
    V = np.vstack([V, [[9.0, 9.0, 9.0]], [[2.0, 2.0, 2.0]]])  # unreferenced, fin tip
    F = np.vstack([F, F[:3], [[0, 0, 1]], [[a, b, len(V) - 1]]])
    mesh = Mesh(V, F)
    st = state_with(tmp_path, mesh)
    Clean(CleanConfig()).run(st)
    out, rep = st.mesh, st.metrics["clean"]
    assert (out.n_vertices, out.n_faces) == (s.n_vertices, s.n_faces)
    assert out.is_closed and coherent(out) and out.signed_volume == pytest.approx(s.signed_volume)
    ch = rep["changes"]
    assert ch["merge_close_vertices"]["vertices"] == [len(V), s.n_vertices + 2]
    assert ch["remove_duplicate_faces"]["faces"][0] - ch["remove_duplicate_faces"]["faces"][1] == 3
    assert ch["remove_dangling_faces"]["faces"][0] - ch["remove_dangling_faces"]["faces"][1] == 1
    assert "orient_coherently" in ch and rep["changed"] is True


def test_clean_splits_non_manifold_vertex(tmp_path):
    a = icosphere(subdivisions=1)
    shift = 2 * a.vertices[0]  # the copy's vertex -v0 lands on v0
    mesh = Mesh(np.vstack([a.vertices, a.vertices + shift]), np.vstack([a.faces, a.faces + a.n_vertices]))
    out, rep = clean_mesh(mesh)
    assert out.n_faces == 160 and out.is_closed and out.signed_volume == pytest.approx(2 * a.signed_volume)
    assert "repair_non_manifold_vertices" in rep["changes"]


def test_clean_keeps_attributes_when_nothing_changes(tmp_path):
    m = lblock(n=2)
    m.face_attributes["tag"] = np.arange(m.n_faces)
    out, rep = clean_mesh(m)
    assert rep["changed"] is False
    np.testing.assert_array_equal(out.face_attributes["tag"], np.arange(m.n_faces))


# --- remesh ---------------------------------------------------------------------------------


def test_remesh_absolute_edge_keeps_features(tmp_path):
    mesh = read_mesh(shared_mesh("cad_7_8ths_cube.stl"))  # 40 x 40 x 40 minus an octant
    st = state_with(tmp_path, mesh)
    Remesh(RemeshConfig(edge_length=5.0, iterations=6)).run(st)
    out, rep = st.mesh, st.metrics["remesh"]
    assert out.is_closed and coherent(out) and out.n_faces > 10 * mesh.n_faces
    assert rep["mean_edge_length"] == pytest.approx(5.0, rel=0.15)
    # feature edges kept: the volume and the 14 corner positions survive
    assert out.signed_volume == pytest.approx(mesh.signed_volume, rel=1e-4)
    d = np.linalg.norm(out.vertices[None] - mesh.vertices[:, None], axis=2).min(axis=1)
    assert d.max() < 1e-3
    assert st.input_mesh is not out and st.input_mesh.n_faces == mesh.n_faces


def test_remesh_without_features_rounds_corners(tmp_path):
    mesh = read_mesh(shared_mesh("cad_7_8ths_cube.stl"))
    st = state_with(tmp_path, mesh)
    Remesh(RemeshConfig(edge_length=5.0, iterations=6, feature_angle=180)).run(st)
    assert st.mesh.signed_volume < mesh.signed_volume * (1 - 1e-3)


def test_remesh_percentage_of_diagonal(tmp_path):
    mesh = read_mesh(shared_mesh("tet_mambo_B0.mesh"))
    st = state_with(tmp_path, mesh)
    Remesh(RemeshConfig(edge_percent=4.0, iterations=4)).run(st)
    rep = st.metrics["remesh"]
    assert rep["target_edge_length"] == pytest.approx(0.04 * mesh.bbox_diagonal)
    assert rep["mean_edge_length"] == pytest.approx(rep["target_edge_length"], rel=0.15)
    assert st.mesh.is_closed and st.mesh.signed_volume > 0


def test_remesh_refuses_absurd_target(tmp_path):
    st = state_with(tmp_path, read_mesh(shared_mesh("cad_unit_cube.stl")))
    with pytest.raises(StageError, match="faces"):
        Remesh(RemeshConfig(edge_length=1e-5)).run(st)


# --- subdivide ------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["loop", "midpoint"])
def test_subdivide_splits_every_face(tmp_path, method):
    mesh = read_mesh(shared_mesh("org_decimated_knight.off"))
    st = state_with(tmp_path, mesh)
    Subdivide(SubdivideConfig(method=method, iterations=2)).run(st)
    out = st.mesh
    assert out.n_faces == 16 * mesh.n_faces and out.is_closed and coherent(out)
    assert out.n_vertices == mesh.n_vertices + len(mesh.edges) + 2 * len(mesh.edges) + 3 * mesh.n_faces
    if method == "midpoint":
        assert out.signed_volume == pytest.approx(mesh.signed_volume, rel=1e-9)
    else:  # Loop smooths: the volume shrinks a little
        assert 0.8 * mesh.signed_volume < out.signed_volume < mesh.signed_volume


def test_subdivide_threshold_skips_short_edges(tmp_path):
    mesh = read_mesh(shared_mesh("org_decimated_knight.off"))
    st = state_with(tmp_path, mesh)
    lengths = np.linalg.norm(np.diff(mesh.vertices[mesh.edges], axis=1)[:, 0], axis=1)
    Subdivide(SubdivideConfig(method="midpoint", threshold=float(np.median(lengths)))).run(st)
    assert mesh.n_faces < st.mesh.n_faces < 4 * mesh.n_faces


def test_subdivide_to_edge_percent_keeps_every_input_point_and_edge(tmp_path):
    """A coarse CAD box: long edges are split until none is longer than 2% of the diagonal; the
    input vertices stay, every input edge becomes a straight chain, the volume is unchanged."""
    import trimesh

    box = Mesh.from_trimesh(trimesh.creation.box(extents=(1.0, 2.0, 4.0)))
    st = state_with(tmp_path, box)
    Subdivide(SubdivideConfig(method="midpoint", edge_percent=2.0, iterations=12)).run(st)
    out = st.mesh
    lengths = np.linalg.norm(np.diff(out.vertices[out.edges], axis=1)[:, 0], axis=1)
    assert lengths.max() <= 0.02 * box.bbox_diagonal + 1e-12
    assert st.metrics["subdivide"]["iterations"] >= 5 and not st.metrics["subdivide"]["budget_reached"]
    assert out.is_closed and coherent(out)
    assert out.signed_volume == pytest.approx(box.signed_volume, rel=1e-12)
    d = np.linalg.norm(box.vertices[:, None] - out.vertices[None], axis=2).min(axis=1)
    assert d.max() < 1e-12  # the 8 corners are still vertices
    # points along each input edge are vertices too: the edge survives as a chain
    t = np.linspace(0, 1, 5)[1:-1]
    for a, b in box.edges:
        pts = box.vertices[a] + t[:, None] * (box.vertices[b] - box.vertices[a])
        inside = np.isclose(np.abs(out.vertices[None] - pts[:, None]).sum(-1), 0).any(1)
        assert inside.all()


def test_subdivide_face_budget_stops_before_exceeding(tmp_path):
    import trimesh

    box = Mesh.from_trimesh(trimesh.creation.box())
    st = state_with(tmp_path, box)
    Subdivide(SubdivideConfig(method="midpoint", edge_percent=1.0, iterations=12, max_faces=5000)).run(st)
    m = st.metrics["subdivide"]
    assert m["budget_reached"] and st.mesh.n_faces <= 5000 and st.mesh.n_faces * 4 > 5000


def test_subdivide_fit_budget_raises_the_threshold_instead(tmp_path):
    """With fit_budget the whole subdivision fits the budget at the lowest threshold found: every
    edge within that threshold, which is below the longest edge that stopping an iteration short
    leaves; the volume is kept as without a budget."""
    import trimesh

    box = Mesh.from_trimesh(trimesh.creation.box(extents=(1.0, 2.0, 4.0)))
    cfg = dict(method="midpoint", edge_percent=1.0, iterations=12, max_faces=5000)
    short = state_with(tmp_path / "short", box)
    Subdivide(SubdivideConfig(**cfg)).run(short)
    st = state_with(tmp_path / "fit", box)
    Subdivide(SubdivideConfig(**cfg, fit_budget=True)).run(st)
    m, out = st.metrics["subdivide"], st.mesh
    assert not m["budget_reached"] and m["threshold"] > 0.01 * box.bbox_diagonal
    assert out.n_faces <= 5000
    lengths = np.linalg.norm(np.diff(out.vertices[out.edges], axis=1)[:, 0], axis=1)
    short_lengths = np.linalg.norm(np.diff(short.mesh.vertices[short.mesh.edges], axis=1)[:, 0], axis=1)
    assert lengths.max() <= m["threshold"] + 1e-12 < short_lengths.max()
    assert out.is_closed and coherent(out)
    assert out.signed_volume == pytest.approx(box.signed_volume, rel=1e-12)
    # a budget the plain subdivision fits leaves it as it was
    plain = state_with(tmp_path / "plain", box)
    Subdivide(SubdivideConfig(**{**cfg, "max_faces": 1_000_000}, fit_budget=True)).run(plain)
    assert plain.metrics["subdivide"]["threshold"] == pytest.approx(0.01 * box.bbox_diagonal)


# --- export ---------------------------------------------------------------------------------


def test_export_with_labels(tmp_path):
    mesh = read_mesh(shared_mesh("cad_nop_cuboid_tray_with_step.stl"))
    st = state_with(tmp_path, mesh)
    st.labels = normal_labels(st.mesh)
    Export(ExportConfig()).run(st)
    assert set(st.files) == {"surface.ply", "labels.txt"}  # mesh == input mesh: no transfer
    ply = read_mesh(tmp_path / "surface.ply")
    np.testing.assert_array_equal(ply.faces, mesh.faces)
    np.testing.assert_array_equal(ply.face_attributes["label"], st.labels)
    np.testing.assert_allclose(ply.face_attributes["color"][:, :3], LABEL_COLORS[st.labels], atol=1 / 255)
    # vertex colours (for open3d): the dominant label around each vertex
    vl = vertex_labels(mesh, st.labels)
    lo = np.full(mesh.n_vertices, 9)
    hi = np.full(mesh.n_vertices, -1)
    for c in range(3):
        np.minimum.at(lo, mesh.faces[:, c], st.labels)
        np.maximum.at(hi, mesh.faces[:, c], st.labels)
    np.testing.assert_array_equal(vl[lo == hi], lo[lo == hi])  # one label around: that label
    assert np.all((vl >= lo) & (vl <= hi))
    np.testing.assert_allclose(ply.vertex_attributes["color"][:, :3], LABEL_COLORS[vl], atol=1 / 255)
    lines = (tmp_path / "labels.txt").read_text().splitlines()
    assert [int(x) for x in lines] == st.labels.tolist()
    assert st.metrics["export"]["label_counts"] == np.bincount(st.labels, minlength=6).tolist()


def test_export_without_labels(tmp_path):
    st = state_with(tmp_path, lblock(n=2))
    Export(ExportConfig(filename="mesh.obj")).run(st)
    assert st.files == ["mesh.obj"] and read_mesh(tmp_path / "mesh.obj").n_faces == st.mesh.n_faces


def test_export_transfers_labels_to_input_after_remesh(tmp_path):
    """Labels of a remeshed surface come back onto the input faces by closest point."""
    mesh = read_mesh(shared_mesh("cad_7_8ths_cube.stl"))
    st = state_with(tmp_path, mesh)
    Remesh(RemeshConfig(edge_length=6.0, iterations=4)).run(st)
    st.labels = normal_labels(st.mesh)
    Export(ExportConfig(input_filename="input.ply")).run(st)
    assert {"surface.ply", "labels.txt", "input_labels.txt", "input.ply"} <= set(st.files)
    got = np.array([int(x) for x in (tmp_path / "input_labels.txt").read_text().split()])
    assert len(got) == mesh.n_faces
    np.testing.assert_array_equal(got, normal_labels(mesh))
    np.testing.assert_array_equal(read_mesh(tmp_path / "input.ply").face_attributes["label"], got)


def test_transfer_labels_on_remeshed_organic_mesh():
    """On a smooth mesh most input faces get the label of the normal they have."""
    mesh = read_mesh(shared_mesh("org_decimated_knight.off"))
    st = State(out_dir=".")
    st.mesh = mesh
    Subdivide(SubdivideConfig(method="midpoint", iterations=1)).run(st)
    fine = st.mesh
    got = transfer_face_labels(fine, normal_labels(fine), mesh)
    # midpoint subdivision keeps every face's plane, so the transfer must be exact
    np.testing.assert_array_equal(got, normal_labels(mesh))


def test_export_rejects_wrong_label_count(tmp_path):
    st = state_with(tmp_path, lblock(n=1))
    st.labels = np.zeros(3, dtype=int)
    with pytest.raises(StageError, match="labels"):
        Export(ExportConfig()).run(st)


def test_point_triangle_distance_matches_trimesh():
    trimesh = pytest.importorskip("trimesh")
    rng = np.random.default_rng(3)
    tri = rng.normal(size=(500, 3, 3))
    tri[:50, 2] = tri[:50, 0]  # degenerate (segments)
    pts = rng.normal(size=(500, 3)) * 2
    ref = np.linalg.norm(trimesh.triangles.closest_point(tri, pts) - pts, axis=1)
    np.testing.assert_allclose(np.sqrt(point_triangle_distance2(pts, tri)), ref, atol=1e-12)


def test_closest_faces_is_exact():
    """Against brute force over every face (trimesh's own query misses a few near ties)."""
    mesh = read_mesh(shared_mesh("org_decimated_knight.off"))
    rng = np.random.default_rng(0)
    pts = mesh.vertices[rng.integers(0, mesh.n_vertices, 400)] + rng.normal(scale=0.01, size=(400, 3))
    got = closest_faces(mesh.vertices, mesh.faces, pts)
    all_d = point_triangle_distance2(pts[:, None], np.broadcast_to(mesh.vertices[mesh.faces], (400, mesh.n_faces, 3, 3)))
    np.testing.assert_allclose(all_d[np.arange(400), got], all_d.min(axis=1), rtol=0, atol=1e-18)


def test_clean_orients_nested_shells():
    """A hollow ball: the outer shell faces out, the inner (cavity) shell faces into the cavity."""
    outer, inner = icosphere(subdivisions=2, radius=2.0), icosphere(subdivisions=1, radius=1.0)
    far = icosphere(subdivisions=1, radius=1.0)
    far.vertices = far.vertices + [10.0, 0, 0]
    parts = [outer, inner, far]
    for flips in [(False, False, False), (True, True, True), (True, False, True)]:
        V, F, off = [], [], 0
        for part, flip in zip(parts, flips):
            V.append(part.vertices)
            F.append((part.faces[:, ::-1] if flip else part.faces) + off)
            off += part.n_vertices
        out, _ = clean_mesh(Mesh(np.vstack(V), np.vstack(F)))
        n0, n1 = outer.n_faces, outer.n_faces + inner.n_faces
        vols = [Mesh(out.vertices, f).signed_volume for f in (out.faces[:n0], out.faces[n0:n1], out.faces[n1:])]
        assert vols[0] > 0 and vols[1] < 0 and vols[2] > 0, (flips, vols)

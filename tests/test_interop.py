"""The run's mesh outputs open whole, with their labels, in the readers of the field: meshio,
open3d, trimesh and pymeshlab (issue #20). One small graph-cut run (load .. export on a coarse
L-block) writes every file; each reader then opens each of them."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe.mesh.generators import lblock
from relupipe.mesh.io import read_mesh, write_edges, write_mesh
from relupipe.render.colors import label_colors_u8

MESHES = ("surface.ply", "cut.ply", "polycube.ply")
PIPELINE = """name: interop
stages:
  - {type: load, path: INPUT}
  - {type: graphcut}
  - {type: boundaries}
  - {type: charts}
  - {type: polycube, iterations: 2, max_iterations: 4}
  - {type: export, filename: surface.ply}
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from relupipe.pipeline import parse_spec, run

    tmp = tmp_path_factory.mktemp("interop")
    write_mesh(lblock(n=2), tmp / "lblock.obj")
    pipeline, problems = parse_spec(PIPELINE.replace("INPUT", str(tmp / "lblock.obj")), "interop.yaml")
    assert not problems
    return run(pipeline, tmp / "runs")


def _labels(run_dir, name):
    """The labels the run holds for ``name`` (its faces, in its order)."""
    m = read_mesh(run_dir / name)
    return np.asarray(m.face_attributes["label"], dtype=np.int64)


def _faces_by_color(colors, labels):
    """Face colours (uint8 RGB[A]) decode to the palette colour of each face's label."""
    np.testing.assert_array_equal(np.asarray(colors)[:, :3], label_colors_u8(labels)[:, :3])


def test_run_writes_every_mesh_output(run_dir):
    for name in MESHES + ("boundaries.ply", "boundaries.vtk", "labels.txt", "cut_labels.txt"):
        assert (run_dir / name).is_file(), name
    labels = _labels(run_dir, "surface.ply")
    assert set(np.unique(labels)) <= set(range(6)) and len(np.unique(labels)) == 6
    np.testing.assert_array_equal(labels, np.loadtxt(run_dir / "labels.txt", dtype=np.int64))
    np.testing.assert_array_equal(_labels(run_dir, "cut.ply"), np.loadtxt(run_dir / "cut_labels.txt", dtype=np.int64))
    poly = read_mesh(run_dir / "polycube.ply")
    np.testing.assert_array_equal(poly.faces, read_mesh(run_dir / "cut.ply").faces)
    np.testing.assert_array_equal(poly.face_attributes["chart"], read_mesh(run_dir / "cut.ply").face_attributes["chart"])


@pytest.mark.parametrize("name", MESHES)
def test_meshio_reads_each_mesh_output_with_labels(run_dir, name):
    import meshio

    labels = _labels(run_dir, name)
    m = meshio.read(run_dir / name)
    assert [c.type for c in m.cells] == ["triangle"] and len(m.cells[0].data) == len(labels)
    np.testing.assert_array_equal(m.cell_data["label"][0], labels)
    _faces_by_color(np.column_stack([m.cell_data[c][0] for c in ("red", "green", "blue")]), labels)
    assert {"red", "green", "blue"} <= set(m.point_data)
    if name == "polycube.ply":
        assert "chart" in m.cell_data


@pytest.mark.parametrize("name", MESHES)
def test_open3d_reads_each_mesh_output_with_vertex_label_colours(run_dir, name):
    o3d = pytest.importorskip("open3d")
    from relupipe.mesh.graph import vertex_labels

    mesh = read_mesh(run_dir / name)
    om = o3d.io.read_triangle_mesh(str(run_dir / name))
    assert len(om.triangles) == mesh.n_faces and len(om.vertices) == mesh.n_vertices
    assert om.has_vertex_colors()
    want = label_colors_u8(vertex_labels(mesh, mesh.face_attributes["label"]))[:, :3]
    np.testing.assert_array_equal(np.round(np.asarray(om.vertex_colors) * 255).astype(np.uint8), want)


@pytest.mark.parametrize("name", MESHES)
def test_trimesh_reads_each_mesh_output_with_labels(run_dir, name):
    import trimesh

    labels = _labels(run_dir, name)
    t = trimesh.load(run_dir / name, process=False)
    assert isinstance(t, trimesh.Trimesh) and len(t.faces) == len(labels)
    raw = t.metadata["_ply_raw"]["face"]["data"]
    np.testing.assert_array_equal(np.asarray(raw["label"]).reshape(-1), labels)
    # trimesh shows the vertex colours when there are both; the face colours stay in the raw data
    _faces_by_color(np.column_stack([np.asarray(raw[c]).reshape(-1) for c in ("red", "green", "blue")]), labels)


@pytest.mark.parametrize("name", MESHES)
def test_pymeshlab_reads_each_mesh_output_with_label_colours(run_dir, name):
    pymeshlab = pytest.importorskip("pymeshlab")

    labels = _labels(run_dir, name)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(run_dir / name))
    pm = ms.current_mesh()
    assert pm.face_number() == len(labels) and pm.has_face_color()
    # pymeshlab loads no custom PLY properties: the labels travel as the palette's face colours
    _faces_by_color(np.round(pm.face_color_matrix() * 255).astype(np.uint8), labels)


def test_boundaries_are_lines_for_every_reader(run_dir):
    import meshio
    import trimesh

    o3d = pytest.importorskip("open3d")
    pymeshlab = pytest.importorskip("pymeshlab")
    text = (run_dir / "boundaries.ply").read_text()
    n_edges = int(text.split("element edge ")[1].split()[0])
    n_obj = sum(len(line.split()) - 2 for line in (run_dir / "boundaries.obj").read_text().splitlines()
                if line.startswith("l "))
    assert n_edges == n_obj > 0  # every OBJ polyline segment, once
    path = trimesh.load(run_dir / "boundaries.ply")
    assert isinstance(path, trimesh.path.Path3D)
    assert sum(len(e.points) - 1 for e in path.entities) == n_edges
    assert len(o3d.io.read_line_set(str(run_dir / "boundaries.ply")).lines) == n_edges
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(run_dir / "boundaries.ply"))
    assert ms.current_mesh().edge_number() == n_edges
    v = meshio.read(run_dir / "boundaries.vtk")
    assert [c.type for c in v.cells] == ["line"] and len(v.cells[0].data) == n_edges
    assert {"boundary", "label_a", "label_b"} <= set(v.cell_data)
    la, lb = v.cell_data["label_a"][0], v.cell_data["label_b"][0]
    assert np.all((la >= 0) & (la < 6) & (lb >= 0) & (lb < 6) & (la != lb))


@pytest.mark.parametrize("ext", [".vtu", ".vtk"])
def test_vtu_vtk_on_request_keep_labels(tmp_path, ext):
    import meshio

    m = lblock(n=1)
    m.face_attributes["label"] = np.arange(m.n_faces) % 6
    m.vertex_attributes["quality"] = np.linspace(0, 1, m.n_vertices)
    path = write_mesh(m, tmp_path / f"m{ext}", face_colors=label_colors_u8(m.face_attributes["label"]))
    r = meshio.read(path)
    np.testing.assert_array_equal(r.points, m.vertices)
    np.testing.assert_array_equal(r.cells[0].data, m.faces)
    np.testing.assert_array_equal(r.cell_data["label"][0], m.face_attributes["label"])
    np.testing.assert_array_equal(r.cell_data["color"][0], label_colors_u8(m.face_attributes["label"]))
    np.testing.assert_allclose(r.point_data["quality"], m.vertex_attributes["quality"])
    back = read_mesh(path)  # relupipe reads its own VTU / VTK as a surface
    assert back.n_faces == m.n_faces


def test_write_edges_refuses_unknown_format(tmp_path):
    from relupipe.errors import MeshError

    with pytest.raises(MeshError, match="cannot write edges"):
        write_edges(tmp_path / "b.obj", np.zeros((2, 3)), [[0, 1]])


def test_polycube_filename_extension_picks_the_writer_or_is_refused():
    from pydantic import ValidationError

    from relupipe.registry import resolve

    cls = resolve("polycube")
    assert cls.Config(filename="polycube.vtk").filename == "polycube.vtk"
    with pytest.raises(ValidationError, match="must end with"):
        cls.Config(filename="polycube.xyz")
    with pytest.raises(ValidationError, match="must end with"):
        cls.Config(labelled_filename="polycube.obj")


def test_polycube_stage_writes_vtk_as_vtk(run_dir, tmp_path):
    import meshio

    from relupipe.registry import resolve
    from relupipe.state import State

    cut = read_mesh(run_dir / "cut.ply")
    state = State(out_dir=tmp_path)
    state.cut_mesh = cut
    stage = resolve("polycube")(resolve("polycube").Config(filename="poly.vtk", labelled_filename="",
                                                                 iterations=1, max_iterations=1))
    stage.run(state)
    m = meshio.read(tmp_path / "poly.vtk")
    assert len(m.cells[0].data) == cut.n_faces
    np.testing.assert_array_equal(m.cell_data["label"][0], cut.face_attributes["label"])
    assert not (tmp_path / "polycube.ply").exists()

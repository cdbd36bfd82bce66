"""Mesh reading and writing, volume boundaries, generators and the committed samples."""

from __future__ import annotations

import csv

import meshio
import numpy as np
import pytest

from conftest import SAMPLES, SHARED_MESHES, shared_mesh, shared_mesh_names
from relupipe.errors import MeshError
from relupipe.mesh.generators import icosphere, icosphere_level, icosphere_vertex_count, lblock, stepblock
from relupipe.mesh.io import read_mesh, volume_boundary, write_mesh
from relupipe.mesh import Mesh


def coherent(mesh: Mesh) -> bool:
    """Every directed half-edge appears once: neighbouring faces agree on orientation."""
    he = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return len(np.unique(he, axis=0)) == len(he)


def manifest() -> dict[str, dict]:
    path = SHARED_MESHES / "MANIFEST.tsv"
    if not path.exists():
        return {}
    with open(path, newline="") as fh:
        return {row["file"]: row for row in csv.DictReader(fh, delimiter="\t")}


# --- the meshes named in the issue ---------------------------------------------------------


def test_tet_mambo_b0_boundary():
    m = read_mesh(shared_mesh("tet_mambo_B0.mesh"))
    assert m.n_faces == 992
    assert m.is_closed and coherent(m)
    assert m.signed_volume > 0
    # only boundary vertices are kept (the file has 999, some interior)
    assert m.n_vertices == np.unique(m.faces).size == 498
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose(hi - lo, [10, 5, 5])
    # the boundary encloses exactly the tets' total volume
    vol = meshio.read(shared_mesh("tet_mambo_B0.mesh"))
    p = vol.points[vol.cells_dict["tetra"]]
    tets = np.abs(np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))) / 6
    assert m.signed_volume == pytest.approx(tets.sum(), rel=1e-9)


def test_hex_block_out_boundary():
    m = read_mesh(shared_mesh("hex_block_out.mesh"))
    assert m.n_faces == 2400  # 1200 boundary quads, two triangles each
    assert m.is_closed and coherent(m) and m.signed_volume > 0
    # genus 3: V - E + F = 2 - 2g = -4
    assert m.n_vertices - len(m.edges) + m.n_faces == -4


def test_medit_with_cells_and_surface_uses_cells(tmp_path):
    """A Medit file whose Triangles section disagrees with its tets gives the tets' boundary."""
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    path = tmp_path / "two.mesh"
    meshio.write(str(path), meshio.Mesh(points, [("triangle", np.array([[0, 1, 2]])), ("tetra", tets)]))
    m = read_mesh(path)
    assert m.n_faces == 6 and m.is_closed and coherent(m) and m.signed_volume > 0


def test_inverted_tets_still_give_outward_boundary(tmp_path):
    """Cells with negative orientation (corners listed the other way) do not invert the surface."""
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    for order in ([0, 1, 2, 3], [0, 2, 1, 3]):
        path = tmp_path / f"tet{order[1]}.vtk"
        meshio.write(str(path), meshio.Mesh(points, [("tetra", np.array([order]))]))
        m = read_mesh(path)
        assert m.n_faces == 4 and m.signed_volume == pytest.approx(1 / 6)


def test_hex_two_cells(tmp_path):
    """Two hexes sharing a face: 10 boundary quads -> 20 outward triangles (VTU, VTK, Medit)."""
    grid = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1, 2)], dtype=float)
    idx = {tuple(p): i for i, p in enumerate(grid.astype(int))}

    def hexa(x0):
        c = [(x0, 0, 0), (x0 + 1, 0, 0), (x0 + 1, 1, 0), (x0, 1, 0)]
        return [idx[p] for p in c] + [idx[(p[0], p[1], 1)] for p in c]

    for ext in (".vtu", ".vtk", ".mesh"):
        path = tmp_path / f"hex{ext}"
        meshio.write(str(path), meshio.Mesh(grid, [("hexahedron", np.array([hexa(0), hexa(1)]))]))
        m = read_mesh(path)
        assert m.n_faces == 20 and m.n_vertices == 12
        assert m.is_closed and coherent(m) and m.signed_volume == pytest.approx(2.0)


def test_volume_boundary_interior_faces_dropped():
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    faces = volume_boundary(points, [("tetra", np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))])
    assert len(faces) == 6
    assert not any(set(f) == {1, 2, 3} for f in faces.tolist())  # the shared face is interior


@pytest.mark.parametrize("name", shared_mesh_names() or ["cad_unit_cube.stl"])
def test_every_shared_mesh_loads(name):
    m = read_mesh(shared_mesh(name))
    row = manifest().get(name)
    assert m.is_closed and coherent(m)
    assert m.signed_volume > 0, "outward"
    assert np.count_nonzero(m.edge_counts > 2) == 0
    if row:
        n_faces = int(row["n_faces"])
        # hex meshes list boundary quads in the manifest: two triangles each
        assert m.n_faces == (2 * n_faces if row["kind"] == "hex" else n_faces)
        if row["kind"] not in ("tet", "hex"):
            assert m.n_vertices == int(row["n_vertices"])


def test_stl_vertices_welded():
    m = read_mesh(shared_mesh("cad_unit_cube.stl"))
    assert (m.n_vertices, m.n_faces) == (8, 12)


def test_obj_with_uv_seams_keeps_file_vertices():
    m = read_mesh(shared_mesh("org_spot.obj"))  # 2930 'v' lines, 3225 uv coordinates
    assert m.n_vertices == 2930 and m.is_closed


# --- writing --------------------------------------------------------------------------------


def test_ply_round_trip_keeps_attributes_and_doubles(tmp_path):
    m = icosphere(subdivisions=1)
    m.vertices = m.vertices * (1 + 1e-12)  # not representable as float32
    m.face_attributes["label"] = np.arange(m.n_faces) % 6
    m.face_attributes["color"] = np.tile([0.2, 0.4, 0.6], (m.n_faces, 1))
    m.vertex_attributes["quality"] = np.linspace(0.0, 1.0, m.n_vertices)
    m.vertex_attributes["uv"] = np.column_stack([np.arange(m.n_vertices), -np.arange(m.n_vertices)]).astype(float)
    for binary in (True, False):
        path = write_mesh(m, tmp_path / f"m{int(binary)}.ply", binary=binary)
        r = read_mesh(path)
        np.testing.assert_array_equal(r.vertices, m.vertices)
        np.testing.assert_array_equal(r.faces, m.faces)
        np.testing.assert_array_equal(r.face_attributes["label"], m.face_attributes["label"])
        np.testing.assert_allclose(r.face_attributes["color"], m.face_attributes["color"], atol=1 / 255)
        np.testing.assert_allclose(r.vertex_attributes["quality"], m.vertex_attributes["quality"])
        np.testing.assert_array_equal(r.vertex_attributes["uv"], m.vertex_attributes["uv"])
    assert not list(tmp_path.glob(".*"))  # atomic writes leave no temporary files


def test_ply_readable_by_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    m = lblock(n=2)
    m.face_attributes["label"] = np.zeros(m.n_faces, dtype=np.int64)
    path = write_mesh(m, tmp_path / "l.ply")
    om = o3d.io.read_triangle_mesh(str(path))
    assert len(om.triangles) == m.n_faces and len(om.vertices) == m.n_vertices


@pytest.mark.parametrize("ext", [".obj", ".off", ".stl"])
def test_geometry_round_trip(tmp_path, ext):
    m = stepblock(n=2)
    r = read_mesh(write_mesh(m, tmp_path / f"s{ext}"))
    assert (r.n_vertices, r.n_faces) == (m.n_vertices, m.n_faces)
    assert r.is_closed and r.signed_volume == pytest.approx(m.signed_volume, rel=1e-6)


def test_write_unsupported_format(tmp_path):
    with pytest.raises(MeshError, match="cannot write"):
        write_mesh(lblock(n=1), tmp_path / "x.xyz")  # .vtk is written since #20 (meshio)


# --- bad files ------------------------------------------------------------------------------

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
GARBAGE = b"\x00\x12garbage\xff\xfe" * 40

BAD_FILES = {
    "empty.obj": (b"", "empty", None),
    "empty.stl": (b"", "empty", None),
    "garbage.obj": (GARBAGE, "", None),
    "garbage.ply": (GARBAGE, "", None),
    "garbage.off": (GARBAGE, "", None),
    "garbage.stl": (GARBAGE, "", None),
    "garbage.mesh": (GARBAGE, "", None),
    "garbage.vtk": (GARBAGE, "", None),
    "garbage.vtu": (GARBAGE, "", None),
    "text.obj": (b"hello\nthis is not a mesh\n", "", None),
    "nan.obj": ((TRI.replace("v 1 0 0", "v nan 0 0") + "f 1 2 3\n").encode(), "NaN", "vertices"),
    "nan.off": (b"OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", "NaN", "vertices"),
    "nan.mesh": (b"MeshVersionFormatted 1\nDimension 3\nVertices\n4\n0 0 0 0\nnan 0 0 0\n0 1 0 0\n0 0 1 0\n"
                 b"Tetrahedra\n1\n1 2 3 4 0\nEnd\n", "NaN", "vertices"),
    "badidx.obj": ((TRI + "f 1 2 9\n").encode(), "", "faces"),
    "badidx.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "", "faces"),
    "badidx.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                   b"0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "vertex 5", "faces"),
    "badidx.mesh": (b"MeshVersionFormatted 1\nDimension 3\nVertices\n4\n0 0 0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n"
                    b"Tetrahedra\n1\n1 2 3 9 0\nEnd\n", "", "faces"),
    "nofaces.obj": (TRI.encode(), "no faces", "faces"),
    "nofaces.off": (b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "no faces", "faces"),
    "cloud.xyz": (b"1 2 3\n", "unsupported", None),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_file_one_line_error(tmp_path, name, capfd):
    data, text, field = BAD_FILES[name]
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(MeshError) as info:
        read_mesh(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    assert text in msg
    if field:
        assert info.value.field == field and f"field '{field}'" in msg
    out, err = capfd.readouterr()
    assert out == "" and "Error" not in err  # libraries do not print behind our back


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="not found") as info:
        read_mesh(tmp_path / "nope.obj")
    assert "nope.obj" in str(info.value)


# --- generators and samples -----------------------------------------------------------------


def test_icosphere_levels():
    assert [icosphere_vertex_count(k) for k in range(6)] == [12, 42, 162, 642, 2562, 10242]
    assert icosphere_level(5000) == 5  # at least the target, as the thesis's generator
    assert icosphere_level(5000, round="nearest") == 4  # |5000-2562| < |5000-10242|
    assert icosphere_level(5000, round="down") == 4
    assert icosphere_level(2562) == icosphere_level(2562, round="nearest") == 4
    assert icosphere_level(12) == 0 and icosphere_level(1) == 0
    m = icosphere(5000, radius=2.0, round="nearest")
    assert m.n_vertices == 2562 and m.n_faces == 5120 and m.is_closed and coherent(m)
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 2.0)
    assert m.signed_volume > 0


@pytest.mark.parametrize("make, cells, volume", [(lblock, 14, 3.0), (stepblock, 30, 10.0)])
def test_blocks_closed_outward_uniform(make, cells, volume):
    n = 3
    m = make(n=n)
    assert m.n_faces == cells * n * n * 2
    assert m.is_closed and coherent(m) and m.signed_volume == pytest.approx(volume)
    np.testing.assert_allclose(m.face_areas, 0.5 / n**2)


@pytest.mark.parametrize("name, make", [("lblock", lblock), ("stepblock", stepblock)])
def test_committed_samples_match_generator(name, make):
    committed = read_mesh(SAMPLES / f"{name}.obj")
    made = make()
    assert (committed.n_vertices, committed.n_faces) == (made.n_vertices, made.n_faces)
    np.testing.assert_allclose(committed.vertices, made.vertices, atol=1e-7)
    np.testing.assert_array_equal(committed.faces, made.faces)
    assert committed.is_closed and committed.signed_volume > 0
    assert 1000 <= committed.n_faces <= 3000


CUBE_V = ["0 0 0", "1 0 0", "1 1 0", "0 1 0", "0 0 1", "1 0 1", "1 1 1", "0 1 1"]
CUBE_Q = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]


@pytest.mark.parametrize("ext", [".off", ".obj"])
def test_quad_surface_split_into_triangles(tmp_path, ext):
    if ext == ".off":
        text = "OFF\n8 6 0\n" + "\n".join(CUBE_V) + "\n" + "".join(f"4 {a} {b} {c} {d}\n" for a, b, c, d in CUBE_Q)
    else:
        text = "".join(f"v {v}\n" for v in CUBE_V) + "".join(
            f"f {a + 1} {b + 1} {c + 1} {d + 1}\n" for a, b, c, d in CUBE_Q)
    path = tmp_path / f"cube{ext}"
    path.write_text(text)
    m = read_mesh(path)
    assert (m.n_vertices, m.n_faces) == (8, 12) and m.is_closed and m.signed_volume == pytest.approx(1.0)

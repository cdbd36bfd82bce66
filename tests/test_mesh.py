"""The Mesh type: derived data against hand-known values."""

import numpy as np
import pytest

from relupipe.errors import MeshError
from relupipe.mesh import Mesh

# A regular tetrahedron-like closed mesh (outward).
TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def test_areas_normals_volume():
    m = Mesh(TET_V, TET_F)
    assert m.face_areas[:3] == pytest.approx([0.5, 0.5, 0.5])
    assert m.face_areas[3] == pytest.approx(np.sqrt(3) / 2)
    assert m.face_normals[0] == pytest.approx([0, 0, -1])
    assert m.signed_volume == pytest.approx(1 / 6)
    assert m.area == pytest.approx(1.5 + np.sqrt(3) / 2)


def test_edges_and_incidence():
    m = Mesh(TET_V, TET_F)
    assert len(m.edges) == 6
    assert np.all(m.edges[:, 0] < m.edges[:, 1])
    assert m.is_closed
    # every edge has two distinct faces; the faces really contain the edge
    ef = m.edge_faces
    assert np.all(ef >= 0) and np.all(ef[:, 0] != ef[:, 1])
    for e, (a, b) in zip(m.edges, ef):
        assert set(e) <= set(TET_F[a]) and set(e) <= set(TET_F[b])
    # face_edges: slot k joins corners k and k+1
    for f, fe in zip(TET_F, m.face_edges):
        for k in range(3):
            assert set(m.edges[fe[k]]) == {f[k], f[(k + 1) % 3]}
    assert len(m.face_adjacency) == 6


def test_edges_are_sorted_unique_vertex_pairs_of_a_random_soup():
    """edges and face_edges as the row-wise unique of the sorted half-edges: sorted (i, j),
    lexicographic order, with far and unreferenced vertex ids."""
    rng = np.random.default_rng(3)
    F = rng.integers(0, 40, size=(300, 3))
    F[:5] += 10**5  # vertex ids far beyond the others (unreferenced ones between)
    V = rng.random((int(F.max()) + 1, 3))
    m = Mesh(V, F)
    key = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, inverse = np.unique(key, axis=0, return_inverse=True)
    assert np.array_equal(m.edges, edges)
    assert np.array_equal(m.face_edges, inverse.reshape(-1, 3))
    assert Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)).edges.shape == (0, 2)


def test_open_mesh_boundary_and_cache_invalidation():
    m = Mesh(TET_V, TET_F[:3])
    assert not m.is_closed
    assert len(m.boundary_edges) == 3
    m.faces = TET_F
    assert m.is_closed  # cache dropped when faces change


def test_2d_vertices_get_z_zero():
    m = Mesh([[0, 0], [1, 0], [0, 1]], [[0, 1, 2]])
    assert m.vertices.shape == (3, 3) and m.face_normals[0] == pytest.approx([0, 0, 1])


@pytest.mark.parametrize(
    "vertices,faces,field",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "vertices"),
        (TET_V, np.zeros((0, 3), int), "faces"),
        (np.where(TET_V == 1, np.nan, TET_V), TET_F, "vertices"),
        (TET_V, TET_F + 1, "faces"),
    ],
)
def test_validate_rejects(vertices, faces, field):
    with pytest.raises(MeshError) as err:
        Mesh(vertices, faces).validate("x.obj")
    assert err.value.field == field and "x.obj" in str(err.value)


def test_conversions_roundtrip():
    m = Mesh(TET_V, TET_F)
    for back in (Mesh.from_trimesh(m.to_trimesh()), Mesh.from_open3d(m.to_open3d()),
                 Mesh.from_pymeshlab(m.to_pymeshlab())):
        assert np.allclose(back.vertices, TET_V) and np.array_equal(back.faces, TET_F)


def test_edge_normal_cos_of_a_box():
    import trimesh

    m = Mesh.from_trimesh(trimesh.creation.box())
    cos = m.edge_normal_cos
    assert len(cos) == len(m.edges) == 18
    # 12 cube edges at right angles, 6 face diagonals between coplanar triangles
    assert np.count_nonzero(np.isclose(cos, 0.0)) == 12 and np.count_nonzero(np.isclose(cos, 1.0)) == 6


def test_edge_lengths_follow_the_vertices():
    m = Mesh(np.array([[0.0, 0, 0], [3, 0, 0], [0, 4, 0]]), np.array([[0, 1, 2]]))
    assert sorted(m.edge_lengths.tolist()) == [3.0, 4.0, 5.0] and m.mean_edge_length == 4.0
    m.vertices = m.vertices * 2  # cached values are dropped with the vertices
    assert sorted(m.edge_lengths.tolist()) == [6.0, 8.0, 10.0]

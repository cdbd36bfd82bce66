"""pins stage: PCA / bbox extremes, user ids and points, channel axes."""

from __future__ import annotations

import numpy as np
import pytest

from relupipe.errors import RelupipeError
from relupipe.mesh.generators import icosphere
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, LABEL_NAMES, State
from relupipe_builtins.stages.pins import PinsStage
from relupipe.field.pins import principal_axes


def _run(mesh, tmp_path, **options):
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    PinsStage(PinsStage.Config.model_validate(options)).run(state)
    return state


def _rotation(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_pca_pins_extremes_of_a_rotated_ellipsoid(tmp_path):
    base = icosphere(subdivisions=3)
    R = _rotation(20)
    v = (base.vertices * [3.0, 2.0, 1.0]) @ R.T
    state = _run(Mesh(v, base.faces), tmp_path, method="pca")
    pins = state.pins
    assert pins.channel_names == LABEL_NAMES
    assert np.array_equal(pins.values, -np.ones((6, 6)) + 2 * np.eye(6))
    axes = state.extras["channel_axes"]
    assert axes.shape == (6, 3)
    assert np.allclose(np.linalg.norm(axes, axis=1), 1)
    # the +X channel stands for the long axis (rotated x), +Y for the middle one, +Z for z
    assert abs(axes[0] @ R[:, 0]) == pytest.approx(1, abs=1e-3)
    assert abs(axes[2] @ R[:, 1]) == pytest.approx(1, abs=1e-3)
    assert np.allclose(axes[1], -axes[0]) and np.allclose(axes[5], -axes[4])
    assert axes[0, 0] > 0 and axes[2, 1] > 0 and axes[4, 2] > 0  # oriented like the world axes
    proj = (v - v.mean(axis=0)) @ axes.T
    assert np.array_equal(pins.vertices, np.argmax(proj, axis=0))
    assert state.metrics["pins"]["method"] == "pca"


def test_pca_on_a_sphere_falls_back_to_world_axes(tmp_path):
    state = _run(icosphere(subdivisions=2), tmp_path, method="pca")
    assert np.allclose(state.extras["channel_axes"], LABEL_AXES, atol=1e-9)
    assert np.allclose(state.mesh.vertices[state.pins.vertices], LABEL_AXES, atol=1e-9)


def test_principal_axes_match_world_axes_by_permutation():
    base = icosphere(subdivisions=2)
    v = base.vertices * [1.0, 3.0, 2.0]  # longest along y
    axes, var = principal_axes(v, base.faces)
    assert np.allclose(np.abs(axes), np.eye(3), atol=1e-6)
    assert var[1] > var[2] > var[0]


def test_bbox_ids_points(tmp_path):
    mesh = icosphere(subdivisions=2)
    v = mesh.vertices
    s = _run(mesh, tmp_path, method="bbox")
    assert np.allclose(v[s.pins.vertices], LABEL_AXES, atol=1e-9)
    ids = [5, 6, 7, 8, 9, 10]
    s = _run(mesh, tmp_path, method="ids", ids=ids)
    assert s.pins.vertices.tolist() == ids
    assert np.allclose(s.extras["channel_axes"], LABEL_AXES)
    target = v[[11, 3, 4, 0, 1, 2]] + 0.01
    s = _run(mesh, tmp_path, method="points", points=target.tolist())
    assert s.pins.vertices.tolist() == [11, 3, 4, 0, 1, 2]
    s = _run(mesh, tmp_path, method="ids", ids=[0, 1, 2])  # any number of channels
    assert s.pins.n_channels == 3 and s.pins.channel_names == ("ch0", "ch1", "ch2")


def test_errors(tmp_path):
    mesh = icosphere(subdivisions=1)
    with pytest.raises(RelupipeError, match="out of range"):
        _run(mesh, tmp_path, method="ids", ids=[0, 1, 2, 3, 4, 10_000])
    with pytest.raises(RelupipeError, match="same pinned vertex"):
        _run(mesh, tmp_path, method="ids", ids=[0, 0, 2, 3, 4, 5])
    with pytest.raises(Exception, match="needs 'ids'"):
        PinsStage.Config.model_validate({"method": "ids"})


def test_box_pins_are_face_centres_not_a_shared_corner(tmp_path):
    from relupipe.mesh.generators import lblock

    mesh = lblock()
    state = _run(mesh, tmp_path, method="bbox")  # pca axes of an L are its diagonals
    pos = mesh.vertices[state.pins.vertices]
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    for c in range(6):
        axis = c // 2
        # on the extreme face of its axis, and away from that face's edges
        assert pos[c, axis] == pytest.approx(hi[axis] if c % 2 == 0 else lo[axis])
        others = [k for k in range(3) if k != axis]
        assert np.all(pos[c, others] > lo[others] + 0.1 * (hi - lo)[others])
        assert np.all(pos[c, others] < hi[others] - 0.1 * (hi - lo)[others])


def test_twelve_triangle_cube_gets_six_distinct_pins(tmp_path):
    from conftest import shared_mesh
    from relupipe.mesh.io import read_mesh

    state = _run(read_mesh(shared_mesh("cad_unit_cube.stl")), tmp_path, method="pca")
    assert len(set(state.pins.vertices.tolist())) == 6

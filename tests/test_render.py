"""PNG renders (open3d offscreen and the matplotlib fallback) and ``relupipe show``."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from relupipe_builtins.stages.render import Render
from relupipe.render import scene as R
from relupipe.render.colors import LABEL_COLORS
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, State

W, H = 160, 120


def sphere_scene(level: int = 2):
    m = Mesh.from_trimesh(trimesh.creation.icosphere(level))
    labels = np.argmax(m.face_normals @ LABEL_AXES.T, axis=1)
    return m, labels, R.scene_arrays(m.vertices, m.faces, labels, R.label_edges(m, labels), m.vertices[:6])


def colours_present(img: np.ndarray, tol: int = 3, min_pixels: int = 20) -> int:
    """Number of label colours covering at least ``min_pixels`` pixels (to ``tol`` per channel)."""
    ref = np.round(LABEL_COLORS * 255).astype(int)
    px = img.reshape(-1, 3).astype(int)
    return sum(int((np.abs(px - c).max(axis=1) <= tol).sum() >= min_pixels) for c in ref)


def assert_picture(img: np.ndarray, min_colours: int):
    assert img.shape == (H, 3 * W, 3) and img.dtype == np.uint8
    assert img.reshape(-1, 3).std(axis=0).max() > 10  # not blank
    assert colours_present(img) >= min_colours
    black = (img.reshape(-1, 3).max(axis=1) < 60).sum()
    assert black > 0  # boundary lines / pins drawn


def test_label_edges_of_a_cube():
    tm = trimesh.creation.box()
    m = Mesh(tm.vertices, tm.faces)
    labels = np.argmax(m.face_normals @ LABEL_AXES.T, axis=1)
    segs = R.label_edges(m, labels)
    assert segs.shape == (12, 2, 3)  # the cube's 12 edges; diagonals inside a side are not boundaries


def test_boundary_polylines_reads_the_boundaries_structure():
    class B:
        polylines = [np.zeros((3, 3)), np.ones((2, 3))]

    lines = R.boundary_polylines(B())
    assert [len(p) for p in lines] == [3, 2]
    assert R.polylines_to_segments(lines).shape == (3, 2, 3)
    assert R.boundary_polylines(None) is None


def test_matplotlib_fallback_draws_the_labels():
    _, _, sc = sphere_scene()
    (img,) = R.render_matplotlib([sc], width=W, height=H)
    assert_picture(img, 6)  # three views of a sphere show all six labels


def test_raycast_draws_exact_label_colours_lines_and_pins():
    _, _, sc = sphere_scene()
    (img,) = R.render_raycast([sc], width=W, height=H)
    assert_picture(img, 6)
    assert colours_present(img, tol=0, min_pixels=50) == 6
    pin = np.round(np.asarray(R.PIN_COLOR) * 255).astype(np.uint8)
    assert (img.reshape(-1, 3) == pin).all(axis=1).sum() > 0
    # without lines and pins, only label colours and the background remain
    bare = dict(sc, segments=np.zeros((0, 2, 3)), pins=np.zeros((0, 3)))
    (img2,) = R.render_raycast([bare], width=W, height=H)
    allowed = np.vstack([np.round(LABEL_COLORS * 255), [[255, 255, 255]]]).astype(np.uint8)
    px = np.unique(img2.reshape(-1, 3), axis=0)
    assert all((allowed == p).all(axis=1).any() for p in px)


def test_raycast_hides_lines_behind_the_surface():
    m, labels, _ = sphere_scene()
    back = np.array([[[-0.3, -0.3, -1.5], [0.3, 0.3, -1.5]]])  # far behind the sphere, seen from +z
    front = np.array([[[-0.3, -0.3, 1.5], [0.3, 0.3, 1.5]]])
    dirs = R.VIEW_DIRECTIONS
    try:
        R.VIEW_DIRECTIONS = np.array([[0.0, 0.01, 1.0]] * 3)
        dark = []
        for segs in (back, front):
            sc = R.scene_arrays(m.vertices, m.faces, labels, segs)
            (img,) = R.render_raycast([sc], width=W, height=H)
            dark.append(int((img.reshape(-1, 3).max(axis=1) < 60).sum()))
    finally:
        R.VIEW_DIRECTIONS = dirs
    assert dark[0] == 0 and dark[1] > 0


def test_open3d_offscreen_draws_exact_label_colours():
    _, _, sc = sphere_scene()
    try:
        (img,) = R.render_open3d([sc], width=W, height=H, timeout=20)
    except RuntimeError as exc:
        pytest.skip(f"open3d offscreen renderer cannot run here: {exc}")
    assert_picture(img, 6)
    # unlit + no post-processing: the label colours appear exactly
    assert colours_present(img, tol=0, min_pixels=50) == 6


def test_render_stage_writes_both_pngs(tmp_path):
    from PIL import Image

    from relupipe_builtins.stages.polycube import Polycube

    m, labels, _ = sphere_scene()
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    Polycube(Polycube.Config(filename="", max_iterations=2)).run(state)
    for backend in ("raycast", "matplotlib"):
        Render(Render.Config(width=W, height=H, backend=backend)).run(state)
        for name in ("render_labels.png", "render_polycube.png"):
            img = np.asarray(Image.open(tmp_path / name).convert("RGB"))
            assert_picture(img, 3)
            assert name in state.files
        assert state.metrics["render"]["backend"] == backend


def test_render_stage_needs_something_to_draw(tmp_path):
    from relupipe.errors import StageError

    with pytest.raises(StageError, match="nothing to render"):
        Render().run(State(out_dir=tmp_path))


def test_auto_backend_falls_back_in_order(monkeypatch):
    _, _, sc = sphere_scene(1)
    imgs, used, why = R.render_scenes([sc], "auto", width=W, height=H)
    assert used == "raycast" and why is None

    def broken(*args, **kwargs):
        raise RuntimeError("simulated ray-casting failure")

    monkeypatch.setattr(R, "render_raycast", broken)
    monkeypatch.setattr(R, "_OPEN3D_FAILED", "simulated offscreen failure")
    imgs, used, why = R.render_scenes([sc], "auto", width=W, height=H)
    assert used == "matplotlib" and "simulated ray-casting" in why and "simulated offscreen" in why
    assert imgs[0].shape == (H, 3 * W, 3)


def test_named_backend_failure_is_a_stage_error(monkeypatch):
    from relupipe.errors import StageError

    _, _, sc = sphere_scene(1)
    monkeypatch.setattr(R, "_OPEN3D_FAILED", "simulated offscreen failure")
    with pytest.raises(StageError, match="open3d renderer failed"):
        R.render_scenes([sc], "open3d", width=W, height=H)


# --- relupipe show ----------------------------------------------------------------------------
def make_run(tmp_path):
    from relupipe_builtins.stages.polycube import Polycube
    from relupipe.atomic import write_json, write_lines
    from relupipe.mesh.io import write_mesh

    m, labels, _ = sphere_scene(1)
    write_mesh(m, tmp_path / "surface.ply")
    write_lines(tmp_path / "labels.txt", labels)
    state = State(out_dir=tmp_path)
    state.mesh, state.labels = m, labels
    Polycube(Polycube.Config(max_iterations=1)).run(state)
    write_json(tmp_path / "metrics.json", {"pins": {"positions": m.vertices[:6].tolist()}})
    return m, labels


def test_show_without_display_says_so(tmp_path, monkeypatch):
    from relupipe.cli import main

    make_run(tmp_path)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = CliRunner().invoke(main, ["show", str(tmp_path)])
    assert result.exit_code != 0
    assert "no display" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_show_reports_a_missing_run_folder(tmp_path):
    from relupipe.cli import main

    result = CliRunner().invoke(main, ["show", str(tmp_path / "nope")])
    assert result.exit_code != 0 and "run folder not found" in result.output


def test_viewer_loads_what_it_shows(tmp_path):
    from relupipe.render.viewer import geometries, load_run

    m, labels = make_run(tmp_path)
    view = load_run(tmp_path)
    assert view.mesh.n_faces == m.n_faces
    # the polycube (whose map may split faces of the mesh) comes with one label per face of its own
    assert view.sources[-1] == "polycube.ply" and len(view.polycube_labels) == view.polycube.n_faces
    assert set(view.polycube_labels.tolist()) == set(labels.tolist())
    assert len(view.segments) == len(R.label_edges(m, labels)) and view.pins.shape == (6, 3)
    geoms = geometries(view)
    assert len(geoms) == 2 + 6 + 1  # mesh, lines, six pins, polycube


def test_losses_plot_is_linear_where_values_reach_zero_and_shows_beta_only_when_it_moves(tmp_path):
    from relupipe.render.plots import plot_losses

    st = np.arange(50.0)
    header = ["step", "total", "beta", "a_weighted", "b_weighted"]
    zero = np.column_stack([st, 1 / (st + 1), np.full(50, 20.0), 0.9 / (st + 1), np.where(st > 20, 0.0, 0.1 / (st + 1))])
    assert plot_losses(tmp_path / "l1.png", header, zero, ["a", "b"]) == {"log": False, "beta_axis": False}
    wide = zero.copy()
    wide[:, 4] = 0.1 / (st + 1) ** 3
    wide[:, 2] = np.linspace(1, 20, 50)
    assert plot_losses(tmp_path / "l2.png", header, wide, ["a", "b"]) == {"log": True, "beta_axis": True}
    assert (tmp_path / "l1.png").stat().st_size > 1000


def test_raycast_shades_hatches_invalid_faces_and_draws_open_edges_red():
    m, labels, sc = sphere_scene()
    bare = dict(sc, segments=np.zeros((0, 2, 3)), pins=np.zeros((0, 3)))
    (flat,) = R.render_raycast([bare], width=W, height=H)
    half = m.face_centroids[:, 0] > 0 if hasattr(m, "face_centroids") else m.vertices[m.faces].mean(1)[:, 0] > 0
    edge = np.array([[[0.0, -1.2, 0.0], [0.0, 1.2, 0.0]]])
    (shaded,) = R.render_raycast([R.decorate_scene(bare, True)], width=W, height=H)
    (marked,) = R.render_raycast([R.decorate_scene(bare, False, invalid=half, open_segments=edge)], width=W, height=H)
    on = (flat != 255).any(axis=2)
    assert (shaded[on].astype(int) <= flat[on].astype(int)).all()  # Lambert only darkens
    assert (shaded[on] != flat[on]).any(axis=1).mean() > 0.3
    assert colours_present(shaded, tol=3, min_pixels=5) >= 3  # faces turned to the camera keep their colour
    dark = (marked[on].max(axis=1) < 90).sum()
    assert dark > 50 and (flat[on].max(axis=1) < 90).sum() == 0  # the stripes
    red = np.round(np.asarray(R.OPEN_COLOR) * 255).astype(np.uint8)
    assert (marked.reshape(-1, 3) == red).all(axis=1).sum() > 10


def test_overlay_draws_the_six_label_swatches_and_keeps_the_size():
    from relupipe.render.overlay import annotate

    m, _, sc = sphere_scene()
    img = np.full((H, 3 * W, 3), 255, dtype=np.uint8)
    out = annotate(img, R.view_bases(m.vertices), {"invalid": True, "open": True})
    assert out.shape == img.shape
    assert colours_present(out, tol=0, min_pixels=5) == 6  # the six swatches

"""optimize stage: schedules, pins, determinism, swapping losses by YAML, the sphere result."""

from __future__ import annotations

import json

import numpy as np
import pytest

from relupipe.pipeline import parse_spec, read_spec, run
from relupipe.state import Pins, State

from conftest import PIPELINES
from relupipe_builtins.stages.optimize import Optimize, OptimizeConfig
from relupipe.optim.schedule import beta_at, lr_factor


def _pipeline(text, tmp_path, **kw):
    pipeline, problems = parse_spec(text)
    assert not problems, problems
    return run(pipeline, tmp_path / "out", **kw)


SMALL = """
name: small
stages:
  - type: icosphere
    subdivisions: 2
  - type: pins
  - type: optimize
    iterations: {iterations}
    initializer: {init}
    progress: false
    threads: 1
    losses:
      - {{type: {contour}, weight: 1.0, ramp: 0.2}}
      - {{type: area_balance, weight: 1.0, ramp: 0.2}}
      - {{type: smoothness, weight: 0.01}}
"""


def test_schedules():
    cfg = OptimizeConfig(schedule="onecycle", iterations=101)
    assert lr_factor(cfg, 0, 101) == pytest.approx(1 / 25)
    assert lr_factor(cfg, 30, 101) == pytest.approx(1.0)
    assert lr_factor(cfg, 100, 101) == pytest.approx(1 / 25 / 1e4)
    mp = OptimizeConfig(schedule="multiphase", phases=2, phase_decay=0.5)
    vals = [lr_factor(mp, t, 101) for t in range(101)]
    assert max(vals[:50]) == pytest.approx(1.0, abs=1e-3)
    assert max(vals[51:]) == pytest.approx(0.5, abs=1e-3)
    assert lr_factor(OptimizeConfig(schedule="constant"), 7, 100) == 1.0
    assert beta_at(cfg, 0.0) == 1.0 and beta_at(cfg, 1.0) == 40.0 and beta_at(cfg, 0.5) == 20.5


def test_outputs_pins_exact_and_metrics(tmp_path):
    out = _pipeline(SMALL.format(iterations=15, init="normals", contour="contour"), tmp_path)
    field = np.load(out / "field.npy")
    metrics = json.loads((out / "metrics.json").read_text())
    pins = metrics["pins"]["vertices"]
    expected = -np.ones((6, 6)) + 2 * np.eye(6)
    assert np.array_equal(field[pins], expected)  # exactly, after every step
    m = metrics["optimize"]
    assert m["iterations"] == 15 and m["stop_reason"] == "iterations" and not m["stopped_early"]
    assert 0 < m["cpu_seconds"] and m["cpu_ms_per_iteration"] == pytest.approx(1000 * m["cpu_seconds"] / 15, rel=1e-3)
    assert set(m["final_losses"]) == {"contour", "area_balance", "smoothness"}
    assert all(np.isfinite(v) for v in m["final_losses"].values())
    ev = m["evaluation"]
    assert sum(ev["area_fractions"].values()) == pytest.approx(1.0, abs=1e-5)
    assert {"boundary", "field", "components"} <= set(ev)
    lines = (out / "losses.csv").read_text().splitlines()
    assert lines[0].startswith("step,total,beta,lr,contour,area_balance,smoothness")
    assert len(lines) == 16
    assert (out / "losses.png").stat().st_size > 1000


def test_deterministic_under_seed(tmp_path):
    text = SMALL.format(iterations=10, init="thesis", contour="contour")
    a = np.load(_pipeline(text, tmp_path / "a", seed=3) / "field.npy")
    b = np.load(_pipeline(text, tmp_path / "b", seed=3) / "field.npy")
    c = np.load(_pipeline(text, tmp_path / "c", seed=4) / "field.npy")
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("contour", ["contour_compact", "plane_offsets", "adjacency_direction"])
def test_swap_contour_loss_by_yaml(contour, tmp_path):
    out = _pipeline(SMALL.format(iterations=5, init="normals", contour=contour), tmp_path)
    m = json.loads((out / "metrics.json").read_text())["optimize"]
    assert m["iterations"] == 5 and contour in m["final_losses"]
    if contour == "plane_offsets":
        assert len(m["loss_reports"]["plane_offsets"]["offsets"]) == 15


@pytest.mark.parametrize("name", ["sphere", "sphere_plane_offsets", "sphere_adjacency_direction",
                                  "sphere_contour_compact"])
def test_shipped_sphere_pipelines_validate(name):
    pipeline, problems = read_spec(PIPELINES / f"{name}.yaml")
    assert not problems
    straighten = ["straighten"] if name == "sphere" else []  # the variants show their contour loss's own boundaries
    assert [e.type for e in pipeline.stages] == ["icosphere", "pins", "optimize", "boundaries", *straighten, "charts",
                                                 "render", "export"]


def test_sphere_six_connected_charts_equal_areas(tmp_path):
    pipeline, problems = read_spec(PIPELINES / "sphere.yaml", overrides=[("icosphere.subdivisions", 3), ("optimize.threads", 1)])
    assert not problems
    out = run(pipeline, tmp_path)
    metrics = json.loads((out / "metrics.json").read_text())
    m = metrics["optimize"]
    ev = m["evaluation"]
    assert ev["all_regions_connected"] and set(ev["components"].values()) == {1}
    assert ev["max_area_deviation"] <= 0.005
    assert m["iterations"] <= 1000 and m["stop_reason"] == "converged"
    # the mesh and a picture of the field's charts, as a user opens them
    assert metrics["charts"]["valid"] and metrics["charts"]["n_charts"] == 6
    assert {"surface.ply", "render_labels.png", "labels.txt", "cut.ply"} <= {p.name for p in out.iterdir()}
    # straighten: the field's boundaries onto their planes where that pays (at this coarse size
    # none does; the shipped 10,242-vertex sphere goes from 1.4e-3 to 5e-5), never worse
    st = metrics["straighten"]
    assert metrics["charts"]["planarity_rms_mean"] <= st["planarity_before"] + 1e-12


def test_thesis_init_reaches_six_charts_on_small_sphere(tmp_path):
    pipeline, problems = read_spec(PIPELINES / "sphere.yaml", overrides=[
        ("icosphere.subdivisions", 2), ("optimize.initializer", "thesis"), ("optimize.stop_area_tol", 0.01),
        ("optimize.threads", 1)])
    assert not problems
    m = json.loads((run(pipeline, tmp_path) / "metrics.json").read_text())["optimize"]
    assert m["stop_reason"] == "converged" and 0 < m["iterations"] <= 1000
    assert m["evaluation"]["max_area_deviation"] <= 0.01


def test_one_channel_field_and_patience(tmp_path):
    from scipy.spatial import Delaunay

    from relupipe.mesh import Mesh

    rng = np.random.default_rng(0)
    p = rng.random((150, 2))
    mesh = Mesh(p, Delaunay(p).simplices)
    state = State(out_dir=tmp_path)
    state.mesh = mesh
    state.pins = Pins([int(p[:, 0].argmin()), int(p[:, 0].argmax())], [[1.0], [-1.0]])
    cfg = Optimize.Config.model_validate({
        "iterations": 500, "initializer": "laplace", "schedule": "constant", "lr": 1e-3, "patience": 5,
        "progress": False, "plot": False, "threads": 1,
        "losses": [{"type": "smoothness"}, {"type": "sigmoid_area_balance"}]})
    Optimize(cfg, name="optimize").run(state)
    assert state.field.shape == (150, 1) and state.labels.shape == (len(mesh.faces),)
    m = state.metrics["optimize"]
    assert m["stop_reason"] == "patience" and m["iterations"] < 500
    assert state.field[state.pins.vertices, 0].tolist() == [1.0, -1.0]


def test_unknown_initializer_and_bad_loss_rejected():
    with pytest.raises(Exception, match="nonexistent"):
        Optimize.Config.model_validate({"losses": [{"type": "nonexistent_loss"}]})
    _, problems = parse_spec("stages:\n  - type: optimize\n    losses: [{type: contour, options: {bogus: 1}}]\n")
    assert problems


def test_hold_sharp_keeps_the_start_on_sharp_edge_vertices(tmp_path):
    """hold_sharp: vertices on sharp edges keep the initial field (like pins); others move."""
    from conftest import ROOT
    from relupipe.mesh.graph import sharp_vertices
    from relupipe.mesh.io import read_mesh

    text = """
name: held
stages:
  - type: load
    path: {path}
  - type: graphcut
  - type: repair
  - type: label_pins
  - type: optimize
    iterations: {iterations}
    initializer: labels
    init_options: {{smooth: 2}}
    hold_sharp: 30
    lr: 0.01
    schedule: constant
    progress: false
    threads: 1
    losses:
      - {{type: normal_fidelity}}
      - {{type: smoothness, weight: 0.01}}
"""
    path = ROOT / "samples" / "stepblock.obj"
    start = np.load(_pipeline(text.format(path=path, iterations=0), tmp_path / "a") / "field.npy")
    out = _pipeline(text.format(path=path, iterations=20), tmp_path / "b")
    field = np.load(out / "field.npy")
    mesh = read_mesh(path)
    sharp = sharp_vertices(mesh, 30)
    metrics = json.loads((out / "metrics.json").read_text())["optimize"]
    assert 0 < len(sharp) < mesh.n_vertices and metrics["held_vertices"] > 0.9 * len(sharp)
    assert np.array_equal(field[sharp], start[sharp])
    free = np.setdiff1d(np.arange(mesh.n_vertices), sharp)
    assert np.abs(field[free] - start[free]).max() > 1e-3


@pytest.mark.parametrize("decoupled", [True, False])
def test_written_out_adam_steps_equal_torch_optim(decoupled):
    """``relupipe.optim.adam.Adam`` takes the same steps as torch's AdamW / Adam under a changing
    learning rate, bit for bit, a parameter without a gradient at some steps included."""
    import torch

    from relupipe.optim.adam import Adam

    g = torch.Generator().manual_seed(0)
    start = [torch.randn(50, 6, generator=g), torch.randn(7, generator=g)]
    ours = [torch.nn.Parameter(x.clone()) for x in start]
    ref = [torch.nn.Parameter(x.clone()) for x in start]
    kw = dict(lr=0.02, betas=(0.9, 0.99), eps=1e-8, weight_decay=0.01)
    opt = Adam(ours, decoupled=decoupled, **kw)
    ref_opt = (torch.optim.AdamW if decoupled else torch.optim.Adam)(ref, foreach=False, **kw)
    for step in range(12):
        lr = 0.02 * (0.5 + 0.5 * np.cos(step))
        opt.param_groups[0]["lr"] = ref_opt.param_groups[0]["lr"] = lr
        grads = [torch.randn(x.shape, generator=g) for x in start]
        for params in (ours, ref):
            for k, (p, gr) in enumerate(zip(params, grads)):
                p.grad = None if (k == 1 and step % 3 == 1) else gr.clone()
        opt.step()
        ref_opt.step()
    for a, b in zip(ours, ref):
        assert torch.equal(a, b)


def test_optimize_does_not_import_the_compiler(tmp_path):
    """torch.optim's optimizers import torch._dynamo (seconds of a run's wall time); the loop's
    own Adam does not."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from relupipe.pipeline import parse_spec, run\n"
        f"spec, _ = parse_spec({SMALL.format(iterations=3, init='normals', contour='contour')!r})\n"
        f"run(spec, {str(tmp_path / 'out')!r})\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "False"

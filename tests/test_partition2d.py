"""2D partition (thesis chapter 3): losses, stages, and the optimized partition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relupipe.loss import LossContext, LossSpec
from relupipe.mesh import Mesh
from relupipe.optim.tensors import MeshTensors


def _square(n=300, seed=0):
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    V = rng.random((n, 2))
    return Mesh(V, Delaunay(V).simplices)


def _ctx(mesh, beta=20.0):
    return LossContext(mesh=MeshTensors(mesh, "cpu", torch.float64), beta=beta)


def test_smoothness_closed_form_any_channels():
    mesh = _square(60)
    ctx = _ctx(mesh)
    rng = np.random.default_rng(1)
    F = rng.normal(size=(mesh.n_vertices, 6))
    E = mesh.edges
    want = ((F[E[:, 0]] - F[E[:, 1]]) ** 2).sum()
    loss = LossSpec(type="smoothness").build()
    assert abs(float(loss(torch.tensor(F), ctx)) - want) < 1e-9 * want
    mean = LossSpec(type="smoothness", options={"reduction": "mean"}).build()
    assert abs(float(mean(torch.tensor(F), ctx)) - want / len(E)) < 1e-9
    # scalar (N,) fields too; a constant field is perfectly smooth
    assert float(loss(torch.ones(mesh.n_vertices, dtype=torch.float64), ctx)) == 0


def test_sigmoid_area_balance_tends_to_exact_fraction():
    from relupipe.field.ops import positive_area_fraction

    mesh = _square(400)
    f = torch.tensor(mesh.vertices[:, 0] - 0.3 + 0.2 * mesh.vertices[:, 1])
    exact = float(positive_area_fraction(mesh.vertices, mesh.faces, f.numpy()))
    loss = LossSpec(type="sigmoid_area_balance", options={"samples": 8, "beta": 2000.0}).build()
    got = float(loss(f[:, None], _ctx(mesh)))
    assert abs(np.sqrt(got) - abs(exact - 0.5)) < 2e-3
    # the balanced line x = 1/2 gives ~0 (beta from the context)
    half = torch.tensor(mesh.vertices[:, 0] - 0.5)
    assert float(LossSpec(type="sigmoid_area_balance").build()(half, _ctx(mesh, 50.0))) < 1e-6


def test_gradient_alignment_zero_for_a_linear_field_and_positive_for_a_bent_one():
    mesh = _square(300)
    ctx = _ctx(mesh)
    V = mesh.vertices
    hard = LossSpec(type="gradient_alignment").build()
    soft = LossSpec(type="gradient_alignment", options={"crossing": "soft"}).build()
    lin = torch.tensor(V[:, 0] - 0.5 + 0.3 * V[:, 1])
    assert float(hard(lin, ctx)) < 1e-20 and float(soft(lin, ctx)) < 1e-20
    bent = torch.tensor(np.abs(V[:, 0] - 0.5) - 0.25 + 0.5 * (V[:, 1] - 0.5), requires_grad=True)
    val = hard(bent, ctx)
    assert float(val.detach()) > 0.01
    (g,) = torch.autograd.grad(val, bent)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    # only adjacent pairs that both cross count: a hand-built pair of triangles
    two = Mesh(np.array([[0.0, 0], [1, 0], [0, 1], [1, 1]]), np.array([[0, 1, 2], [1, 3, 2]]))
    c2 = _ctx(two)
    f = torch.tensor([1.0, -1.0, 1.0, 0.5])  # grads (-2, 0) and (-0.5, 1.5)
    g1 = np.array([-2.0, 0.0]) / 2
    g2 = np.array([-0.5, 1.5]) / np.hypot(0.5, 1.5)
    assert abs(float(hard(f, c2)) - ((g1 - g2) ** 2).sum()) < 1e-6
    assert float(hard(torch.tensor([-1.0, 1.0, 1.0, 2.0]), c2)) == 0  # second face does not cross


# --- stages -------------------------------------------------------------------------------


def _state(tmp_path, seed=0):
    from relupipe.state import State

    return State(out_dir=tmp_path, seed=seed)


@pytest.mark.parametrize("shape", ["square", "notch", "lshape"])
def test_domain2d_covers_the_domain(tmp_path, shape):
    from relupipe_builtins.thesis.domain2d import Domain2D
    from relupipe.mesh.domain2d import inside

    st = _state(tmp_path)
    Domain2D(Domain2D.Config(shape=shape, n_points=800)).run(st)
    m = st.mesh
    assert m.n_vertices == 800 and np.all(m.vertices[:, 2] == 0)
    want = {"square": 1.0, "notch": 1 - 0.2 * 0.35, "lshape": 0.75}[shape]
    assert abs(m.area - want) < 1e-9  # the outline is sampled: the mesh tiles the domain exactly
    cfg = Domain2D.Config(shape=shape)
    assert inside(cfg, m.vertices[:, :2]).all()
    assert inside(cfg, m.vertices[m.faces].mean(1)[:, :2]).all()
    e1 = m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]]
    e2 = m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]]
    assert (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0).all()  # counter-clockwise
    assert m.edge_counts.max() == 2  # manifold
    # seeded
    st2 = _state(tmp_path)
    Domain2D(Domain2D.Config(shape=shape, n_points=800)).run(st2)
    assert np.array_equal(st2.mesh.vertices, m.vertices)


def test_pins2d_choice(tmp_path):
    from relupipe_builtins.thesis.domain2d import Domain2D
    from relupipe_builtins.thesis.pins2d import Pins2D

    st = _state(tmp_path)
    Domain2D(Domain2D.Config(n_points=500)).run(st)
    Pins2D().run(st)
    V = st.mesh.vertices
    a, b, c = st.pins.vertices
    assert V[a, 0] == V[:, 0].min() and V[b, 0] == V[:, 0].max()
    assert st.pins.values.tolist() == [[1.0], [-1.0], [0.0]] and st.pins.n_channels == 1
    mid = 0.5 * (V[a] + V[b])
    d = np.linalg.norm(V - mid, axis=1)
    d[[a, b]] = np.inf
    assert c == int(np.argmin(d))
    assert st.extras["pins2d"] == {"A": a, "B": b, "C": c}


def test_evaluate_partition_on_known_fields(tmp_path):
    from relupipe_builtins.thesis.domain2d import Domain2D
    from relupipe.field.evaluate2d import evaluate_partition
    from relupipe_builtins.thesis.pins2d import Pins2D

    st = _state(tmp_path)
    Domain2D(Domain2D.Config(n_points=600)).run(st)
    Pins2D().run(st)
    V = st.mesh.vertices
    f = 0.5 - V[:, 0]  # the straight cut x = 1/2
    e = evaluate_partition(st.mesh, f)
    assert abs(e["positive_area_fraction"] - 0.5) < 1e-12
    assert e["zero_set"]["n_components"] == 1 and e["single_curve"]
    assert abs(e["zero_set"]["length"] - 1.0) < 1e-12
    assert e["gradient_alignment"]["sum"] < 1e-20
    wavy = 0.5 - V[:, 0] + 0.2 * np.sin(6 * np.pi * V[:, 1])  # still one curve, but bent
    ew = evaluate_partition(st.mesh, wavy)
    assert ew["single_curve"] and ew["gradient_alignment"]["mean"] > 0.01
    blobs = np.cos(5 * np.pi * V[:, 0]) * np.cos(5 * np.pi * V[:, 1])
    eb = evaluate_partition(st.mesh, blobs)
    assert eb["zero_set"]["n_components"] > 1 and not eb["single_curve"]


@pytest.fixture
def one_thread():
    """Small tensors: one torch thread is faster, and far faster on a loaded machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.mark.parametrize("domain", ["square", "notch"])
def test_partition2d_pipeline_meets_the_thesis_goals(tmp_path, domain, one_thread):
    import json

    from relupipe.pipeline import read_spec, run

    from conftest import PIPELINES

    pipeline, problems = read_spec(PIPELINES / "partition2d.yaml", {"domain": domain, "n": 1000},
                                   [("plot2d.resolution", 120)])
    assert not problems
    out = run(pipeline, tmp_path)
    m = json.loads((out / "metrics.json").read_text())
    e = m["evaluate2d"]
    assert m["domain2d"]["n_vertices"] >= 1000
    assert abs(e["positive_area_fraction"] - 0.5) <= 0.02
    assert e["zero_set"]["n_components"] == 1 and e["single_curve"] and e["separates_a_b"]
    assert e["pins_exact"]
    assert [p["value"] for p in e["pins"].values()] == [1.0, -1.0, 0.0]
    ga = e["gradient_alignment"]
    assert ga["before"]["sum"] >= 10 * ga["after"]["sum"]
    assert ga["before"]["mean"] >= 10 * ga["after"]["mean"]
    field = np.load(out / "field.npy")
    assert field.shape == (1000, 1)
    # evaluate2d's 'before' is optimize's initial field: its smoothness is losses.csv's first row
    from relupipe_builtins.initializers.thesis import ThesisInit
    from relupipe.mesh.io import read_mesh

    surf = read_mesh(out / "surface.ply")
    pins = type("P", (), {"vertices": np.array([p["vertex"] for p in e["pins"].values()]),
                          "values": np.array([[1.0], [-1.0], [0.0]]), "n_channels": 1})()
    f0 = ThesisInit()(surf, pins, rng=np.random.default_rng([0, 4]), extras={})
    rows = (out / "losses.csv").read_text().splitlines()
    first = dict(zip(rows[0].split(","), map(float, rows[1].split(","))))
    E = surf.edges
    assert abs(first["smoothness"] - ((f0[E[:, 0], 0] - f0[E[:, 1], 0]) ** 2).sum()) < 1e-6 * first["smoothness"]
    assert surf.n_vertices == 1000 and np.allclose(surf.vertex_attributes["field"], field[:, 0])
    for png in ("field.png", "heaviside.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_heaviside_raster_matches_exact_area(tmp_path):
    from relupipe_builtins.thesis.domain2d import Domain2D
    from relupipe.render.figures import rasterize_heaviside

    st = _state(tmp_path)
    Domain2D(Domain2D.Config(shape="notch", n_points=400)).run(st)
    V = st.mesh.vertices
    f = 0.3 - V[:, 0] + 0.1 * V[:, 1]
    img, _ = rasterize_heaviside(st.mesh, f, 200)
    from relupipe.field.ops import positive_area_fraction

    inside = np.isfinite(img)
    assert abs(inside.mean() - st.mesh.area) < 0.02  # outside the notch is blank
    assert abs(img[inside].mean() - positive_area_fraction(V, st.mesh.faces, f)) < 0.01


def test_triangle_pipeline(tmp_path):
    import json

    from relupipe.pipeline import read_spec, run

    from conftest import PIPELINES

    pipeline, problems = read_spec(PIPELINES / "triangle.yaml", None, [("triangle_figure.resolution", 60)])
    assert not problems
    out = run(pipeline, tmp_path)
    m = json.loads((out / "metrics.json").read_text())["triangle_figure"]
    # values 1, -1, 0.5: the negative corner keeps (1/2)(2/3) = 1/3 of the triangle
    assert abs(m["positive_area_fraction"] - 2 / 3) < 1e-12
    assert (out / "triangle.png").stat().st_size > 1000

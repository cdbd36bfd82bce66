"""2D partition (thesis chapter 3): losses, stages, and the optimized partition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relupipe.loss import LossContext, LossSpec
from relupipe.mesh import Mesh
from relupipe.tensors import MeshTensors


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
    from relupipe.field import positive_area_fraction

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
    assert float(val) > 0.01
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

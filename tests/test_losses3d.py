"""3D field losses: hand-computed values on tiny meshes, finite gradients, active set == dense."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from relupipe.mesh.generators import icosphere
from relupipe.loss import LossContext, LossSpec
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES, Pins
from relupipe.optim.tensors import MeshTensors

@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one intra-op thread is faster, and much faster on a shared, loaded box."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# octahedron: vertices +x -x +y -y +z -z
OCTA_V = np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
OCTA_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
# d = f0 - f1 at the vertices: positive on +-x, +-z, negative on +-y -> 8 crossed edges
OCTA_D = np.array([1.0, 2.0, -1.0, -2.0, 1.0, 3.0])


def _ctx(mesh, beta, c, axes=None, step=0):
    pins = Pins(np.arange(c), -np.ones((c, c)) + 2 * np.eye(c))
    extras = {"channel_axes": axes} if axes is not None else {}
    return LossContext(mesh=MeshTensors(mesh, dtype=torch.float32), beta=beta, pins=pins, extras=extras, step=step)


def _loss(type_, ctx, **options):
    loss = LossSpec(type=type_, options=options).build()
    loss.setup(ctx)
    return loss


def _octa_points():
    """The eight crossing points of d = 0 on the octahedron's edges, by eq. 4.7-4.8."""
    pts = []
    for p in (0, 1, 4, 5):
        for n in (2, 3):
            a = abs(OCTA_D[p]) / (abs(OCTA_D[p]) + abs(OCTA_D[n]))
            pts.append(OCTA_V[p] + a * (OCTA_V[n] - OCTA_V[p]))
    return np.array(pts)


def test_contour_losses_equal_smallest_covariance_eigenvalue_on_octahedron():
    mesh = Mesh(OCTA_V, OCTA_F)
    field = torch.tensor(np.stack([OCTA_D, np.zeros(6)], axis=1), dtype=torch.float32)
    pts = _octa_points()
    expected = np.linalg.eigvalsh(np.cov(pts.T, bias=True))[0]  # mean squared distance to the best plane
    assert expected > 1e-4
    ctx = _ctx(mesh, beta=50.0, c=2)
    for type_ in ("contour", "contour_compact"):
        value = float(_loss(type_, ctx, normalize=False, active_set=False, weight_floor=0)(field, ctx))
        assert value == pytest.approx(expected, rel=1e-4), type_
        # the default weight floor (1 crossing) scales a pair by W / (W + 1), W = 8 crossings here
        floored = float(_loss(type_, ctx, normalize=False, active_set=False)(field, ctx))
        assert floored == pytest.approx(expected * 8 / 9, rel=1e-4), type_


def test_plane_offsets_is_variance_along_the_fixed_normal():
    mesh = Mesh(OCTA_V, OCTA_F)
    field = torch.tensor(np.stack([OCTA_D, np.zeros(6)], axis=1), dtype=torch.float32)
    axes = np.array([[1.0, 0, 0], [-1.0, 0, 0]])  # bisector normal of the pair: +x
    ctx = _ctx(mesh, beta=50.0, c=2, axes=axes)
    loss = _loss("plane_offsets", ctx, normalize=False, active_set=False, weight_floor=0)
    value = float(loss(field, ctx).detach())  # offsets start at the weighted mean
    x = _octa_points()[:, 0]
    assert value == pytest.approx(np.var(x), rel=1e-4)
    assert loss.parameters()[0].item() == pytest.approx(-x.mean(), rel=1e-5)
    # an offset off the mean adds its squared distance
    with torch.no_grad():
        loss.offsets += 0.1
    assert float(loss(field, ctx).detach()) == pytest.approx(np.var(x) + 0.01, rel=1e-4)


def test_adjacency_direction_on_two_triangles():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    mesh = Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))
    d = np.array([-1.0, 1.0, 1.0, 0.0])  # gradients (2, 0) and (1, 1): unit directions differ
    field = torch.tensor(np.stack([d, np.zeros(4)], axis=1), dtype=torch.float32, requires_grad=True)
    ctx = _ctx(mesh, beta=50.0, c=2)
    value = _loss("adjacency_direction", ctx, normalize=False, active_set=False, weight_floor=0)(field, ctx)
    assert float(value.detach()) == pytest.approx(2 - math.sqrt(2), rel=1e-4)
    value.backward()
    assert torch.isfinite(field.grad).all()
    # a linear field has the same gradient on both sides: zero
    lin = torch.tensor(np.stack([-1 + 2 * v[:, 0], np.zeros(4)], axis=1), dtype=torch.float32)
    assert float(_loss("adjacency_direction", ctx, active_set=False)(lin, ctx)) == pytest.approx(0.0, abs=1e-6)


def test_triple_point_by_cramer_rule_at_the_centroid():
    from relupipe.optim import contour as K

    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    faces = torch.tensor([[0, 1, 2]])
    field = torch.eye(3)  # channel k is 1 at corner k: all three equal at the centroid
    trip, _ = K.triple_index(3, "cpu")
    beta, k = 2.0, 20.0
    w, q = K.triple_crossings(field, v, faces, trip, beta, k, symmetric=True)
    assert torch.allclose(q[0, 0], torch.tensor([1 / 3, 1 / 3, 0]), atol=1e-6)
    p = math.exp(beta) / (math.exp(beta) + 2)
    r = 1 / (math.exp(beta) + 2)
    inside = (1 / (1 + math.exp(-k / 3))) ** 3
    assert float(w[0, 0]) == pytest.approx((p ** 3 + 3 * p * r * r + 2 * r ** 3) * inside, rel=1e-5)
    w_ord, _ = K.triple_crossings(field, v, faces, trip, beta, k, symmetric=False)
    assert float(w_ord[0, 0]) == pytest.approx(p ** 3 * inside, rel=1e-5)


def test_area_balance_on_one_triangle():
    mesh = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    field = torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    ctx = _ctx(mesh, beta=1.0, c=2)
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    # samples: centroid (1/3), midpoints of the edges at corner 0 (1/2, 1/2) and opposite (0)
    frac0 = (sig(1 / 3) + sig(0.5) + sig(0.5) + sig(0.0)) / 4
    expected = 2 * abs(frac0 - 0.5)
    assert float(_loss("area_balance", ctx)(field, ctx)) == pytest.approx(expected, rel=1e-6)
    assert float(_loss("area_balance", ctx, samples=1)(field, ctx)) == pytest.approx(2 * abs(sig(1 / 3) - 0.5), rel=1e-6)


@pytest.fixture(scope="module")
def sphere_field():
    mesh = icosphere(subdivisions=3)
    rng = np.random.default_rng(0)
    f = mesh.vertex_normals @ LABEL_AXES.T + rng.normal(0, 0.05, (mesh.n_vertices, 6))
    return mesh, f


LOSSES_3D = ["contour", "contour_compact", "plane_offsets", "adjacency_direction"]


@pytest.mark.parametrize("type_", LOSSES_3D + ["area_balance"])
def test_gradients_finite_random_and_degenerate(type_, sphere_field):
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=40.0, c=6, axes=LABEL_AXES)
    for values in (f, np.zeros_like(f), np.tile([1.0, -1, -1, -1, -1, -1], (len(f), 1))):
        field = torch.tensor(values, dtype=torch.float32, requires_grad=True)
        loss = _loss(type_, ctx)
        value = loss(field, ctx)
        value.backward()
        assert torch.isfinite(value), type_
        assert torch.isfinite(field.grad).all(), type_


@pytest.mark.parametrize("type_", LOSSES_3D)
@pytest.mark.parametrize("beta", [5.0, 40.0, 400.0])  # 5: most entries active, computed on the dense grid
def test_active_set_matches_dense(type_, beta, sphere_field):
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=beta, c=6, axes=LABEL_AXES)
    out = []
    for active in (False, True):
        field = torch.tensor(f, dtype=torch.float32, requires_grad=True)
        loss = _loss(type_, ctx, active_set=active)
        value = loss(field, ctx)
        value.backward()
        out.append((float(value.detach()), field.grad.clone(), loss))
    (dense, g_dense, _), (sparse, g_sparse, loss) = out
    assert sparse == pytest.approx(dense, rel=1e-4, abs=1e-7)
    assert torch.allclose(g_sparse, g_dense, rtol=1e-3, atol=1e-3 * float(g_dense.abs().max()))
    if beta >= 400:  # sharp: only a band around the boundaries is computed
        assert len(loss.active.edges) < 0.6 * len(mesh.edges)


def test_active_set_refreshed_every_few_steps_stays_close(sphere_field):
    mesh, f = sphere_field
    dense_ctx = _ctx(mesh, beta=100.0, c=6, axes=LABEL_AXES)
    dense = _loss("contour", dense_ctx, active_set=False)
    sparse = _loss("contour", dense_ctx, active_set=True, active_every=5, active_slack=0.05)
    rng = np.random.default_rng(1)
    g = f.copy()
    for step in range(5):  # the set from step 0 is reused for steps 1-4 while the field drifts
        dense_ctx.step = step
        field = torch.tensor(g, dtype=torch.float32)
        assert float(sparse(field, dense_ctx)) == pytest.approx(float(dense(field, dense_ctx)), rel=1e-3)
        g = g + rng.uniform(-0.01, 0.01, g.shape)
    assert sparse.active.step == 0


def test_active_set_refreshed_early_once_a_value_moved_beyond_the_slack(sphere_field):
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=40.0, c=6, axes=LABEL_AXES)
    loss = _loss("contour", ctx, active_every=100, active_slack=0.01)
    dense = _loss("contour", ctx, active_set=False)
    g = f.copy()
    for step, move in enumerate([0.0, 0.004, 0.004, 0.03]):  # drift 0.004, 0.008, then 0.038 > 0.01
        ctx.step = step
        g[7, 2] += move
        field = torch.tensor(g, dtype=torch.float32)
        assert float(loss(field, ctx)) == pytest.approx(float(dense(field, ctx)), rel=1e-4)
        assert loss.active.step == (0 if step < 3 else 3)
    ctx.step, ctx.beta = 4, 20.0  # a lower beta widens the margins: refreshed too
    loss(torch.tensor(g, dtype=torch.float32), ctx)
    assert loss.active.step == 4


def test_contour_rejects_active_set_with_raw_weights():
    with pytest.raises(Exception, match="visible"):
        LossSpec(type="contour", options={"visible": False, "active_set": True})
    LossSpec(type="contour", options={"visible": False, "active_set": False})


@pytest.mark.parametrize("visible", [True, False])
def test_sparse_moments_backward_matches_finite_differences(visible):
    """The hand-written backward of the fused sparse crossings (float64 gradcheck on random entries)."""
    from relupipe.optim import contour as K

    g = torch.Generator().manual_seed(0)
    n, c, k = 7, 4, 12
    flat = torch.randn(c * n, dtype=torch.float64, generator=g).requires_grad_(True)
    idx = torch.randint(0, c * n, (6, k), generator=g)
    pair_ids, other_ids = idx[:4], (idx[4:] if visible else None)
    va = torch.randn(3, k, dtype=torch.float64, generator=g)
    dv = torch.randn(3, k, dtype=torch.float64, generator=g)
    lengths = torch.tensor([5, 0, 7])  # a pair without entries too
    pid = torch.repeat_interleave(torch.arange(3), lengths)

    def fn(x):
        return K.SparseMoments.apply(x, pair_ids, other_ids, pid, va, dv, lengths, 3.0)

    assert torch.autograd.gradcheck(fn, (flat,), eps=1e-6, atol=1e-6)


def test_plane_offsets_channel_mismatch_is_a_clear_error(sphere_field):
    from relupipe.errors import StageError

    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=40.0, c=6, axes=LABEL_AXES)
    loss = _loss("plane_offsets", ctx)
    with pytest.raises(StageError, match="set up for 6 channels but the field has 3"):
        loss(torch.tensor(f[:, :3], dtype=torch.float32), ctx)


def _plane_inputs(sparse: bool):
    """A 4-channel field on a small sphere, its crossings' planes (weighted means, normals) and
    a function of the field through ``Crossings.plane_residuals`` about those planes."""
    from relupipe.optim import contour as K
    from relupipe.optim.contour_base import ContourOptions

    mesh = icosphere(subdivisions=2)
    rng = np.random.default_rng(3)
    f = mesh.vertex_normals @ LABEL_AXES[:4].T + rng.normal(0, 0.1, (mesh.n_vertices, 4))
    ctx = _ctx(mesh, beta=30.0 if sparse else 3.0, c=4)
    opts = ContourOptions(active_set=sparse)
    pairs = K.pair_index(4, "cpu")

    def crossings(x):
        active = K.ActiveSet(opts) if sparse else None
        return K.Crossings.of(x, ctx, pairs, active, opts)

    f32 = torch.tensor(f, dtype=torch.float32)
    cr = crossings(f32)
    assert cr.sparse == sparse
    W, S1, S2 = cr.plane_moments()
    mu, scatter = K.covariance(W, S1, S2, scatter=True)
    return f, crossings, mu, K.plane_normals(scatter)


@pytest.mark.parametrize("sparse", [False, True])
def test_plane_residuals_are_the_scatter_about_the_mean_with_its_gradient(sparse):
    """sum w (n . (q - mu))^2 about the weighted mean = n^T (S2 - S1 S1^T / W) n from the
    autograd moments, value and gradient (the mean's derivative vanishes there)."""
    f, crossings, mu, n = _plane_inputs(sparse)
    out = []
    for fused in (True, False):
        x = torch.tensor(f, dtype=torch.float32, requires_grad=True)
        cr = crossings(x)
        if fused:
            W, num = cr.plane_residuals(n, mu)
        else:
            W, S1, S2 = cr.moments()
            num = torch.einsum("pk,pkl,pl->p", n.double(), S2 - S1[:, :, None] * S1[:, None, :] / W[:, None, None], n.double())
        value = (num / (W + 1.0)).sum()
        value.backward()
        out.append((float(value.detach()), x.grad))
    (v_fused, g_fused), (v_ref, g_ref) = out
    assert v_fused == pytest.approx(v_ref, rel=1e-4)
    assert torch.allclose(g_fused, g_ref, rtol=1e-3, atol=1e-4 * float(g_ref.abs().max()))


@pytest.mark.parametrize("sparse", [False, True])
def test_plane_residuals_backward_matches_finite_differences(sparse):
    """The written-out backward of the fused residuals (float64 gradcheck, planes held fixed)."""
    f, crossings, mu, n = _plane_inputs(sparse)

    def fn(x):
        W, num = crossings(x).plane_residuals(n.double(), mu.double())
        return num / (W + 1.0)

    x = torch.tensor(f, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-5)


def test_scatter_matrix_adds_rows_like_index_add():
    from relupipe.optim import contour as K

    idx = torch.tensor([3, 0, 3, 1, 3])
    x = torch.randn(5, 4)
    S = K.scatter_matrix(idx, 6, x.dtype)
    assert torch.allclose(S @ x, torch.zeros(6, 4).index_add_(0, idx, x))


def test_dense_grid_of_a_changing_edge_subset_stays_equal_to_all_edges(sphere_field, monkeypatch):
    """The dense grid's per-refresh gathers (edge rows, scatter matrices) follow the active
    edges as they change: every step equals the loss over all edges."""
    from relupipe.optim import contour as K

    monkeypatch.setattr(K, "DENSE_ABOVE", 10_000)  # the grid of the active edges, never entries
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=40.0, c=6, axes=LABEL_AXES)
    loss = _loss("contour", ctx, active_every=2, active_slack=0.01)
    dense = _loss("contour", ctx, active_set=False)
    rng = np.random.default_rng(2)
    g = f.copy()
    subsets = set()
    for step in range(6):
        ctx.step = step
        out = []
        for l in (loss, dense):
            x = torch.tensor(g, dtype=torch.float32, requires_grad=True)
            v = l(x, ctx)
            v.backward()
            out.append((float(v.detach()), x.grad))
        assert loss.active.entries is None and loss.active.edges is not None
        subsets.add(tuple(loss.active.edges.tolist()))
        assert out[0][0] == pytest.approx(out[1][0], rel=1e-4)
        assert torch.allclose(out[0][1], out[1][1], rtol=1e-3, atol=1e-3 * float(out[1][1].abs().max()))
        g = g + rng.uniform(-0.05, 0.05, g.shape)
    assert len(subsets) > 1


def _top_triple_inputs(dtype, symmetric=True, seed=4):
    """A 5-channel field on a small sphere, every face's leading triple, fixed planes."""
    from relupipe.optim import contour as K

    mesh = icosphere(subdivisions=1)
    rng = np.random.default_rng(seed)
    f = mesh.vertex_normals @ LABEL_AXES[:5].T + rng.normal(0, 0.3, (mesh.n_vertices, 5))
    V = torch.tensor(mesh.vertices, dtype=dtype)
    faces = torch.as_tensor(mesh.faces, dtype=torch.long)
    tid = K.top_triples(torch.tensor(f), K.face_columns(faces), 5)
    n = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(10, 3))), dim=1)
    mu = torch.tensor(rng.normal(0, 0.3, (10, 3)))
    return f, V, faces, tid, n, mu


@pytest.mark.parametrize("symmetric", [True, False])
def test_top_triple_residuals_equal_the_autograd_triple_points(symmetric):
    """``TopTriples`` (values without gradient, written-out backward) against the leading triple
    of the autograd ``triple_crossings``: moments, residuals about fixed planes, gradient."""
    from relupipe.optim import contour as K
    from relupipe.optim.triple_points import TopTriples

    f, V, faces, tid, n, mu = _top_triple_inputs(torch.float32)
    trip, tp = K.triple_index(5, "cpu")
    out = []
    for fused in (True, False):
        x = torch.tensor(f, dtype=torch.float32, requires_grad=True)
        if fused:
            top = TopTriples(x, K.face_columns(faces), K.corner_rows(V, faces), tid, 3.0, 20.0, symmetric)
            W, S1, S2 = top.moments(10)
            Wt, R = top.residuals(n, mu)
        else:
            w, q = K.triple_crossings(x, V, faces, trip, 3.0, 20.0, symmetric)
            m = torch.arange(len(faces))
            w, q = w[m, tid].double(), q[m, tid].double()  # (M,), (M, 3): the leading triple's
            inc = torch.zeros(len(faces), 10, dtype=torch.float64).scatter_(1, tp[tid], 1.0)
            W, S1 = inc.T @ w, inc.T @ (w[:, None] * q)
            S2 = torch.einsum("mp,m,mk,ml->pkl", inc, w, q, q)
            r = (q @ n.T - (n * mu).sum(1)) ** 2  # (M, P)
            Wt, R = W, (inc * w[:, None] * r).sum(0)
        value = (R / (Wt + 1.0)).sum()
        value.backward()
        out.append(([t.detach() for t in (W, S1, S2)], float(value), x.grad))
    (mom, v, g), (mom_ref, v_ref, g_ref) = out
    for a, b in zip(mom, mom_ref):  # the same float32 points and weights, up to rounding
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max()))
    assert v == pytest.approx(v_ref, rel=1e-5)
    assert float(g_ref.abs().max()) > 0
    assert torch.allclose(g, g_ref, rtol=1e-4, atol=1e-5 * float(g_ref.abs().max()))


@pytest.mark.parametrize("symmetric", [True, False])
def test_top_triple_residuals_backward_matches_finite_differences(symmetric):
    """The written-out backward of the triple points' residuals (float64 gradcheck, planes and
    each face's triple held fixed)."""
    from relupipe.optim import contour as K
    from relupipe.optim.triple_points import TopTriples

    f, V, faces, tid, n, mu = _top_triple_inputs(torch.float64, symmetric, seed=5)
    corners = K.corner_rows(V, faces)

    def fn(x):
        Wt, R = TopTriples(x, K.face_columns(faces), corners, tid, 3.0, 20.0, symmetric).residuals(n, mu)
        return R / (Wt + 1.0)

    x = torch.tensor(f, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-6)


def test_top_triples_outside_their_faces_drop_out_with_the_active_set():
    """With ``tau``, faces whose triple point lies beyond ``tau / sharpness`` outside them are
    dropped (weights below sigmoid(-tau)): fewer faces, the same residuals and gradient."""
    from relupipe.optim import contour as K
    from relupipe.optim.triple_points import TopTriples

    f, V, faces, tid, n, mu = _top_triple_inputs(torch.float32)
    out = []
    for tau in (None, 12.0):
        x = torch.tensor(f, dtype=torch.float32, requires_grad=True)
        top = TopTriples(x, K.face_columns(faces), K.corner_rows(V, faces), tid, 3.0, 20.0, True, tau=tau)
        Wt, R = top.residuals(n, mu)
        value = (R / (Wt + 1.0)).sum()
        value.backward()
        out.append((top.cols.shape[1], float(value.detach()), x.grad))
    (m_all, v_all, g_all), (m_cut, v_cut, g_cut) = out
    assert m_all == len(faces) and m_cut < 0.8 * m_all
    assert v_cut == pytest.approx(v_all, rel=1e-5)
    assert torch.allclose(g_cut, g_all, rtol=1e-4, atol=1e-4 * float(g_all.abs().max()))


def test_other_max_and_top_triples_match_topk():
    """``top_channels`` (max-reductions) gives topk's channels: the other maximum outside each
    pair, and each face's leading triple."""
    from relupipe.optim import contour as K

    g = torch.Generator().manual_seed(0)
    for c in (3, 4, 6, 9, 17):
        f = torch.randn(400, c, generator=g)
        pairs = K.pair_index(c, "cpu")
        om = K.other_max(f, pairs)
        outside = f[:, None, :].expand(-1, len(pairs), -1).clone()
        outside[:, torch.arange(len(pairs)), pairs[:, 0]] = -math.inf
        outside[:, torch.arange(len(pairs)), pairs[:, 1]] = -math.inf
        assert om.shape == (400, K.grid_width(len(pairs))), c
        assert torch.equal(om[:, :len(pairs)], outside.argmax(dim=2)), c
        assert torch.equal(om[:, len(pairs):], om[:, :1].expand(-1, om.shape[1] - len(pairs))), c
        assert torch.equal(K.top_channels(f.T, 3), f.topk(3, dim=1).indices.T), c
        faces = torch.randint(0, 400, (300, 3), generator=g)
        score = torch.maximum(torch.maximum(f[faces[:, 0]], f[faces[:, 1]]), f[faces[:, 2]])
        trip = K.triple_index(c, "cpu")[0][K.top_triples(f, K.face_columns(faces), c)]
        assert torch.equal(trip, score.topk(3, dim=1).indices.sort(dim=1).values), c
    # ties go to the lower channel
    assert K.top_channels(torch.tensor([[0.0, 1.0, 1.0, 0.5]]).T, 3)[:, 0].tolist() == [1, 2, 3]


def test_whole_active_set_is_kept_until_the_next_scheduled_refresh(sphere_field):
    """At a low beta every edge and face is active: the set leaves nothing out, so it is kept
    (no slack test) until ``active_every`` steps have passed, and the loss stays the dense one."""
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=2.0, c=6, axes=LABEL_AXES)
    loss = _loss("contour", ctx, active_every=4, active_slack=0.01)
    dense = _loss("contour", ctx, active_set=False)
    g = f.copy()
    for step in range(6):
        ctx.step = step
        field = torch.tensor(g, dtype=torch.float32)
        assert float(loss(field, ctx)) == pytest.approx(float(dense(field, ctx)), rel=1e-5)
        assert loss.active.whole
        assert loss.active.step == (0 if step < 4 else 4)
        g[7, 2] += 0.05  # beyond the slack: a set that leaves entries out would be refreshed


def test_softmax_areas_match_autograd_and_finite_differences():
    """The area balance's written-out backward: the same fractions and gradient as autograd over
    the softmax of the samples, and a float64 gradcheck."""
    from relupipe.field.ops import sparse_operator
    from relupipe.optim.areas import SoftmaxAreas, sample_groups

    mesh = icosphere(subdivisions=1)
    rng = np.random.default_rng(6)
    f = mesh.vertex_normals @ LABEL_AXES.T + rng.normal(0, 0.3, (mesh.n_vertices, 6))
    for samples in (4, 1):
        mt = MeshTensors(mesh, dtype=torch.float64)
        groups = sample_groups(mt, samples)
        g = torch.tensor(rng.normal(size=6))
        x = torch.tensor(f, requires_grad=True)
        frac = SoftmaxAreas.apply(x, groups, 3.0)
        (frac * g).sum().backward()
        y = torch.tensor(f, requires_grad=True)
        ref = 0.0
        for ends, _, ws in groups:  # the mean of the ends by a sparse operator, autograd's softmax
            k, s_ = len(ends), len(ends[0])
            A = sparse_operator(torch.arange(s_).repeat_interleave(k), torch.stack(ends, 1).reshape(-1),
                                torch.full((k * s_,), 1.0 / k, dtype=torch.float64), (s_, len(f)))[0]
            ref = ref + torch.softmax(3.0 * (A @ y), dim=1).T @ ws
        (ref * g).sum().backward()
        assert float(frac.sum()) == pytest.approx(1.0, rel=1e-12)
        assert torch.allclose(frac, ref, rtol=1e-12) and torch.allclose(x.grad, y.grad, rtol=1e-10, atol=1e-14)
        assert torch.autograd.gradcheck(lambda z: SoftmaxAreas.apply(z, groups, 3.0), (torch.tensor(f, requires_grad=True),))


def test_nearly_whole_active_set_takes_every_edge_and_face(sphere_field, monkeypatch):
    """Edges (faces) active above WHOLE_ABOVE of the mesh are taken all: the set is whole (kept
    without slack tests until its scheduled refresh) and the loss is the dense one."""
    from relupipe.optim import contour as K

    monkeypatch.setattr(K, "DENSE_ABOVE", 10_000)  # the grid of the active edges, never entries
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=40.0, c=6, axes=LABEL_AXES)
    field = torch.tensor(f, dtype=torch.float32)
    dense = float(_loss("contour", ctx, active_set=False)(field, ctx))
    part = _loss("contour", ctx)
    part(field, ctx)
    assert part.active.edges is not None and not part.active.whole
    faces = part.active.faces
    share = min(len(part.active.edges) / len(mesh.edges), 1.0 if faces is None else len(faces) / len(mesh.faces))
    monkeypatch.setattr(K, "WHOLE_ABOVE", share - 1e-9)
    loss = _loss("contour", ctx)
    assert float(loss(field, ctx)) == pytest.approx(dense, rel=1e-5)
    assert loss.active.edges is None and loss.active.whole


def test_dense_grid_keeps_its_buffers_between_steps_but_never_shares_them_while_pending(sphere_field):
    """At low beta the contour loss computes the whole (edge, pair) grid; its tables stay
    allocated from one step to the next (no page faults each step), and two evaluations
    awaiting their backward each keep their own: their gradients equal those of the same
    evaluations one at a time, and those equal the loss without an active set (which allocates
    its tables afresh) up to the triple points the active set drops."""
    mesh, f = sphere_field
    ctx = _ctx(mesh, beta=2.0, c=6, axes=LABEL_AXES)
    loss = _loss("contour", ctx)
    fresh = _loss("contour", ctx, active_set=False)
    rng = np.random.default_rng(5)
    fields = [f + rng.normal(0, 0.05, f.shape) for _ in range(4)]

    def evaluate(l, g):
        x = torch.tensor(g, dtype=torch.float32, requires_grad=True)
        return x, l(x, ctx)

    def gradient(l, g):
        x, v = evaluate(l, g)
        v.backward()
        return float(v.detach()), x.grad

    buffers, alone = [], []
    for g in fields:  # one evaluation at a time, as the loop runs
        value, grad = gradient(loss, g)
        assert loss.active.entries is None  # the dense grid
        buffers.append({k: b.data_ptr() for k, b in loss.active.scratch.buffers.items()})
        alone.append(grad)
        value_fresh, grad_fresh = gradient(fresh, g)
        assert value == pytest.approx(value_fresh, rel=1e-4)
        assert torch.allclose(grad, grad_fresh, rtol=1e-3, atol=1e-3 * float(grad_fresh.abs().max()))
    assert buffers[0] and all(b == buffers[0] for b in buffers)
    # two evaluations before one backward: the second must not write over the first's tables
    (x1, v1), (x2, v2) = evaluate(loss, fields[2]), evaluate(loss, fields[3])
    (v1 + v2).backward()
    assert torch.equal(x1.grad, alone[2]) and torch.equal(x2.grad, alone[3])
    # a second backward through a grid whose buffers a later evaluation has taken over says so
    x1, v1 = evaluate(loss, fields[0])
    v1.backward(retain_graph=True)
    gradient(loss, fields[1])
    with pytest.raises(RuntimeError, match="evaluate it again"):
        v1.backward()

"""relupipe.field against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relupipe.field import ops as fm

UNIT = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
TRI = np.array([[0, 1, 2]])
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def grid_mesh(n=12):
    """Regular triangulated grid of the unit square, (n+1)^2 vertices."""
    xs = np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="xy")
    V = np.stack([X.ravel(), Y.ravel()], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
    a = (j * (n + 1) + i).ravel()
    b, c, d = a + 1, a + n + 2, a + n + 1
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


# --- activations --------------------------------------------------------------------------


def test_activations_values():
    x = np.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    assert fm.relu(x).tolist() == [0, 0, 0, 0.5, 2.0]
    assert fm.heaviside(x).tolist() == [0, 0, 1, 1, 1]
    assert fm.heaviside(torch.tensor(x)).tolist() == [0, 0, 1, 1, 1]
    s = fm.sharp_sigmoid(x, 3.0)
    np.testing.assert_allclose(s, 1 / (1 + np.exp(-3 * x)))
    np.testing.assert_allclose(fm.sharp_sigmoid(torch.tensor(x), 3.0).numpy(), s)
    assert fm.sharp_sigmoid(np.array([-1000.0, 1000.0]), 5.0).tolist() == [0.0, 1.0]  # no overflow
    # the sharp sigmoid tends to the Heaviside step away from 0
    np.testing.assert_allclose(fm.sharp_sigmoid(x[x != 0], 1e4), fm.heaviside(x[x != 0]))
    z = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    sm = fm.softmax(z, beta=2.0)
    e = np.exp(2 * z[0])
    np.testing.assert_allclose(sm[0], e / e.sum())
    np.testing.assert_allclose(sm[1], [1 / 3] * 3)
    np.testing.assert_allclose(fm.softmax(torch.tensor(z), 2.0).numpy(), sm)
    np.testing.assert_allclose(fm.softmax(z[:1], 1e3), [[0, 0, 1]], atol=1e-12)


# --- interpolation and gradients -----------------------------------------------------------


def test_interpolation_reproduces_linear_functions():
    rng = np.random.default_rng(0)
    V = rng.random((30, 2))
    from scipy.spatial import Delaunay

    F = Delaunay(V).simplices
    a, b = np.array([2.0, -3.0]), 0.7
    f = V @ a + b
    fid = rng.integers(0, len(F), 50)
    bary = rng.dirichlet([1, 1, 1], 50)
    pts = np.einsum("sk,skd->sd", bary, V[F[fid]])
    np.testing.assert_allclose(fm.interpolate(f, F, fid, bary), pts @ a + b)
    # multi-channel, and barycentric coordinates invert the sampling
    f2 = np.stack([f, -2 * f], 1)
    np.testing.assert_allclose(fm.interpolate(f2, F, fid, bary)[:, 1], -2 * (pts @ a + b))
    np.testing.assert_allclose(fm.barycentric_coordinates(V, F, fid, pts), bary, atol=1e-12)


def test_triangle_samples_equal_area_centroids():
    for level in (1, 2, 5):
        s = fm.triangle_samples(level)
        assert s.shape == (level * level, 3)
        np.testing.assert_allclose(s.sum(1).numpy(), 1.0)
        assert (s > 0).all()
        np.testing.assert_allclose(s.mean(0).numpy(), [1 / 3] * 3)  # exact for linear functions
    # midpoint rule on x^2 over the unit triangle (exact 1/12) converges
    s = fm.triangle_samples(16).numpy()
    assert abs((s[:, 1] ** 2).mean() * 0.5 - 1 / 12) < 1e-3 * 0.5


def test_gradients_exact_2d():
    rng = np.random.default_rng(1)
    V = rng.random((40, 2))
    from scipy.spatial import Delaunay

    F = Delaunay(V).simplices
    a = np.array([0.3, -1.7])
    g = fm.face_gradients(V, F, V @ a + 5.0)
    np.testing.assert_allclose(g, np.broadcast_to(a, g.shape), atol=1e-10)
    # clockwise triangles give the same gradient
    np.testing.assert_allclose(fm.face_gradients(V, F[:, ::-1], V @ a), np.broadcast_to(a, g.shape), atol=1e-10)
    # several channels at once
    A = np.array([[1.0, 2.0], [0.0, -1.0], [3.0, 0.5]])  # (C, 2)
    gc = fm.face_gradients(V, F, V @ A.T)
    np.testing.assert_allclose(gc, np.broadcast_to(A, gc.shape), atol=1e-10)


def test_gradients_on_tilted_3d_triangle():
    # a triangle in a tilted plane; f(x) = a . x restricted to it has gradient a - (a.n) n
    rng = np.random.default_rng(2)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    P = np.array([[0.0, 0, 0], [2.0, 0.3, 0], [0.4, 1.5, 0]]) @ Q.T + np.array([1.0, -2.0, 0.5])
    n = np.cross(P[1] - P[0], P[2] - P[0])
    n /= np.linalg.norm(n)
    a = np.array([0.7, -0.2, 1.3])
    g = fm.face_gradients(P, TRI, P @ a)[0]
    np.testing.assert_allclose(g, a - (a @ n) * n, atol=1e-12)
    assert abs(g @ n) < 1e-12
    # torch float32, and the operator can be precomputed
    G = fm.face_gradient_operator(torch.tensor(P, dtype=torch.float32), torch.tensor(TRI))
    g32 = fm.face_gradients(torch.tensor(P, dtype=torch.float32), torch.tensor(TRI),
                            torch.tensor(P @ a, dtype=torch.float32), operator=G)
    np.testing.assert_allclose(g32[0].numpy(), g, atol=1e-5)


def test_degenerate_face_has_zero_gradient():
    V = np.array([[0.0, 0], [1, 0], [2, 0]])
    assert np.all(fm.face_gradients(V, TRI, np.array([1.0, 2, 3])) == 0)


# --- zero crossings ------------------------------------------------------------------------


def test_edge_crossings_closed_form():
    V = np.array([[0.0, 0], [2.0, 0], [0.0, 4.0]])
    E = np.array([[0, 1], [1, 2], [0, 2]])
    f = V[:, 0] - 0.5  # zero line x = 0.5
    r = fm.edge_crossings(V, E, f)
    assert r.mask.tolist() == [True, True, False]
    np.testing.assert_allclose(r.t[:2], [0.25, 0.75])
    np.testing.assert_allclose(r.points[0], [0.5, 0.0])
    np.testing.assert_allclose(r.points[1], [0.5, 3.0])  # on the edge x/2 + y/4 = 1


def test_zero_line_cuts_triangle_at_known_points():
    V = np.array([[0.0, 0], [3.0, 0], [0.0, 3.0]])
    c = np.array([1.0, 2.0])
    f = V @ c - 2.0  # zero line x + 2y = 2: meets y = 0 at (2, 0) and x = 0 at (0, 1)
    s = fm.zero_segments(V, TRI, f)
    assert s.faces.tolist() == [0]
    got = s.points[0]
    assert {tuple(np.round(p, 12)) for p in got} == {(2.0, 0.0), (0.0, 1.0)}
    # oriented: the positive side (f >= 0, direction +c) is on the left of p0 -> p1
    d = got[1] - got[0]
    assert np.array([-d[1], d[0]]) @ c > 0
    # a 3D tilted copy gives the same points, lifted
    R = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    V3 = np.c_[V, np.zeros(3)] @ R.T
    s3 = fm.zero_segments(V3, TRI, f)
    lifted = {tuple(np.round(p, 9)) for p in np.c_[got, np.zeros(2)] @ R.T}
    assert {tuple(np.round(p, 9)) for p in s3.points[0]} == lifted


def test_face_crossings_hard_and_soft():
    F = np.array([[0, 1, 2], [1, 2, 3], [0, 2, 3]])
    f = np.array([1.0, -1.0, 0.5, 0.7])
    assert fm.face_crossings(F, f).tolist() == [True, True, False]
    w = fm.face_crossing_weight(F, f, 40.0)
    assert w[0] > 0.99 and w[1] > 0.99 and w[2] < 1e-6


# --- exact clipping ------------------------------------------------------------------------


def test_split_areas_closed_form():
    # f = x + y - s on the unit right triangle: the part f < 0 is a triangle of area s^2 / 2
    for s_ in (0.1, 0.5, 0.9):
        f = UNIT.sum(1) - s_
        sp = fm.split_faces(UNIT, TRI, f)
        assert abs(sp.neg_area[0] - s_ ** 2 / 2) < 1e-14
        assert abs(sp.pos_area[0] - (0.5 - s_ ** 2 / 2)) < 1e-14
        assert sp.pos_count[0] == 4 and sp.neg_count[0] == 3


def test_split_areas_random_fields_sum_and_formula():
    rng = np.random.default_rng(4)
    from scipy.spatial import Delaunay

    V = rng.random((200, 2))
    F = Delaunay(V).simplices
    f = rng.normal(size=200)
    sp = fm.split_faces(V, F, f)
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    A = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    np.testing.assert_allclose(sp.pos_area + sp.neg_area, A, rtol=1e-12, atol=1e-15)
    assert (sp.pos_area >= -1e-15).all() and (sp.neg_area >= -1e-15).all()
    # closed form: the lone-sign corner's piece has fraction t1 * t2 of the triangle
    fc = f[F]
    s = fc >= 0
    npos = s.sum(1)
    frac_pos = np.where(npos == 3, 1.0, 0.0)
    for lone_pos in (True, False):
        sel = np.flatnonzero(npos == (1 if lone_pos else 2))
        k = np.argmax(s[sel] == lone_pos, axis=1)
        a = fc[sel, k]
        b, c = fc[sel, (k + 1) % 3], fc[sel, (k + 2) % 3]
        piece = (a / (a - b)) * (a / (a - c))
        frac_pos[sel] = piece if lone_pos else 1 - piece
    np.testing.assert_allclose(sp.pos_area, frac_pos * A, rtol=1e-10, atol=1e-15)
    # polygon points lie in their triangle, and f vanishes on the cut
    fr = fm.positive_area_fraction(V, F, f)
    assert abs(fr - (frac_pos * A).sum() / A.sum()) < 1e-12


def test_split_with_exact_zero_corner():
    f = np.array([0.0, -1.0, -1.0])  # f = 0 exactly at a corner: the positive piece is a point
    sp = fm.split_faces(UNIT, TRI, f)
    assert sp.pos_area[0] == 0 and abs(sp.neg_area[0] - 0.5) < 1e-15
    assert fm.heaviside(f).tolist() == [1, 0, 0]


def test_argmax_areas_hand_computation():
    # channels (x, y, 1/4) on the unit right triangle:
    #   channel 2 wins on the square [0, 1/4]^2 (area 1/16);
    #   channel 0 on {x > y, x > 1/4}: 1/4 - (1/4)^2 / 2 = 7/32; channel 1 the same by symmetry
    field = np.c_[UNIT, np.full(3, 0.25)]
    areas = fm.argmax_region_areas(UNIT, TRI, field)
    np.testing.assert_allclose(areas[0], [7 / 32, 7 / 32, 1 / 16], atol=1e-15)
    # barycentric coordinates as channels: three equal cells
    np.testing.assert_allclose(fm.argmax_region_areas(UNIT, TRI, np.eye(3))[0], [1 / 6] * 3, atol=1e-15)
    # boundaries: x|y from (1/4, 1/4) to (1/2, 1/2); x|2 on x = 1/4, y in [0, 1/4]; y|2 likewise
    seg = fm.argmax_boundary_segments(UNIT, TRI, field)
    by_pair = {tuple(c): p for c, p in zip(seg.channels.tolist(), seg.points)}
    assert set(by_pair) == {(0, 1), (0, 2), (1, 2)}
    assert {tuple(np.round(p, 12)) for p in by_pair[(0, 1)]} == {(0.25, 0.25), (0.5, 0.5)}
    assert {tuple(np.round(p, 12)) for p in by_pair[(0, 2)]} == {(0.25, 0.0), (0.25, 0.25)}
    assert {tuple(np.round(p, 12)) for p in by_pair[(1, 2)]} == {(0.0, 0.25), (0.25, 0.25)}


def test_argmax_areas_random_against_sampling_and_two_channels():
    rng = np.random.default_rng(5)
    V3 = rng.normal(size=(3, 3))  # a 3D triangle
    field = rng.normal(size=(3, 6))
    areas = fm.argmax_region_areas(V3, TRI, field)[0]
    A = 0.5 * np.linalg.norm(np.cross(V3[1] - V3[0], V3[2] - V3[0]))
    assert abs(areas.sum() - A) < 1e-12
    b = fm.triangle_samples(200).numpy()  # 40,000 equal-area samples
    hist = np.bincount(np.argmax(b @ field, axis=1), minlength=6) / len(b) * A
    np.testing.assert_allclose(areas, hist, atol=3e-3 * A)
    # C = 2: the argmax cell of channel 0 is the positive piece of f0 - f1
    V, F = grid_mesh(6)
    f2 = rng.normal(size=(len(V), 2))
    a2 = fm.argmax_region_areas(V, F, f2)
    sp = fm.split_faces(V, F, f2[:, 0] - f2[:, 1])
    np.testing.assert_allclose(a2[:, 0], sp.pos_area, atol=1e-14)
    np.testing.assert_allclose(a2[:, 1], sp.neg_area, atol=1e-14)
    # C = 1: the whole triangle; ties go to the lower channel
    np.testing.assert_allclose(fm.argmax_region_areas(V, F, f2[:, :1])[:, 0], sp.pos_area + sp.neg_area)
    tie = fm.argmax_region_areas(UNIT, TRI, np.ones((3, 3)))[0]
    np.testing.assert_allclose(tie, [0.5, 0, 0])


def test_argmax_region_areas_clips_only_mixed_faces_with_the_same_areas():
    # the areas clip only where a competitor cuts; argmax_regions clips everything: same numbers
    rng = np.random.default_rng(7)
    V, F = grid_mesh(8)
    smooth = np.stack([V[:, 0], 1 - V[:, 0], V[:, 1], 1 - V[:, 1], 0.5 + 0 * V[:, 0], 0.2 + V[:, 0] * V[:, 1]], 1)
    for f in (rng.normal(size=(len(V), 6)), smooth, np.round(rng.normal(size=(len(V), 4)))):
        fast = fm.argmax_region_areas(V, F, f)
        ref = fm.argmax_regions(V, F, f).areas
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-15)
        np.testing.assert_allclose(fast.sum(1), fm.polygon_areas(V, F, np.eye(3)[None].repeat(len(F), 0)), atol=1e-15)
    assert (fm.argmax_region_areas(V, F, smooth) > 0).sum(1).min() == 1  # uniform faces: one channel


@pytest.mark.parametrize("device", DEVICES)
def test_autograd_finite_and_matches_finite_differences(device):
    rng = np.random.default_rng(6)
    V, F = grid_mesh(5)
    Vt = torch.tensor(V, device=device)
    Ft = torch.tensor(F, device=device)
    f = torch.tensor(rng.normal(size=len(V)) + 0.3, device=device, requires_grad=True)
    frac = fm.positive_area_fraction(Vt, Ft, f)
    (g,) = torch.autograd.grad(frac, f)
    assert torch.isfinite(g).all()
    k = int(torch.argmax(g.abs()))
    h = 1e-6
    fp, fn = f.detach().clone(), f.detach().clone()
    fp[k] += h
    fn[k] -= h
    fd = (fm.positive_area_fraction(Vt, Ft, fp) - fm.positive_area_fraction(Vt, Ft, fn)) / (2 * h)
    assert abs(float(fd) - float(g[k])) < 1e-5 * max(1.0, abs(float(g[k])))
    # multi-channel regions and gradients
    F6 = torch.tensor(rng.normal(size=(len(V), 6)), device=device, requires_grad=True)
    areas = fm.argmax_region_areas(Vt, Ft, F6)
    loss = (areas.sum(0) / areas.sum() - 1 / 6).abs().sum() + fm.face_gradients(Vt, Ft, F6).norm(dim=-1).sum()
    (g6,) = torch.autograd.grad(loss, F6)
    assert torch.isfinite(g6).all() and g6.abs().sum() > 0
    assert areas.device.type == device


def test_zero_set_components():
    V, F = grid_mesh(16)
    from relupipe.mesh import Mesh

    m = Mesh(V, F)
    line = V[:, 0] - 0.5 * V[:, 1] - 0.3
    r = fm.zero_set_components(V, F, line, m.edges, m.edge_faces)
    assert r["n_components"] == 1 and r["boundary_ends"] == [2] and r["is_closed"] == [False]
    assert abs(r["length"] - np.hypot(0.5, 1.0)) < 1e-12  # straight line from (0.3, 0) to (0.8, 1)
    circle = (V[:, 0] - 0.5) ** 2 + (V[:, 1] - 0.5) ** 2 - 0.3 ** 2
    r = fm.zero_set_components(V, F, circle, m.edges, m.edge_faces)
    assert r["n_components"] == 1 and r["is_closed"] == [True] and r["boundary_ends"] == [0]
    assert abs(r["length"] - 2 * np.pi * 0.3) < 0.05
    bands = np.cos(2 * np.pi * V[:, 0] * 1.5 + 0.1)  # three zero lines
    assert fm.zero_set_components(V, F, bands)["n_components"] == 3
    # a zero exactly at a vertex on the curve does not split it
    onv = V[:, 0] - V[9 * 17 + 8, 0]  # zero line through a column of vertices
    r = fm.zero_set_components(V, F, onv, m.edges, m.edge_faces)
    assert r["n_components"] == 1 and r["boundary_ends"] == [2]


def test_edge_energy_matches_gathered_differences_and_its_gradient():
    import torch

    from relupipe.field.ops import edge_difference_operator, edge_energy
    from relupipe.mesh.generators import icosphere

    m = icosphere(subdivisions=2)
    E = torch.as_tensor(m.edges)
    g = torch.Generator().manual_seed(0)
    f = torch.randn(m.n_vertices, 3, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.rand(len(E), dtype=torch.float64, generator=g)
    B, Bt = edge_difference_operator(m.n_vertices, E, w, dtype=torch.float64)
    value = edge_energy(f, B, Bt)
    d = f[E[:, 0]] - f[E[:, 1]]
    want = (w * (d * d).sum(1)).sum()
    assert float(value.detach()) == pytest.approx(float(want.detach()), rel=1e-12)
    (grad,) = torch.autograd.grad(value, f)
    (want_grad,) = torch.autograd.grad(want, f)
    assert torch.allclose(grad, want_grad, rtol=1e-10, atol=1e-12)

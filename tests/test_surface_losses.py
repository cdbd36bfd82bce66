"""Surface-aware losses and the labels initializer, against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from relupipe.loss import LossContext
from relupipe.mesh import Mesh
from relupipe.state import LABEL_AXES
from relupipe.optim.tensors import MeshTensors
from relupipe_builtins.losses.component_planarity import ComponentPlanarity, boundary_components
from relupipe_builtins.losses.feature_smoothness import FeatureSmoothness
from relupipe_builtins.losses.normal_fidelity import NormalFidelity
from relupipe.field.init import field_from_labels


def tent() -> Mesh:
    """Two triangles folded at 90 degrees along the x axis: normals +Z and +Y."""
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, -1, 0], [0.5, 0, 1]], float)
    F = np.array([[0, 2, 1], [0, 1, 3]])
    return Mesh(V, F)


def ctx_of(m, **kw):
    return LossContext(mesh=MeshTensors(m, dtype=torch.float64), **kw)


def test_tent_normals():
    m = tent()
    assert np.allclose(m.face_normals, [[0, 0, 1], [0, -1, 0]])


def test_normal_fidelity_hand_value():
    m = tent()
    ctx = ctx_of(m, beta=1.0)
    # a constant field: uniform probabilities 1/6 on both faces
    f = torch.zeros(4, 6, dtype=torch.float64, requires_grad=True)
    loss = NormalFidelity()(f, ctx)
    # mean over the 6 axes of 1 - n.a is 1 for any unit normal
    assert loss.item() == pytest.approx(1.0)
    # a sharp field picking +Z everywhere: face 0 costs 0, face 1 (normal -Y) costs 1 - 0
    g = torch.zeros(4, 6, dtype=torch.float64)
    g[:, 4] = 100.0
    loss = NormalFidelity()(g, ctx)
    area = m.face_areas
    assert loss.item() == pytest.approx(float((area[0] * 0 + area[1] * 1) / area.sum()), abs=1e-9)
    loss = NormalFidelity()(f, ctx)
    loss.backward()
    assert torch.isfinite(f.grad).all()


def test_normal_fidelity_l1_measure():
    m = tent()
    ctx = ctx_of(m, beta=1.0)
    g = torch.zeros(4, 6, dtype=torch.float64)
    g[:, 4] = 200.0  # +Z everywhere
    loss = NormalFidelity(NormalFidelity.Config(measure="l1", eps=1e-12))(g, ctx).item()
    # face 0: n = a -> 0; face 1: n=(0,-1,0), a=(0,0,1): ||n - a||_1 / 2 = 1
    area = m.face_areas
    assert loss == pytest.approx(float(area[1] / area.sum()), abs=1e-5)


def test_feature_smoothness_hand_value():
    m = tent()
    ctx = ctx_of(m)
    f = torch.zeros(4, 6, dtype=torch.float64)
    f[3, 0] = 1.0  # only vertex 3 differs: edges (0,3), (1,3) are boundary edges (weight 1)
    loss = FeatureSmoothness()(f, ctx)
    w_fold = np.exp(-0.5 * (1 / 0.25) ** 2)  # the fold edge (0,1): n_p.n_q = 0
    # 5 edges: (0,1) fold, four boundary edges of weight 1
    assert loss.item() == pytest.approx(2.0 / (4.0 + w_fold))
    # a difference across the fold edge is nearly free
    g = torch.zeros(4, 6, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        g[1, 0] = 1.0
    loss2 = FeatureSmoothness()(g, ctx)
    # vertex 1 touches edges (0,1) fold, (1,2), (1,3)
    assert loss2.item() == pytest.approx((w_fold + 2.0) / (4.0 + w_fold))
    loss2.backward()
    assert torch.isfinite(g.grad).all()


def test_component_planarity_zero_on_planar_and_positive_on_bent():
    import trimesh

    m = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2))
    ctx = ctx_of(m, step=0)
    V = torch.as_tensor(m.vertices)
    # coordinates field: boundaries are the planes x = y etc. (exactly planar per component)
    f = torch.stack([V[:, 0], -V[:, 0], V[:, 1], -V[:, 1], V[:, 2], -V[:, 2]], dim=1).clone().requires_grad_(True)
    loss = ComponentPlanarity()(f, ctx)
    assert loss.item() < 1e-12
    # a field whose +X/+Z boundary bends (x - z^3 on one channel) is not planar
    g = f.detach().clone()
    g[:, 0] = V[:, 0] + 0.8 * torch.sin(3 * V[:, 1])
    g.requires_grad_(True)
    loss2 = ComponentPlanarity()(g, ctx_of(m, step=0))
    assert loss2.item() > 1e-5
    loss2.backward()
    assert torch.isfinite(g.grad).all() and g.grad.abs().sum() > 0


def test_components_split_same_label_pair():
    # two separate +X/-Y ... components: a strip labelled 0 | 1 | 0 along x gives two
    # components of the same label pair (0, 1)
    import trimesh

    tm = trimesh.creation.box(extents=[3, 1, 1])
    tm = tm.subdivide().subdivide().subdivide()
    m = Mesh.from_trimesh(tm)
    x = m.vertices[:, 0]
    top = np.where(np.abs(x) < 0.5, 1, 0)
    ids, la, lb, comp, n = boundary_components(m.edges, m.face_edges, top, 6)
    assert n == 2 and len(ids) > 0


def test_labels_initializer_reproduces_labels():
    import trimesh

    m = Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=3))
    c = m.vertices[m.faces].mean(axis=1)
    labels = np.argmax(c @ LABEL_AXES.T, axis=1)
    f = field_from_labels(m, labels, smooth=2)
    face_arg = np.argmax(f[m.faces].mean(axis=1), axis=1)
    assert (face_arg == labels).mean() > 0.95


def test_labels_init_with_ties_puts_the_boundary_on_the_labeling_edges():
    """ties=True: the exact argmax boundary of the start field is the labeling's own edges."""
    from relupipe.field.cut import cut_by_field
    from relupipe.mesh.generators import lblock

    m = lblock()
    labels = np.argmax(m.face_normals @ LABEL_AXES.T, axis=1)

    def mislabelled_area(field):
        cut = cut_by_field(m, field)
        sub = cut.mesh.face_attributes
        wrong = sub["label"] != labels[sub["parent"]]
        return cut.mesh.face_areas[wrong].sum() / m.area

    # exact ties: only the cut's tie-break slivers at corners (about 1e-11 of the area) differ
    assert mislabelled_area(field_from_labels(m, labels, smooth=0, ties=True, tie_offset=0)) < 1e-9
    # the default offset keeps the boundary within ~1e-3 of an edge: ~1e-6 of the area moves
    assert mislabelled_area(field_from_labels(m, labels, smooth=0, ties=True)) < 2e-6
    # the vote average instead cuts through the faces next to every boundary
    assert mislabelled_area(field_from_labels(m, labels, smooth=0)) > 1e-4


def test_feature_aware_smoothing_rounds_staircases_but_keeps_sharp_edges():
    """feature_aware: values on sharp-edge vertices stay (the L-block's boundaries are all on
    sharp edges, so its labels are reproduced exactly); uniform smoothing moves them."""
    from relupipe.field.cut import cut_by_field
    from relupipe.mesh.generators import lblock, icosphere

    m = lblock()
    labels = np.argmax(m.face_normals @ LABEL_AXES.T, axis=1)
    start = field_from_labels(m, labels, smooth=0, ties=True)
    kept = field_from_labels(m, labels, smooth=5, ties=True, feature_aware=True)
    moved = field_from_labels(m, labels, smooth=5, ties=True)
    assert np.array_equal(cut_by_field(m, kept).mesh.face_attributes["label"],
                          cut_by_field(m, start).mesh.face_attributes["label"])
    on_sharp = np.unique(m.edges[np.abs(np.einsum("ij,ij->i", *m.face_normals[m.edge_faces.T])) < 0.5])
    assert np.array_equal(kept[on_sharp], start[on_sharp])
    assert np.abs(moved[on_sharp] - start[on_sharp]).max() > 0.1
    # on a sphere (no sharp edges) it is the uniform smoothing
    s = icosphere(subdivisions=2)
    sl = np.argmax(s.face_normals @ LABEL_AXES.T, axis=1)
    assert np.allclose(field_from_labels(s, sl, smooth=3, feature_aware=True),
                       field_from_labels(s, sl, smooth=3), atol=0.05)

"""Field math on triangle meshes: activations, interpolation, gradients, exact zero sets.

A field is a value per vertex, ``(N,)`` for a scalar field or ``(N, C)`` for C channels, and
is linear inside each triangle. Activating it (ReLU, Heaviside, argmax) makes it piecewise
linear with straight cuts inside triangles; this module computes those cuts *exactly*:

* activations: :func:`relu`, :func:`heaviside`, :func:`sharp_sigmoid`, :func:`softmax`;
* sampling: :func:`interpolate`, :func:`barycentric_coordinates`, :func:`triangle_samples`;
* gradients: :func:`face_gradient_operator`, :func:`face_gradients` (2D, or in the plane of
  each triangle of a 3D surface);
* zero crossings: :func:`face_crossings`, :func:`face_crossing_weight`,
  :func:`edge_crossings`, :func:`zero_segments`, :func:`zero_set_components`;
* exact pieces: :func:`clip_polygons` (one half-plane, Sutherland-Hodgman, vectorized),
  :func:`split_faces` (both sides of ``f = 0``), :func:`positive_area_fraction`,
  :func:`argmax_regions`, :func:`argmax_region_areas` and :func:`argmax_boundary_segments`
  (the cells ``f_l >= f_k for all k`` of a C-channel field and the lines between them).

Conventions: the positive side of a scalar field is ``f >= 0`` (``heaviside(0) == 1``);
argmax ties go to the lower channel index, as in ``numpy.argmax``. Every function takes
torch tensors or numpy arrays and answers in the same kind (numpy in, numpy out); torch
functions keep the device and dtype of the field and are differentiable with respect to the
field (and the vertex positions) wherever the quantity is. Nothing loops over faces, edges
or channel pairs in Python; the argmax clipping loops over the C - 1 clipping *rounds*,
each vectorized over every face and channel.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import torch

#: Edge label of polygon edges that lie on no constraint (padding).
NO_LABEL = -100

__all__ = [
    "relu", "heaviside", "sharp_sigmoid", "softmax",
    "interpolate", "barycentric_coordinates", "triangle_samples",
    "face_gradient_operator", "face_gradients",
    "face_crossings", "face_crossing_weight", "edge_crossings", "zero_segments",
    "zero_set_components", "clip_polygons", "split_faces", "FaceSplit",
    "positive_area_fraction", "polygon_areas", "argmax_regions", "ArgmaxRegions",
    "argmax_region_areas", "argmax_boundary_segments", "NO_LABEL",
]


# ---------------------------------------------------------------------------------------
# numpy <-> torch plumbing


def _is_numpy(*xs) -> bool:
    return any(isinstance(x, np.ndarray) for x in xs) and not any(isinstance(x, torch.Tensor) for x in xs)


def _t(x, like: torch.Tensor | None = None, dtype=None) -> torch.Tensor:
    """As a tensor, on ``like``'s device; floats get ``like``'s dtype (or float64)."""
    device = like.device if like is not None else None
    if isinstance(x, torch.Tensor):
        t = x if device is None else x.to(device)
    else:
        a = np.asarray(x)
        t = torch.as_tensor(np.ascontiguousarray(a), device=device)
    if dtype is not None:
        return t.to(dtype)
    if t.is_floating_point():
        want = like.dtype if (like is not None and like.is_floating_point()) else (
            t.dtype if isinstance(x, torch.Tensor) else torch.float64)
        t = t.to(want)
    else:
        t = t.long() if t.dtype != torch.bool else t
    return t


def _out(x, as_numpy: bool):
    if not as_numpy:
        return x
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if isinstance(x, tuple) and hasattr(x, "_fields"):
        return type(x)(*(_out(v, True) for v in x))
    if isinstance(x, tuple):
        return tuple(_out(v, True) for v in x)
    return x


def _field_and_verts(vertices, field):
    """Field tensor (float) and vertex tensor on the same device and dtype."""
    if isinstance(field, torch.Tensor) and field.is_floating_point():
        f = field
    elif isinstance(vertices, torch.Tensor) and vertices.is_floating_point():
        f = _t(field, like=vertices)
    else:
        f = _t(field, dtype=torch.float64)
    v = _t(vertices, like=f)
    return v, f


def _pad3(v: torch.Tensor) -> torch.Tensor:
    """(N, 2) -> (N, 3) with z = 0; (N, 3) unchanged."""
    if v.shape[-1] == 3:
        return v
    return torch.cat([v, torch.zeros_like(v[..., :1])], dim=-1)


# ---------------------------------------------------------------------------------------
# activations


def channels_first(field: torch.Tensor) -> torch.Tensor:
    """(N, C) field -> contiguous (C, N) copy (differentiable).

    Per-vertex gathers and softmaxes over few channels are 2-4x faster on CPU channel-major:
    ``index_select`` along dim 1 copies long runs, its backward ``index_add`` accumulates rows
    of length N, and the softmax over dim 0 vectorizes over vertices instead of over 6 values.
    """
    return field.T.contiguous()


def sparse_operator(rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor, shape: tuple[int, int]):
    """A sparse (R, N) matrix and its transpose as CSR tensors (duplicates summed), for
    ``sparse_apply``."""
    A = torch.sparse_coo_tensor(torch.stack([rows, cols]), values, shape, check_invariants=True).coalesce()
    with warnings.catch_warnings():  # "sparse CSR support is in beta": products with a dense matrix are not
        warnings.simplefilter("ignore", UserWarning)
        return A.to_sparse_csr(), A.t().coalesce().to_sparse_csr()


class _SparseApply(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, A, At):
        ctx.At = At
        return A @ x

    @staticmethod
    def backward(ctx, g):
        return ctx.At @ g.contiguous(), None, None


def sparse_apply(A, At, x: torch.Tensor) -> torch.Tensor:
    """``A @ x`` for a sparse CSR ``A`` (with its transpose ``At``) and a dense (N, C) ``x``,
    differentiable in ``x``: one sparse product forward, one backward. On CPU 3-10x faster than
    gathering rows of ``x`` by index, whose backward scatters into random rows."""
    return _SparseApply.apply(x, A, At)


def edge_difference_operator(n_vertices: int, edges: torch.Tensor, weights: torch.Tensor | None = None,
                             dtype: torch.dtype = torch.float32):
    """Sparse (E, N) operator ``B`` with ``(B f)_e = sqrt(w_e) (f_a - f_b)`` for edge e = (a, b), and
    its transpose (``sparse_operator``), of ``dtype`` on the edges' device (weights default to 1)."""
    e = edges.long()
    m = len(e)
    w = torch.ones(m, dtype=dtype, device=e.device) if weights is None else weights.to(dtype).sqrt()
    return sparse_operator(torch.arange(m, device=e.device).repeat(2), torch.cat([e[:, 0], e[:, 1]]),
                           torch.cat([w, -w]), (m, n_vertices))


def edge_energy(field: torch.Tensor, B, Bt) -> torch.Tensor:
    """``sum_e w_e ||f_a - f_b||^2`` for (N, C) ``field`` with the operators of
    ``edge_difference_operator``; the differences are formed directly, not as ``f . L f``
    (which cancels for smooth fields)."""
    return _EdgeEnergy.apply(field, B, Bt)


class _EdgeEnergy(torch.autograd.Function):
    """``edge_energy`` with its backward written out, ``Bt @ (2 g B f)``: one pass over the
    (E, C) differences where autograd's square and sum took four and a copy."""

    @staticmethod
    def forward(ctx, x, B, Bt):
        d = B @ x
        ctx.save_for_backward(d)
        ctx.Bt = Bt
        return (d * d).sum()

    @staticmethod
    def backward(ctx, g):
        (d,) = ctx.saved_tensors
        return ctx.Bt @ d.mul(2 * g.to(d.dtype)), None, None


def relu(x):
    """Rectified linear unit, ``max(x, 0)``.

    Parameters
    ----------
    x : torch.Tensor or numpy.ndarray
        Values, any shape.

    Returns
    -------
    Same type and shape as ``x``.

    Examples
    --------
    >>> relu(np.array([-1.0, 0.0, 2.0]))
    array([0., 0., 2.])
    """
    if isinstance(x, torch.Tensor):
        return torch.relu(x)
    return np.maximum(np.asarray(x, dtype=float), 0.0)


def heaviside(x):
    """Heaviside step, 1 where ``x >= 0`` and 0 where ``x < 0`` (so ``heaviside(0) == 1``).

    Not differentiable: torch gradients through it are zero. Use :func:`sharp_sigmoid` to
    optimize.

    Parameters
    ----------
    x : torch.Tensor or numpy.ndarray
        Values, any shape.

    Returns
    -------
    Same type and shape as ``x``, of ``x``'s float dtype (float64 for numpy).

    Examples
    --------
    >>> heaviside(np.array([-0.5, 0.0, 0.5]))
    array([0., 1., 1.])
    """
    if isinstance(x, torch.Tensor):
        dtype = x.dtype if x.is_floating_point() else torch.get_default_dtype()
        return (x >= 0).to(dtype)
    return (np.asarray(x) >= 0).astype(np.float64)


def sharp_sigmoid(x, beta: float = 1.0):
    """Logistic sigmoid of slope ``beta``: ``1 / (1 + exp(-beta x))``.

    As ``beta`` grows it tends to :func:`heaviside` (except at 0, where it is 0.5).

    Parameters
    ----------
    x : torch.Tensor or numpy.ndarray
        Values, any shape.
    beta : float
        Slope (sharpness); the derivative at 0 is ``beta / 4``.

    Returns
    -------
    Same type and shape as ``x``.

    Examples
    --------
    >>> float(sharp_sigmoid(np.array(0.0), 50.0))
    0.5
    """
    if isinstance(x, torch.Tensor):
        return torch.sigmoid(beta * x)
    x = np.asarray(x, dtype=float)
    # numerically stable logistic
    z = np.exp(-np.abs(beta * x))
    return np.where(beta * x >= 0, 1.0 / (1.0 + z), z / (1.0 + z))


def softmax(x, beta: float = 1.0, dim: int = -1):
    """Softmax with temperature ``beta``: ``exp(beta x_l) / sum_k exp(beta x_k)`` along ``dim``.

    As ``beta`` grows it tends to the one-hot argmax.

    Parameters
    ----------
    x : torch.Tensor or numpy.ndarray
        Values, channels along ``dim``.
    beta : float
        Inverse temperature.
    dim : int
        Channel axis.

    Returns
    -------
    Same type and shape as ``x``; sums to 1 along ``dim``.

    Examples
    --------
    >>> softmax(np.array([0.0, 0.0])).tolist()
    [0.5, 0.5]
    """
    if isinstance(x, torch.Tensor):
        return torch.softmax(beta * x, dim=dim)
    z = beta * np.asarray(x, dtype=float)
    z = z - z.max(axis=dim, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=dim, keepdims=True)


# ---------------------------------------------------------------------------------------
# interpolation and sampling


def interpolate(field, faces, face_ids, bary):
    """Linear (barycentric) interpolation of a vertex field at sample points.

    Parameters
    ----------
    field : (N,) or (N, C) tensor or array
        Vertex values.
    faces : (M, 3) int
        Triangles.
    face_ids : (S,) int
        Triangle of each sample.
    bary : (S, 3) or (3,) float
        Barycentric coordinates of each sample in its triangle (a (3,) row is used for all).

    Returns
    -------
    (S,) or (S, C)
        ``sum_k bary[:, k] * field[faces[face_ids, k]]``.

    Examples
    --------
    >>> interpolate(np.array([1.0, -1.0, 0.5]), np.array([[0, 1, 2]]), np.array([0]),
    ...             np.array([[1/3, 1/3, 1/3]])).round(4).tolist()
    [0.1667]
    """
    as_np = _is_numpy(field, bary)
    f = _t(field) if not isinstance(field, torch.Tensor) else field
    F = _t(faces, like=f, dtype=torch.long)
    fid = _t(face_ids, like=f, dtype=torch.long)
    b = _t(bary, like=f)
    if b.ndim == 1:
        b = b.expand(len(fid), 3)
    corner = f[F[fid]]  # (S, 3) or (S, 3, C)
    if corner.ndim == 2:
        out = (b * corner).sum(1)
    else:
        out = torch.einsum("sk,skc->sc", b, corner)
    return _out(out, as_np)


def barycentric_coordinates(vertices, faces, face_ids, points):
    """Barycentric coordinates of points with respect to given triangles.

    For a 3D triangle the point is first projected onto the triangle's plane.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    face_ids : (S,) int
        Triangle to express each point in.
    points : (S, 2) or (S, 3) float

    Returns
    -------
    (S, 3)
        Coordinates summing to 1 (negative entries: outside the triangle).

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> barycentric_coordinates(V, F, np.array([0]), np.array([[0.25, 0.5]])).tolist()
    [[0.25, 0.25, 0.5]]
    """
    as_np = _is_numpy(vertices, points)
    v, p = _field_and_verts(vertices, points)
    v, p = _pad3(v), _pad3(p)
    F = _t(faces, like=v, dtype=torch.long)
    fid = _t(face_ids, like=v, dtype=torch.long)
    tri = v[F[fid]]  # (S, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2, d = b - a, c - a, p - a
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d1, d2 = (d * e1).sum(1), (d * e2).sum(1)
    den = d11 * d22 - d12 * d12
    den = torch.where(den.abs() > 0, den, torch.ones_like(den))
    l1 = (d22 * d1 - d12 * d2) / den
    l2 = (d11 * d2 - d12 * d1) / den
    out = torch.stack([1 - l1 - l2, l1, l2], dim=1)
    return _out(out, as_np)


def triangle_samples(level: int = 4, dtype=torch.float64, device=None) -> torch.Tensor:
    """Barycentric sample points of equal weight: centroids of a ``level``-fold subdivision.

    The triangle is split into ``level**2`` congruent sub-triangles; their centroids are
    returned. The mean of a function over them is the midpoint-rule integral (exact for
    linear functions at any level, error O(h**2 / level**2) for smooth ones).

    Parameters
    ----------
    level : int
        Subdivisions per edge (1 gives the centroid only).
    dtype, device
        Of the returned tensor.

    Returns
    -------
    (level**2, 3) tensor
        Barycentric coordinates, each row summing to 1.

    Examples
    --------
    >>> triangle_samples(2).shape
    torch.Size([4, 3])
    """
    n = int(level)
    if n < 1:
        raise ValueError("level must be >= 1")
    rows = []
    for i in range(n):  # upward sub-triangles: lattice (i, j), (i+1, j), (i, j+1)
        for j in range(n - i):
            rows.append(((3 * i + 1) / (3 * n), (3 * j + 1) / (3 * n)))
    for i in range(n - 1):  # downward: (i+1, j), (i, j+1), (i+1, j+1)
        for j in range(n - 1 - i):
            rows.append(((3 * i + 2) / (3 * n), (3 * j + 2) / (3 * n)))
    uv = torch.tensor(rows, dtype=dtype, device=device)
    return torch.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], dim=1)


# ---------------------------------------------------------------------------------------
# gradients


def face_gradient_operator(vertices, faces):
    """Per-face gradients of the three hat functions: ``G[m, k]`` is the gradient of corner k's.

    ``G[m, k] = (n_m x e_k) / (2 A_m)`` where ``e_k`` is the edge opposite corner k (from
    corner k+1 to corner k+2) and ``n_m`` the unit normal; computed as ``(c x e_k) / |c|**2``
    with ``c = (p1 - p0) x (p2 - p0)``, so it lies in the triangle's plane. Degenerate faces
    get zero gradients.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int

    Returns
    -------
    (M, 3, D)
        D = 2 for 2D vertices, else 3.

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> face_gradient_operator(V, F)[0].tolist()
    [[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]
    """
    as_np = _is_numpy(vertices)
    v = _t(vertices) if not isinstance(vertices, torch.Tensor) else vertices
    if not v.is_floating_point():
        v = v.double()
    D = v.shape[-1]
    v3 = _pad3(v)
    F = _t(faces, like=v3, dtype=torch.long)
    p = v3[F]  # (M, 3, 3)
    c = torch.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], dim=-1)  # (M, 3)
    c2 = (c * c).sum(-1)
    inv = torch.where(c2 > 0, 1.0 / torch.where(c2 > 0, c2, torch.ones_like(c2)), torch.zeros_like(c2))
    e = p[:, [2, 0, 1]] - p[:, [1, 2, 0]]  # edge opposite corner k: p[k+2] - p[k+1]
    G = torch.cross(c[:, None, :].expand_as(e), e, dim=-1) * inv[:, None, None]
    if D == 2:
        G = G[..., :2]
    return _out(G, as_np)


def face_gradients(vertices, faces, field, operator=None):
    """Gradient of the linearly interpolated field in each triangle.

    In 2D this is the usual gradient; on a 3D surface it is the gradient within the
    triangle's plane (orthogonal to its normal).

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    field : (N,) or (N, C)
    operator : (M, 3, D), optional
        Precomputed :func:`face_gradient_operator` (reuse it inside optimization loops).

    Returns
    -------
    (M, D) or (M, C, D)

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> face_gradients(V, F, V @ np.array([2.0, -3.0])).tolist()
    [[2.0, -3.0]]
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    G = face_gradient_operator(v, faces) if operator is None else _t(operator, like=f)
    Fc = f[_t(faces, like=f, dtype=torch.long)]  # (M, 3) or (M, 3, C)
    if Fc.ndim == 2:
        out = torch.einsum("mk,mkd->md", Fc, G)
    else:
        out = torch.einsum("mkc,mkd->mcd", Fc, G)
    return _out(out, as_np)


# ---------------------------------------------------------------------------------------
# zero crossings of a scalar field


def face_crossings(faces, field):
    """Which triangles the zero set of a scalar field crosses (corners on both sides).

    A triangle crosses when some corner has ``f >= 0`` and another ``f < 0``.

    Parameters
    ----------
    faces : (M, 3) int
    field : (N,)

    Returns
    -------
    (M,) bool

    Examples
    --------
    >>> face_crossings(np.array([[0, 1, 2], [0, 2, 3]]), np.array([1.0, -1, 0.5, 2])).tolist()
    [True, False]
    """
    as_np = _is_numpy(field)
    f = _t(field) if not isinstance(field, torch.Tensor) else field
    s = f[_t(faces, like=f, dtype=torch.long)] >= 0
    return _out(s.any(1) & ~s.all(1), as_np)


def face_crossing_weight(faces, field, beta: float):
    """Soft, differentiable version of :func:`face_crossings`.

    ``w = sigmoid(beta * max_k f_k) * sigmoid(-beta * min_k f_k)``: close to 1 when the
    corners have both signs by more than ``1 / beta``, close to 0 when all share a sign.

    Parameters
    ----------
    faces : (M, 3) int
    field : (N,)
    beta : float
        Sharpness.

    Returns
    -------
    (M,) float in (0, 1)

    Examples
    --------
    >>> w = face_crossing_weight(np.array([[0, 1, 2]]), np.array([1.0, -1, 0.5]), 50.0)
    >>> bool(w[0] > 0.99)
    True
    """
    as_np = _is_numpy(field)
    f = _t(field) if not isinstance(field, torch.Tensor) else field
    fc = f[_t(faces, like=f, dtype=torch.long)]
    out = torch.sigmoid(beta * fc.amax(1)) * torch.sigmoid(-beta * fc.amin(1))
    return _out(out, as_np)


class EdgeCrossings(NamedTuple):
    """Zero crossings of a scalar field on edges (see :func:`edge_crossings`)."""

    mask: object  # (E,) bool
    t: object  # (E,) parameter along the edge (0 at edges[:, 0]), 0 where no crossing
    points: object  # (E, D) crossing points, the first endpoint where no crossing


def edge_crossings(vertices, edges, field):
    """Where a scalar field's zero set crosses mesh edges, by linear interpolation.

    An edge (a, b) crosses when ``(f_a >= 0) != (f_b >= 0)``; the crossing is at
    ``t = f_a / (f_a - f_b)`` from a, i.e. ``p = p_a + t (p_b - p_a)``.

    Parameters
    ----------
    vertices : (N, D) float
    edges : (E, 2) int
    field : (N,)

    Returns
    -------
    EdgeCrossings
        ``mask`` (E,) bool, ``t`` (E,), ``points`` (E, D).

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0]]); r = edge_crossings(V, np.array([[0, 1]]), np.array([1.0, -3]))
    >>> float(r.t[0]), r.points[0].tolist()
    (0.25, [0.25, 0.0])
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    E = _t(edges, like=f, dtype=torch.long)
    fa, fb = f[E[:, 0]], f[E[:, 1]]
    mask = (fa >= 0) != (fb >= 0)
    den = torch.where(mask, fa - fb, torch.ones_like(fa))
    t = torch.where(mask, fa / den, torch.zeros_like(fa))
    pts = v[E[:, 0]] + t[:, None] * (v[E[:, 1]] - v[E[:, 0]])
    return _out(EdgeCrossings(mask, t, pts), as_np)


class ZeroSegments(NamedTuple):
    """The zero set of a scalar field, one straight segment per crossing triangle."""

    points: object  # (K, 2, D) segment endpoints
    faces: object  # (K,) triangle of each segment
    corners: object  # (K, 2, 2) the two corners (vertex ids) of the edge each endpoint lies on
    t: object  # (K, 2) parameter of each endpoint along that edge, from corners[..., 0]


def zero_segments(vertices, faces, field, orient: bool = True):
    """Exact zero set of a linearly interpolated scalar field: one segment per crossing face.

    In a triangle whose corners are not all on one side, the zero line enters and leaves
    through the two edges joining the lone-sign corner to the others.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    field : (N,)
    orient : bool
        Orient each segment so that the positive side (``f >= 0``) is on its left, seen
        from the triangle's normal side (in 2D with counter-clockwise triangles: the usual
        left).

    Returns
    -------
    ZeroSegments
        ``points`` (K, 2, D), ``faces`` (K,), ``corners`` (K, 2, 2) vertex ids of the edge
        of each endpoint, ``t`` (K, 2) position along that edge. Segments can have zero
        length where the field is exactly 0 at a corner.

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> zero_segments(V, F, np.array([1.0, -1.0, -1.0])).points[0].tolist()
    [[0.5, 0.0], [0.0, 0.5]]
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    F = _t(faces, like=f, dtype=torch.long)
    fc = f[F]
    s = fc >= 0
    cross = s.any(1) & ~s.all(1)
    fid = torch.nonzero(cross).reshape(-1)
    s, fc, Fk = s[fid], fc[fid], F[fid]
    # lone corner: the one whose sign differs from the other two
    npos = s.sum(1, keepdim=True)
    lone_is_pos = npos == 1
    lone = torch.argmax((s == lone_is_pos).to(torch.int8), dim=1)
    ar = torch.arange(len(fid), device=f.device)
    i0, i1, i2 = lone, (lone + 1) % 3, (lone + 2) % 3
    a = Fk[ar, i0]
    ends = torch.stack([Fk[ar, i1], Fk[ar, i2]], dim=1)  # (K, 2)
    fa = fc[ar, i0][:, None]
    fe = torch.stack([fc[ar, i1], fc[ar, i2]], dim=1)
    t = fa / (fa - fe)  # lone and the others have different signs: denominator != 0
    pts = v[a][:, None, :] + t[..., None] * (v[ends] - v[a][:, None, :])
    corners = torch.stack([a[:, None].expand_as(ends), ends], dim=-1)  # (K, 2, 2)
    if orient and len(fid):
        v3 = _pad3(v)
        p3 = _pad3(pts)
        tri = v3[Fk]
        nrm = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
        g = face_gradients(v3, Fk, f)
        left = torch.cross(nrm, p3[:, 1] - p3[:, 0], dim=-1)
        flip = (left * g).sum(-1) < 0
        idx = torch.stack([flip.long(), 1 - flip.long()], dim=1)
        pts = torch.gather(pts, 1, idx[..., None].expand_as(pts))
        t = torch.gather(t, 1, idx)
        corners = torch.gather(corners, 1, idx[..., None].expand_as(corners))
    return _out(ZeroSegments(pts, fid, corners, t), as_np)


def zero_set_components(vertices, faces, field, edges=None, edge_faces=None) -> dict:
    """Connected components of the zero set of a scalar field (numpy, not differentiable).

    Segments from :func:`zero_segments` are chained through the points they share: a
    crossing point on an edge (or a corner where the field is exactly 0).

    Parameters
    ----------
    vertices : (N, D) float
    faces : (M, 3) int
    field : (N,)
    edges, edge_faces : optional
        ``Mesh.edges`` and ``Mesh.edge_faces``; with them, endpoints on the mesh boundary
        are counted per component (an open curve across the domain has 2).

    Returns
    -------
    dict
        ``n_components`` (int), ``segment_component`` (K,) component of each segment,
        ``n_segments``, ``length`` (total), ``component_lengths`` (list), ``is_closed``
        (per component, no degree-1 ends), ``boundary_ends`` (per component, when
        ``edges``/``edge_faces`` are given), ``max_degree`` (a simple curve has 2).

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]]); F = np.array([[0, 1, 2], [0, 2, 3]])
    >>> zero_set_components(V, F, np.array([1.0, -1, -1, 1]))["n_components"]
    1
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    V = np.asarray(vertices.detach().cpu() if isinstance(vertices, torch.Tensor) else vertices, dtype=float)
    f = np.asarray(field.detach().cpu() if isinstance(field, torch.Tensor) else field, dtype=float).reshape(-1)
    seg = zero_segments(V, np.asarray(faces), f, orient=False)
    K = len(seg.faces)
    empty = {"n_components": 0, "segment_component": np.zeros(0, dtype=np.int64), "n_segments": 0,
             "length": 0.0, "component_lengths": [], "is_closed": [], "boundary_ends": [], "max_degree": 0}
    if K == 0:
        return empty
    n = len(V)
    c = np.sort(seg.corners, axis=-1)  # (K, 2, 2) undirected edge of each endpoint
    t = seg.t.copy()
    swapped = seg.corners[..., 0] != c[..., 0]
    t[swapped] = 1 - t[swapped]
    # key of an endpoint: the vertex where t is 0 or 1, else the edge (i, j) as n + i * n + j
    at_a, at_b = t <= 0, t >= 1
    key = np.where(at_a, c[..., 0], np.where(at_b, c[..., 1], n + c[..., 0] * n + c[..., 1]))
    uniq, node = np.unique(key.reshape(-1), return_inverse=True)
    node = node.reshape(K, 2)
    nn = len(uniq)
    g = coo_matrix((np.ones(K), (node[:, 0], node[:, 1])), shape=(nn, nn))
    ncomp, node_comp = connected_components(g, directed=False)
    seg_comp = node_comp[node[:, 0]]
    length = np.linalg.norm(seg.points[:, 1] - seg.points[:, 0], axis=-1)
    real = node[:, 0] != node[:, 1]
    degree = np.bincount(node[real].reshape(-1), minlength=nn)
    comp_len = np.bincount(seg_comp, weights=length, minlength=ncomp)
    ends = np.bincount(node_comp[degree == 1], minlength=ncomp)
    out = {"n_components": int(ncomp), "segment_component": seg_comp, "n_segments": int(K),
           "length": float(length.sum()), "component_lengths": comp_len.tolist(),
           "is_closed": (ends == 0).tolist(), "max_degree": int(degree.max()) if nn else 0}
    if edges is not None and edge_faces is not None:
        edges = np.asarray(edges)
        bnd_edges = edges[np.asarray(edge_faces)[:, 1] < 0]
        bverts = np.unique(bnd_edges)
        bkeys = np.concatenate([bverts, n + bnd_edges[:, 0] * n + bnd_edges[:, 1]])
        on_bnd = np.isin(uniq, bkeys)
        out["boundary_ends"] = np.bincount(node_comp[on_bnd & (degree == 1)], minlength=ncomp).tolist()
    else:
        out["boundary_ends"] = []
    return out


# ---------------------------------------------------------------------------------------
# exact clipping


def clip_polygons(poly, values, labels=None, plane_label: int = -1, strict: bool | object = False):
    """Clip convex polygons by the half-plane where a linear function is >= 0 (or > 0).

    One vectorized Sutherland-Hodgman step. Polygons are padded arrays: a polygon of fewer
    than K vertices repeats its first vertex (label :data:`NO_LABEL`); an empty polygon is
    all zeros. Because the function is affine, its value at any point of a polygon is the
    same linear combination of the corner values as the point is of the corners, so
    ``poly`` is best given in barycentric coordinates of the triangle it lies in.

    Parameters
    ----------
    poly : (B, K, P) tensor
        Polygon vertices (any coordinates in which the function is affine).
    values : (B, K) tensor
        The function at those vertices.
    labels : (B, K) long tensor, optional
        Label of the edge leaving each vertex (which constraint it lies on).
    plane_label : int
        Label given to the new edges lying on the clip line.
    strict : bool or (B,) bool tensor
        Keep ``values > 0`` instead of ``values >= 0`` (per polygon if a tensor).

    Returns
    -------
    poly : (B, K + 1, P)
    labels : (B, K + 1)
    count : (B,) number of valid vertices (may include repeated points where the line passes
        through a vertex)

    Examples
    --------
    >>> P = torch.tensor([[[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]])
    >>> q, lab, n = clip_polygons(P, torch.tensor([[1.0, -1.0, -1.0]]))
    >>> int(n[0])
    3
    """
    B, K, P = poly.shape
    if labels is None:
        labels = torch.full((B, K), NO_LABEL, dtype=torch.long, device=poly.device)
    if isinstance(strict, torch.Tensor):
        inside = torch.where(strict[:, None], values > 0, values >= 0)
    else:
        inside = values > 0 if strict else values >= 0
    nxt = torch.roll(torch.arange(K, device=poly.device), -1)
    poly_n, val_n, in_n = poly[:, nxt], values[:, nxt], inside[:, nxt]
    cross = inside != in_n
    den = torch.where(cross, values - val_n, torch.ones_like(values))
    t = torch.where(cross, values / den, torch.zeros_like(values))
    X = poly + t[..., None] * (poly_n - poly)
    lab1 = torch.where(inside, torch.full_like(labels, plane_label), labels)
    cand = torch.stack([poly, X], dim=2).reshape(B, 2 * K, P)
    valid = torch.stack([inside, cross], dim=2).reshape(B, 2 * K)
    labs = torch.stack([labels, lab1], dim=2).reshape(B, 2 * K)
    order = torch.sort((~valid).to(torch.int8), dim=1, stable=True).indices[:, : K + 1]
    cand = torch.gather(cand, 1, order[..., None].expand(B, K + 1, P))
    valid = torch.gather(valid, 1, order)
    labs = torch.gather(labs, 1, order)
    count = valid.sum(1)
    first = cand[:, :1].expand_as(cand)
    cand = torch.where(valid[..., None], cand, first)
    cand = torch.where((count > 0)[:, None, None], cand, torch.zeros_like(cand))
    labs = torch.where(valid, labs, torch.full_like(labs, NO_LABEL))
    return cand, labs, count


def _shoelace_bary(poly_bary: torch.Tensor) -> torch.Tensor:
    """Area of barycentric polygons relative to their triangle (1 = whole triangle)."""
    x, y = poly_bary[..., 1], poly_bary[..., 2]
    xn, yn = torch.roll(x, -1, dims=-1), torch.roll(y, -1, dims=-1)
    return (x * yn - xn * y).sum(-1)  # = 2 * area in (l1, l2) space = fraction of the triangle


def polygon_areas(vertices, faces, poly_bary, face_ids=None):
    """Areas of polygons given in barycentric coordinates of mesh triangles.

    Parameters
    ----------
    vertices : (N, D) float
    faces : (M, 3) int
    poly_bary : (..., K, 3) float
        Polygons; leading axes start with the face axis (M or len(face_ids)).
    face_ids : (B,) int, optional
        Triangle of each polygon (default: polygon i lies in face i).

    Returns
    -------
    (...) areas.

    Examples
    --------
    >>> V = np.array([[0.0, 0], [2, 0], [0, 2]]); F = np.array([[0, 1, 2]])
    >>> polygon_areas(V, F, np.eye(3)[None]).tolist()
    [2.0]
    """
    as_np = _is_numpy(vertices, poly_bary)
    v, pb = _field_and_verts(vertices, poly_bary)
    A = _face_areas(v, _t(faces, like=v, dtype=torch.long))
    if face_ids is not None:
        A = A[_t(face_ids, like=v, dtype=torch.long)]
    frac = _shoelace_bary(pb)
    A = A.reshape(A.shape + (1,) * (frac.ndim - 1))
    return _out(frac * A, as_np)


def _face_areas(v: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    p = _pad3(v)[F]
    return 0.5 * torch.linalg.norm(torch.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], dim=-1), dim=-1)


class FaceSplit(NamedTuple):
    """Both pieces of each triangle cut by a scalar field's zero line (see :func:`split_faces`)."""

    pos_bary: object  # (M, 4, 3) piece where f >= 0, barycentric, padded
    neg_bary: object  # (M, 4, 3) piece where f < 0
    pos_points: object  # (M, 4, D)
    neg_points: object  # (M, 4, D)
    pos_count: object  # (M,) vertices of the positive piece (0, 3 or 4; more if f = 0 at corners)
    neg_count: object  # (M,)
    pos_area: object  # (M,)
    neg_area: object  # (M,)


def split_faces(vertices, faces, field):
    """Exact pieces of every triangle on each side of a scalar field's zero line.

    The piece where ``f >= 0`` and the piece where ``f < 0``, as convex polygons (at most 4
    vertices, counter-clockwise when the triangle is), with exact areas that sum to the
    triangle's area. Differentiable with respect to the field.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    field : (N,)

    Returns
    -------
    FaceSplit

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> s = split_faces(V, F, np.array([1.0, -1.0, -1.0]))
    >>> float(s.pos_area[0]), float(s.neg_area[0])
    (0.125, 0.375)
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    F = _t(faces, like=f, dtype=torch.long)
    M = len(F)
    fc = f[F]  # (M, 3)
    eye = torch.eye(3, dtype=f.dtype, device=f.device).expand(M, 3, 3)
    labels = torch.tensor([-1, -2, -3], device=f.device).expand(M, 3)
    pos, _, npos = clip_polygons(eye, fc, labels, plane_label=0, strict=False)
    neg, _, nneg = clip_polygons(eye, -fc, labels, plane_label=0, strict=True)
    A = _face_areas(v, F)
    pos_area = _shoelace_bary(pos) * A
    neg_area = _shoelace_bary(neg) * A
    corners = v[F]  # (M, 3, D)
    out = FaceSplit(pos, neg, pos @ corners, neg @ corners, npos, nneg, pos_area, neg_area)
    return _out(out, as_np)


def positive_area_fraction(vertices, faces, field):
    """Exact fraction of the mesh area where the interpolated scalar field is >= 0.

    Parameters
    ----------
    vertices : (N, D) float
    faces : (M, 3) int
    field : (N,)

    Returns
    -------
    float tensor (0-d), or float for numpy input.

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]]); F = np.array([[0, 1, 2], [0, 2, 3]])
    >>> float(positive_area_fraction(V, F, V[:, 0] - 0.5))
    0.5
    """
    as_np = _is_numpy(vertices, field)
    s = split_faces(vertices, faces, field if not as_np else torch.as_tensor(np.asarray(field, dtype=float)))
    total = s.pos_area.sum() + s.neg_area.sum()
    out = s.pos_area.sum() / total
    return float(out) if as_np else out


# ---------------------------------------------------------------------------------------
# argmax regions of a C-channel field


class ArgmaxRegions(NamedTuple):
    """Exact argmax cells of a C-channel linear field in each triangle (:func:`argmax_regions`)."""

    bary: object  # (M, C, K, 3) polygon of channel l in face m, barycentric, padded; K = C + 2
    labels: object  # (M, C, K) label of the edge leaving each vertex: k >= 0 the line f_l = f_k,
    #                 -1, -2, -3 the triangle edge from corner 0, 1, 2; NO_LABEL padding
    count: object  # (M, C) valid vertices
    areas: object  # (M, C) exact areas; rows sum to the face areas


def argmax_regions(vertices, faces, field):
    """Exact region of each channel's argmax inside each triangle, by half-plane clipping.

    The cell of channel l in a triangle is the triangle clipped by every half-plane
    ``f_l - f_k >= 0`` (k != l; ``> 0`` for k < l, so ties go to the lower index as in
    ``numpy.argmax``). The C - 1 clipping rounds are each vectorized over all faces and
    channels: round r clips channel l against channel ``(l + r) % C``.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    field : (N, C)

    Returns
    -------
    ArgmaxRegions
        Polygons in barycentric coordinates (positions: ``bary @ vertices[faces]``), edge
        labels, vertex counts and exact areas (differentiable in the field).

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> argmax_regions(V, F, np.eye(3)).areas.round(4).tolist()
    [[0.1667, 0.1667, 0.1667]]
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    if f.ndim != 2:
        raise ValueError("argmax_regions needs an (N, C) field")
    F = _t(faces, like=f, dtype=torch.long)
    M, C = len(F), f.shape[1]
    fc = f[F]  # (M, 3, C)
    poly = torch.eye(3, dtype=f.dtype, device=f.device).expand(M * C, 3, 3)
    labels = torch.tensor([-1, -2, -3], device=f.device).expand(M * C, 3)
    ch = torch.arange(C, device=f.device)
    for r in range(1, C):
        other = (ch + r) % C  # (C,)
        d = (fc - fc[:, :, other]).permute(0, 2, 1).reshape(M * C, 3)  # f_l - f_other at corners
        vals = torch.einsum("bkj,bj->bk", poly, d)
        strict = (other < ch).repeat(M)
        # labels per polygon: the competitor channel (same for all faces)
        poly, labels, count = _clip_with_labels(poly, vals, labels, other.repeat(M), strict)
    if C == 1:
        count = torch.full((M * C,), 3, device=f.device)
    A = _face_areas(v, F)
    areas = _shoelace_bary(poly).reshape(M, C) * A[:, None]
    K = poly.shape[1]
    out = ArgmaxRegions(poly.reshape(M, C, K, 3), labels.reshape(M, C, K), count.reshape(M, C), areas)
    return _out(out, as_np)


def _clip_with_labels(poly, vals, labels, plane_labels, strict):
    """:func:`clip_polygons` with a per-polygon clip-line label."""
    q, lab, n = clip_polygons(poly, vals, labels, plane_label=-99, strict=strict)
    lab = torch.where(lab == -99, plane_labels[:, None].expand_as(lab), lab)
    return q, lab, n


def argmax_region_areas(vertices, faces, field):
    """Exact area of each channel's argmax region in each triangle.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    field : (N, C)

    Returns
    -------
    (M, C)
        Areas; each row sums to the triangle's area. Torch in, torch out (differentiable);
        numpy in, numpy out.

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> argmax_region_areas(V, F, np.array([[1.0, 0], [0, 1], [0, 0]])).round(4).tolist()
    [[0.25, 0.25]]
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    if f.ndim != 2:
        raise ValueError("argmax_region_areas needs an (N, C) field")
    F = _t(faces, like=f, dtype=torch.long)
    if f.shape[1] == 1:
        return argmax_regions(vertices, faces, field).areas
    return _out(_argmax_cell_fractions(f[F]) * _face_areas(v, F)[:, None], as_np)


def _argmax_cell_fractions(fc: torch.Tensor) -> torch.Tensor:
    """(M, C) fraction of each triangle where each channel is the argmax, from the corner values
    ``fc`` (M, 3, C): :func:`argmax_regions`' clipping, done only where it cuts something.

    A face whose three corners share the argmax k is k's alone (each ``f_k - f_j`` is >= 0, or
    > 0 for j < k, at the corners, hence everywhere). In the other faces a channel with a
    competitor that wins at every corner has no cell, and a competitor that loses at every
    corner clips nothing; the remaining (face, channel, competitor) clips run in the same order
    (round r: competitor (l + r) % C) and arithmetic as :func:`argmax_regions`, so the areas are
    the same, in O(mixed faces) work (a converged field has few; every face mixed: about 20x
    faster, 20k faces 8 s -> 0.4 s)."""
    M, _, C = fc.shape
    lab = fc.argmax(dim=2)  # (M, 3): lowest index among ties, as the strict rule for k < l
    uniform = (lab[:, 0] == lab[:, 1]) & (lab[:, 0] == lab[:, 2])
    frac = torch.zeros(M, C, dtype=fc.dtype, device=fc.device)
    uid = torch.nonzero(uniform).reshape(-1)
    frac = frac.index_put((uid, lab[uid, 0]), torch.ones(len(uid), dtype=fc.dtype, device=fc.device))
    mid = torch.nonzero(~uniform).reshape(-1)
    if len(mid) == 0:
        return frac
    fm = fc.index_select(0, mid)  # (B, 3, C)
    ch = torch.arange(C, device=fc.device)
    d = fm[:, :, :, None] - fm[:, :, None, :]  # (B, 3, l, k): f_l - f_k at the corners
    strict = (ch[None, :] < ch[:, None])  # (l, k): k < l keeps f_l - f_k > 0
    hi = d.amax(dim=1)
    lo = d.amin(dim=1)
    empty = torch.where(strict[None], hi <= 0, hi < 0)  # (B, l, k): k wins at every corner
    empty[:, ch, ch] = False
    needs = torch.where(strict[None], lo <= 0, lo < 0)  # k wins at some corner: a clip
    needs[:, ch, ch] = False
    cand = torch.nonzero(~empty.any(dim=2))  # (K, 2): mixed-face row, channel
    if len(cand) == 0:
        return frac
    b, l_ = cand[:, 0], cand[:, 1]
    K = C + 2
    poly = torch.eye(3, dtype=fc.dtype, device=fc.device)[[0, 1, 2] + [0] * (K - 3)]
    poly = poly.expand(len(cand), K, 3).clone()
    for r in range(1, C):
        k = (l_ + r) % C
        sel = torch.nonzero(needs[b, l_, k]).reshape(-1)
        if len(sel) == 0:
            continue
        n = r + 2  # slots of the polygons before this round (argmax_regions' K)
        pb = poly.index_select(0, sel)[:, :n]
        dv = d[b[sel], :, l_[sel], k[sel]]  # (S, 3) f_l - f_k at the corners
        vals = torch.einsum("bkj,bj->bk", pb, dv)
        q = _clip_compact(pb, vals, (k < l_)[sel])  # (S, n + 1, 3)
        if n + 1 < K:
            q = torch.cat([q, q[:, :1].expand(-1, K - n - 1, -1)], dim=1)
        if poly.requires_grad or q.requires_grad:
            poly = poly.index_put((sel,), q)
        else:
            poly[sel] = q
    area = _shoelace_bary(poly)
    return frac.index_put((mid[b], l_), area)


def _clip_compact(poly, values, strict):
    """:func:`clip_polygons` without labels: the kept vertices moved to the front by their running
    count instead of a sort; padding repeats the first vertex, an empty polygon is all zeros."""
    B, K, P = poly.shape
    inside = torch.where(strict[:, None], values > 0, values >= 0)
    poly_n, val_n, in_n = (torch.roll(x, -1, dims=1) for x in (poly, values, inside))
    cross = inside != in_n
    den = torch.where(cross, values - val_n, 1.0)
    t = torch.where(cross, values / den, 0.0)
    X = poly + t[..., None] * (poly_n - poly)
    cand = torch.stack([poly, X], dim=2).reshape(B, 2 * K, P)
    valid = torch.stack([inside, cross], dim=2).reshape(B, 2 * K)
    pos = valid.cumsum(dim=1) - 1
    rb, rj = torch.nonzero(valid, as_tuple=True)
    out = torch.zeros(B, K + 1, P, dtype=poly.dtype, device=poly.device)
    out = out.index_put((rb, pos[rb, rj]), cand[rb, rj])
    count = valid.sum(dim=1)
    slot = torch.arange(K + 1, device=poly.device)
    return torch.where((slot[None, :] < count[:, None])[..., None], out, out[:, :1])


class BoundarySegments(NamedTuple):
    """Straight pieces of the boundaries between argmax regions (:func:`argmax_boundary_segments`)."""

    points: object  # (S, 2, D)
    faces: object  # (S,) triangle of each segment
    channels: object  # (S, 2) the two channels (l < k) it separates; f_l = f_k = max on it


def argmax_boundary_segments(vertices, faces, field, min_length: float = 0.0):
    """Exact boundaries ``f_l = f_k = max`` between argmax regions, per triangle.

    Each returned segment is one edge of a region polygon from :func:`argmax_regions` that
    lies on the line ``f_l = f_k`` (l < k), so triple points of three channels appear as
    shared endpoints.

    Parameters
    ----------
    vertices : (N, 2) or (N, 3) float
    faces : (M, 3) int
    field : (N, C)
    min_length : float
        Drop segments not longer than this (0 drops only degenerate, zero-length ones).

    Returns
    -------
    BoundarySegments
        ``points`` (S, 2, D), ``faces`` (S,), ``channels`` (S, 2).

    Examples
    --------
    >>> V = np.array([[0.0, 0], [1, 0], [0, 1]]); F = np.array([[0, 1, 2]])
    >>> s = argmax_boundary_segments(V, F, np.array([[1.0, 0], [0, 1], [0, 0]]))
    >>> s.channels.tolist(), s.points[0].round(3).tolist()
    ([[0, 1]], [[0.5, 0.0], [0.0, 1.0]])
    """
    as_np = _is_numpy(vertices, field)
    v, f = _field_and_verts(vertices, field)
    F = _t(faces, like=f, dtype=torch.long)
    reg = argmax_regions(v, F, f)
    M, C, K, _ = reg.bary.shape
    ch = torch.arange(C, device=f.device)[None, :, None].expand(M, C, K)
    sel = (reg.labels > ch) & (reg.labels >= 0)  # edge on f_l = f_k with k > l
    m_idx, l_idx, k_idx = torch.nonzero(sel, as_tuple=True)
    b0 = reg.bary[m_idx, l_idx, k_idx]
    b1 = reg.bary[m_idx, l_idx, (k_idx + 1) % K]
    # the next vertex may be padding (a copy of the first): that is the closing edge, correct
    corners = v[F[m_idx]]
    p0, p1 = (b0[:, None, :] @ corners)[:, 0], (b1[:, None, :] @ corners)[:, 0]
    pts = torch.stack([p0, p1], dim=1)
    other = reg.labels[m_idx, l_idx, k_idx]
    keep = torch.linalg.norm(p1 - p0, dim=-1) > min_length
    out = BoundarySegments(pts[keep], m_idx[keep], torch.stack([l_idx, other], dim=1)[keep])
    return _out(out, as_np)

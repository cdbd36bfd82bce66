"""``component_planarity``: boundary planarity measured per boundary component.

One plane per channel pair cannot fit a shape with several boundaries between the same two
labels (the two +X/+Z boundaries of a step, say), so this contour loss fits one plane per
*boundary component*:

1. From the current argmax of the field (no gradient), the edges whose two vertices have
   different top channels ``a != b`` are crossing edges; the crossing point of the line
   ``f_a = f_b`` on edge (i, j) is ``x_i + t (x_j - x_i)``, ``t = d_i / (d_i - d_j)``,
   ``d = f_a - f_b``, differentiable in the field.
2. Crossing edges of the same label pair that share a face are linked; the connected
   components are the boundary components (a scipy call on CPU). They are refreshed every
   ``refresh`` steps; in between, the cached edges and label pairs are reused.
3. Per component (at least ``min_points`` points): the weighted covariance plane (smallest
   eigenvector, detached, of the 3x3 covariance; batched over components); the loss is the
   mean over points of the squared distance to their component's plane, divided by the
   squared bounding-box diagonal (scale-free).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.loss import Loss
from relupipe.stage import StageConfig


class ComponentPlanarityConfig(StageConfig):
    refresh: int = Field(10, ge=1, le=10_000_000, description="recompute the boundary components every this many steps")
    min_points: int = Field(3, ge=3, description="components with fewer crossing points are ignored")


def boundary_components(mesh_edges: np.ndarray, face_edges: np.ndarray, top: np.ndarray, C: int):
    """Crossing edges of a vertex labeling and their component ids.

    Returns (edge ids, label a at the first vertex, label b at the second, component id, count).
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    la, lb = top[mesh_edges[:, 0]], top[mesh_edges[:, 1]]
    cross = la != lb
    E = len(mesh_edges)
    key = np.where(cross, np.minimum(la, lb) * C + np.maximum(la, lb), -1)
    rows, cols = [], []
    for k in range(3):
        e1, e2 = face_edges[:, k], face_edges[:, (k + 1) % 3]
        link = cross[e1] & cross[e2] & (key[e1] == key[e2])
        rows.append(e1[link]), cols.append(e2[link])
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = sp.coo_matrix((np.ones(len(r)), (r, c)), shape=(E, E))
    _, comp = connected_components(g, directed=False)
    ids = np.flatnonzero(cross)
    comp = comp[ids]
    uniq, comp = np.unique(comp, return_inverse=True)
    return ids, la[ids], lb[ids], comp, len(uniq)


def crossing_points(V, field, edges, la, lb):
    """Points where f_a = f_b on each edge (i, j), differentiable in ``field``."""
    import torch

    i, j = edges[:, 0], edges[:, 1]
    di = field[i, la] - field[i, lb]
    dj = field[j, la] - field[j, lb]
    den = di - dj
    den = torch.where(den.abs() < 1e-12, torch.full_like(den, 1e-12), den)
    t = (di / den).clamp(0.0, 1.0)
    return V[i] + t[:, None] * (V[j] - V[i])


def planarity_residuals(points, comp, n_comp: int, min_points: int = 3):
    """Squared distances of points to their component's covariance plane (plane normal detached)."""
    import torch

    dt = points.dtype
    cnt = torch.zeros(n_comp, dtype=dt, device=points.device).index_add_(0, comp, torch.ones_like(points[:, 0]))
    mean = torch.zeros(n_comp, 3, dtype=dt, device=points.device).index_add_(0, comp, points) / cnt.clamp_min(1)[:, None]
    q = points - mean[comp]
    with torch.no_grad():
        outer = (q[:, :, None] * q[:, None, :]).reshape(-1, 9)
        cov = torch.zeros(n_comp, 9, dtype=dt, device=points.device).index_add_(0, comp, outer).reshape(-1, 3, 3)
        _, vecs = torch.linalg.eigh(cov.double())
        normal = vecs[:, :, 0].to(dt)
    r = (q * normal[comp]).sum(-1)
    keep = cnt[comp] >= min_points
    return (r * r) * keep.to(dt), keep


class ComponentPlanarity(Loss):
    """Squared distance of boundary crossing points to one plane per boundary component."""

    Config = ComponentPlanarityConfig

    def __init__(self, config=None) -> None:
        super().__init__(config)
        self._cache = None
        self._cached_step = None

    def __call__(self, field, ctx):
        import torch

        mt = ctx.mesh
        step = int(ctx.step)
        if self._cache is None or self._cached_step is None or step - self._cached_step >= self.config.refresh \
                or step < self._cached_step:
            top = field.detach().argmax(dim=1).cpu().numpy()
            e_np = mt.cache.get("np_edges")
            if e_np is None:
                e_np = (mt.edges.cpu().numpy(), mt.face_edges.cpu().numpy())
                mt.cache["np_edges"] = e_np
            ids, la, lb, comp, n = boundary_components(e_np[0], e_np[1], top, field.shape[1])
            dev = field.device
            as_t = lambda a: torch.as_tensor(a, dtype=torch.long, device=dev)  # noqa: E731
            self._cache = (as_t(ids), as_t(la), as_t(lb), as_t(comp), n)
            self._cached_step = step
        ids, la, lb, comp, n = self._cache
        if len(ids) == 0:
            return field.sum() * 0.0
        V = mt.V.to(field.dtype)
        pts = crossing_points(V, field, mt.edges[ids], la, lb)
        res, keep = planarity_residuals(pts, comp, n, self.config.min_points)
        denom = keep.sum().clamp_min(1).to(field.dtype)
        return res.sum() / denom / (mt.bbox_diagonal ** 2)

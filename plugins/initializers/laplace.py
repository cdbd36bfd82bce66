"""Pinned Laplace initialization: the minimizer of the smoothness loss with the pins imposed.

From pins plus noise, Adam spreads values roughly one ring of neighbours per step, so most of
the thesis's iterations are slow diffusion; this one sparse solve lands where that diffusion
heads. The graph Laplacian (``uniform``, the Hessian of ``sum_edges ||F_i - F_j||^2``) or the
cotangent Laplacian is factorized once and solved for all channels together.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from relupipe.stage import StageConfig

from . import Initializer


class LaplaceInitConfig(StageConfig):
    weights: Literal["uniform", "cotangent"] = Field(
        "uniform", description="edge weights: uniform (the smoothness loss's Hessian) or cotangent")
    regularization: float = Field(
        1e-8, ge=0, description="diagonal shift (relative to the mean degree) keeping pin-free components solvable")
    sigma: float = Field(0.0, ge=0, description="standard deviation of seeded noise added to free vertices")


def laplacian(mesh, weights: str = "uniform"):
    """Sparse symmetric Laplacian L = D - W of the mesh (scipy CSR)."""
    import scipy.sparse as sp

    n = mesh.n_vertices
    if weights == "uniform":
        e = mesh.edges
        w = np.ones(len(e))
    else:
        v, f = mesh.vertices, mesh.faces
        rows, cols, vals = [], [], []
        for k in range(3):  # corner k's angle is opposite edge (k+1, k+2)
            i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
            a, b = v[i] - v[o], v[j] - v[o]
            cross = np.linalg.norm(np.cross(a, b), axis=1)
            cot = np.einsum("ij,ij->i", a, b) / np.maximum(cross, 1e-300)
            rows.append(i), cols.append(j), vals.append(0.5 * np.clip(cot, 0.0, None))
        i, j, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        e = np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1)
    W = sp.coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                 np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()
    return sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W


def pinned_laplace(mesh, pins, weights: str = "uniform", regularization: float = 1e-8) -> np.ndarray:
    """Solve L F = 0 on free vertices with F = pins.values on the pins; one factorization."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    n, c = mesh.n_vertices, pins.n_channels
    L = laplacian(mesh, weights).tocsr()
    pinned = np.zeros(n, dtype=bool)
    pinned[pins.vertices] = True
    free = np.flatnonzero(~pinned)
    f = np.zeros((n, c))
    f[pins.vertices] = pins.values
    if len(free) == 0:
        return f
    Lff = L[free][:, free]
    Lfp = L[free][:, pins.vertices]
    shift = regularization * max(float(L.diagonal().mean()), 1e-300)
    A = (Lff + shift * sp.identity(len(free))).tocsc()
    f[free] = splu(A).solve(np.ascontiguousarray(-(Lfp @ pins.values)))
    return f


class LaplaceInit(Initializer):
    """Pinned Laplace (smoothness) solve with scipy sparse, one factorization for all channels."""

    Config = LaplaceInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        f = pinned_laplace(mesh, pins, self.config.weights, self.config.regularization)
        if self.config.sigma > 0:
            f += rng.normal(0.0, self.config.sigma, size=f.shape)
        return self.impose(f, pins)

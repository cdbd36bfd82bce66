"""Normal-driven initialization: each channel's value is the surface normal dotted with its axis.

Face normals are averaged to the vertices (area-weighted) and dotted with the channel axes
that the ``pins`` stage records in ``extras["channel_axes"]`` (the world label axes when it
is absent and C = 6), so argmax starts as the classic normal-based polycube labeling.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.errors import StageError
from relupipe.stage import StageConfig
from relupipe.state import LABEL_AXES

from . import Initializer


class NormalsInitConfig(StageConfig):
    scale: float = Field(1.0, gt=0, description="multiplies n . axis")
    smooth: int = Field(0, ge=0, le=100_000, description="rounds of neighbour averaging of the vertex normals")


class NormalsInit(Initializer):
    """Vertex normals (area-weighted face normals) dotted with the pins' channel axes."""

    Config = NormalsInitConfig

    def __call__(self, mesh, pins, *, rng, extras):
        axes = extras.get("channel_axes")
        if axes is None:
            if pins.n_channels != len(LABEL_AXES):
                raise StageError("initializer 'normals' needs extras['channel_axes'] (run the pins stage)",
                                 field="initializer")
            axes = LABEL_AXES
        axes = np.asarray(axes, dtype=np.float64)
        if axes.shape != (pins.n_channels, 3):
            raise StageError(f"channel_axes has shape {axes.shape}, expected ({pins.n_channels}, 3)",
                             field="initializer")
        n = mesh.vertex_normals.copy()
        if self.config.smooth:
            import scipy.sparse as sp

            e = mesh.edges
            N = mesh.n_vertices
            A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                              shape=(N, N)).tocsr()
            A = A + sp.identity(N)
            deg = np.asarray(A.sum(axis=1)).ravel()
            for _ in range(self.config.smooth):
                n = (A @ n) / deg[:, None]
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        f = self.config.scale * (n @ axes.T)
        return self.impose(f, pins)

"""Torch tensors of a mesh, computed once per optimization and shared by every loss."""

from __future__ import annotations

from functools import cached_property

import numpy as np
import torch

from relupipe.mesh.core import Mesh


class MeshTensors:
    """Mesh arrays as tensors on one device.

    ``V`` (N, 3), ``F`` (M, 3) long, ``face_areas`` (M,), ``face_normals`` (M, 3), ``edges``
    (E, 2) long, ``edge_faces`` (E, 2) long with -1 on boundaries, ``face_adjacency`` (K, 2).
    Derived extras can be cached by losses in ``cache``.
    """

    def __init__(self, mesh: Mesh, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        self.mesh = mesh
        self.device = torch.device(device)
        self.dtype = dtype
        t = lambda a, dt: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=self.device)  # noqa: E731
        self.V = t(mesh.vertices, dtype)
        self.F = t(mesh.faces, torch.long)
        self.face_areas = t(mesh.face_areas, dtype)
        self.face_normals = t(mesh.face_normals, dtype)
        self.edges = t(mesh.edges, torch.long)
        self.edge_faces = t(mesh.edge_faces, torch.long)
        self.face_edges = t(mesh.face_edges, torch.long)
        self.face_adjacency = t(mesh.face_adjacency, torch.long)
        self.n_vertices = mesh.n_vertices
        self.n_faces = mesh.n_faces
        self.bbox_diagonal = mesh.bbox_diagonal
        self.mean_edge_length = mesh.mean_edge_length
        self.total_area = float(mesh.face_areas.sum())
        self.cache: dict = {}

    @cached_property
    def edge_ends(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The edges' first and second vertices as contiguous (E,) columns (an ``index_select``
        by a column view of ``edges`` copies it first, every call)."""
        return self.edges[:, 0].contiguous(), self.edges[:, 1].contiguous()

    @cached_property
    def face_vertices(self) -> torch.Tensor:
        """(M, 3, 3) corner positions of each face."""
        return self.V[self.F]

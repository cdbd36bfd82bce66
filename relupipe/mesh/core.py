"""The one triangle-mesh type of relupipe.

``Mesh`` holds vertices (N, 3) float64, faces (M, 3) int64 and named per-vertex and per-face
attributes. Derived data (face normals, areas, unique edges, edge-face incidence, face
adjacency) is computed on first use and cached; assigning ``vertices`` or ``faces`` drops the
cache. 2D meshes are meshes with z = 0.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from relupipe.errors import MeshError



class Mesh:
    """Triangle mesh with named attributes and cached derived arrays."""

    def __init__(
        self,
        vertices,
        faces,
        vertex_attributes: dict[str, np.ndarray] | None = None,
        face_attributes: dict[str, np.ndarray] | None = None,
        name: str = "mesh",
    ) -> None:
        self.name = name
        self._vertices = np.zeros((0, 3))
        self._faces = np.zeros((0, 3), dtype=np.int64)
        self.vertices = vertices
        self.faces = faces
        self.vertex_attributes: dict[str, np.ndarray] = dict(vertex_attributes or {})
        self.face_attributes: dict[str, np.ndarray] = dict(face_attributes or {})

    # --- core arrays -------------------------------------------------------------------
    @property
    def vertices(self) -> np.ndarray:
        return self._vertices

    @vertices.setter
    def vertices(self, value) -> None:
        v = np.asarray(value, dtype=np.float64)
        if v.ndim == 2 and v.shape[1] == 2:
            v = np.concatenate([v, np.zeros((len(v), 1))], axis=1)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"vertices must have shape (N, 3), got {v.shape}", field="vertices")
        self._vertices = np.ascontiguousarray(v)
        self._clear_cache()

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @faces.setter
    def faces(self, value) -> None:
        f = np.asarray(value)
        if f.size == 0:
            f = f.reshape(0, 3)
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"faces must have shape (M, 3), got {f.shape}", field="faces")
        if not np.issubdtype(f.dtype, np.integer):
            if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
                raise MeshError("face indices must be integers", field="faces")
        self._faces = np.ascontiguousarray(f, dtype=np.int64)
        self._clear_cache()

    def _clear_cache(self) -> None:
        for key in _CACHED:
            self.__dict__.pop(key, None)

    @property
    def n_vertices(self) -> int:
        return len(self._vertices)

    @property
    def n_faces(self) -> int:
        return len(self._faces)

    def __repr__(self) -> str:
        return f"Mesh({self.name!r}, {self.n_vertices} vertices, {self.n_faces} faces)"

    def copy(self, **changes: Any) -> "Mesh":
        m = Mesh(
            changes.get("vertices", self._vertices.copy()),
            changes.get("faces", self._faces.copy()),
            {k: v.copy() for k, v in self.vertex_attributes.items()},
            {k: v.copy() for k, v in self.face_attributes.items()},
            name=changes.get("name", self.name),
        )
        return m

    # --- validation --------------------------------------------------------------------
    def validate(self, source: str | None = None) -> "Mesh":
        """Raise MeshError for meshes no stage can work on; return self otherwise."""
        if self.n_vertices == 0:
            raise MeshError("mesh has no vertices", file=source, field="vertices")
        if self.n_faces == 0:
            raise MeshError("mesh has no faces", file=source, field="faces")
        if not np.all(np.isfinite(self._vertices)):
            bad = int(np.count_nonzero(~np.isfinite(self._vertices).all(axis=1)))
            raise MeshError(f"{bad} vertices have NaN or infinite coordinates", file=source, field="vertices")
        lo, hi = int(self._faces.min()), int(self._faces.max())
        if lo < 0 or hi >= self.n_vertices:
            raise MeshError(
                f"faces index vertex {hi if hi >= self.n_vertices else lo} but the mesh has "
                f"{self.n_vertices} vertices",
                file=source,
                field="faces",
            )
        for kind, attrs, n in (("vertex", self.vertex_attributes, self.n_vertices),
                               ("face", self.face_attributes, self.n_faces)):
            for key, arr in attrs.items():
                if len(arr) != n:
                    raise MeshError(f"{kind} attribute has {len(arr)} rows for {n} {kind}s",
                                    file=source, field=key)
        return self

    # --- derived data ------------------------------------------------------------------
    @cached_property
    def _face_cross(self) -> np.ndarray:
        v = self._vertices[self._faces]
        return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        return 0.5 * np.linalg.norm(self._face_cross, axis=1)

    @cached_property
    def face_normals(self) -> np.ndarray:
        c = self._face_cross
        n = np.linalg.norm(c, axis=1, keepdims=True)
        return np.divide(c, n, out=np.zeros_like(c), where=n > 0)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """Area-weighted vertex normals."""
        acc = np.zeros_like(self._vertices)
        for k in range(3):
            np.add.at(acc, self._faces[:, k], self._face_cross)
        n = np.linalg.norm(acc, axis=1, keepdims=True)
        return np.divide(acc, n, out=np.zeros_like(acc), where=n > 0)

    @cached_property
    def _edge_data(self) -> tuple[np.ndarray, np.ndarray]:
        # half-edges of face f: (v0,v1), (v1,v2), (v2,v0) -> edge slot k opposite vertex (k+2)%3
        he = self._faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        key = np.sort(he, axis=1)
        # one integer per edge (i * n + j sorts as (i, j)): np.unique(axis=0) sorts rows as
        # opaque records, 17x slower (8.7 against 0.5 s on a 327k-face icosphere)
        n = max(int(self._faces.max(initial=-1)) + 1, 1)
        codes, inverse = np.unique(key[:, 0] * n + key[:, 1], return_inverse=True)
        edges = np.stack([codes // n, codes % n], axis=1).astype(key.dtype, copy=False)
        return edges, inverse.reshape(-1, 3)

    @property
    def edges(self) -> np.ndarray:
        """Unique undirected edges (E, 2), each sorted (i < j)."""
        return self._edge_data[0]

    @property
    def face_edges(self) -> np.ndarray:
        """(M, 3) edge ids of each face: edge k joins face corners k and (k+1) % 3."""
        return self._edge_data[1]

    @cached_property
    def edge_faces(self) -> np.ndarray:
        """(E, 2) faces on each side of an edge; -1 where a boundary edge has one face.

        Non-manifold edges (more than two faces) keep the first two.
        """
        e2f = np.full((len(self.edges), 2), -1, dtype=np.int64)
        fe = self.face_edges.ravel()
        fid = np.repeat(np.arange(self.n_faces), 3)
        order = np.argsort(fe, kind="stable")
        fe, fid = fe[order], fid[order]
        first = np.ones(len(fe), dtype=bool)
        first[1:] = fe[1:] != fe[:-1]
        rank = np.arange(len(fe)) - np.flatnonzero(first)[np.cumsum(first) - 1]
        for slot in (0, 1):
            sel = rank == slot
            e2f[fe[sel], slot] = fid[sel]
        return e2f

    @cached_property
    def edge_normal_cos(self) -> np.ndarray:
        """(E,) cosine between the normals of each edge's two faces (1 on boundary edges)."""
        ef, n = self.edge_faces, self.face_normals
        cos = np.ones(len(ef))
        inner = ef[:, 1] >= 0
        cos[inner] = np.einsum("ij,ij->i", n[ef[inner, 0]], n[ef[inner, 1]])
        return cos

    @cached_property
    def face_adjacency_order(self) -> np.ndarray:
        """(K,) the rows of ``face_adjacency`` sorted by their first face (stable)."""
        return np.argsort(self.face_adjacency[:, 0], kind="stable")

    @cached_property
    def face_adjacency_by_first(self) -> np.ndarray:
        """``face_adjacency`` sorted by its first face (stable): the rows of a CSR graph of the
        faces, each pair once."""
        return self.face_adjacency[self.face_adjacency_order]

    @cached_property
    def face_adjacency_csr(self) -> tuple[np.ndarray, np.ndarray]:
        """``face_adjacency_by_first`` as a CSR graph's (M + 1,) row offsets and (K,) int32
        column indices."""
        pairs = self.face_adjacency_by_first
        offsets = np.zeros(self.n_faces + 1, dtype=np.int64)
        np.cumsum(np.bincount(pairs[:, 0], minlength=self.n_faces), out=offsets[1:])
        return offsets, pairs[:, 1].astype(np.int32)

    @cached_property
    def face_adjacency_csr_by_second(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The transpose of ``face_adjacency_csr``: the rows of ``face_adjacency`` sorted by their
        second face (stable), the (M + 1,) row offsets and the (K,) int32 first faces."""
        second = self.face_adjacency[:, 1]
        order = np.argsort(second, kind="stable")
        offsets = np.zeros(self.n_faces + 1, dtype=np.int64)
        np.cumsum(np.bincount(second, minlength=self.n_faces), out=offsets[1:])
        return order, offsets, self.face_adjacency[order, 0].astype(np.int32)

    @cached_property
    def vertex_incidence(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The (face, corner) incidences sorted by vertex: their vertex ids, their face ids, and
        the (V + 1,) offsets of each vertex's rows."""
        v = self._faces.ravel()
        order = np.argsort(v, kind="stable")
        offsets = np.zeros(self.n_vertices + 1, dtype=np.int64)
        np.cumsum(np.bincount(v, minlength=self.n_vertices), out=offsets[1:])
        return v[order].astype(np.int64), (order // 3).astype(np.int64), offsets

    @cached_property
    def face_adjacency(self) -> np.ndarray:
        """(K, 2) pairs of faces sharing an edge (the edges with two faces, in edge order)."""
        ef = self.edge_faces
        return ef[ef[:, 1] >= 0]

    @cached_property
    def face_adjacency_lengths(self) -> np.ndarray:
        """(K,) length of the edge each ``face_adjacency`` pair shares."""
        return self.edge_lengths[self.edge_faces[:, 1] >= 0]

    @property
    def boundary_edges(self) -> np.ndarray:
        return self.edges[self.edge_faces[:, 1] < 0]

    @property
    def edge_counts(self) -> np.ndarray:
        """Number of faces using each unique edge."""
        return np.bincount(self.face_edges.ravel(), minlength=len(self.edges))

    @property
    def is_closed(self) -> bool:
        return bool(np.all(self.edge_counts == 2))

    @cached_property
    def bbox_diagonal(self) -> float:
        if self.n_vertices == 0:
            return 0.0
        return float(np.linalg.norm(self._vertices.max(0) - self._vertices.min(0)))

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        """(E,) length of each edge of ``edges``."""
        e = self.edges
        return np.linalg.norm(self._vertices[e[:, 0]] - self._vertices[e[:, 1]], axis=1)

    @cached_property
    def mean_edge_length(self) -> float:
        return float(self.edge_lengths.mean()) if len(self.edge_lengths) else 0.0

    @property
    def area(self) -> float:
        return float(self.face_areas.sum())

    @property
    def signed_volume(self) -> float:
        v = self._vertices[self._faces]
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)

    # --- conversions -------------------------------------------------------------------
    def to_trimesh(self, process: bool = False):
        import trimesh

        return trimesh.Trimesh(self._vertices.copy(), self._faces.copy(), process=process)

    @classmethod
    def from_trimesh(cls, tm, name: str = "mesh") -> "Mesh":
        return cls(np.asarray(tm.vertices), np.asarray(tm.faces), name=name)

    def to_open3d(self, colors: np.ndarray | None = None):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self._vertices),
            o3d.utility.Vector3iVector(self._faces.astype(np.int32)),
        )
        if colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64))
        return m

    @classmethod
    def from_open3d(cls, om, name: str = "mesh") -> "Mesh":
        return cls(np.asarray(om.vertices), np.asarray(om.triangles), name=name)

    def to_pymeshlab(self):
        import pymeshlab

        return pymeshlab.Mesh(vertex_matrix=self._vertices, face_matrix=self._faces.astype(np.int32))

    @classmethod
    def from_pymeshlab(cls, pm, name: str = "mesh") -> "Mesh":
        return cls(pm.vertex_matrix(), pm.face_matrix(), name=name)


#: every cached derived property, dropped whenever vertices or faces change
_CACHED = tuple(k for k, v in vars(Mesh).items() if isinstance(v, cached_property))

"""Triangle meshes: the ``Mesh`` class, generators, file I/O, graph helpers, closest-point
queries, orientation, and every pymeshlab call (``relupipe.mesh.meshlab``, the GPL boundary)."""

from relupipe.mesh.core import Mesh

__all__ = ["Mesh"]

"""``tetrahedralize``: tets of the cut surface, its vertices kept (TetGen, boundary preserved)."""

from __future__ import annotations

import time

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class Tetrahedralize(Stage):
    """Tetrahedralize ``cut_mesh`` with TetGen (``-pqY``: no Steiner point on the surface).

    The tets' first vertices are the cut mesh's, in order, so each boundary vertex has its
    polycube position. Interior edges joining two boundary vertices are then split (such an
    edge, or a tet with four boundary corners, cannot move when the boundary is fixed).
    Writes ``extras['tet_mesh']`` = {points, tets, n_boundary} and ``metrics['tetrahedralize']``.
    """

    class Config(StageConfig):
        quality: float = Field(2.0, gt=1.0, description="TetGen's radius-edge ratio bound (-q); lower is better shaped and slower.")
        max_volume: float = Field(0.0, ge=0, description="Largest tet volume as a fraction of the bbox diagonal cubed (-a); 0: no bound.")
        split_boundary_edges: bool = Field(True, description="Split interior edges between two boundary vertices.")

    reads = ("cut_mesh",)
    writes = ("extras", "metrics")

    def run(self, state) -> None:
        from relupipe.volume.tetrahedralize import split_boundary_edges, tetrahedralize

        cfg = self.config
        mesh = state.require("cut_mesh")
        t0 = time.perf_counter()
        diag = mesh.bbox_diagonal
        P, T, info = tetrahedralize(mesh.vertices, mesh.faces, quality=cfg.quality,
                                    max_volume=cfg.max_volume * diag**3 if cfg.max_volume else None)
        n_split = 0
        if cfg.split_boundary_edges:
            P, T, n_split = split_boundary_edges(P, T, mesh.n_vertices)
        info.update(split_edges=int(n_split), tets=int(len(T)), points=int(len(P)),
                    seconds=round(time.perf_counter() - t0, 3))
        state.extras["tet_mesh"] = {"points": P, "tets": T, "n_boundary": mesh.n_vertices}
        state.metrics["tetrahedralize"] = info

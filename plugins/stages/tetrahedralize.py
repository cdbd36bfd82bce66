"""``tetrahedralize``: tets of the cut surface, its vertices kept (TetGen, boundary preserved)."""

from __future__ import annotations

import time

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class Tetrahedralize(Stage):
    """Tetrahedralize ``cut_mesh`` with TetGen (``-pqY``: no Steiner point on the surface).

    The tets' first vertices are the cut mesh's, in order, so each boundary vertex has its
    polycube position. Needles and caps of the exact cut (collinear corners, which TetGen takes
    for self-intersections) are first opened by moving their corners at most ``sliver_move`` of
    the diagonal in the tangent plane (``relupipe.volume.slivers``). Interior edges joining two boundary vertices are then split (such an
    edge, or a tet with four boundary corners, cannot move when the boundary is fixed).
    Writes ``extras['tet_mesh']`` = {points, tets, n_boundary} and ``metrics['tetrahedralize']``.
    """

    class Config(StageConfig):
        quality: float = Field(2.0, gt=1.0, description="TetGen's radius-edge ratio bound (-q); lower is better shaped and slower.")
        max_volume: float = Field(0.0, ge=0, description="Largest tet volume as a fraction of the bbox diagonal cubed (-a); 0: no bound.")
        sliver_quality: float = Field(1e-3, ge=0, lt=1, description="Triangles of the cut surface below this quality (4 sqrt(3) area / sum of squared edges) have their corners moved before TetGen; 0: none.")
        sliver_move: float = Field(1e-4, ge=0, le=0.01, description="Largest move of such a corner, as a fraction of the bbox diagonal.")
        split_boundary_edges: bool = Field(True, description="Split interior edges between two boundary vertices.")

    reads = ("cut_mesh",)
    writes = ("extras", "metrics")

    def run(self, state) -> None:
        from relupipe.volume.slivers import relax_slivers
        from relupipe.volume.tetrahedralize import split_boundary_edges, tetrahedralize

        cfg = self.config
        mesh = state.require("cut_mesh")
        t0 = time.perf_counter()
        diag = mesh.bbox_diagonal
        V, slivers = mesh.vertices, {"slivers": 0}
        if cfg.sliver_quality > 0:
            V, slivers = relax_slivers(V, mesh.faces, quality=cfg.sliver_quality, tol=cfg.sliver_move)
        P, T, info = tetrahedralize(V, mesh.faces, quality=cfg.quality,
                                    max_volume=cfg.max_volume * diag**3 if cfg.max_volume else None)
        n_split = 0
        if cfg.split_boundary_edges:
            P, T, n_split = split_boundary_edges(P, T, mesh.n_vertices)
        info.update({f"surface_{k}": v for k, v in slivers.items()})
        info.update(split_edges=int(n_split), tets=int(len(T)), points=int(len(P)),
                    seconds=round(time.perf_counter() - t0, 3))
        state.extras["tet_mesh"] = {"points": P, "tets": T, "n_boundary": mesh.n_vertices}
        state.metrics["tetrahedralize"] = info

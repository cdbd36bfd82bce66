"""``tetrahedralize``: tets of the cut surface, its vertices kept (TetGen, boundary preserved)."""

from __future__ import annotations

import time

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class Tetrahedralize(Stage):
    """Tetrahedralize ``cut_mesh`` with TetGen (``-pqY``: no Steiner point on the surface).

    The tets' first vertices are the cut mesh's, in order, so each boundary vertex has its
    polycube position. When TetGen refuses the surface, the needles and caps of the exact cut
    (collinear corners, which it takes for self-intersections) are opened by moving their
    corners at most ``sliver_move`` of the diagonal in the tangent plane
    (``relupipe.volume.slivers``) and it is tried once more. Interior edges joining two
    boundary vertices are then split (such an edge, or a tet with four boundary corners,
    cannot move when the boundary is fixed).
    Writes ``extras['tet_mesh']`` = {points, tets, n_boundary} and ``metrics['tetrahedralize']``.
    """

    class Config(StageConfig):
        quality: float = Field(2.0, gt=1.0, description="TetGen's radius-edge ratio bound (-q); lower is better shaped and slower.")
        max_volume: float = Field(0.0, ge=0, description="Largest tet volume as a fraction of the bbox diagonal cubed (-a); 0: no bound.")
        sliver_quality: float = Field(1e-3, ge=0, lt=1, description="Triangles of the cut surface below this quality (4 sqrt(3) area / sum of squared edges) have their corners moved when TetGen refuses the surface; 0: never.")
        sliver_move: float = Field(1e-4, ge=0, le=0.01, description="Largest move of such a corner, as a fraction of the bbox diagonal.")
        split_boundary_edges: bool = Field(True, description="Split interior edges between two boundary vertices.")

    reads = ("cut_mesh",)
    writes = ("extras", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import MeshError
        from relupipe.volume.slivers import relax_slivers
        from relupipe.volume.tetrahedralize import split_boundary_edges, tetrahedralize

        cfg = self.config
        mesh = state.require("cut_mesh")
        t0 = time.perf_counter()
        diag = mesh.bbox_diagonal
        max_volume = cfg.max_volume * diag**3 if cfg.max_volume else None
        slivers = {"slivers_relaxed": False}
        try:
            P, T, info = tetrahedralize(mesh.vertices, mesh.faces, quality=cfg.quality, max_volume=max_volume)
        except MeshError:
            if cfg.sliver_quality <= 0:
                raise
            # TetGen refused the surface: open its slivers and try once more (only then: moving
            # vertices TetGen took as they were can make its boundary recovery fail elsewhere)
            V, slivers = relax_slivers(mesh.vertices, mesh.faces, quality=cfg.sliver_quality, tol=cfg.sliver_move)
            slivers["slivers_relaxed"] = True
            P, T, info = tetrahedralize(V, mesh.faces, quality=cfg.quality, max_volume=max_volume)
        n_split = 0
        if cfg.split_boundary_edges:
            P, T, n_split = split_boundary_edges(P, T, mesh.n_vertices)
        info.update({f"surface_{k}": v for k, v in slivers.items()})
        info.update(split_edges=int(n_split), tets=int(len(T)), points=int(len(P)),
                    seconds=round(time.perf_counter() - t0, 3))
        state.extras["tet_mesh"] = {"points": P, "tets": T, "n_boundary": mesh.n_vertices}
        state.metrics["tetrahedralize"] = info

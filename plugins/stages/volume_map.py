"""``volume_map``: the foldover-free volumetric polycube map of the tet mesh."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.stage import OutputName, Stage, StageConfig


class VolumeMap(Stage):
    """Map the tets onto the polycube: boundary at ``polycube``'s vertices, interior harmonic,
    then untangled and made less distorted (Garanzha et al. 2021), no tet inverted.

    Reads ``extras['tet_mesh']`` (tetrahedralize) and ``polycube``; writes
    ``extras['volume_map']`` (polycube position of every tet vertex), ``volume_map.vtk`` (the
    tets at those positions) and ``metrics['volume_map']``: inverted tets (and those with all
    four corners on the boundary, which only the surface polycube decides), min / mean tet
    quality (conformal, ``3 det^(2/3) / |J|^2`` of each tet's map; 1 = similarity), and
    whether the surface polycube is folded (flipped or collapsed triangles), with a warning.
    """

    class Config(StageConfig):
        theta: float = Field(1.0 / 128, gt=0, lt=1, description="Weight of the volume term against the conformal one.")
        max_outer: int = Field(40, ge=1, description="Most epsilon steps of the untangling schedule.")
        inner_iterations: int = Field(60, ge=1, description="L-BFGS iterations per epsilon step.")
        final_iterations: int = Field(100, ge=0, description="L-BFGS iterations of the last (barrier) solve, once untangled.")
        filename: OutputName(".vtk") = Field("volume_map.vtk", description="Tets at their polycube positions, VTK ('' to skip).")

    reads = ("extras", "polycube", "metrics")
    writes = ("extras", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.volume.io import write_cells
        from relupipe.volume.volume_map import volume_map

        cfg = self.config
        tm = state.extras.get("tet_mesh")
        if tm is None:
            raise StageError("needs a tet mesh: run the tetrahedralize stage first", field="extras")
        poly = state.require("polycube")
        P, T, nb = tm["points"], tm["tets"], tm["n_boundary"]
        if poly.n_vertices != nb:
            raise StageError(f"the polycube has {poly.n_vertices} vertices but the tet boundary {nb}: "
                             "tetrahedralize the cut mesh the polycube was made from", field="polycube")
        X, info = volume_map(P, T, np.arange(nb), poly.vertices, theta=cfg.theta, max_outer=cfg.max_outer,
                             inner_iterations=cfg.inner_iterations, final_iterations=cfg.final_iterations,
                             log=state.log)
        pm = state.metrics.get("polycube", {})
        folded = int(pm.get("flipped", 0)) + int(pm.get("degenerate", 0))
        info["polycube_folded_faces"] = folded
        info["valid"] = info["inverted"] == 0
        hist = info.pop("untangle_history")
        info["untangle_last"] = hist[-1] if hist else None
        state.metrics["volume_map"] = info
        state.extras["volume_map"] = X
        if info["inverted"] and state.log:
            state.log(f"warning: volume_map: {info['inverted']} inverted tets "
                      f"({info['inverted_pinned']} fixed by the surface polycube, which has {folded} "
                      "flipped or collapsed triangles)")
        if cfg.filename:
            write_cells(state.path(cfg.filename), X, "tetra", T, file_format="vtk",
                        cell_data={"quality": _quality(P, T, X)})


def _quality(P, T, X):
    from relupipe.volume.volume_map import reference_gradients, tet_quality

    G, _ = reference_gradients(P, T)
    return tet_quality(X, T, G)

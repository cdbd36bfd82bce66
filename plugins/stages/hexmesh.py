"""``hexmesh``: all-hex mesh from the volumetric polycube map (quantize, grid, map back, smooth)."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from relupipe.stage import OutputName, Stage, StageConfig


class HexMesh(Stage):
    """Extract hexahedra: chart planes quantized to a cell size (``scipy.optimize.milp``), the
    integer grid inside the quantized polycube mapped back through the volume map, boundary
    vertices projected onto the input surface, smoothed without inverting a hex.

    Reads ``extras['tet_mesh']``, ``extras['volume_map']``, ``polycube`` (its face labels and
    charts) and the surface ``mesh``; writes ``hex.mesh`` (Medit ``Hexahedra``), ``hex.vtk``,
    ``extras['hex_mesh']`` and ``metrics['hexmesh']``: hexes, scaled Jacobian min / mean /
    histogram, inverted hexes, distance of the hex boundary to the surface (max two-sided,
    mean, over the bbox diagonal), volume ratio, and a warning when any hex is inverted or the
    surface polycube was folded; inverted hexes also make the run's ``metrics['valid']`` false,
    so ``relupipe run`` warns even when quiet.
    """

    class Config(StageConfig):
        size: float = Field(0.04, gt=0, description="Cell size as a fraction of the polycube's bbox diagonal (when cells is 0).")
        cells: int = Field(0, ge=0, description="Target number of hexes (0: use size).")
        distance_max: float = Field(0.01, gt=0, description="Target: largest distance between the hex boundary and the surface, over the diagonal.")
        distance_mean: float = Field(0.002, gt=0, description="Target: mean distance between the hex boundary and the surface, over the diagonal.")
        volume_error: float = Field(0.03, gt=0, description="Target: relative error of the hex mesh's volume.")
        chord_tolerances: list[float] = Field([0.002, 0.001, 0.0005, 0.00025], description="While a target is missed, the extraction is redone with curved charts getting cells enough that their bulge over one cell is at most each of these fractions of the diagonal in turn ([]: never).")
        refinements: int = Field(1, ge=0, description="Then, while a target is missed, it is redone (at most this many times) with more cells across the charts of the best try whose surface is measured farthest from its hex boundary (0: never).")
        fit_rounds: int = Field(6, ge=0, description="A try that misses the targets has its boundary fitted to the surface: rounds of weighted least squares moving boundary vertices off the surface where the hex boundary cuts across it (a bulge between vertices, a tip), undone where a hex's scaled Jacobian would drop below fit_floor; kept when nearer (0: never).")
        fit_barrier_rounds: int = Field(12, ge=0, description="Then at most this many rounds of the same fit where every vertex moves under the foldover-free barrier, the boundary anchored to its fitted place, stopped after 3 rounds in a row that bring the largest distance less than 1% below the best (the best round is kept).")
        fit_floor: float = Field(0.1, ge=0, le=1.0, description="A boundary fit move may not lower a hex's scaled Jacobian below both its previous value and this.")
        padding: Literal["auto", "always", "never"] = Field("auto", description="A layer of hexes between the grid and the surface, so no hex has all its corners on the boundary: 'auto' adds it when the grid alone keeps inverted hexes (and keeps it if it has fewer).")
        anchor_weight: float = Field(100.0, ge=0, description="Hexes still inverted after the untangling (and padding) are opened with every vertex free, the boundary pulled towards the surface with this weight (times the mean squared offset over the squared hex edge) and then back onto it; 0: never.")
        smooth_iterations: int = Field(20, ge=0, description="Laplacian smoothing iterations with rollback.")
        keep_above: float = Field(0.5, le=1.0, description="A smoothing move may not lower a hex's scaled Jacobian below both its previous value and this.")
        filename: OutputName() = Field("hex", description="Stem of hex.mesh and hex.vtk ('' to skip the files).")

    reads = ("extras", "polycube", "mesh", "metrics")
    writes = ("extras", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.volume.hexmesh import hex_mesh_to_tolerance
        from relupipe.volume.io import write_cells

        cfg = self.config
        tm, X = state.extras.get("tet_mesh"), state.extras.get("volume_map")
        if tm is None or X is None:
            raise StageError("needs a volume map: run tetrahedralize and volume_map first", field="extras")
        poly = state.require("polycube")
        surface = state.mesh if state.mesh is not None else state.require("cut_mesh")
        P, T, nb = tm["points"], tm["tets"], tm["n_boundary"]
        labels = np.asarray(poly.face_attributes["label"], np.int64)
        charts = np.asarray(poly.face_attributes["chart"], np.int64)

        V, H, info, metrics = hex_mesh_to_tolerance(
            P, T, X, nb, poly.faces, labels, charts, surface.vertices, surface.faces, abs(surface.signed_volume),
            distance_max=cfg.distance_max, distance_mean=cfg.distance_mean, volume=cfg.volume_error,
            chord_tolerances=tuple(cfg.chord_tolerances), refinements=cfg.refinements, fit_rounds=cfg.fit_rounds,
            fit_barrier_rounds=cfg.fit_barrier_rounds, fit_floor=cfg.fit_floor, size=cfg.size, cells=cfg.cells, padding=cfg.padding,
            smooth_iterations=cfg.smooth_iterations, keep_above=cfg.keep_above, anchor_weight=cfg.anchor_weight)
        vm = state.metrics.get("volume_map", {})
        folded = int(vm.get("polycube_folded_faces", 0))
        metrics.update(info, polycube_folded_faces=folded, tets_inverted=int(vm.get("inverted", 0)))
        metrics["valid"] = metrics["inverted"] == 0
        metrics["invalid_hexes"] = metrics["inverted"]
        state.metrics["hexmesh"] = metrics
        if not metrics["valid"]:  # the run's result is not valid: relupipe run warns, batch counts it
            state.metrics["valid"] = False
        state.extras["hex_mesh"] = {"vertices": V, "hexes": H}
        if (metrics["inverted"] or folded or metrics["tets_inverted"]) and state.log:
            state.log(f"warning: hexmesh: {metrics['inverted']} inverted hexes; the surface polycube has "
                      f"{folded} flipped or collapsed triangles and the volume map {metrics['tets_inverted']} "
                      "inverted tets")
        if cfg.filename:
            from relupipe.volume.hexmesh import scaled_jacobian

            write_cells(state.path(f"{cfg.filename}.mesh"), V, "hexahedron", H, file_format="medit")
            write_cells(state.path(f"{cfg.filename}.vtk"), V, "hexahedron", H, file_format="vtk",
                        cell_data={"scaled_jacobian": scaled_jacobian(V, H)})

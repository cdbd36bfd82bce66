"""``remesh``: isotropic explicit remeshing (``relupipe.mesh.meshlab.isotropic_remesh``)."""

from __future__ import annotations

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class RemeshConfig(StageConfig):
    edge_length: float | None = Field(
        None, gt=0, description="Target edge length in mesh units (absolute); overrides 'edge_percent'.")
    edge_percent: float = Field(
        1.0, gt=0, le=100, description="Target edge length as a percentage of the bounding-box diagonal.")
    feature_angle: float = Field(
        30.0, ge=0, le=180, description="Edges with a dihedral angle above this (degrees) are features: "
                                        "kept sharp and not collapsed across.")
    iterations: int = Field(10, ge=1, le=100, description="Remeshing iterations (split, collapse, flip, smooth).")
    max_surface_distance: float | None = Field(
        None, gt=0, description="If set, reject edits moving the surface more than this percentage of the "
                                "bounding-box diagonal.")
    adaptive: bool = Field(False, description="Adapt edge length to curvature.")



class Remesh(Stage):
    """Isotropic explicit remeshing (pymeshlab) to a target edge length, keeping feature edges.

    The target edge length is absolute (``edge_length``) or a percentage of the bounding-box
    diagonal (``edge_percent``). Face and vertex attributes are dropped (the mesh is new);
    ``input_mesh`` is untouched, so ``export`` can transfer labels back to it.
    """

    Config = RemeshConfig
    reads = ("mesh",)
    writes = ("mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.mesh.meshlab import isotropic_remesh

        mesh = state.require("mesh")
        cfg = self.config
        if cfg.edge_length is not None:
            length = cfg.edge_length
        else:
            length = cfg.edge_percent / 100.0 * mesh.bbox_diagonal
        est = mesh.area / (0.433 * length * length) if length > 0 else float("inf")
        if est > 5e6:
            raise StageError(f"target edge length {length:.3g} would make about {est:.3g} faces; "
                             "use a longer edge", field="edge_length" if cfg.edge_length else "edge_percent")
        out = isotropic_remesh(mesh, edge_length=cfg.edge_length, edge_percent=cfg.edge_percent,
                               iterations=cfg.iterations, feature_angle=cfg.feature_angle,
                               adaptive=cfg.adaptive, max_surface_distance=cfg.max_surface_distance)
        out.validate()
        state.mesh = out
        el = out.vertices[out.edges]
        lengths = ((el[:, 0] - el[:, 1]) ** 2).sum(axis=1) ** 0.5
        state.metrics["remesh"] = {
            "target_edge_length": length, "vertices": [mesh.n_vertices, out.n_vertices],
            "faces": [mesh.n_faces, out.n_faces], "mean_edge_length": float(lengths.mean()),
            "edge_length_std": float(lengths.std()), "closed": out.is_closed,
        }

"""Pictures of a 2D partition (thesis figs. 3.2 and 3.3).

* ``field.png``: the linearly interpolated field (Gouraud-shaded triangles, colour bar), its
  exact zero set in black (the per-triangle segments of ``relupipe.field.zero_segments``,
  not a resampled contour) and the pins A, B, C marked with their values;
* ``heaviside.png``: the Heaviside-activated field rasterized per pixel: each pixel centre is
  located in its triangle (matplotlib's ``TriFinder``), the field is interpolated there with
  its barycentric coordinates (``relupipe.field.barycentric_coordinates`` and
  ``interpolate``) and ``H(f)`` decides the colour: red where f >= 0, blue where f < 0,
  white outside the domain. The pins are marked on it too;
* ``partition.png``: both side by side, as thesis fig. 3.2 shows them.
"""

from __future__ import annotations

from pydantic import Field

from relupipe.stage import FIGURE_SUFFIXES, OutputName, Stage, StageConfig


class Plot2DConfig(StageConfig):
    resolution: int = Field(600, ge=16, le=4000, description="pixels along the longer side of heaviside.png")
    dpi: int = Field(120, ge=50, le=600, description="figure resolution")
    show_mesh: bool = Field(False, description="draw the triangle edges on field.png")
    field_file: OutputName(*FIGURE_SUFFIXES, allow_empty=False) = Field("field.png", description="name of the field picture")
    heaviside_file: OutputName(*FIGURE_SUFFIXES, allow_empty=False) = Field("heaviside.png", description="name of the rasterized Heaviside picture")
    combined_file: OutputName(*FIGURE_SUFFIXES) | None = Field("partition.png", description="both side by side, as thesis fig. 3.2 (null: skip)")


class Plot2D(Stage):
    """field.png (field, exact zero set, pins) and heaviside.png (per-pixel H(f)) of a 2D partition."""

    Config = Plot2DConfig
    reads = ("mesh", "field")
    reads_optional = ("pins", "extras")
    writes = ("files",)

    def run(self, state) -> None:
        from relupipe.render.figures import partition_figures

        cfg = self.config
        mesh, field = state.require("mesh", "field")
        partition_figures(
            mesh, field, field_path=state.path(cfg.field_file), heaviside_path=state.path(cfg.heaviside_file),
            combined_path=state.path(cfg.combined_file) if cfg.combined_file else None, pins=state.pins,
            named=state.extras.get("pins2d"), frac=state.metrics.get("evaluate2d", {}).get("positive_area_fraction"),
            resolution=cfg.resolution, dpi=cfg.dpi, show_mesh=cfg.show_mesh)

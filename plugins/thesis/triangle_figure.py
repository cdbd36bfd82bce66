"""Plain vs activated interpolation on one triangle (thesis chapter 2, fig. 2.1).

One triangle with vertex values (default 1, -1, 0.5) is sampled on a pixel grid: each pixel
centre gets its barycentric coordinates (``relupipe.field.barycentric_coordinates``), the
field is interpolated there (``interpolate``) and shown plain and through ReLU, Heaviside and
a sharp sigmoid of slope ``beta`` (``relupipe.field``'s activations). The exact zero line
(``zero_segments``) is drawn dashed on every panel. Writes ``triangle.png`` and, in the
metrics, the exact area fraction where f >= 0 and the zero line's end points.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from relupipe.stage import FIGURE_SUFFIXES, OutputName, Stage, StageConfig


class TriangleFigureConfig(StageConfig):
    values: tuple[float, float, float] = Field((1.0, -1.0, 0.5), description="field values at V1, V2, V3")
    vertices: list[tuple[float, float]] = Field(
        [(0.0, 0.0), (1.0, 0.0), (0.5, 0.8660254037844386)], description="the triangle's corners (2D)")
    beta: float = Field(10.0, gt=0, description="slope of the sharp sigmoid panel")
    resolution: int = Field(400, ge=16, le=4000, description="pixels along the longer side of each panel")
    dpi: int = Field(120, ge=50, le=600, description="figure resolution")
    file: OutputName(*FIGURE_SUFFIXES, allow_empty=False) = Field("triangle.png", description="output picture")


class TriangleFigure(Stage):
    """Figure of plain, ReLU, Heaviside and sharp-sigmoid interpolation on one triangle."""

    Config = TriangleFigureConfig
    reads = ()
    writes = ("metrics", "files")

    def run(self, state) -> None:
        from relupipe.errors import StageError
        from relupipe.render.figures import triangle_figure

        cfg = self.config
        V = np.asarray(cfg.vertices, dtype=np.float64)
        if V.shape != (3, 2):
            raise StageError("vertices must be three (x, y) corners", field="vertices")
        if abs(np.cross(np.r_[V[1] - V[0], 0], np.r_[V[2] - V[0], 0])[2]) < 1e-15:
            raise StageError("the triangle is degenerate", field="vertices")
        f = np.asarray(cfg.values, dtype=np.float64)
        state.metrics[self.name] = triangle_figure(state.path(cfg.file), V, f, beta=cfg.beta,
                                                   resolution=cfg.resolution, dpi=cfg.dpi)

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
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from relupipe.atomic import atomic_path
        from relupipe.field import (barycentric_coordinates, heaviside, interpolate, relu, sharp_sigmoid,
                                    split_faces, zero_segments)
        from relupipe.errors import StageError

        cfg = self.config
        V = np.asarray(cfg.vertices, dtype=np.float64)
        if V.shape != (3, 2):
            raise StageError("vertices must be three (x, y) corners", field="vertices")
        F = np.array([[0, 1, 2]])
        if abs(np.cross(np.r_[V[1] - V[0], 0], np.r_[V[2] - V[0], 0])[2]) < 1e-15:
            raise StageError("the triangle is degenerate", field="vertices")
        f = np.asarray(cfg.values, dtype=np.float64)

        lo, hi = V.min(0), V.max(0)
        span = hi - lo
        scale = cfg.resolution / span.max()
        W, H = max(int(round(span[0] * scale)), 1), max(int(round(span[1] * scale)), 1)
        X, Y = np.meshgrid(lo[0] + (np.arange(W) + 0.5) / W * span[0], lo[1] + (np.arange(H) + 0.5) / H * span[1])
        pts = np.stack([X.ravel(), Y.ravel()], 1)
        bary = barycentric_coordinates(V, F, np.zeros(len(pts), dtype=np.int64), pts)
        inside = (bary >= -1e-12).all(1)
        fp = interpolate(f, F, np.zeros(int(inside.sum()), dtype=np.int64), bary[inside])
        seg = zero_segments(V, F, f)
        split = split_faces(V, F, f)

        panels = [
            ("linear interpolation f", fp, "viridis"),
            ("ReLU(f)", relu(fp), "viridis"),
            ("Heaviside H(f)", heaviside(fp), "coolwarm"),
            (f"sharp sigmoid, beta = {cfg.beta:g}", sharp_sigmoid(fp, cfg.beta), "coolwarm"),
        ]
        fig, axes = plt.subplots(1, 4, figsize=(16, 4.4), dpi=cfg.dpi)
        for ax, (title, vals, cmap) in zip(axes, panels):
            img = np.full(len(pts), np.nan)
            img[inside] = vals
            im = ax.imshow(np.ma.masked_invalid(img.reshape(H, W)), origin="lower", cmap=cmap,
                           extent=(lo[0], hi[0], lo[1], hi[1]), interpolation="nearest")
            ax.plot(*np.r_[V, V[:1]].T, color="black", lw=1.2)
            for p in seg.points:
                ax.plot(p[:, 0], p[:, 1], color="black", ls="--", lw=1.0)
            for k, (xy, v) in enumerate(zip(V, f)):
                off = (xy - V.mean(0)) * 0.12
                ax.annotate(f"V{k + 1} = {v:g}", xy, xytext=xy + off, ha="center", va="center", fontsize=9)
            ax.set_title(title, fontsize=11)
            ax.set_aspect("equal")
            ax.set_xlim(lo[0] - 0.15 * span[0], hi[0] + 0.15 * span[0])
            ax.set_ylim(lo[1] - 0.12 * span[1], hi[1] + 0.12 * span[1])
            ax.axis("off")
            fig.colorbar(im, ax=ax, shrink=0.75)
        fig.suptitle(f"Values {', '.join(f'{v:g}' for v in f)}: plain vs activated interpolation "
                     "(dashed: the exact zero line)", fontsize=12)
        fig.tight_layout()
        with atomic_path(state.path(cfg.file)) as tmp:
            fig.savefig(tmp)
        plt.close(fig)
        total = float(split.pos_area[0] + split.neg_area[0])
        state.metrics[self.name] = {
            "values": f.tolist(),
            "positive_area_fraction": float(split.pos_area[0]) / total,
            "zero_line": seg.points.tolist(),
            "pixels": [W, H],
        }

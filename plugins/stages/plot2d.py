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

import numpy as np
from pydantic import Field

from relupipe.stage import FIGURE_SUFFIXES, OutputName, Stage, StageConfig


class Plot2DConfig(StageConfig):
    resolution: int = Field(600, ge=16, le=4000, description="pixels along the longer side of heaviside.png")
    dpi: int = Field(120, ge=50, le=600, description="figure resolution")
    show_mesh: bool = Field(False, description="draw the triangle edges on field.png")
    field_file: OutputName(*FIGURE_SUFFIXES, allow_empty=False) = Field("field.png", description="name of the field picture")
    heaviside_file: OutputName(*FIGURE_SUFFIXES, allow_empty=False) = Field("heaviside.png", description="name of the rasterized Heaviside picture")
    combined_file: OutputName(*FIGURE_SUFFIXES) | None = Field("partition.png", description="both side by side, as thesis fig. 3.2 (null: skip)")


_MARKERS = {"A": ("^", "A = {v:g}"), "B": ("s", "B = {v:g}"), "C": ("o", "C = {v:g}")}


def _pins(ax, mesh, state):
    pins = state.pins
    if pins is None:
        return
    named = state.extras.get("pins2d") or {f"P{i}": int(v) for i, v in enumerate(pins.vertices)}
    for (name, vid), val in zip(named.items(), pins.values[:, 0]):
        marker, label = _MARKERS.get(name, ("D", name + " = {v:g}"))
        x, y = mesh.vertices[vid, :2]
        ax.scatter([x], [y], marker=marker, s=90, c="yellow", edgecolors="black", linewidths=1.3, zorder=5,
                   label=label.format(v=val))
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.06), ncol=3, fontsize=8,
              frameon=False)


def _frame(ax, V, pad: float = 0.03):
    lo, hi = V.min(0), V.max(0)
    d = pad * float((hi - lo).max())
    ax.set_xlim(lo[0] - d, hi[0] + d)
    ax.set_ylim(lo[1] - d, hi[1] + d)
    ax.set_aspect("equal")


def rasterize_heaviside(mesh, f: np.ndarray, resolution: int):
    """Per-pixel H(f) image: (H, W) float array, 1 where f >= 0, 0 where f < 0, NaN outside."""
    import matplotlib.tri as mtri

    from relupipe.field import barycentric_coordinates, heaviside, interpolate

    V = mesh.vertices[:, :2]
    lo, hi = V.min(0), V.max(0)
    span = hi - lo
    scale = resolution / span.max()
    W, H = max(int(round(span[0] * scale)), 1), max(int(round(span[1] * scale)), 1)
    xs = lo[0] + (np.arange(W) + 0.5) / W * span[0]
    ys = lo[1] + (np.arange(H) + 0.5) / H * span[1]
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    tri = mtri.Triangulation(V[:, 0], V[:, 1], mesh.faces)
    fid = tri.get_trifinder()(pts[:, 0], pts[:, 1])
    img = np.full(len(pts), np.nan)
    ok = fid >= 0
    bary = barycentric_coordinates(V, mesh.faces, fid[ok], pts[ok])
    img[ok] = heaviside(interpolate(f, mesh.faces, fid[ok], bary))
    return img.reshape(H, W), (lo[0], hi[0], lo[1], hi[1])


class Plot2D(Stage):
    """field.png (field, exact zero set, pins) and heaviside.png (per-pixel H(f)) of a 2D partition."""

    Config = Plot2DConfig
    reads = ("mesh", "field")
    reads_optional = ("pins", "extras")
    writes = ("files",)

    def run(self, state) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.tri as mtri
        from matplotlib.collections import LineCollection
        from matplotlib.colors import ListedColormap, TwoSlopeNorm

        from relupipe.atomic import atomic_path
        from relupipe.field import zero_segments

        cfg = self.config
        mesh, field = state.require("mesh", "field")
        f = np.asarray(field, dtype=np.float64).reshape(-1)
        V = mesh.vertices[:, :2]
        tri = mtri.Triangulation(V[:, 0], V[:, 1], mesh.faces)
        frac = state.metrics.get("evaluate2d", {}).get("positive_area_fraction")

        seg = zero_segments(V, mesh.faces, f)
        img, extent = rasterize_heaviside(mesh, f, cfg.resolution)

        def draw_field(fig, ax):
            vmax = max(float(np.abs(f).max()), 1e-12)
            tpc = ax.tripcolor(tri, f, shading="gouraud", cmap="coolwarm", norm=TwoSlopeNorm(0.0, -vmax, vmax))
            if cfg.show_mesh:
                ax.triplot(tri, color="k", lw=0.2, alpha=0.35)
            ax.add_collection(LineCollection(seg.points, colors="black", linewidths=1.8, zorder=4))
            _pins(ax, mesh, state)
            fig.colorbar(tpc, ax=ax, label="f", shrink=0.85)
            _frame(ax, V)
            title = "interpolated field f, zero set in black"
            ax.set_title(title + (f"\narea(f >= 0) = {frac:.4f}" if frac is not None else ""), fontsize=10)

        def draw_heaviside(fig, ax):
            cmap = ListedColormap(["#3b6fd4", "#d43b3b"]).with_extremes(bad="white")
            ax.imshow(np.ma.masked_invalid(img), origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=1,
                      interpolation="nearest")
            _pins(ax, mesh, state)
            _frame(ax, V)
            ax.set_title(f"H(f) per pixel ({img.shape[1]} x {img.shape[0]})\nred: f >= 0, blue: f < 0",
                         fontsize=10)

        jobs = [(cfg.field_file, (6.4, 5.6), [draw_field]), (cfg.heaviside_file, (6.0, 5.6), [draw_heaviside])]
        if cfg.combined_file:
            jobs.append((cfg.combined_file, (12.4, 5.6), [draw_field, draw_heaviside]))
        for name, size, painters in jobs:
            fig, axes = plt.subplots(1, len(painters), figsize=size, dpi=cfg.dpi, squeeze=False)
            for ax, paint in zip(axes[0], painters):
                paint(fig, ax)
            fig.tight_layout()
            with atomic_path(state.path(name)) as tmp:
                fig.savefig(tmp)
            plt.close(fig)

"""The thesis's figures: activated interpolation on one triangle (ch. 2, fig. 2.1) and the 2D
two-region partition (ch. 3, fig. 3.2)."""

from __future__ import annotations

import numpy as np


def triangle_figure(path, V: np.ndarray, f: np.ndarray, *, beta: float = 10.0, resolution: int = 400,
                    dpi: int = 120) -> dict:
    """Thesis fig. 2.1 for the triangle ``V`` (3, 2) with vertex values ``f`` (3,): plain, ReLU,
    Heaviside and sharp-sigmoid interpolation on a pixel grid, the exact zero line dashed, written
    to ``path``. Returns the exact area fraction where f >= 0, the zero line and the pixel size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from relupipe.atomic import atomic_path
    from relupipe.field.ops import (barycentric_coordinates, heaviside, interpolate, relu, sharp_sigmoid,
                                    split_faces, zero_segments)

    F = np.array([[0, 1, 2]])
    lo, hi = V.min(0), V.max(0)
    span = hi - lo
    scale = resolution / span.max()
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
        (f"sharp sigmoid, beta = {beta:g}", sharp_sigmoid(fp, beta), "coolwarm"),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.4), dpi=dpi)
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
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    total = float(split.pos_area[0] + split.neg_area[0])
    return {
        "values": f.tolist(),
        "positive_area_fraction": float(split.pos_area[0]) / total,
        "zero_line": seg.points.tolist(),
        "pixels": [W, H],
    }


def rasterize_heaviside(mesh, f: np.ndarray, resolution: int):
    """Per-pixel H(f) image: (H, W) float array, 1 where f >= 0, 0 where f < 0, NaN outside."""
    import matplotlib.tri as mtri

    from relupipe.field.ops import barycentric_coordinates, heaviside, interpolate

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


_MARKERS = {"A": ("^", "A = {v:g}"), "B": ("s", "B = {v:g}"), "C": ("o", "C = {v:g}")}


def _pins(ax, mesh, pins, named):
    if pins is None:
        return
    named = named or {f"P{i}": int(v) for i, v in enumerate(pins.vertices)}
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


def partition_figures(mesh, f: np.ndarray, *, field_path, heaviside_path, combined_path=None, pins=None,
                      named: dict | None = None, frac: float | None = None, resolution: int = 600,
                      dpi: int = 120, show_mesh: bool = False) -> None:
    """Thesis fig. 3.2 of a 2D partition: the field with its exact zero set and pins
    (``field_path``), the per-pixel Heaviside of the field (``heaviside_path``), both side by side
    (``combined_path``). ``named``: pin name -> vertex (A, B, C); ``frac``: area(f >= 0) to print."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.tri as mtri
    from matplotlib.collections import LineCollection
    from matplotlib.colors import ListedColormap, TwoSlopeNorm

    from relupipe.atomic import atomic_path
    from relupipe.field.ops import zero_segments

    f = np.asarray(f, dtype=np.float64).reshape(-1)
    V = mesh.vertices[:, :2]
    tri = mtri.Triangulation(V[:, 0], V[:, 1], mesh.faces)

    seg = zero_segments(V, mesh.faces, f)
    img, extent = rasterize_heaviside(mesh, f, resolution)

    def draw_field(fig, ax):
        vmax = max(float(np.abs(f).max()), 1e-12)
        tpc = ax.tripcolor(tri, f, shading="gouraud", cmap="coolwarm", norm=TwoSlopeNorm(0.0, -vmax, vmax))
        if show_mesh:
            ax.triplot(tri, color="k", lw=0.2, alpha=0.35)
        ax.add_collection(LineCollection(seg.points, colors="black", linewidths=1.8, zorder=4))
        _pins(ax, mesh, pins, named)
        fig.colorbar(tpc, ax=ax, label="f", shrink=0.85)
        _frame(ax, V)
        title = "interpolated field f, zero set in black"
        ax.set_title(title + (f"\narea(f >= 0) = {frac:.4f}" if frac is not None else ""), fontsize=10)

    def draw_heaviside(fig, ax):
        cmap = ListedColormap(["#3b6fd4", "#d43b3b"]).with_extremes(bad="white")
        ax.imshow(np.ma.masked_invalid(img), origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=1,
                  interpolation="nearest")
        _pins(ax, mesh, pins, named)
        _frame(ax, V)
        ax.set_title(f"H(f) per pixel ({img.shape[1]} x {img.shape[0]})\nred: f >= 0, blue: f < 0",
                     fontsize=10)

    jobs = [(field_path, (6.4, 5.6), [draw_field]), (heaviside_path, (6.0, 5.6), [draw_heaviside])]
    if combined_path:
        jobs.append((combined_path, (12.4, 5.6), [draw_field, draw_heaviside]))
    for name, size, painters in jobs:
        fig, axes = plt.subplots(1, len(painters), figsize=size, dpi=dpi, squeeze=False)
        for ax, paint in zip(axes[0], painters):
            paint(fig, ax)
        fig.tight_layout()
        with atomic_path(name) as tmp:
            fig.savefig(tmp)
        plt.close(fig)

"""Annotations drawn over a rendered picture (any backend): the label colour legend, an axis
triad per panel, and a key for the marks (hatched invalid charts, red open boundary)."""

from __future__ import annotations

import numpy as np

AXIS_COLORS = ((0.80, 0.0, 0.0), (0.0, 0.55, 0.0), (0.0, 0.25, 0.85))


def _font(size: int):
    from PIL import ImageFont

    try:
        import matplotlib

        from pathlib import Path

        path = Path(matplotlib.__file__).parent / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"
        return ImageFont.truetype(str(path), size)
    except Exception:  # no matplotlib font: PIL's bitmap font
        return ImageFont.load_default()


def annotate(image: np.ndarray, bases, marks: dict[str, bool] | None = None, colorbar=None) -> np.ndarray:
    """``image`` (H, 3W, 3) with an axis triad in the lower left corner of each of its panels
    (``bases``: (right, up) screen directions per panel, ``relupipe.render.scene.view_bases``)
    and a legend strip along the bottom: the six label colours (+X .. -Z) and, when ``marks`` says so,
    the hatched (invalid chart) and red (open boundary) marks. ``colorbar``: ``(title, lo, hi,
    colors)`` (``colors(values) -> RGB in [0, 1]``) draws that scale in the strip instead of the
    label colours, with the inverted colour's key when ``marks['inverted']``."""
    from PIL import Image, ImageDraw

    from relupipe.render.colors import LABEL_COLORS
    from relupipe.render.scene import OPEN_COLOR
    from relupipe.state import LABEL_NAMES

    h, w3 = image.shape[:2]
    n = max(len(bases), 1)
    w = w3 // n
    scale = max(0.6, min(h, w) / 600)
    strip = int(round(34 * scale))
    canvas = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).copy()
    draw = ImageDraw.Draw(canvas)
    draw.rectangle([0, h - strip, w3, h], fill=(255, 255, 255))  # the legend strip, over the views' bottom
    font = _font(max(9, int(round(15 * scale))))
    # axis triads
    L = 38 * scale
    for k, (r, u) in enumerate(bases):
        ox, oy = k * w + 14 * scale + L, h - strip - 10 * scale - L
        axes = np.eye(3)
        order = np.argsort([-(np.cross(r, u) @ a) for a in axes])  # farthest drawn first
        for a in order:
            dx, dy = float(axes[a] @ r) * L, -float(axes[a] @ u) * L
            col = tuple(int(round(c * 255)) for c in AXIS_COLORS[a])
            draw.line([(ox, oy), (ox + dx, oy + dy)], fill=col, width=max(2, int(round(3 * scale))))
            draw.text((ox + 1.2 * dx - 4 * scale, oy + 1.2 * dy - 8 * scale), "XYZ"[a], fill=col, font=font)
    # legend strip
    x, y0 = 10 * scale, h - strip + 7 * scale
    sw = 18 * scale
    if colorbar is not None:
        title, lo, hi, colors = colorbar
        draw.text((x, y0), f"{title}  {lo:g}", fill=(0, 0, 0), font=font)
        x += draw.textlength(f"{title}  {lo:g}", font=font) + 6 * scale
        n_steps = int(240 * scale)
        rgb = np.round(np.asarray(colors(np.linspace(lo, hi, n_steps) + 1e-12)) * 255).astype(int)
        for k in range(n_steps):
            draw.line([(x + k, y0), (x + k, y0 + sw)], fill=tuple(rgb[k]))
        draw.rectangle([x, y0, x + n_steps, y0 + sw], outline=(0, 0, 0))
        x += n_steps + 6 * scale
        draw.text((x, y0), f"{hi:g}", fill=(0, 0, 0), font=font)
        x += 40 * scale
        if (marks or {}).get("inverted"):
            from relupipe.render.colors import INVERTED_COLOR

            col = tuple(int(round(c * 255)) for c in INVERTED_COLOR)
            draw.rectangle([x, y0, x + sw, y0 + sw], fill=col, outline=(0, 0, 0))
            draw.text((x + sw + 4 * scale, y0), "inverted", fill=(0, 0, 0), font=font)
        return np.asarray(canvas)
    for lab, name in enumerate(LABEL_NAMES):
        col = tuple(int(round(c * 255)) for c in LABEL_COLORS[lab])
        draw.rectangle([x, y0, x + sw, y0 + sw], fill=col, outline=(0, 0, 0))
        draw.text((x + sw + 4 * scale, y0), name, fill=(0, 0, 0), font=font)
        x += sw + 48 * scale
    marks = marks or {}
    if marks.get("invalid"):
        x += 10 * scale
        draw.rectangle([x, y0, x + sw, y0 + sw], fill=(200, 200, 200), outline=(0, 0, 0))
        for t in range(0, int(2 * sw), max(3, int(6 * scale))):
            draw.line([(x + max(0, t - sw), y0 + min(t, sw)), (x + min(t, sw), y0 + max(0, t - sw))],
                      fill=(60, 60, 60), width=max(1, int(2 * scale)))
        draw.text((x + sw + 4 * scale, y0), "invalid chart", fill=(0, 0, 0), font=font)
        x += sw + 120 * scale
    if marks.get("open"):
        col = tuple(int(round(c * 255)) for c in OPEN_COLOR)
        draw.line([(x, y0 + sw / 2), (x + sw, y0 + sw / 2)], fill=col, width=max(2, int(4 * scale)))
        draw.text((x + sw + 4 * scale, y0), "open boundary", fill=(0, 0, 0), font=font)
    return np.asarray(canvas)

"""The one label palette of relupipe, used by every export and plot.

Polycube labels follow ``relupipe.state.LABEL_NAMES`` (+X, -X, +Y, -Y, +Z, -Z). Opposite labels
share a hue: X is red, Y green, Z blue; the + direction is the saturated shade, the - direction
the light one (ColorBrewer "Paired"), so a label and its opposite are told apart at a glance.
"""

from __future__ import annotations

import numpy as np

#: RGB in [0, 1], one row per label id 0..5 (+X, -X, +Y, -Y, +Z, -Z).
LABEL_COLORS = np.array(
    [
        [0.890, 0.102, 0.110],  # +X  red
        [0.984, 0.604, 0.600],  # -X  light red
        [0.200, 0.627, 0.173],  # +Y  green
        [0.698, 0.875, 0.541],  # -Y  light green
        [0.122, 0.471, 0.706],  # +Z  blue
        [0.651, 0.808, 0.890],  # -Z  light blue
    ],
    dtype=np.float64,
)
#: Colour of faces without a valid label (negative or out of range).
UNLABELED_COLOR = np.array([0.6, 0.6, 0.6])
#: Colour of an unlabeled surface.
SURFACE_COLOR = np.array([0.8, 0.8, 0.8])
#: Colour of inverted cells (quality <= 0) in quality pictures.
INVERTED_COLOR = np.array([0.85, 0.0, 0.85])


def label_colors(labels, alpha: bool = False) -> np.ndarray:
    """RGB (or RGBA) in [0, 1] of each label; invalid labels get ``UNLABELED_COLOR``."""
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    ok = (labels >= 0) & (labels < len(LABEL_COLORS))
    out = np.tile(UNLABELED_COLOR, (len(labels), 1))
    out[ok] = LABEL_COLORS[labels[ok]]
    if alpha:
        out = np.concatenate([out, np.ones((len(out), 1))], axis=1)
    return out


def label_colors_u8(labels) -> np.ndarray:
    """RGBA uint8 of each label (for PLY / trimesh face colours)."""
    return np.round(label_colors(labels, alpha=True) * 255).astype(np.uint8)


def quality_colors(values, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    """RGB in [0, 1] of quality ``values`` (a scaled Jacobian: 1 best) on matplotlib's viridis
    from ``lo`` (dark) to ``hi`` (yellow); values <= 0 (inverted) get ``INVERTED_COLOR``."""
    from matplotlib import colormaps

    v = np.asarray(values, dtype=np.float64).reshape(-1)
    t = np.clip((v - lo) / max(hi - lo, 1e-300), 0.0, 1.0)
    out = np.asarray(colormaps["viridis"](t))[:, :3]
    out[v <= 0] = INVERTED_COLOR
    return out

"""Plots of runs: the optimizer's loss curves."""

from __future__ import annotations

import numpy as np


def plot_losses(path, header, rows, names) -> None:
    """losses.png: the weighted loss terms and their total (log axis), beta on a second axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from relupipe.atomic import atomic_path

    a = np.asarray(rows, dtype=np.float64)
    steps = a[:, 0]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    col = {h: i for i, h in enumerate(header)}
    ax.plot(steps, np.abs(a[:, col["total"]]), color="black", lw=1.6, label="total (weighted)")
    for n in names:
        y = a[:, col[f"{n}_weighted"]]
        ok = np.isfinite(y) & (y > 0)
        if ok.any():
            ax.plot(steps[ok], y[ok], lw=1.0, label=f"{n} (weighted)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax2 = ax.twinx()
    ax2.plot(steps, a[:, col["beta"]], color="gray", ls="--", lw=0.8, label="beta")
    ax2.set_ylabel("beta", color="gray")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, fontsize=8, loc="best", framealpha=0.7)
    ax.set_title("optimize: loss terms")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)

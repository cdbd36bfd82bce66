"""Plots of runs: the optimizer's loss curves."""

from __future__ import annotations

import numpy as np


def plot_losses(path, header, rows, names) -> dict:
    """losses.png: the weighted loss terms and their total (drawn last, on top).

    The axis is logarithmic only when every value drawn is positive and they span more than
    two decades; a term that reaches 0 (or below) keeps a linear axis, so its zeros are drawn
    where they are. beta gets a second axis only when it changes during the run (else its
    constant value is in the title). Returns how it was drawn: ``log``, ``beta_axis``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from relupipe.atomic import atomic_path

    a = np.asarray(rows, dtype=np.float64)
    steps = a[:, 0]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    col = {h: i for i, h in enumerate(header)}
    total = a[:, col["total"]]
    drawn = [total[np.isfinite(total)]]
    for n in names:
        y = a[:, col[f"{n}_weighted"]]
        ok = np.isfinite(y)
        if ok.any():
            ax.plot(steps[ok], y[ok], lw=1.1, label=f"{n} (weighted)", zorder=2)
            drawn.append(y[ok])
    ok = np.isfinite(total)
    ax.plot(steps[ok], total[ok], color="black", lw=2.2, label="total (weighted)", zorder=5)
    vals = np.concatenate(drawn) if drawn else np.zeros(0)
    log = len(vals) > 0 and bool((vals > 0).all()) and vals.max() / vals.min() > 100
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss" + (" (log)" if log else ""))
    ax.grid(True, alpha=0.3)
    title = "optimize: loss terms"
    beta_axis = False
    beta = a[:, col["beta"]] if "beta" in col else None
    lines, labels = ax.get_legend_handles_labels()
    if beta is not None and np.isfinite(beta).any():
        if np.nanmax(beta) - np.nanmin(beta) > 1e-12 * max(1.0, abs(np.nanmax(beta))):
            beta_axis = True
            ax2 = ax.twinx()
            ax2.plot(steps, beta, color="gray", ls="--", lw=0.8, label="beta")
            ax2.set_ylabel("beta", color="gray")
            l2, b2 = ax2.get_legend_handles_labels()
            lines, labels = lines + l2, labels + b2
        else:
            title += f" (beta = {np.nanmax(beta):g} throughout)"
    # the total first in the legend, as it is on top in the plot
    order = sorted(range(len(labels)), key=lambda i: labels[i] != "total (weighted)")
    ax.legend([lines[i] for i in order], [labels[i] for i in order], fontsize=8, loc="best", framealpha=0.8)
    ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return {"log": log, "beta_axis": beta_axis}

"""Schedules of the optimization: the learning-rate factor (constant, OneCycle as thesis eq. 4.59,
the sinusoidal multi-phase schedule of 4.5.8) and the linear beta ramp. ``cfg`` is any object
with the ``optimize`` stage's schedule options."""

from __future__ import annotations

import math


def lr_factor(cfg, t: int, total: int) -> float:
    """Multiplier of ``cfg.lr`` at step ``t`` of ``total``."""
    if cfg.schedule == "constant" or total <= 1:
        return 1.0
    x = t / (total - 1)
    lo = 1.0 / cfg.div_factor
    if cfg.schedule == "onecycle":  # thesis eq. 4.59 (cosine annealing, as torch's OneCycleLR)
        final = lo / cfg.final_div_factor
        if x <= cfg.warmup:
            u = x / cfg.warmup
            return lo + (1.0 - lo) * 0.5 * (1 - math.cos(math.pi * u))
        u = (x - cfg.warmup) / (1 - cfg.warmup)
        return final + (1.0 - final) * 0.5 * (1 + math.cos(math.pi * u))
    # multiphase: one sine arch per phase, the peak shrinking by phase_decay each phase
    k = min(int(x * cfg.phases), cfg.phases - 1)
    u = x * cfg.phases - k
    peak = cfg.phase_decay ** k
    return lo * peak + (peak - lo * peak) * math.sin(math.pi * u)


def beta_at(cfg, progress: float) -> float:
    return cfg.beta_start + (cfg.beta_end - cfg.beta_start) * min(max(progress, 0.0), 1.0)

"""Optimize a C-channel vertex field by gradient descent on a YAML-declared sum of losses.

The generic optimizing stage of relupipe (thesis 4.4), for any number of channels
``C = pins.n_channels`` (6 for polycube labelings, 1 for the 2D two-region partition):

* the field ``F`` (N x C) starts from a pluggable initializer (``relupipe.initializers``:
  ``thesis`` = pins + seeded noise, ``laplace`` = pinned smoothness solve, ``normals`` = face
  normals dotted with the channel axes);
* the objective is ``sum_k weight_k(t) * loss_k(F, beta(t))`` over ``losses`` (each a
  ``LossSpec``: type, weight, ramp, options), beta ramped linearly from ``beta_start`` to
  ``beta_end``;
* Adam or AdamW (betas, weight decay), learning rate constant, OneCycle (thesis 4.4.5) or the
  sinusoidal multi-phase schedule (4.5.8); gradient clipping; pins re-imposed after every step;
  early stopping with patience; optional stop once the exact argmax area fractions are within
  ``stop_area_tol`` of 1/C and every region is connected; mixed precision on CUDA.

It writes ``state.field`` ((N, C) float64), ``state.labels`` (per-face argmax of the field at
the face centroid; the boundaries stage refines it), ``field.npy``, ``losses.csv``,
``losses.png`` (prefixed ``<stage name>_`` when the stage is not named ``optimize``), and ``state.metrics[<stage name>]``: iterations, seconds, final loss terms,
whether it stopped early and why, and the evaluation of the result (this stage evaluates; see
``relupipe.field.evaluate``): exact area fraction per channel (argmax regions clipped inside the
triangles), boundary smoothness and planarity, field smoothness.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
from pydantic import Field

from relupipe.errors import StageError
from relupipe.loss import LossSpec
from relupipe.initializer import InitializerOptions
from relupipe.stage import Stage


def _default_losses() -> list[dict[str, Any]]:
    """The thesis's objective (eq. 4.48): contour and area ramped over the first 20%, smoothness."""
    return [
        {"type": "contour", "weight": 1.0, "ramp": 0.2},
        {"type": "area_balance", "weight": 1.0, "ramp": 0.2},
        {"type": "smoothness", "weight": 0.01},
    ]


class OptimizeConfig(InitializerOptions):
    iterations: int = Field(1000, ge=0, le=10_000_000, description="maximum number of optimizer steps")
    initializer: str = Field("thesis", description="registered initializer (thesis | laplace | normals | module:Class)")
    init_options: dict[str, Any] = Field(default_factory=dict, description="options of the initializer")
    losses: list[LossSpec] = Field(default_factory=lambda: [LossSpec(**d) for d in _default_losses()],
                                   description="objective terms: [{type, weight, ramp, options}]")
    optimizer: Literal["adam", "adamw"] = Field("adamw", description="adam | adamw")
    lr: float = Field(2e-3, gt=0, description="learning rate (the peak for onecycle and multiphase)")
    betas: tuple[float, float] = Field((0.9, 0.99), description="Adam betas")
    eps: float = Field(1e-8, gt=0, description="Adam epsilon")
    weight_decay: float = Field(1e-4, ge=0, description="decoupled weight decay (adamw)")
    schedule: Literal["constant", "onecycle", "multiphase"] = Field(
        "onecycle", description="learning-rate schedule: constant | onecycle | multiphase (sinusoidal)")
    warmup: float = Field(0.3, gt=0, lt=1, description="onecycle: fraction of the run spent warming up")
    div_factor: float = Field(25.0, gt=0, description="onecycle/multiphase: initial lr = lr / div_factor")
    final_div_factor: float = Field(1e4, gt=0, description="onecycle: final lr = initial lr / final_div_factor")
    phases: int = Field(4, ge=1, le=1000, description="multiphase: number of sine phases")
    phase_decay: float = Field(0.5, gt=0, le=1, description="multiphase: peak lr factor from one phase to the next")
    beta_start: float = Field(1.0, gt=0, description="softmax sharpness at the first step")
    beta_end: float = Field(40.0, gt=0, description="softmax sharpness at the last step (= beta_start: fixed)")
    grad_clip: float = Field(5.0, ge=0, description="clip the gradient's L2 norm to this (0: off)")
    patience: int = Field(0, ge=0, le=10_000_000, description="early stopping: steps without improvement of the total loss (0: off)")
    min_delta: float = Field(0.0, ge=0, description="early stopping: improvement smaller than this does not count")
    stop_area_tol: float | None = Field(
        None, gt=0, description="stop once every exact area fraction is within this of its target and each region "
                                "is one connected piece (null: off)")
    check_every: int = Field(10, ge=1, le=10_000_000, description="steps between checks of stop_area_tol")
    min_iterations: int = Field(0, ge=0, le=10_000_000, description="never stop (early or converged) before this many steps")
    dtype: Literal["float32", "float64"] = Field("float32", description="dtype of the field while optimizing")
    mixed_precision: bool = Field(True, description="autocast the losses on CUDA (ignored on CPU)")
    amp_dtype: Literal["bfloat16", "float16"] = Field("bfloat16", description="autocast dtype on CUDA (float16 uses a GradScaler)")
    flush_denormal: bool = Field(True, description="flush denormal floats to zero on CPU while optimizing "
                                                    "(sigmoid(-beta x) tails are denormal; 2x faster)")
    threads: int | None = Field(None, ge=1, le=4096, description="torch intra-op CPU threads while optimizing (null: torch's default)")
    hold_sharp: float | None = Field(
        None, gt=0, lt=180, description="vertices on edges sharper than this dihedral angle (degrees) keep their "
                                        "initial values, like pins: a start whose boundaries lie on sharp edges "
                                        "(labels initializer with ties) keeps them there (null: off)")
    log_every: int = Field(1, ge=1, le=10_000_000, description="record the loss terms every this many steps")
    progress: bool = Field(True, description="show a progress bar on stderr when it is a terminal")
    plot: bool = Field(True, description="write losses.png")
    evaluate: bool = Field(True, description="evaluate the result (exact areas, smoothness) into the metrics")


class Optimize(Stage):
    """Gradient descent on the vertex field over a weighted, scheduled sum of loss plugins."""

    Config = OptimizeConfig
    reads = ("mesh", "pins")
    reads_optional = ("field", "device", "seed", "extras")
    writes = ("field", "labels", "metrics", "files")

    def run(self, state) -> None:
        import torch

        cfg = self.config
        mesh, pins = state.require("mesh", "pins")
        if len(pins.vertices) and (pins.vertices.max() >= mesh.n_vertices or pins.vertices.min() < 0):
            raise StageError("a pinned vertex id is out of range for this mesh; run pins after the last remesh",
                             field="pins")
        device = torch.device(state.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise StageError("device 'cuda' requested but torch sees no CUDA device", field="device")
        dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
        old_threads = torch.get_num_threads()
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        flushed = cfg.flush_denormal and torch.set_flush_denormal(True)
        try:
            self._run(state, cfg, mesh, pins, device, dtype)
        finally:
            torch.set_num_threads(old_threads)
            if flushed:
                torch.set_flush_denormal(False)

    def _run(self, state, cfg, mesh, pins, device, dtype) -> None:
        from relupipe import registry
        from relupipe.atomic import write_npy
        from relupipe.field.evaluate import face_labels
        from relupipe.optim.loop import finite_or_none, optimize_field, write_loss_csv
        from relupipe.render.plots import plot_losses

        t_init = time.perf_counter()
        init_cls = registry.resolve(cfg.initializer, "initializer")
        try:
            init_cfg = init_cls.Config.model_validate(cfg.init_options)
        except Exception as exc:
            raise StageError(f"initializer '{cfg.initializer}': {exc}", field="init_options") from exc
        # initializers see the current field (if any) as extras["field"] (the ``field`` initializer)
        init_extras = state.extras if state.field is None else {**state.extras, "field": state.field}
        f0 = np.asarray(init_cls(init_cfg)(mesh, pins, rng=state.rng(4), extras=init_extras), dtype=np.float64)
        if f0.shape != (mesh.n_vertices, pins.n_channels):
            raise StageError(f"initializer '{cfg.initializer}' returned shape {f0.shape}, "
                             f"expected {(mesh.n_vertices, pins.n_channels)}", field="initializer")
        init_seconds = time.perf_counter() - t_init


        r = optimize_field(mesh, pins, f0, cfg, device=device, dtype=dtype, seed=state.seed, extras=state.extras)
        result = r.field
        state.field = result
        state.labels = face_labels(result, mesh.faces)
        # a second optimize stage (coarse-to-fine) writes under its own name, not over the first
        prefix = "" if self.name in ("optimize", type(self).__name__) else f"{self.name}_"
        write_npy(state.path(f"{prefix}field.npy"), result)
        write_loss_csv(state.path(f"{prefix}losses.csv"), r.header, r.rows)
        if cfg.plot and r.rows:
            plot_losses(state.path(f"{prefix}losses.png"), r.header, r.rows, r.names)

        metrics: dict[str, Any] = {
            "iterations": r.steps,
            "seconds": round(r.seconds, 4),
            "ms_per_iteration": round(1000 * r.seconds / max(r.steps, 1), 3),
            # CPU time: on a shared machine a fairer figure than wall time (it includes spinning threads)
            "cpu_seconds": round(r.cpu_seconds, 4),
            "cpu_ms_per_iteration": round(1000 * r.cpu_seconds / max(r.steps, 1), 3),
            "init_seconds": round(init_seconds, 4),
            "initializer": cfg.initializer,
            "held_vertices": r.held_vertices,
            "stopped_early": r.steps < r.total_steps,
            "stop_reason": r.stop_reason,
            "converged_at": r.converged_at,
            "final_total": finite_or_none(r.last_total),
            "final_losses": {n: finite_or_none(v) for n, v in zip(r.names, r.last_raw)},
            "final_beta": r.final_beta,
            "device": str(device),
            "mixed_precision": r.mixed_precision,
            "n_channels": pins.n_channels,
        }
        if r.loss_reports:
            metrics["loss_reports"] = r.loss_reports
        if cfg.evaluate:
            from relupipe.field.evaluate import evaluate_field

            metrics["evaluation"] = evaluate_field(mesh, result)
        state.metrics[self.name] = metrics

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
``relupipe.fieldeval``): exact area fraction per channel (argmax regions clipped inside the
triangles), boundary smoothness and planarity, field smoothness.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator

from relupipe.errors import StageError
from relupipe.loss import LossSpec
from relupipe.stage import Stage, StageConfig, check_component


def _default_losses() -> list[dict[str, Any]]:
    """The thesis's objective (eq. 4.48): contour and area ramped over the first 20%, smoothness."""
    return [
        {"type": "contour", "weight": 1.0, "ramp": 0.2},
        {"type": "area_balance", "weight": 1.0, "ramp": 0.2},
        {"type": "smoothness", "weight": 0.01},
    ]


class OptimizeConfig(StageConfig):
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

    @field_validator("initializer")
    @classmethod
    def _check_initializer(cls, value):
        check_component("initializer", value, None, type_loc=())
        return value

    @field_validator("init_options")
    @classmethod
    def _check_init_options(cls, value, info):
        if info.data.get("initializer"):  # absent: its own error is reported
            check_component("initializer", info.data["initializer"], value, options_loc=())
        return value


# ---------------------------------------------------------------------------------------
# schedules


def lr_factor(cfg: OptimizeConfig, t: int, total: int) -> float:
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


def beta_at(cfg: OptimizeConfig, progress: float) -> float:
    return cfg.beta_start + (cfg.beta_end - cfg.beta_start) * min(max(progress, 0.0), 1.0)


def face_labels(field: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face argmax of the field at the centroid (C = 1: 0 where the field is >= 0, else 1)."""
    fc = field[faces].mean(axis=1)
    if fc.shape[1] == 1:
        return (fc[:, 0] < 0).astype(np.int64)
    return np.argmax(fc, axis=1).astype(np.int64)


# ---------------------------------------------------------------------------------------


class Optimize(Stage):
    """Gradient descent on the vertex field over a weighted, scheduled sum of loss plugins."""

    Config = OptimizeConfig
    reads = ("mesh", "pins")
    reads_optional = ("field", "device", "seed", "extras")
    writes = ("field", "labels", "metrics", "files")

    def run(self, state) -> None:
        import torch

        from relupipe import registry
        from relupipe.atomic import write_npy
        from relupipe.loss import LossContext
        from relupipe.tensors import MeshTensors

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
        import torch

        from relupipe import registry
        from relupipe.atomic import write_npy
        from relupipe.loss import LossContext
        from relupipe.tensors import MeshTensors

        # --- initial field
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

        torch.manual_seed(state.seed)
        mt = MeshTensors(mesh, device, dtype)
        field = torch.nn.Parameter(torch.as_tensor(f0, dtype=dtype, device=device))
        held = pins.vertices
        values = pins.values
        if cfg.hold_sharp is not None:
            sharp = sharp_vertices(mesh, cfg.hold_sharp)
            sharp = sharp[~np.isin(sharp, pins.vertices)]
            held, values = np.r_[pins.vertices, sharp], np.r_[pins.values, f0[sharp]]
        pin_idx = torch.as_tensor(held, dtype=torch.long, device=device)
        pin_val = torch.as_tensor(values, dtype=dtype, device=device)
        extras = dict(state.extras)
        extras.setdefault("seed", state.seed)
        ctx = LossContext(mesh=mt, beta=cfg.beta_start, progress=0.0, step=0, pins=pins, extras=extras)

        specs = list(cfg.losses)
        losses = [s.build() for s in specs]
        names = _term_names(specs)
        for loss in losses:
            loss.setup(ctx)
        params = [field] + [p for loss in losses for p in loss.parameters()]
        opt_cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
        opt = opt_cls(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay)
        total_steps = cfg.iterations
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda t: lr_factor(cfg, t, total_steps))

        use_amp = cfg.mixed_precision and device.type == "cuda"
        amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bfloat16" else torch.float16
        scaler = torch.amp.GradScaler("cuda") if use_amp and amp_dtype == torch.float16 else None

        rows: list[list[float]] = []
        header = ["step", "total", "beta", "lr"] + [f"{n}" for n in names] + [f"{n}_weighted" for n in names]
        best, since_best = math.inf, 0
        stop_reason = "iterations"
        converged_at = None
        last_raw = [float("nan")] * len(losses)
        last_total = float("nan")
        check = None
        if cfg.stop_area_tol is not None:
            check = _ConvergenceCheck(mesh, pins.n_channels, cfg.stop_area_tol)
            if cfg.min_iterations == 0 and check(f0):
                stop_reason, converged_at = "converged", 0

        bar = _progress_bar(cfg, total_steps)
        t0 = time.perf_counter()
        step = 0
        with torch.no_grad():
            field[pin_idx] = pin_val
        while converged_at is None and step < total_steps:
            progress = step / (total_steps - 1) if total_steps > 1 else 1.0
            ctx.beta, ctx.progress, ctx.step = beta_at(cfg, progress), progress, step
            opt.zero_grad(set_to_none=True)
            with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=use_amp):
                terms = []
                raw = []
                for spec, loss in zip(specs, losses):
                    w = spec.weight_at(progress)
                    if w == 0.0:
                        raw.append(float("nan"))
                        terms.append(None)
                        continue
                    value = loss(field, ctx)
                    terms.append(w * value.float())
                    raw.append(value.detach())
                active = [t for t in terms if t is not None]
                total = torch.stack(active).sum() if active else field.sum() * 0.0
            if not torch.isfinite(total):
                raise StageError(f"the loss became {float(total)} at step {step} "
                                 f"({', '.join(f'{n}={float(r):.4g}' for n, r in zip(names, raw))}); "
                                 "lower lr or beta_end", field="losses")
            if scaler is not None:
                scaler.scale(total).backward()
                scaler.unscale_(opt)
            else:
                total.backward()
            if field.grad is not None:
                field.grad[pin_idx] = 0.0
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            lr_now = opt.param_groups[0]["lr"]
            if scaler is not None:
                scaler.step(opt)
                scaler.update()
            else:
                opt.step()
            sched.step()
            with torch.no_grad():
                field[pin_idx] = pin_val
            step += 1

            total_f = float(total.detach())
            if step % cfg.log_every == 0 or step == total_steps or step == 1:
                raw_f = [float(r) if not isinstance(r, float) else r for r in raw]
                last_raw = raw_f
                rows.append([step, total_f, ctx.beta, lr_now] + raw_f
                            + [float(t.detach()) if t is not None else float("nan") for t in terms])
                if bar is not None:
                    bar.set_postfix_str(_postfix(names, raw_f, ctx.beta, total_f), refresh=False)
            last_total = total_f
            if bar is not None:
                bar.update(1)

            if check is not None and step % cfg.check_every == 0 and step >= cfg.min_iterations:
                if check(field.detach().double().cpu().numpy()):
                    stop_reason, converged_at = "converged", step
                    break
            if cfg.patience > 0:
                if total_f < best - cfg.min_delta:
                    best, since_best = total_f, 0
                else:
                    since_best += 1
                    if since_best >= cfg.patience and step >= cfg.min_iterations:
                        stop_reason = "patience"
                        break
        seconds = time.perf_counter() - t0
        if bar is not None:
            bar.close()

        result = field.detach().double().cpu().numpy()
        result[pins.vertices] = pins.values
        state.field = result
        state.labels = face_labels(result, mesh.faces)
        # a second optimize stage (coarse-to-fine) writes under its own name, not over the first
        prefix = "" if self.name in ("optimize", type(self).__name__) else f"{self.name}_"
        write_npy(state.path(f"{prefix}field.npy"), result)
        _write_csv(state.path(f"{prefix}losses.csv"), header, rows)
        if cfg.plot and rows:
            _plot(state.path(f"{prefix}losses.png"), header, rows, names)

        metrics: dict[str, Any] = {
            "iterations": step,
            "seconds": round(seconds, 4),
            "ms_per_iteration": round(1000 * seconds / max(step, 1), 3),
            "init_seconds": round(init_seconds, 4),
            "initializer": cfg.initializer,
            "held_vertices": int(len(held) - len(pins.vertices)),
            "stopped_early": step < total_steps,
            "stop_reason": stop_reason,
            "converged_at": converged_at,
            "final_total": _finite(last_total),
            "final_losses": {n: _finite(v) for n, v in zip(names, last_raw)},
            "final_beta": ctx.beta,
            "device": str(device),
            "mixed_precision": use_amp,
            "n_channels": pins.n_channels,
        }
        extra_params = {}
        for name, loss in zip(names, losses):
            if hasattr(loss, "report"):
                extra_params[name] = loss.report()
        if extra_params:
            metrics["loss_reports"] = extra_params
        if cfg.evaluate:
            from relupipe.fieldeval import evaluate_field

            metrics["evaluation"] = evaluate_field(mesh, result)
        state.metrics[self.name] = metrics


# ---------------------------------------------------------------------------------------
# helpers


def sharp_vertices(mesh, angle_deg: float) -> np.ndarray:
    """Vertices of the edges whose two faces' normals differ by more than ``angle_deg``."""
    return np.unique(mesh.edges[mesh.edge_normal_cos < np.cos(np.radians(angle_deg))].ravel())


class _ConvergenceCheck:
    """Exact area fractions within tol of 1/C and each argmax region connected."""

    def __init__(self, mesh, n_channels: int, tol: float) -> None:
        self.mesh, self.c, self.tol = mesh, max(n_channels, 2), tol

    def __call__(self, field: np.ndarray) -> bool:
        from relupipe.fieldeval import area_fractions, region_components

        labels = face_labels(field, self.mesh.faces)
        # cheap tests first: connectivity, and the centroid-label area estimate
        if not np.all(region_components(self.mesh, labels, self.c) == 1):
            return False
        rough = np.bincount(labels, weights=self.mesh.face_areas, minlength=self.c) / self.mesh.area
        if np.max(np.abs(rough - 1.0 / self.c)) > 3 * self.tol:
            return False
        frac = area_fractions(self.mesh, field)
        return bool(np.max(np.abs(frac - 1.0 / self.c)) <= self.tol)


def _finite(x):
    return float(x) if x == x and abs(x) != math.inf else None


def _term_names(specs) -> list[str]:
    names, seen = [], {}
    for s in specs:
        base = s.type.rsplit(":", 1)[-1]
        k = seen.get(base, 0)
        seen[base] = k + 1
        names.append(base if k == 0 else f"{base}#{k + 1}")
    return names


def _postfix(names, raw, beta, total) -> str:
    parts = [f"{n}={v:.3g}" for n, v in zip(names, raw) if v == v]
    return f"loss={total:.4g} " + " ".join(parts) + f" beta={beta:.1f}"


def _progress_bar(cfg, total):
    from tqdm import tqdm

    disable = not cfg.progress or not sys.stderr.isatty()
    return tqdm(total=total, desc="optimize", unit="it", file=sys.stderr, disable=disable, leave=False,
                dynamic_ncols=True)


def _write_csv(path, header, rows) -> None:
    from relupipe.atomic import atomic_open

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(f"{int(v)}" if i == 0 else f"{v:.8g}" for i, v in enumerate(r)) + "\n")


def _plot(path, header, rows, names) -> None:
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

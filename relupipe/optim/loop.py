"""The optimization loop (thesis 4.4): gradient descent on a vertex field over a weighted,
scheduled sum of losses, pins re-imposed after every step. The ``optimize`` stage resolves the
initializer and writes the results; ``optimize_field`` does the descent."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from relupipe.errors import StageError
from relupipe.field.evaluate import face_labels
from relupipe.mesh.graph import sharp_vertices
from relupipe.optim.adam import Adam
from relupipe.optim.schedule import beta_at, lr_factor


@dataclass
class OptimizeResult:
    """What ``optimize_field`` did: the field (pins imposed), the logged rows, why it stopped."""

    field: np.ndarray
    steps: int
    total_steps: int
    stop_reason: str
    converged_at: int | None
    seconds: float
    cpu_seconds: float  # the process's CPU time over the steps (all threads)
    header: list[str]
    rows: list[list[float]]
    names: list[str]
    last_total: float
    last_raw: list[float]
    final_beta: float
    held_vertices: int
    mixed_precision: bool
    loss_reports: dict[str, Any]


def optimize_field(mesh, pins, f0: np.ndarray, cfg, *, device, dtype, seed: int = 0,
                   extras: dict | None = None) -> OptimizeResult:
    """Descend from ``f0`` ((N, C), the pins' values in place) over ``cfg.losses`` (``LossSpec``s);
    ``cfg`` is any object with the ``optimize`` stage's options. ``extras`` reach the losses
    (``LossContext.extras``)."""
    import torch

    from relupipe.loss import LossContext
    from relupipe.optim.tensors import MeshTensors

    extras = extras or {}
    torch.manual_seed(seed)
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
    extras = dict(extras)
    extras.setdefault("seed", seed)
    ctx = LossContext(mesh=mt, beta=cfg.beta_start, progress=0.0, step=0, pins=pins, extras=extras)

    specs = list(cfg.losses)
    losses = [s.build() for s in specs]
    names = _term_names(specs)
    for loss in losses:
        loss.setup(ctx)
    params = [field] + [p for loss in losses for p in loss.parameters()]
    opt = Adam(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay,
               decoupled=cfg.optimizer == "adamw")
    total_steps = cfg.iterations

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
    t0, c0 = time.perf_counter(), time.process_time()
    step = 0
    with torch.no_grad():
        field[pin_idx] = pin_val
    while converged_at is None and step < total_steps:
        progress = step / (total_steps - 1) if total_steps > 1 else 1.0
        ctx.beta, ctx.progress, ctx.step = beta_at(cfg, progress), progress, step
        opt.param_groups[0]["lr"] = cfg.lr * lr_factor(cfg, step, total_steps)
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
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    if bar is not None:
        bar.close()


    result = field.detach().double().cpu().numpy()
    result[pins.vertices] = pins.values
    reports = {name: loss.report() for name, loss in zip(names, losses) if hasattr(loss, "report")}
    return OptimizeResult(field=result, steps=step, total_steps=total_steps, stop_reason=stop_reason,
                          converged_at=converged_at, seconds=seconds, cpu_seconds=cpu_seconds, header=header,
                          rows=rows, names=names,
                          last_total=last_total, last_raw=last_raw, final_beta=ctx.beta,
                          held_vertices=int(len(held) - len(pins.vertices)), mixed_precision=use_amp,
                          loss_reports=reports)


class _ConvergenceCheck:
    """Exact area fractions within tol of 1/C and each argmax region connected."""

    def __init__(self, mesh, n_channels: int, tol: float) -> None:
        self.mesh, self.c, self.tol = mesh, max(n_channels, 2), tol

    def __call__(self, field: np.ndarray) -> bool:
        from relupipe.field.evaluate import area_fractions, region_components

        labels = face_labels(field, self.mesh.faces)
        # cheap tests first: the centroid-label area estimate (a weighted count), then connectivity
        rough = np.bincount(labels, weights=self.mesh.face_areas, minlength=self.c) / self.mesh.area
        if np.max(np.abs(rough - 1.0 / self.c)) > 3 * self.tol:
            return False
        if not np.all(region_components(self.mesh, labels, self.c) == 1):
            return False
        frac = area_fractions(self.mesh, field)
        return bool(np.max(np.abs(frac - 1.0 / self.c)) <= self.tol)


def finite_or_none(x):
    """``x`` as a float, or None when it is NaN or infinite (for JSON metrics)."""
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


def write_loss_csv(path, header, rows) -> None:
    """losses.csv: one row per logged step."""
    from relupipe.atomic import atomic_open

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(f"{int(v)}" if i == 0 else f"{v:.8g}" for i, v in enumerate(r)) + "\n")

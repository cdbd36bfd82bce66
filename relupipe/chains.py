"""Alternative stage chains from the same state, the best-ranked one kept (the ``best_of`` stage).

Multi-start, as a pipeline step: each candidate is a list of stages (say a remesh, or a
subdivision), followed by the shared ``then`` chain (say graph cut to charts), or a mapping
``{stages: [...], set: {STAGE.OPTION: VALUE}}`` whose overrides apply to its own copy of
both (``set: {optimize.iterations: 0}``); every candidate runs on its own copy of the state,
in its own sub-folder, and the one that ranks first by ``rank`` becomes the state the
pipeline goes on with. Its files move to the run folder; the others' are deleted
(``keep_files`` keeps them in ``<name>-<k>/``). Every candidate's state is kept until the
ranking, so memory grows with their number. Candidates whose chains begin with the same
stages (same type, name and validated options, after their ``set``) run those once: a later
one goes on from a copy of the earlier one's state (and files) at the point where they part
(``shared`` in its metrics).

Ranking is by metrics (dotted paths into ``state.metrics``, e.g. ``charts.fidelity``), one
key after another: the candidates within ``tolerance`` of the best value of a key stay in
the race for the next key; of those left at the end the first listed wins. A candidate that
fails (a stage error) is out; when all fail, the first one's error is raised. A missing or
non-numeric metric ranks last. Options of nested stages are set like any other:
``--set optimize.iterations=50`` finds the ``optimize`` stage inside ``then``.
"""

from __future__ import annotations

import copy
import os
import shutil
import time
from typing import Any


def chain_entries(stages: list, then: list, overrides: dict[str, Any]):
    """Validated entries of a candidate's stages followed by (a copy of) the shared ones."""
    from relupipe.pipeline import stage_entries

    specs = copy.deepcopy(list(stages) + list(then))
    return stage_entries(specs, overrides=list(overrides.items()))


def _signature(entry) -> tuple:
    return (entry.type, entry.name, entry.enabled,
            entry.config.model_dump_json() if entry.config is not None else repr(entry.options))


def shared_prefixes(chains: list[list]) -> list[tuple[int, int]]:
    """For each chain, (j, n): an earlier chain j that begins with the same n stages (same
    type, name and validated options), the longest such; (0, 0) when none does."""
    sigs = [[_signature(e) for e in chain] for chain in chains]
    out = []
    for k, sig in enumerate(sigs):
        best = (0, 0)
        for j in range(k):
            n = 0
            while n < min(len(sig), len(sigs[j])) - 1 and sig[n] == sigs[j][n]:
                n += 1
            if n > best[1]:
                best = (j, n)
        out.append(best)
    return out


def metric_value(metrics: dict, path: str) -> float | None:
    """``metrics['a']['b']`` for ``'a.b'`` as a float (booleans 0/1); None when absent."""
    node: Any = metrics
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    if isinstance(node, bool):
        return float(node)
    if isinstance(node, (int, float)):
        return float(node)
    return None


def rank_first(scores: list[dict[str, float | None]], keys: list) -> int:
    """Index of the winner among ``scores`` (one {metric: value} per candidate, None: failed)."""
    alive = [k for k, s in enumerate(scores) if s is not None]
    for key in keys:
        if len(alive) <= 1:
            break
        sign = 1.0 if key.order == "max" else -1.0
        vals = {k: scores[k].get(key.metric) for k in alive}
        known = [sign * v for v in vals.values() if v is not None]
        if not known:
            continue
        best = max(known)
        alive = [k for k in alive if vals[k] is not None and sign * vals[k] >= best - key.tolerance]
    return alive[0]


def _copy_state(state, shared):
    """A shallow copy of ``state`` with deep copies of its ``shared`` attributes and its own file list."""
    out = copy.copy(state)
    for name in shared:
        setattr(out, name, copy.deepcopy(getattr(state, name)))
    out.files = list(state.files)
    return out


def _candidate_log(log, prefix: str, n: int):
    """Progress of a candidate's stages, counted over the whole candidate: it runs in pieces
    around the shared-prefix snapshots, so run_stages' own ``[k/n]`` (per piece) is replaced."""
    done = [0]

    def emit(msg: str) -> None:
        done[0] += 1
        log(f"  {prefix} [{done[0]}/{n}] {msg.split('] ', 1)[-1]}")
    return emit


def _copy_files(names, src, dst) -> None:
    """Copy the files ``names`` (paths relative to ``src``) that exist into ``dst``."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        if (src / name).exists():
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / name, dst / name)


# state attributes a candidate does not replace
_RUN_FIELDS = ("out_dir", "run_name", "device", "seed", "vars", "input_path", "files", "current_stage", "log")


def run_alternatives(state, stage_name: str, candidates: list, chains: list[list], rank: list,
                     keep_files: bool = False, stop_when: list[str] | tuple = ()) -> None:
    """Run each chain (validated entries; ``candidates[k]`` has its ``stages`` and ``set``) on its
    own copy of ``state`` in ``<out_dir>/<stage_name>-<k>``; the winner by ``rank`` (``RankKey``s: metric,
    order, tolerance) becomes ``state``, its files the run's; ``state.metrics[stage_name]`` says which.
    ``stop_when``: metrics that, all true for a candidate, leave the later ones unrun (listed as
    skipped): a cheap or preferred candidate first, the others only where it falls short."""
    from dataclasses import fields

    from relupipe.errors import RelupipeError
    from relupipe.pipeline import _RUN_CONTEXT, _record_stage, run_stages

    shared = [f.name for f in fields(state) if f.name not in _RUN_FIELDS]
    chains = list(chains)
    source = shared_prefixes(chains)
    # the prefix lengths after which a candidate's state is copied for later ones
    wanted: dict[int, set[int]] = {}
    for k, (j, n) in enumerate(source):
        if n:
            wanted.setdefault(j, set()).add(n)
    snapshots: dict[tuple[int, int], tuple] = {}  # (candidate, stages run): (state, timing, files)
    results: list[dict] = []
    scores: list[dict | None] = []
    first_error: RelupipeError | None = None
    skipped: list[dict] = []
    met: int | None = None  # the first candidate whose stop_when metrics are all true
    for k, (cand_cfg, entries) in enumerate(zip(candidates, chains)):
        if met is not None:
            skipped.append({"stages": [e.name for e in entries[:len(cand_cfg.stages)]], "set": cand_cfg.set,
                            "skipped": f"candidate {met + 1} met stop_when ({', '.join(stop_when)})"})
            continue
        sub = state.out_dir / f"{stage_name}-{k + 1}"
        shutil.rmtree(sub, ignore_errors=True)
        sub.mkdir(parents=True)
        j, start = source[k]
        timing: dict[str, float] = {}
        snap = snapshots.get((j, start)) if start else None
        if snap is None:
            start = 0
            cand = _copy_state(state, shared)  # state itself is untouched until the winner is known
            cand.files = []
        else:  # the same first stages ran in candidate j: go on from a copy of its state then
            held, done, folder = snap
            cand = _copy_state(held, shared)
            timing.update(done)
            _copy_files(cand.files, folder, sub)
        cand.out_dir = sub
        t0 = time.perf_counter()
        own = [e.name for e in entries[:len(cand_cfg.stages)]]
        info: dict[str, Any] = {"stages": own, "set": cand_cfg.set}
        if start:
            info["shared"] = {"candidate": j + 1, "stages": start}
        stops = sorted(n for n in wanted.get(k, ()) if n > start) + [len(entries)]
        log = None
        if state.log:
            todo = len([e for e in entries[start:] if e.enabled])
            log = _candidate_log(state.log, f"{stage_name} {k + 1}/{len(chains)}", todo)
            if start:
                what = "stage" if start == 1 else f"{start} stages"
                state.log(f"  {stage_name} {k + 1}/{len(chains)}: its first {what} ran in candidate {j + 1}")
        stack = _RUN_CONTEXT["stack"]
        top = len(stack) - 1  # this stage's own entry: it names the candidate while it runs
        if top >= 0:
            stack[top] = f"{stage_name} {k + 1}/{len(chains)}"
        try:
            at = start
            for stop in stops:
                run_stages(entries[at:stop], cand, timing, log)
                at = stop
                if stop < len(entries):
                    hold = state.out_dir / f".{stage_name}-{k + 1}-{stop}"
                    shutil.rmtree(hold, ignore_errors=True)
                    _copy_files(cand.files, sub, hold)
                    snapshots[(k, stop)] = (_copy_state(cand, shared), dict(timing), hold)
        except RelupipeError as exc:
            first_error = first_error or exc
            info.update(error=str(exc), seconds=time.perf_counter() - t0)
            results.append({"state": None, "dir": sub, "info": info})
            scores.append(None)
            continue
        finally:
            if top >= 0:
                stack[top] = stage_name
                _record_stage()
        score = {key: metric_value(cand.metrics, key)
                 for key in dict.fromkeys([key.metric for key in rank] + list(stop_when))}
        info.update(score=score, seconds=time.perf_counter() - t0, timing_s=timing)
        results.append({"state": cand, "dir": sub, "info": info})
        scores.append(score)
        if stop_when and all(bool(score.get(m)) for m in stop_when):
            met = k
    for _, _, hold in snapshots.values():
        shutil.rmtree(hold, ignore_errors=True)
    if all(s is None for s in scores):
        for r in results:
            shutil.rmtree(r["dir"], ignore_errors=True)
        raise first_error
    win = rank_first(scores, rank)
    chosen = results[win]["state"]
    for f in fields(state):
        if f.name not in _RUN_FIELDS:
            setattr(state, f.name, getattr(chosen, f.name))
    for name in chosen.files:  # the winner's files become the run's
        src, dst = results[win]["dir"] / name, state.out_dir / name
        if src.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            state.path(name)
    for k, r in enumerate(results):
        if k == win or not keep_files:
            shutil.rmtree(r["dir"], ignore_errors=True)
        elif r["state"] is not None:
            for name in r["state"].files:
                state.path(f"{r['dir'].name}/{name}")
    state.metrics[stage_name] = {"chosen": win + 1, "candidates": [r["info"] for r in results] + skipped}

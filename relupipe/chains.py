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
import sys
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
                     keep_files: bool = False, stop_when: list[str] | tuple = (), workers=1) -> None:
    """Run each chain (validated entries; ``candidates[k]`` has its ``stages`` and ``set``) on its
    own copy of ``state`` in ``<out_dir>/<stage_name>-<k>``; the winner by ``rank`` (``RankKey``s: metric,
    order, tolerance) becomes ``state``, its files the run's; ``state.metrics[stage_name]`` says which.
    ``stop_when``: metrics that, all true for a candidate, leave the later ones unrun (listed as
    skipped): a cheap or preferred candidate first, the others only where it falls short.
    ``workers`` > 1 (or "auto", see ``relupipe.parallel.workers``): candidates that share no first stages run in
    forked processes, that many at a time, in order; a later one still running when an earlier
    one meets ``stop_when`` is stopped and counts as skipped, so the result, the metrics and the
    files are those of running them one after another (each candidate only reads its own copy of
    the state). A stage error comes back with its message; a candidate whose result cannot
    come back from its process (an object that does not pickle, a crash) runs again here."""
    from dataclasses import fields

    from relupipe.parallel import workers as n_processes

    shared = [f.name for f in fields(state) if f.name not in _RUN_FIELDS]
    chains = list(chains)
    source = shared_prefixes(chains)
    n_workers = n_processes(workers, len(chains))
    if n_workers > 1 and not any(n for _, n in source):
        outcome = _run_forked(state, stage_name, candidates, chains, rank, stop_when, shared, n_workers)
    else:
        outcome = _run_in_turn(state, stage_name, candidates, chains, rank, stop_when, shared, source)
    _keep_winner(state, stage_name, rank, keep_files, *outcome)


def _run_one(state, stage_name: str, k: int, n: int, cand_cfg, entries, rank, stop_when, shared,
             start: int = 0, snap=None, shared_from: int = 0, stops=None, snapshots=None):
    """Run candidate ``k`` (of ``n``) on a copy of ``state`` in its sub-folder: (result, score),
    result ``{"state", "dir", "info"}``, score None when a stage failed (the error in
    ``result["error"]``). ``snap``: the (state, timing, folder) of an earlier candidate whose
    first ``start`` stages are this one's; ``stops``: the prefix lengths after which to save a
    snapshot into ``snapshots``."""
    from relupipe.errors import RelupipeError
    from relupipe.pipeline import _RUN_CONTEXT, _record_stage, run_stages

    sub = state.out_dir / f"{stage_name}-{k + 1}"
    shutil.rmtree(sub, ignore_errors=True)
    sub.mkdir(parents=True)
    timing: dict[str, float] = {}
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
    t0, c0 = time.perf_counter(), time.process_time()
    own = [e.name for e in entries[:len(cand_cfg.stages)]]
    info: dict[str, Any] = {"stages": own, "set": cand_cfg.set}
    if start:
        info["shared"] = {"candidate": shared_from + 1, "stages": start}
    stops = sorted(s for s in (stops or ()) if s > start) + [len(entries)]
    log = None
    if state.log:
        todo = len([e for e in entries[start:] if e.enabled])
        log = _candidate_log(state.log, f"{stage_name} {k + 1}/{n}", todo)
        if start:
            what = "stage" if start == 1 else f"{start} stages"
            state.log(f"  {stage_name} {k + 1}/{n}: its first {what} ran in candidate {shared_from + 1}")
    stack = _RUN_CONTEXT["stack"]
    top = len(stack) - 1  # this stage's own entry: it names the candidate while it runs
    if top >= 0:
        stack[top] = f"{stage_name} {k + 1}/{n}"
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
        info.update(error=str(exc), seconds=time.perf_counter() - t0)
        return {"state": None, "dir": sub, "info": info, "error": exc}, None
    finally:
        if top >= 0:
            stack[top] = stage_name
            _record_stage()
    score = {key: metric_value(cand.metrics, key)
             for key in dict.fromkeys([key.metric for key in rank] + list(stop_when))}
    # cpu_s: this process's CPU seconds over the candidate (its own when it ran in a child)
    info.update(score=score, seconds=time.perf_counter() - t0, cpu_s=time.process_time() - c0, timing_s=timing)
    return {"state": cand, "dir": sub, "info": info}, score


def _skipped(cand_cfg, entries, met: int, stop_when) -> dict:
    return {"stages": [e.name for e in entries[:len(cand_cfg.stages)]], "set": cand_cfg.set,
            "skipped": f"candidate {met + 1} met stop_when ({', '.join(stop_when)})"}


def _meets(score, stop_when) -> bool:
    return bool(stop_when) and score is not None and all(bool(score.get(m)) for m in stop_when)


def _run_in_turn(state, stage_name, candidates, chains, rank, stop_when, shared, source):
    """The candidates one after another in this process: (results, scores, skipped)."""
    # the prefix lengths after which a candidate's state is copied for later ones
    wanted: dict[int, set[int]] = {}
    for k, (j, n) in enumerate(source):
        if n:
            wanted.setdefault(j, set()).add(n)
    snapshots: dict[tuple[int, int], tuple] = {}  # (candidate, stages run): (state, timing, files)
    results: list[dict] = []
    scores: list[dict | None] = []
    skipped: list[dict] = []
    met: int | None = None  # the first candidate whose stop_when metrics are all true
    try:
        for k, (cand_cfg, entries) in enumerate(zip(candidates, chains)):
            if met is not None:
                skipped.append(_skipped(cand_cfg, entries, met, stop_when))
                continue
            j, start = source[k]
            snap = snapshots.get((j, start)) if start else None
            result, score = _run_one(state, stage_name, k, len(chains), cand_cfg, entries, rank, stop_when,
                                     shared, start, snap, j, wanted.get(k, ()), snapshots)
            results.append(result)
            scores.append(score)
            if _meets(score, stop_when):
                met = k
    finally:
        for _, _, hold in snapshots.values():
            shutil.rmtree(hold, ignore_errors=True)
    return results, scores, skipped


def _run_forked(state, stage_name, candidates, chains, rank, stop_when, shared, n_workers):
    """The candidates in forked processes, ``n_workers`` at a time, in order (none shares first
    stages with another): (results, scores, skipped), as ``_run_in_turn`` gives them."""
    import tempfile

    from relupipe.parallel import fork, kill, result as child_result, wait_any

    n = len(chains)
    done: dict[int, tuple] = {}  # candidate: (result, score)
    running: dict[int, tuple[int, str]] = {}  # pid: (candidate, result file)
    tmp = tempfile.mkdtemp(prefix=f".{stage_name}-", dir=state.out_dir)
    nxt = 0

    def met() -> int | None:
        hits = [k for k, (_, score) in done.items() if _meets(score, stop_when)]
        return min(hits) if hits else None

    def launch(k: int) -> None:
        def work():  # in the child: (state fields, files, info, score), or (None, None, info, error)
            result, score = _run_one(state, stage_name, k, n, candidates[k], chains[k], rank, stop_when, shared)
            if score is None:
                return None, None, result["info"], result["error"]
            cand = result["state"]
            return {name: getattr(cand, name) for name in shared}, cand.files, result["info"], score

        path = os.path.join(tmp, f"{k}.pkl")
        running[fork(work, path)] = (k, path)

    def collect(k: int, path: str, status: int) -> None:
        result = None
        ok, payload = child_result(path, status)
        if ok:
            try:
                values, files, info, score = payload
                sub = state.out_dir / f"{stage_name}-{k + 1}"
                if values is None:  # the candidate failed (score: its error)
                    if not isinstance(score, Exception):
                        raise TypeError("not an error")
                    done[k] = ({"state": None, "dir": sub, "info": info, "error": score}, None)
                    return
                cand = copy.copy(state)
                for name, value in values.items():
                    setattr(cand, name, value)
                cand.files = files
                cand.out_dir = sub
                cand.current_stage = None
                result = ({"state": cand, "dir": cand.out_dir, "info": info}, score)
            except Exception:  # noqa: BLE001 - run it here instead
                result = None
        if result is None:  # a stage error, or a result that did not come back: run it here
            result = _run_one(state, stage_name, k, n, candidates[k], chains[k], rank, stop_when, shared)
        done[k] = result

    try:
        while True:
            stop = met()
            while len(running) < n_workers and nxt < n and (stop is None or nxt < stop):
                launch(nxt)
                nxt += 1
            if not running:
                break
            pid, status = wait_any(list(running))
            k, path = running.pop(pid)
            collect(k, path, status)
            stop = met()
            if stop is not None:  # later ones would not have run
                for other, (j, _) in list(running.items()):
                    if j > stop:
                        kill(other)
                        running.pop(other)
                        shutil.rmtree(state.out_dir / f"{stage_name}-{j + 1}", ignore_errors=True)
    finally:
        for other in list(running):
            kill(other)
        shutil.rmtree(tmp, ignore_errors=True)
    stop = met()
    last = n - 1 if stop is None else stop
    for k in list(done):
        if k > last:
            shutil.rmtree(done.pop(k)[0]["dir"], ignore_errors=True)
    results = [done[k][0] for k in range(last + 1)]
    scores = [done[k][1] for k in range(last + 1)]
    skipped = [_skipped(candidates[k], chains[k], stop, stop_when) for k in range(last + 1, n)]
    return results, scores, skipped


def _keep_winner(state, stage_name, rank, keep_files, results, scores, skipped) -> None:
    """The best-ranked candidate's state and files become the run's."""
    from dataclasses import fields

    if all(s is None for s in scores):
        for r in results:
            shutil.rmtree(r["dir"], ignore_errors=True)
        raise next(r["error"] for r in results if r.get("error") is not None)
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

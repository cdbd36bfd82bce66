"""The batch driver: validate, find inputs, resume, run an engine, write the summaries."""

from __future__ import annotations


import contextlib
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

from relupipe.errors import PipelineError, RelupipeError
from relupipe.batch.inputs import Task, find_inputs, supported_extensions
from relupipe.batch.local import _remove_partials, run_local
from relupipe.batch.ray_engine import _import_ray, run_ray
from relupipe.batch.report import find_renders, find_thumbnail, flatten_metrics, read_metrics, write_summary
from relupipe.batch.worker import DEFAULT_PRELOAD, LOG_DIR, available_cores

# ---------------------------------------------------------------------------------------
# Driver


@dataclass
class BatchResult:
    rows: list[dict]
    out: Path
    interrupted: bool = False
    counts: dict[str, int] = dc_field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        return 0 if all(r["status"] == "ok" for r in self.rows) else 1


class _Interrupt(Exception):
    pass


class _StopRequest:
    """SIGINT / SIGTERM ask the batch to stop: the engine loops notice within a second.

    The handlers only set a flag (an exception raised inside Ray's or multiprocessing's C code
    comes out mangled); the loops call :meth:`check`, which raises ``_Interrupt``. A second
    Ctrl-C raises ``KeyboardInterrupt`` at once. An ignored signal (a background job's SIGINT)
    stays ignored.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self.saved: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def install(self) -> "_StopRequest":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                current = signal.getsignal(sig)
                if current is not signal.SIG_IGN:
                    self.saved[sig] = current
                    signal.signal(sig, self._handler)
        return self

    def restore(self) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self.saved.clear()

    def check(self) -> None:
        if self.signum is not None:
            raise _Interrupt()


def _validate(pipeline_file, variables, sets) -> None:
    from relupipe.pipeline import read_spec

    _, problems = read_spec(pipeline_file, variables, sets)
    if problems:
        first = problems[0]
        if len(problems) > 1:
            rest = "; ".join(str(p) for p in problems[1:4])
            raise PipelineError(f"{first} ({len(problems)} problems in all; also: {rest})")
        raise first


def run_batch(
    input_dir: str | os.PathLike,
    pipeline_file: str | os.PathLike,
    out: str | os.PathLike,
    *,
    workers: int | None = None,
    engine: str = "local",
    address: str | None = None,
    resume: bool = False,
    timeout: float | None = None,
    pattern: str | None = None,
    sets: list[tuple[str, Any]] | tuple = (),
    variables: dict[str, Any] | None = None,
    device: str = "cpu",
    seed: int = 0,
    gpus_per_task: float | None = None,
    progress: bool = True,
    preload: tuple[str, ...] | list[str] = DEFAULT_PRELOAD,
    max_tasks_per_worker: int = 50,
    summary_every_s: float = 2.0,
    max_faces: int | None = None,
) -> BatchResult:
    """Apply the pipeline to every mesh below ``input_dir``; see the module docstring.

    Workers are ``spawn`` processes: a script that calls this must guard its entry point
    with ``if __name__ == "__main__":`` (each worker imports the calling script's module).
    """
    if engine not in ("local", "ray"):
        raise RelupipeError(f"unknown engine '{engine}' (local or ray)")
    if address and engine != "ray":
        raise RelupipeError("--address joins a Ray cluster: use it with --engine ray")
    if timeout is not None and timeout <= 0:
        timeout = None
    if workers is not None and workers < 1:
        raise RelupipeError(f"--workers must be at least 1, got {workers}")
    pipeline_file = Path(pipeline_file).resolve()
    out = Path(out).resolve()
    tasks = find_inputs(input_dir, pattern, exclude=out)
    if not tasks:
        what = f" matching '{pattern}'" if pattern else ""
        raise RelupipeError(f"no mesh files{what} below the input folder "
                            f"(looked for {' '.join(supported_extensions())})", file=str(input_dir))
    sets = [tuple(s) for s in sets]
    variables = dict(variables or {})
    # Fail fast: a broken pipeline is the same error for every mesh.
    _validate(pipeline_file, {**variables, "input": str(tasks[0].path), "out": str(out)}, sets)
    if engine == "ray":
        _import_ray()
    out.mkdir(parents=True, exist_ok=True)
    with _output_lock(out):
        previous_meta, previous = _previous_summary(out)
        digest = settings_digest(pipeline_file, sets, variables, device, seed)
        if resume and previous_meta.get("settings") not in (None, digest):
            print("relupipe batch: warning: resuming with another pipeline or other options than the "
                  "earlier batch in this folder; its complete runs are kept as they are", file=sys.stderr)
        rows: dict[str, dict] = {}
        todo: list[Task] = []
        for t in tasks:
            _remove_partials(out, t.name)  # leftovers of a killed earlier batch
            run_dir = out / t.name
            if resume and _is_complete(run_dir):
                prev = previous.get(t.name, {})
                # the earlier run's result, still ok: kept as it was, marked reused ("skipped": before #20)
                seconds = prev.get("seconds") if prev.get("status") in ("ok", "skipped") else None
                if seconds is None:
                    seconds = (read_metrics(run_dir).get("timing_s") or {}).get("total", "")
                rows[t.name] = _row(t, "ok", seconds=seconds, reused=True)
                _attach_results(rows[t.name], out)
            else:
                rows[t.name] = _row(t, "pending")
                todo.append(t)

        cores = available_cores()
        n_workers = workers or (cores if engine == "local" else None)
        # torch/BLAS threads per mesh: the cores divided between the workers that will run
        threads = max(1, cores // max(1, min(n_workers, len(todo)))) if engine == "local" else 1
        if gpus_per_task is None:
            gpus_per_task = 1.0 if device.startswith("cuda") else 0.0
        sys_path = [p for p in sys.path if p and os.path.isdir(p)]
        base_options = {"out": str(out), "vars": variables, "sets": sets, "device": device, "seed": seed,
                        "max_faces": max_faces, "threads": threads, "sys_path": sys_path, "preload": tuple(preload),
                        "log_dir": str(out / LOG_DIR)}
        meta = {"pipeline": str(pipeline_file), "input_dir": str(Path(input_dir).resolve()), "out": str(out),
                "engine": engine, "workers": n_workers, "timeout_s": timeout, "device": device, "seed": seed,
                "settings": digest, "started": _now(), "finished": None, "interrupted": False}

        def ordered() -> list[dict]:
            return [rows[t.name] for t in tasks]

        last_write = [0.0]

        def flush(force: bool = False) -> None:
            now = time.monotonic()
            if force or now - last_write[0] >= summary_every_s:
                write_summary(out, ordered(), meta)
                last_write[0] = now

        from tqdm import tqdm

        n_reused = len(tasks) - len(todo)
        bar = tqdm(total=len(tasks), initial=n_reused, unit="mesh", file=sys.stderr, disable=not progress,
                   dynamic_ncols=True, desc="batch", smoothing=0.1)
        stats = {"ok": 0, "failed": 0}

        def postfix() -> None:
            bar.set_postfix_str(f"ok={stats['ok']} failed={stats['failed']} reused={n_reused} "
                                f"left={len(tasks) - n_reused - stats['ok'] - stats['failed']}", refresh=False)

        postfix()

        def on_start(task: Task) -> None:
            rows[task.name]["status"] = "running"

        def on_result(task: Task, result: dict) -> None:
            row = _row(task, result.get("status", "failed"), error=result.get("error", ""),
                       seconds=result.get("seconds", ""))
            if result.get("traceback") and row["status"] == "failed":
                row["traceback"] = result["traceback"]
            if row["status"] == "ok" and not _is_complete(out / task.name):
                row["status"], row["error"] = "failed", "run finished but its run folder is not complete"
            row["finished_at"] = round(time.time(), 3)
            if (out / LOG_DIR / f"{task.name}.log").is_file():
                row["log"] = f"{LOG_DIR}/{task.name}.log"
            rows[task.name] = row
            if row["status"] == "ok":
                stats["ok"] += 1
                _attach_results(row, out)
            else:
                stats["failed"] += 1
                if progress:
                    bar.write(f"failed: {task.rel}: {row['error']}", file=sys.stderr)
            postfix()
            bar.update(1)
            flush()

        def payload(task: Task) -> tuple:
            return (str(task.path), str(pipeline_file), {**base_options, "run_name": task.name})

        interrupted = False
        stop = _StopRequest().install()
        try:
            flush(force=True)
            if todo:
                if engine == "local":
                    run_local(todo, payload, on_result, workers=min(n_workers, len(todo)), timeout=timeout,
                              threads=threads, sys_path=sys_path, out=out, max_tasks_per_worker=max_tasks_per_worker,
                              on_start=on_start, preload=tuple(preload), check=stop.check)
                else:
                    run_ray(todo, payload, on_result, workers=workers, timeout=timeout, address=address,
                            gpus_per_task=gpus_per_task, out=out, on_start=on_start, check=stop.check)
        except (KeyboardInterrupt, _Interrupt):
            interrupted = True
        finally:
            stop.restore()
            bar.close()
            for t in todo:  # partial folders of killed or cancelled workers
                _remove_partials(out, t.name)
            for r in rows.values():
                if r["status"] == "running":
                    r["status"], r["error"] = ("interrupted", "batch interrupted while this mesh ran") \
                        if interrupted else ("failed", "no result came back")
                elif r["status"] == "pending" and interrupted:
                    r["error"] = "not run: batch interrupted"
            meta["finished"] = _now()
            meta["interrupted"] = interrupted
            write_summary(out, ordered(), meta)
        result = BatchResult(rows=ordered(), out=out, interrupted=interrupted)
        result.counts = {s: sum(1 for r in result.rows if r["status"] == s)
                         for s in ("ok", "failed", "pending", "interrupted")}
        result.counts["reused"] = sum(1 for r in result.rows if r.get("reused"))
        return result


@contextlib.contextmanager
def _output_lock(out: Path):
    """Hold ``OUT/.batch.lock`` (flock) for the batch: two batches never share an output folder.

    The kernel drops the lock when the process dies, so a killed batch never blocks a resume.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no lock
        yield
        return
    path = out / ".batch.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                holder = os.pread(fd, 32, 0).decode().strip() or "?"
            except OSError:
                holder = "?"
            raise RelupipeError(f"another batch (pid {holder}) is writing to this output folder; "
                                "wait for it or choose another --out", file=str(out)) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)


def _is_complete(run_dir: Path) -> bool:
    from relupipe.pipeline import is_complete

    return is_complete(run_dir)


def _row(task: Task, status: str, *, error: str = "", seconds: Any = "", reused: bool = False) -> dict:
    return {"input": task.rel, "run": task.name, "status": status, "reused": reused, "error": error, "seconds": seconds,
            "input_path": str(task.path), "complete": False, "metrics": {}, "thumbnail": None}


def _attach_results(row: dict, out: Path) -> None:
    run_dir = out / row["run"]
    row["complete"] = _is_complete(run_dir)
    row["metrics"] = flatten_metrics(read_metrics(run_dir))
    row["thumbnail"] = find_thumbnail(run_dir)
    row["renders"] = find_renders(run_dir)


def _previous_summary(out: Path) -> tuple[dict, dict[str, dict]]:
    """The earlier batch's summary in ``out``: its metadata and its rows by run name."""
    try:
        data = json.loads((out / "summary.json").read_text(encoding="utf-8"))
        rows = {r["run"]: r for r in data.get("rows", []) if isinstance(r, dict) and "run" in r}
        return data, rows
    except (OSError, ValueError, AttributeError, TypeError):
        return {}, {}


def settings_digest(pipeline_file: Path, sets, variables, device: str, seed: int) -> str:
    """A digest of what decides a run's results: pipeline text, overrides, variables, device, seed."""
    import hashlib

    doc = json.dumps({"pipeline": Path(pipeline_file).read_text(encoding="utf-8", errors="replace"),
                      "sets": [list(x) for x in sets], "vars": variables, "device": device, "seed": seed},
                     sort_keys=True, default=str)
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")

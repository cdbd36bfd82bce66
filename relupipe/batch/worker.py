"""The unit of work of a batch: one mesh through the pipeline, in a worker that never raises."""

from __future__ import annotations


import contextlib
import importlib
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from relupipe.errors import RelupipeError

#: Folder in OUT for per-mesh logs (a mesh's stdout/stderr; kept when not empty or failed).
LOG_DIR = "batch_logs"

#: Modules a worker imports before it takes its first mesh, so that a mesh's time (and its
#: ``--timeout``) measures its own work, not the worker's imports; a fresh worker that replaces
#: a killed one would otherwise pay them inside the next mesh's time limit.
DEFAULT_PRELOAD = ("numpy", "scipy.sparse", "trimesh", "meshio", "pymeshlab", "torch")


# ---------------------------------------------------------------------------------------
# The unit of work


_PREPARED: dict[str, Any] = {}


def _prepare_worker(options: dict) -> None:
    """Per worker process: import path, thread counts (BLAS/OpenMP and torch), preloads.

    The thread variables are set before anything imports numpy or torch (torch also sizes its
    pool from ``OMP_NUM_THREADS``, which covers a torch first imported by a stage), then the
    ``preload`` modules are imported and ``torch.set_num_threads(threads)`` is called.
    """
    from relupipe.allocator import keep_freed_memory

    keep_freed_memory()  # as the CLI does: freed blocks stay in the process
    for entry in reversed(options.get("sys_path") or []):
        if entry not in sys.path:
            sys.path.insert(0, entry)
    threads = int(options.get("threads") or 0)
    if threads and _PREPARED.get("threads") != threads:
        # RELUPIPE_WORKERS: a best_of stage's candidate processes share the same cores
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "RELUPIPE_WORKERS"):
            os.environ[var] = str(threads)
        _PREPARED["threads"] = threads
    for name in options.get("preload") or ():
        if name not in sys.modules and name not in _PREPARED.setdefault("failed", set()):
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - optional; the stage that needs it will say so
                _PREPARED["failed"].add(name)
    torch = sys.modules.get("torch")
    if threads and torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def _with_run_name(pipeline, run_name: str):
    """The pipeline with its run folder name fixed to ``run_name`` (unique in the batch)."""
    from relupipe.pipeline import Pipeline

    class BatchPipeline(Pipeline):
        @property
        def run_name(self) -> str:  # noqa: D401 - same contract as Pipeline.run_name
            return run_name

    import dataclasses

    return BatchPipeline(**{f.name: getattr(pipeline, f.name) for f in dataclasses.fields(Pipeline)})


def one_line(text: str, limit: int = 500) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def process_one(path: str, pipeline_file: str, options: dict) -> dict:
    """Run the pipeline on one mesh file; return its summary row (never raises).

    ``options``: ``out`` (output root), ``run_name``, ``vars``, ``sets`` (list of
    ``(STAGE.OPTION, value)``), ``device``, ``seed``, ``max_faces`` (as ``run``'s; None: the
    memory-based default), ``threads``, ``sys_path``, ``preload``,
    ``log_dir`` (when set, the run's stdout/stderr, C libraries' included, go to
    ``log_dir/<run_name>.log``, kept when not empty or when the run failed).
    The row has ``input``, ``run``, ``status`` ("ok" or "failed"), ``error``, ``seconds``,
    ``traceback`` (failures only) and ``pid``.
    """
    t0 = time.perf_counter()
    run_name = options.get("run_name") or Path(path).stem
    row: dict[str, Any] = {"input": str(path), "run": run_name, "status": "failed", "error": "",
                           "seconds": 0.0, "pid": os.getpid()}
    log_path = Path(options["log_dir"]) / f"{run_name}.log" if options.get("log_dir") else None
    with _captured_output(log_path) as log:
        try:
            _prepare_worker(options)
            from relupipe.errors import MeshError
            from relupipe.pipeline import read_spec, run

            p = Path(path)
            if not p.is_file():
                raise MeshError("input file not found", file=str(path))
            if p.stat().st_size == 0:
                raise MeshError("empty file (0 bytes)", file=str(path))
            out = options["out"]
            variables = {**(options.get("vars") or {}), "input": str(path), "out": str(out)}
            pipeline, problems = read_spec(pipeline_file, variables,
                                           [tuple(s) for s in options.get("sets") or []])
            if problems:
                raise problems[0]
            pipeline = _with_run_name(pipeline, run_name)
            run(pipeline, out, device=options.get("device", "cpu"), seed=int(options.get("seed", 0)),
                max_faces=options.get("max_faces"))
            row["status"] = "ok"
        except RelupipeError as exc:
            row["error"] = one_line(str(exc))
            row["traceback"] = traceback.format_exc(limit=-8)
        except (KeyboardInterrupt, SystemExit) as exc:
            row["error"] = f"interrupted ({type(exc).__name__})"
        except BaseException as exc:  # noqa: BLE001 - a worker must report, not die
            row["error"] = one_line(f"{type(exc).__name__}: {exc}")
            row["traceback"] = traceback.format_exc(limit=-8)
        if log is not None and row["status"] != "ok":
            log.write(f"relupipe batch: {path}: {row['error']}\n{row.get('traceback', '')}")
    if log_path is not None:
        try:
            if row["status"] == "ok" and log_path.stat().st_size == 0:
                log_path.unlink()
        except OSError:
            pass
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


@contextlib.contextmanager
def _captured_output(log_path: Path | None):
    """Send fds 1 and 2 (Python's and C libraries' output) to ``log_path`` for the block.

    A worker that dies inside the block (segfault: faulthandler's traceback) leaves its last
    words in the log. Yields a text stream onto the log, or None without a log path.
    """
    if log_path is None:
        yield None
        return
    log_path.parent.mkdir(parents=True, exist_ok=True)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001
            pass
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    saved = [os.dup(1), os.dup(2)]
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    stream = os.fdopen(os.dup(fd), "w", buffering=1, encoding="utf-8", errors="replace")
    try:
        yield stream
    finally:
        for s in (sys.stdout, sys.stderr, stream):
            try:
                s.flush()
            except Exception:  # noqa: BLE001
                pass
        stream.close()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in saved + [fd]:
            os.close(f)


def available_cores() -> int:
    """CPU cores this process may use (its affinity mask, e.g. a container's limit)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1

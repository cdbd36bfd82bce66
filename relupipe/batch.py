"""Batch processing: one pipeline applied to every mesh file below a folder.

``relupipe batch INPUT_DIR --pipeline P.yaml --out OUT`` finds every supported mesh file
below ``INPUT_DIR`` (recursively), runs the pipeline on each in its own run folder
``OUT/<name>/`` and writes ``summary.csv``, ``summary.json`` and ``report.html`` into ``OUT``.

Design
------
* The unit of work is :func:`process_one` ``(path, pipeline_file, options) -> dict``: a
  top-level, picklable function that gets paths (never meshes), does its heavy imports
  itself, and never raises: every failure comes back as a row with a one-line error.
* **Local engine**: a small pool of ``spawn`` worker processes that this module manages
  itself, one mesh per task, each worker with ``cores // workers`` torch threads.
  ``concurrent.futures`` cannot stop a running task, and a crashed worker breaks a whole
  ``ProcessPoolExecutor``; here each worker has its own pipe, so the parent knows which mesh
  a worker holds, kills that worker when its mesh runs past ``--timeout``, notices when it
  dies (segfault, ``os._exit``, OOM killer) and records the mesh as failed, then starts a
  fresh worker for the rest. Workers are reused across meshes and import ``preload`` (torch,
  pymeshlab ...) before their first mesh, outside its time limit, so a replacement worker
  does not time out on imports; they are recycled after ``max_tasks_per_worker`` meshes to
  bound leaks. Each mesh's stdout/stderr (C libraries' too, and faulthandler's traceback on a
  segfault) go to ``OUT/batch_logs/<name>.log``, kept for failures and noisy runs.
* **Ray engine**: the same :func:`process_one` as a Ray task
  (``num_cpus=1, num_gpus=gpus_per_task``, no retries), at most as many in flight as there
  are slots, time-outs by ``ray.wait`` + ``ray.cancel(force=True)``.
* **Nothing lost**: the engine runner writes a hidden partial folder and swaps it into
  place with ``run.json`` (status complete) last; ``--resume`` skips inputs whose run folder
  is complete. Summaries are rewritten atomically after every result (throttled) and at
  the end, also after Ctrl-C (exit code 130) or SIGTERM. ``OUT/.batch.lock`` (flock) keeps
  a second batch out of the same output folder; the kernel drops it if the batch is killed.

Exit code: 0 when every input succeeded (or was skipped as already complete), 1 otherwise,
130 when interrupted.
"""

from __future__ import annotations

import contextlib
import csv
import fnmatch
import html
import importlib
import io
import json
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Callable
from urllib.parse import quote

from .errors import PipelineError, RelupipeError

#: Mesh file extensions a batch picks up when ``relupipe.io`` does not publish its own list.
DEFAULT_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".mesh", ".vtk", ".vtu")

SUMMARY_FIELDS = ("input", "run", "status", "error", "seconds")
#: Folder in OUT for per-mesh logs (a mesh's stdout/stderr; kept when not empty or failed).
LOG_DIR = "batch_logs"

#: Modules a worker imports before it takes its first mesh, so that a mesh's time (and its
#: ``--timeout``) measures its own work, not the worker's imports; a fresh worker that replaces
#: a killed one would otherwise pay them inside the next mesh's time limit.
DEFAULT_PRELOAD = ("numpy", "scipy.sparse", "trimesh", "meshio", "pymeshlab", "torch")

#: Leaf names (or parts of them) of metrics worth a summary column.
METRIC_TOKENS = ("valid", "fidelity", "n_charts", "planarity", "distortion", "isometric",
                 "flipped", "n_faces", "n_vertices", "genus")
#: Columns always kept when present (the load stage's input size).
METRIC_ALWAYS = ("input.vertices", "input.faces")
#: Top-level metrics sections that are bookkeeping, not results.
METRIC_SKIP = ("run", "timing_s", "files")


def supported_extensions() -> tuple[str, ...]:
    """The I/O module's list of readable extensions when it has one, else the default."""
    try:
        from . import io as mesh_io  # the I/O engineer's module, when present
    except Exception:  # absent or broken: a batch still runs on the default list
        return DEFAULT_EXTENSIONS
    for attr in ("READ_FORMATS", "SUPPORTED_EXTENSIONS", "EXTENSIONS", "supported_extensions"):
        value = getattr(mesh_io, attr, None)
        if callable(value):
            try:
                value = value()
            except Exception:
                value = None
        if value:
            exts = tuple(sorted({("." + str(e).lstrip(".")).lower() for e in value}))
            if exts:
                return exts
    return DEFAULT_EXTENSIONS


# ---------------------------------------------------------------------------------------
# Inputs


@dataclass
class Task:
    path: Path  # absolute input path
    rel: str  # path relative to INPUT_DIR, posix
    name: str  # run folder name under OUT, unique in the batch


def find_inputs(input_dir: str | os.PathLike, pattern: str | None = None,
                exclude: str | os.PathLike | None = None,
                extensions: tuple[str, ...] | None = None) -> list[Task]:
    """Every supported mesh file below ``input_dir``, sorted, each with a unique run name.

    Hidden files and folders are skipped, and so is ``exclude`` (the output folder, when it
    lies inside the input folder). ``pattern`` (a glob) must match the file name or its
    path relative to ``input_dir``.
    """
    root = Path(input_dir).resolve()
    if not root.is_dir():
        raise RelupipeError("input folder not found", file=str(input_dir))
    exts = tuple(e.lower() for e in (extensions or supported_extensions()))
    skip = Path(exclude).resolve() if exclude is not None else None
    found: list[tuple[str, Path]] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames
                             if not d.startswith(".") and (skip is None or (here / d).resolve() != skip))
        for fname in filenames:
            if fname.startswith(".") or Path(fname).suffix.lower() not in exts:
                continue
            path = here / fname
            rel = path.relative_to(root).as_posix()
            if pattern and not (fnmatch.fnmatch(fname, pattern) or fnmatch.fnmatch(rel, pattern)):
                continue
            if path.is_file():
                found.append((rel, path))
    found.sort()
    names = unique_run_names([rel for rel, _ in found])
    return [Task(path=p, rel=rel, name=n) for (rel, p), n in zip(found, names)]


def unique_run_names(rels: list[str]) -> list[str]:
    """Run folder names: the file stem, or the relative path (``sub__name``) when stems clash.

    Clashes are checked case-insensitively (folders must not collide on macOS/Windows either);
    when two files differ only by extension the extension is kept too (``name_obj``).
    """
    def key(s: str) -> str:
        return s.lower()

    from .pipeline import safe_stem

    stems = [safe_stem(Path(r).stem) for r in rels]
    counts: dict[str, int] = {}
    for s in stems:
        counts[key(s)] = counts.get(key(s), 0) + 1
    names = []
    for rel, stem in zip(rels, stems):
        if counts[key(stem)] == 1:
            names.append(stem)
            continue
        p = Path(rel)
        names.append(safe_stem("__".join(p.with_suffix("").parts)))
    counts = {}
    for n in names:
        counts[key(n)] = counts.get(key(n), 0) + 1
    out = []
    for rel, n in zip(rels, names):
        if counts[key(n)] > 1:
            n = n + "_" + Path(rel).suffix.lstrip(".").lower()
        out.append(n)
    # Last resort (e.g. "a_obj.obj" next to "a.obj" and "a.OBJ"): number them.
    seen: dict[str, int] = {LOG_DIR.lower(): 1}
    final = []
    for n in out:
        k = key(n)
        if k in seen:
            seen[k] += 1
            n = f"{n}_{seen[k]}"
        else:
            seen[k] = 1
        final.append(n)
    return final


# ---------------------------------------------------------------------------------------
# The unit of work


_PREPARED: dict[str, Any] = {}


def _prepare_worker(options: dict) -> None:
    """Per worker process: import path, thread counts (BLAS/OpenMP and torch), preloads.

    The thread variables are set before anything imports numpy or torch (torch also sizes its
    pool from ``OMP_NUM_THREADS``, which covers a torch first imported by a stage), then the
    ``preload`` modules are imported and ``torch.set_num_threads(threads)`` is called.
    """
    for entry in reversed(options.get("sys_path") or []):
        if entry not in sys.path:
            sys.path.insert(0, entry)
    threads = int(options.get("threads") or 0)
    if threads and _PREPARED.get("threads") != threads:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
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
    from .pipeline import Pipeline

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
    ``(STAGE.OPTION, value)``), ``device``, ``seed``, ``threads``, ``sys_path``, ``preload``,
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
            from .errors import MeshError
            from .pipeline import read_spec, run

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
            run(pipeline, out, device=options.get("device", "cpu"), seed=int(options.get("seed", 0)))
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


# ---------------------------------------------------------------------------------------
# Local engine: a pool of spawn processes that can be killed one by one


def _worker_main(conn, options: dict) -> None:
    """Worker loop: receive (path, pipeline_file, options), send back the row."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and kills us
    import faulthandler

    faulthandler.enable(all_threads=False)  # a segfault prints a traceback into the mesh's log
    parent = os.getppid()

    def watchdog() -> None:  # exit when the parent dies (SIGKILL leaves no one to tell us)
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()
    _prepare_worker(options)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        try:
            conn.send(_STARTED)  # the time-out clock starts now, not while we were importing
        except (BrokenPipeError, OSError):
            return
        row = process_one(*task)
        try:
            conn.send(row)
        except (BrokenPipeError, OSError):
            return


_STARTED = "started"
#: Time a fresh worker gets to start up (imports) before its first mesh's clock runs anyway.
STARTUP_GRACE_S = 120.0


def _exit_text(code: int | None) -> str:
    if code is None:
        return "worker crashed (exit code unknown)"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"worker crashed (exit code {code}, killed by {name})"
    return f"worker crashed (exit code {code})"


class _Worker:
    def __init__(self, ctx, init_options: dict) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, init_options), name="relupipe-batch-worker")
        self.proc.start()
        child.close()
        self.task: Task | None = None
        self.started = 0.0  # when the worker said it started the task (or should have)
        self.n_done = 0

    def assign(self, task: Task, payload: tuple) -> None:
        self.task = task
        self.started = time.monotonic() + STARTUP_GRACE_S  # until the worker says "started"
        self.conn.send(payload)

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)
        self.conn.close()


def run_local(tasks: list[Task], payload: Callable[[Task], tuple], on_result: Callable[[Task, dict], None],
              *, workers: int, timeout: float | None, threads: int, sys_path: list[str],
              out: Path, max_tasks_per_worker: int = 50, on_start: Callable[[Task], None] | None = None,
              preload: tuple[str, ...] = DEFAULT_PRELOAD, check: Callable[[], None] = lambda: None) -> None:
    """Run ``tasks`` on ``workers`` spawn processes; call ``on_result`` for each (any order)."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    init = {"threads": threads, "sys_path": sys_path, "preload": tuple(preload)}
    queue = deque(tasks)
    pool: list[_Worker] = []
    try:
        while queue or any(w.task for w in pool):
            check()
            # Keep every slot busy.
            for w in [w for w in pool if w.task is None]:
                if queue:
                    _assign(w, queue, pool, payload, on_start)
            while queue and len(pool) < workers:
                w = _Worker(ctx, init)
                pool.append(w)
                _assign(w, queue, pool, payload, on_start)
            busy = [w for w in pool if w.task is not None]
            now = time.monotonic()
            wait_s = 1.0
            if timeout:
                wait_s = max(0.0, min([wait_s] + [w.started + timeout - now for w in busy]))
            ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=wait_s))
            check()
            now = time.monotonic()
            for w in busy:
                task, row = w.task, None
                if w.conn in ready or w.proc.sentinel in ready:
                    eof = False
                    try:
                        while w.conn.poll():
                            row = w.conn.recv()
                            if row == _STARTED:
                                w.started, row = now, None
                                continue
                            break
                    except (EOFError, OSError):
                        row, eof = None, True
                    if row is None and not eof and w.proc.is_alive():
                        continue  # only the "started" message
                    if row is None:  # the worker died (or hung up) without answering
                        w.proc.join(timeout=5)
                        code = w.proc.exitcode
                        w.kill()
                        pool.remove(w)
                        _remove_partials(out, task.name, w.proc.pid)
                        row = {"error": _exit_text(code), "exitcode": code}
                    else:
                        w.task = None
                        w.n_done += 1
                        if w.n_done >= max_tasks_per_worker:
                            w.stop()
                            pool.remove(w)
                elif timeout and now - w.started >= timeout:
                    where = _stage_of(out, task.name, w.proc.pid)
                    w.kill()
                    pool.remove(w)
                    _remove_partials(out, task.name, w.proc.pid)
                    row = {"error": f"timed out after {timeout:g} s{where} (worker killed)", "timed_out": True}
                else:
                    continue
                row.setdefault("input", str(task.path))
                row.setdefault("run", task.name)
                row.setdefault("status", "failed")
                row.setdefault("seconds", round(max(0.0, now - w.started), 3))
                on_result(task, row)
    finally:
        for w in pool:
            if w.task is not None:
                w.kill()
                _remove_partials(out, w.task.name, w.proc.pid)
            else:
                w.stop()


def _assign(w: _Worker, queue: deque, pool: list, payload, on_start) -> None:
    t = queue.popleft()
    try:
        w.assign(t, payload(t))
    except (BrokenPipeError, OSError):  # the idle worker died: retire it, keep the task
        queue.appendleft(t)
        w.task = None
        w.kill()
        pool.remove(w)
        return
    if on_start:
        on_start(t)


def _stage_of(out: Path, name: str, pid: int | None) -> str:
    """' in stage \'X\'' for the run of ``name`` by ``pid`` (what its partial folder says), or ''."""
    from .pipeline import stage_of

    where = stage_of(Path(out) / f".{name}.partial-{pid}") if pid else None
    return f" in stage '{where}'" if where else ""


def _remove_partials(out: Path, name: str, pid: int | None = None) -> None:
    import shutil

    pattern = f".{name}.partial-{pid}" if pid else f".{name}.partial-*"
    for p in Path(out).glob(pattern):
        shutil.rmtree(p, ignore_errors=True)


# ---------------------------------------------------------------------------------------
# Ray engine


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RelupipeError("--engine ray needs Ray, which is not installed: "
                            "pip install 'relupipe[ray]'") from exc
    return ray


def run_ray(tasks: list[Task], payload: Callable[[Task], tuple], on_result: Callable[[Task, dict], None],
            *, workers: int | None, timeout: float | None, address: str | None, gpus_per_task: float,
            out: Path, on_start: Callable[[Task], None] | None = None,
            check: Callable[[], None] = lambda: None) -> None:
    """Run ``tasks`` as Ray tasks; joins ``address`` or starts a local Ray with ``workers`` CPUs.

    A Ray already initialized in this process (tests, notebooks) is used as it is. At most
    ``workers`` (default: the cluster's CPUs) tasks are in flight. A task's time-out counts
    from when it starts (it leaves a marker file in ``OUT/.batch/started`` once its worker has
    imported the preloads), or from submission plus ``STARTUP_GRACE_S`` when no marker shows.
    On a cluster, every node needs relupipe installed and the input and output folders at the
    same paths (a shared file system): workers read the meshes and write the run folders.
    """
    ray = _import_ray()
    started_here = False
    if not ray.is_initialized():
        import logging

        # ray.init installs its own (C++) SIGTERM handler, which ends the driver without letting
        # the batch write its summary; the batch's handlers go back in place right after.
        main_thread = threading.current_thread() is threading.main_thread()
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}

        kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False,
                                      logging_level=logging.ERROR, configure_logging=True)
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers or available_cores(), object_store_memory=200 * 1024 ** 2, **kwargs)
        started_here = True
        for sig, handler in handlers.items():
            if handler is not None:
                signal.signal(sig, handler)
    try:
        slots = workers
        if not slots:
            slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        remote = ray.remote(num_cpus=1, num_gpus=gpus_per_task, max_retries=0)(_ray_process_one)
        marks = _marker_dir(out)
        queue = deque(tasks)
        # ref -> [task, submitted, started (None until the task's marker file appears)]
        inflight: dict[Any, list] = {}
        try:
            while queue or inflight:
                check()
                while queue and len(inflight) < slots:
                    t = queue.popleft()
                    if on_start:
                        on_start(t)
                    (marks / t.name).unlink(missing_ok=True)
                    inflight[remote.remote(*payload(t))] = [t, time.monotonic(), None]
                now = time.monotonic()
                for entry in inflight.values():  # a task's clock runs from when it really starts
                    if entry[2] is None and (marks / entry[0].name).exists():
                        entry[2] = now
                wait_s = 1.0
                if timeout:
                    wait_s = 0.5 if any(e[2] is None for e in inflight.values()) else wait_s
                    wait_s = max(0.0, min([wait_s] + [_deadline(e, timeout) - now for e in inflight.values()]))
                done, _ = ray.wait(list(inflight), num_returns=1, timeout=wait_s)
                check()
                now = time.monotonic()
                for ref in done:
                    task, t0, t1 = inflight.pop(ref)
                    try:
                        row = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - worker died, task cancelled...
                        row = {"error": _ray_error_text(ray, exc)}
                        _remove_partials(out, task.name, _marker_pid(marks / task.name))
                    row.setdefault("seconds", round(now - (t1 or t0), 3))
                    _finish_row(row, task)
                    on_result(task, row)
                if timeout:
                    for ref, entry in list(inflight.items()):
                        if now >= _deadline(entry, timeout):
                            task, t0, t1 = entry
                            ray.cancel(ref, force=True)
                            inflight.pop(ref)
                            where = _stage_of(out, task.name, _marker_pid(marks / task.name))
                            _remove_partials(out, task.name, _marker_pid(marks / task.name))
                            row = {"error": f"timed out after {timeout:g} s{where} (Ray task cancelled)",
                                   "timed_out": True, "seconds": round(now - (t1 or t0), 3)}
                            _finish_row(row, task)
                            on_result(task, row)
        finally:
            for ref, (task, _, _) in inflight.items():
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001
                    pass
                _remove_partials(out, task.name, _marker_pid(marks / task.name))
            import shutil

            shutil.rmtree(Path(out) / ".batch", ignore_errors=True)
    finally:
        if started_here:
            ray.shutdown()


def _ray_process_one(path: str, pipeline_file: str, options: dict) -> dict:
    """:func:`process_one` that first leaves a marker saying it started (for the time-out clock).

    The marker lives in the output folder, which every worker must reach anyway.
    """
    _prepare_worker(options)
    try:
        marks = _marker_dir(Path(options["out"]))
        (marks / options["run_name"]).write_text(str(os.getpid()))
    except OSError:
        pass
    return process_one(path, pipeline_file, options)


def _marker_dir(out: Path) -> Path:
    d = Path(out) / ".batch" / "started"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _marker_pid(marker: Path) -> int | None:
    try:
        return int(marker.read_text().strip())
    except (OSError, ValueError):
        return None


def _deadline(entry: list, timeout: float) -> float:
    _, submitted, started = entry
    return started + timeout if started is not None else submitted + STARTUP_GRACE_S + timeout


def _finish_row(row: dict, task: Task) -> None:
    row.setdefault("input", str(task.path))
    row.setdefault("run", task.name)
    row.setdefault("status", "failed")


def _ray_error_text(ray, exc: Exception) -> str:
    crashed = tuple(getattr(ray.exceptions, n) for n in ("WorkerCrashedError", "LocalRayletDiedError")
                    if hasattr(ray.exceptions, n))
    if crashed and isinstance(exc, crashed):
        text = one_line(str(exc), 200).split(". ")[0].rstrip(".")
        return f"worker crashed (Ray {type(exc).__name__}: {text})"
    if isinstance(exc, getattr(ray.exceptions, "TaskCancelledError", ())):
        return "Ray task cancelled"
    return one_line(f"Ray {type(exc).__name__}: {exc}", 300)


# ---------------------------------------------------------------------------------------
# Summary


def flatten_metrics(metrics: dict) -> dict[str, Any]:
    """The main scalar metrics of a run, as ``section.key`` columns.

    Other stages define the metrics, so this is defensive: top-level scalars and the scalars
    one level inside each top-level section are kept when their name mentions one of
    ``METRIC_TOKENS`` (valid, fidelity, n_charts, planarity, distortion ...).
    """
    out: dict[str, Any] = {}

    def scalar(v):
        return isinstance(v, (bool, int, float)) or (isinstance(v, str) and len(v) <= 40)

    def wanted(name: str) -> bool:
        low = name.lower()
        return any(tok in low for tok in METRIC_TOKENS)

    if not isinstance(metrics, dict):
        return out
    for key, value in metrics.items():
        if key in METRIC_SKIP:
            continue
        if scalar(value) and wanted(str(key)):
            out[str(key)] = value
        elif isinstance(value, dict):
            for sub, v in value.items():
                name = f"{key}.{sub}"
                if scalar(v) and (name in METRIC_ALWAYS or wanted(str(sub))
                                  or wanted(str(key)) and isinstance(v, (bool, int, float))):
                    out[name] = v
    return out


def read_metrics(run_dir: Path) -> dict:
    try:
        data = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def find_thumbnail(run_dir: Path) -> str | None:
    """The run's render, relative to the run folder: ``render.png`` first, else ``render*.png``."""
    if not run_dir.is_dir():
        return None
    renders = sorted(p for p in run_dir.rglob("render*.png") if p.is_file())
    if not renders:
        return None
    renders.sort(key=lambda p: (p.name != "render.png", len(p.relative_to(run_dir).parts), str(p)))
    return renders[0].relative_to(run_dir).as_posix()


def write_summary(out: Path, rows: list[dict], meta: dict) -> None:
    """``summary.json``, ``summary.csv`` and ``report.html`` in ``out``, each atomically."""
    from .atomic import write_json, write_text

    metric_cols: list[str] = []
    for r in rows:
        for k in r.get("metrics", {}):
            if k not in metric_cols:
                metric_cols.append(k)
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "failed", "skipped", "pending", "interrupted")}
    write_json(out / "summary.json", {**meta, "counts": counts, "metric_columns": metric_cols, "rows": rows})

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(SUMMARY_FIELDS) + metric_cols)
    for r in rows:
        m = r.get("metrics", {})
        writer.writerow([r.get(f, "") for f in SUMMARY_FIELDS] + [_csv_value(m.get(c, "")) for c in metric_cols])
    write_text(out / "summary.csv", buf.getvalue())
    write_text(out / "report.html", render_report(rows, metric_cols, meta, counts))


def _csv_value(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse}th,td{border:1px solid #ccc;padding:4px 8px;vertical-align:middle;text-align:left}
th{background:#f3f3f3;position:sticky;top:0}tr:nth-child(even){background:#fafafa}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.ok{color:#17703a;font-weight:600}.failed{color:#b3261e;font-weight:600}.skipped{color:#555}
.pending,.interrupted{color:#a66300}
img{max-width:300px;max-height:100px;display:block}.err{max-width:40em;font-family:monospace;font-size:90%}
"""


def render_report(rows: list[dict], metric_cols: list[str], meta: dict, counts: dict) -> str:
    esc = html.escape

    def cell(v) -> str:
        if isinstance(v, bool):
            return f"<td>{'yes' if v else 'no'}</td>"
        if isinstance(v, float):
            return f'<td class="num">{v:.4g}</td>'
        if isinstance(v, int):
            return f'<td class="num">{v}</td>'
        return f"<td>{esc(str(v))}</td>"

    head = "".join(f"<th>{esc(c)}</th>" for c in ["render", "input", "status", "seconds", "error"] + metric_cols)
    body = []
    for r in rows:
        run = r.get("run", "")
        href = quote(run) + "/"
        thumb = r.get("thumbnail")
        if thumb:
            src = href + quote(thumb)
            img = f'<a href="{esc(src)}"><img src="{esc(src)}" alt="{esc(run)}" loading="lazy"></a>'
        else:
            img = ""
        link = (f'<a href="{esc(href)}">{esc(r.get("input", ""))}</a>' if r.get("complete")
                else esc(r.get("input", "")))
        status = esc(r.get("status", ""))
        log = f' <a href="{esc(quote(r["log"]))}">log</a>' if r.get("log") else ""
        m = r.get("metrics", {})
        body.append("<tr>" + f"<td>{img}</td><td>{link}</td><td class=\"{status}\">{status}</td>"
                    + cell(r.get("seconds", "")) + f'<td class="err">{esc(r.get("error", ""))}{log}</td>'
                    + "".join(cell(m[c]) if c in m else "<td></td>" for c in metric_cols) + "</tr>")
    summary = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    info = " &middot; ".join(esc(f"{k}: {meta[k]}") for k in ("pipeline", "input_dir", "engine", "workers",
                                                            "started", "finished") if meta.get(k) is not None)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>relupipe batch: {esc(str(meta.get('pipeline', '')))}</title><style>{_CSS}</style></head><body>\n"
            f"<h1>relupipe batch</h1>\n<p>{esc(summary)}</p>\n<p>{info}</p>\n"
            f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n" + "\n".join(body)
            + "\n</tbody></table>\n</body></html>\n")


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
        return 0 if all(r["status"] in ("ok", "skipped") for r in self.rows) else 1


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
    from .pipeline import read_spec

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
                seconds = prev.get("seconds") if prev.get("status") in ("ok", "skipped") else None
                if seconds is None:
                    seconds = (read_metrics(run_dir).get("timing_s") or {}).get("total", "")
                rows[t.name] = _row(t, "skipped", seconds=seconds)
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
                        "threads": threads, "sys_path": sys_path, "preload": tuple(preload),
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

        n_skipped = len(tasks) - len(todo)
        bar = tqdm(total=len(tasks), initial=n_skipped, unit="mesh", file=sys.stderr, disable=not progress,
                   dynamic_ncols=True, desc="batch", smoothing=0.1)
        stats = {"ok": 0, "failed": 0}

        def postfix() -> None:
            bar.set_postfix_str(f"ok={stats['ok']} failed={stats['failed']} skipped={n_skipped} "
                                f"left={len(tasks) - n_skipped - stats['ok'] - stats['failed']}", refresh=False)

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
                         for s in ("ok", "failed", "skipped", "pending", "interrupted")}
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


def available_cores() -> int:
    """CPU cores this process may use (its affinity mask, e.g. a container's limit)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _is_complete(run_dir: Path) -> bool:
    from .pipeline import is_complete

    return is_complete(run_dir)


def _row(task: Task, status: str, *, error: str = "", seconds: Any = "") -> dict:
    return {"input": task.rel, "run": task.name, "status": status, "error": error, "seconds": seconds,
            "input_path": str(task.path), "complete": False, "metrics": {}, "thumbnail": None}


def _attach_results(row: dict, out: Path) -> None:
    run_dir = out / row["run"]
    row["complete"] = _is_complete(run_dir)
    row["metrics"] = flatten_metrics(read_metrics(run_dir))
    row["thumbnail"] = find_thumbnail(run_dir)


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

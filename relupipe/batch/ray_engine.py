"""The Ray batch engine: the same unit of work as Ray tasks."""

from __future__ import annotations


import os
import signal
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

from relupipe.errors import RelupipeError
from relupipe.batch.inputs import Task
from relupipe.batch.local import STARTUP_GRACE_S, _remove_partials, _stage_of
from relupipe.batch.worker import _prepare_worker, available_cores, one_line, process_one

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

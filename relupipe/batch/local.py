"""The local batch engine: a pool of spawn processes that can be killed one by one."""

from __future__ import annotations


import os
import signal
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

from relupipe.batch.inputs import Task
from relupipe.batch.worker import DEFAULT_PRELOAD, _prepare_worker, process_one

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
    """' in stage \'X\'' for the run of ``name`` by ``pid`` (what its partial folder says), else
    where the run was outside its stages (' before its first stage started'), or '' (no pid)."""
    from relupipe.pipeline import outside_stages, stage_of

    if not pid:
        return ""
    partial = Path(out) / f".{name}.partial-{pid}"
    where = stage_of(partial)
    return f" in stage '{where}'" if where else f" {outside_stages(partial)}"


def _remove_partials(out: Path, name: str, pid: int | None = None) -> None:
    import shutil

    pattern = f".{name}.partial-{pid}" if pid else f".{name}.partial-*"
    for p in Path(out).glob(pattern):
        shutil.rmtree(p, ignore_errors=True)

"""Independent pieces of work in forked processes, with the result of doing them in turn.

``workers(requested, n)`` says how many processes a piece of work may use; ``fork_map(fn,
items, requested)`` is ``[fn(x) for x in items]`` computed by that many processes (this one
among them): each result comes back pickled, in order, and an item whose result does not come
back (its process failed, or the result does not pickle) is computed here, so an error is raised
as doing it in turn would raise it. ``fn`` need not pickle (the children are forks).

``batched_svd(S)``: numpy's SVD of a stack of small matrices by blocks of the stack on threads
(it releases the GIL and factors each matrix alone): the same factors to the bit. (Sparse
matrix-vector products split the same way cost more than they saved: at ~0.5 ms a product, a
thread's hand-off on a busy machine took 0.3 ms of CPU.)
"""

from __future__ import annotations

import os
import sys
from typing import Any, Callable


def workers(requested, n_items: int) -> int:
    """Processes for ``n_items`` pieces: ``requested`` ("auto": the cores this process may use),
    at most ``RELUPIPE_WORKERS`` when set (a batch worker sets it to its share of the cores)
    and at most the pieces; 1 where ``os.fork`` is missing, where reads are being checked
    (``RELUPIPE_CHECK_READS``: the check's record lives in this process), or where torch runs
    on several threads here (a forked child's first parallel torch op waits forever on the
    parent's OpenMP pool; one thread in the child would change its sums at round-off)."""
    n = _capped(_cores() if requested == "auto" else int(requested or 1))
    torch = sys.modules.get("torch")
    if (not hasattr(os, "fork") or os.environ.get("RELUPIPE_CHECK_READS") == "1"
            or (torch is not None and torch.get_num_threads() > 1)):
        n = 1
    return max(1, min(n, n_items))


def fork(run: Callable[[], Any], path: str) -> int:
    """Fork a child that pickles ``run()`` into ``path`` and exits (status 0 when it did); the
    child's pid."""
    import pickle

    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    pid = os.fork()
    if pid:
        return pid
    code = 1
    try:
        value = run()
        with open(path + ".part", "wb") as fh:
            pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(path + ".part", path)
        code = 0
    except BaseException:  # noqa: BLE001 - the parent does it again and sees what happens
        code = 1
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # noqa: BLE001
                pass
        os._exit(code)


def wait_any(pids) -> tuple[int, int]:
    """(pid, status) of the first of ``pids`` to end (only these are reaped: other children of
    this process are left to whoever started them)."""
    import time

    delay = 0.001
    while True:
        for pid in pids:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                return pid, status
        time.sleep(delay)
        delay = min(2 * delay, 0.02)


def result(path: str, status: int):
    """(True, value) of a child that exited 0 leaving ``path``; (False, None) otherwise."""
    import pickle

    if not (os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0 and os.path.exists(path)):
        return False, None
    try:
        with open(path, "rb") as fh:
            return True, pickle.load(fh)
    except Exception:  # noqa: BLE001 - done again in the parent
        return False, None


def fork_map(fn: Callable[[Any], Any], items, requested=1) -> list:
    """``[fn(x) for x in items]``, by ``workers(requested, len(items))`` processes: item ``i``
    goes to process ``i % n`` (process 0 is this one)."""
    import shutil
    import tempfile

    items = list(items)
    n = workers(requested, len(items))
    if n <= 1:
        return [fn(x) for x in items]
    tmp = tempfile.mkdtemp(prefix="relupipe-fork-")
    out: list = [None] * len(items)
    running: dict[int, tuple[int, str]] = {}
    try:
        for w in range(1, n):
            path = os.path.join(tmp, f"{w}.pkl")
            pid = fork(lambda w=w: [fn(items[i]) for i in range(w, len(items), n)], path)
            running[pid] = (w, path)
        for i in range(0, len(items), n):
            out[i] = fn(items[i])
        for pid in list(running):
            _, status = os.waitpid(pid, 0)
            w, path = running.pop(pid)
            ok, values = result(path, status)
            idx = range(w, len(items), n)
            if ok and isinstance(values, list) and len(values) == len(idx):
                for i, v in zip(idx, values):
                    out[i] = v
            else:
                for i in idx:
                    out[i] = fn(items[i])
    finally:
        for pid in list(running):
            kill(pid)
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def kill(pid: int) -> None:
    """Stop the child ``pid`` and reap it (nothing when it is already gone)."""
    import signal

    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except OSError:
        pass


_POOL: dict[int, Any] = {}  # pid: thread pool (a forked child makes its own: it has no threads)


def threads() -> int:
    """Threads for one batch: the cores this process may use, at most ``RELUPIPE_WORKERS``."""
    return max(1, _capped(_cores()))


def _cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _capped(n: int) -> int:
    """``n``, at most ``RELUPIPE_WORKERS`` when that is set to a positive count."""
    cap = os.environ.get("RELUPIPE_WORKERS", "").strip()
    return min(n, int(cap)) if cap.isdigit() and int(cap) > 0 else n


def _pool(n: int):
    from concurrent.futures import ThreadPoolExecutor

    pool = _POOL.get(os.getpid())
    if pool is None or pool._max_workers < n:
        pool = _POOL[os.getpid()] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="relupipe-svd")
    return pool


#: matrices per block at least, of a batched SVD split on threads (each takes ~3 us)
MIN_SVD_BATCH = 4_000


def batched_svd(S):
    """``np.linalg.svd(S)`` of a stack of small matrices, by blocks of the stack on ``threads()``
    threads (numpy's SVD releases the GIL and factors each matrix alone): the same factors to
    the bit."""
    import numpy as np

    k = min(threads(), len(S) // MIN_SVD_BATCH)
    if k <= 1:
        return np.linalg.svd(S)
    cuts = [len(S) * i // k for i in range(k + 1)]
    parts = list(_pool(k).map(lambda ab: np.linalg.svd(S[ab[0]:ab[1]]), zip(cuts[:-1], cuts[1:])))
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))

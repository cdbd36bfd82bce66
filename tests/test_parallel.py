"""relupipe.parallel: forked processes with the result of doing the work in turn."""

from __future__ import annotations

import os
import sys

import pytest

from relupipe.parallel import fork_map, workers


@pytest.fixture
def one_torch_thread(monkeypatch, request):
    """No RELUPIPE_WORKERS cap, and torch (when a test before imported it) on one thread: the
    conditions under which work is forked at all."""
    monkeypatch.delenv("RELUPIPE_WORKERS", raising=False)
    monkeypatch.delenv("RELUPIPE_CHECK_READS", raising=False)
    torch = sys.modules.get("torch")
    if torch is not None:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        request.addfinalizer(lambda: torch.set_num_threads(threads))


def test_fork_map_gives_the_results_in_order_from_other_processes(one_torch_thread):
    out = fork_map(lambda x: (x * x, os.getpid()), range(7), 3)
    assert [v for v, _ in out] == [x * x for x in range(7)]
    pids = [p for _, p in out]
    assert pids[0::3] == [os.getpid()] * 3  # item i by process i % 3, process 0 this one
    assert len(set(pids)) == 3
    assert fork_map(lambda x: x + 1, [], 4) == [] and fork_map(lambda x: x + 1, [5], 4) == [6]


def test_fork_map_does_here_what_does_not_come_back(one_torch_thread):
    """A result that does not pickle, or an item that raises, is done again here: the value, or
    the error, as in turn."""
    out = fork_map(lambda x: (lambda: x), range(4), 2)  # lambdas do not pickle
    assert [f() for f in out] == [0, 1, 2, 3]

    def boom(x):
        if x == 3:
            raise ValueError(f"bad item {x}")
        return x

    with pytest.raises(ValueError, match="bad item 3"):
        fork_map(boom, range(4), 2)


def test_workers_caps(one_torch_thread, monkeypatch):
    assert workers(4, 2) == 2 and workers(1, 9) == 1 and workers("auto", 1) == 1
    assert workers("auto", 64) == len(os.sched_getaffinity(0))
    monkeypatch.setenv("RELUPIPE_WORKERS", "1")  # a batch worker's share of the cores
    assert workers(4, 9) == 1
    monkeypatch.setenv("RELUPIPE_WORKERS", "3")
    assert workers(4, 9) == 3
    monkeypatch.setenv("RELUPIPE_CHECK_READS", "1")  # the reads check lives in this process
    assert workers(4, 9) == 1


def test_no_fork_while_torch_runs_on_several_threads(one_torch_thread):
    """A forked child's first parallel torch op would wait forever on the parent's OpenMP pool."""
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert workers(4, 9) == 1
        assert {p for p in fork_map(lambda x: os.getpid(), range(4), 4)} == {os.getpid()}
        torch.set_num_threads(1)
        assert workers(4, 9) == min(4, 9)
    finally:
        torch.set_num_threads(threads)


def test_batched_svd_gives_numpys_factors_to_the_bit(monkeypatch):
    import numpy as np

    import relupipe.parallel as par

    monkeypatch.delenv("RELUPIPE_WORKERS", raising=False)
    monkeypatch.setattr(par, "MIN_SVD_BATCH", 100)
    monkeypatch.setattr(par, "threads", lambda: 3)  # three blocks, whatever the cores
    S = np.random.default_rng(0).normal(size=(1001, 3, 3))
    S[5] = 0.0  # a degenerate one among them
    for a, b in zip(np.linalg.svd(S), par.batched_svd(S)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    small = S[:50]  # under a block: numpy's own call
    assert all(np.array_equal(a, b) for a, b in zip(np.linalg.svd(small), par.batched_svd(small)))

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
  place with ``run.json`` (status complete) last; ``--resume`` does not redo inputs whose
  run folder is complete: their rows keep status ``ok``, with ``reused`` true. Summaries are rewritten atomically after every result (throttled) and at
  the end, also after Ctrl-C (exit code 130) or SIGTERM. ``OUT/.batch.lock`` (flock) keeps
  a second batch out of the same output folder; the kernel drops it if the batch is killed.

Exit code: 0 when every input succeeded (in this batch or, resumed, in an earlier one), 1 otherwise,
130 when interrupted.

Modules: ``inputs`` (the files and their run names), ``worker`` (the unit of work), ``local``
and ``ray_engine`` (the engines), ``report`` (summaries and report.html), ``driver``
(``run_batch``).
"""

from relupipe.batch.driver import BatchResult, run_batch, settings_digest
from relupipe.batch.inputs import DEFAULT_EXTENSIONS, Task, find_inputs, supported_extensions, unique_run_names
from relupipe.batch.report import flatten_metrics, read_metrics, render_report, write_summary
from relupipe.batch.worker import DEFAULT_PRELOAD, available_cores, process_one

__all__ = ["BatchResult", "DEFAULT_EXTENSIONS", "DEFAULT_PRELOAD", "Task", "available_cores", "find_inputs",
           "flatten_metrics", "process_one", "read_metrics", "render_report", "run_batch", "settings_digest",
           "supported_extensions", "unique_run_names", "write_summary"]

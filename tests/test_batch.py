"""relupipe batch: discovery, fault isolation (bad files, crashes, time-outs), summaries,
kill + resume through the real CLI, and the Ray engine on a real local Ray instance."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import ROOT, shared_mesh, shared_mesh_names
from relupipe import batch
import relupipe.batch.driver  # noqa: F401  (batch.driver, batch.worker, batch.ray_engine below)
from relupipe.errors import PipelineError, RelupipeError

STAGES_MODULE = "relupipe_batch_test_stages"
#: What the test pipeline (load, clean, export) imports; workers load it before the clock runs.
LIGHT_PRELOAD = ("numpy", "trimesh", "meshio", "pymeshlab")

STAGES_SOURCE = '''
"""Out-of-tree test stages for the batch tests (loaded as module:Class)."""
import os
import struct
import time
import zlib

from pydantic import Field

from relupipe.stage import Stage, StageConfig


def _png(width, height, rgb):
    raw = b"".join(b"\\x00" + bytes(rgb) * width for _ in range(height))
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    return (b"\\x89PNG\\r\\n\\x1a\\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


class Thumb(Stage):
    """Write a small render.png (stands in for the render stage)."""
    class Config(StageConfig):
        pass

    def run(self, state):
        from relupipe.atomic import atomic_open
        with atomic_open(state.path("render.png"), "wb") as fh:
            fh.write(_png(8, 6, (40, 120, 200)))
        state.metrics["quality"] = {"valid": True, "n_charts": 6, "fidelity": 0.5, "planarity_rms_max": 0.0}
        state.metrics["worker"] = {"omp_threads": os.environ.get("OMP_NUM_THREADS")}


class Crash(Stage):
    """Kill the worker: os._exit(3) when the input's name contains ``when``, a real
    segmentation fault when it contains ``segv_when``."""
    class Config(StageConfig):
        when: str = Field("crash", description="substring of the input file name")
        segv_when: str = Field("segfault", description="substring of the input file name")

    def run(self, state):
        if self.config.when in state.input_path.name:
            os._exit(3)
        if self.config.segv_when in state.input_path.name:
            import ctypes
            print("about to dereference NULL", flush=True)
            ctypes.string_at(0)


class Fold(Stage):
    """Report a polycube that is no embedding when the input's name contains ``when``."""
    class Config(StageConfig):
        when: str = Field("folded", description="substring of the input file name")

    def run(self, state):
        folded = self.config.when in state.input_path.name
        state.metrics["polycube"] = {"embedding": not folded, "flipped": 3 if folded else 0}


class Sleep(Stage):
    """Sleep when the input's name contains ``when`` ('' matches every input)."""
    class Config(StageConfig):
        when: str = Field("slow", description="substring of the input file name")
        seconds: float = Field(60.0, description="how long")

    def run(self, state):
        if self.config.when in state.input_path.name:
            time.sleep(self.config.seconds)
'''


@pytest.fixture(scope="module")
def stages_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch_stages")
    (d / f"{STAGES_MODULE}.py").write_text(STAGES_SOURCE)
    sys.path.insert(0, str(d))
    yield d
    sys.path.remove(str(d))


def write_pipeline(path: Path, sleep_when="slow", sleep_s=60.0, crash_when="crash") -> Path:
    path.write_text(textwrap.dedent(f"""\
        name: batchtest
        stages:
          - type: load
          - type: clean
          - type: export
          - type: {STAGES_MODULE}:Thumb
          - type: {STAGES_MODULE}:Crash
            when: "{crash_when}"
          - type: {STAGES_MODULE}:Sleep
            when: "{sleep_when}"
            seconds: {sleep_s}
        """))
    return path


def add_bad_files(folder: Path) -> None:
    (folder / "empty.stl").write_bytes(b"")
    (folder / "garbage.obj").write_text("this is not an OBJ file\n@@@ 1 2 three\n")
    text = shared_mesh("tet_octopus_low.mesh").read_bytes()
    (folder / "truncated.mesh").write_bytes(text[: len(text) // 3])


def complete_runs(out: Path) -> dict[str, int]:
    """run name -> mtime (ns) of its run.json, for every complete run folder."""
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/run.json")
            if batch.driver._is_complete(p.parent)}


# ---------------------------------------------------------------------------------------
# Pure parts


def test_find_inputs_recursive_unique_names_pattern(tmp_path):
    root = tmp_path / "in"
    for rel in ["a.obj", "b.stl", "sub/a.obj", "sub/deep/c.mesh", "a.PLY", "x.txt", ".hidden.obj",
                ".cache/z.obj", "out/old.obj"]:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("x")
    tasks = batch.find_inputs(root, exclude=root / "out")
    got = {t.rel: t.name for t in tasks}
    assert got == {"a.PLY": "a_ply", "a.obj": "a_obj", "b.stl": "b", "sub/a.obj": "sub__a",
                   "sub/deep/c.mesh": "c"}
    assert all(t.path.is_absolute() for t in tasks)
    assert [t.rel for t in batch.find_inputs(root, "*.obj", exclude=root / "out")] == ["a.obj", "sub/a.obj"]
    assert [t.rel for t in batch.find_inputs(root, "sub/*", exclude=root / "out")] == ["sub/a.obj",
                                                                                     "sub/deep/c.mesh"]
    # names stay unique whatever the clash
    names = batch.unique_run_names(["a.obj", "A.obj", "a_obj.obj", "x/a.obj"])
    assert len({n.lower() for n in names}) == 4
    # the I/O module's list of readable formats is the one used
    assert set(batch.supported_extensions()) >= {".obj", ".ply", ".off", ".stl", ".mesh", ".vtk", ".vtu"}


def test_flatten_metrics_picks_main_keys_defensively():
    metrics = {
        "input": {"vertices": 8, "faces": 12, "file": "x.obj", "closed": True},
        "graphcut": {"fidelity": 0.9, "n_charts": 6, "valid": True, "planarity_rms": [0.1, 0.2],
                     "planarity_rms_max": 0.2, "corner_rule": "x"},
        "polycube": {"area_distortion": 1.01, "angle_distortion": 1.02, "iterations": 3},
        "distortion": {"area": 1.5, "note": "text"},
        "valid": False,
        "timing_s": {"total": 3.0},
        "run": {"seed": 0},
        "weird": [1, 2],
    }
    flat = batch.flatten_metrics(metrics)
    assert flat == {"input.vertices": 8, "input.faces": 12, "graphcut.fidelity": 0.9, "graphcut.n_charts": 6,
                    "graphcut.valid": True, "graphcut.planarity_rms_max": 0.2,
                    "polycube.area_distortion": 1.01, "polycube.angle_distortion": 1.02,
                    "distortion.area": 1.5, "valid": False}
    assert batch.flatten_metrics("not a dict") == {}


def test_ray_missing_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(RelupipeError, match=r"pip install 'relupipe\[ray\]'"):
        batch.ray_engine._import_ray()


def test_bad_pipeline_fails_before_any_mesh(tmp_path, stages_dir):
    (tmp_path / "in").mkdir()
    shutil.copy(shared_mesh("cad_unit_cube.stl"), tmp_path / "in")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nstages:\n  - type: load\n  - type: clena\n")
    with pytest.raises(PipelineError, match="unknown stage type 'clena'; did you mean 'clean'"):
        batch.run_batch(tmp_path / "in", bad, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(RelupipeError, match="no mesh files"):
        batch.run_batch(tmp_path / "in", bad, tmp_path / "out", pattern="*.obj", progress=False)


def _worker_threads(options):
    batch.worker._prepare_worker(options)
    import torch

    return torch.get_num_threads(), os.environ["OMP_NUM_THREADS"]


def test_worker_preparation_sets_torch_threads_in_a_spawned_process():
    import concurrent.futures
    import multiprocessing

    cores = batch.available_cores()
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as ex:
        got = ex.submit(_worker_threads, {"threads": cores + 1, "preload": ("torch",)}).result(timeout=120)
    assert got == (cores + 1, str(cores + 1))


def test_resume_with_other_options_warns_and_keeps_complete_runs(tmp_path, stages_dir, capsys):
    (tmp_path / "in").mkdir()
    shutil.copy(shared_mesh("cad_unit_cube.stl"), tmp_path / "in")
    pipeline, out = write_pipeline(tmp_path / "p.yaml"), tmp_path / "out"
    first = batch.run_batch(tmp_path / "in", pipeline, out, progress=False, preload=())
    assert first.exit_code == 0 and first.rows[0]["status"] == "ok" and first.rows[0]["reused"] is False
    again = batch.run_batch(tmp_path / "in", pipeline, out, resume=True, progress=False, preload=())
    # the finished mesh keeps its status ok, marked reused, in summary.json / summary.csv / report.html
    assert again.rows[0]["status"] == "ok" and again.rows[0]["reused"] is True and "warning" not in capsys.readouterr().err
    assert again.counts["ok"] == 1 and again.counts["reused"] == 1
    assert again.rows[0]["seconds"] == first.rows[0]["seconds"]  # the earlier run's time
    with open(out / "summary.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert [(r["run"], r["status"], r["reused"]) for r in csv_rows] == [("cad_unit_cube", "ok", "True")]
    assert json.loads((out / "summary.json").read_text())["counts"]["reused"] == 1
    report = (out / "report.html").read_text()
    assert ">reused</th>" in report and '<td class="x yes"' in report and "skipped" not in report
    other = batch.run_batch(tmp_path / "in", pipeline, out, resume=True, progress=False, preload=(),
                            sets=[("clean.orient", False)])
    assert other.rows[0]["status"] == "ok" and other.rows[0]["reused"] and other.exit_code == 0
    assert "resuming with another pipeline or other options" in capsys.readouterr().err


def test_max_faces_fails_the_mesh_over_the_limit_and_the_others_go_on(tmp_path, stages_dir):
    import trimesh

    (tmp_path / "in").mkdir()
    shutil.copy(ROOT / "samples" / "lblock.obj", tmp_path / "in")  # 1,792 faces
    trimesh.creation.icosphere(subdivisions=5).export(tmp_path / "in" / "big.obj")  # 20,480 faces
    result = batch.run_batch(tmp_path / "in", write_pipeline(tmp_path / "p.yaml"), tmp_path / "out",
                             workers=1, progress=False, preload=(), max_faces=5000)
    rows = {r["run"]: r for r in result.rows}
    assert rows["lblock"]["status"] == "ok"
    assert rows["big"]["status"] == "failed" and "20,480 faces" in rows["big"]["error"]
    assert "--max-faces" in rows["big"]["error"] and result.exit_code == 1


def test_two_batches_never_share_an_output_folder(tmp_path, stages_dir):
    import fcntl

    (tmp_path / "in").mkdir()
    shutil.copy(shared_mesh("cad_unit_cube.stl"), tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".batch.lock", "a+") as fh:  # another batch holds the folder
        fh.write("4242")
        fh.flush()
        fcntl.flock(fh, fcntl.LOCK_EX)
        with pytest.raises(RelupipeError, match=r"another batch \(pid 4242\) is writing to this output folder"):
            batch.run_batch(tmp_path / "in", write_pipeline(tmp_path / "p.yaml"), out, progress=False)
    assert list(out.iterdir()) == [out / ".batch.lock"]


# ---------------------------------------------------------------------------------------
# The real thing: every shared mesh, three bad files, a crash and a time-out


def test_batch_shared_meshes_with_bad_files_crash_and_timeout(tmp_path, shared_meshes_dir, stages_dir):
    src = tmp_path / "in"
    (src / "more").mkdir(parents=True)
    real = shared_mesh_names()
    assert len(real) >= 10
    for name in real:
        shutil.copy(shared_meshes_dir / name, src / name)
    add_bad_files(src)
    cube = shared_meshes_dir / "cad_unit_cube.stl"
    shutil.copy(cube, src / "more" / "cad_unit_cube.stl")  # same stem in a subfolder
    shutil.copy(cube, src / "more" / "crash_me.stl")  # the worker dies (os._exit(3))
    shutil.copy(cube, src / "more" / "segfault.stl")  # the worker dies (SIGSEGV)
    shutil.copy(cube, src / "0_slow_one.stl")  # sleeps 60 s, killed after --timeout (sorted first)
    shutil.copy(cube, src / "odd <name> & co.stl")  # HTML escaping
    out = tmp_path / "out"
    pipeline = write_pipeline(tmp_path / "p.yaml")

    result = batch.run_batch(src, pipeline, out, workers=2, timeout=30, progress=False, preload=LIGHT_PRELOAD)
    rows = {r["input"]: r for r in result.rows}
    n_inputs = len(real) + 3 + 5
    assert len(rows) == n_inputs and result.exit_code == 1

    for name in real + ["more/cad_unit_cube.stl", "odd <name> & co.stl"]:
        r = rows[name]
        assert r["status"] == "ok", (name, r["error"])
        run_dir = out / r["run"]
        assert batch.driver._is_complete(run_dir) and (run_dir / "surface.ply").stat().st_size > 0
        assert r["metrics"]["input.faces"] > 0 and r["metrics"]["quality.valid"] is True
        assert r["thumbnail"] == "render.png"
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["worker"]["omp_threads"] == str(max(1, batch.available_cores() // 2))  # cores / workers
    assert rows["more/cad_unit_cube.stl"]["run"] == "more__cad_unit_cube"
    assert rows["cad_unit_cube.stl"]["run"] == "cad_unit_cube"

    expect = {
        "empty.stl": "empty",
        "garbage.obj": "garbage.obj",
        "truncated.mesh": "truncated.mesh",
        "more/crash_me.stl": r"worker crashed \(exit code 3\)",
        "more/segfault.stl": r"worker crashed \(exit code -11, killed by SIGSEGV\)",
        "0_slow_one.stl": r"timed out after 30 s in stage '[\w.]+:Sleep' \(worker killed\)",
    }
    import re

    for name, pattern in expect.items():
        r = rows[name]
        assert r["status"] == "failed" and re.search(pattern, r["error"]), (name, r["error"])
        assert "\n" not in r["error"] and not (out / r["run"]).exists()
    assert "stage 'load'" in rows["garbage.obj"]["error"] and "stage 'load'" in rows["truncated.mesh"]["error"]
    assert not list(out.glob(".*partial*")), "killed workers' partial folders are cleaned up"
    # each failure's log: the worker's own output (C level included) and the error
    segv_log = (out / rows["more/segfault.stl"]["log"]).read_text()
    assert "about to dereference NULL" in segv_log and "Segmentation fault" in segv_log
    assert "cannot read MESH file" in (out / rows["truncated.mesh"]["log"]).read_text()
    assert "log" not in rows["cad_unit_cube.stl"]  # quiet successes leave no log

    # summary.csv / summary.json: one row per input
    with open(out / "summary.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == n_inputs
    assert {"input", "run", "status", "error", "seconds", "input.faces", "quality.fidelity"} <= set(table[0])
    by_input = {t["input"]: t for t in table}
    assert by_input["more/crash_me.stl"]["status"] == "failed"
    assert int(by_input["cad_fandisk.obj"]["input.faces"]) == 12946  # MANIFEST: 12946 faces
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["ok"] == len(real) + 2 and summary["counts"]["failed"] == 6
    assert len(summary["rows"]) == n_inputs and summary["interrupted"] is False

    # report.html: escaped text, relative thumbnail links that resolve from the output folder
    page = (out / "report.html").read_text()
    assert "odd &lt;name&gt; &amp; co.stl" in page and "<name>" not in page
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert len(srcs) == len(real) + 2
    from urllib.parse import unquote

    for s in srcs:
        assert not s.startswith(("/", "file:")) and (out / unquote(s.replace("&amp;", "&"))).is_file()


# ---------------------------------------------------------------------------------------
# Kill midway (SIGKILL, then SIGINT) and resume, through the real CLI


def _default_sigint() -> None:
    # as a terminal's foreground job: a suite started in the background (nohup, `&`) hands its
    # children SIGINT ignored, and the batch rightly keeps an ignored SIGINT ignored
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_cli(args, env):
    return subprocess.Popen([sys.executable, "-m", "relupipe.cli", "batch", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)


def _wait_for_new_result(out: Path, known: set[str], proc, limit=60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit:
        if set(complete_runs(out)) - known:
            return
        if proc.poll() is not None:
            pytest.fail(f"batch ended early: {proc.communicate()}")
        time.sleep(0.05)
    pytest.fail("no result landed")


def test_cli_killed_midway_then_resume_completes_without_redoing(tmp_path, stages_dir):
    src = tmp_path / "in"
    src.mkdir()
    names = ["cad_unit_cube.stl", "cad_7_8ths_cube.stl", "cad_nop_7-connected.stl",
             "cad_nop_cuboid_tray_with_step.stl", "org_decimated_knight.off", "tet_octopus_low.mesh"]
    for n in names:
        shutil.copy(shared_mesh(n), src / n)
    out = tmp_path / "out"
    pipeline = write_pipeline(tmp_path / "p.yaml", sleep_when="", sleep_s=0.5)  # every mesh takes a while
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(stages_dir), str(ROOT),
                                                         os.environ.get("PYTHONPATH", "")])}
    args = [str(src), "--pipeline", str(pipeline), "--out", str(out), "--workers", "1", "-q",
            "--preload", ",".join(LIGHT_PRELOAD)]

    # 1. SIGKILL the whole process group (batch and its worker) after the first result
    p = _start_cli(args, env)
    _wait_for_new_result(out, set(), p)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    first = complete_runs(out)
    assert 1 <= len(first) < len(names)

    # 2. resume, then Ctrl-C (SIGINT to the group, as a terminal does) after one new result
    p = _start_cli(args + ["--resume"], env)
    _wait_for_new_result(out, set(first), p)
    os.killpg(p.pid, signal.SIGINT)
    stdout, stderr = p.communicate(timeout=30)
    assert p.returncode == 130, stderr
    assert "interrupted" in stdout
    second = complete_runs(out)
    assert all(second[k] == v for k, v in first.items()), "finished meshes were redone"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and len(summary["rows"]) == len(names)
    statuses = {r["run"]: r["status"] for r in summary["rows"]}
    assert all(statuses[k] == "ok" for k in first)
    assert {r["run"] for r in summary["rows"] if r["reused"]} == set(first)
    assert any(s in ("pending", "interrupted") for s in statuses.values())

    # 3. resume to the end
    p = _start_cli(args + ["--resume"], env)
    stdout, stderr = p.communicate(timeout=90)
    assert p.returncode == 0, stderr
    final = complete_runs(out)
    assert set(final) == {Path(n).stem for n in names}
    assert all(final[k] == v for k, v in second.items()), "finished meshes were redone"
    assert "warning" not in stderr  # same pipeline and options as before
    summary = json.loads((out / "summary.json").read_text())
    assert {r["run"] for r in summary["rows"] if r["status"] == "ok"} == set(final)
    assert {r["run"] for r in summary["rows"] if r["reused"]} == set(second)
    assert not list(out.glob(".*partial*"))


# ---------------------------------------------------------------------------------------
# Ray: the same process_one as Ray tasks, on a real local Ray instance


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    import logging

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
             object_store_memory=100 * 1024 ** 2)
    yield ray
    ray.shutdown()


def _strip_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "timing_s"}


def test_ray_engine_matches_local(tmp_path, stages_dir, local_ray):
    src = tmp_path / "in"
    src.mkdir()
    for n in ["cad_unit_cube.stl", "org_decimated_knight.off", "tet_octopus_low.mesh", "hex_block_out.mesh"]:
        shutil.copy(shared_mesh(n), src / n)
    (src / "garbage.obj").write_text("not a mesh\n")
    shutil.copy(src / "cad_unit_cube.stl", src / "crash_me.stl")
    pipeline = write_pipeline(tmp_path / "p.yaml")
    local = batch.run_batch(src, pipeline, tmp_path / "local", workers=2, progress=False, preload=LIGHT_PRELOAD)
    remote = batch.run_batch(src, pipeline, tmp_path / "ray", engine="ray", progress=False, preload=LIGHT_PRELOAD)
    assert local_ray.is_initialized(), "a Ray the caller started is left running"
    assert [r["input"] for r in local.rows] == [r["input"] for r in remote.rows]
    for a, b in zip(local.rows, remote.rows):
        assert (a["run"], a["status"]) == (b["run"], b["status"]), (a, b)
        if a["status"] == "ok":
            ra, rb = tmp_path / "local" / a["run"], tmp_path / "ray" / b["run"]
            assert (ra / "surface.ply").read_bytes() == (rb / "surface.ply").read_bytes()
            ma = json.loads((ra / "metrics.json").read_text())
            mb = json.loads((rb / "metrics.json").read_text())
            assert _strip_timing(ma) == _strip_timing(mb)
            assert a["metrics"] == b["metrics"] and a["thumbnail"] == b["thumbnail"] == "render.png"
    rows = {r["input"]: r for r in remote.rows}
    assert rows["garbage.obj"]["error"] == {r["input"]: r for r in local.rows}["garbage.obj"]["error"]
    assert rows["crash_me.stl"]["error"].startswith("worker crashed")
    assert remote.exit_code == local.exit_code == 1
    summary = json.loads((tmp_path / "ray" / "summary.json").read_text())
    assert summary["engine"] == "ray" and summary["counts"] == {**summary["counts"], "ok": 4, "failed": 2}

    # a time-out cancels the Ray task (its clock starts when the task starts, not when queued)
    slow = tmp_path / "slow"
    slow.mkdir()
    shutil.copy(src / "cad_unit_cube.stl", slow / "slow_one.stl")
    shutil.copy(src / "cad_unit_cube.stl", slow / "quick.stl")
    result = batch.run_batch(slow, pipeline, tmp_path / "ray_slow", engine="ray", timeout=3, progress=False,
                             preload=LIGHT_PRELOAD)
    rows = {r["input"]: r for r in result.rows}
    assert rows["quick.stl"]["status"] == "ok"
    assert rows["slow_one.stl"]["status"] == "failed"
    assert rows["slow_one.stl"]["error"] == f"timed out after 3 s in stage '{STAGES_MODULE}:Sleep' (Ray task cancelled)"
    assert not list((tmp_path / "ray_slow").glob(".*partial*"))


def test_a_batch_names_the_results_whose_map_is_not_usable(tmp_path, stages_dir):
    """A valid labeling whose polycube folds is not usable: the batch's warning names it, as a
    run's last line does."""
    src = tmp_path / "in"
    src.mkdir()
    for n in ("box.stl", "box_folded.stl"):
        shutil.copy(shared_mesh("cad_unit_cube.stl"), src / n)
    pipeline = tmp_path / "p.yaml"
    pipeline.write_text(f"name: b\nstages:\n  - type: load\n  - type: export\n  - type: {STAGES_MODULE}:Fold\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(stages_dir), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "relupipe.cli", "batch", str(src), "--pipeline", str(pipeline),
                        "--out", str(tmp_path / "out"), "--workers", "1", "-q"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip().splitlines()[-1] == ("warning: 1 result's map is not usable (polycube.embedding false "
                                                 "or hexmesh.inverted > 0 in metrics.json): box_folded")
    assert r.stdout.startswith("2 ok, 0 failed;")

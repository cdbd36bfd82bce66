"""Hostile and unlucky inputs (issue #19): nothing outside --out is touched, names from data
stay single path components, hostile YAML is cheap, leftovers of killed runs are tidied."""

from __future__ import annotations

import json
import os
import stat
import textwrap
import time
from pathlib import Path

import pytest

from relupipe.errors import PipelineError, StageError
from relupipe.pipeline import parse_spec, run

PLUGIN = '''
from relupipe.atomic import write_text
from relupipe.stage import Stage, StageConfig


class Note(Stage):
    """Write a file."""
    writes = ("files",)

    class Config(StageConfig):
        file: str = "note.txt"
        text: str = "x"

    def run(self, state):
        write_text(state.path(self.config.file), self.config.text)


class Sneaky(Stage):
    """Build a path by hand (not through a validated option)."""

    def run(self, state):
        write_text(state.path("../sneaky.txt"), "x")
'''


@pytest.fixture
def plug(tmp_path, monkeypatch):
    (tmp_path / "rp_safeplug.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "rp_safeplug"


def spec(text):
    return textwrap.dedent(text).strip() + "\n"


def parse(*args, **kwargs):
    """parse_spec without the reads-before-writes problems of these deliberately partial
    pipelines (checked in test_contracts.py)."""
    pipeline, problems = parse_spec(*args, **kwargs)
    return pipeline, [p for p in problems if "no earlier stage writes" not in str(p)]


# --- 1. the run folder's name ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["../victim", "/ABS/victim", "..", ".", "a/b", "bad\x00name", "two\nlines",
                                  ".hidden", "x" * 300])
def test_pipeline_name_that_would_leave_out_is_a_validation_error(plug, tmp_path, name):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep")
    name = name.replace("/ABS", str(tmp_path))
    text = f"description: d\nname: {json.dumps(name)}\nstages:\n  - type: {plug}:Note\n"
    p, problems = parse(text, "n.yaml")
    assert problems and problems[0].line == 2 and problems[0].field == "name", problems
    out = tmp_path / "out"
    out.mkdir()
    run_dir = run(p, out)  # a caller that ignores the problems still stays inside OUT
    assert run_dir.parent == out
    assert (victim / "precious.txt").read_text() == "keep"
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted(["victim", "out", "rp_safeplug.py"])


def test_run_refuses_an_unsafe_run_name_even_when_not_validated(plug, tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep")
    p, _ = parse_spec(f"name: ok\nstages:\n  - type: {plug}:Note\n", "n.yaml")
    p.name = "../victim"
    out = tmp_path / "out"
    with pytest.raises(PipelineError, match="path separator"):
        run(p, out)
    assert (victim / "precious.txt").read_text() == "keep"


@pytest.mark.parametrize("stem_file, expected", [("...obj", "__"), (".hidden.obj", "_hidden"),
                                                  ("a\nb.obj", "a_b"), (".obj", "_obj")])
def test_input_stem_becomes_a_safe_run_folder(plug, tmp_path, stem_file, expected):
    p, problems = parse(f"name: n\nstages:\n  - type: {plug}:Note\n", "n.yaml",
                             variables={"input": str(tmp_path / stem_file)})
    assert not problems and p.run_name == expected
    run_dir = run(p, tmp_path / "out")
    assert run_dir == tmp_path / "out" / expected and (run_dir / "note.txt").exists()


def test_empty_input_variable_falls_back_to_the_checked_name(plug, tmp_path):
    _, problems = parse(f"name: ../up\nstages:\n  - type: {plug}:Note\n", "n.yaml", variables={"input": ""})
    assert problems and "path separator" in str(problems[0]) and problems[0].line == 1


def test_out_symlink_and_file_targets_are_refused(plug, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.txt").write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(outside, out / "n")
    p, _ = parse_spec(f"name: n\nstages:\n  - type: {plug}:Note\n", "n.yaml")
    with pytest.raises(PipelineError, match="symbolic link"):
        run(p, out)
    assert (outside / "precious.txt").read_text() == "keep" and (out / "n").is_symlink()
    # --out itself a file
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(PipelineError, match="not a folder"):
        run(p, f)
    assert f.read_text() == "x"


# --- 2. file names in stage options ----------------------------------------------------------


@pytest.mark.parametrize("option, value, why", [
    ("filename", "../evil.ply", "path separator"), ("filename", "/tmp/evil.ply", "path separator"),
    ("filename", "evil.exe", "must end with"), ("labels_file", "../labels.txt", "path separator"),
    ("input_labels_file", "..", "not a file name"), ("input_filename", "x/../../y.ply", "path separator"),
    ("labels_file", "run.json", "reserved"), ("filename", "", "file name is empty"),
])
def test_export_file_names_are_single_safe_names(option, value, why):
    lblock = Path(__file__).resolve().parents[1] / "samples" / "lblock.obj"  # validate checks it exists
    text = f"name: n\nstages:\n  - type: load\n    path: {lblock}\n  - type: export\n    {option}: {json.dumps(value)}\n"
    _, problems = parse(text, "e.yaml")
    assert len(problems) == 1 and problems[0].line == 6 and why in str(problems[0]), problems
    _, problems = parse("name: n\nstages:\n  - type: export\n", "e.yaml", overrides=[(f"export.{option}", value)])
    assert len(problems) == 1 and why in str(problems[0]), problems


@pytest.mark.parametrize("stage, option, value", [("polycube", "filename", "../p.obj"),
                                                   ("polycube", "filename", "p.xyz"),  # .ply is written since #20
                                                   ("render", "labels_file", "/tmp/r.png"),
                                                   ("render", "polycube_file", "r.jpg")])
def test_other_writers_file_names(stage, option, value):
    _, problems = parse(f"name: n\nstages:\n  - type: {stage}\n    {option}: {json.dumps(value)}\n", "w.yaml")
    assert len(problems) == 1 and problems[0].line == 4, problems


def test_every_file_name_option_is_a_checked_name():
    """Every stage option naming an output file (``filename``, ``*_file``, ``*_filename``) is refused at
    validate time when it would leave the run folder (typed ``OutputName``)."""
    from relupipe import registry

    checked = []
    for name in registry.names("stage"):
        config = registry.resolve(name, "stage").Config
        for option in config.model_fields:
            if option == "filename" or option.endswith(("_file", "_filename")):
                _, problems = parse(f"name: n\nstages:\n  - type: {name}\n    {option}: ../evil.vtk\n", "w.yaml")
                assert any(p.field == option and "path separator" in str(p) for p in problems), (name, option)
                checked.append(f"{name}.{option}")
    assert {"volume_map.filename", "hexmesh.filename", "export.filename"} <= set(checked)


def test_state_path_refuses_a_way_out(plug, tmp_path):
    p, problems = parse(f"name: n\nstages:\n  - type: {plug}:Sneaky\n", "s.yaml")
    assert not problems
    with pytest.raises(StageError, match="refusing to write"):
        run(p, tmp_path / "out")
    assert not (tmp_path / "sneaky.txt").exists() and not (tmp_path / "out" / "sneaky.txt").exists()


# --- 3. hostile YAML is cheap ----------------------------------------------------------------


def billion_laughs(levels: int = 9) -> str:
    lines = ["name: bomb", "vars:", '  a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    prev = "a"
    for c in "bcdefghijk"[:levels - 1]:
        lines.append(f"  {c}: &{c} [" + ",".join([f"*{prev}"] * 9) + "]")
        prev = c
    lines += ["stages:", "  - type: clean", f"    name: ${{{prev}}}"]
    return "\n".join(lines) + "\n"


def test_alias_bomb_is_refused_before_it_expands(monkeypatch):
    import yaml

    text = billion_laughs()
    assert len(text) < 500
    monkeypatch.setattr(yaml, "load", lambda *a, **k: pytest.fail("the bomb reached the constructor"))
    with pytest.raises(PipelineError, match="alias bomb") as err:
        parse_spec(text, "bomb.yaml")
    assert err.value.line == 7  # the alias that crossed the budget


def test_alias_bomb_in_a_set_value_and_in_variables():
    from relupipe.pipeline import parse_value

    with pytest.raises(PipelineError, match="too large"):
        parse_value("{a: &a [1,1,1,1,1,1,1,1,1,1], b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a,*a], "
                    "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b,*b], d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c,*c], "
                    "e: [*d,*d,*d,*d,*d,*d,*d,*d,*d,*d]}")
    # no alias at all: a modest list used by many stages
    v = "[" + ",".join(["1"] * 1000) + "]"
    stages = "".join(f"  - type: clean\n    name: c{i}\n    x: ${{v}}\n" for i in range(50))
    _, problems = parse(f"vars:\n  v: {v}\nstages:\n{stages}", "v.yaml")
    assert any("variables expand past" in str(p) for p in problems)


@pytest.mark.parametrize("text, why", [
    ("vars:\n  a: &a [*a]\nstages:\n  - type: clean\n", "recursive"),
    ("vars: &m\n  self: *m\nstages:\n  - type: clean\n", "recursive"),
    ("stages:\n  - type: clean\n    x: " + "[" * 2000 + "]" * 2000 + "\n", "nest"),
    ("stages:\n" + "".join("  " * (i + 1) + f"- k{i}:\n" for i in range(100)), "nested deeper"),
    ("vars:\n  ? [1, 2]\n  : 3\nstages:\n  - type: clean\n", "plain value"),
    ("stages:\n" + "  - type: clean\n" * 11000, "too large"),
    ("stages:\n" + "  - type: clean\n" * 1001, "more than 1000 stages"),
])
def test_hostile_yaml_shapes_are_one_line_errors(text, why):
    with pytest.raises(PipelineError, match=why) as err:
        parse_spec(text, "h.yaml")
    assert err.value.line is not None


# --- 8. what killed runs leave behind ----------------------------------------------------------


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid  # reaped: no process has it (until the system reuses it)


def test_stale_partial_folders_of_this_name_are_removed(plug, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = _dead_pid()
    stale = out / f".n.partial-{dead}"
    stale.mkdir()
    (stale / "big.bin").write_bytes(b"x" * 1000)
    alive = out / f".n.partial-{os.getppid()}"  # a live process's (say, a run in progress)
    alive.mkdir()
    other = out / f".other.partial-{dead}"  # another run name's: not ours to judge
    other.mkdir()
    p, _ = parse_spec(f"name: n\nstages:\n  - type: {plug}:Note\n", "n.yaml")
    run(p, out)
    assert not stale.exists() and alive.exists() and other.exists()
    assert (out / "n" / "note.txt").exists()


def test_a_displaced_result_is_restored_when_the_run_folder_is_missing(plug, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = _dead_pid()
    old = out / f".n.old-{dead}"  # killed between the swap's two renames
    old.mkdir()
    (old / "note.txt").write_text("earlier")
    (old / "run.json").write_text('{"status": "complete"}')
    p, _ = parse_spec(f"name: n\nstages:\n  - type: {plug}:Note\n  - type: {plug}:Sneaky\n", "n.yaml")
    with pytest.raises(StageError):
        run(p, out)  # fails: the restored earlier result must stay
    assert (out / "n" / "note.txt").read_text() == "earlier" and not old.exists()
    assert sorted(x.name for x in out.iterdir()) == ["n"]


def test_a_plain_file_at_the_run_folder_is_refused_not_moved(plug, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "n").write_text("my notes")
    p, _ = parse_spec(f"name: n\nstages:\n  - type: {plug}:Note\n", "n.yaml")
    with pytest.raises(PipelineError, match="not a run folder"):
        run(p, out)
    assert (out / "n").read_text() == "my notes" and sorted(x.name for x in out.iterdir()) == ["n"]


# --- 9. file modes ---------------------------------------------------------------------------


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_output_files_follow_the_umask(plug, tmp_path, mask):
    from relupipe.atomic import atomic_path, write_text

    old = os.umask(mask)
    try:
        p, _ = parse_spec(f"name: n\nstages:\n  - type: {plug}:Note\n", "n.yaml")
        run_dir = run(p, tmp_path / "out")
        with atomic_path(tmp_path / "pic.png") as tmp:
            tmp.write_bytes(b"png")
        write_text(tmp_path / "t.txt", "x")
    finally:
        os.umask(old)
    want = 0o666 & ~mask
    for f in (run_dir / "note.txt", run_dir / "metrics.json", run_dir / "run.json", tmp_path / "pic.png",
              tmp_path / "t.txt"):
        assert stat.S_IMODE(f.stat().st_mode) == want, f


# --- 7. plugins by module:Class --------------------------------------------------------------


@pytest.mark.parametrize("type_, why", [
    (".stage:Stage", "relative module name"), (":Stage", "empty module name"), ("relupipe.stage:", "not a class name"),
    ("a..b:C", "not a dotted module name"), ("relupipe.stage:Stage", "abstract Stage"),
    ("relupipe.stage:StageConfig", "not a relupipe Stage"), ("this:s", "standard-library module"),
])
def test_bad_module_class_types_are_clean_errors_with_their_line(type_, why, capsys):
    _, problems = parse(f"name: n\nstages:\n  - type: clean\n  - type: {json.dumps(type_)}\n", "t.yaml")
    assert len(problems) == 1 and problems[0].line == 4 and why in str(problems[0]), problems
    assert "Zen of Python" not in capsys.readouterr().out  # nothing was imported to find out


def test_abstract_loss_and_initializer_are_refused():
    from relupipe import registry

    with pytest.raises(PipelineError, match="abstract Loss"):
        registry.resolve("relupipe.loss:Loss", "loss")
    with pytest.raises(PipelineError, match="abstract Initializer"):
        registry.resolve("relupipe.initializer:Initializer", "initializer")


def test_modules_in_the_working_directory_need_plugin_path(tmp_path):
    import subprocess
    import sys

    (tmp_path / "rp_cwd_evil.py").write_text(
        "print('EVIL RAN')\nfrom relupipe.stage import Stage\nclass S(Stage):\n    def run(self, state): pass\n")
    (tmp_path / "p.yaml").write_text("stages:\n  - type: rp_cwd_evil:S\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RELUPIPE_PLUGIN_PATH")}
    cmd = [sys.executable, "-m", "relupipe.cli"]
    r = subprocess.run(cmd + ["validate", "p.yaml"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 1 and "EVIL RAN" not in r.stdout and "--plugin-path ." in r.stderr, r
    r = subprocess.run(cmd + ["--plugin-path", ".", "validate", "p.yaml"], cwd=tmp_path, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0 and "EVIL RAN" in r.stdout and "p.yaml: ok" in r.stdout, r


# --- 10. odd inputs fail at the right place, in one line -------------------------------------


def test_degenerate_only_mesh_fails_in_clean(tmp_path):
    from relupipe.mesh.io import read_mesh
    from relupipe.pipeline import run_stages, stage_entries
    from relupipe.state import State

    f = tmp_path / "degen.obj"
    f.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 0 0\nf 1 2 3\nf 1 4 2\n")
    entries, problems = stage_entries([{"type": "clean"}, {"type": "subdivide"}])
    assert not problems
    mesh = read_mesh(f)
    state = State(out_dir=tmp_path, mesh=mesh.copy(), input_mesh=mesh)
    with pytest.raises(StageError, match="no faces left after clean") as err:
        run_stages(entries, state)
    assert err.value.stage == "clean"


@pytest.mark.parametrize("ext", [".mesh", ".vtk"])
def test_random_bytes_in_text_formats_are_one_line_mesh_errors(tmp_path, ext):
    from relupipe.errors import MeshError
    from relupipe.mesh.io import read_mesh

    f = tmp_path / f"junk{ext}"
    f.write_bytes(bytes([0x87, 0xf1, 0xff, 0x00, 0x9c]) * 400)
    with pytest.raises(MeshError, match="not text") as err:
        read_mesh(f)
    assert "UnicodeDecodeError" not in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("key, value", [("optimize.iterations", "1e23"), ("optimize.iterations", "1.0e+23"),
                                        ("optimize.iterations", "1000000000000"),
                                        ("polycube.max_iterations", "1000000000"), ("graphcut.n_iter", "1000000000"),
                                        ("optimize.min_iterations", "100000000000")])
def test_iteration_counts_are_bounded(key, value):
    from relupipe.pipeline import parse_value

    stage, option = key.split(".")
    _, problems = parse(f"name: n\nstages:\n  - type: {stage}\n", "i.yaml",
                             overrides=[(key, parse_value(value))])  # as --set reads it
    assert len(problems) == 1 and problems[0].field == option, problems


# --- 5. an open surface runs to the end ------------------------------------------------------


def test_polycube_solve_of_a_patch_in_one_chart_is_not_singular():
    import numpy as np

    from relupipe.polycube.deform import polycube_deform
    from relupipe.mesh import Mesh

    square = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))
    V, info = polycube_deform(square, np.array([4, 4]))  # one +Z chart: z has one unknown and no energy
    assert np.allclose(V[:, 2], 0) and np.allclose(V[:, :2], square.vertices[:, :2], atol=1e-6)
    assert info["flipped"] == 0 and info["degenerate"] == 0


def test_open_square_runs_to_the_end_with_the_warning(tmp_path):
    from click.testing import CliRunner

    from relupipe.cli import main

    (tmp_path / "square.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    (tmp_path / "p.yaml").write_text("stages:\n  - type: load\n  - type: clean\n  - type: graphcut\n"
                                     "  - type: boundaries\n  - type: charts\n  - type: polycube\n  - type: export\n")
    r = CliRunner().invoke(main, ["run", str(tmp_path / "p.yaml"), "--input", str(tmp_path / "square.obj"),
                                  "--out", str(tmp_path / "runs"), "-q"])
    assert r.exit_code == 0, r.output
    assert "warning: square: the result is not valid" in r.stderr
    assert (tmp_path / "runs" / "square" / "polycube.obj").exists()


# --- 6. the files of a run agree with each other ---------------------------------------------

CONSISTENCY_PLUGIN = '''
import numpy as np
from relupipe.atomic import write_lines
from relupipe.mesh.io import write_mesh
from relupipe.stage import Stage, StageConfig


class FlipOne(Stage):
    """Change one face label (as a repair stage does after the cut)."""
    reads = ("labels",)
    writes = ("labels",)

    def run(self, state):
        labels = np.asarray(state.labels).copy()
        labels[0] = (labels[0] + 2) % 6
        state.labels = labels


class Liar(Stage):
    """Write a labels file one line short of its mesh."""
    reads = ("mesh",)
    writes = ("files",)

    def run(self, state):
        write_mesh(state.mesh, state.path("part.ply"))
        write_lines(state.path("part_labels.txt"), np.zeros(state.mesh.n_faces - 1, dtype=int))
'''


@pytest.fixture
def cplug(tmp_path, monkeypatch):
    (tmp_path / "rp_consistency.py").write_text(CONSISTENCY_PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "rp_consistency"


def _ply_faces(path):
    for line in path.read_bytes().split(b"end_header")[0].decode().splitlines():
        if line.startswith("element face"):
            return int(line.split()[2])


def test_charts_after_changed_labels_rewrites_cut_labels_with_cut_ply(cplug, tmp_path):
    text = spec(f"""
        name: s
        stages:
          - type: icosphere
            vertices: 162
          - type: coordinate_field
          - type: boundaries
          - type: {cplug}:FlipOne
          - type: charts
    """)
    p, problems = parse(text, "c.yaml")
    assert not problems
    run_dir = run(p, tmp_path / "out")
    lines = (run_dir / "cut_labels.txt").read_text().count("\n")
    assert lines == _ply_faces(run_dir / "cut.ply")


def test_inconsistent_files_fail_the_run_before_the_swap(cplug, tmp_path):
    from relupipe.outputs import count_faces, count_lines

    out = tmp_path / "out"
    good, _ = parse_spec("name: s\nstages:\n  - type: icosphere\n    vertices: 12\n", "g.yaml")
    run(good, out)
    bad, _ = parse_spec(f"name: s\nstages:\n  - type: icosphere\n    vertices: 12\n  - type: {cplug}:Liar\n", "b.yaml")
    with pytest.raises(StageError, match="part_labels.txt has 19 lines for the 20 faces of part.ply") as err:
        run(bad, out)
    assert err.value.field == "part_labels.txt"
    assert sorted(x.name for x in (out / "s").iterdir()) == ["metrics.json", "run.json"]  # the earlier result
    assert count_faces(out / "s" / "metrics.json") is None and count_lines(out / "s" / "run.json") >= 1


def test_input_labels_are_validated_and_reported(tmp_path):
    from pathlib import Path

    lblock = Path(__file__).resolve().parents[1] / "samples" / "lblock.obj"
    text = spec(f"""
        name: s
        stages:
          - type: load
            path: {lblock}
          - type: subdivide
            method: midpoint
          - type: graphcut
          - type: export
    """)
    p, problems = parse(text, "i.yaml")
    assert not problems
    run_dir = run(p, tmp_path / "out")
    exp = json.loads((run_dir / "metrics.json").read_text())["export"]
    assert exp["input_labels_file"] == "input_labels.txt"
    assert isinstance(exp["input_valid"], bool) and exp["input_n_charts"] >= 1
    assert exp["input_valid"] == (exp["input_invalid_charts"] + exp["input_invalid_boundaries"]
                                  + exp["input_invalid_corners"] == 0)


def test_the_final_warning_fires_on_invalid_input_labels(tmp_path):
    from relupipe.cli import invalid_result

    (tmp_path / "metrics.json").write_text(json.dumps({
        "valid": True, "charts": {"valid": True},
        "export": {"input_labels_file": "input_labels.txt", "input_valid": False, "input_invalid_charts": 15,
                   "input_invalid_corners": 4, "input_invalid_boundaries": 0}}))
    assert invalid_result(tmp_path) == ("input_labels.txt (the labels on the input mesh) is not valid: "
                                        "15 invalid charts, 4 invalid corners")


def test_input_labeling_report_sees_an_invalid_transfer():
    import numpy as np

    from relupipe.polycube.charts import input_labeling_report
    from relupipe.mesh.generators import icosphere

    mesh = icosphere(1)
    labels = np.zeros(mesh.n_faces, dtype=int)  # one +X chart over the whole sphere: no neighbours
    r = input_labeling_report(mesh, labels)
    assert r["input_valid"] is False and r["input_n_charts"] == 1 and r["input_invalid_charts"] == 1


# --- 4. a run can be bounded in time and in size ---------------------------------------------

SLOW_PLUGIN = '''
import time
from relupipe.atomic import write_text
from relupipe.stage import Stage, StageConfig


class Nap(Stage):
    """Write a file, then sleep (a stage that takes too long)."""

    class Config(StageConfig):
        seconds: float = 60.0

    def run(self, state):
        write_text(state.path("half.txt"), "x")
        time.sleep(self.config.seconds)
'''


@pytest.fixture
def slowplug(tmp_path, monkeypatch):
    (tmp_path / "rp_slowplug.py").write_text(SLOW_PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "rp_slowplug"


def test_run_timeout_stops_cleanly_and_names_the_stage(slowplug, tmp_path):
    out = tmp_path / "out"
    good, _ = parse_spec("name: s\nstages:\n  - type: icosphere\n    vertices: 12\n", "g.yaml")
    run(good, out)
    bad, problems = parse(spec(f"""
        name: s
        stages:
          - type: icosphere
            vertices: 12
          - type: best_of
            candidates:
              - [{{type: {slowplug}:Nap, name: nap}}]
    """), "t.yaml")
    assert not problems
    t0 = time.monotonic()
    with pytest.raises(StageError, match=r"timed out after 1 s") as err:
        run(bad, out, timeout=1)
    assert time.monotonic() - t0 < 30
    assert err.value.stage == "best_of 1/1 > nap"  # which candidate it was in
    assert sorted(x.name for x in out.iterdir()) == ["s"]  # no partial folder left
    assert sorted(x.name for x in (out / "s").iterdir()) == ["metrics.json", "run.json"]  # the earlier result
    # a run that ends in time goes through the child and lands as usual
    assert run(good, out, timeout=60) == out / "s"


def test_run_timeout_outside_any_stage_says_where_it_was(tmp_path, monkeypatch):
    """No stage running when the time ran out: the error says before the first or after a stage."""
    import relupipe.outputs
    from relupipe import pipeline

    p, problems = parse_spec("name: s\nstages:\n  - type: icosphere\n    vertices: 12\n", "g.yaml")
    assert not problems
    prepare, check = pipeline._prepare_out, relupipe.outputs.check_outputs

    def slow(fn):
        def wrapper(*args, **kwargs):
            time.sleep(30)
            return fn(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(pipeline, "_prepare_out", slow(prepare))  # the forked child inherits it
    with pytest.raises(StageError, match=r"timed out after 1 s before its first stage started") as err:
        run(p, tmp_path / "out", timeout=1)
    assert err.value.stage is None
    monkeypatch.setattr(pipeline, "_prepare_out", prepare)
    monkeypatch.setattr(relupipe.outputs, "check_outputs", slow(check))
    with pytest.raises(StageError, match=r"timed out after 1 s between stages or after the last one"):
        run(p, tmp_path / "out", timeout=1)
    assert not (tmp_path / "out" / "s").exists() and not list((tmp_path / "out").iterdir())


def test_cli_run_timeout(slowplug, tmp_path):
    from click.testing import CliRunner

    from relupipe.cli import main

    (tmp_path / "p.yaml").write_text(f"name: s\nstages:\n  - type: {slowplug}:Nap\n")
    r = CliRunner().invoke(main, ["run", str(tmp_path / "p.yaml"), "--out", str(tmp_path / "o"), "--timeout", "1"])
    assert r.exit_code == 1
    assert f"stage '{slowplug}:Nap'" in r.stderr and "timed out after 1 s" in r.stderr


def test_max_faces_refuses_what_does_not_fit(tmp_path):
    from click.testing import CliRunner

    from relupipe.cli import main

    (tmp_path / "p.yaml").write_text("name: s\nstages:\n  - type: icosphere\n    vertices: 642\n  - type: export\n")
    r = CliRunner().invoke(main, ["run", str(tmp_path / "p.yaml"), "--out", str(tmp_path / "o"), "--max-faces", "1000",
                                  "-q"])
    assert r.exit_code == 1 and len(r.stderr.strip().splitlines()) == 1, r.output
    assert "stage 'icosphere'" in r.stderr and "1,280 faces, more than the limit of 1,000" in r.stderr
    assert not (tmp_path / "o" / "s").exists()
    r = CliRunner().invoke(main, ["run", str(tmp_path / "p.yaml"), "--out", str(tmp_path / "o"), "--max-faces", "0"])
    assert r.exit_code == 0, r.output


def test_default_face_limit_follows_available_memory(monkeypatch):
    from relupipe import pipeline

    monkeypatch.setattr(pipeline, "available_memory", lambda: 4 * 2 ** 30)
    assert pipeline.default_max_faces() == 4 * 2 ** 30 // pipeline.BYTES_PER_FACE


def test_batch_timeout_names_the_stage(slowplug, tmp_path):
    from relupipe import batch

    src = tmp_path / "in"
    src.mkdir()
    (src / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    (tmp_path / "p.yaml").write_text(f"name: b\nstages:\n  - type: {slowplug}:Nap\n    name: nap\n")
    result = batch.run_batch(src, tmp_path / "p.yaml", tmp_path / "out", workers=1, timeout=4, progress=False,
                             preload=())
    (row,) = result.rows
    assert row["status"] == "failed" and row["error"] == "timed out after 4 s in stage 'nap' (worker killed)", row
    assert not list((tmp_path / "out").glob(".*partial*"))

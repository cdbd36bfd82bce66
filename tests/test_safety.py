"""Hostile and unlucky inputs (issue #19): nothing outside --out is touched, names from data
stay single path components, hostile YAML is cheap, leftovers of killed runs are tidied."""

from __future__ import annotations

import json
import os
import stat
import textwrap
import time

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


# --- 1. the run folder's name ----------------------------------------------------------------


@pytest.mark.parametrize("name", ["../victim", "/ABS/victim", "..", ".", "a/b", "bad\x00name", "two\nlines",
                                  ".hidden", "x" * 300])
def test_pipeline_name_that_would_leave_out_is_a_validation_error(plug, tmp_path, name):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep")
    name = name.replace("/ABS", str(tmp_path))
    text = f"description: d\nname: {json.dumps(name)}\nstages:\n  - type: {plug}:Note\n"
    p, problems = parse_spec(text, "n.yaml")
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
    p, problems = parse_spec(f"name: n\nstages:\n  - type: {plug}:Note\n", "n.yaml",
                             variables={"input": str(tmp_path / stem_file)})
    assert not problems and p.run_name == expected
    run_dir = run(p, tmp_path / "out")
    assert run_dir == tmp_path / "out" / expected and (run_dir / "note.txt").exists()


def test_empty_input_variable_falls_back_to_the_checked_name(plug, tmp_path):
    _, problems = parse_spec(f"name: ../up\nstages:\n  - type: {plug}:Note\n", "n.yaml", variables={"input": ""})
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
    text = f"name: n\nstages:\n  - type: load\n    path: x.obj\n  - type: export\n    {option}: {json.dumps(value)}\n"
    _, problems = parse_spec(text, "e.yaml")
    assert len(problems) == 1 and problems[0].line == 6 and why in str(problems[0]), problems
    _, problems = parse_spec("name: n\nstages:\n  - type: export\n", "e.yaml", overrides=[(f"export.{option}", value)])
    assert len(problems) == 1 and why in str(problems[0]), problems


@pytest.mark.parametrize("stage, option, value", [("polycube", "filename", "../p.obj"),
                                                   ("polycube", "filename", "p.ply"),
                                                   ("render", "labels_file", "/tmp/r.png"),
                                                   ("render", "polycube_file", "r.jpg")])
def test_other_writers_file_names(stage, option, value):
    _, problems = parse_spec(f"name: n\nstages:\n  - type: {stage}\n    {option}: {json.dumps(value)}\n", "w.yaml")
    assert len(problems) == 1 and problems[0].line == 4, problems


def test_state_path_refuses_a_way_out(plug, tmp_path):
    p, problems = parse_spec(f"name: n\nstages:\n  - type: {plug}:Sneaky\n", "s.yaml")
    assert not problems
    with pytest.raises(StageError, match="refusing to write"):
        run(p, tmp_path / "out")
    assert not (tmp_path / "sneaky.txt").exists() and not (tmp_path / "out" / "sneaky.txt").exists()

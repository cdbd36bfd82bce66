"""Contracts the engine checks (issue #17, item 3): initializers beside stages and losses,
nested options reported at their own line, reads checked against earlier writes, and listing
or validating never importing torch."""

from __future__ import annotations

import glob
import json
import os
import subprocess
import sys
import textwrap

import pytest

from conftest import PIPELINES, ROOT
from relupipe.pipeline import parse_spec


def spec(text):
    return textwrap.dedent(text).strip() + "\n"


def test_initializer_base_lives_in_the_engine_and_is_re_exported():
    from plugins.initializers import Initializer as reexported
    from relupipe import registry
    from relupipe.initializer import Initializer

    assert reexported is Initializer
    for name in registry.names("initializer"):
        assert issubclass(registry.resolve(name, "initializer"), Initializer)


def test_bad_initializer_and_its_options_fail_validate_at_their_own_lines():
    _, problems = parse_spec(spec("""
        stages:
          - type: icosphere
          - type: pins
          - type: optimize
            initializer: bogus
    """), "i.yaml")
    assert len(problems) == 1 and problems[0].line == 5 and problems[0].field == "initializer"
    assert "unknown initializer type 'bogus'" in str(problems[0]) and "normals" in str(problems[0])
    _, problems = parse_spec(spec("""
        stages:
          - type: icosphere
          - type: pins
          - type: optimize
            initializer: normals
            init_options:
              scale: 1.0
              smoth: 0
    """), "i.yaml")
    assert len(problems) == 1 and problems[0].line == 8, problems
    msg = str(problems[0])
    assert "initializer 'normals'" in msg and "did you mean 'smooth'" in msg and "its options: scale, smooth" in msg
    _, problems = parse_spec("stages:\n  - type: icosphere\n  - type: pins\n  - type: optimize\n"
                             "    init_options: {smoth: 0}\n", "i.yaml")
    assert len(problems) == 1 and problems[0].line == 5 and "initializer 'thesis'" in str(problems[0])


def test_nested_loss_option_typo_is_reported_at_its_line_with_the_loss_options():
    from relupipe import registry

    _, problems = parse_spec(spec("""
        stages:
          - type: icosphere
          - type: pins
          - type: optimize
            iterations: 10
            losses:
              - type: contour
                weight: 1.0
                options:
                  normalize: true
                  betaa: 1
              - {type: area_balance, options: {samplse: 4}}
    """), "l.yaml")
    assert [p.line for p in problems] == [11, 12], problems
    contour = list(registry.resolve("contour", "loss").Config.model_fields)
    assert problems[0].field == "losses.0.options.betaa" and f"its options: {', '.join(contour)}" in str(problems[0])
    assert "did you mean 'samples'" in str(problems[1]) and "iterations" not in str(problems[1])


def test_reads_are_checked_against_earlier_writes():
    _, problems = parse_spec("stages:\n  - type: export\n", "r.yaml")
    assert len(problems) == 1 and problems[0].line == 2
    assert problems[0].stage == "export" and problems[0].field == "mesh" and "no earlier stage writes" in str(problems[0])
    _, problems = parse_spec(spec("""
        stages:
          - type: icosphere
          - type: polycube
    """), "r.yaml")
    assert [(p.stage, p.field) for p in problems] == [("polycube", "labels")]
    # inside best_of: each chain starts from what is there before it
    _, problems = parse_spec(spec("""
        stages:
          - type: icosphere
          - type: best_of
            candidates:
              - [{type: graphcut}, {type: charts}]
              - [{type: label_pins}]
    """), "r.yaml")
    assert [(p.stage, p.field) for p in problems] == [("label_pins", "labels")] and problems[0].line == 3
    # optional reads do not count: optimize may start from an earlier field, or not
    _, problems = parse_spec("stages:\n  - type: icosphere\n  - type: pins\n  - type: optimize\n", "r.yaml")
    assert not problems


def test_every_shipped_pipeline_satisfies_its_reads():
    for f in sorted(glob.glob(str(PIPELINES / "*.yaml"))):
        from relupipe.pipeline import read_spec

        _, problems = read_spec(f)
        assert not problems, (f, [str(p) for p in problems])


def test_undeclared_reads_are_recorded_when_asked(tmp_path, monkeypatch):
    (tmp_path / "rp_sneaky_reader.py").write_text(
        "from relupipe.stage import Stage\n"
        "class Peek(Stage):\n    reads = ('mesh',)\n"
        "    def run(self, state):\n        state.mesh, state.labels\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("RELUPIPE_CHECK_READS", "1")
    from relupipe.pipeline import run, undeclared_reads

    p, problems = parse_spec("name: s\nstages:\n  - type: icosphere\n    vertices: 12\n"
                             "  - type: rp_sneaky_reader:Peek\n", "s.yaml")
    assert not problems
    n = len(undeclared_reads())
    run(p, tmp_path / "out")
    assert undeclared_reads()[n:] == [("rp_sneaky_reader:Peek", "rp_sneaky_reader:Peek", ["labels"])]


def test_listing_and_validating_never_import_torch():
    code = textwrap.dedent(f"""
        import glob, sys
        from click.testing import CliRunner
        from relupipe.cli import main
        r = CliRunner().invoke(main, ["stages"])
        assert r.exit_code == 0, r.output
        for name in ("optimize", "contour", "normals"):
            assert CliRunner().invoke(main, ["stages", name]).exit_code == 0
        r = CliRunner().invoke(main, ["validate"] + sorted(glob.glob({str(PIPELINES / '*.yaml')!r})))
        assert r.exit_code == 0, r.output
        from plugins.stages.optimize import OptimizeConfig
        OptimizeConfig(losses=[{{"type": "contour"}}, {{"type": "normal_fidelity"}}], initializer="labels")
        print(sorted(m for m in sys.modules if m == "torch" or m.startswith("torch.")))
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout

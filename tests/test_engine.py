"""Pipeline spec, validation and runner, with out-of-tree stages named by module:Class."""

import json
import sys
import textwrap

import pytest

from relupipe.errors import PipelineError, StageError
from relupipe.pipeline import is_complete, parse_spec, run

PLUGIN = '''
from pydantic import Field
from relupipe.atomic import write_text
from relupipe.stage import Stage, StageConfig
from relupipe.loss import LossSpec


class Count(Stage):
    """Write a number to a file."""
    writes = ("metrics",)

    class Config(StageConfig):
        value: int = Field(1, description="the number")
        label: str = Field("n", description="file stem")

    def run(self, state):
        write_text(state.path(self.config.label + ".txt"), str(self.config.value))
        state.metrics.setdefault("count", []).append(self.config.value)


class Boom(Stage):
    """Fail on purpose."""
    def run(self, state):
        write_text(state.path("half.txt"), "x")
        raise ValueError("boom")


class Score(Stage):
    """Record a score (metrics['score']) and write it to a file."""
    writes = ("metrics",)

    class Config(StageConfig):
        value: float = 0.0
        other: float = 0.0

    def run(self, state):
        write_text(state.path("score.txt"), str(self.config.value))
        state.metrics["score"] = {"value": self.config.value, "other": self.config.other}


class Pid(Stage):
    """Record the process it ran in, after ``sleep`` seconds."""
    writes = ("metrics",)

    class Config(StageConfig):
        sleep: float = 0.0

    def run(self, state):
        import os
        import time

        time.sleep(self.config.sleep)
        state.metrics["pid"] = os.getpid()


class WithLosses(Stage):
    """Declares losses."""
    class Config(StageConfig):
        losses: list[LossSpec] = Field(default_factory=list)

    def run(self, state):
        pass
'''


@pytest.fixture
def plug(tmp_path, monkeypatch):
    (tmp_path / "rp_testplug.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "rp_testplug"


def spec(text):
    return textwrap.dedent(text).strip() + "\n"


def test_vars_and_overrides(plug):
    text = spec(f"""
        name: demo
        vars: {{k: 5}}
        stages:
          - type: {plug}:Count
            name: first
            value: ${{k}}
            label: v${{k}}
          - type: {plug}:Count
            name: second
    """)
    p, problems = parse_spec(text, "demo.yaml", {"k": 7}, [("second.value", 3)])
    assert problems == []
    assert p.stages[0].config.value == 7 and p.stages[0].config.label == "v7"
    assert p.stages[1].config.value == 3
    assert p.run_name == "demo"


def test_every_problem_reported_with_line(plug):
    text = spec(f"""
        stages:
          - type: {plug}:Count
            valeu: 3
          - type: clen
          - type: {plug}:Count
            value: many
    """)
    _, problems = parse_spec(text, "bad.yaml")
    msgs = [str(p) for p in problems]
    assert len(problems) == 3
    assert "bad.yaml:3" in msgs[0] and "did you mean 'value'" in msgs[0] and "valeu" in msgs[0]
    assert "bad.yaml:4" in msgs[1] and "unknown stage type 'clen'" in msgs[1]
    assert "bad.yaml:6" in msgs[2] and "field 'value'" in msgs[2] and "'many'" in msgs[2]


def test_yaml_syntax_error_has_line():
    with pytest.raises(PipelineError) as err:
        parse_spec("stages:\n  - type: load\n    path: [unclosed\n", "s.yaml")
    assert err.value.line is not None and "s.yaml:" in str(err.value)


def test_unknown_variable_and_set_target(plug):
    _, problems = parse_spec(spec(f"""
        stages:
          - type: {plug}:Count
            value: ${{missing}}
    """), "v.yaml", overrides=[("nosuch.value", 1)])
    text = " | ".join(map(str, problems))
    assert "unknown variable '${missing}'" in text and "no stage named 'nosuch'" in text


def test_loss_specs_validated_before_running(plug):
    _, problems = parse_spec(spec(f"""
        stages:
          - type: {plug}:WithLosses
            losses:
              - type: no_such_loss
    """), "l.yaml")
    assert len(problems) == 1 and "unknown loss type 'no_such_loss'" in str(problems[0])


def test_run_swaps_results_in_atomically(plug, tmp_path):
    text = spec(f"""
        name: atom
        stages:
          - type: {plug}:Count
            value: 4
    """)
    p, _ = parse_spec(text, "a.yaml")
    out = tmp_path / "out"
    run_dir = run(p, out)
    assert (run_dir / "n.txt").read_text() == "4"
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["count"] == [4] and "total" in metrics["timing_s"]
    assert is_complete(run_dir)

    # a failing rerun leaves the earlier result untouched and no partial folder behind
    bad, _ = parse_spec(spec(f"""
        name: atom
        stages:
          - type: {plug}:Count
            value: 9
          - type: {plug}:Boom
    """), "a.yaml")
    with pytest.raises(StageError) as err:
        run(bad, out)
    assert err.value.stage == f"{plug}:Boom" and "boom" in str(err.value)
    assert (run_dir / "n.txt").read_text() == "4"
    assert sorted(x.name for x in out.iterdir()) == ["atom"]


def test_missing_state_is_a_clear_error(tmp_path):
    from relupipe.state import State

    s = State(out_dir=tmp_path, current_stage="optimize")
    with pytest.raises(StageError) as err:
        s.require("mesh")
    assert "stage 'optimize'" in str(err.value) and "field 'mesh'" in str(err.value)


# --- best_of: alternative chains ranked by metrics ------------------------------------------


def best_of_spec(plug, candidates, rank=None):
    import yaml

    stage = {"type": "best_of", "name": "pick", "candidates": candidates,
             "then": [{"type": f"{plug}:Count", "name": "after", "value": 1}]}
    if rank is not None:
        stage["rank"] = rank
    return yaml.safe_dump({"name": "bo", "stages": [stage]}, sort_keys=False)


def run_best_of(tmp_path, text, overrides=None):
    p, problems = parse_spec(text, "bo.yaml", overrides=overrides)
    assert problems == []
    run_dir = run(p, tmp_path / "out")
    return run_dir, json.loads((run_dir / "metrics.json").read_text())


def test_best_of_keeps_the_best_candidate_and_its_files(plug, tmp_path):
    cands = [[{"type": f"{plug}:Score", "value": v}] for v in (0.2, 0.9, 0.5)]
    run_dir, m = run_best_of(tmp_path, best_of_spec(plug, cands, rank=[{"metric": "score.value"}]))
    assert m["pick"]["chosen"] == 2 and m["score"]["value"] == 0.9
    assert [c["score"]["score.value"] for c in m["pick"]["candidates"]] == [0.2, 0.9, 0.5]
    assert m["count"] == [1]  # the shared chain ran on the winner's own copy of the state, once
    assert (run_dir / "score.txt").read_text() == "0.9"
    assert not any(x.name.startswith("pick-") for x in run_dir.iterdir())
    assert "score.txt" in json.loads((run_dir / "run.json").read_text())["files"]


def test_best_of_stop_when_leaves_the_later_candidates_unrun(plug, tmp_path):
    """The first candidate whose stop_when metrics are all true ends the search: the preferred
    candidate first, the others only where it falls short."""
    import yaml

    def spec(values):
        doc = yaml.safe_load(best_of_spec(plug, [[{"type": f"{plug}:Score", "value": v}] for v in values],
                                          rank=[{"metric": "score.value"}]))
        doc["stages"][0]["stop_when"] = ["score.value"]
        return yaml.safe_dump(doc, sort_keys=False)

    run_dir, m = run_best_of(tmp_path, spec([0.0, 0.3, 0.9]))  # 0.0 falls short, 0.3 is enough
    assert m["pick"]["chosen"] == 2 and m["score"]["value"] == 0.3
    assert [c.get("score", {}).get("score.value") for c in m["pick"]["candidates"]] == [0.0, 0.3, None]
    assert m["pick"]["candidates"][2]["skipped"] == "candidate 2 met stop_when (score.value)"
    assert not any(x.name.startswith("pick-") for x in run_dir.iterdir())
    _, m = run_best_of(tmp_path, spec([0.0, 0.0]))  # none is enough: all run, ranked as usual
    assert [c.get("skipped") for c in m["pick"]["candidates"]] == [None, None]


def _without_times(m):
    """metrics of a best_of run without its seconds and the processes' ids."""
    m = json.loads(json.dumps(m))
    m.pop("timing_s", None)
    m.pop("pid", None)
    for c in m["pick"]["candidates"]:
        c.pop("seconds", None)
        c.pop("cpu_s", None)
        c.pop("timing_s", None)
    return m


@pytest.mark.parametrize("workers", [2, 3, "auto"])
def test_best_of_workers_give_what_running_in_turn_gives(plug, tmp_path, workers, monkeypatch, request):
    """Candidates in forked processes: the same winner, metrics, files and skipped candidates as
    one after another, whether a candidate wins, fails, or meets stop_when while a later one runs."""
    import os

    import yaml

    monkeypatch.delenv("RELUPIPE_WORKERS", raising=False)
    torch = sys.modules.get("torch")
    if torch is not None:  # (forks only where torch runs on one thread: see relupipe.chains._workers)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        request.addfinalizer(lambda: torch.set_num_threads(threads))

    def spec(cands, stop_when=(), n=1):
        doc = yaml.safe_load(best_of_spec(plug, cands, rank=[{"metric": "score.value"}]))
        doc["stages"][0]["workers"] = n
        if stop_when:
            doc["stages"][0]["stop_when"] = list(stop_when)
        return yaml.safe_dump(doc, sort_keys=False)

    def score(v, sleep=0.0, other=0.0):
        return [{"type": f"{plug}:Score", "value": v, "other": other}, {"type": f"{plug}:Pid", "sleep": sleep}]

    cases = [
        ([score(0.2), score(0.9), score(0.5)], ()),
        ([[{"type": f"{plug}:Boom"}], score(0.1), score(0.05)], ()),
        # 0.3 meets stop_when while the last one (when workers allow) is still running: it is stopped
        ([score(0.0), score(0.3), score(0.9, sleep=1.0)], ("score.value",)),
        ([score(0.0), score(0.0, other=1.0)], ("score.value",)),
    ]
    for i, (cands, stop_when) in enumerate(cases):
        d1, m1 = run_best_of(tmp_path / f"a{i}", spec(cands, stop_when))
        d2, m2 = run_best_of(tmp_path / f"b{i}", spec(cands, stop_when, workers))
        assert _without_times(m2) == _without_times(m1)
        assert sorted(p.name for p in d2.iterdir()) == sorted(p.name for p in d1.iterdir())
        assert (d2 / "score.txt").read_text() == (d1 / "score.txt").read_text()
        assert m1["pid"] == os.getpid() and m2["pid"] != os.getpid(), i  # the winner ran in a child
    assert m2["pick"]["candidates"][1].get("skipped") is None
    _, m = run_best_of(tmp_path / "c", spec(cases[2][0], ("score.value",), workers))
    assert m["pick"]["candidates"][2]["skipped"] == "candidate 2 met stop_when (score.value)"
    p, _ = parse_spec(spec([[{"type": f"{plug}:Boom"}], [{"type": f"{plug}:Boom"}]], n=workers), "bo.yaml")
    with pytest.raises(StageError, match="boom"):
        run(p, tmp_path / "d")
    # RELUPIPE_WORKERS (a batch worker's share of the cores) caps them: in turn, in this process
    monkeypatch.setenv("RELUPIPE_WORKERS", "1")
    _, m = run_best_of(tmp_path / "e", spec(cases[0][0], n=workers))
    assert m["pid"] == os.getpid() and _without_times(m) == _without_times(run_best_of(tmp_path / "f",
                                                                                         spec(cases[0][0]))[1])
    monkeypatch.delenv("RELUPIPE_WORKERS")
    if torch is not None:  # torch on several threads: in turn too
        torch.set_num_threads(2)
        _, m = run_best_of(tmp_path / "g", spec(cases[0][0], n=workers))
        assert m["pid"] == os.getpid()


def test_best_of_tolerance_passes_ties_to_the_next_key(plug, tmp_path):
    cands = [[{"type": f"{plug}:Score", "value": v, "other": o}] for v, o in ((0.90, 5.0), (0.8995, 1.0), (0.7, 0.0))]
    rank = [{"metric": "score.value", "tolerance": 0.001}, {"metric": "score.other", "order": "min"}]
    _, m = run_best_of(tmp_path, best_of_spec(plug, cands, rank=rank))
    assert m["pick"]["chosen"] == 2  # within 0.001 of the best value, and a smaller 'other'


def test_best_of_skips_failed_candidates_and_reports_them(plug, tmp_path):
    cands = [[{"type": f"{plug}:Boom"}], [{"type": f"{plug}:Score", "value": 0.1}]]
    _, m = run_best_of(tmp_path, best_of_spec(plug, cands, rank=[{"metric": "score.value"}]))
    assert m["pick"]["chosen"] == 2 and "boom" in m["pick"]["candidates"][0]["error"]


def test_best_of_raises_when_every_candidate_fails(plug, tmp_path):
    p, _ = parse_spec(best_of_spec(plug, [[{"type": f"{plug}:Boom"}]]), "bo.yaml")
    with pytest.raises(StageError, match="boom"):
        run(p, tmp_path / "out")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_best_of_nested_options_validated_and_settable(plug, tmp_path):
    _, problems = parse_spec(best_of_spec(plug, [[{"type": f"{plug}:Score", "valeu": 1}]]), "bo.yaml")
    assert len(problems) == 1
    msg = str(problems[0])
    assert "stage 'pick'" in msg and "candidate 1" in msg and "did you mean 'value'" in msg
    cands = [[{"type": f"{plug}:Score", "name": "s", "value": 0.3}]]
    _, m = run_best_of(tmp_path, best_of_spec(plug, cands), overrides=[("s.value", 0.7), ("after.value", 4)])
    assert m["score"]["value"] == 0.7 and m["count"] == [4]


def test_best_of_candidate_overrides_apply_to_its_copy_of_the_shared_chain(plug, tmp_path):
    cands = [{"stages": [{"type": f"{plug}:Score", "value": 0.1}], "set": {"after.value": 3}},
             {"stages": [{"type": f"{plug}:Score", "value": 0.2}]}]
    _, m = run_best_of(tmp_path, best_of_spec(plug, cands, rank=[{"metric": "count.0", "order": "max"}]))
    # count.0 is not a mapping path: no candidate has it, so the first listed wins, with its override
    assert m["pick"]["chosen"] == 1 and m["count"] == [3]
    assert m["pick"]["candidates"][0]["set"] == {"after.value": 3}
    _, problems = parse_spec(best_of_spec(plug, [{"stages": [], "set": {"nosuch.value": 1}}]), "bo.yaml")
    assert len(problems) == 1 and "no stage named 'nosuch'" in str(problems[0])


def test_best_of_candidates_with_the_same_first_stages_run_them_once(plug, tmp_path):
    first = {"type": f"{plug}:Count", "name": "first", "value": 2, "label": "a"}
    cands = [[first, {"type": f"{plug}:Score", "value": 0.2}],
             [first, {"type": f"{plug}:Score", "value": 0.9}],
             [dict(first, value=3), {"type": f"{plug}:Score", "value": 0.5}]]
    run_dir, m = run_best_of(tmp_path, best_of_spec(plug, cands, rank=[{"metric": "score.value"}]))
    info = m["pick"]["candidates"]
    assert m["pick"]["chosen"] == 2
    # candidate 2 went on from a copy of candidate 1's state after 'first'; 3 differs there
    assert info[1]["shared"] == {"candidate": 1, "stages": 1} and "shared" not in info[2]
    assert "first" in info[1]["timing_s"]
    assert m["count"] == [2, 1]  # 'first' once in the winner's state, then 'after'
    assert (run_dir / "a.txt").read_text() == "2"  # the file 'first' wrote came along
    assert not any(x.name.startswith((".pick", "pick-")) for x in run_dir.iterdir())


def test_best_of_reports_each_candidates_progress(plug, tmp_path):
    first = {"type": f"{plug}:Count", "name": "first", "value": 2, "label": "a"}
    cands = [[first, {"type": f"{plug}:Score", "value": 0.2}], [first, {"type": f"{plug}:Score", "value": 0.9}]]
    p, problems = parse_spec(best_of_spec(plug, cands, rank=[{"metric": "score.value"}]), "bo.yaml")
    assert problems == []
    lines: list[str] = []
    run(p, tmp_path / "out", log=lines.append)
    assert lines == ["[1/1] pick",
                     "  pick 1/2 [1/3] first", f"  pick 1/2 [2/3] {plug}:Score", "  pick 1/2 [3/3] after",
                     "  pick 2/2: its first stage ran in candidate 1",
                     f"  pick 2/2 [1/2] {plug}:Score", "  pick 2/2 [2/2] after"]


def test_set_reaches_every_nested_stage_of_that_name(plug, tmp_path):
    text = spec(f"""
        stages:
          - type: best_of
            candidates:
              - [&s {{type: {plug}:Score, name: s, value: 0.1}}]
              - {{stages: [*s], set: {{s.other: 2.0}}}}
            rank: [{{metric: score.other}}]
    """)
    p, problems = parse_spec(text, "bo.yaml", overrides=[("s.value", 0.6)])
    assert problems == []
    m = json.loads((run(p, tmp_path / "out") / "metrics.json").read_text())
    assert m["best_of"]["chosen"] == 2 and m["score"] == {"value": 0.6, "other": 2.0}
    assert [c["score"]["score.other"] for c in m["best_of"]["candidates"]] == [0.0, 2.0]


def test_enabled_false_skips_a_stage(plug, tmp_path):
    text = spec(f"""
        name: en
        stages:
          - type: {plug}:Count
            name: a
            value: 1
          - type: {plug}:Boom
            enabled: false
          - type: {plug}:Count
            name: b
            value: 2
    """)
    p, problems = parse_spec(text, "en.yaml", overrides=[("a.enabled", False)])
    assert problems == []
    m = json.loads((run(p, tmp_path / "out") / "metrics.json").read_text())
    assert m["count"] == [2] and list(m["timing_s"]) == ["b", "total"]
    _, problems = parse_spec(text, "en.yaml", overrides=[("b.enabled", "maybe")])
    assert len(problems) == 1 and "'enabled' must be true or false" in str(problems[0])
    assert "en.yaml:" in str(problems[0]) and "stage 'b'" in str(problems[0])


def test_repeated_stage_names_get_their_occurrence_in_timing(plug, tmp_path):
    from relupipe.pipeline import run_stages
    from relupipe.state import State

    p, problems = parse_spec(spec(f"""
        name: rep
        stages:
          - {{type: {plug}:Count, name: c, value: 1}}
          - {{type: {plug}:Count, name: c, value: 2}}
          - {{type: {plug}:Count, name: d, value: 3}}
          - {{type: {plug}:Count, name: c, value: 4}}
    """), "rep.yaml")
    assert problems == []
    state = State(out_dir=tmp_path, run_name="rep", device="cpu", seed=0, vars={})
    timing: dict[str, float] = {}
    # in pieces, as best_of runs a candidate's chain around a shared-prefix snapshot
    run_stages(p.stages[:1], state, timing)
    run_stages(p.stages[1:], state, timing)
    assert list(timing) == ["c", "c#2", "d", "c#3"]
    assert state.metrics["count"] == [1, 2, 3, 4]

"""``best_of``: run alternative stage chains from the same state and keep the best result
(``relupipe.chains``: the candidates, their shared prefixes, the ranking)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, PrivateAttr, field_validator, model_validator

from relupipe.chains import chain_entries
from relupipe.stage import Stage, StageConfig, Workers


class RankKey(StageConfig):
    metric: str = Field(..., description="dotted path into the run's metrics, e.g. charts.fidelity")
    order: Literal["max", "min"] = Field("max", description="max: larger is better; min: smaller is better")
    tolerance: float = Field(0.0, ge=0, description="values this close to the best count as equal")


class Candidate(StageConfig):
    stages: list[dict[str, Any]] = Field(default_factory=list, description="the candidate's own stages")
    set: dict[str, Any] = Field(default_factory=dict, description="STAGE.OPTION: VALUE overrides of its own and "
                                                                  "the shared stages, as --set")


def _candidate(value) -> Candidate:
    if isinstance(value, Candidate):
        return value
    if isinstance(value, list):
        return Candidate(stages=value)
    return Candidate.model_validate(value)


def _checked(stages: list, then: list, overrides: dict[str, Any], what: str) -> list:
    entries, problems = chain_entries(stages, then, overrides)
    if problems:
        raise ValueError(f"{what}: {problems[0]}")
    return entries


class BestOfConfig(StageConfig):
    candidates: list[list[dict[str, Any]] | Candidate] = Field(
        ..., min_length=1, description="alternatives, each run on a copy of the state: a stage list (YAML list "
                                       "of {type, name?, options}) or {stages: [...], set: {STAGE.OPTION: VALUE}}")
    then: list[dict[str, Any]] = Field(
        default_factory=list, description="stages run after each candidate's own, before ranking")
    rank: list[RankKey] = Field(
        default_factory=lambda: [{"metric": "charts.valid"},
                                 {"metric": "charts.fidelity", "tolerance": 1e-3},
                                 {"metric": "charts.planarity_rms_mean", "order": "min"}],
        min_length=1, description="metrics that rank the results, most important first")
    keep_files: bool = Field(False, description="keep the other candidates' files in <name>-<k>/")
    stop_when: list[str] = Field(default_factory=list, description="metrics (e.g. polycube.embedding) that, all "
                                                                    "true for a candidate, leave the later candidates "
                                                                    "unrun: the others run only where it falls short")

    workers: Workers = Field(
        1, description="candidates run at once, each in a forked process ('auto': one per core this process may "
                       "use; at most RELUPIPE_WORKERS when set, as a batch worker sets it). The result is that of "
                       "running them in turn: a later candidate still running when an earlier one meets stop_when "
                       "is stopped. Candidates that share first stages run in turn")

    @field_validator("candidates")
    @classmethod
    def _candidates(cls, value):
        return [_candidate(c) for c in value]

    # each candidate's validated stage entries (its own, then the shared ones), built once
    _chains: list = PrivateAttr(default_factory=list)

    @model_validator(mode="after")
    def _build_chains(self):
        _checked([], self.then, {}, "then")
        self._chains = [_checked(c.stages, self.then, c.set, f"candidate {k}")
                        for k, c in enumerate(self.candidates, 1)]
        return self


class BestOf(Stage):
    """Run alternative stage chains on copies of the state; keep the best-ranked one."""

    Config = BestOfConfig
    reads = ()  # its chains' stages say what they read (nested_chains: checked at validate time)

    @classmethod
    def nested_chains(cls, config) -> list[list]:
        return list(config._chains)
    writes = ("mesh", "field", "labels", "boundaries", "cut_mesh", "charts", "polycube", "pins",
              "metrics", "files", "extras")

    def run(self, state) -> None:
        from relupipe.chains import run_alternatives

        cfg = self.config
        run_alternatives(state, self.name, cfg.candidates, cfg._chains, cfg.rank, cfg.keep_files, cfg.stop_when,
                         cfg.workers)

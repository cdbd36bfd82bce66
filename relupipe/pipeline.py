"""Pipeline specs (YAML) and the runner.

A spec is a YAML mapping (or just the list of its stages)::

    name: polycube
    vars: {input: ../samples/lblock.obj}   # input paths in the file: from its folder
    stages:
      - type: load            # registered name, or package.module:Class
        path: ${input}
      - type: clean
        name: tidy            # optional; used by --set tidy.OPTION=VALUE

Loading is two-phase: every stage type is resolved and every stage's options validated
(``validate``) before anything runs (``run``). Errors carry the YAML line.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Callable

import yaml
from pydantic import ValidationError

from . import registry
from .atomic import write_json
from .errors import PipelineError, RelupipeError, StageError, did_you_mean
from .stage import Stage, input_fields, name_problem
from .state import State

# ---------------------------------------------------------------------------------------
# YAML with line numbers


class LineDict(dict):
    """A dict that remembers the YAML line of itself and of each key."""

    line: int = 0
    #: where the mapping starts in the text (line, column): copies of one YAML node (``*alias``) share it
    pos: tuple[int, int] | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lines: dict[Any, int] = {}


#: libyaml's parser when PyYAML has it (PyPI's wheels do): 6x faster than the pure-Python one
_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

#: A pipeline is small (the shipped ones have <= 200 nodes); a document is refused when it
#: holds more nodes than this once aliases are expanded (``&a`` / ``*a``), or nests deeper.
MAX_NODES = 20_000
MAX_DEPTH = 50
#: Stages in a pipeline's list (the largest shipped one has 8, with 4 x 9 inside best_of).
MAX_STAGES = 1000


class _LineLoader(_BaseLoader):
    pass


def check_yaml_size(text: str, file: str | None = None, what: str = "document") -> None:
    """Refuse YAML that would expand past ``MAX_NODES`` nodes or nest deeper than ``MAX_DEPTH``,
    before building anything: a single pass over the parser's events that counts each alias
    as the size of what it stands for, and stops at the first excess (an alias bomb costs
    milliseconds, not gigabytes). Syntax errors are left to the loader."""
    total = 0
    open_starts: list[tuple[int, str | None]] = []
    sizes: dict[str, int] = {}
    try:
        for ev in yaml.parse(text, Loader=_BaseLoader):
            if isinstance(ev, yaml.AliasEvent):
                if ev.anchor not in sizes:
                    if any(a == ev.anchor for _, a in open_starts):
                        raise PipelineError(f"YAML alias '*{ev.anchor}' refers to a node that contains it "
                                            "(a recursive structure)", file=file, line=ev.start_mark.line + 1)
                    continue  # undefined: the loader reports it with its line
                total += sizes[ev.anchor]
            elif isinstance(ev, yaml.ScalarEvent):
                total += 1
                if ev.anchor:
                    sizes[ev.anchor] = 1
            elif isinstance(ev, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
                total += 1
                open_starts.append((total - 1, ev.anchor))
                if len(open_starts) > MAX_DEPTH:
                    raise PipelineError(f"YAML nested deeper than {MAX_DEPTH} levels", file=file,
                                        line=ev.start_mark.line + 1)
            elif isinstance(ev, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
                start, anchor = open_starts.pop()
                if anchor:
                    sizes[anchor] = total - start
            else:
                continue
            if total > MAX_NODES:
                raise PipelineError(
                    f"YAML {what} too large: more than {MAX_NODES} nodes once its aliases (*name) are "
                    "expanded (an alias bomb?)", file=file, line=ev.start_mark.line + 1)
    except yaml.YAMLError:
        return  # the loader reports it, with its line


def _construct_mapping(loader: _LineLoader, node: yaml.MappingNode) -> LineDict:
    loader.flatten_mapping(node)
    out = LineDict()
    out.line = node.start_mark.line + 1
    out.pos = (node.start_mark.line, node.start_mark.column)
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"a mapping key must be a plain value, not a {type(key).__name__}",
                key_node.start_mark) from None
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key '{key}'", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=True)
        out.lines[key] = key_node.start_mark.line + 1
    return out


_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_yaml(text: str, file: str | None = None) -> Any:
    check_yaml_size(text, file)
    try:
        return yaml.load(text, Loader=_LineLoader)  # noqa: S506 - SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else None
        raise PipelineError(f"YAML syntax error: {exc.problem or exc}", file=file, line=line) from exc
    except yaml.YAMLError as exc:
        raise PipelineError(f"YAML error: {exc}", file=file) from exc
    except RecursionError as exc:
        raise PipelineError(f"YAML nested too deeply (more than {MAX_DEPTH} levels)", file=file) from exc


def parse_value(text: str) -> Any:
    """A command-line value, read as YAML (``3``, ``0.5``, ``true``, ``[1, 2]``, ``name``)."""
    check_yaml_size(text, what="value")
    try:
        return yaml.load(text, Loader=_BaseLoader)  # noqa: S506 - SafeLoader
    except yaml.YAMLError:
        return text


def parse_assignment(text: str, what: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise PipelineError(f"{what} expects KEY=VALUE, got '{text}'")
    return key.strip(), parse_value(value)


# ---------------------------------------------------------------------------------------
# Variables

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


def value_size(value: Any, limit: int = MAX_NODES) -> int:
    """Nodes in ``value`` counted as a tree (a list or mapping shared twice counts twice, as YAML
    aliases construct shared objects); stops counting past ``limit``."""
    n, todo = 0, [value]
    while todo and n <= limit:
        v = todo.pop()
        n += 1
        if isinstance(v, dict):
            todo.extend(v.keys())
            todo.extend(v.values())
        elif isinstance(v, (list, tuple)):
            todo.extend(v)
        elif isinstance(v, str):
            n += len(v) // 1000  # a long string costs like a few nodes
    return n


class _Budget:
    """What variable substitution may still expand (``MAX_NODES`` for a whole spec)."""

    def __init__(self, left: int = MAX_NODES) -> None:
        self.left = left

    def spend(self, value: Any, file, line) -> None:
        self.left -= value_size(value, self.left)
        if self.left < 0:
            raise PipelineError(f"variables expand past {MAX_NODES} nodes (an alias or variable bomb?)",
                                file=file, line=line)


def substitute(value: Any, variables: dict[str, Any], file: str | None, line: int | None,
               budget: _Budget | None = None) -> Any:
    budget = budget or _Budget()
    if isinstance(value, str):
        whole = _VAR.fullmatch(value)
        if whole:
            out = _lookup(whole.group(1), variables, file, line)
            budget.spend(out, file, line)
            return out
        if "${" not in value:
            return value

        def one(m):
            text = str(_lookup(m.group(1), variables, file, line))
            budget.spend(text, file, line)
            return text

        return _VAR.sub(one, value)
    budget.spend(None, file, line)
    if isinstance(value, LineDict):
        out = LineDict({k: substitute(v, variables, file, value.lines.get(k, line), budget) for k, v in value.items()})
        out.line, out.lines, out.pos = value.line, dict(value.lines), value.pos
        return out
    if isinstance(value, dict):
        return {k: substitute(v, variables, file, line, budget) for k, v in value.items()}
    if isinstance(value, list):
        return [substitute(v, variables, file, line, budget) for v in value]
    return value


def _lookup(name: str, variables: dict[str, Any], file, line):
    if name not in variables:
        hint = did_you_mean(name, variables)
        raise PipelineError(f"unknown variable '${{{name}}}'{hint} (set it with --var {name}=VALUE)",
                            file=file, line=line)
    return variables[name]


# ---------------------------------------------------------------------------------------
# Spec


@dataclass
class StageEntry:
    index: int
    type: str
    name: str
    options: dict[str, Any]
    line: int | None
    option_lines: dict[str, int] = dc_field(default_factory=dict)
    cls: type[Stage] | None = None
    config: Any = None
    enabled: bool = True  # the reserved option ``enabled: false`` keeps a stage in the spec but skips it
    #: the pipeline file's folder: relative ``InputPath`` options written in the file are read from there
    base_dir: str | None = None
    #: options whose value is a path as given, not read from ``base_dir``: set by ``--set``, or the whole
    #: value a ``${VAR}`` from the command line (``--var``, ``--input``) or the file's own ``${input}``
    as_given: set[str] = dc_field(default_factory=set)

    def build(self) -> Stage:
        return self.cls(self.config, name=self.name)


@dataclass
class Pipeline:
    name: str
    file: str | None
    vars: dict[str, Any]
    stages: list[StageEntry]
    description: str = ""

    @property
    def run_name(self) -> str:
        """The run folder's name: the input mesh's stem when there is one (made one safe path
        component, ``safe_stem``), else the pipeline's ``name`` (checked by ``parse_spec``)."""
        value = self.vars.get("input")
        if value:
            return safe_stem(Path(str(value)).stem)
        return self.name


def safe_stem(stem: str) -> str:
    """A file stem as a run folder name: one safe path component (``stage.name_problem``).

    Control characters and separators become ``_``, leading dots too (``..`` -> ``__``),
    an empty stem is ``_``, and a long one is cut to ``MAX_NAME_BYTES`` bytes."""
    from .stage import MAX_NAME_BYTES

    out = "".join("_" if ord(c) < 32 or ord(c) == 127 or c in "/\\" else c for c in str(stem))
    dots = len(out) - len(out.lstrip("."))
    out = "_" * dots + out[dots:]
    raw = out.encode("utf-8", "surrogateescape")
    if len(raw) > MAX_NAME_BYTES:
        out = raw[:MAX_NAME_BYTES].decode("utf-8", "ignore")
    return out or "_"


def read_spec(
    path: str | os.PathLike,
    variables: dict[str, Any] | None = None,
    overrides: list[tuple[str, Any]] | None = None,
) -> tuple[Pipeline, list[RelupipeError]]:
    """Parse a pipeline file and validate every stage; return the pipeline and all problems."""
    file = str(path)
    p = Path(path)
    if not p.is_file():
        raise PipelineError("pipeline file not found", file=file)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PipelineError(f"cannot read pipeline: {exc}", file=file) from exc
    return parse_spec(text, file=file, variables=variables, overrides=overrides)


def parse_spec(
    text: str,
    file: str | None = None,
    variables: dict[str, Any] | None = None,
    overrides: list[tuple[str, Any]] | None = None,
) -> tuple[Pipeline, list[RelupipeError]]:
    doc = load_yaml(text, file)
    if isinstance(doc, list):  # a bare list of stages: the 'stages' of a pipeline with no name or vars
        bare = LineDict(stages=doc)
        bare.line, bare.lines = 1, {"stages": 1}
        doc = bare
    if not isinstance(doc, dict):
        raise PipelineError("a pipeline is a YAML list of stages, or a mapping with a 'stages' list",
                            file=file, line=1)
    lines = getattr(doc, "lines", {})
    unknown = set(doc) - {"name", "description", "vars", "stages"}
    if unknown:
        key = sorted(unknown)[0]
        raise PipelineError(f"unknown top-level key '{key}' (allowed: name, description, vars, stages)",
                            file=file, line=lines.get(key))
    spec_vars = doc.get("vars") or {}
    if not isinstance(spec_vars, dict):
        raise PipelineError("'vars' must be a mapping", file=file, line=lines.get("vars"))
    base_dir = os.path.dirname(file) if file else None
    if isinstance(spec_vars.get("input"), str):  # the file's input mesh: relative to the file's folder
        spec_vars = {**spec_vars, "input": relative_to(base_dir, spec_vars["input"])}
    all_vars = {**spec_vars, **(variables or {})}
    stages_doc = doc.get("stages")
    if not isinstance(stages_doc, list) or not stages_doc:
        raise PipelineError("'stages' must be a non-empty list", file=file, line=lines.get("stages", 1))
    if len(stages_doc) > MAX_STAGES:
        raise PipelineError(f"more than {MAX_STAGES} stages", file=file,
                            line=getattr(stages_doc[MAX_STAGES], "line", None) or lines.get("stages"))

    entries, problems = stage_entries(stages_doc, file, overrides, variables=all_vars,
                                      line=lines.get("stages", 1), base_dir=base_dir,
                                      as_given_vars=set(variables or {}) | {"input"})
    initial = set(INITIAL_STATE) | ({"input_path"} if all_vars.get("input") else set())
    problems += check_dataflow(entries, initial, file)[0]
    if doc.get("name") is not None:
        name = str(doc["name"])
        problem = name_problem(name, "the pipeline's name (the run folder's name without an input)")
        if problem:  # the run folder is OUT/<name>: it must stay inside OUT
            problems.insert(0, PipelineError(problem, file=file, line=lines.get("name"), field="name"))
            name = safe_stem(name)
    else:
        name = safe_stem(Path(file or "pipeline").stem)
    pipeline = Pipeline(name=name, file=file,
                        vars=all_vars, stages=entries, description=str(doc.get("description") or ""))
    return pipeline, problems


def relative_to(base_dir: str | None, value: str) -> str:
    """``value`` (a path) read from ``base_dir`` when it is relative: ``base_dir/value``, made
    shorter (``pipelines/../samples`` -> ``samples``) where that names the same file."""
    if not value or not base_dir or os.path.isabs(value):
        return value
    joined = os.path.join(base_dir, value)
    short = os.path.normpath(joined)
    return short if os.path.realpath(short) == os.path.realpath(joined) else joined


def stage_entries(specs: list, file: str | None = None, overrides: list[tuple[str, Any]] | None = None, *,
                  variables: dict[str, Any] | None = None, line: int | None = None,
                  base_dir: str | None = None, as_given_vars: set[str] | frozenset = frozenset(),
                  ) -> tuple[list[StageEntry], list[RelupipeError]]:
    """Resolve and validate a list of stage mappings (``{type, name?, options...}``): a spec's
    ``stages`` (``${VAR}`` replaced from ``variables``), or the chains of a stage that runs
    stages; ``overrides`` as ``--set``. Relative ``InputPath`` options are read from ``base_dir``
    (the pipeline file's folder) unless set by ``--set`` or their whole value is a ``${VAR}`` of
    ``as_given_vars`` (the command line's, and ``input``, which ``parse_spec`` already read from
    the file's folder). Returns the entries and every problem found."""
    problems: list[RelupipeError] = []
    entries: list[StageEntry] = []
    budget = _Budget()
    for i, raw in enumerate(specs):
        at = getattr(raw, "line", line)
        if not isinstance(raw, dict) or "type" not in raw:
            problems.append(PipelineError(f"stage #{i + 1} must be a mapping with a 'type'", file=file, line=at))
            continue
        as_given = {k for k, v in raw.items() if isinstance(v, str) and _VAR.fullmatch(v)
                    and _VAR.fullmatch(v).group(1) in as_given_vars}
        if variables is not None:
            try:
                raw = substitute(raw, variables, file, at, budget)
            except PipelineError as exc:
                problems.append(exc)
                continue
        opts = {k: v for k, v in raw.items() if k not in ("type", "name")}
        entries.append(StageEntry(
            index=i, type=str(raw["type"]), name=str(raw.get("name") or raw["type"]), options=opts,
            line=at, option_lines=dict(getattr(raw, "lines", {})), base_dir=base_dir,
            as_given=as_given,
        ))
    for key, value in overrides or []:
        try:
            _apply_override(entries, key, value)
        except PipelineError as exc:
            problems.append(exc.located(file=file))
    for e in entries:
        problems.extend(_validate_entry(e, file, variables))
    return entries, problems


#: Where the stage now running is recorded (``run`` sets it: ``.stage`` in the partial folder),
#: so whoever kills a run that ran out of time can say where it was; and the face limit.
_RUN_CONTEXT: dict[str, Any] = {"stage_file": None, "stack": [], "max_faces": None}
STAGE_FILE = ".stage"
#: Peak memory per face of the largest mesh, for the default --max-faces: pipelines/polycube.yaml
#: on trimesh's 81,920-face icosphere (subdivisions=6) peaked at 1.19 GB RSS (14.6 kB per face).
BYTES_PER_FACE = 16_000


def _record_stage() -> None:
    path = _RUN_CONTEXT["stage_file"]
    if path is not None:
        try:
            Path(path).write_text(" > ".join(_RUN_CONTEXT["stack"]))
        except OSError:
            pass


def stage_of(partial: str | os.PathLike) -> str | None:
    """The stage a run in ``partial`` was in (``outer > inner`` for stages inside best_of)."""
    try:
        return (Path(partial) / STAGE_FILE).read_text().strip() or None
    except OSError:
        return None


def outside_stages(partial: str | os.PathLike) -> str:
    """Where a run in ``partial`` was when no stage was running (``stage_of`` is None), for an
    error that says so: before its first stage (reading the pipeline, preparing the run), or
    between stages / after the last one (checking and writing its files)."""
    try:
        (Path(partial) / STAGE_FILE).stat()
    except OSError:
        return "before its first stage started"
    return "between stages or after the last one (checking and writing the run's files)"


def available_memory() -> int | None:
    """Bytes this process may still use: MemAvailable, or the cgroup's limit when lower."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        if limit.isdigit():
            left = int(limit) - used
            avail = left if avail is None else min(avail, left)
    except (OSError, ValueError):
        pass
    return avail


def default_max_faces() -> int | None:
    avail = available_memory()
    return None if avail is None else max(1000, avail // BYTES_PER_FACE)


def _check_faces(state: State, stage: str) -> None:
    limit = _RUN_CONTEXT["max_faces"]
    if not limit:
        return
    for attr in ("input_mesh", "mesh", "cut_mesh", "polycube"):
        n = getattr(getattr(state, attr, None), "n_faces", 0) or 0
        if n > limit:
            need = n * BYTES_PER_FACE
            need_text = f"{need / 2 ** 30:.1f} GB" if need >= 2 ** 29 else f"{need / 2 ** 20:.0f} MB"
            raise StageError(f"{attr} has {n:,} faces, more than the limit of {limit:,} (--max-faces; the "
                             f"default pipeline needs about {need_text} at this size); refusing before it "
                             "runs out of memory", stage=stage, field="max_faces")


# ---------------------------------------------------------------------------------------
# The state contract: what each stage reads must have been written before


#: State attributes every run starts with (``input_path`` too when ``${input}`` is set).
INITIAL_STATE = ("out_dir", "run_name", "device", "seed", "vars", "metrics", "files", "extras",
                 "current_stage", "log")


def check_dataflow(entries: list[StageEntry], available: set[str], file: str | None = None,
                   line: int | None = None) -> tuple[list[RelupipeError], set[str]]:
    """Problems where a stage ``reads`` an attribute that no earlier stage ``writes`` (nor the
    initial state has), stages inside ``nested_chains`` included (each chain from what is
    available before the stage); returns them and what is available after ``entries``."""
    problems: list[RelupipeError] = []
    available = set(available)
    for e in entries:
        if e.cls is None or not e.enabled:
            continue
        for attr in e.cls.reads:
            if attr not in available:
                problems.append(PipelineError(
                    f"reads '{attr}', which no earlier stage writes (add a stage that writes it before this one)",
                    file=file, line=e.line or line, stage=e.name, field=attr))
                available.add(attr)  # once
        after_chains = None
        for chain in e.cls.nested_chains(e.config) if e.config is not None else []:
            inner, got = check_dataflow(chain, available, file, e.line or line)
            problems += [p for p in inner if str(p) not in {str(q) for q in problems}]
            after_chains = got if after_chains is None else after_chains & got
        available |= set(e.cls.writes) | (after_chains or set())
    return problems, available


#: Attributes any stage may touch (the run's own bookkeeping), besides what it declares.
_INFRASTRUCTURE = frozenset({"out_dir", "run_name", "device", "seed", "metrics", "files", "extras",
                             "current_stage", "log"})
_TRACK: dict[str, Any] = {"reads": None, "violations": []}


def _tracked_getattribute(self, name):
    reads = _TRACK["reads"]
    if reads is not None and name in _STATE_FIELDS:
        reads.add(name)
    return object.__getattribute__(self, name)


def _tracked_setattr(self, name, value):
    writes = _TRACK.get("writes")
    if writes is not None and name in _STATE_FIELDS:
        writes.add(name)
    object.__setattr__(self, name, value)


_STATE_FIELDS = frozenset(State.__dataclass_fields__)
_TrackedState = type("TrackedState", (State,), {"__getattribute__": _tracked_getattribute,
                                                "__setattr__": _tracked_setattr})


def undeclared_reads() -> list[tuple[str, str, list[str]]]:
    """(stage name, stage type, attributes) read (or, as ``'wrote NAME'``, set) without being
    declared, in the runs of this process made with ``RELUPIPE_CHECK_READS=1``."""
    return list(_TRACK["violations"])


def run_stages(entries: list[StageEntry], state: State, timing: dict[str, float] | None = None,
               log: Callable[[str], None] | None = None) -> None:
    """Run validated stage entries on ``state`` in order; errors name the stage."""
    entries = [e for e in entries if e.enabled]
    n = len(entries)
    stack = _RUN_CONTEXT["stack"]
    for k, entry in enumerate(entries, 1):
        stage = entry.build()
        state.current_stage = entry.name
        if log:
            log(f"[{k}/{n}] {entry.name}")
        stack.append(entry.name)
        _record_stage()
        tracking = os.environ.get("RELUPIPE_CHECK_READS") == "1" and not entry.cls.nested_chains(entry.config)
        if tracking:
            if type(state) is State:
                state.__class__ = _TrackedState
            _TRACK["reads"], _TRACK["writes"] = set(), set()
        t0 = time.perf_counter()
        try:
            stage.run(state)
            if tracking:
                declared = set(entry.cls.reads) | set(entry.cls.reads_optional) | set(entry.cls.writes)
                extra = sorted(_TRACK["reads"] - declared - _INFRASTRUCTURE)
                extra += [f"wrote {w}" for w in sorted(_TRACK["writes"] - set(entry.cls.writes) - _INFRASTRUCTURE)]
                if extra:
                    _TRACK["violations"].append((entry.name, entry.type, extra))
            _check_faces(state, entry.name)
        except RelupipeError as exc:
            raise exc.located(stage=entry.name)
        except (KeyboardInterrupt, SystemExit):
            raise
        except MemoryError as exc:
            raise StageError(f"out of memory ({exc or 'MemoryError'}); try --max-faces or a coarser mesh",
                             stage=entry.name) from exc
        except Exception as exc:
            raise StageError(f"{type(exc).__name__}: {exc}", stage=entry.name) from exc
        finally:
            if tracking:
                _TRACK["reads"] = _TRACK["writes"] = None
            if stack and stack[-1] == entry.name:
                stack.pop()
            _record_stage()
        if timing is not None:
            # a repeated name gets its occurrence number, as --set name#k counts them
            key, j = entry.name, 1
            while key in timing:
                j += 1
                key = f"{entry.name}#{j}"
            timing[key] = time.perf_counter() - t0
    state.current_stage = None


def _nested_specs(value: Any) -> list[list[dict]]:
    """Stage mappings inside an option value: lists of mappings with a 'type' (stages that run
    stages, such as best_of), found in lists of such lists and in mappings too, in document
    order; grouped by the YAML node they come from (a ``*alias`` makes copies of one stage)."""
    def walk(v: Any) -> list[dict]:
        out: list[dict] = []
        if isinstance(v, list):
            for x in v:
                if isinstance(x, dict) and "type" in x:
                    out.append(x)
                out.extend(walk(x))
        elif isinstance(v, dict):
            for x in v.values():
                out.extend(walk(x))
        return out

    groups: dict[Any, list[dict]] = {}
    for d in walk(value):
        groups.setdefault(getattr(d, "pos", None) or id(d), []).append(d)
    return list(groups.values())


def _spec_name(group: list[dict]) -> str:
    return str(group[0].get("name") or group[0]["type"])


def _named(items: list, name_of, type_of, base: str) -> list:
    """``items`` whose name is ``base``, or, when none is, whose type is."""
    return [x for x in items if name_of(x) == base] or [x for x in items if type_of(x) == base]


def _kth(items: list, name_of, type_of, target: str, key: str, where: str = ""):
    """``NAME#k``: the k-th (1-based) of ``items`` named or typed NAME, in document order."""
    base, _, k = target.partition("#")
    matches = [x for x in items if name_of(x) == base or type_of(x) == base]
    if not k.isdigit() or not 1 <= int(k) <= len(matches):
        raise PipelineError(f"--set {key}: no stage '{target}'{where}"
                            + (f" (there are {len(matches)}: {base}#1 to {base}#{len(matches)})" if matches else ""))
    return matches[int(k) - 1]


def _address(items: list, item, name_of, type_of, prefix: str = "") -> str:
    """How ``--set`` names ``item`` among ``items``: its name when that picks it alone, else NAME#k."""
    name = name_of(item)
    if _named(items, name_of, type_of, name) == [item]:
        return prefix + name
    same = [x for x in items if name_of(x) == name or type_of(x) == name]
    return f"{prefix}{name}#{same.index(item) + 1}"


def _apply_override(entries: list[StageEntry], key: str, value: Any) -> None:
    """``--set TARGET.OPTION=VALUE``. TARGET is a stage's name (or type, when no stage has that
    name), the pipeline's own stages and those inside stages that run stages (best_of) alike;
    when it names more than one, the override is refused with each one's address: ``NAME#k``
    (the k-th stage of the pipeline's list named or typed NAME) or ``OUTER/NAME[#k]`` (inside
    the pipeline's stage OUTER)."""
    target, dot, option = key.partition(".")
    if not dot or not option:
        raise PipelineError(f"--set expects STAGE.OPTION=VALUE, got '{key}'")
    e_name, e_type = (lambda e: e.name), (lambda e: e.type)
    s_type = (lambda g: str(g[0]["type"]))
    outer_target, slash, inner = target.rpartition("/")
    if slash:  # OUTER/NAME[#k]: a stage inside the pipeline's stage OUTER
        if "#" in outer_target:
            outer = _kth(entries, e_name, e_type, outer_target, key)
        else:
            outers = _named(entries, e_name, e_type, outer_target)
            if len(outers) != 1:
                hint = did_you_mean(outer_target, [e.name for e in entries])
                raise PipelineError(f"--set {key}: no stage named '{outer_target}'{hint}" if not outers else
                                    f"--set {key}: '{outer_target}' names {len(outers)} stages; say which: "
                                    + ", ".join(f"{_address(entries, e, e_name, e_type)}/{inner}" for e in outers))
            outer = outers[0]
        specs = _nested_specs(outer.options)
        where = f" inside '{outer.name}'"
        if "#" in inner:
            found = [_kth(specs, _spec_name, s_type, inner, key, where)]
        else:
            found = _named(specs, _spec_name, s_type, inner)
            if not found:
                hint = did_you_mean(inner, [_spec_name(d) for d in specs])
                raise PipelineError(f"--set {key}: no stage named '{inner}'{where}{hint}")
            if len(found) > 1:
                raise PipelineError(f"--set {key}: '{inner}' names {len(found)} stages{where}; say which: "
                                    + ", ".join(_address(specs, d, _spec_name, s_type, f"{outer_target}/")
                                                for d in found))
        for spec in found[0]:
            _set_option(spec, option, value, key, stage=_spec_name(found[0]), skip=("type", "name"))
        return
    if "#" in target:  # name#k picks the k-th stage of the pipeline's list of that name (1-based)
        matches = [_kth(entries, e_name, e_type, target, key)]
    else:
        # every stage, the pipeline's own and those inside its stages, as (outer entry or None, entry or spec)
        every = [(None, e) for e in entries] + [(e, d) for e in entries for d in _nested_specs(e.options)]
        name_of = (lambda x: x[1].name if x[0] is None else _spec_name(x[1]))
        type_of = (lambda x: x[1].type if x[0] is None else s_type(x[1]))
        found = _named(every, name_of, type_of, target)
        if not found:
            hint = did_you_mean(target, [name_of(x) for x in every])
            raise PipelineError(f"--set {key}: no stage named '{target}'{hint}")
        if len(found) > 1:
            def address(x):
                outer, item = x
                if outer is None:  # NAME alone is what is ambiguous: NAME#k
                    same = [e for e in entries if e.name == target or e.type == target]
                    return f"{target}#{same.index(item) + 1}"
                prefix = _address(entries, outer, e_name, e_type) + "/"
                return _address(_nested_specs(outer.options), item, _spec_name, s_type, prefix)

            def line(x):
                at = x[1].line if x[0] is None else getattr(x[1][0], "line", None)
                return f" (line {at})" if at else ""

            raise PipelineError(f"--set {key}: '{target}' names {len(found)} stages; say which: "
                                + ", ".join(f"{address(x)}.{option}{line(x)}" for x in found))
        outer, item = found[0]
        if outer is not None:
            for spec in item:
                _set_option(spec, option, value, key, stage=_spec_name(item), skip=("type", "name"))
            return
        matches = [item]
    entry = matches[0]
    _set_option(entry.options, option, value, key, stage=entry.name)
    entry.as_given.add(option.split(".")[0])  # a command-line path: from the working directory


def _set_option(options: dict, option: str, value: Any, key: str, *, stage: str,
                skip: tuple[str, ...] = ()) -> None:
    parts = option.split(".")
    if parts[0] in skip:
        raise PipelineError(f"--set {key}: '{parts[0]}' is not an option", stage=stage)
    node: Any = options
    for part in parts[:-1]:
        if isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        elif isinstance(node, dict):
            node = node.setdefault(part, {})
        else:
            raise PipelineError(f"--set {key}: cannot descend into '{part}'", stage=stage)
    last = parts[-1]
    if isinstance(node, list) and last.isdigit() and int(last) < len(node):
        node[int(last)] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise PipelineError(f"--set {key}: cannot set '{last}'", stage=stage)


def _validate_entry(entry: StageEntry, file: str | None, variables: dict[str, Any] | None = None,
                    ) -> list[RelupipeError]:
    try:
        cls = registry.resolve(entry.type, "stage")
    except PipelineError as exc:
        return [exc.located(file=file, line=entry.line, stage=entry.name)]
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        return [PipelineError(f"'{entry.type}' is not a relupipe Stage class", file=file,
                              line=entry.line, stage=entry.name, field="type")]
    entry.cls = cls
    options = dict(entry.options)
    enabled = options.pop("enabled", True)
    if not isinstance(enabled, bool):
        return [PipelineError(f"'enabled' must be true or false (got {enabled!r})", file=file,
                              line=entry.option_lines.get("enabled", entry.line), stage=entry.name,
                              field="enabled")]
    entry.enabled = enabled
    try:
        entry.config = cls.Config.model_validate(options)
    except ValidationError as exc:
        return [pydantic_problem(err, cls.Config, file=file, stage=entry.name,
                                 line_of=lambda k: entry.option_lines.get(k, entry.line),
                                 loc_line=lambda loc: nested_line(entry.options, loc,
                                                                  entry.option_lines.get(loc[0], entry.line)))
                for err in exc.errors()]
    problems: list[RelupipeError] = []
    for name in input_fields(cls.Config):  # input files written in the pipeline: from its folder
        value = getattr(entry.config, name)
        if isinstance(value, str) and value and name not in entry.as_given:
            value = relative_to(entry.base_dir, value)
            setattr(entry.config, name, value)
        how = ""
        if not value and variables is not None and variables.get("input"):  # empty: the run's ${input}
            value, how = str(variables["input"]), " (${input})"
        if isinstance(value, str) and value and not os.path.isfile(value):
            what = "is not a file" if os.path.exists(value) else "not found"
            problems.append(PipelineError(f"input file {what}: {value}{how}", file=file, stage=entry.name,
                                          line=entry.option_lines.get(name, entry.line), field=name))
    return problems


def nested_line(options: Any, loc, default: int | None) -> int | None:
    """The YAML line of the deepest key of ``loc`` found in ``options`` (LineDicts remember
    their keys' lines; list items their own mapping's line)."""
    line, node = default, options
    for part in loc:
        if isinstance(node, LineDict) and part in node:
            line = node.lines.get(part, line)
            node = node[part]
        elif isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node):
            node = node[part]
            line = getattr(node, "line", line) or line
        else:
            break
    return line


def _model_at(config_cls, loc: tuple):
    """The pydantic model whose fields a key at ``loc`` (a path of field names and list indices
    below ``config_cls``) belongs to: the nested model of a field like ``losses: list[LossSpec]``,
    else ``config_cls``."""
    import typing

    from pydantic import BaseModel

    model = config_cls
    for part in loc:
        if isinstance(part, int):
            continue
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return config_cls
        todo, found = [field.annotation], None
        while todo and found is None:
            t = todo.pop()
            if isinstance(t, type) and issubclass(t, BaseModel):
                found = t
            else:
                todo.extend(typing.get_args(t))
        if found is None:
            return config_cls
        model = found
    return model


def pydantic_problem(err: dict, config_cls, *, file, stage, line_of: Callable[[Any], int | None],
                     loc_line: Callable[[tuple], int | None] | None = None):
    """Turn one pydantic error into a one-line PipelineError with the YAML line (the nested
    key's own line when ``loc_line`` can find it)."""
    from .stage import COMPONENT_ERROR

    raw_loc = tuple(err.get("loc", ()))
    loc = [str(x) for x in raw_loc]
    field = ".".join(loc) if loc else None
    line = line_of(loc[0]) if loc else line_of(None)
    if loc_line is not None and raw_loc:
        line = loc_line(raw_loc) or line
    if err.get("type") == COMPONENT_ERROR:  # inside a loss's / an initializer's own options
        ctx = err.get("ctx") or {}
        known = list(ctx.get("known") or [])
        if ctx.get("is_type"):
            msg = ctx.get("message", "unknown type")
        elif ctx.get("inner") == "extra_forbidden":
            hint = did_you_mean(loc[-1], known) if loc else ""
            msg = (f"unknown option of {ctx.get('what')}{hint} (its options: {', '.join(known) or 'none'})")
        else:
            msg = f"{ctx.get('what')}: {ctx.get('message', 'invalid value')}"
            if err.get("input") is not None:
                msg += f" (got {err['input']!r})"
        return PipelineError(msg, file=file, line=line, stage=stage, field=field)
    if err.get("type") == "extra_forbidden":
        model = _model_at(config_cls, raw_loc[:-1])
        known = list(model.model_fields)
        options = f"; options: {', '.join(known) or '(none)'}"
        if model is not config_cls and "options" in known:  # e.g. a loss spec: type, weight, ramp, options
            what = model.__name__.removesuffix("Spec").lower()  # LossSpec: a loss
            options += f" (a {what}'s own options go under 'options')"
        hint = did_you_mean(loc[-1], known, options) if loc else options
        msg = f"unknown option{hint}"
    else:
        msg = err.get("msg", "invalid value")
        if err.get("type") == "value_error":  # a validator's own message says what was wrong
            msg = msg.removeprefix("Value error, ")
        elif "input" in err and err.get("type") != "missing":
            msg += f" (got {err['input']!r})"
    return PipelineError(msg, file=file, line=line, stage=stage, field=field)


# ---------------------------------------------------------------------------------------
# Runner


def run(
    pipeline: Pipeline,
    out_root: str | os.PathLike,
    *,
    device: str = "cpu",
    seed: int = 0,
    log: Callable[[str], None] | None = None,
    timeout: float | None = None,
    max_faces: int | None = None,
) -> Path:
    """Run every stage; results land in ``out_root/<run_name>`` only if all stages succeed.

    The run writes into a hidden partial folder that replaces the final one at the end, so an
    earlier result is never lost or mixed with a failed run's files. ``timeout`` (seconds):
    the run goes on in a child process that is killed when it runs longer (StageError naming
    the stage it was in; its partial folder is removed). ``max_faces``: a StageError as soon as
    a stage leaves a mesh with more faces (None: what the available memory holds at
    ``BYTES_PER_FACE``; 0: no limit).
    """
    if timeout:
        return _run_with_timeout(pipeline, out_root, timeout, device=device, seed=seed, log=log,
                                 max_faces=max_faces)
    log = log or (lambda msg: None)
    out_root = Path(out_root)
    final, partial = _prepare_out(out_root, pipeline.run_name)
    saved = dict(_RUN_CONTEXT)
    if max_faces is None:
        max_faces = default_max_faces()
    _RUN_CONTEXT.update(stage_file=partial / STAGE_FILE, stack=[], max_faces=max_faces or None)
    input_value = pipeline.vars.get("input")
    state = State(out_dir=partial, run_name=pipeline.run_name, device=device, seed=seed,
                  vars=dict(pipeline.vars), input_path=Path(str(input_value)) if input_value else None,
                  log=log)
    timing: dict[str, float] = {}
    try:
        run_stages(pipeline.stages, state, timing, log)
        from .outputs import check_outputs

        check_outputs(partial, state.metrics,
                      input_faces=getattr(state.input_mesh, "n_faces", None))  # before the swap
        state.metrics["timing_s"] = {**timing, "total": sum(timing.values())}
        state.metrics.setdefault("run", {}).update(
            {"pipeline": pipeline.name, "pipeline_file": pipeline.file, "device": device, "seed": seed,
             "input": str(input_value) if input_value else None})
        write_json(state.path("metrics.json"), state.metrics)
        _RUN_CONTEXT["stage_file"] = None
        (partial / STAGE_FILE).unlink(missing_ok=True)
        write_json(partial / "run.json", {"status": "complete", "files": sorted(set(state.files))})
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        _RUN_CONTEXT.update(saved)
    _swap_into_place(partial, final)
    return final


def _error_payload(exc: BaseException) -> tuple:
    if isinstance(exc, RelupipeError):
        return ("relupipe", type(exc).__name__, exc.message, exc.file, exc.line, exc.stage, exc.field)
    return ("other", type(exc).__name__, str(exc))


def _raise_payload(payload: tuple):
    from . import errors

    if payload[0] == "relupipe":
        _, cls_name, message, file, line, stage, field = payload
        cls = getattr(errors, cls_name, RelupipeError)
        raise cls(message, file=file, line=line, stage=stage, field=field)
    _, cls_name, message = payload
    if cls_name == "KeyboardInterrupt":
        raise KeyboardInterrupt
    raise RelupipeError(f"{cls_name}: {message}")


def _run_with_timeout(pipeline: Pipeline, out_root, timeout: float, *, device, seed, log, max_faces) -> Path:
    """``run`` in a forked child, killed (with everything it runs: C code, threads) past ``timeout``."""
    import multiprocessing as mp
    import signal as _signal

    if "fork" not in mp.get_all_start_methods():  # pragma: no cover - Windows
        raise PipelineError("--timeout needs the 'fork' start method (Linux, macOS)")
    ctx = mp.get_context("fork")
    receiver, sender = ctx.Pipe(duplex=False)

    def child() -> None:
        try:
            path = run(pipeline, out_root, device=device, seed=seed, log=log, max_faces=max_faces)
            sender.send(("ok", str(path)))
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            sender.send(("error", _error_payload(exc)))

    proc = ctx.Process(target=child, name="relupipe-run")
    proc.start()
    sender.close()
    partial = Path(out_root) / f".{pipeline.run_name}.partial-{proc.pid}"
    try:
        ready = receiver.poll(timeout)
        message = None
        if ready:
            try:
                message = receiver.recv()
            except EOFError:
                message = None
        proc.join(5 if message else 1)
        if message is None and proc.exitcode is None and not ready:  # out of time
            where = stage_of(partial)
            when = "" if where else f" {outside_stages(partial)}"
            proc.kill()
            proc.join()
            shutil.rmtree(partial, ignore_errors=True)
            raise StageError(f"timed out after {timeout:g} s{when} (--timeout); the run was stopped and "
                             "nothing of it was kept", stage=where)
        if message is None:
            where = stage_of(partial)
            proc.join()
            shutil.rmtree(partial, ignore_errors=True)
            code = proc.exitcode
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            raise StageError(f"the run's process died ({how})", stage=where)
        kind, value = message
        if kind == "ok":
            return Path(value)
        _raise_payload(value)
    except KeyboardInterrupt:
        if proc.is_alive():
            os.kill(proc.pid, _signal.SIGINT)  # it tidies its own partial folder
            proc.join(10)
        if proc.is_alive():
            proc.kill()
            proc.join()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        receiver.close()
    raise AssertionError("unreachable")  # pragma: no cover


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # ours, from an earlier run() in this process: not in use any more
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # someone else's live process (or cannot tell): leave its folder alone
    return True


def _leftovers(out_root: Path, run_name: str, kind: str) -> list[Path]:
    """``.NAME.KIND-PID`` folders in ``out_root`` (real folders, not links) whose process is
    gone, newest first."""
    pattern = re.compile(rf"\.{re.escape(run_name)}\.{kind}-(\d+)")
    found = []
    try:
        entries = list(os.scandir(out_root))
    except OSError:
        return []
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m and entry.is_dir(follow_symlinks=False) and not _pid_alive(int(m.group(1))):
            found.append((entry.stat(follow_symlinks=False).st_mtime, Path(entry.path)))
    return [p for _, p in sorted(found, reverse=True)]


def _prepare_out(out_root: Path, run_name: str) -> tuple[Path, Path]:
    """Check where a run will land, tidy what killed runs of this name left, make the partial
    folder. Returns (final, partial); refuses (PipelineError) before any stage runs when the
    result could not be swapped in safely."""
    problem = name_problem(run_name, "run folder name")
    if problem:
        raise PipelineError(problem, field="name")
    if out_root.exists() and not out_root.is_dir():
        raise PipelineError(f"--out {out_root} is not a folder")
    try:
        out_root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PipelineError(f"cannot create the output folder {out_root}: {exc.strerror or exc}") from exc
    final = out_root / run_name
    # a kill between the swap's two renames leaves the last result displaced: put it back
    olds = _leftovers(out_root, run_name, "old")
    if olds and not os.path.lexists(final):
        os.replace(olds[0], final)
        olds = olds[1:]
    for path in olds + _leftovers(out_root, run_name, "partial"):
        shutil.rmtree(path, ignore_errors=True)
    if final.is_symlink():
        raise PipelineError(f"{final} is a symbolic link; refusing to replace it (remove it or choose "
                            "another --out)")
    if os.path.lexists(final) and not final.is_dir():
        raise PipelineError(f"{final} exists and is not a run folder; refusing to replace it "
                            "(remove it or choose another --out)")
    partial = out_root / f".{run_name}.partial-{os.getpid()}"
    if os.path.lexists(partial):
        if partial.is_symlink() or not partial.is_dir():
            partial.unlink()
        else:
            shutil.rmtree(partial)
    partial.mkdir()
    return final, partial


def _swap_into_place(partial: Path, final: Path) -> None:
    """Rename ``partial`` onto ``final`` (both inside the same output folder), the earlier
    result aside first and removed after; never follows links."""
    if partial.parent != final.parent:  # pragma: no cover - _prepare_out makes them siblings
        raise PipelineError(f"internal: {partial} and {final} are not in the same folder")
    old = None
    if final.is_symlink() or (os.path.lexists(final) and not final.is_dir()):
        raise PipelineError(f"{final} is no longer a run folder; the result stays in {partial}")
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
    os.replace(partial, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def is_complete(run_dir: str | os.PathLike) -> bool:
    """True when ``run_dir`` holds a finished run (written last, atomically)."""
    import json

    marker = Path(run_dir) / "run.json"
    try:
        return json.loads(marker.read_text()).get("status") == "complete"
    except (OSError, ValueError):
        return False

"""The stage contract.

A stage is a class with

* ``Config``: a pydantic model (``extra="forbid"``) declaring every option once; it drives
  YAML parsing, defaults, ``relupipe stages NAME`` and validation;
* ``reads`` / ``writes``: the names of the ``State`` attributes it needs and produces;
  ``reads_optional``: those it uses when an earlier stage wrote them. ``relupipe validate``
  checks that some earlier stage writes every ``reads`` (or the run starts with it:
  ``pipeline.INITIAL_STATE``); ``RELUPIPE_CHECK_READS=1`` makes runs record any attribute a stage
  reads without declaring it (``pipeline.undeclared_reads``);
* ``nested_chains(config)``: for a stage that runs stages (``best_of``), its chains of
  validated entries, checked the same way;
* ``run(state)``: does the work, reading and writing only through ``state``.

Modules defining stages import heavy libraries (torch, pymeshlab, open3d) inside ``run`` so
that listing and validating pipelines stays fast.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict


class StageConfig(BaseModel):
    """Base for stage and loss options: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


class Stage:
    Config: ClassVar[type[StageConfig]] = StageConfig
    reads: ClassVar[tuple[str, ...]] = ()
    reads_optional: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def nested_chains(cls, config) -> list[list]:
        """The stage entries this stage runs, one list per chain (none for most stages)."""
        return []

    def __init__(self, config: StageConfig | None = None, name: str | None = None) -> None:
        self.config = config if config is not None else self.Config()
        self.name = name or type(self).__name__

    def run(self, state) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config!r})"


# ---------------------------------------------------------------------------------------
# Names that become paths: one safe path component, never a way out of the run folder

#: Longest file or folder name accepted, in UTF-8 bytes (file systems allow 255; the run's
#: hidden ``.NAME.partial-PID`` / atomic ``.NAME.XXXXXXXX.tmp`` names need room around it).
MAX_NAME_BYTES = 200
#: Mesh file types ``relupipe.mesh.io.write_mesh`` writes.
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".vtu", ".vtk")
#: Picture types matplotlib writes by suffix.
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def name_problem(name: str, what: str = "name") -> str | None:
    """Why ``name`` is not one safe path component (None when it is).

    Refused: empty, ``.`` and ``..``, any path separator (``/``, ``\\``), NUL and other
    control characters (newlines included), a leading dot (hidden names are the run's
    own temporaries), more than ``MAX_NAME_BYTES`` bytes.
    """
    if not isinstance(name, str) or not name:
        return f"{what} is empty"
    if name in (".", ".."):
        return f"{what} '{name}' is not a file name (it would leave the run folder)"
    if "/" in name or "\\" in name:
        return f"{what} {name!r} has a path separator: give a plain name, written in the run folder"
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return f"{what} {name!r} has a control character (NUL, newline, ...)"
    if name.startswith("."):
        return f"{what} {name!r} starts with '.' (hidden names are reserved for the run's temporaries)"
    if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        return f"{what} is longer than {MAX_NAME_BYTES} bytes"
    return None


def _check_workers(value):
    if value != "auto" and value < 1:
        raise ValueError("workers must be 'auto' or at least 1")
    return value


#: The type of an option counting processes: at least 1, or "auto" (``relupipe.parallel.workers``).
Workers = Annotated[int | Literal["auto"], AfterValidator(_check_workers)]


def OutputName(*suffixes: str, allow_empty: bool = True):  # noqa: N802 - used as a type
    """The type of an option naming a file the stage writes in the run folder.

    ``filename: OutputName(".png") = Field("render.png", ...)``: the value must be one safe
    path component (``name_problem``) ending with one of ``suffixes`` (any, when none are
    given; compared case-insensitively); ``''`` means "do not write it" unless
    ``allow_empty=False``.
    """
    wanted = tuple(s.lower() for s in suffixes)

    def check(value: str) -> str:
        if value == "" and allow_empty:
            return value
        problem = name_problem(value, "file name")
        if problem:
            raise ValueError(problem)
        if wanted and not value.lower().endswith(wanted):
            raise ValueError(f"file name '{value}' must end with {' or '.join(wanted)} "
                             "(the formats this writer writes)")
        if value.lower() in RESERVED_FILES:
            raise ValueError(f"file name '{value}' is reserved for the run's own {value}")
        return value

    return Annotated[str, AfterValidator(check)]


#: Files the engine writes itself in every run folder.
RESERVED_FILES = ("run.json", "metrics.json")


class _InputFile:
    """The mark ``InputPath`` puts on an option's type."""

    def __repr__(self) -> str:
        return "InputPath"


INPUT_FILE = _InputFile()


def InputPath():  # noqa: N802 - used as a type
    """The type of an option naming a file the stage reads (``path: InputPath() | None``).

    The engine resolves a relative value written in the pipeline file against the file's
    folder (one given on the command line, ``--set`` or a ``${VAR}`` from ``--var`` /
    ``--input``, stays relative to the working directory) and checks, when the pipeline is
    validated, that the file exists; an empty value stands for the pipeline's ``${input}``.
    """
    return Annotated[str, INPUT_FILE]


def input_fields(config_cls: type[BaseModel]) -> list[str]:
    """The options of ``config_cls`` typed ``InputPath`` (alone or in a union, ``| None``)."""
    from typing import get_args

    def marked(ann) -> bool:
        return any(m is INPUT_FILE for m in getattr(ann, "__metadata__", ())) or any(
            marked(a) for a in get_args(ann))

    return [name for name, info in config_cls.model_fields.items()
            if any(m is INPUT_FILE for m in info.metadata) or marked(info.annotation)]


# ---------------------------------------------------------------------------------------
# Components named inside a stage's options (losses, initializers)

#: pydantic error type of a problem inside a component's own options; its context holds the
#: component (``what``: "loss 'contour'") and its option names (``known``), so the engine
#: reports it at the nested YAML line with that component's options listed.
COMPONENT_ERROR = "relupipe_component"


def check_component(kind: str, type_name: str | None, options: dict | None, *,
                    type_loc: tuple = ("type",), options_loc: tuple = ("options",)) -> None:
    """Validate a component a stage names (a loss, an initializer) and its options.

    For pydantic model validators: raises a ValidationError whose errors sit at ``type_loc``
    (unknown or wrong type) or ``options_loc + the option's own loc``, with type
    ``COMPONENT_ERROR``. Importing the component's module is all it costs (no torch for the
    built-ins)."""
    from pydantic import ValidationError
    from pydantic_core import PydanticCustomError

    from . import registry
    from .errors import PipelineError

    if type_name is None:
        return
    if options is None:  # the type alone
        options_loc = None
    try:
        cls = registry.resolve(type_name, kind)
    except PipelineError as exc:
        known = registry.names(kind)
        raise ValidationError.from_exception_data("component", [{
            "type": PydanticCustomError(COMPONENT_ERROR, "{message}", {
                "message": exc.message, "what": f"{kind} '{type_name}'", "known": known, "is_type": True}),
            "loc": type_loc, "input": type_name}]) from None
    if options_loc is None:
        return
    try:
        cls.Config.model_validate(options or {})
    except ValidationError as exc:
        known = list(cls.Config.model_fields)
        raise ValidationError.from_exception_data("component", [{
            "type": PydanticCustomError(COMPONENT_ERROR, "{message}", {
                "message": err.get("msg", "invalid value"), "inner": err.get("type"),
                "what": f"{kind} '{type_name}'", "known": known, "is_type": False}),
            "loc": tuple(options_loc) + tuple(err.get("loc", ())), "input": err.get("input")}
            for err in exc.errors()]) from None


def options_table(config_cls: type[BaseModel]) -> list[dict[str, Any]]:
    """Rows of a config model, for help texts and docs: ``name``, ``type`` (readable: ``int``,
    ``str | None``, ``list[float]``), ``default`` (JSON-able; ``None`` when ``required``),
    ``required``, ``choices`` (a ``Literal``'s values, else ``None``), ``bounds`` (``{"ge": 0, ...}``
    from ge / gt / le / lt and min_length / max_length) and ``help``."""
    from pydantic_core import PydanticUndefined, to_jsonable_python

    rows = []
    for name, info in config_cls.model_fields.items():
        ann = info.annotation
        required = info.default is PydanticUndefined and info.default_factory is None
        default = None if required else (
            info.default_factory() if info.default_factory is not None else info.default)
        rows.append({"name": name, "type": type_text(ann), "default": to_jsonable_python(default, fallback=str),
                     "required": required, "choices": literal_choices(ann),
                     "bounds": _bounds(list(info.metadata) + _annotated_metadata(ann)),
                     "help": info.description or ""})
    return rows


def type_text(ann) -> str:
    """A type as a user reads it: ``int``, ``str | None``, ``list[float]``, a ``Literal``'s value types."""
    import types
    from typing import Annotated, Literal, Union, get_args, get_origin

    origin, args = get_origin(ann), get_args(ann)
    if ann is type(None):
        return "None"
    if origin is Annotated:
        return type_text(args[0])
    if origin is Literal:
        return " | ".join(dict.fromkeys("None" if a is None else type(a).__name__ for a in args))
    if origin in (Union, types.UnionType):
        parts = dict.fromkeys(type_text(a) for a in args if a is not type(None))
        return " | ".join(list(parts) + (["None"] if type(None) in args else []))
    if origin is not None:
        name = getattr(origin, "__name__", None) or str(origin).replace("typing.", "")
        inner = ", ".join("..." if a is Ellipsis else type_text(a) for a in args)
        return f"{name}[{inner}]" if inner else name
    return getattr(ann, "__name__", None) or str(ann).replace("typing.", "")


def literal_choices(ann) -> list | None:
    """The values a ``Literal`` allows (inside ``Annotated`` / ``| None`` too), or None."""
    from typing import Literal, get_args, get_origin

    if get_origin(ann) is Literal:
        return list(get_args(ann))
    found = [c for a in get_args(ann) if get_origin(ann) is not Literal for c in (literal_choices(a) or [])]
    return found or None


def _annotated_metadata(ann) -> list:
    """Constraints inside ``Annotated[...]`` members of a union (``Annotated[float, Field(gt=0)] | None``)."""
    from typing import Annotated, get_args, get_origin

    if get_origin(ann) is Annotated:
        out = []
        for m in get_args(ann)[1:]:
            out += list(getattr(m, "metadata", None) or [m])  # a FieldInfo holds its constraints
        return out
    return [m for a in get_args(ann) for m in _annotated_metadata(a)] if get_origin(ann) is not None else []


_BOUND_KEYS = ("ge", "gt", "le", "lt", "min_length", "max_length")


def _bounds(metadata: list) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in metadata:
        for key in _BOUND_KEYS:
            value = getattr(m, key, None)
            if isinstance(value, (int, float)) and not isinstance(value, bool) and key not in out:
                out[key] = value
    return out


def bounds_text(bounds: dict[str, Any]) -> str:
    """``>= 0, <= 10000`` from ``{"ge": 0, "le": 10000}``; lengths as ``at least 1 item``."""
    signs = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    parts = [f"{signs[k]} {bounds[k] if isinstance(bounds[k], int) else format(bounds[k], 'g')}"
             for k in ("gt", "ge", "lt", "le") if k in bounds]
    parts += [f"at {w} {bounds[k]} item{'s' * (bounds[k] != 1)}"
              for k, w in (("min_length", "least"), ("max_length", "most")) if k in bounds]
    return ", ".join(parts)

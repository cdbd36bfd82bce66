"""The stage contract.

A stage is a class with

* ``Config``: a pydantic model (``extra="forbid"``) declaring every option once; it drives
  YAML parsing, defaults, ``relupipe stages NAME`` and validation;
* ``reads`` / ``writes``: the names of the ``State`` attributes it consumes and produces;
* ``run(state)``: does the work, reading and writing only through ``state``.

Modules defining stages import heavy libraries (torch, pymeshlab, open3d) inside ``run`` so
that listing and validating pipelines stays fast.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar

from pydantic import AfterValidator, BaseModel, ConfigDict


class StageConfig(BaseModel):
    """Base for stage and loss options: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


class Stage:
    Config: ClassVar[type[StageConfig]] = StageConfig
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()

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
#: Mesh file types ``relupipe.io.write_mesh`` writes.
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


def options_table(config_cls: type[BaseModel]) -> list[dict[str, Any]]:
    """Rows (name, type, default, help) of a config model, for help texts and docs."""
    from pydantic_core import PydanticUndefined

    rows = []
    for name, info in config_cls.model_fields.items():
        ann = info.annotation
        tname = getattr(ann, "__name__", None) or str(ann).replace("typing.", "")
        default = "(required)" if info.default is PydanticUndefined and info.default_factory is None else (
            info.default_factory() if info.default_factory is not None else info.default)
        rows.append({"name": name, "type": tname, "default": default, "help": info.description or ""})
    return rows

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

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict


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

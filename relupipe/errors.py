"""One exception type for everything a user can get wrong.

The CLI prints ``str(error)`` on one line and exits non-zero; tracebacks only with ``--debug``.
"""

from __future__ import annotations

import difflib
from typing import Iterable


def did_you_mean(word: str, choices: Iterable[str], fallback: str = "") -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices``, else ``fallback``."""
    close = difflib.get_close_matches(str(word), list(choices), n=1)
    return f"; did you mean '{close[0]}'?" if close else fallback


class RelupipeError(Exception):
    """A user-facing error naming where it happened: file, line, stage and field."""

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        line: int | None = None,
        stage: str | None = None,
        field: str | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.file = None if file is None else str(file)
        self.line = line
        self.stage = stage
        self.field = field

    def where(self) -> str:
        parts = []
        if self.file:
            parts.append(self.file if self.line is None else f"{self.file}:{self.line}")
        if self.stage:
            parts.append(f"stage '{self.stage}'")
        if self.field:
            parts.append(f"field '{self.field}'")
        return ", ".join(parts)

    def __str__(self) -> str:
        where = self.where()
        text = " ".join(self.message.split())  # always one line
        return f"{where}: {text}" if where else text

    def located(self, **where) -> "RelupipeError":
        """Fill in location parts that are not yet known (inner code knows less than outer)."""
        for key, value in where.items():
            if getattr(self, key) is None and value is not None:
                setattr(self, key, str(value) if key == "file" else value)
        return self


class MeshError(RelupipeError):
    """A mesh file or mesh array that cannot be used."""


class PipelineError(RelupipeError):
    """A pipeline spec that cannot be resolved or validated."""


class StageError(RelupipeError):
    """A stage failed on its input (missing state, invalid data)."""

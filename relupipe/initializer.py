"""The initializer contract, beside ``Stage`` and ``Loss``.

An initializer is a class with a ``Config`` (pydantic, unknown keys rejected) and
``__call__(mesh, pins, *, rng, extras) -> (N, C) float64 array``; the pins' values must already
be in place in the result. One initializer per module, registered under the
``relupipe.initializers`` entry-point group and named by ``optimize``'s ``initializer`` option
(its options: ``init_options``), both checked when the pipeline is validated.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from .stage import StageConfig


class Initializer:
    Config: ClassVar[type[StageConfig]] = StageConfig

    def __init__(self, config: StageConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()

    def __call__(self, mesh, pins, *, rng: np.random.Generator, extras: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError  # pragma: no cover - interface

    @staticmethod
    def impose(field: np.ndarray, pins) -> np.ndarray:
        field[pins.vertices] = pins.values
        return field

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

from pydantic import field_validator

from .stage import StageConfig, check_component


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


class InitializerOptions(StageConfig):
    """Base of a stage config that names an initializer (``initializer``, a registered name) and
    its options (``init_options``): both are checked at validate time, each error at its own
    YAML line with the initializer's options listed. The subclass declares the two fields."""

    @field_validator("initializer", check_fields=False)
    @classmethod
    def _check_initializer(cls, value):
        check_component("initializer", value, None, type_loc=())
        return value

    @field_validator("init_options", check_fields=False)
    @classmethod
    def _check_init_options(cls, value, info):
        if info.data.get("initializer"):  # absent: its own error is reported
            check_component("initializer", info.data["initializer"], value, options_loc=())
        return value

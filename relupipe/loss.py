"""The loss-plugin contract, shared by every optimizing stage.

A loss is a class with a ``Config`` (pydantic, unknown keys rejected) and
``__call__(field, ctx) -> scalar tensor``, where ``field`` is the (N, C) vertex field and
``ctx`` a ``LossContext`` holding precomputed mesh tensors and the schedule's current values.
Losses with learnable parameters of their own (plane offsets, say) return them from
``parameters()``; the optimizer steps them with the field. One loss per module, registered
under the ``relupipe.losses`` entry-point group.

In a stage config a loss is declared as a ``LossSpec``::

    losses:
      - type: area_balance
        weight: 1.0
        ramp: 0.2          # weight rises linearly from 0 over the first 20% of the run
        options: {samples: 4}
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from typing import Any, ClassVar

from pydantic import Field, model_validator

from . import registry
from .stage import StageConfig, check_component


class Loss:
    Config: ClassVar[type[StageConfig]] = StageConfig

    def __init__(self, config: StageConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()

    def setup(self, ctx: "LossContext") -> None:
        """Called once before optimization (allocate parameters, precompute per-mesh data)."""

    def parameters(self) -> list:
        return []

    def __call__(self, field, ctx: "LossContext"):  # pragma: no cover - interface
        raise NotImplementedError


class LossSpec(StageConfig):
    """One term of an objective: which loss, its weight and its schedule."""

    type: str = Field(description="registered loss name or package.module:Class")
    weight: float = Field(1.0, ge=0, description="weight of the term at full strength")
    ramp: float = Field(0.0, ge=0, le=1, description="fraction of the run over which the weight rises from 0")
    options: dict[str, Any] = Field(default_factory=dict, description="options of the loss itself")

    @model_validator(mode="after")
    def _check_loss(self) -> "LossSpec":
        # errors at this spec's own 'type' / 'options.KEY', listing the loss's options
        check_component("loss", self.type, self.options)
        return self

    def build(self) -> Loss:
        cls = registry.resolve(self.type, "loss")
        return cls(cls.Config.model_validate(self.options))

    def weight_at(self, progress: float) -> float:
        """Weight at ``progress`` in [0, 1] of the run."""
        if self.ramp <= 0:
            return self.weight
        return self.weight * min(1.0, progress / self.ramp)


@dataclass
class LossContext:
    """What a loss may look at besides the field."""

    mesh: Any  # relupipe.tensors.MeshTensors
    beta: float = 1.0
    progress: float = 0.0  # 0 at the first step, 1 at the last
    step: int = 0
    pins: Any = None  # relupipe.state.Pins
    extras: dict[str, Any] = dc_field(default_factory=dict)

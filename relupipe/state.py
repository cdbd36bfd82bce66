"""The state passed from stage to stage: the only way stages meet.

Every stage declares which of these attributes it ``reads`` and ``writes``.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import StageError

#: Polycube labels in validity-first's ``labeling.txt`` order.
LABEL_NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
#: Unit axis of each label.
LABEL_AXES = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
)


def opposite(label):
    """The opposite label (+X <-> -X ...); works on ints and arrays."""
    return label ^ 1


@dataclass
class Pins:
    """Pinned vertices and the field values imposed on them.

    ``vertices[p]`` gets ``values[p]`` (one row of C channel values). ``channel_names`` says
    what each channel stands for (for polycubes, ``LABEL_NAMES``).
    """

    vertices: np.ndarray
    values: np.ndarray
    channel_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.int64).reshape(-1)
        self.values = np.asarray(self.values, dtype=np.float64).reshape(len(self.vertices), -1)

    @property
    def n_channels(self) -> int:
        return self.values.shape[1]


@dataclass
class State:
    """What a pipeline run knows so far."""

    out_dir: Path
    run_name: str = "run"
    device: str = "cpu"
    seed: int = 0
    vars: dict[str, Any] = dc_field(default_factory=dict)

    input_path: Path | None = None
    input_mesh: Any = None  # Mesh as loaded, before cleaning/remeshing
    mesh: Any = None  # Mesh the field lives on
    pins: Pins | None = None
    field: np.ndarray | None = None  # (N, C) per-vertex field on ``mesh``
    labels: np.ndarray | None = None  # (M,) one label per face of ``mesh``
    boundaries: Any = None  # exact boundary polylines (boundaries stage)
    cut_mesh: Any = None  # Mesh cut along the boundaries, face attrs 'label', 'parent'
    charts: Any = None  # chart graph and validity (charts stage)
    polycube: Any = None  # Mesh: deformed cut mesh (polycube stage)
    metrics: dict[str, Any] = dc_field(default_factory=dict)
    files: list[str] = dc_field(default_factory=list)
    extras: dict[str, Any] = dc_field(default_factory=dict)  # plugin-defined data, by key

    current_stage: str | None = None
    log: Any = None  # progress callable (str -> None) of the run, for stages that run stages

    def require(self, *names: str):
        """Return the named attributes; raise a clear error for any that no stage wrote."""
        values = []
        for name in names:
            value = getattr(self, name)
            if value is None:
                raise StageError(
                    f"needs '{name}', which no earlier stage produced; add a stage that writes it",
                    stage=self.current_stage,
                    field=name,
                )
            values.append(value)
        return values[0] if len(values) == 1 else tuple(values)

    def path(self, filename: str) -> Path:
        """Path of an output file in the run folder; records it among the written files."""
        from .stage import name_problem

        parts = str(filename).split("/")
        problem = next((name_problem(part, "file name") for part in parts if name_problem(part)), None)
        if problem:  # configs are validated (OutputName); this guards code that builds names
            raise StageError(f"refusing to write {filename!r} in the run folder: {problem}",
                             stage=self.current_stage)
        p = Path(self.out_dir) / filename
        if filename not in self.files:
            self.files.append(filename)
        return p

    def rng(self, salt: int = 0) -> np.random.Generator:
        return np.random.default_rng([self.seed, salt])

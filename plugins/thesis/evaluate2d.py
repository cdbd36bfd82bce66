"""``evaluate2d``: exact metrics of a 2D two-region partition (thesis 3.6;
``relupipe.field.evaluate2d`` lists them), before and after the optimization."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

from relupipe.errors import StageError
from relupipe.field.evaluate2d import evaluate_partition, gradient_alignment_value
from relupipe.initializer import InitializerOptions
from relupipe.stage import Stage


class Evaluate2DConfig(InitializerOptions):
    initializer: str | None = Field("thesis", description="initializer optimize used, to recompute the initial field (null: skip 'before')")
    init_options: dict[str, Any] = Field(default_factory=dict, description="its options, as given to optimize")
    init_salt: int = Field(4, description="rng salt optimize draws its initial field with (state.rng(salt))")
    write_mesh: bool = Field(True, description="write surface.ply with the field as a vertex attribute")


class Evaluate2D(Stage):
    """Exact metrics of a 2D two-region partition: area fraction, zero-set components, alignment, pins."""

    Config = Evaluate2DConfig
    reads = ("mesh", "field")
    reads_optional = ("pins", "extras", "seed")
    writes = ("metrics", "files")

    def run(self, state) -> None:
        from relupipe import registry

        cfg = self.config
        mesh, field = state.require("mesh", "field")
        field = np.asarray(field, dtype=np.float64)
        if field.ndim == 2 and field.shape[1] != 1:
            raise StageError(f"needs a one-channel field, got {field.shape[1]} channels", field="field")
        f = field.reshape(-1)
        if len(f) != mesh.n_vertices:
            raise StageError(f"field has {len(f)} values for {mesh.n_vertices} vertices", field="field")
        pins = state.pins
        named = state.extras.get("pins2d")
        m = evaluate_partition(mesh, f, pins, named)
        f0 = state.extras.get("initial_field")
        source = "extras"
        if f0 is None and cfg.initializer and pins is not None:
            init_cls = registry.resolve(cfg.initializer, "initializer")
            init = init_cls(init_cls.Config.model_validate(cfg.init_options))
            f0 = init(mesh, pins, rng=state.rng(cfg.init_salt), extras=state.extras)
            source = f"recomputed ({cfg.initializer}, rng salt {cfg.init_salt})"
        if f0 is not None:
            f0 = np.asarray(f0, dtype=np.float64).reshape(-1)
            before = gradient_alignment_value(mesh, f0)
            after = m["gradient_alignment"]
            m["gradient_alignment"] = {
                "before": before, "after": after, "initial_field": source,
                "ratio_sum": before["sum"] / after["sum"] if after["sum"] > 0 else float("inf"),
                "ratio_mean": before["mean"] / after["mean"] if after["mean"] > 0 else float("inf"),
            }
            m["initial_positive_area_fraction"] = evaluate_partition(mesh, f0)["positive_area_fraction"]
            m["initial_zero_set_components"] = evaluate_partition(mesh, f0)["zero_set"]["n_components"]
        state.metrics[self.name] = m
        if cfg.write_mesh:
            from relupipe.mesh.io import write_mesh

            out = mesh.copy()
            out.vertex_attributes["field"] = f
            write_mesh(out, state.path("surface.ply"))

"""Find stages and losses by name.

Built-ins and third-party plugins alike register through entry points:

.. code-block:: toml

    [project.entry-points."relupipe.stages"]
    mystage = "mypkg.stages:MyStage"

A type may also be given as a full path ``package.module:Class``. Listing reads entry-point
metadata only; a plugin module is imported when its class is asked for.
"""

from __future__ import annotations

import importlib
from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points

from .errors import PipelineError, did_you_mean

GROUPS = {"stage": "relupipe.stages", "loss": "relupipe.losses", "initializer": "relupipe.initializers"}


@lru_cache(maxsize=None)
def _entry_points(kind: str) -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=GROUPS[kind])}


def names(kind: str = "stage") -> list[str]:
    return sorted(_entry_points(kind))


def entry_point(kind: str, name: str) -> EntryPoint | None:
    return _entry_points(kind).get(name)


def resolve(name: str, kind: str = "stage"):
    """Return the class registered as ``name`` (or at ``module:Class``) for ``kind``."""
    if not isinstance(name, str) or not name:
        raise PipelineError(f"{kind} type must be a non-empty string, got {name!r}", field="type")
    if ":" in name:
        module_name, _, attr = name.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise PipelineError(f"cannot import module '{module_name}' for {kind} '{name}': {exc}",
                                field="type") from exc
        try:
            obj = module
            for part in attr.split("."):
                obj = getattr(obj, part)
        except AttributeError as exc:
            raise PipelineError(f"module '{module_name}' has no attribute '{attr}'", field="type") from exc
        return obj
    ep = entry_point(kind, name)
    if ep is None:
        known = names(kind)
        hint = did_you_mean(name, known, f"; known: {', '.join(known)}")
        raise PipelineError(f"unknown {kind} type '{name}'{hint}", field="type")
    try:
        return ep.load()
    except Exception as exc:  # a broken plugin is a user-facing problem, not a crash
        raise PipelineError(f"{kind} '{name}' ({ep.value}) failed to load: {exc}", field="type") from exc


def summary(kind: str, name: str) -> str:
    """One-line doc of a registered class (imports its module)."""
    cls = resolve(name, kind)
    doc = (cls.__doc__ or "").strip()
    return doc.splitlines()[0] if doc else ""

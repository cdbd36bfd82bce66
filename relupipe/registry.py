"""Find stages and losses by name.

Built-ins and third-party plugins alike register through entry points:

.. code-block:: toml

    [project.entry-points."relupipe.stages"]
    mystage = "mypkg.stages:MyStage"

A type may also be given as a full path ``package.module:Class``. Listing reads entry-point
metadata only; a plugin module is imported when its class is asked for.

Trust: naming a module imports (runs) it, as a Makefile runs its commands. A ``module:Class``
is only looked up on the installed packages and the ``--plugin-path`` folders
(``RELUPIPE_PLUGIN_PATH``), never in the working directory unless it is named there; a module
that cannot be found there, a standard-library module or a malformed name is refused without
importing anything, and only concrete subclasses of the kind's base class pass.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.machinery
import inspect
import os
import re
import sys
from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points

from .errors import PipelineError, did_you_mean

GROUPS = {"stage": "relupipe.stages", "loss": "relupipe.losses", "initializer": "relupipe.initializers"}
#: Folders searched for ``module:Class`` plugins besides the installed packages (os.pathsep-
#: separated; ``relupipe --plugin-path DIR`` adds to it, and batch workers inherit it).
PLUGIN_PATH_ENV = "RELUPIPE_PLUGIN_PATH"
_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def plugin_paths() -> list[str]:
    return [os.path.abspath(p) for p in os.environ.get(PLUGIN_PATH_ENV, "").split(os.pathsep) if p]


def add_plugin_path(path: str | os.PathLike) -> None:
    """Allow ``module:Class`` plugins from the folder ``path`` (for this process and its children)."""
    if not os.path.isdir(path):
        raise PipelineError(f"--plugin-path {path}: not a folder")
    paths = plugin_paths()
    if os.path.abspath(path) not in paths:
        os.environ[PLUGIN_PATH_ENV] = os.pathsep.join(paths + [os.path.abspath(path)])


def _is_cwd(entry: str) -> bool:
    try:
        return entry in ("", ".") or os.path.samefile(entry, os.getcwd())
    except OSError:
        return False


def search_path() -> list[str]:
    """Where ``module:Class`` modules are looked for: the plugin path, then ``sys.path`` without
    the working directory (``python -m`` and ``-c`` put it first) unless the plugin path has it."""
    extra = plugin_paths()
    return extra + [p for p in sys.path if p not in extra and not (_is_cwd(p) and not any(map(_is_cwd, extra)))]


@contextlib.contextmanager
def _import_path():
    """``sys.path`` as ``search_path`` for the block (an import finds nothing the search did
    not); entries the import added are kept."""
    saved = list(sys.path)
    allowed = search_path()
    sys.path[:] = allowed
    try:
        yield
    finally:
        added = [p for p in sys.path if p not in allowed]
        sys.path[:] = added + saved + [p for p in plugin_paths() if p not in saved]


def _find_top(top: str) -> bool:
    """True when the top-level module ``top`` can be imported from ``search_path`` (or by a
    meta-path finder such as an editable install's), without importing it."""
    if top in sys.modules:
        return True
    path = search_path()
    for finder in sys.meta_path:
        try:
            if finder is importlib.machinery.PathFinder or isinstance(finder, type) and \
                    issubclass(finder, importlib.machinery.PathFinder):
                spec = finder.find_spec(top, path)
            elif hasattr(finder, "find_spec"):
                spec = finder.find_spec(top, None)
            else:
                continue
        except (ImportError, ValueError, AttributeError):
            continue
        if spec is not None:
            return True
    return False


def _import_plugin_module(module_name: str, kind: str, name: str):
    if not _DOTTED.fullmatch(module_name):
        why = ("a relative module name" if module_name.startswith(".") else
               "an empty module name" if not module_name else "not a dotted module name")
        raise PipelineError(f"{kind} type '{name}': '{module_name}' is {why} (write package.module:Class)",
                            field="type")
    top = module_name.split(".")[0]
    if top in getattr(sys, "stdlib_module_names", ()) and top not in sys.modules:
        raise PipelineError(f"{kind} type '{name}': '{top}' is a standard-library module, not a relupipe "
                            "plugin", field="type")
    if not _find_top(top):
        cwd_has = any((os.path.exists(os.path.join(os.getcwd(), top + ext)) for ext in (".py", "")))
        hint = (" (a module in the working directory is only imported with --plugin-path .)" if cwd_has else
                f" (install it, or add its folder with --plugin-path DIR)")
        raise PipelineError(f"cannot import module '{module_name}' for {kind} '{name}': no module named "
                            f"'{top}' on the plugin path{hint}", field="type")
    try:
        with _import_path():
            return importlib.import_module(module_name)
    except ImportError as exc:
        raise PipelineError(f"cannot import module '{module_name}' for {kind} '{name}': {exc}",
                            field="type") from exc
    except Exception as exc:  # the module ran and failed: a user-facing problem, not a crash
        raise PipelineError(f"module '{module_name}' for {kind} '{name}' failed to import: "
                            f"{type(exc).__name__}: {exc}", field="type") from exc


def base_class(kind: str) -> tuple[type, str]:
    """The base class of ``kind`` and the method a concrete subclass must define."""
    if kind == "stage":
        from .stage import Stage
        return Stage, "run"
    if kind == "loss":
        from .loss import Loss
        return Loss, "__call__"
    from .initializer import Initializer
    return Initializer, "__call__"


def check_class(obj, kind: str, name: str):
    """``obj`` if it is a concrete subclass of ``kind``'s base class, else a PipelineError."""
    base, method = base_class(kind)
    label = {"stage": "Stage", "loss": "Loss", "initializer": "Initializer"}[kind]
    if not (isinstance(obj, type) and issubclass(obj, base)):
        raise PipelineError(f"'{name}' is not a relupipe {label} class", field="type")
    if obj is base or getattr(obj, method) is getattr(base, method) or inspect.isabstract(obj):
        raise PipelineError(f"'{name}' is an abstract {label} (it does not define {method}); name a concrete "
                            f"{label} class", field="type")
    return obj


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
        if not _DOTTED.fullmatch(attr):
            raise PipelineError(f"{kind} type '{name}': '{attr}' is not a class name (write package.module:Class)",
                                field="type")
        module = _import_plugin_module(module_name, kind, name)
        try:
            obj = module
            for part in attr.split("."):
                obj = getattr(obj, part)
        except AttributeError as exc:
            raise PipelineError(f"module '{module_name}' has no attribute '{attr}'", field="type") from exc
        return check_class(obj, kind, name)
    ep = entry_point(kind, name)
    if ep is None:
        known = names(kind)
        hint = did_you_mean(name, known, f"; known: {', '.join(known)}")
        raise PipelineError(f"unknown {kind} type '{name}'{hint}", field="type")
    try:
        obj = ep.load()
    except Exception as exc:  # a broken plugin is a user-facing problem, not a crash
        raise PipelineError(f"{kind} '{name}' ({ep.value}) failed to load: {exc}", field="type") from exc
    return check_class(obj, kind, name)


def summary(kind: str, name: str) -> str:
    """One-line doc of a registered class (imports its module)."""
    cls = resolve(name, kind)
    doc = (cls.__doc__ or "").strip()
    return doc.splitlines()[0] if doc else ""

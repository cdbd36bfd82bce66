"""Batch inputs: the mesh files below a folder, and a unique run name for each."""

from __future__ import annotations


import fnmatch
import os
from dataclasses import dataclass
from pathlib import Path

from relupipe.errors import RelupipeError
from relupipe.batch.worker import LOG_DIR

#: Mesh file extensions a batch picks up when ``relupipe.mesh.io`` does not publish its own list.
DEFAULT_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".mesh", ".vtk", ".vtu")

def supported_extensions() -> tuple[str, ...]:
    """The I/O module's list of readable extensions when it has one, else the default."""
    try:
        from relupipe.mesh import io as mesh_io  # the I/O engineer's module, when present
    except Exception:  # absent or broken: a batch still runs on the default list
        return DEFAULT_EXTENSIONS
    for attr in ("READ_FORMATS", "SUPPORTED_EXTENSIONS", "EXTENSIONS", "supported_extensions"):
        value = getattr(mesh_io, attr, None)
        if callable(value):
            try:
                value = value()
            except Exception:
                value = None
        if value:
            exts = tuple(sorted({("." + str(e).lstrip(".")).lower() for e in value}))
            if exts:
                return exts
    return DEFAULT_EXTENSIONS



# ---------------------------------------------------------------------------------------
# Inputs


@dataclass
class Task:
    path: Path  # absolute input path
    rel: str  # path relative to INPUT_DIR, posix
    name: str  # run folder name under OUT, unique in the batch


def find_inputs(input_dir: str | os.PathLike, pattern: str | None = None,
                exclude: str | os.PathLike | None = None,
                extensions: tuple[str, ...] | None = None) -> list[Task]:
    """Every supported mesh file below ``input_dir``, sorted, each with a unique run name.

    Hidden files and folders are skipped, and so is ``exclude`` (the output folder, when it
    lies inside the input folder). ``pattern`` (a glob) must match the file name or its
    path relative to ``input_dir``.
    """
    root = Path(input_dir).resolve()
    if not root.is_dir():
        raise RelupipeError("input folder not found", file=str(input_dir))
    exts = tuple(e.lower() for e in (extensions or supported_extensions()))
    skip = Path(exclude).resolve() if exclude is not None else None
    found: list[tuple[str, Path]] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames
                             if not d.startswith(".") and (skip is None or (here / d).resolve() != skip))
        for fname in filenames:
            if fname.startswith(".") or Path(fname).suffix.lower() not in exts:
                continue
            path = here / fname
            rel = path.relative_to(root).as_posix()
            if pattern and not (fnmatch.fnmatch(fname, pattern) or fnmatch.fnmatch(rel, pattern)):
                continue
            if path.is_file():
                found.append((rel, path))
    found.sort()
    names = unique_run_names([rel for rel, _ in found])
    return [Task(path=p, rel=rel, name=n) for (rel, p), n in zip(found, names)]


def unique_run_names(rels: list[str]) -> list[str]:
    """Run folder names: the file stem, or the relative path (``sub__name``) when stems clash.

    Clashes are checked case-insensitively (folders must not collide on macOS/Windows either);
    when two files differ only by extension the extension is kept too (``name_obj``).
    """
    def key(s: str) -> str:
        return s.lower()

    from relupipe.pipeline import safe_stem

    stems = [safe_stem(Path(r).stem) for r in rels]
    counts: dict[str, int] = {}
    for s in stems:
        counts[key(s)] = counts.get(key(s), 0) + 1
    names = []
    for rel, stem in zip(rels, stems):
        if counts[key(stem)] == 1:
            names.append(stem)
            continue
        p = Path(rel)
        names.append(safe_stem("__".join(p.with_suffix("").parts)))
    counts = {}
    for n in names:
        counts[key(n)] = counts.get(key(n), 0) + 1
    out = []
    for rel, n in zip(rels, names):
        if counts[key(n)] > 1:
            n = n + "_" + Path(rel).suffix.lstrip(".").lower()
        out.append(n)
    # Last resort (e.g. "a_obj.obj" next to "a.obj" and "a.OBJ"): number them.
    seen: dict[str, int] = {LOG_DIR.lower(): 1}
    final = []
    for n in out:
        k = key(n)
        if k in seen:
            seen[k] += 1
            n = f"{n}_{seen[k]}"
        else:
            seen[k] = 1
        final.append(n)
    return final

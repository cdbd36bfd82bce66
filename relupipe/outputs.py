"""Consistency of a run's files, checked before the run folder is swapped into place.

Files that describe the same faces must agree: a labels file has one line per face of the mesh
it labels (``labels.txt`` and export's mesh file, ``cut_labels.txt`` and ``cut.ply``,
``input_labels.txt`` and the input mesh, any ``NAME_labels.txt`` and ``NAME.ply|obj|off``), and
the polycube has the cut mesh's faces. Counts are read from the files themselves (headers,
line counts), so this checks what was written, not what a stage meant to write.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

from .errors import StageError

MESH_EXTENSIONS = (".ply", ".obj", ".off", ".stl")


def count_lines(path: Path) -> int:
    with open(path, "rb") as fh:
        data = fh.read()
    return data.count(b"\n") + (1 if data and not data.endswith(b"\n") else 0)


def count_faces(path: Path) -> int | None:
    """Faces of a mesh file as its header or its face records say (None when unreadable)."""
    ext = path.suffix.lower()
    try:
        if ext == ".ply":
            with open(path, "rb") as fh:
                for raw in fh:
                    words = raw.decode("ascii", "replace").split()
                    if words[:2] == ["element", "face"] and len(words) == 3:
                        return int(words[2])
                    if words[:1] == ["end_header"]:
                        return 0
            return None
        if ext == ".obj":
            with open(path, "rb") as fh:
                return sum(1 for line in fh if line.startswith(b"f "))
        if ext == ".off":
            with open(path, encoding="ascii", errors="replace") as fh:
                words: list[str] = []
                for line in fh:
                    line = line.split("#")[0].strip()
                    if line:
                        words += line.split()
                    if len(words) >= 3 + (words[0].endswith("OFF") if words else 0):
                        break
            if words and words[0].endswith("OFF"):
                words = words[1:]
            return int(words[1])
        if ext == ".stl":
            size = path.stat().st_size
            with open(path, "rb") as fh:
                head = fh.read(84)
            if len(head) == 84:
                (n,) = struct.unpack("<I", head[80:84])
                if 84 + 50 * n == size:
                    return n
            with open(path, "rb") as fh:
                return sum(line.lstrip().startswith(b"facet") for line in fh)
    except (OSError, ValueError, IndexError):
        return None
    return None


def _pairs(run_dir: Path, metrics: dict[str, Any], input_faces: int | None) -> list[tuple[str, str, Any]]:
    """(labels or mesh file, what it must match: a file name or ('input', n), kind)."""
    pairs: list[tuple[str, Any, str]] = []
    export = metrics.get("export") if isinstance(metrics.get("export"), dict) else {}
    if export.get("labels_file") and export.get("mesh_file"):
        pairs.append((export["labels_file"], export["mesh_file"], "labels"))
    if input_faces is not None:
        if export.get("input_labels_file"):
            if isinstance(export.get("input_labels_faces"), int):  # the input file's own faces (a volume file)
                pairs.append((export["input_labels_file"], ("the input file", export["input_labels_faces"]), "labels"))
            else:
                pairs.append((export["input_labels_file"], ("the input mesh", input_faces), "labels"))
        if export.get("input_file"):
            pairs.append((export["input_file"], ("the input mesh", input_faces), "mesh"))
    for f in sorted(run_dir.glob("*_labels.txt")):
        stem = f.name[: -len("_labels.txt")]
        for ext in (".ply", ".obj", ".off"):
            if (run_dir / (stem + ext)).is_file():
                pairs.append((f.name, stem + ext, "labels"))
                break
    for poly in ("polycube.obj", "polycube.ply"):
        if (run_dir / poly).is_file() and (run_dir / "cut.ply").is_file():
            pairs.append((poly, "cut.ply", "mesh"))
    seen, out = set(), []
    for p in pairs:
        key = (p[0], p[1] if isinstance(p[1], str) else p[1][0])
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def check_outputs(run_dir: str | Path, metrics: dict[str, Any], input_faces: int | None = None) -> list[str]:
    """Check the files of ``run_dir`` (and of its candidate sub-folders) against each other;
    raise a StageError naming the first file that disagrees. Returns the pairs checked."""
    run_dir = Path(run_dir)
    checked = []
    for folder in [run_dir] + sorted(p for p in run_dir.iterdir() if p.is_dir() and not p.is_symlink()):
        for name, other, kind in _pairs(folder, metrics if folder == run_dir else {}, input_faces):
            path = folder / name
            if not path.is_file():
                continue
            if isinstance(other, str):
                if not (folder / other).is_file():
                    continue
                want, what = count_faces(folder / other), other
            else:
                what, want = other
            if want is None:
                continue
            have = count_lines(path) if kind == "labels" else count_faces(path)
            rel = path.relative_to(run_dir).as_posix()
            if have != want:
                unit = "lines" if kind == "labels" else "faces"
                raise StageError(f"inconsistent output: {rel} has {have} {unit} for the {want} faces of {what}",
                                 stage="outputs", field=rel)
            checked.append(f"{rel}={what}")
    return checked

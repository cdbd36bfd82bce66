"""Shared fixtures. Real meshes come from ../shared/meshes when it exists (CI has it);
tests that need them skip with a reason in a user's clone."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_MESHES = ROOT.parent / "shared" / "meshes"
SAMPLES = ROOT / "samples"
PIPELINES = ROOT / "pipelines"


def shared_mesh(name: str) -> Path:
    """Path of a real test mesh; skips the test when ../shared/meshes is absent."""
    path = SHARED_MESHES / name
    if not path.exists():
        pytest.skip(f"real test mesh {name} not available ({SHARED_MESHES} is absent in this clone)")
    return path


def shared_mesh_names() -> list[str]:
    if not SHARED_MESHES.is_dir():
        return []
    return sorted(p.name for p in SHARED_MESHES.iterdir()
                  if p.suffix.lower() in {".obj", ".off", ".stl", ".ply", ".mesh", ".vtk", ".vtu"})


@pytest.fixture
def shared_meshes_dir() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"{SHARED_MESHES} is absent in this clone")
    return SHARED_MESHES

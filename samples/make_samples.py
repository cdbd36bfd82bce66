"""Regenerate the bundled sample meshes: ``python samples/make_samples.py``.

* ``lblock.obj``: 3D L-shaped extrusion (2 x 2 x 1 cubes minus one), 898 vertices, 1,792
  uniform triangles, closed and outward (``relupipe.mesh.generators.lblock``);
* ``stepblock.obj``: box with a step (3 x 2 x 2 cubes minus the top layer's last column),
  752 vertices, 1,500 triangles (``relupipe.mesh.generators.stepblock``).

``tests/test_io.py`` checks that the committed files match what the generators make.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from relupipe.mesh.generators import SAMPLES  # noqa: E402
from relupipe.mesh.io import write_mesh  # noqa: E402


def main() -> None:
    for name, make in SAMPLES.items():
        mesh = make()
        path = write_mesh(mesh, HERE / f"{name}.obj")
        print(f"{path.relative_to(HERE.parent)}: {mesh.n_vertices} vertices, {mesh.n_faces} faces")


if __name__ == "__main__":
    main()

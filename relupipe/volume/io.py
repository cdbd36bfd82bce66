"""Writing tet and hex meshes (meshio), atomically."""

from __future__ import annotations

import numpy as np

from relupipe.atomic import atomic_path


def write_cells(path, points: np.ndarray, cell_type: str, cells: np.ndarray, *, file_format: str,
                cell_data: dict[str, np.ndarray] | None = None) -> None:
    """One block of ``cell_type`` cells ('tetra', 'hexahedron') to ``path`` via meshio.

    Hexahedra use VTK's corner order (bottom 0-1-2-3 counter-clockwise seen from the top, top
    4-5-6-7 above them), which is also Medit's ``Hexahedra`` order: meshio writes both without
    reordering, and HexaLab reads Medit files in that order.
    """
    import meshio

    m = meshio.Mesh(np.asarray(points, dtype=np.float64), [(cell_type, np.asarray(cells, dtype=np.int64))],
                    cell_data={k: [np.asarray(v)] for k, v in (cell_data or {}).items()})
    with atomic_path(path) as tmp:
        if file_format == "medit":
            # meshio's Medit writer wants an int reference column per cell; 0 = none
            m.cell_data = {"medit:ref": [np.zeros(len(cells), dtype=np.int64)]}
        meshio.write(str(tmp), m, file_format=file_format)

"""Reading and writing meshes.

``read_mesh(path)`` returns one triangle ``Mesh`` for every format relupipe accepts:

* surfaces: OBJ, OFF, PLY, STL (trimesh, never processed, so vertex order is the file's;
  STL vertices are welded by exact coordinates since STL stores three corners per facet).
  trimesh rather than open3d: open3d splits OBJ vertices at texture seams (org_spot.obj:
  3,225 vertices instead of the file's 2,930, so the surface is no longer closed), cannot
  read PLY face properties, and, like trimesh, returns an empty mesh instead of raising on
  a bad file, which is checked here;
* volumes: tetrahedral VTK / VTU / Medit ``.mesh`` and hexahedral ``.mesh`` / VTK (HexaLab's
  formats), read with meshio and reduced to their boundary surface: the cell faces used by
  exactly one cell, each oriented away from its cell's centroid (so outward), quads split into
  two triangles, unused interior vertices dropped. A file with both cells and a surface
  section (Medit ``Triangles`` / ``Quadrilaterals``) gives the boundary of its cells.

Every problem (missing, empty or unreadable file, NaN coordinates, faces indexing missing
vertices, no faces, unsupported extension) raises a one-line ``MeshError`` naming the file.

``write_mesh(mesh, path)`` writes OBJ / OFF / STL (trimesh: geometry only, OBJ with 8 and
OFF with 10 decimals, STL in float32) and PLY with every attribute and exact doubles:
per-vertex and per-face arrays become PLY properties (a 2D attribute ``a`` of width k becomes
``a_0 .. a_{k-1}``), an attribute named ``color`` (RGB or RGBA in [0, 1]) becomes
``red green blue alpha``. A PLY with face properties is ASCII by default: meshio (5.3) reads
binary PLY face elements as if they held only the vertex list, so binary face properties make
it fail (``buffer size must be a multiple of element size``); its ASCII reader keeps them.
VTU / VTK (meshio) hold triangles with every attribute as point / cell data (``color`` as
uint8 RGBA). ``write_edges`` writes polylines as PLY ``edge`` elements or VTK lines.
All writes are atomic.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np

from relupipe.atomic import atomic_open, atomic_path
from relupipe.errors import MeshError
from relupipe.mesh.core import Mesh

SURFACE_FORMATS = (".obj", ".off", ".ply", ".stl")
VOLUME_FORMATS = (".mesh", ".vtk", ".vtu")
READ_FORMATS = SURFACE_FORMATS + VOLUME_FORMATS
WRITE_FORMATS = (".ply", ".obj", ".off", ".stl", ".vtu", ".vtk")

# Faces of each volume cell type (meshio / VTK corner order). Orientation is fixed later
# geometrically, so only the corner cycle of each face matters here.
_CELL_FACES = {
    "tetra": [(0, 1, 2), (0, 1, 3), (1, 2, 3), (0, 2, 3)],
    "hexahedron": [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)],
    "wedge": [(0, 1, 2), (3, 4, 5), (0, 1, 4, 3), (1, 2, 5, 4), (2, 0, 3, 5)],
    "pyramid": [(0, 1, 2, 3), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4)],
}
_CELL_CORNERS = {"tetra": 4, "tetra10": 4, "hexahedron": 8, "hexahedron20": 8, "hexahedron27": 8,
                 "wedge": 6, "wedge15": 6, "pyramid": 5, "pyramid13": 5}
_SURFACE_CELLS = {"triangle": 3, "triangle6": 3, "quad": 4, "quad8": 4, "quad9": 4, "polygon": None}
_COLOR_PROPS = ("red", "green", "blue", "alpha")


# ---------------------------------------------------------------------------------------
# reading


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read a surface or volume mesh file as one validated triangle ``Mesh``."""
    p = Path(path)
    file = str(path)
    ext = p.suffix.lower()
    if ext not in READ_FORMATS:
        raise MeshError(f"unsupported mesh format '{p.suffix or '(no extension)'}' "
                        f"(readable: {', '.join(READ_FORMATS)})", file=file)
    if not p.exists():
        raise MeshError("mesh file not found", file=file)
    if not p.is_file():
        raise MeshError("not a file", file=file)
    if p.stat().st_size == 0:
        raise MeshError("mesh file is empty", file=file)
    try:
        if ext in VOLUME_FORMATS:
            mesh = _read_volume(p)
        else:
            mesh = _read_surface(p, ext)
    except MeshError as exc:
        raise exc.located(file=file)
    except UnicodeDecodeError as exc:  # binary junk where the format is text
        raise MeshError(f"cannot read {ext[1:].upper()} file: byte {exc.start} (0x{exc.object[exc.start]:02x}) is "
                        "not text; the file is binary or corrupted", file=file) from exc
    except IndexError as exc:  # parsers index vertex arrays with the file's face indices
        raise MeshError(f"faces index vertices that do not exist ({' '.join(str(exc).split())})",
                        file=file, field="faces") from exc
    except Exception as exc:  # library parsers raise anything on garbage
        msg = " ".join(str(exc).split())[:200] or type(exc).__name__
        field = "faces" if "face index" in msg.lower() else None
        raise MeshError(f"cannot read {ext[1:].upper()} file ({type(exc).__name__}: {msg})",
                        file=file, field=field) from exc
    mesh.name = p.stem
    if mesh.n_faces == 0 and mesh.n_vertices == 0 and ext == ".obj" and _obj_has_vertices(p):
        raise MeshError("mesh has no faces (the file lists vertices only)", file=file, field="faces")
    if mesh.n_vertices == 0 and mesh.n_faces == 0:
        raise MeshError(f"no mesh data found (not a valid {ext[1:].upper()} file?)", file=file)
    return mesh.validate(file)


def _obj_has_vertices(p: Path) -> bool:
    with open(p, "rb") as fh:
        return re.search(rb"^\s*v\s", fh.read(), re.M) is not None


def _read_surface(p: Path, ext: str) -> Mesh:
    import trimesh

    kwargs = {"process": False}
    if ext == ".obj":
        kwargs.update(maintain_order=True, skip_materials=True)
    with open(p, "rb") as fh:
        data = fh.read()
    if ext in (".obj", ".off") and b"\x00" in data[:4096]:
        raise MeshError(f"binary data in a text {ext[1:].upper()} file")
    loaded = trimesh.load(trimesh.util.wrap_as_stream(data), file_type=ext[1:], force="mesh", **kwargs)
    if isinstance(loaded, trimesh.Scene):  # several objects: concatenate
        geoms = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        loaded = trimesh.util.concatenate(geoms) if geoms else trimesh.Trimesh()
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    vattr: dict[str, np.ndarray] = {}
    fattr: dict[str, np.ndarray] = {}
    if ext == ".ply":
        raw = loaded.metadata.get("_ply_raw", {})
        vraw = raw.get("vertex", {}).get("data")
        fraw = raw.get("face", {}).get("data")
        if vraw is not None and _rows(vraw) == len(vertices):
            vertices = np.column_stack([np.asarray(vraw[c], dtype=np.float64) for c in "xyz"])
            vattr = _ply_attributes(vraw, skip={"x", "y", "z"})
        if fraw is not None and _rows(fraw) == len(faces):
            fattr = _ply_attributes(fraw, skip={"vertex_indices", "vertex_index"})
    elif ext == ".stl":
        vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)
        faces = inverse.reshape(-1)[faces]
    return Mesh(vertices, faces, vattr, fattr)


def _rows(data) -> int:
    """Row count of trimesh's raw PLY element: a structured array or a dict of arrays."""
    if hasattr(data, "dtype"):
        return len(data)
    return len(next(iter(data.values()))) if len(data) else 0


def _ply_attributes(data, skip: set[str]) -> dict[str, np.ndarray]:
    # binary PLY: a structured array; ASCII PLY: a dict of arrays
    fields = list(data.dtype.names) if hasattr(data, "dtype") else list(data)
    names = [n for n in fields if n not in skip]
    out: dict[str, np.ndarray] = {}

    def col(n):
        a = np.asarray(data[n])
        return a[:, 0] if a.ndim == 2 and a.shape[1] == 1 else a

    colors = [c for c in _COLOR_PROPS if c in names]
    if {"red", "green", "blue"} <= set(colors):
        rgb = np.column_stack([np.asarray(col(c), dtype=np.float64) for c in colors])
        out["color"] = rgb / 255.0 if np.issubdtype(col("red").dtype, np.integer) else rgb
        names = [n for n in names if n not in colors]
    groups: dict[str, list[tuple[int, str]]] = {}
    for n in names:
        m = re.fullmatch(r"(.+)_(\d+)", n)
        if m:
            groups.setdefault(m.group(1), []).append((int(m.group(2)), n))
    for base, parts in groups.items():
        parts.sort()
        if [k for k, _ in parts] == list(range(len(parts))) and base not in names:
            out[base] = np.column_stack([col(n) for _, n in parts])
            names = [n for n in names if n not in {x for _, x in parts}]
    for n in names:
        arr = col(n)
        if arr.dtype.kind in "iufb" and arr.ndim == 1:
            out[n] = arr.copy()
    return out


def _read_volume(p: Path) -> Mesh:
    import meshio

    fmt = {".mesh": "medit", ".vtk": "vtk", ".vtu": "vtu"}[p.suffix.lower()]
    try:
        # an explicit format: without one meshio prints and calls sys.exit() on a bad file
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            m = meshio.read(str(p), file_format=fmt)
    except SystemExit as exc:
        raise MeshError(f"cannot read {p.suffix[1:].upper()} file") from exc
    except meshio.ReadError as exc:
        raise MeshError(f"cannot read {p.suffix[1:].upper()} file: {' '.join(str(exc).split())}") from exc
    points = np.asarray(m.points, dtype=np.float64)
    if points.ndim == 2 and points.shape[1] == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    volume = [(c.type, np.asarray(c.data)) for c in m.cells if c.type in _CELL_CORNERS and len(c.data)]
    if volume:
        faces = volume_boundary(points, volume)
    else:
        surface = [(c.type, c.data) for c in m.cells if c.type in _SURFACE_CELLS and len(c.data)]
        faces = _triangulate([np.asarray(d, dtype=np.int64)[:, : _SURFACE_CELLS[t] or None]
                              for t, d in surface if t != "polygon"] +
                             [np.asarray(d, dtype=np.int64) for t, d in surface if t == "polygon"])
    if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
        hi = int(faces.max())
        raise MeshError(f"cells index vertex {hi} but the file has {len(points)} vertices", field="cells")
    # keep only the vertices the surface uses (a volume's interior vertices are not on it)
    used, inverse = np.unique(faces.reshape(-1), return_inverse=True)
    return Mesh(points[used], inverse.reshape(-1, 3), name=p.stem)


def volume_boundary(points: np.ndarray, cells: list[tuple[str, np.ndarray]], return_polygons: bool = False):
    """Outward triangles of the faces used by exactly one cell (quads split in two).

    ``cells``: (meshio type, (K, corners) array) pairs. Each boundary face is oriented so that
    its normal points away from the centroid of the one cell it belongs to. With
    ``return_polygons``: also the boundary polygons (a list of (F_k, k) corner blocks, in the
    order their triangles come) and, per triangle, the index of its polygon in that order.
    """
    polys: dict[int, list[np.ndarray]] = {}
    owners: dict[int, list[np.ndarray]] = {}
    for ctype, data in cells:
        base = ctype.rstrip("0123456789") if ctype not in _CELL_FACES else ctype
        n = _CELL_CORNERS[ctype]
        conn = np.asarray(data, dtype=np.int64)[:, :n]
        centroid = points[conn].mean(axis=1)
        for local in _CELL_FACES[base]:
            polys.setdefault(len(local), []).append(conn[:, list(local)])
            owners.setdefault(len(local), []).append(centroid)
    tris = []
    blocks_out: list[np.ndarray] = []
    for k, blocks in polys.items():
        faces = np.concatenate(blocks)
        cent = np.concatenate(owners[k])
        key = np.sort(faces, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        once = counts[inv.reshape(-1)] == 1
        faces, cent = faces[once], cent[once]
        pts = points[faces]  # (F, k, 3)
        # Newell normal of the polygon, then point it away from the owning cell
        normal = np.cross(pts, np.roll(pts, -1, axis=1)).sum(axis=1)
        outward = np.einsum("ij,ij->i", normal, pts.mean(axis=1) - cent) >= 0
        faces = np.where(outward[:, None], faces, faces[:, ::-1])
        tris.append(_triangulate([faces]))
        blocks_out.append(faces)
    if not tris:
        empty = np.zeros((0, 3), dtype=np.int64)
        return (empty, [], np.zeros(0, dtype=np.int64)) if return_polygons else empty
    out = np.concatenate(tris)
    if len(out) and _signed_volume(points, out) < 0:  # inverted cells everywhere: flip all
        out = out[:, ::-1].copy()
        blocks_out = [b[:, ::-1].copy() for b in blocks_out]
    if return_polygons:
        # a k-gon gives k - 2 consecutive triangles (_triangulate keeps a quad's two adjacent)
        start = np.cumsum([0] + [len(b) for b in blocks_out])
        owner = np.concatenate([start[i] + np.repeat(np.arange(len(b)), b.shape[1] - 2)
                                for i, b in enumerate(blocks_out)])
        return out, blocks_out, owner
    return out


class FileFaces:
    """The faces of a volume mesh file as its user holds them, tied to the loaded boundary.

    ``blocks``: (F_b, k) corner arrays in the file's numbering and order: the file's own
    ``Triangles`` / ``Quadrilaterals`` (surface cells next to volume cells) when it has them
    (``source = 'file'``), else the boundary faces of its cells, quads whole (``'boundary'``).
    ``points``: the file's vertices. ``owner``: per triangle of the loaded mesh, the index of
    its file face (-1: none, e.g. a boundary triangle the file's surface section lacks).
    ``unmatched``: indices of the file faces that are no boundary face of the cells.
    """

    def __init__(self, points, blocks, owner, source, unmatched):
        self.points = points
        self.blocks = blocks
        self.owner = owner
        self.source = source
        self.unmatched = unmatched

    @property
    def n_faces(self) -> int:
        return int(sum(len(b) for b in self.blocks))

    def polygons(self) -> list[np.ndarray]:
        return [row for b in self.blocks for row in b]

    def is_identity(self) -> bool:
        """One file face per loaded triangle, in the same order."""
        return self.n_faces == len(self.owner) and np.array_equal(self.owner, np.arange(len(self.owner)))

    def labels_from(self, mesh: Mesh, labels) -> np.ndarray:
        """Per file face: the label covering most of the area of its triangles in ``mesh`` (the
        loaded mesh); unmatched faces get the label of the closest labelled point (centroids)."""
        labels = np.asarray(labels, dtype=np.int64)
        out = np.full(self.n_faces, -1, dtype=np.int64)
        ok = self.owner >= 0
        if ok.any():
            acc = np.zeros((self.n_faces, 7))
            lab = np.where((labels >= 0) & (labels < 6), labels, 6)
            # areas, plus a tiny weight on the first triangle of each face so ties go to it
            w = mesh.face_areas + 1e-300
            np.add.at(acc, (self.owner[ok], lab[ok]), w[ok])
            has = acc.sum(axis=1) > 0
            best = acc.argmax(axis=1)
            out[has] = np.where(best[has] == 6, -1, best[has])
        if len(self.unmatched):
            from relupipe.mesh.proximity import transfer_face_labels

            tris = _triangulate([b for b in self.blocks])
            face_of = np.concatenate([np.repeat(np.arange(len(b)) + s, b.shape[1] - 2)
                                      for b, s in zip(self.blocks, np.cumsum([0] + [len(b) for b in self.blocks]))])
            pick = np.isin(face_of, self.unmatched)
            sub = tris[pick]
            used, inv = np.unique(sub.reshape(-1), return_inverse=True)
            target = Mesh(self.points[used], inv.reshape(-1, 3))
            tl = transfer_face_labels(mesh, labels, target, 1)
            out[face_of[pick]] = tl
        return out

    def report_labels(self, mesh: Mesh, face_labels, fallback) -> np.ndarray:
        """Per triangle of the loaded mesh: the label of its file face (``fallback`` where it
        has none), the labeling the file's faces give the boundary (for validity)."""
        out = np.asarray(fallback, dtype=np.int64).copy()
        ok = self.owner >= 0
        out[ok] = np.asarray(face_labels)[self.owner[ok]]
        return out


def file_faces(path: str | os.PathLike, mesh: Mesh) -> FileFaces | None:
    """The faces of the volume mesh file ``path`` (read as ``mesh`` by ``read_mesh``) as
    ``FileFaces``; None for surface files (their faces are ``mesh``'s) or volume files without
    cells. The boundary's vertices are matched to the file's numbering exactly as read."""
    import meshio

    p = Path(path)
    if p.suffix.lower() not in VOLUME_FORMATS:
        return None
    fmt = {".mesh": "medit", ".vtk": "vtk", ".vtu": "vtu"}[p.suffix.lower()]
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        m = meshio.read(str(p), file_format=fmt)
    points = np.asarray(m.points, dtype=np.float64)
    if points.ndim == 2 and points.shape[1] == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    volume = [(c.type, np.asarray(c.data)) for c in m.cells if c.type in _CELL_CORNERS and len(c.data)]
    if not volume:
        return None
    tris, polys, poly_of_tri = volume_boundary(points, volume, return_polygons=True)
    used = np.unique(tris.reshape(-1))
    if len(tris) != mesh.n_faces or not np.array_equal(used[mesh.faces], tris):
        raise MeshError("the file's boundary differs from the loaded mesh (was the file changed?)", file=str(p))
    surface = [np.asarray(c.data, dtype=np.int64)[:, : _SURFACE_CELLS[c.type]]
               for c in m.cells if c.type in _SURFACE_CELLS and c.type != "polygon" and len(c.data)]
    if not surface:
        return FileFaces(points, polys, poly_of_tri, "boundary", np.zeros(0, dtype=np.int64))
    # match each file face to the boundary polygon with the same corner set
    key_to_poly: dict[tuple, int] = {}
    start = 0
    for b in polys:
        for i, row in enumerate(np.sort(b, axis=1).tolist()):
            key_to_poly[tuple(row)] = start + i
        start += len(b)
    poly_to_file = np.full(start, -1, dtype=np.int64)
    unmatched, f = [], 0
    for b in surface:
        for row in np.sort(b, axis=1).tolist():
            j = key_to_poly.get(tuple(row))
            if j is None or poly_to_file[j] >= 0:
                unmatched.append(f)
            else:
                poly_to_file[j] = f
            f += 1
    owner = poly_to_file[poly_of_tri]
    return FileFaces(points, surface, owner, "file", np.asarray(unmatched, dtype=np.int64))


def write_medit_surface(path: str | os.PathLike, points, blocks, refs=None) -> Path:
    """A Medit ``.mesh`` of ``points`` (all of them, so the numbering stays a volume file's) and
    the polygons ``blocks`` (Triangles / Quadrilaterals), ``refs`` (one integer per polygon, in
    order: e.g. labels) as their references; written atomically with meshio."""
    import meshio

    kind = {3: "triangle", 4: "quad"}
    cells, data, start = [], [], 0
    refs = None if refs is None else np.asarray(refs, dtype=np.int64)
    for b in blocks:
        b = np.asarray(b, dtype=np.int64)
        if b.shape[1] not in kind:
            raise MeshError(f"Medit has no {b.shape[1]}-gons", file=str(path))
        cells.append((kind[b.shape[1]], b))
        data.append(refs[start:start + len(b)] if refs is not None else np.zeros(len(b), dtype=np.int64))
        start += len(b)
    m = meshio.Mesh(np.asarray(points, dtype=np.float64), cells, cell_data={"medit:ref": data})
    with atomic_path(path) as tmp, contextlib.redirect_stdout(io.StringIO()):
        meshio.write(str(tmp), m, file_format="medit")
    return Path(path)


def _signed_volume(points: np.ndarray, faces: np.ndarray) -> float:
    v = points[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def _triangulate(blocks: list[np.ndarray]) -> np.ndarray:
    """Fan-triangulate polygons (each block: (F, k) corner indices)."""
    tris = []
    for b in blocks:
        b = np.asarray(b, dtype=np.int64)
        if b.ndim != 2 or b.shape[1] < 3:
            continue
        for j in range(1, b.shape[1] - 1):
            tris.append(b[:, [0, j, j + 1]])
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    if len(blocks) == 1 and len(tris) == 2:  # quads: keep each quad's two triangles adjacent
        return np.stack(tris, axis=1).reshape(-1, 3)
    return np.concatenate(tris)


# ---------------------------------------------------------------------------------------
# writing


def write_mesh(mesh: Mesh, path: str | os.PathLike, *, vertex_colors=None, face_colors=None,
               attributes: bool = True, binary: bool | None = None) -> Path:
    """Write ``mesh`` atomically; PLY and VTU / VTK keep every attribute (see module docstring).

    ``vertex_colors`` / ``face_colors``: optional (N, 3|4) colours in [0, 1] (or uint8) that
    override the mesh's ``color`` attributes. ``binary`` (PLY, VTU / VTK): None picks binary
    unless a PLY has face properties (ASCII then, so that meshio reads them).
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in WRITE_FORMATS:
        raise MeshError(f"cannot write format '{p.suffix}' (writable: {', '.join(WRITE_FORMATS)})", file=str(p))
    if ext in (".ply", ".vtu", ".vtk"):
        vattr = dict(mesh.vertex_attributes) if attributes else {}
        fattr = dict(mesh.face_attributes) if attributes else {}
        if vertex_colors is not None:
            vattr["color"] = np.asarray(vertex_colors)
        if face_colors is not None:
            fattr["color"] = np.asarray(face_colors)
        if ext != ".ply":
            _write_meshio(p, mesh.vertices, [("triangle", mesh.faces)], vattr, fattr, binary=binary is not False)
            return p
        if binary is None:
            binary = not _ply_columns(fattr, len(mesh.faces))
        data = ply_bytes(mesh.vertices, mesh.faces, vattr, fattr, binary=binary)
        with atomic_open(p, "wb") as fh:
            fh.write(data)
        return p
    tm = mesh.to_trimesh()
    with atomic_path(p) as tmp:
        tm.export(str(tmp), file_type=ext[1:])
    return p


def _color_u8(arr: np.ndarray, n: int) -> np.ndarray:
    """(n, k) uint8 colour channels from float colours in [0, 1] or integer ones."""
    if arr.dtype.kind == "f":
        arr = np.clip(np.round(arr * 255), 0, 255)
    return arr.astype(np.uint8).reshape(n, arr.shape[1] if arr.ndim == 2 else -1)


def _typed_attributes(attrs: dict[str, np.ndarray], n: int):
    """``(name, array)`` of each attribute in a type the PLY and meshio writers take: ``n`` rows
    checked, colours as uint8, booleans as uint8, 64-bit integers as 32-bit; strings and objects
    (no file type) left out."""
    for name, arr in attrs.items():
        arr = np.asarray(arr)
        if len(arr) != n:
            raise MeshError(f"attribute has {len(arr)} rows for {n} elements", field=name)
        if name == "color":
            arr = _color_u8(arr, n)
        elif arr.dtype.kind == "b":
            arr = arr.astype(np.uint8)
        elif arr.dtype.kind in "iu" and arr.dtype.itemsize == 8:
            arr = arr.astype(np.int32 if arr.dtype.kind == "i" else np.uint32)
        elif arr.dtype.kind not in "iuf":
            continue
        yield name, arr


def _ply_columns(attrs: dict[str, np.ndarray], n: int) -> list[tuple[str, np.ndarray]]:
    cols: list[tuple[str, np.ndarray]] = []
    for name, arr in _typed_attributes(attrs, n):
        if name == "color":
            cols.extend((_COLOR_PROPS[k], arr[:, k]) for k in range(arr.shape[1]))
        elif arr.ndim == 1:
            cols.append((name, arr))
        else:
            arr = arr.reshape(n, int(np.prod(arr.shape[1:])))
            cols.extend((f"{name}_{k}", arr[:, k]) for k in range(arr.shape[1]))
    return cols


_PLY_TYPES = {"u1": "uchar", "i1": "char", "u2": "ushort", "i2": "short", "u4": "uint", "i4": "int",
              "f4": "float", "f8": "double"}


def ply_bytes(vertices, faces, vertex_attributes=None, face_attributes=None, binary: bool = True) -> bytes:
    """A PLY file (double coordinates, attributes as properties) as bytes."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    vcols = [("x", vertices[:, 0]), ("y", vertices[:, 1]), ("z", vertices[:, 2])]
    vcols += _ply_columns(vertex_attributes or {}, len(vertices))
    fcols = _ply_columns(face_attributes or {}, len(faces))
    endian = "<"

    def dtype_of(cols):
        return [(n, endian + np.asarray(a).dtype.str[1:]) for n, a in cols]

    vdt = dtype_of(vcols)
    fdt = [("count", "u1"), ("vertex_indices", endian + "i4", (3,))] + dtype_of(fcols)
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              "comment written by relupipe", f"element vertex {len(vertices)}"]
    header += [f"property {_PLY_TYPES[t[1:]]} {n}" for n, t in vdt]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header += [f"property {_PLY_TYPES[t[1:]]} {n}" for n, t in dtype_of(fcols)]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    va = np.empty(len(vertices), dtype=vdt)
    for n, a in vcols:
        va[n] = a
    fa = np.empty(len(faces), dtype=fdt)
    fa["count"] = 3
    fa["vertex_indices"] = faces
    for n, a in fcols:
        fa[n] = a
    if binary:
        return head + va.tobytes() + fa.tobytes()
    lines = _ascii_rows([a for _, a in vcols])
    flines = _ascii_rows([np.full(len(faces), 3)] + [faces[:, k] for k in range(faces.shape[1])]
                         + [a for _, a in fcols]) if len(faces) else []
    rows = lines + flines
    return head + ("\n".join(rows) + "\n" if rows else "").encode("ascii")


def _ascii_rows(columns: list[np.ndarray]) -> list[str]:
    """Rows of space-separated values: floats as Python's shortest exact repr, ints as ints."""
    # tolist() gives Python floats and ints (bools for a bool array): the builtins mapped over
    # them, the same text as repr(float(x)) and str(int(x)) without a Python call per value
    texts = []
    for a in columns:
        a = np.asarray(a)
        if a.dtype.kind == "f":
            texts.append(map(repr, a.astype(np.float64).tolist()))
        else:
            texts.append(map(str, map(int, a.tolist())))
    return list(map(" ".join, zip(*texts)))


def _meshio_data(attrs: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    return dict(_typed_attributes(attrs, n))


def _write_meshio(p: Path, points, cells: list[tuple[str, np.ndarray]], point_data, cell_data,
                  binary: bool = True) -> None:
    import meshio

    points = np.asarray(points, dtype=np.float64)
    n_cells = sum(len(c) for _, c in cells)
    pdata = _meshio_data(point_data or {}, len(points))
    cdata = {k: [v] for k, v in _meshio_data(cell_data or {}, n_cells).items()}
    if n_cells == 0:  # meshio cannot write an empty cell block: no cells, no cell data
        cells, cdata = [], {}
    m = meshio.Mesh(points, [(t, np.asarray(c, dtype=np.int64)) for t, c in cells],
                    point_data=pdata, cell_data=cdata)
    fmt = {".vtu": "vtu", ".vtk": "vtk"}[p.suffix.lower()]
    with atomic_path(p) as tmp, contextlib.redirect_stdout(io.StringIO()):
        meshio.write(str(tmp), m, file_format=fmt, binary=binary)


EDGE_FORMATS = (".ply", ".vtk", ".vtu")


def write_edges(path: str | os.PathLike, points, edges, edge_attributes=None,
                binary: bool | None = None) -> Path:
    """Line segments ``edges`` (S, 2) between ``points`` (P, 3), written atomically as a PLY with
    ``element edge`` (``vertex1 vertex2`` and one property per attribute; ASCII by default,
    read as lines by trimesh, open3d and pymeshlab) or as VTK / VTU line cells (meshio)."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in EDGE_FORMATS:
        raise MeshError(f"cannot write edges as '{p.suffix}' (writable: {', '.join(EDGE_FORMATS)})", file=str(p))
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    attrs = dict(edge_attributes or {})
    if ext != ".ply":
        _write_meshio(p, points, [("line", edges)], {}, attrs, binary=binary is not False)
        return p
    ecols = [("vertex1", edges[:, 0].astype(np.int32)), ("vertex2", edges[:, 1].astype(np.int32))]
    ecols += _ply_columns(attrs, len(edges))
    binary = bool(binary)
    endian = "<"
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
              "comment written by relupipe", f"element vertex {len(points)}",
              "property double x", "property double y", "property double z",
              f"element edge {len(edges)}"]
    header += [f"property {_PLY_TYPES[np.asarray(a).dtype.str[1:]]} {n}" for n, a in ecols]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    if binary:
        edt = [(n, endian + np.asarray(a).dtype.str[1:]) for n, a in ecols]
        ea = np.empty(len(edges), dtype=edt)
        for n, a in ecols:
            ea[n] = a
        data = head + points.astype("<f8").tobytes() + ea.tobytes()
    else:
        rows = _ascii_rows([points[:, k] for k in range(3)]) + _ascii_rows([a for _, a in ecols])
        data = head + "".join(r + "\n" for r in rows).encode("ascii")
    with atomic_open(p, "wb") as fh:
        fh.write(data)
    return p


def write_obj(path, V: np.ndarray, F: np.ndarray) -> None:
    """Plain OBJ (vertices, 1-based triangles), written atomically."""
    buf = io.StringIO()
    np.savetxt(buf, V, fmt="v %.17g %.17g %.17g")
    np.savetxt(buf, np.asarray(F, dtype=np.int64) + 1, fmt="f %d %d %d")
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(buf.getvalue())

"""``input_labels.txt`` follows the input file's own faces (issue #20): a volume ``.mesh`` with a
``Triangles`` / ``Quadrilaterals`` section gets one label per entry of that section, in its
order (a hex quad one label, not two); one without gets one per boundary face of its cells,
written beside it as ``input_boundary.mesh``. Checked against the file's text, parsed here
independently of meshio."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_mesh
from relupipe.registry import resolve
from relupipe.state import State


def _medit(path):
    """(vertices, {section: (n, k) 0-based corners}) of a Medit file, parsed by hand."""
    words = path.read_text().split()
    sizes = {"Vertices": 4, "Triangles": 4, "Quadrilaterals": 5, "Tetrahedra": 5, "Hexahedra": 9, "Edges": 3}
    out, i = {}, 0
    while i < len(words):
        w = words[i]
        if w in sizes:
            n = int(words[i + 1])
            rows = np.array(words[i + 2:i + 2 + n * sizes[w]], dtype=float).reshape(n, sizes[w])
            out[w] = rows[:, :3] if w == "Vertices" else rows[:, :-1].astype(np.int64) - 1
            i += 2 + n * sizes[w]
        else:
            i += 1
    return out.pop("Vertices"), out


def _axis_of_polygons(points, polys):
    """Axis (0 X, 1 Y, 2 Z) of each polygon's Newell normal, and whether it is clear (> 0.9)."""
    p = points[polys]
    n = np.cross(p, np.roll(p, -1, axis=1)).sum(axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.abs(n).argmax(axis=1), np.abs(n).max(axis=1) > 0.9


def _run_export(tmp_path, path):
    state = State(out_dir=tmp_path)
    state.vars["input"] = str(path)
    for name in ("load", "graphcut", "export"):
        state.current_stage = name
        resolve(name)().run(state)
    return state


@pytest.mark.parametrize("name, section", [("hex_block_out.mesh", "Quadrilaterals"),
                                           ("tet_octopus_low.mesh", "Triangles")])
def test_input_labels_follow_the_files_own_faces(tmp_path, name, section):
    path = shared_mesh(name)
    state = _run_export(tmp_path, path)
    points, sections = _medit(path)
    faces = sections[section]
    lines = np.loadtxt(tmp_path / "input_labels.txt", dtype=np.int64)
    assert len(lines) == len(faces)  # hex_block_out: 1,200 (one per quad), not 2,400
    assert len(lines) < state.input_mesh.n_faces or section == "Triangles"
    # each line is the label of that face of the file: its axis is the face's normal axis
    axis, clear = _axis_of_polygons(points, faces)
    assert clear.sum() > 0.25 * len(faces)
    agree = (lines[clear] // 2) == axis[clear]
    assert agree.mean() > 0.97, f"{(~agree).sum()} of {clear.sum()} faces disagree"
    # and exactly the labels of the loaded boundary's triangles of that face (matched by position)
    inp = state.input_mesh
    where = {tuple(c): i for i, c in enumerate(inp.vertices.tolist())}
    # meshio reads Medit version-1 coordinates as float32
    remap = np.array([where.get(tuple(c), -1) for c in points.astype(np.float32).astype(np.float64).tolist()])
    tri_label = {frozenset(f): int(lab) for f, lab in zip(inp.faces.tolist(), state.labels)}
    for f, lab in zip(remap[faces].tolist(), lines):
        got = {tri_label[t] for t in ([frozenset(f)] if len(f) == 3 else
                                      [frozenset(f[:3]), frozenset([f[0], f[2], f[3]]),
                                       frozenset(f[1:]), frozenset([f[0], f[1], f[3]])]) if t in tri_label}
        assert got and lab in got
    met = state.metrics["export"]
    assert met["input_labels_faces"] == len(faces)
    assert "input_valid" in met and isinstance(met["input_valid"], bool)
    if name == "hex_block_out.mesh":
        assert met["input_valid"] is True  # graph cut on the block: valid, and so on its quads


def test_input_labels_of_a_volume_without_surface_section(tmp_path):
    path = shared_mesh("tet_mambo_B0.mesh")
    state = _run_export(tmp_path, path)
    points, sections = _medit(path)
    assert "Triangles" not in sections
    lines = np.loadtxt(tmp_path / "input_labels.txt", dtype=np.int64)
    assert len(lines) == state.input_mesh.n_faces == 992
    np.testing.assert_array_equal(lines, state.labels)  # nothing remeshed: the boundary's own labels
    bpoints, bsections = _medit(tmp_path / "input_boundary.mesh")
    np.testing.assert_allclose(bpoints, points, rtol=1e-6)  # the file's numbering: all 999 vertices kept
    tris = bsections["Triangles"]
    assert len(tris) == len(lines)
    # the written boundary's triangles are the loaded mesh's, in order
    np.testing.assert_allclose(points[tris].mean(axis=1), state.input_mesh.vertices[state.input_mesh.faces].mean(axis=1),
                               rtol=1e-6, atol=1e-6)
    refs = np.array((tmp_path / "input_boundary.mesh").read_text().split("Triangles")[1].split()[1:1 + 4 * len(tris)],
                    dtype=np.int64).reshape(-1, 4)[:, 3]
    np.testing.assert_array_equal(refs, lines)
    from relupipe.polycube.charts import input_labeling_report

    assert state.metrics["export"]["input_valid"] == input_labeling_report(state.input_mesh, lines)["input_valid"]


def test_surface_inputs_keep_input_labels_as_before(tmp_path):
    from relupipe.mesh.generators import lblock
    from relupipe.mesh.io import file_faces, write_mesh

    path = write_mesh(lblock(n=1), tmp_path / "l.obj")
    assert file_faces(path, lblock(n=1)) is None

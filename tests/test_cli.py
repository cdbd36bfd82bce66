"""The command line through click's runner: run, validate, stages, bad input, --debug, plugins."""

from __future__ import annotations

import json
import os
import re
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import PIPELINES, ROOT, SAMPLES, shared_mesh
from relupipe.cli import main


@pytest.fixture
def runner(monkeypatch):
    monkeypatch.chdir(ROOT)  # command-line paths (samples/...) are relative to the repository root
    return CliRunner()


def invoke(runner, *args):
    return runner.invoke(main, [str(a) for a in args], catch_exceptions=False)


def write(path, text):
    path.write_text(textwrap.dedent(text).lstrip())
    return path


def error_lines(result) -> list[str]:
    """stderr without the progress lines ("[1/3] load")."""
    return [line for line in result.stderr.splitlines()
            if line.strip() and not re.match(r"\[\d+/\d+\] ", line)]


def assert_one_line_error(result, *needles):
    assert result.exit_code != 0
    lines = error_lines(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ")
    assert "Traceback" not in result.output
    for n in needles:
        assert str(n) in lines[0], lines[0]
    return lines[0]


LBLOCK = SAMPLES / "lblock.obj"  # pipelines written in tmp_path name it whole (theirs would be read from tmp_path)

PREP = f"""
vars: {{input: {LBLOCK}}}
stages:
  - type: load
  - type: clean
  - type: export
"""


def prep(tmp_path):
    """load -> clean -> export, independent of how pipelines/polycube.yaml grows."""
    path = tmp_path / "prep.yaml"
    if not path.exists():
        path.write_text(PREP.lstrip())
    return path


def assert_nothing_written(out_root):
    """No run folder, no partial folder: a failed run leaves the output root as it was."""
    if out_root.exists():
        assert [p.name for p in out_root.iterdir()] == []


# --- good runs ------------------------------------------------------------------------------


def test_run_default_pipeline(runner, tmp_path):
    """The README's quick start: pipelines/polycube.yaml on the bundled L-block."""
    out = tmp_path / "runs"
    r = invoke(runner, "run", PIPELINES / "polycube.yaml", "--out", out)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines()[-1] == f"results: {out / 'lblock'}"
    assert re.fullmatch(r"summary: lblock: valid=yes fidelity=[01]\.\d{4} charts=\d+ polycube_flips=\d+ seconds=[\d.]+",
                        r.stderr.strip().splitlines()[-1]), r.stderr
    run_dir = out / "lblock"
    assert {"surface.ply", "metrics.json", "run.json"} <= {p.name for p in run_dir.iterdir()}
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["input"]["faces"] == 1792
    assert [p.name for p in out.iterdir()] == ["lblock"]  # no partial folder left behind
    # an axis-aligned L-block: a valid labeling that fits every face, with planar boundaries
    charts = metrics["charts"]
    assert charts["valid"] and charts["fidelity"] > 0.999 and charts["planarity_rms_mean"] < 1e-6
    # best_of: the L-block's graph cut is valid as it comes, so the first surface meets stop_when
    # and the finer two are listed unrun; only the winner's files stay
    surface = metrics["surface"]
    assert len(surface["candidates"]) == 3 and "score" in surface["candidates"][0]
    assert all("met stop_when" in c["skipped"] for c in surface["candidates"][1:])
    assert not any(p.name.startswith(("surface-", ".surface-")) for p in run_dir.iterdir())
    polycube = {k: metrics["polycube"].get(k) for k in ("method", "flipped", "collapsed", "feasible", "reason",
                                                         "deform", "time_limit_reached", "solve_s")}
    assert "warning" not in r.stderr, (r.stderr, polycube)
    assert "surface 1/3 [1/6] subdivide" in r.stderr  # candidates' progress


def test_run_warns_when_the_result_is_not_valid(runner, tmp_path):
    import trimesh

    sphere = trimesh.creation.icosphere(3)
    hemi = trimesh.Trimesh(sphere.vertices, sphere.faces[sphere.triangles_center[:, 2] > 0])
    hemi.export(tmp_path / "hemi.obj")  # open: the charts along its rim miss neighbours
    r = invoke(runner, "run", PIPELINES / "graphcut.yaml", "--input", tmp_path / "hemi.obj",
               "--out", tmp_path / "runs", "-q")
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "runs" / "hemi" / "metrics.json").read_text())
    assert metrics["valid"] is False
    n = metrics["charts"]["invalid_charts"]
    assert n > 0 and r.stderr.strip() == f"warning: hemi: the result is not valid: {n} invalid charts"
    # without -q the summary comes first: the warning is the run's last line
    r = invoke(runner, "run", PIPELINES / "graphcut.yaml", "--input", tmp_path / "hemi.obj",
               "--out", tmp_path / "runs2")
    assert r.exit_code == 0, r.output
    last = r.stderr.strip().splitlines()
    assert last[-2].startswith("summary: hemi: valid=no ")
    assert last[-1] == f"warning: hemi: the result is not valid: {n} invalid charts"
    # a batch counts and names them
    (tmp_path / "in").mkdir()
    (tmp_path / "hemi.obj").rename(tmp_path / "in" / "hemi.obj")
    trimesh.creation.box().export(tmp_path / "in" / "box.obj")
    r = invoke(runner, "batch", tmp_path / "in", "-p", PIPELINES / "graphcut.yaml", "-o", tmp_path / "b",
               "-j", "1", "-q")
    assert r.exit_code == 0, r.output
    assert r.stderr.strip() == "warning: 1 result is not valid (valid or export.input_valid false in metrics.json): hemi"
    assert r.stdout.startswith("2 ok, 0 failed;")


def test_run_prep_pipeline(runner, tmp_path):
    out = tmp_path / "runs"
    r = invoke(runner, "run", prep(tmp_path), "--out", out)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == f"results: {out / 'lblock'}"
    metrics = json.loads((out / "lblock" / "metrics.json").read_text())
    assert metrics["clean"]["changed"] is False and metrics["export"]["faces"] == 1792
    assert sorted(p.name for p in (out / "lblock").iterdir()) == ["metrics.json", "run.json", "surface.ply"]


def test_run_volume_mesh_with_input_and_set(runner, tmp_path):
    out = tmp_path / "runs"
    spec = write(tmp_path / "p.yaml", f"""
        vars: {{input: {LBLOCK}}}
        stages:
          - type: load
          - type: remesh
            edge_percent: 10
            iterations: 2
          - type: export
    """)
    r = invoke(runner, "--debug", "run", spec, "--input", shared_mesh("tet_mambo_B0.mesh"), "--out", out,
               "--set", "remesh.edge_percent=8", "-q")
    assert r.exit_code == 0, r.output
    m = json.loads((out / "tet_mambo_B0" / "metrics.json").read_text())
    assert m["input"]["faces"] == 992
    assert m["remesh"]["target_edge_length"] == pytest.approx(0.08 * m["input"]["bbox_diagonal"])


def test_icosphere_pipeline(runner, tmp_path):
    spec = write(tmp_path / "sphere.yaml", """
        name: sphere
        stages:
          - type: icosphere
            vertices: 2000
          - type: subdivide
            method: midpoint
          - type: export
            filename: sphere.obj
    """)
    r = invoke(runner, "run", spec, "--out", tmp_path / "o")
    assert r.exit_code == 0, r.output
    m = json.loads((tmp_path / "o" / "sphere" / "metrics.json").read_text())
    assert m["input"]["vertices"] == 2562 and m["subdivide"]["faces"] == [5120, 20480]


def test_pipeline_paths_are_read_from_the_pipeline_folder(runner, tmp_path, monkeypatch):
    """A path written in the pipeline (vars.input, load's path, a ${VAR} of the file) is read from the
    file's folder; --input, --set and --var paths from the working directory."""
    import shutil

    from relupipe.pipeline import read_spec

    (tmp_path / "pipes").mkdir()
    (tmp_path / "meshes").mkdir()
    work = tmp_path / "work" / "sub"  # ../meshes from here is not the pipeline's ../meshes
    work.mkdir(parents=True)
    shutil.copy(LBLOCK, tmp_path / "meshes" / "block.obj")
    shutil.copy(LBLOCK, work / "here.obj")
    spec = write(tmp_path / "pipes" / "p.yaml", """
        vars: {input: ../meshes/block.obj}
        stages:
          - type: load
          - type: export
    """)
    monkeypatch.chdir(work)
    r = invoke(runner, "run", "../../pipes/p.yaml", "--out", tmp_path / "runs", "-q")
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "runs" / "block" / "metrics.json").read_text())
    assert metrics["input"]["faces"] == 1792
    # the command line's paths stay relative to the working directory
    r = invoke(runner, "run", "../../pipes/p.yaml", "--input", "here.obj", "--out", tmp_path / "runs", "-q")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "runs" / "here" / "run.json").exists()
    # a load path written in the file, plain or through a variable of the file; overridden by --set / --var
    spec.write_text("vars: {mesh: ../meshes/block.obj}\nstages:\n  - {type: load, path: ../meshes/block.obj}\n"
                    "  - {type: load, name: again, path: '${mesh}'}\n")
    p, problems = read_spec("../../pipes/p.yaml", {}, [("again.path", "here.obj")])
    assert not problems and os.path.samefile(p.stages[0].config.path, tmp_path / "meshes" / "block.obj")
    assert p.stages[1].config.path == "here.obj"
    p, problems = read_spec("../../pipes/p.yaml", {"mesh": "here.obj"})
    assert not problems and os.path.samefile(p.stages[0].config.path, tmp_path / "meshes" / "block.obj")
    assert p.stages[1].config.path == "here.obj"
    p, _ = read_spec("../../pipes/p.yaml")
    assert os.path.samefile(p.stages[1].config.path, tmp_path / "meshes" / "block.obj")
    # the shipped pipelines' sample from the repository root and from any other folder
    for cwd in (ROOT, work):
        monkeypatch.chdir(cwd)
        p, problems = read_spec(os.path.relpath(PIPELINES / "polycube.yaml"))
        assert not problems and os.path.samefile(p.vars["input"], LBLOCK)
    monkeypatch.chdir(ROOT)
    assert read_spec("pipelines/polycube.yaml")[0].vars["input"] == "samples/lblock.obj"


def test_bare_list_of_stages_is_a_pipeline(runner, tmp_path):
    """The README: 'A pipeline is a YAML list of stages'; the file may be just that list."""
    spec = write(tmp_path / "bare.yaml", f"""
        - type: load
          path: {LBLOCK}
        - type: clean
        - type: export
    """)
    r = invoke(runner, "validate", spec)
    assert r.exit_code == 0 and r.stdout.strip() == f"{spec}: ok (3 stages: load, clean, export)", r.output
    out = tmp_path / "runs"
    r = invoke(runner, "run", spec, "--out", out, "-q")
    assert r.exit_code == 0, r.output
    assert json.loads((out / "bare" / "metrics.json").read_text())["export"]["faces"] == 1792  # named as the file
    # ${input} as in a full pipeline; problems keep their lines as in a full pipeline; problems keep their lines
    spec.write_text("- type: load\n  path: ${input}\n- type: clean\n  merge_tolerence: 1\n")
    assert_one_line_error(invoke(runner, "validate", spec, "--var", "input=samples/lblock.obj"),
                                 f"{spec}:4", "merge_tolerence", "did you mean 'merge_tolerance'")
    assert_one_line_error(invoke(runner, "validate", write(tmp_path / "scalar.yaml", "just text\n")),
                          "a YAML list of stages, or a mapping with a 'stages' list")


# --- validate and stages --------------------------------------------------------------------


def test_validate_reports_every_problem_with_lines(runner, tmp_path):
    spec = write(tmp_path / "bad.yaml", f"""
        vars: {{input: {LBLOCK}}}
        stages:
          - type: load
          - type: claen
          - type: remesh
            edge_procent: 2
          - type: subdivide
            iterations: many
          - type: export
    """)
    r = invoke(runner, "validate", spec)
    assert r.exit_code != 0
    lines = error_lines(r)
    assert len(lines) == 3, r.stderr
    assert f"{spec}:4" in lines[0] and "claen" in lines[0] and "did you mean 'clean'" in lines[0]
    assert f"{spec}:6" in lines[1] and "edge_procent" in lines[1] and "did you mean 'edge_percent'" in lines[1]
    assert f"{spec}:8" in lines[2] and "iterations" in lines[2] and "many" in lines[2]
    assert "Traceback" not in r.output


def test_validate_refuses_missing_inputs_and_unwritable_formats(runner, tmp_path):
    """One line per problem naming the file, stage and field; non-zero exit; no traceback."""
    spec = write(tmp_path / "p.yaml", """
        vars: {input: nowhere.obj}
        stages:
          - type: load
          - type: export
    """)
    line = assert_one_line_error(invoke(runner, "validate", spec), f"{spec}:3", "stage 'load'", "field 'path'",
                                 "not found", tmp_path / "nowhere.obj")
    assert "${input}" in line
    spec.write_text(f"stages:\n  - {{type: load, path: {tmp_path}}}\n  - {{type: export}}\n")
    assert_one_line_error(invoke(runner, "validate", spec), f"{spec}:2", "stage 'load'", "is not a file")
    # from the command line, from the working directory
    assert_one_line_error(invoke(runner, "validate", PIPELINES / "polycube.yaml", "--var", "input=samples/nope.obj"),
                          "polycube.yaml", "stage 'load'", "field 'path'", "not found: samples/nope.obj")
    assert_one_line_error(invoke(runner, "run", PIPELINES / "polycube.yaml", "--set", "load.path=nope.ply",
                                 "--out", tmp_path / "runs"), "stage 'load'", "not found: nope.ply")
    assert_nothing_written(tmp_path / "runs")
    # an output whose format the writer cannot write
    assert_one_line_error(invoke(runner, "validate", PIPELINES / "hex.yaml", "--set", "volume_map.filename=v.obj"),
                          "hex.yaml", "stage 'volume_map'", "field 'filename'", "must end with .vtk")
    assert_one_line_error(invoke(runner, "validate", PIPELINES / "polycube.yaml", "--set",
                                 "polycube.filename=polycube.xyz"), "stage 'polycube'", "field 'filename'")


def test_validate_ok(runner):
    r = invoke(runner, "validate", PIPELINES / "polycube.yaml")
    assert r.exit_code == 0 and "ok" in r.stdout


def test_validate_every_pipeline_given(runner, tmp_path):
    """``relupipe validate pipelines/*.yaml``: each is checked; one bad file fails the lot."""
    bundled = sorted(PIPELINES.glob("*.yaml"))
    r = invoke(runner, "validate", *bundled)
    assert r.exit_code == 0, r.output
    assert [line.split(":")[0] for line in r.stdout.splitlines()] == [str(p) for p in bundled]
    bad = write(tmp_path / "bad.yaml", """
        stages:
          - type: claen
    """)
    r = invoke(runner, "validate", PIPELINES / "graphcut.yaml", bad)
    assert r.exit_code != 0 and "graphcut.yaml: ok" in r.stdout
    assert len(error_lines(r)) == 1 and "bad.yaml" in r.stderr


def test_stages_lists_preparation_stages(runner):
    r = invoke(runner, "stages")
    assert r.exit_code == 0, r.output
    listed = {line.split()[0] for line in r.stdout.splitlines() if line.startswith("  ")}
    assert {"load", "icosphere", "clean", "remesh", "subdivide", "export"} <= listed
    assert "Repair the mesh with pymeshlab" in r.stdout


def test_stages_clean_shows_options(runner):
    r = invoke(runner, "stages", "clean")
    assert r.exit_code == 0, r.output
    out = r.stdout
    assert "merge_tolerance: float = 1e-06" in out
    assert "repair_non_manifold: bool = true" in out
    assert "fraction of the bounding-box" in out
    assert "reads: mesh" in out


def test_stages_show_choices_and_bounds_without_python_reprs(runner):
    out = invoke(runner, "stages", "polycube").stdout
    assert 'method: str = "embed"  [one of: "embed", "deform"]' in out
    assert "iterations: int = 5  [>= 0, <= 10000]" in out and "regularization: float = 1e-09  [> 0, <= 1]" in out
    out = invoke(runner, "stages", "load").stdout
    assert "path: str | None = null" in out
    listing = invoke(runner, "stages").stdout
    names = [line.split()[0] for line in listing.splitlines() if line.startswith("  ")]
    every = "".join(invoke(runner, "stages", n).stdout for n in names)
    for python in ("<class", "Literal", "typing", "Optional", "LossSpec(", "RankKey(", "PydanticUndefined"):
        assert python not in every, python
    assert 'losses: list[LossSpec] = [{"type": "contour", "weight": 1.0' in every


def test_stages_json(runner):
    r = invoke(runner, "stages", "--json")
    assert r.exit_code == 0, r.output
    items = json.loads(r.stdout)
    by_name = {(i["kind"], i["name"]): i for i in items}
    assert {"stage", "loss", "initializer"} == {k for k, _ in by_name}
    poly = by_name["stage", "polycube"]
    assert poly["summary"].startswith("Deform the cut mesh") and "polycube" in poly["writes"]
    options = {o["name"]: o for o in poly["options"]}
    assert options["method"]["choices"] == ["embed", "deform"] and options["method"]["default"] == "embed"
    assert options["iterations"]["bounds"] == {"ge": 0, "le": 10000} and options["iterations"]["type"] == "int"
    assert options["method"]["description"].startswith("'embed':")
    assert by_name["stage", "best_of"]["options"][0]["required"] is True
    assert all(set(o) == {"name", "type", "default", "required", "choices", "bounds", "description"}
               for i in items for o in i["options"])
    one = json.loads(invoke(runner, "stages", "contour", "--json").stdout)
    assert [(i["kind"], i["name"]) for i in one] == [("loss", "contour")]
    assert_one_line_error(invoke(runner, "stages", "polycub", "--json"), "did you mean 'polycube'")


def test_stages_remesh_options(runner):
    out = invoke(runner, "stages", "remesh").stdout
    for opt in ("edge_length", "edge_percent", "feature_angle", "iterations"):
        assert f"{opt}:" in out


def test_every_command_is_in_the_readme():
    """The README documents each command, relupipe show included (what it opens, that it has no options)."""
    readme = (ROOT / "README.md").read_text()
    for name in main.commands:
        assert f"relupipe {name} " in readme, name
    show = readme[readme.index("`relupipe show RUN_DIR`"):]
    show = show[:show.index("\n## ")]
    for opened in ("cut.ply", "cut_labels.txt", "surface.ply", "boundaries.obj", "pins.positions", "polycube.ply",
                   "polycube.obj", "relupipe show --help", "DISPLAY"):
        assert opened in show, opened
    assert not [p for p in main.commands["show"].params if p.name != "run_dir"]  # no options to document


# --- bad input ------------------------------------------------------------------------------

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
BAD_MESHES = {
    "empty": ("m.obj", b"", "empty"),
    "garbage": ("m.ply", b"\x00\xffnot a mesh\x13" * 30, "cannot read PLY"),
    "garbage_obj": ("m.obj", b"\x00\xffnot a mesh\x13" * 30, "binary data"),
    "garbage_mesh": ("m.mesh", b"\x00\xffnot a mesh\x13" * 30, "cannot read MESH"),
    "nan": ("m.obj", (TRI.replace("v 1 0 0", "v 1 nan 0") + "f 1 2 3\n").encode(), "field 'vertices'"),
    "bad_index": ("m.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", "field 'faces'"),
    "no_faces": ("m.obj", TRI.encode(), "no faces"),
}


@pytest.mark.parametrize("case", sorted(BAD_MESHES))
def test_bad_mesh_one_line_error_and_earlier_result_kept(runner, tmp_path, case):
    name, data, needle = BAD_MESHES[case]
    out = tmp_path / "runs"
    mesh = tmp_path / name
    good = read_sample_as(mesh)
    r = invoke(runner, "run", prep(tmp_path), "--input", mesh, "--out", out)
    assert r.exit_code == 0, r.output
    before = {p.name: p.read_bytes() for p in (out / "m").iterdir()}
    assert good and "surface.ply" in before

    mesh.write_bytes(data)
    r = invoke(runner, "run", prep(tmp_path), "--input", mesh, "--out", out)
    assert_one_line_error(r, mesh, "stage 'load'", needle)
    # the earlier result is intact and nothing else (no partial folder) was written
    assert [p.name for p in out.iterdir()] == ["m"]
    assert {p.name: p.read_bytes() for p in (out / "m").iterdir()} == before


def read_sample_as(path):
    """Write the L-block sample in ``path``'s format (the earlier, good result)."""
    from relupipe.mesh.generators import lblock
    from relupipe.mesh.io import write_mesh

    if path.suffix == ".mesh":  # a volume: one tet
        import meshio

        pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
        meshio.write(str(path), meshio.Mesh(pts, [("tetra", np.array([[0, 1, 2, 3]]))]))
        return True
    write_mesh(lblock(n=1), path)
    return True


def test_missing_mesh(runner, tmp_path):
    out = tmp_path / "runs"
    r = invoke(runner, "run", prep(tmp_path), "--input", tmp_path / "nope.obj", "--out", out)
    assert_one_line_error(r, "nope.obj", "not found")
    assert_nothing_written(out)


def test_missing_pipeline(runner, tmp_path):
    r = invoke(runner, "run", tmp_path / "nope.yaml", "--out", tmp_path / "runs")
    assert_one_line_error(r, "nope.yaml", "not found")


SPEC_ERRORS = {
    "unknown_stage": ("stages:\n  - type: load\n  - type: remesch\n", ["remesch", "did you mean 'remesh'", ":3"]),
    "misspelt_option": ("stages:\n  - type: load\n  - type: clean\n    merge_tolerence: 0.1\n",
                        ["merge_tolerence", "did you mean 'merge_tolerance'", ":4", "stage 'clean'"]),
    "wrong_type": ("stages:\n  - type: load\n  - type: subdivide\n    iterations: lots\n",
                   ["iterations", "lots", ":4", "stage 'subdivide'"]),
    "wrong_literal": ("stages:\n  - type: load\n  - type: subdivide\n    method: butterfly\n",
                      ["method", "butterfly", ":4"]),
    # a loss's own option beside its spec's keys: the spec's keys are listed, not optimize's
    "loss_option_outside_options": ("stages:\n  - type: load\n  - type: pins\n  - type: optimize\n    losses:\n"
                                    "      - {type: contour, triples: none}\n",
                                    ["losses.0.triples", "options: type, weight, ramp, options",
                                     "a loss's own options go under 'options'", "stage 'optimize'"]),
    "yaml_syntax": ("stages:\n  - type: load\n  - type: [clean\n", ["YAML", ":4"]),
    "yaml_indent": ("stages:\n  - type: load\n   path: x\n", ["YAML", ":3"]),
}


@pytest.mark.parametrize("case", sorted(SPEC_ERRORS))
def test_bad_spec_one_line_error(runner, tmp_path, case):
    text, needles = SPEC_ERRORS[case]
    spec = tmp_path / "p.yaml"
    spec.write_text(f"vars: {{input: {LBLOCK}}}\n" + text)
    out = tmp_path / "runs"
    line = assert_one_line_error(invoke(runner, "run", spec, "--out", out), spec)
    for n in needles:
        n = n.replace(":", f"{spec}:", 1) if n.startswith(":") else n
        if n.startswith(str(spec)):  # line numbers count the vars line prepended above
            n = f"{spec}:{int(n.rsplit(':', 1)[1]) + 1}"
        assert n in line, line
    assert_nothing_written(out)


def test_bad_set_option(runner, tmp_path):
    r = invoke(runner, "run", prep(tmp_path), "--out", tmp_path / "runs",
               "--set", "clean.merge_tolerance=-1")
    assert_one_line_error(r, "stage 'clean'", "merge_tolerance")
    assert_nothing_written(tmp_path / "runs")


def test_ambiguous_set_is_refused_with_each_stage_addressed(runner, tmp_path):
    """polycube.yaml has a charts stage inside each of its two best_of stages."""
    from relupipe.pipeline import read_spec

    line = assert_one_line_error(invoke(runner, "validate", PIPELINES / "polycube.yaml", "--set", "charts.enabled=false"),
                                 "'charts' names 2 stages", "surface/charts.enabled", "map/charts.enabled")
    assert line.count("line ") == 2
    assert_one_line_error(invoke(runner, "validate", PIPELINES / "polycube.yaml", "--set", "remesh.edge_percent=3"),
                          "surface/remesh#1.edge_percent", "surface/remesh#2.edge_percent")
    assert_one_line_error(invoke(runner, "validate", PIPELINES / "polycube.yaml", "--set", "surface/remesh.iterations=3"),
                          "'remesh' names 2 stages inside 'surface'", "surface/remesh#1, surface/remesh#2")
    assert_one_line_error(invoke(runner, "validate", PIPELINES / "polycube.yaml", "--set", "surface/remesh#3.iterations=3"),
                          "no stage 'remesh#3' inside 'surface'")
    # each address reaches its stage alone
    p, problems = read_spec(PIPELINES / "polycube.yaml", {}, [("map/charts.enabled", False)])
    surface, final = p.stages[2].config._chains, p.stages[3].config._chains
    assert not problems and all(e.enabled for c in surface for e in c if e.name == "charts")
    assert not any(e.enabled for c in final for e in c if e.name == "charts")
    p, problems = read_spec(PIPELINES / "polycube.yaml", {}, [("surface/charts.enabled", False),
                                                             ("surface/remesh#2.edge_percent", 1.5),
                                                             ("subdivide.iterations", 3)])
    surface, final = p.stages[2].config._chains, p.stages[3].config._chains
    assert not problems and not any(e.enabled for c in surface for e in c if e.name == "charts")
    assert all(e.enabled for c in final for e in c if e.name == "charts")
    assert [c[0].config.edge_percent for c in surface] == [2.0, 2.0, 1.5]
    assert surface[0][0].config.iterations == 3
    r = invoke(runner, "validate", PIPELINES / "polycube.yaml", "--set", "surface/charts.enabled=false")
    assert r.exit_code == 0, r.output
    # two stages of one name in the pipeline's own list: NAME#k, counted in file order
    spec = tmp_path / "two.yaml"
    spec.write_text("stages:\n  - {type: icosphere, vertices: 100}\n  - {type: graphcut}\n  - {type: boundaries}\n"
                    "  - {type: charts}\n  - {type: straighten}\n  - {type: charts}\n")
    assert_one_line_error(invoke(runner, "validate", spec, "--set", "charts.enabled=false"),
                          "'charts' names 2 stages", "charts#1.enabled", "charts#2.enabled")
    p, problems = read_spec(spec, {}, [("charts#2.enabled", False)])
    assert not problems and p.stages[3].enabled and not p.stages[5].enabled


def test_debug_shows_traceback(runner, tmp_path):
    bad = tmp_path / "m.obj"
    bad.write_bytes(b"")
    args = ["run", prep(tmp_path), "--input", bad, "--out", tmp_path / "runs"]
    plain = invoke(runner, *args)
    assert plain.exit_code != 0 and "Traceback" not in plain.output
    debug = invoke(runner, "--debug", *args)
    assert debug.exit_code != 0 and "Traceback" in debug.stderr and "MeshError" in debug.stderr


# --- out-of-tree plugin ---------------------------------------------------------------------

PLUGIN = '''
"""A third-party stage, found by module:Class."""
from pydantic import Field
from relupipe.stage import Stage, StageConfig


class Scale(Stage):
    """Scale the mesh about the origin."""

    class Config(StageConfig):
        factor: float = Field(2.0, gt=0, description="scale factor")

    reads = ("mesh",)
    writes = ("mesh", "metrics")

    def run(self, state):
        mesh = state.require("mesh")
        state.mesh = mesh.copy(vertices=mesh.vertices * self.config.factor)
        state.metrics["scale"] = {"factor": self.config.factor, "volume": state.mesh.signed_volume}
'''


def test_out_of_tree_plugin(runner, tmp_path, monkeypatch):
    (tmp_path / "rp_cli_plugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = write(tmp_path / "p.yaml", f"""
        vars: {{input: {LBLOCK}}}
        stages:
          - type: load
          - type: rp_cli_plugin:Scale
            name: grow
            factor: 3
          - type: export
    """)
    out = tmp_path / "runs"
    r = invoke(runner, "run", spec, "--out", out, "--set", "grow.factor=2")
    assert r.exit_code == 0, r.output
    m = json.loads((out / "lblock" / "metrics.json").read_text())
    assert m["scale"] == {"factor": 2.0, "volume": pytest.approx(3.0 * 8)}
    help_ = invoke(runner, "stages", "rp_cli_plugin:Scale")
    assert help_.exit_code == 0 and "factor: float = 2.0" in help_.stdout and "scale factor" in help_.stdout
    bad = invoke(runner, "validate", spec, "--set", "grow.factr=2")
    assert bad.exit_code != 0 and "did you mean 'factor'" in bad.stderr


def test_unimportable_plugin(runner, tmp_path):
    spec = write(tmp_path / "p.yaml", """
        stages:
          - type: no_such_module_xyz:Stage
    """)
    assert_one_line_error(invoke(runner, "run", spec, "--out", tmp_path / "runs"), "no_such_module_xyz", f"{spec}:2")


def test_run_summary_line(tmp_path):
    from relupipe.cli import run_summary

    (tmp_path / "metrics.json").write_text(json.dumps({
        "valid": False, "charts": {"fidelity": 0.85723, "n_charts": 93}, "polycube": {"flipped": 33},
        "timing_s": {"total": 32.26}}))
    assert run_summary(tmp_path) == (f"summary: {tmp_path.name}: valid=no fidelity=0.8572 charts=93 "
                                     "polycube_flips=33 seconds=32.3")
    (tmp_path / "metrics.json").write_text(json.dumps({"valid": True}))
    assert run_summary(tmp_path).endswith("valid=yes fidelity=- charts=- polycube_flips=- seconds=-")
    assert run_summary(tmp_path / "nowhere") is None


def test_hex_pipeline_runs_the_default_polycube_chain():
    """hex.yaml is polycube.yaml's stages up to the polycube (best_of 'map'), then the volume stages (the two
    drifted apart once: hex.yaml had lost the rank that falls back on a polycube that cannot exist)."""
    import yaml

    def stages(name):
        return yaml.safe_load((PIPELINES / name).read_text())["stages"]

    surface = stages("polycube.yaml")
    hex_ = stages("hex.yaml")
    k = [s.get("name") for s in surface].index("map") + 1  # the best_of whose chains end with the polycube
    assert hex_[:k] == surface[:k]
    assert [s["type"] for s in hex_[k:]][:3] == ["tetrahedralize", "volume_map", "hexmesh"]


def test_a_stage_shared_by_two_candidates_through_a_yaml_alias_takes_a_set_in_both():
    from relupipe.pipeline import parse_spec

    text = """
stages:
  - {type: icosphere, vertices: 100}
  - type: best_of
    candidates:
      - [&sub {type: subdivide, method: midpoint, edge_percent: 2.0}]
      - {stages: [*sub], set: {charts.enabled: false}}
    then:
      - {type: graphcut}
      - {type: boundaries}
      - {type: charts}
"""
    p, problems = parse_spec(text, overrides=[("subdivide.iterations", 3)])
    assert not problems
    chains = p.stages[1].config._chains
    assert [c[0].config.iterations for c in chains] == [3, 3]
    assert [c[-1].enabled for c in chains] == [True, False]


def test_a_run_whose_hex_mesh_has_inverted_hexes_says_so(tmp_path):
    from relupipe.cli import invalid_result

    (tmp_path / "metrics.json").write_text(json.dumps({"valid": True, "polycube": {"embedding": True},
                                                       "hexmesh": {"inverted": 2, "hexes": 900}}))
    assert invalid_result(tmp_path) == "the hex mesh has 2 inverted hexes"
    (tmp_path / "metrics.json").write_text(json.dumps({"valid": True, "hexmesh": {"inverted": 0}}))
    assert invalid_result(tmp_path) is None

"""Command line: ``relupipe run | validate | stages``."""

from __future__ import annotations

import os
import sys
import traceback
from functools import wraps
from pathlib import Path

import click

from . import __version__
from .errors import RelupipeError


def _fail(message: str, code: int = 1):
    click.secho(f"error: {message}", fg="red", err=True)
    sys.exit(code)


def guarded(fn):
    """One-line errors and a non-zero exit; tracebacks only with --debug."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = click.get_current_context()
        debug = ctx.find_root().params.get("debug") or kwargs.get("debug")
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            _fail("interrupted", 130)
        except BrokenPipeError:  # output piped into `head` and friends
            sys.stderr.close()
            os._exit(0)
        except RelupipeError as exc:
            if debug:
                traceback.print_exc()
            _fail(str(exc))
        except click.exceptions.Exit:
            raise
        except click.ClickException:
            raise
        except Exception as exc:  # unexpected: still one line unless --debug
            if debug:
                traceback.print_exc()
            _fail(f"{type(exc).__name__}: {exc} (rerun with --debug for a traceback)")

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="relupipe")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("--plugin-path", "plugin_path", multiple=True, metavar="DIR",
              type=click.Path(file_okay=False, exists=True),
              help="Also look for 'module:Class' plugins in DIR (repeatable). The working directory is "
                   "never searched unless named here ('--plugin-path .').")
def main(debug: bool, plugin_path: tuple[str, ...]) -> None:
    """relupipe: polycube labelings from activated vertex fields on triangle meshes."""
    from .allocator import keep_freed_memory

    keep_freed_memory()  # freed blocks stay in the process: no page faults on every re-allocation
    if plugin_path:
        from .registry import add_plugin_path

        for path in plugin_path:
            add_plugin_path(path)


def _assignments(values, what):
    from .pipeline import parse_assignment

    return [parse_assignment(v, what) for v in values]


def load_pipeline(pipeline_file, input_path=None, out=None, sets=(), var=()):
    """Read and validate a pipeline; raise the first problem (all are printed by validate)."""
    from .errors import PipelineError
    from .pipeline import read_spec

    variables = dict(_assignments(var, "--var"))
    if input_path is not None:
        variables["input"] = str(input_path)
    if out is not None:
        variables["out"] = str(out)
    pipeline, problems = read_spec(pipeline_file, variables, _assignments(sets, "--set"))
    if problems:
        for p in problems[1:]:
            click.secho(f"error: {p}", fg="red", err=True)
        first = problems[0]
        if len(problems) > 1:
            raise PipelineError(f"{first} ({len(problems)} problems in all)")
        raise first
    return pipeline


def check_device(device: str) -> str:
    from .errors import RelupipeError

    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise RelupipeError("--device cuda: no CUDA device is available here (torch sees none)")
    return device


set_option = click.option("--set", "sets", multiple=True, metavar="STAGE.OPTION=VALUE",
                          help="Override a stage option (repeatable); VALUE is read as YAML.")
var_option = click.option("--var", "var", multiple=True, metavar="NAME=VALUE",
                          help="Set a pipeline variable ${NAME} (repeatable).")


@main.command()
@click.argument("pipeline_file", metavar="PIPELINE", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--input", "-i", "input_path", type=click.Path(path_type=Path), help="Input mesh (sets ${input}).")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=Path("runs"),
              show_default=True, help="Output root; results go to OUT/<mesh name>/.")
@set_option
@var_option
@click.option("--device", default="cpu", show_default=True, help="Torch device: cpu, cuda, cuda:1 ...")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed (runs are deterministic).")
@click.option("--timeout", type=click.FloatRange(min=0), default=None, metavar="SECONDS",
              help="Stop the run (every stage, C code included) when it takes longer; nothing of it is "
                   "kept and the error names the stage it was in.")
@click.option("--max-faces", type=click.IntRange(min=0), default=None, metavar="N",
              help="Refuse, as soon as a stage produces it, a mesh with more faces (default: what the "
                   "available memory holds, about 16 kB per face; 0: no limit).")
@click.option("--quiet", "-q", is_flag=True, help="Print only where the results are.")
@guarded
def run(pipeline_file, input_path, out, sets, var, device, seed, timeout, max_faces, quiet):
    """Run PIPELINE on one mesh."""
    from .pipeline import run as run_pipeline

    pipeline = load_pipeline(pipeline_file, input_path, out, sets, var)
    check_device(device)
    log = (lambda m: None) if quiet else (lambda m: click.echo(m, err=True))
    run_dir = run_pipeline(pipeline, out, device=device, seed=seed, log=log, timeout=timeout or None,
                           max_faces=max_faces)
    click.echo(f"results: {run_dir}")
    line = None if quiet else run_summary(run_dir)
    if line:  # on stderr, with the log: stdout keeps the one 'results:' line scripts read
        click.echo(line, err=True)
    problem = invalid_result(run_dir)
    if problem:  # the last line: a result that is not usable says so after its summary
        click.secho(f"warning: {run_dir.name}: {problem}", fg="yellow", err=True)


def run_summary(run_dir: Path) -> str | None:
    """One line from the run's metrics: valid, fidelity, charts, polycube flips, seconds
    (a value the run did not measure reads '-')."""
    import json

    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None

    def section(name):
        v = metrics.get(name)
        return v if isinstance(v, dict) else {}

    def num(v, fmt):
        return format(v, fmt) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"

    valid = metrics.get("valid")
    charts, poly = section("charts"), section("polycube")
    parts = [f"valid={'yes' if valid is True else 'no' if valid is False else '-'}",
             f"fidelity={num(charts.get('fidelity'), '.4f')}",
             f"charts={num(charts.get('n_charts'), 'd')}",
             f"polycube_flips={num(poly.get('flipped'), 'd')}",
             f"seconds={num(section('timing_s').get('total'), '.1f')}"]
    return f"summary: {run_dir.name}: " + " ".join(parts)


def invalid_result(run_dir: Path) -> str | None:
    """'the result is not valid: 4 invalid charts' when the run's metrics say ``valid: false``, and
    'the polycube is not an embedding: 3 flipped' when ``polycube.embedding`` is false, and 'the hex
    mesh has 2 inverted hexes' when ``hexmesh.inverted`` is positive."""
    import json

    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    problems = []
    if metrics.get("valid") is False:
        counts = [f"{v} invalid {k.removeprefix('invalid_').replace('_', ' ')}"
                  for section in metrics.values() if isinstance(section, dict) and section.get("valid") is False
                  for k, v in section.items() if k.startswith("invalid_") and isinstance(v, int) and v and
                  not k.endswith("_strict")]
        problems.append("the result is not valid" + (f": {', '.join(counts)}" if counts else ""))
    poly = metrics.get("polycube")
    if not problems and isinstance(poly, dict) and poly.get("embedding") is False:  # valid labeling, folded map
        parts = [f"{poly[k]} {name}" for k, name in (("flipped", "flipped"), ("collapsed", "collapsed"),
                 ("self_intersections", "self-intersecting pairs")) if poly.get(k)]
        if poly.get("feasible") is False:
            parts.insert(0, "no polycube with positive edge lengths exists for this labeling")
        problems.append("the polycube is not an embedding" + (f": {', '.join(parts)}" if parts else ""))
    hexes = metrics.get("hexmesh")
    if isinstance(hexes, dict) and (hexes.get("inverted") or 0) > 0:
        problems.append(f"the hex mesh has {hexes['inverted']} inverted hexes")
    export = metrics.get("export") if isinstance(metrics.get("export"), dict) else {}
    if export.get("input_valid") is False:  # the labels transferred to the user's own mesh
        counts = [f"{v} invalid {k.removeprefix('input_invalid_').replace('_', ' ')}"
                  for k, v in export.items() if k.startswith("input_invalid_") and isinstance(v, int) and v]
        problems.append(f"{export.get('input_labels_file', 'input_labels.txt')} (the labels on the input mesh) "
                        "is not valid" + (f": {', '.join(counts)}" if counts else ""))
    return "; ".join(problems) or None


@main.command()
@click.argument("pipeline_files", metavar="PIPELINE...", nargs=-1, required=True,
                type=click.Path(dir_okay=False, path_type=Path))
@set_option
@var_option
@guarded
def validate(pipeline_files, sets, var):
    """Check each PIPELINE without running it; report every problem with its YAML line."""
    from .pipeline import read_spec

    failed = False
    for pipeline_file in pipeline_files:
        pipeline, problems = read_spec(pipeline_file, dict(_assignments(var, "--var")), _assignments(sets, "--set"))
        for p in problems:
            click.secho(f"error: {p}", fg="red", err=True)
        failed = failed or bool(problems)
        if not problems:
            n = len(pipeline.stages)
            click.echo(f"{pipeline_file}: ok ({n} stage{'' if n == 1 else 's'}: "
                       f"{', '.join(e.name for e in pipeline.stages)})")
    if failed:
        sys.exit(1)


@main.command()
@click.argument("name", required=False)
@click.option("--json", "as_json", is_flag=True,
              help="Print JSON: a list of {name, kind, summary, description, reads, writes, options: [{name, "
                   "type, default, required, choices, bounds, description}]} (all of them, or NAME's).")
@guarded
def stages(name, as_json):
    """List stages, losses and initializers; with NAME, every option with type, default, choices,
    bounds and help."""
    import json

    from . import registry
    from .stage import bounds_text

    if as_json:
        if name is None:
            items = [(kind, n) for kind in ("stage", "loss", "initializer") for n in registry.names(kind)]
        else:
            items = [(kind, name) for kind in _kinds_of(name)]
        click.echo(json.dumps([_describe(kind, n) for kind, n in items], indent=1))
        return
    if name is None:
        for kind, title in (("stage", "Stages"), ("loss", "Losses"), ("initializer", "Initializers")):
            names = registry.names(kind)
            if not names and kind == "initializer":
                continue
            click.echo(f"{title}:")
            width = max((len(n) for n in names), default=0)
            for n in names:
                try:
                    doc = registry.summary(kind, n)
                except RelupipeError as exc:  # one broken plugin must not hide the others
                    doc = click.style(f"(broken: {exc.message})", fg="red")
                click.echo(f"  {n.ljust(width)}  {doc}")
        return
    for kind in _kinds_of(name):
        info = _describe(kind, name, strict=True)
        click.echo(f"{name} ({kind})")
        if info["description"]:
            click.echo("\n".join("  " + line.strip() for line in info["description"].splitlines()))
        reads, writes, optional = info["reads"], info["writes"], info["reads_optional"]
        if reads or writes or optional:
            extra = f" (when present: {', '.join(optional)})" if optional else ""
            click.echo(f"  reads: {', '.join(reads) or '-'}{extra}    writes: {', '.join(writes) or '-'}")
        click.echo("options:")
        if not info["options"]:
            click.echo("  (none)")
        for row in info["options"]:
            default = "(required)" if row["required"] else json.dumps(row["default"])
            limits = []
            if row["choices"]:
                limits.append("one of: " + ", ".join(json.dumps(c) for c in row["choices"]))
            if row["bounds"]:
                limits.append(bounds_text(row["bounds"]))
            click.echo(f"  {row['name']}: {row['type']} = {default}" + (f"  [{'; '.join(limits)}]" if limits else ""))
            if row["description"]:
                click.echo(f"      {row['description']}")


def _kinds_of(name: str) -> list[str]:
    """The kinds (stage, loss, initializer) registered under ``name``; a ``module:Class`` is a stage;
    an unknown name raises with a suggestion."""
    from . import registry

    kinds = [k for k in ("stage", "loss", "initializer") if name in registry.names(k)] or (["stage"] if ":" in name else [])
    if not kinds:
        registry.resolve(name, "stage")  # raises with a suggestion
    return kinds


def _describe(kind: str, name: str, strict: bool = False) -> dict:
    """What ``relupipe stages`` shows of one registered class, JSON-able; a plugin that fails to
    load gives ``{name, kind, error}`` (raised with ``strict``)."""
    import inspect

    from . import registry
    from .stage import options_table

    try:
        cls = registry.resolve(name, kind)
    except RelupipeError as exc:
        if strict:
            raise
        return {"name": name, "kind": kind, "error": exc.message}
    doc = inspect.cleandoc(cls.__doc__ or "")
    options = [{"name": r["name"], "type": r["type"], "default": r["default"], "required": r["required"],
                "choices": r["choices"], "bounds": r["bounds"], "description": r["help"]}
               for r in options_table(cls.Config)]
    return {"name": name, "kind": kind, "summary": doc.splitlines()[0] if doc else "", "description": doc,
            "reads": list(getattr(cls, "reads", ())), "reads_optional": list(getattr(cls, "reads_optional", ())),
            "writes": list(getattr(cls, "writes", ())), "options": options}


@main.command()
@click.argument("input_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--pipeline", "-p", "pipeline_file", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Pipeline YAML applied to every mesh (${input} is set to each mesh).")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=Path("runs"),
              show_default=True, help="Output root: OUT/<mesh name>/ per mesh, summary.csv/json, report.html.")
@click.option("--workers", "-j", type=click.IntRange(min=1), default=None,
              help="Parallel meshes (default: CPU cores; Ray: its CPU slots).")
@click.option("--engine", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: spawn worker processes; ray: Ray tasks (pip install 'relupipe[ray]').")
@click.option("--address", default=None, help="Ray cluster to join (with --engine ray); default: start Ray here.")
@click.option("--resume", is_flag=True, help="Keep meshes whose run folder is complete (status ok, reused in "
              "summary.csv); redo the others.")
@click.option("--timeout", type=click.FloatRange(min=0), default=None, metavar="SECONDS",
              help="Per-mesh time limit; a mesh running longer is killed and reported failed.")
@click.option("--pattern", default=None, metavar="GLOB",
              help="Only files whose name or relative path matches GLOB (e.g. '*.mesh', 'hex/*').")
@click.option("--max-faces", type=click.IntRange(min=0), default=None, metavar="N",
              help="Per mesh: refuse, as soon as a stage produces it, a mesh with more faces (that mesh "
                   "fails, the others go on; default: what the available memory holds; 0: no limit).")
@set_option
@var_option
@click.option("--device", default="cpu", show_default=True, help="Torch device: cpu, cuda, cuda:1 ...")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed (runs are deterministic).")
@click.option("--gpus-per-task", type=click.FloatRange(min=0), default=None,
              help="Ray GPUs per mesh (default 1 with --device cuda, else 0).")
@click.option("--preload", default=None, metavar="MODULES",
              help="Comma-separated modules each worker imports before its first mesh, outside the "
                   "--timeout clock ('' for none; default: numpy, scipy.sparse, trimesh, meshio, pymeshlab, torch).")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@guarded
def batch(input_dir, pipeline_file, out, workers, engine, address, resume, timeout, pattern, max_faces, sets,
          var, device, seed, gpus_per_task, preload, quiet):
    """Run a pipeline on every mesh file below INPUT_DIR (recursively)."""
    from .batch import DEFAULT_PRELOAD, run_batch

    preload = DEFAULT_PRELOAD if preload is None else tuple(m.strip() for m in preload.split(",") if m.strip())
    check_device(device)
    result = run_batch(input_dir, pipeline_file, out, workers=workers, engine=engine, address=address,
                       resume=resume, timeout=timeout, pattern=pattern, sets=_assignments(sets, "--set"),
                       variables=dict(_assignments(var, "--var")), device=device, seed=seed,
                       gpus_per_task=gpus_per_task, preload=preload, progress=not quiet, max_faces=max_faces)
    c = result.counts
    invalid = [r["run"] for r in result.rows if r["status"] == "ok" and False in (
        (r.get("metrics") or {}).get("valid"), (r.get("metrics") or {}).get("export.input_valid"))]

    def warn(runs, one, many, what):
        if runs:
            shown = ", ".join(runs[:5]) + (f" and {len(runs) - 5} more" if len(runs) > 5 else "")
            click.secho(f"warning: {len(runs)} {one if len(runs) == 1 else many} {what}: {shown}",
                        fg="yellow", err=True)

    warn(invalid, "result is", "results are", "not valid (valid or export.input_valid false in metrics.json)")
    folded = [r["run"] for r in result.rows if r["status"] == "ok" and r["run"] not in invalid and (
        (r.get("metrics") or {}).get("polycube.embedding") is False or ((r.get("metrics") or {}).get("hexmesh.inverted") or 0) > 0)]
    warn(folded, "result's map is", "results' maps are",  # a valid labeling whose map is not usable
         "not usable (polycube.embedding false or hexmesh.inverted > 0 in metrics.json)")
    click.echo(f"{c['ok']} ok" + (f" ({c['reused']} reused)" if c["reused"] else "") + f", {c['failed']} failed"
               + (f", {c['pending'] + c['interrupted']} not done (interrupted)" if result.interrupted else "")
               + f"; summary: {result.out / 'summary.csv'}, report: {result.out / 'report.html'}")
    sys.exit(result.exit_code)


@main.command()
@click.argument("run_dir", metavar="RUN_DIR", type=click.Path(path_type=Path))
@guarded
def show(run_dir):
    """Open a run's result (labelled mesh, boundaries, pins, polycube) in Open3D's viewer."""
    from .render.viewer import show as show_run

    show_run(run_dir)


if __name__ == "__main__":  # pragma: no cover
    main()

"""The layout the design card asks for: plugins are adapters over the library, never over each
other; the engine and library never import the built-ins; listing and validating stay light."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUILTINS = ("plugins", "relupipe_builtins")


def _imports(path: Path) -> list[tuple[int, str, int]]:
    """(line, module, relative level) of every import in a file, function-local ones included."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            out.append((node.lineno, node.module or "", node.level))
        elif isinstance(node, ast.Import):
            out.extend((node.lineno, a.name, 0) for a in node.names)
    return out


def _python_files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def test_no_plugin_module_imports_another_plugin_module():
    found = [f"{p.relative_to(ROOT)}:{line} imports {'.' * level}{mod}"
             for p in _python_files("plugins") for line, mod, level in _imports(p)
             if level or mod.split(".")[0] in BUILTINS]
    assert found == []


def test_the_engine_and_library_never_import_the_builtins():
    found = [f"{p.relative_to(ROOT)}:{line} imports {mod}"
             for p in _python_files("relupipe") for line, mod, level in _imports(p)
             if mod.split(".")[0] in BUILTINS]
    # code handed to a child interpreter as a string counts too
    found += [f"{p.relative_to(ROOT)} names a built-in module in a string"
              for p in _python_files("relupipe") if any(f"from {b}." in p.read_text() for b in BUILTINS)]
    assert found == []


def test_every_registered_plugin_lives_in_the_builtins_package():
    from relupipe import registry

    for kind in ("stage", "loss", "initializer"):
        for name in registry.names(kind):
            value = registry.entry_point(kind, name).value
            assert value.split(".")[0] not in ("plugins",), f"{kind} {name}: {value}"


def test_listing_and_validating_do_not_import_torch_or_pymeshlab():
    code = (
        "import sys, glob\n"
        "from click.testing import CliRunner\n"
        "from relupipe.cli import main\n"
        "r = CliRunner().invoke(main, ['stages'])\n"
        "assert r.exit_code == 0, r.output\n"
        "r = CliRunner().invoke(main, ['stages', 'optimize'])\n"
        "assert r.exit_code == 0, r.output\n"
        f"r = CliRunner().invoke(main, ['validate'] + sorted(glob.glob({str(ROOT / 'pipelines' / '*.yaml')!r})))\n"
        "assert r.exit_code == 0, r.output\n"
        "print(sorted(m for m in ('torch', 'pymeshlab', 'open3d') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT / "tests",
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_default_install_pulls_no_research_only_dependency():
    """GCO v3 (gco-wrapper) is licensed for research only: an optional extra, never a dependency."""
    import pytest

    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = [re.split(r"[<>=!~ \[;]", d, maxsplit=1)[0].lower() for d in project["dependencies"]]
    assert not [n for n in names if n.startswith("gco")], names
    assert "pymaxflow" in names  # the graph cut's default backend
    assert any(d.lower().startswith("gco") for d in project["optional-dependencies"]["gco"])

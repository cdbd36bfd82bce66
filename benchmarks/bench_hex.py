"""Hex meshes of ../shared/meshes with pipelines/hex.yaml: quality, fidelity, seconds per stage.

    python benchmarks/bench_hex.py [--meshes DIR] [--pattern GLOB ...] [--timeout S]
        [--set STAGE.OPTION=V ...] [--json results.json]

Each mesh runs ``relupipe run pipelines/hex.yaml`` in its own process (a time-out or crash is
a row with its error, never a dropped mesh) into a temporary folder, and the row is read from
its metrics.json: whether the labeling is valid, folded surface polycube faces, hexes, scaled
Jacobian min / mean, inverted hexes, the hex boundary's distance to the surface (max
two-sided and mean, % of the bbox diagonal), hex volume / input volume, and the seconds of the
polycube chain and of each volume stage.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXTS = {".obj", ".off", ".stl", ".ply", ".mesh", ".vtk", ".vtu"}
VOLUME_STAGES = ("tetrahedralize", "volume_map", "hexmesh")


def run_one(mesh: Path, out: Path, timeout: float, sets: list[str]) -> dict:
    cmd = [sys.executable, "-c", "from relupipe.cli import main; main()", "run", str(ROOT / "pipelines/hex.yaml"),
           "--input", str(mesh), "--out", str(out), "--quiet"]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"mesh": mesh.name, "error": f"timeout {timeout:g} s"}
    wall = time.perf_counter() - t0
    metrics_file = out / mesh.stem / "metrics.json"
    if p.returncode != 0 or not metrics_file.exists():
        err = (p.stderr.strip().splitlines() or ["failed"])[-1]
        return {"mesh": mesh.name, "error": err[:120], "wall_s": wall}
    m = json.loads(metrics_file.read_text())
    hx = m.get("hexmesh", {})
    t = m.get("timing_s", {})
    chain = sum(v for k, v in t.items() if k != "total" and k.split("#")[0] not in VOLUME_STAGES)
    return {
        "mesh": mesh.name,
        "valid": m.get("charts", {}).get("valid"),
        "folded": m.get("volume_map", {}).get("polycube_folded_faces"),
        "tets_inv": m.get("volume_map", {}).get("inverted"),
        "hexes": hx.get("hexes"),
        "sj_min": hx.get("scaled_jacobian_min"),
        "sj_mean": hx.get("scaled_jacobian_mean"),
        "inverted": hx.get("inverted"),
        "dist_max_pct": 100 * hx["distance_max"] if "distance_max" in hx else None,
        "dist_mean_pct": 100 * hx["distance_mean"] if "distance_mean" in hx else None,
        "vol_ratio": hx.get("volume_ratio"),
        "chain_s": chain,
        **{f"{s}_s": t.get(s) for s in VOLUME_STAGES},
        "wall_s": wall,
    }


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "meshes")
    ap.add_argument("--pattern", action="append", help="glob of mesh names (repeatable; default: all)")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    patterns = args.pattern or ["*"]
    meshes = sorted({p for pat in patterns for p in args.meshes.glob(pat) if p.suffix.lower() in EXTS})
    if not meshes:
        print(f"no meshes matching {args.pattern} in {args.meshes}", file=sys.stderr)
        return 1
    rows = []
    cols = ["mesh", "valid", "folded", "tets_inv", "hexes", "sj_min", "sj_mean", "inverted", "dist_max_pct",
            "dist_mean_pct", "vol_ratio", "chain_s", "tetrahedralize_s", "volume_map_s", "hexmesh_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    with tempfile.TemporaryDirectory(prefix="bench_hex_") as tmp:
        for mesh in meshes:
            row = run_one(mesh, Path(tmp), args.timeout, args.sets)
            rows.append(row)
            if "error" in row:
                print(f"| {mesh.name} | error: {row['error']} |", flush=True)
            else:
                print("| " + " | ".join(fmt(row.get(c)) for c in cols) + " |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

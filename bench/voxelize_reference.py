#!/usr/bin/env python3
"""Benchmark `emps voxelize` against reference inside tests on the same grid.

For each watertight file of ../shared/stl, a grid of about CELLS cells is laid from the bounding-box
minimum (one sample at each cell centre, the grid `emps voxelize` uses by default). The inside
test is timed for:
  - emps (its own `seconds.inside` from `--json`, and the whole command's wall time),
  - libigl's fast winding number (igl.fast_winding_number, |w| > 0.5),
  - trimesh's `contains` (ray tests).
Counts are compared. Needs: pip install trimesh libigl numpy rtree scipy; a release build of emps.

Usage: python3 bench/voxelize_reference.py [CELLS] [--no-trimesh]
"""
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
import igl

ROOT = Path(__file__).resolve().parents[1]
EMPS = ROOT / "target" / "release" / "emps"
STL = ROOT.parent / "shared" / "stl"


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    cells = float(args[0]) if args else 1e6
    use_trimesh = "--no-trimesh" not in sys.argv
    rows = []
    files = sorted(p for p in STL.iterdir() if p.suffix.lower() == ".stl")
    print(f"{'file':46s} {'cells':>9s} {'emps':>8s} {'igl':>8s} {'trimesh':>8s}  {'emps s':>8s} {'wall s':>7s} {'igl s':>8s} {'trimesh s':>9s}")
    for path in files:
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception:
            continue
        if mesh.faces.shape[0] == 0 or not mesh.is_watertight or not mesh.is_winding_consistent:
            continue
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        lo, hi = v.min(0), v.max(0)
        ext = hi - lo
        h = float((np.prod(ext) / cells) ** (1 / 3))
        n = (np.floor(ext / h - 0.5) + 1).astype(int)
        axes = [lo[k] + h * (np.arange(n[k]) + 0.5) for k in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

        t = time.perf_counter()
        out = subprocess.run([str(EMPS), "voxelize", str(path), "--spacing", repr(h), "--json"], capture_output=True, text=True)
        wall = time.perf_counter() - t
        if out.returncode != 0:
            print(path.name, "emps failed:", out.stderr.strip())
            continue
        j = json.loads(out.stdout)

        t = time.perf_counter()
        w = igl.fast_winding_number(v, f, pts)
        t_igl = time.perf_counter() - t
        n_igl = int((np.abs(w) > 0.5).sum())

        n_tm, t_tm = -1, float("nan")
        if use_trimesh:
            t = time.perf_counter()
            n_tm = int(mesh.contains(pts).sum())
            t_tm = time.perf_counter() - t
        rows.append((path.name, len(pts), j["particles"], n_igl, n_tm, j["seconds"]["inside"], wall, t_igl, t_tm, j["cells_tested"]))
        print(f"{path.name:46s} {len(pts):9d} {j['particles']:8d} {n_igl:8d} {n_tm:8d}  {j['seconds']['inside']:8.4f} {wall:7.3f} {t_igl:8.3f} {t_tm:9.3f}", flush=True)
    if not rows:
        return
    e = sum(r[5] for r in rows)
    ew = sum(r[6] for r in rows)
    ig = sum(r[7] for r in rows)
    tm = sum(r[8] for r in rows) if use_trimesh else float("nan")
    worst = max(abs(r[2] - r[3]) / max(r[3], 1) for r in rows)
    print(f"\n{len(rows)} files, {sum(r[1] for r in rows)} cells: inside-test seconds emps {e:.3f}, libigl {ig:.3f} ({ig / e:.1f}x), "
          f"trimesh {tm:.3f} ({tm / e:.1f}x); emps whole command {ew:.3f} s; worst count difference to libigl {100 * worst:.4f}%")
    mismatched = [r[0] for r in rows if r[1] != r[9]]
    if mismatched:
        print("grid size differs from emps for:", ", ".join(mismatched))


if __name__ == "__main__":
    main()

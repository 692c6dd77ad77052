"""Benchmark: write .msh (4.1 binary/ASCII) and .vtu for ~400k order-3 hexahedra (~11M
nodes), and time the scaled Jacobian. Each step runs in a fresh process so its peak memory
(tracemalloc: extra memory beyond the mesh) is its own. Usage: python bench/bench_io.py [n=74] [order=3] [outdir=/tmp]"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _step(step: str, n: int, p: int, out: Path) -> dict:
    sys.path.insert(0, str(HERE.parent / "tests"))
    from meshfactory import structured_hex_mesh

    from vesselhex.io.msh import write_msh
    from vesselhex.io.vtu import write_vtu
    from vesselhex.quality import scaled_jacobian

    m = structured_hex_mesh(n, p, warp=0.3)
    if step == "scaled_jacobian":
        scaled_jacobian(structured_hex_mesh(2, p))  # load / compile the kernel first
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    t = time.perf_counter()
    path = None
    if step == "msh41-binary":
        path = out / "bench_b.msh"
        write_msh(path, m, binary=True)
    elif step == "msh41-ascii":
        path = out / "bench_a.msh"
        write_msh(path, m, binary=False)
    elif step == "vtu":
        path = out / "bench.vtu"
        write_vtu(path, m)
    elif step == "scaled_jacobian":
        scaled_jacobian(m)
    dt = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    size = path.stat().st_size if path else 0
    if path:
        path.unlink()
    return {"step": step, "seconds": dt, "mesh_MB": (m.points.nbytes + m.cells.nbytes) / 2**20,
            "extra_peak_MB": peak / 2**20, "file_MB": size / 2**20,
            "cells": m.n_cells, "nodes": m.n_points}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--step":
        print(json.dumps(_step(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5]))))
        return
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 74
    p = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    out = Path(sys.argv[3]) if len(sys.argv) > 3 else Path("/tmp")
    rows = []
    for step in ("scaled_jacobian", "msh41-binary", "vtu", "msh41-ascii"):
        res = subprocess.run([sys.executable, __file__, "--step", step, str(n), str(p), str(out)],
                             capture_output=True, text=True, check=True, env=dict(os.environ))
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    r0 = rows[0]
    print(f"{r0['cells']} hexahedra of order {p}, {r0['nodes']} nodes, "
          f"mesh arrays {r0['mesh_MB']:.0f} MB")
    print(f"{'step':<16} {'seconds':>8} {'file MB':>8} {'extra peak MB':>14}")
    for r in rows:
        print(f"{r['step']:<16} {r['seconds']:8.2f} {r['file_MB']:8.0f} {r['extra_peak_MB']:14.0f}")


if __name__ == "__main__":
    main()

"""Benchmark generate_mesh on an O-grid cylinder of 230 blocks: time per phase and peak memory.

Run: .venv/bin/python bench/bench_mesh.py [--tracemalloc] [--cases 1x8,3x12]
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from blockfactory import cylinder_blocks, cylinder_surface  # noqa: E402

from vesselhex.mesh.generate import PHASES, generate_mesh  # noqa: E402


def run(order: int, n_el: int, n_sections: int = 46, use_tracemalloc: bool = False) -> dict:
    blocks = cylinder_blocks(1.0, 0.5 * n_sections, n_sections)
    surface = cylinder_surface(1.0)
    starts: dict[str, float] = {}
    spent = {p: 0.0 for p in PHASES}

    def progress(phase: str, fraction: float) -> None:
        now = time.perf_counter()
        if phase not in starts:
            starts[phase] = now
        if fraction >= 1.0:
            spent[phase] = now - starts[phase]

    if use_tracemalloc:
        tracemalloc.start()
    t0 = time.perf_counter()
    mesh = generate_mesh(blocks, surface, order=order, n_el=n_el, progress=progress)
    total = time.perf_counter() - t0
    traced = tracemalloc.get_traced_memory()[1] if use_tracemalloc else float("nan")
    if use_tracemalloc:
        tracemalloc.stop()
    out_bytes = mesh.points.nbytes + mesh.cells.nbytes + mesh.bfaces.nbytes
    return dict(order=order, n_el=n_el, blocks=blocks.n_blocks, nodes=mesh.n_points, cells=mesh.n_cells,
                total=total, phases=spent, traced=traced, out_bytes=out_bytes,
                dtype=str(mesh.cells.dtype))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="1x8,3x12", help="comma list of ORDERxN_EL")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace numpy peak (slower)")
    args = ap.parse_args()
    for case in args.cases.split(","):
        p, k = (int(v) for v in case.split("x"))
        r = run(p, k, use_tracemalloc=args.tracemalloc)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB -> MB on Linux
        ph = "  ".join(f"{name} {r['phases'][name]:.2f}s" for name in PHASES)
        print(f"p={r['order']} n_el={r['n_el']}: {r['blocks']} blocks, {r['nodes']:,} nodes, "
              f"{r['cells']:,} cells ({r['dtype']}), total {r['total']:.2f} s")
        print(f"  phases: {ph}")
        tm = f", tracemalloc peak {r['traced'] / 2**20:.0f} MB" if np.isfinite(r["traced"]) else ""
        print(f"  output arrays {r['out_bytes'] / 2**20:.0f} MB, process peak RSS so far {rss:.0f} MB{tm}")


if __name__ == "__main__":
    main()

"""Benchmark of curve-skeleton extraction (contraction + connectivity + vessel clean-up).

Usage: python bench/bench_skeleton.py [--data ../shared/data] [--max-triangles 250000]
For shared vessel surfaces (capped by `prepare_surface`) and their loop-subdivided versions
(igl.upsample: x4 triangles per level), prints triangles, wall and CPU seconds of the contraction
and of the whole extraction, contraction iterations, junctions/terminals found, and the peak
resident memory of a fresh process per case (so cases do not inherit each other's peak).
Target: 60k triangles in < 10 s on 2 cores.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np

CASES = [  # (file, subdivision levels)
    ("abdominal-aorta-open.stl", 0),
    ("coronary-phantom.stl", 1),
    ("abdominal-aorta-open.stl", 1),
    ("aorta-segment-closed.stl", 1),
    ("abdominal-aorta-open.stl", 2),
]


def _subdivided(ps, levels: int):
    """Loop-subdivide (positions kept) and re-find each cap's triangles in its plane."""
    import igl

    V, F = ps.V, ps.F
    if levels == 0:
        return V, F, ps.caps
    V, F = igl.upsample(V, F, levels)
    fc = V[F]
    caps = []
    for c in ps.caps:
        h = np.abs((fc - c.centre) @ c.normal)
        inside = np.linalg.norm(fc.mean(axis=1) - c.centre, axis=1) < 1.05 * c.radius
        faces = np.flatnonzero(np.all(h < 1e-6 * c.radius, axis=1) & inside)
        caps.append(SimpleNamespace(centre=c.centre, normal=c.normal, radius=c.radius, faces=faces))
    return V, F, caps


def _run(args) -> dict:
    path, levels = args
    from vesselhex.skeleton.contraction import contract
    from vesselhex.skeleton.extract import extract_skeleton
    from vesselhex.surface import prepare_surface

    ps = prepare_surface(path)
    V, F, caps = _subdivided(ps, levels)
    t0, c0 = time.perf_counter(), time.process_time()
    _, info = contract(V, F)
    t_con, c_con = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sk = extract_skeleton(V, F, caps=caps)
    t_all, c_all = time.perf_counter() - t0, time.process_time() - c0
    return {
        "tri": len(F), "t_con": t_con, "c_con": c_con, "iters": info["iterations"],
        "t_all": t_all, "c_all": c_all, "junc": len(sk.junctions()), "term": len(sk.terminals()),
        "pts": sk.n_points, "warn": len(w),
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = Path(__file__).resolve().parents[1]
    ap.add_argument("--data", default=os.environ.get("VESSELHEX_DATA", str(here.parent / "shared" / "data")))
    ap.add_argument("--max-triangles", type=int, default=250_000)
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'case':34s} {'tri':>7s} {'contract s':>10s} {'cpu':>6s} {'it':>3s} {'extract s':>9s} "
          f"{'cpu':>6s} {'J/T':>5s} {'pts':>5s} {'peak MB':>8s}")
    ctx = mp.get_context("spawn")
    for name, lev in CASES:
        est = {"abdominal-aorta-open.stl": 12_000, "coronary-phantom.stl": 13_000,
               "aorta-segment-closed.stl": 22_000}[name] * 4 ** lev
        if est > a.max_triangles:
            continue
        with ctx.Pool(1) as pool:
            r = pool.map(_run, [(str(Path(a.data) / "surfaces" / name), lev)])[0]
        print(f"{name + f' x4^{lev}':34s} {r['tri']:7d} {r['t_con']:10.2f} {r['c_con']:6.2f} {r['iters']:3d} "
              f"{r['t_all']:9.2f} {r['c_all']:6.2f} {r['junc']:2d}/{r['term']:<2d} {r['pts']:5d} {r['peak_mb']:8.0f}")


if __name__ == "__main__":
    main()

"""Benchmark the whole skeleton pipeline: read -> surface -> blocks -> mesh -> quality -> .msh + .vtu.

Per stage wall time and the peak resident memory (ru_maxrss) of a fresh process per configuration,
so that every configuration's peak is its own. Default input: SynthAorta case 1 (../shared/data);
--arch uses the built-in aortic arch, and so does a missing data folder (said in the output).

With --auto the product's automatic path is timed (pipeline.build_and_mesh: block variants ranked
on a cheap proxy, validity checks, untangling where the mesh folds), as `vesselhex mesh` runs it;
"blocks" and "mesh" then add up every variant tried.

--tree G meshes a synthetic tree of G generations of clear-standing tapering vessels (scale).

Run: .venv/bin/python bench/bench_pipeline.py [--configs 1x8,3x12] [--case 1] [--arch] [--tree G] [--auto] [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VESSELHEX_DATA", ROOT.parent / "shared" / "data"))
STAGES = ("read", "surface", "blocks", "mesh", "validity", "untangle", "quality", "write_msh", "write_vtu")
TARGET_S, TARGET_GB = 20.0, 4.0  # for p=3, n_el=12


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def worker(source: str, order: int, n_el: int, out_dir: Path, auto: bool = False) -> dict:
    """One configuration, in this (fresh) process. Returns timings (s) and sizes."""
    import warnings

    t: dict[str, float] = {}
    cpu: dict[str, float] = {}
    rss: dict[str, float] = {}
    t_start = time.perf_counter()

    def stage(name, fn):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        t[name] = time.perf_counter() - t0
        cpu[name] = time.process_time() - c0
        rss[name] = peak_mb()
        return out

    from vesselhex.blocks.build import build_blocks
    from vesselhex.implicit.convolution import ConvolutionSurface
    from vesselhex.io.msh import write_msh
    from vesselhex.io.vtu import write_vtu
    from vesselhex.mesh.generate import generate_mesh
    from vesselhex.pipeline import DEFAULT_LEVEL
    from vesselhex.quality import quality_report, scaled_jacobian
    from vesselhex.skeleton.readers import read_skeleton
    from vesselhex.skeleton.synthetic import aortic_arch

    t_import = time.perf_counter() - t_start
    from vesselhex.skeleton.synthetic import vessel_tree

    sk = stage("read", lambda: aortic_arch() if source == "arch" else
               vessel_tree(int(source[5:])) if source.startswith("tree:") else read_skeleton(source))
    surface = stage("surface", lambda: ConvolutionSurface(sk, level=DEFAULT_LEVEL))
    if auto:
        from vesselhex.pipeline import Timer, build_and_mesh

        timer = Timer()
        c0 = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            blocks, mesh, info = build_and_mesh(sk, surface, order, n_el, timer=timer)
        c_all = time.process_time() - c0
        for name, key in (("blocks", "blocks"), ("mesh", "mesh"), ("validity", "quality"), ("untangle", "untangle")):
            if key in timer.t:
                t[name] = timer.t[key]
                cpu[name] = c_all * timer.t[key] / max(sum(timer.t.values()), 1e-300)  # shared out
                rss[name] = peak_mb()
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            blocks = stage("blocks", lambda: build_blocks(sk, surface))
        mesh = stage("mesh", lambda: generate_mesh(blocks, surface, order=order, n_el=n_el))
    report = stage("quality", lambda: quality_report(mesh, n_not_proven=info["uncertified"] if auto else None))
    msh = out_dir / f"bench_p{order}_n{n_el}.msh"
    vtu = out_dir / f"bench_p{order}_n{n_el}.vtu"
    stage("write_msh", lambda: write_msh(msh, mesh, version="4.1", binary=True))
    # the CLI writes the scaled Jacobian with the .vtu: include it
    stage("write_vtu", lambda: write_vtu(vtu, mesh, {"scaled_jacobian": scaled_jacobian(mesh),
                                                     "block_id": mesh.cell_block}))
    extra = {}
    if auto:
        u = info.get("untangled") or {}
        extra = {"auto": {"variant": info["variant"], "tried": info["tried"], "proxy": info.get("proxy"),
                          "uncertified": info["uncertified"],
                          "untangle": {k: u[k] for k in ("before", "after", "region", "seconds") if k in u}}}
    return {**extra, "order": order, "n_el": n_el, "blocks": blocks.n_blocks, "cells": mesh.n_cells,
            "nodes": mesh.n_points, "times": t, "cpu": cpu, "rss_mb": rss, "import_s": t_import,
            "total_s": sum(t.values()), "cpu_s": sum(cpu.values()), "peak_mb": peak_mb(),
            "msh_mb": msh.stat().st_size / 2**20, "vtu_mb": vtu.stat().st_size / 2**20,
            "sj_min": report["scaled_jacobian"]["min"], "sj_median": report["scaled_jacobian"]["median"],
            "n_invalid": report["scaled_jacobian"]["n_invalid"],
            "n_not_proven": report.get("det_jacobian_bound", {}).get("n_not_positive"),
            "load": os.getloadavg()}


def run_config(source: str, order: int, n_el: int, out_dir: Path, auto: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--worker", source, str(order), str(n_el), str(out_dir), str(int(auto))]
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["?"])[-1]
        return {"order": order, "n_el": n_el, "error": last, "process_s": wall}
    res = json.loads(r.stdout.strip().splitlines()[-1])
    res["process_s"] = wall
    res["load_before"] = load0
    return res


def print_table(results: list[dict], label: str) -> None:
    print(f"vesselhex pipeline benchmark: {label}")
    load = " ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"  (each configuration in a fresh process; {os.cpu_count()} CPUs, load average {load}; "
          "wall s / CPU s / peak RSS MB so far)")
    head = f"{'stage':<12}" + "".join(f"{'p=%d n_el=%d' % (r['order'], r['n_el']):>30}" for r in results)
    print(head)
    print("-" * len(head))
    for s in STAGES:
        row = f"{s:<12}"
        for r in results:
            row += (f"{'-':>30}" if "error" in r or s not in r["times"] else
                    f"{r['times'][s]:>10.2f} s {r['cpu'][s]:>6.2f} s {r['rss_mb'][s]:>7.0f} MB")
        print(row)
    print("-" * len(head))
    row, row2 = f"{'total':<12}", f"{'process':<12}"
    for r in results:
        row += (f"{'FAILED':>30}" if "error" in r else
                f"{r['total_s']:>10.2f} s {r['cpu_s']:>6.2f} s {r['peak_mb']:>7.0f} MB")
        row2 += f"{r['process_s']:>10.2f} s{'':18}"
    print(row)
    print(row2)
    for r in results:
        tag = f"p={r['order']} n_el={r['n_el']}"
        if "error" in r:
            print(f"  {tag}: FAILED: {r['error']}")
            continue
        print(f"  {tag}: {r['blocks']} blocks, {r['cells']:,} elements, {r['nodes']:,} nodes; "
              f".msh {r['msh_mb']:.0f} MB, .vtu {r['vtu_mb']:.0f} MB; scaled Jacobian min {r['sj_min']:.3f} "
              f"median {r['sj_median']:.3f}, {r['n_invalid']} invalid, {r['n_not_proven']} not proven valid "
              f"(Bezier); imports {r['import_s']:.1f} s; 1-min load {r['load_before']:.2f} before, "
              f"{r['load'][0]:.2f} after")
        if "auto" in r:
            a = r["auto"]
            print(f"    automatic path: proxy ranking (invalid, min SJ, variant) {a['proxy']}; meshed at full "
                  f"resolution (invalid, min SJ) {a['tried']}, kept variant {a['variant']}; untangling {a['untangle']}")
        if (r["order"], r["n_el"]) == (3, 12):
            ok = r["total_s"] < TARGET_S and r["peak_mb"] < TARGET_GB * 1024
            print(f"  target p=3 n_el=12: < {TARGET_S:.0f} s and < {TARGET_GB:.0f} GB: "
                  f"{'met' if ok else 'NOT met'} ({r['total_s']:.1f} s, {r['peak_mb'] / 1024:.2f} GB)")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        source, order, n_el, out_dir = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5])
        print(json.dumps(worker(source, order, n_el, out_dir, auto=sys.argv[6] == "1")))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="1x8,3x12", help="comma list of ORDERxN_EL (default 1x8,3x12)")
    ap.add_argument("--case", type=int, default=1, help="SynthAorta case (default 1)")
    ap.add_argument("--arch", action="store_true", help="use the built-in aortic arch skeleton")
    ap.add_argument("--tree", type=int, default=0, metavar="G",
                    help="use a synthetic vessel tree of G generations (skeleton.synthetic.vessel_tree; "
                         "10: 923 branches, 11: 1,817)")
    ap.add_argument("--auto", action="store_true",
                    help="time the automatic path (block variants, validity, untangling) as the CLI runs it")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep the written files in DIR")
    args = ap.parse_args()
    skel = DATA / "synthaorta" / "skeletons" / f"SkeletonNodes_{args.case}.bin"
    if args.tree:
        source, label = f"tree:{args.tree}", f"vessel_tree({args.tree}), {2 ** args.tree - 1} branches at most"
    elif args.arch:
        source, label = "arch", "built-in aortic_arch skeleton"
    elif skel.exists():
        source, label = str(skel), f"SynthAorta case {args.case}"
    else:
        source, label = "arch", f"built-in aortic_arch skeleton ({skel} not found)"
    configs = [tuple(int(v) for v in c.split("x")) for c in args.configs.split(",")]
    with tempfile.TemporaryDirectory(prefix="vesselhex-bench-") as tmp:
        out_dir = Path(args.keep) if args.keep else Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        results = [run_config(source, p, k, out_dir, args.auto) for p, k in configs]
        print_table(results, label + (", automatic path" if args.auto else ", one block structure"))


if __name__ == "__main__":
    main()

"""Surface input path: skeleton extraction vs triangle count, SDF queries per million points, and
the whole pipeline for the abdominal aorta at (p=3, n_el=8).

Each measurement runs in a fresh process so peak memory (ru_maxrss) belongs to it alone.
    .venv/bin/python bench/bench_surface.py [--quick]
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "surfaces"
AORTA = DATA / "abdominal-aorta-open.stl"


def _child(kind: str, arg: str) -> dict:
    import resource
    import warnings

    import igl
    import numpy as np

    warnings.simplefilter("ignore")
    out: dict = {}
    if kind == "skeleton":
        from vesselhex.skeleton.extract import extract_skeleton
        from vesselhex.surface import prepare_surface
        from vesselhex.surface.clean import clean_surface
        from vesselhex.surface.read import read_surface

        V, F = clean_surface(*read_surface(AORTA))
        if int(arg):
            V, F = igl.upsample(V, F, int(arg))
        ps = prepare_surface((V, F))
        t0 = time.perf_counter()
        sk = extract_skeleton(ps.V, ps.F, caps=ps.caps)
        out = {"triangles": int(len(ps.F)), "seconds": time.perf_counter() - t0, "points": sk.n_points,
               "junctions": int(len(sk.junctions())), "terminals": int(len(sk.terminals()))}
    elif kind == "sdf":
        from vesselhex.implicit.sdf import SignedDistanceSurface
        from vesselhex.surface import prepare_surface

        ps = prepare_surface(AORTA)
        t0 = time.perf_counter()
        s = SignedDistanceSurface.from_prepared(ps)
        out["build_s"] = time.perf_counter() - t0
        n = int(arg)
        rng = np.random.default_rng(0)
        r = np.mean([c.radius for c in ps.caps])
        # points within 0.3 radii of the wall (where the mesher queries)
        x = ps.V[rng.integers(0, len(ps.V), n)] + rng.normal(scale=0.15 * r, size=(n, 3))
        for name, fn in [("value", lambda: s.value(x)), ("value_and_gradient", lambda: s.value_and_gradient(x)),
                         ("project", lambda: s.project(x)),
                         ("project_in_plane", lambda: s.project(x[: n // 10], scale=np.full(n // 10, r),
                                                                plane_normal=np.tile([0, 0, 1.0], (n // 10, 1))))]:
            t0 = time.perf_counter()
            fn()
            dt = time.perf_counter() - t0
            out[f"{name}_s_per_M"] = dt * 1e6 / (n // 10 if name == "project_in_plane" else n)
        t0 = time.perf_counter()
        igl.signed_distance(x[: n // 10], ps.V, ps.F, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        out["igl_signed_distance_s_per_M"] = (time.perf_counter() - t0) * 1e6 / (n // 10)
        small = x[:1000]
        t0 = time.perf_counter()
        for _ in range(100):
            s.value(small)
        out["value_1000pts_ms"] = (time.perf_counter() - t0) * 10
        t0 = time.perf_counter()
        for _ in range(20):
            igl.signed_distance(small, ps.V, ps.F, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        out["igl_signed_distance_1000pts_ms"] = (time.perf_counter() - t0) * 50
    elif kind == "pipeline":
        from vesselhex.surface_pipeline import mesh_surface_file

        p, n_el = (int(v) for v in arg.split(","))
        t0 = time.perf_counter()
        res = mesh_surface_file(AORTA, order=p, n_el=n_el)
        out = {"total_s": time.perf_counter() - t0, "timings": res.timings, "blocks": int(res.blocks.n_blocks),
               "elements": res.mesh.n_cells, "nodes": res.mesh.n_points,
               "sj_min": res.report["scaled_jacobian"]["min"]}
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def run(kind: str, arg: str) -> dict:
    cp = subprocess.run([sys.executable, __file__, "--child", kind, arg], capture_output=True, text=True)
    if cp.returncode:
        return {"error": cp.stderr.strip().splitlines()[-1] if cp.stderr.strip() else f"exit {cp.returncode}"}
    return json.loads(cp.stdout.strip().splitlines()[-1])


def main() -> None:
    quick = "--quick" in sys.argv
    print("skeleton extraction (abdominal aorta, open ends capped; upsampled with igl.upsample)")
    print(f"{'triangles':>10} {'time s':>8} {'peak MB':>8} {'points':>7} {'junct':>5} {'term':>5}")
    for k in ([0, 1] if quick else [0, 1, 2]):
        r = run("skeleton", str(k))
        if "error" in r:
            print(f"{'level ' + str(k):>10} error: {r['error']}")
            continue
        print(f"{r['triangles']:>10,d} {r['seconds']:>8.2f} {r['peak_mb']:>8.0f} {r['points']:>7d} "
              f"{r['junctions']:>5d} {r['terminals']:>5d}")
    n = 200_000 if quick else 1_000_000
    r = run("sdf", str(n))
    print(f"\nSDF on the abdominal aorta ({n:,d} points within ~0.3 r of the wall), seconds per million points")
    for k, v in r.items():
        print(f"  {k:<34} {v:10.3f}")
    for p, n_el in ([(2, 4)] if quick else [(3, 8)]):
        r = run("pipeline", f"{p},{n_el}")
        print(f"\nwhole pipeline, abdominal aorta, p={p}, n_el={n_el}")
        if "error" in r:
            print("  error:", r["error"])
            continue
        print(f"  blocks {r['blocks']}, elements {r['elements']:,d}, nodes {r['nodes']:,d}, "
              f"scaled Jacobian min {r['sj_min']:.3f}")
        print("  " + "  ".join(f"{k} {v:.2f}s" for k, v in r["timings"].items())
              + f"  total {r['total_s']:.2f}s  peak {r['peak_mb']:.0f} MB")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(_child(sys.argv[2], sys.argv[3])))
    else:
        main()

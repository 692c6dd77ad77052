"""The five shared surfaces (../shared/data/surfaces) meshed as `vesselhex mesh` does, at p = 1 and
p = 2, n_el = 2 (or as given): per stage wall time, the minimum scaled Jacobian, elements not proven valid, what
capture did, and the fidelity: the run's own (random samples, vertices, crest lattice) and
500,000 random samples of another seed the run never saw (local radii), with and without capture.

Run: .venv/bin/python bench/bench_shared_surfaces.py [--only NAME] [--order P] [--n-el N ...] [--no-plain]
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "surfaces"
NAMES = ["abdominal-aorta-open", "abdominal-aorta-capped", "aorta-segment-closed", "carotid-bifurcation-metres",
         "coronary-phantom"]


def one(name: str, p: int, capture: bool, n_el: int = 2) -> str:
    from vesselhex.fidelity import wall_fidelity
    from vesselhex.surface import prepare_surface
    from vesselhex.surface_pipeline import mesh_surface_file

    path = DATA / f"{name}.stl"
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mesh_surface_file(path, order=p, n_el=n_el, capture=capture)
    total = time.perf_counter() - t0
    ps = prepare_surface(path)
    other = wall_fidelity(r.mesh, ps.V, ps.F, ps.wall_faces, r.skeleton, n_samples=500_000, seed=7, crests=False)
    f, sj = r.report["fidelity"], r.report["scaled_jacobian"]
    cp = r.report.get("capture")
    took = f"{cp['captured']:>3d}/{cp['points_over']:<5d} {cp['nodes_moved']:>5d} {cp['max_move']:5.2f}" if cp else " " * 21
    rt = r.report.get("fidelity_retry")
    return (f"{name[:22]:<22} {p} {n_el:>2d} {'on ' if capture else 'off'} {sj['min']:6.3f} {r.report['det_jacobian_bound']['n_not_positive']:>3d}"
            f" {took}  {f['surface_to_wall']['max']:6.3f} {f['surface_to_wall']['n_over']:>5d}"
            f" {other['surface_to_wall']['max']:6.3f} {other['surface_to_wall']['n_over']:>5d}"
            f" {f['nodes_to_surface_max']:8.1e} {'kept' if rt and rt.get('kept') else ('tried' if rt else '-'):>5}"
            f" {total:6.1f}s  " + " ".join(f"{k} {v:.1f}" for k, v in r.timings.items()))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=None)
    ap.add_argument("--order", type=int, default=None)
    ap.add_argument("--no-plain", action="store_true", help="only with capture")
    ap.add_argument("--n-el", type=int, nargs="+", default=[2])
    a = ap.parse_args()
    print(f"{'surface':<22} p  n cap  SJmin bad capt/over nodes  move   own>0.1r   500k>0.1r      off retry   time")
    for name in NAMES:
        if a.only and a.only != name:
            continue
        for p in ([a.order] if a.order else [2, 1]):
            for n_el in a.n_el:
                for capture in ([True] if a.no_plain else [True, False]):
                    print(one(name, p, capture, n_el), flush=True)


if __name__ == "__main__":
    main()

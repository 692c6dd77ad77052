"""The surface path on synthetic vessels: convolution surfaces of bifurcations and random trees
(skeleton.synthetic), extracted by marching cubes and cut open at their ends
(synth.surfaces.tube_surface), then meshed with no manual input as `vesselhex mesh` does.

Per surface: triangles, open ends found / expected, junctions found / expected, blocks, scaled
Jacobian min, elements with a non-positive Jacobian or not proven valid, fidelity (input wall to
mesh wall, local radii; "off": the wall nodes' largest distance to the input, local radii, above
1e-6 only where untangling released nodes), volume ratio, time. Failures print the error line.

Run: .venv/bin/python bench/bench_synthetic_surfaces.py [--order 1] [--n-el 2] [--closed] [--only NAME]
     [--unseen SEED]   (instead of the fixed cases: 8 random bifurcations drawn from SEED and 6 random
                        trees of 3-5 generations, vessels the code was not developed on)
"""
from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

from vesselhex.skeleton import synthetic as S

CASES = {
    "y30": lambda: S.bifurcation(30, 30),
    "t90": lambda: S.bifurcation(90, 0, 1.0, 0.5, 1.0),
    "y20_60": lambda: S.bifurcation(20, 60, 1.0, 0.7, 0.5),
    "y45": lambda: S.bifurcation(45, 45, 1.0, 0.9, 0.9),
    "y70_10": lambda: S.bifurcation(70, 10, 1.0, 0.4, 0.9),
    "oop": lambda: S.bifurcation(40, 40, 1.0, 0.8, 0.7, out_of_plane=45),
    "tree3s0": lambda: S.vessel_tree(3, seed=0),
    "tree3s1": lambda: S.vessel_tree(3, seed=1),
    "tree4s2": lambda: S.vessel_tree(4, seed=2),
    "tree4s5": lambda: S.vessel_tree(4, seed=5),
    "arch": lambda: S.aortic_arch(),
}


def unseen_cases(seed: int) -> dict:
    """8 bifurcations with random angles (5-95 deg), radius ratios (0.35-1) and out-of-plane
    angles (0, 20 or 60 deg), and 6 vessel trees of 3-5 generations with seeds drawn from seed."""
    import numpy as np

    rng = np.random.default_rng(seed)
    cases = {}
    for i in range(8):
        a1, a2 = rng.uniform(5, 95, 2)
        r1, r2 = rng.uniform(0.35, 1.0, 2)
        oop = float(rng.choice([0.0, 0.0, 20.0, 60.0]))
        cases[f"bif{i}"] = lambda a1=a1, a2=a2, r1=r1, r2=r2, oop=oop: S.bifurcation(a1, a2, 1.0, r1, r2, out_of_plane=oop)
    for g, sd in zip((3, 3, 4, 4, 5, 5), rng.integers(0, 1000, 6)):
        cases[f"tree{g}s{sd}"] = lambda g=g, sd=int(sd): S.vessel_tree(g, seed=sd)
    return cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--order", type=int, default=1)
    ap.add_argument("--n-el", type=int, default=2)
    ap.add_argument("--closed", action="store_true", help="keep the rounded ends closed (no rims)")
    ap.add_argument("--only", default=None)
    ap.add_argument("--unseen", type=int, default=None, metavar="SEED")
    a = ap.parse_args()
    cases = CASES if a.unseen is None else unseen_cases(a.unseen)
    from vesselhex.surface_pipeline import mesh_surface_file
    from vesselhex.synth.dissection import write_stl
    from vesselhex.synth.surfaces import tube_surface

    print(f"surface path on synthetic vessels, p={a.order} n_el={a.n_el}, ends {'closed' if a.closed else 'cut open'}")
    if a.unseen is not None:
        print(f"unseen cases from seed {a.unseen}")
    print(f"{'case':9s} {'tri':>7s} {'ends':>5s} {'junc':>5s} {'blocks':>6s} {'SJ min':>7s} {'bad':>4s} "
          f"{'fid max':>8s} {'>0.1r':>6s} {'off':>8s} {'volume':>7s} {'time':>6s}")
    ok = 0
    names = [a.only] if a.only else list(cases)
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            sk = cases[name]()
            V, F = tube_surface(sk, cut=None if a.closed else 1.0)
            path = Path(tmp) / f"{name}.stl"
            write_stl(path, V, F)
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = mesh_surface_file(path, order=a.order, n_el=a.n_el)
            except Exception as e:  # noqa: BLE001 (a benchmark reports every failure and goes on)
                print(f"{name:9s} {len(F):7d}  FAILED {type(e).__name__}: {str(e)[:160]}")
                continue
            rep, fid = r.report, r.report["fidelity"]
            sj = rep["scaled_jacobian"]
            bad = max(sj["n_invalid"], rep["det_jacobian_bound"]["n_not_positive"])
            ends = f"{len(r.caps)}/{len(sk.terminals())}"
            junc = f"{len(r.skeleton.junctions())}/{len(sk.junctions())}"
            good = (bad == 0 and len(r.caps) == len(sk.terminals()) and fid["surface_to_wall"]["n_over"] == 0
                    and fid["nodes_to_surface_max"] <= 1e-6)
            ok += good
            print(f"{name:9s} {len(F):7d} {ends:>5s} {junc:>5s} {r.blocks.n_blocks:6d} {sj['min']:7.3f} {bad:4d} "
                  f"{fid['surface_to_wall']['max']:8.3f} {fid['surface_to_wall']['n_over']:6d} "
                  f"{fid['nodes_to_surface_max']:8.1e} "
                  f"{fid['volume_ratio']:7.4f} {time.perf_counter() - t0:5.1f}s")
    print(f"{ok} of {len(names)}: all ends found, every element valid, every wall node on the input, every input sample "
          "within 0.1 r")


if __name__ == "__main__":
    main()

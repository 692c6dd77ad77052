"""Time per cross-section (plane_section + lumen loop + mvee) on a ~60k-triangle false lumen.

    .venv/bin/python bench/bench_sections.py [--n-stations 235] [--n-around 128]
Cuts the false and the true lumen at every station between the end caps (half-way between
rings, the block builder's case) and prints times per section and in total.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from vesselhex.ellipse import mvee
from vesselhex.sections import lumen_boundary, plane_section
from vesselhex.synth import DissectionParams, generate_dissection


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n-stations", type=int, default=235)
    ap.add_argument("--n-around", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    d = generate_dissection(DissectionParams(n_stations=a.n_stations, n_around=a.n_around, seed=a.seed))
    print(f"generate_dissection: {time.perf_counter() - t0:.3f} s")
    st = d.stations
    c = 0.5 * (st["centre"][1:] + st["centre"][:-1])
    n = st["tangent"][1:] + st["tangent"][:-1]
    for name, (V, F) in (("false", d.false_lumen), ("true", d.true_lumen)):
        ts, tb, te, hull = [], [], [], []
        for o, nn in zip(c, n):
            t1 = time.perf_counter()
            plane_section(V, F, o, nn)
            t2 = time.perf_counter()
            p2, _ = lumen_boundary(V, F, o, nn)
            t3 = time.perf_counter()
            mvee(p2)
            t4 = time.perf_counter()
            ts.append(t2 - t1)
            tb.append(t3 - t2)
            te.append(t4 - t3)
            hull.append(p2.shape[0])
        ts, tb, te = (np.array(x) * 1e3 for x in (ts, tb, te))
        tot = tb + te
        print(
            f"{name} lumen: {F.shape[0]} triangles, {len(c)} sections, loop points {min(hull)}-{max(hull)}\n"
            f"  plane_section  median {np.median(ts):.2f} ms  max {ts.max():.2f} ms\n"
            f"  lumen_boundary median {np.median(tb):.2f} ms  max {tb.max():.2f} ms (includes plane_section)\n"
            f"  mvee           median {np.median(te):.2f} ms  max {te.max():.2f} ms\n"
            f"  boundary+mvee  median {np.median(tot):.2f} ms  total {tot.sum() / 1e3:.2f} s for all sections"
        )


if __name__ == "__main__":
    main()

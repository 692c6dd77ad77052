"""Non-circular lumen blocks: time per cross-section (plane cut, MVEE, anchors + template layout)
and for the whole lumen (blocks, mesh), on a synthetic false lumen of ~60k triangles.

Usage: python bench/bench_lumen.py [--seed S] [--order P] [--n-el N] [--sections K]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from vesselhex.blocks import lumen as L
from vesselhex.dissection import guide_normals, lumen_surface
from vesselhex.ellipse import mvee
from vesselhex.mesh.generate import generate_mesh
from vesselhex.quality import scaled_jacobian
from vesselhex.sections import lumen_boundary
from vesselhex.synth import DissectionParams, generate_dissection


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--order", type=int, default=2)
    ap.add_argument("--n-el", type=int, default=1)
    ap.add_argument("--sections", type=int, default=40, help="sections timed one by one")
    a = ap.parse_args()

    d = generate_dissection(DissectionParams(seed=a.seed, n_stations=200, n_around=150))
    V, F = d.false_lumen
    sk = d.false_skeleton
    caps = d.caps["false_lumen"]
    nrm = guide_normals(d.true_skeleton, sk.points)
    print(f"false lumen: {len(F)} triangles, {sk.n_points} skeleton points")

    # --- per section (interior sections, evenly spread)
    idx = np.linspace(1, sk.n_points - 2, a.sections).astype(int)
    t_cut, t_ell, t_tpl = [], [], []
    m_ref = None
    for i in idx:
        o, n = sk.points[i], nrm[i]
        t0 = time.perf_counter()
        p2, _ = lumen_boundary(V, F, o, n)
        t1 = time.perf_counter()
        mvee(p2)
        t2 = time.perf_counter()
        loop = L._Loop(p2)
        s0, s1 = L._band_anchors(loop, None)
        sh = L.section_shape(p2, s0, s1)
        m_ref = m_ref or max(1, int(round(sh.elongation)))
        X = L.layout_section(sh, m_ref)
        L.repair_section(X, m_ref, 0.3)
        t3 = time.perf_counter()
        t_cut.append(t1 - t0)
        t_ell.append(t2 - t1)
        t_tpl.append(t3 - t2)

    # --- whole lumen
    t0 = time.perf_counter()
    surface = lumen_surface(V, F, caps)
    t1 = time.perf_counter()
    blocks, sec = L.build_lumen_blocks(sk, V, F, surface, caps=caps, normals=nrm, return_sections=True)
    t2 = time.perf_counter()
    mesh = generate_mesh(blocks, surface, order=a.order, n_el=a.n_el)
    t3 = time.perf_counter()
    sj = scaled_jacobian(mesh)

    ms = lambda v: 1e3 * float(np.median(v))  # noqa: E731
    print(f"\n{'stage':34s} {'median ms':>10s} {'max ms':>9s}")
    for name, v in (("section: plane cut + loop", t_cut), ("section: MVEE", t_ell),
                    ("section: anchors + template", t_tpl)):
        print(f"{name:34s} {ms(v):10.2f} {1e3 * max(v):9.2f}")
    tot = np.add(np.add(t_cut, t_ell), t_tpl)
    print(f"{'section: total':34s} {ms(tot):10.2f} {1e3 * tot.max():9.2f}")
    print(f"\n{'whole lumen':34s} {'seconds':>10s}")
    print(f"{'signed-distance surface':34s} {t1 - t0:10.2f}")
    print(f"{'blocks (' + str(sk.n_points) + ' sections)':34s} {t2 - t1:10.2f}")
    print(f"{'mesh p=%d n_el=%d' % (a.order, a.n_el):34s} {t3 - t2:10.2f}")
    print(f"\nm={sec.m}, {blocks.n_blocks} blocks, {mesh.n_cells} cells, {mesh.n_points} nodes; "
          f"scaled Jacobian min {sj.min():.3f} median {np.median(sj):.3f}")


if __name__ == "__main__":
    main()

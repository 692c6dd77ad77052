"""Validity sweep over bifurcations: the automatic path (pipeline.build_and_mesh, untangling
bounded to 10 s as in the tests) at orders 1-3 and 1, 2, 4 elements per block edge; gmsh's
minDetJac counts the invalid elements of each mesh.

12 chosen bifurcations (T, sharp Y, radius ratios 0.3 and 1, straight-ahead, out of plane) and
12 drawn at random per seed: daughters at 0-90 deg from the parent's axis, radius ratios
0.3-1, out of plane 0-60 deg.

Run: .venv/bin/python bench/validity_bifurcations.py [--seeds 0,1] [--part 0 --parts 2]
(--part/--parts: this process takes every parts-th case, for running on several cores.)
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings

import numpy as np

CHOSEN = [(90, 90, 0.8, 0.8, 0), (10, 10, 0.8, 0.8, 0), (35, 35, 0.3, 0.3, 0), (35, 35, 1, 1, 0),
          (3, 70, 0.8, 0.6, 0), (40, 40, 0.8, 0.7, 45), (0, 90, 1, 0.6, 0), (20, 60, 0.9, 0.3, 0),
          (3, 70, 0.9, 0.5, 0), (0, 90, 1, 0.3, 0), (45, 45, 0.5, 0.5, 30), (60, 60, 1, 0.4, 0)]


def cases(seeds: list[int]) -> list[tuple]:
    """(angle1, angle2, r1, r2, out_of_plane) of the chosen and the random bifurcations."""
    out = list(CHOSEN)
    for seed in seeds:
        rng = np.random.default_rng(seed)
        for _ in range(12):
            a1 = rng.uniform(0, 90)
            a2 = rng.uniform(max(0, 20 - a1), 90)
            out.append((round(a1), round(a2), round(rng.uniform(0.3, 1), 2), round(rng.uniform(0.3, 1), 2),
                        round(rng.uniform(0, 60))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--part", type=int, default=0)
    ap.add_argument("--parts", type=int, default=1)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import gmsh

    import vesselhex.pipeline as PL
    from vesselhex.implicit.convolution import ConvolutionSurface
    from vesselhex.io.msh import write_msh
    from vesselhex.skeleton import synthetic as S
    from vesselhex.skeleton.validate import validate

    PL.UNTANGLE_SECONDS = 10.0
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)
    tmp = os.path.join(tempfile.mkdtemp(), "m.msh")

    def invalid(mesh) -> int:
        write_msh(tmp, mesh, binary=True)
        gmsh.clear()
        gmsh.open(tmp)
        types, _, _ = gmsh.model.mesh.getElements(3)
        tags = np.asarray(gmsh.model.mesh.getElementsByType(int(types[0]))[0])
        return int(np.count_nonzero(np.asarray(gmsh.model.mesh.getElementQualities(tags, "minDetJac")) <= 0))

    n_meshes = n_bad = 0
    t0 = time.perf_counter()
    for a1, a2, r1, r2, oop in cases([int(s) for s in args.seeds.split(",") if s])[args.part::args.parts]:
        sk = validate(S.bifurcation(a1, a2, 1.0, r1, r2, out_of_plane=oop))
        jp = int(np.flatnonzero(sk.degree() == 3)[0])
        u = [sk.points[e[1] if e[0] == jp else e[0]] - sk.points[jp] for e in sk.edges if jp in e][1:]
        apart = np.degrees(np.arccos(np.clip(u[0] @ u[1] / np.linalg.norm(u[0]) / np.linalg.norm(u[1]), -1, 1)))
        surface = ConvolutionSurface(sk, level=PL.DEFAULT_LEVEL)
        row = []
        for p in (1, 2, 3):
            for n_el in (1, 2, 4):
                try:
                    _, mesh, info = PL.build_and_mesh(sk, surface, p, n_el)
                    k = invalid(mesh)
                    row.append(f"p{p}n{n_el}:{k}" + (f"(v{info['variant']})" if info["variant"] else ""))
                except Exception as exc:  # noqa: BLE001 - a sweep reports every failure and goes on
                    k = 1
                    row.append(f"p{p}n{n_el}:{type(exc).__name__}")
                n_meshes += 1
                n_bad += k > 0
        print(f"angles {a1:>2} {a2:>2} (daughters {apart:3.0f} deg apart) radii {r1:.2f} {r2:.2f} "
              f"out of plane {oop:>2}: " + " ".join(row), flush=True)
    print(f"{n_meshes} meshes, {n_bad} with an invalid element (gmsh minDetJac <= 0); "
          f"{time.perf_counter() - t0:.0f} s")
    gmsh.finalize()


if __name__ == "__main__":
    main()

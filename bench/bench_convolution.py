"""Benchmark of the convolution surface: value+gradient and projection per million points.

Usage: python bench/bench_convolution.py [--points 1000000] [--project 200000]
Prints, for a ~30-segment and a ~5,000-segment tapering tree, the seconds per million points for
value+gradient and for Newton projection of near-surface points, and the process's peak memory.
"""
from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from vesselhex.implicit.convolution import ConvolutionSurface
from vesselhex.skeleton.graph import Skeleton


def random_tree(depth: int, segs_per_branch: int, seed: int = 0) -> Skeleton:
    """Binary tree of tapering branches (radius x0.8, length x0.85 per generation)."""
    rng = np.random.default_rng(seed)
    pts = [np.zeros(3)]
    rad = [3.0]
    edges = []
    stack = [(0, np.array([0.0, 0.0, 1.0]), 40.0, 3.0, 0)]
    while stack:
        start, d, length, r, gen = stack.pop()
        prev = start
        r_end = 0.8 * r
        for k in range(1, segs_per_branch + 1):
            s = k / segs_per_branch
            pts.append(pts[start] + s * length * d)
            rad.append(r + s * (r_end - r))
            edges.append([prev, len(pts) - 1])
            prev = len(pts) - 1
        if gen + 1 < depth:
            perp = np.cross(d, rng.normal(size=3))
            perp /= np.linalg.norm(perp)
            for sgn in (1.0, -1.0):
                nd = np.cos(0.6) * d + sgn * np.sin(0.6) * perp
                stack.append((prev, nd / np.linalg.norm(nd), 0.85 * length, r_end, gen + 1))
    return Skeleton(np.array(pts), np.array(rad), np.array(edges))


def near_surface_points(sk: Skeleton, n: int, seed: int = 1, spread: float = 0.2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.integers(0, sk.edges.shape[0], n)
    u = rng.random(n)[:, None]
    a, b = sk.points[sk.edges[s, 0]], sk.points[sk.edges[s, 1]]
    r = sk.radii[sk.edges[s, 0]] * (1 - u[:, 0]) + sk.radii[sk.edges[s, 1]] * u[:, 0]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return a * (1 - u) + b * u + (r * (1 + spread * rng.uniform(-1, 1, n)))[:, None] * d


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(name: str, sk: Skeleton, n_eval: int, n_proj: int) -> None:
    t0 = time.perf_counter()
    cs = ConvolutionSurface(sk, 1.0)
    t_build = time.perf_counter() - t0
    cs.value_and_gradient(near_surface_points(sk, 1000))  # JIT warm-up
    x = near_surface_points(sk, n_eval)
    t0, c0 = time.perf_counter(), time.process_time()
    v, g = cs.value_and_gradient(x)
    t_vg, c_vg = time.perf_counter() - t0, time.process_time() - c0
    cand = cs.candidate_counts(x[:100_000]).mean()
    del v, g
    xp = near_surface_points(sk, n_proj, seed=2)
    t0, c0 = time.perf_counter(), time.process_time()
    pr = cs.project(xp)
    t_pr, c_pr = time.perf_counter() - t0, time.process_time() - c0
    print(f"{name}: {sk.edges.shape[0]} segments (+{cs._L.size - cs.n_real} terminal extensions), "
          f"build {t_build:.3f} s, {cand:.1f} candidate segments/point")
    print(f"  value+gradient: {t_vg / n_eval * 1e6:.3f} s wall, {c_vg / n_eval * 1e6:.3f} s CPU "
          f"per million points ({n_eval} points)")
    print(f"  projection:     {t_pr / n_proj * 1e6:.3f} s wall, {c_pr / n_proj * 1e6:.3f} s CPU "
          f"per million points ({n_proj} points, {pr.converged.mean() * 100:.2f}% converged)")
    print(f"  peak memory so far: {peak_mb():.0f} MB")


def main() -> None:
    import numba

    print(f"numba threads: {numba.get_num_threads()}; load average: {os.getloadavg()}")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--project", type=int, default=200_000)
    args = ap.parse_args()
    run("small tree", random_tree(3, 4), args.points, args.project)
    run("large tree", random_tree(10, 5), args.points, args.project)


if __name__ == "__main__":
    main()

"""SDF projection benchmark: time per million near-surface points, peak memory.

Usage: .venv/bin/python bench/bench_sdf.py [--points 1000000] [--subdiv 2]
Surfaces: the capped abdominal aorta (../shared/data) and an igl.upsample'd copy
(each level multiplies the triangle count by 4).
"""
from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import igl
import numpy as np

from vesselhex.implicit.sdf import SignedDistanceSurface
from vesselhex.surface import prepare_surface

DATA = Path(os.environ.get("VESSELHEX_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def near_points(V: np.ndarray, F: np.ndarray, n: int, spread: float, seed: int = 0) -> np.ndarray:
    """n points within +-spread of the surface (random faces, barycentric, normal offset)."""
    rng = np.random.default_rng(seed)
    A = igl.doublearea(V, F)
    f = rng.choice(len(F), n, p=A / A.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    P = V[F[f, 0]] * (1 - u - v)[:, None] + V[F[f, 1]] * u[:, None] + V[F[f, 2]] * v[:, None]
    N = igl.per_face_normals(V, F, np.array([0.0, 0.0, 1.0]))[f]
    return P + N * rng.uniform(-spread, spread, n)[:, None]


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--subdiv", type=int, default=2, help="also run on the surface upsampled this many times")
    args = ap.parse_args()
    ps = prepare_surface(DATA / "surfaces" / "abdominal-aorta-capped.stl")
    cases = [("abdominal-aorta-capped", ps.V, ps.F)]
    if args.subdiv:
        V2, F2 = igl.upsample(ps.V, ps.F, args.subdiv)
        cases.append((f"upsampled x{4 ** args.subdiv}", V2, F2))
    r = min(c.radius for c in ps.caps)
    for name, V, F in cases:
        t0 = time.perf_counter()
        s = SignedDistanceSurface(V, F)
        t_build = time.perf_counter() - t0
        x = near_points(V, F, args.points, 0.1 * r)
        per_m = 1e6 / len(x)
        t0 = time.perf_counter()
        s.project(x)
        t_proj = time.perf_counter() - t0
        t0 = time.perf_counter()
        s.value(x)
        t_val = time.perf_counter() - t0
        m = min(len(x), 100_000)
        # planes perpendicular to the surface (like cap-rim nodes: the wall crosses the cap plane)
        _, fi = s.closest(x[:m])
        n = np.cross(np.random.default_rng(1).normal(size=(m, 3)), s.face_normals[fi])
        n /= np.linalg.norm(n, axis=1)[:, None]
        t0 = time.perf_counter()
        p = s.project(x[:m], scale=np.full(m, r), plane_normal=n)
        t_plane = time.perf_counter() - t0
        print(
            f"{name}: {len(F)} triangles, build {t_build:.2f} s; per 1M near-surface points: "
            f"project {t_proj * per_m:.2f} s, value {t_val * per_m:.2f} s, "
            f"plane-constrained project {t_plane * 1e6 / m:.2f} s "
            f"(converged {p.converged.mean():.4f}); peak RSS {peak_mb():.0f} MB"
        )


if __name__ == "__main__":
    main()

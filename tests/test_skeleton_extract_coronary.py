"""Skeleton by mesh contraction on the real surfaces, above all the coronary phantom (7 open ends,
a tree of 5 bifurcations whose side branches are tubes pushed into their parents, joining at
acute angles).

Oracles: the caps found by `prepare_surface` (terminal points), libigl's point-to-triangle
distances to the wall (radii, coverage), scipy's KD-tree (nearest skeleton point), and a brute
sampling of the wall distance around each junction (the junction is the centre of the local
maximal inscribed ball, not a point in a crotch).
"""
from __future__ import annotations

import functools
import time
import warnings

import igl
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import data_path
from vesselhex.skeleton.extract import _centre_junctions, extract_skeleton
from vesselhex.surface import prepare_surface

# name: (open ends / caps, bifurcations) counted on pictures of each surface
EXPECTED = {"coronary-phantom": (7, 5), "carotid-bifurcation-metres": (3, 1),
            "abdominal-aorta-open": (3, 1), "abdominal-aorta-capped": (3, 1), "aorta-segment-closed": (2, 0)}


@functools.lru_cache(maxsize=None)
def extracted(name: str):
    ps = prepare_surface(data_path("surfaces", f"{name}.stl"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        sk = extract_skeleton(ps.V, ps.F, caps=ps.caps or None)
        dt = time.perf_counter() - t0
    return ps, sk, dt


def wall_samples(ps, n: int = 20000, seed: int = 0) -> np.ndarray:
    """(n, 3) area-uniform random points on the wall (cap triangles excluded)."""
    V, F = ps.V, ps.F[ps.wall_faces]
    A = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    rng = np.random.default_rng(seed)
    f = rng.choice(len(F), size=n, p=A / A.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return V[F[f, 0]] + u[:, None] * (V[F[f, 1]] - V[F[f, 0]]) + v[:, None] * (V[F[f, 2]] - V[F[f, 0]])


def tube_gap(sk, x: np.ndarray) -> np.ndarray:
    """(k,) |distance from x to the skeleton's tube| / local radius, the tube being the union of
    balls of the (linearly interpolated) skeleton radii along its segments."""
    t = np.linspace(0.0, 1.0, 17)[:, None, None]
    e = sk.edges
    P = ((1 - t) * sk.points[e[:, 0]] + t * sk.points[e[:, 1]]).reshape(-1, 3)
    R = ((1 - t[..., 0]) * sk.radii[e[:, 0]] + t[..., 0] * sk.radii[e[:, 1]]).reshape(-1)
    d, i = cKDTree(P).query(x, k=32)
    return np.abs(np.min(d - R[i], axis=1)) / R[i[:, 0]]


def wall_distance_oracle(ps, x: np.ndarray) -> np.ndarray:
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(x, dtype=np.float64), ps.V,
                                               np.ascontiguousarray(ps.F[ps.wall_faces]))
    return np.sqrt(d2)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_terminals_at_caps_and_junction_count(name):
    ps, sk, dt = extracted(name)
    n_caps, n_junctions = EXPECTED[name]
    deg = sk.degree()
    print(f"{name}: {len(sk.terminals())} terminals, {len(sk.junctions())} junctions, {sk.n_points} points, "
          f"extraction {dt:.2f} s")
    assert len(ps.caps) == n_caps
    assert len(sk.terminals()) == n_caps
    assert len(sk.junctions()) == n_junctions
    assert np.all(deg[sk.junctions()] == 3)
    # one terminal exactly at each cap centre
    C = np.array([c.centre for c in ps.caps])
    r = np.array([c.radius for c in ps.caps])
    d, j = cKDTree(sk.points[sk.terminals()]).query(C)
    assert np.all(d <= 1e-9 * r), f"{name}: cap centres {d / r} radii from the nearest terminal"
    assert len(set(j.tolist())) == n_caps
    # a tree: connected, edges = points - 1
    assert len(sk.edges) == sk.n_points - 1


@pytest.mark.parametrize("name", list(EXPECTED))
def test_radii_are_wall_distances(name):
    ps, sk, _ = extracted(name)
    inner = np.setdiff1d(np.arange(sk.n_points), sk.terminals())
    d = wall_distance_oracle(ps, sk.points[inner])
    np.testing.assert_allclose(sk.radii[inner], d, rtol=1e-9, atol=1e-12 * float(d.max()))
    # inside the surface
    s = igl.signed_distance(sk.points[inner], ps.V, ps.F)[0]
    assert np.all(s < 0)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_every_tube_present(name):
    """Every wall sample lies near the tube of the skeleton radii: a missed or cut-short branch
    leaves wall several radii from any skeleton point. Radii are inscribed (minimum) distances,
    so a non-circular section leaves a gap of a fraction of the radius, never a radius."""
    ps, sk, _ = extracted(name)
    g = tube_gap(sk, wall_samples(ps))
    print(f"{name}: wall -> skeleton tube: > 0.1 r {np.mean(g > 0.1):.3f}, > 0.3 r {np.mean(g > 0.3):.4f}, "
          f"max {g.max():.3f} r")
    assert g.max() < 1.0, f"{name}: wall {g.max():.2f} radii from the skeleton's tube"
    assert np.mean(g > 0.3) < 0.06


@pytest.mark.parametrize("name", [n for n, (_, j) in EXPECTED.items() if j])
def test_junctions_out_of_crotches(name):
    """Each junction is about as deep in the vessel as its branches: a junction left in the crotch
    of an acute side branch (the coronary phantom's had 1.07 mm against its branches' 2.6 mm) has
    a radius well below its neighbours' and a point about a radius deeper right beside it."""
    ps, sk, _ = extracted(name)
    nb = sk.neighbours()
    g = np.stack(np.meshgrid(*[np.array([-1.0, 0.0, 1.0])] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = g[np.any(g != 0, axis=1)]
    g /= np.linalg.norm(g, axis=1)[:, None]  # 26 unit directions
    for j in sk.junctions():
        r = sk.radii[j]
        r_nb = float(np.median(sk.radii[nb[j]]))
        probe = sk.points[j] + np.concatenate([s * r * g for s in (1 / 6, 1 / 3)])
        inside = igl.signed_distance(probe, ps.V, ps.F)[0] < 0
        deeper = wall_distance_oracle(ps, probe[inside]).max()
        print(f"{name}: junction {j} radius {r:.4g}, neighbours {r_nb:.4g}, deepest probe {deeper / r:.3f} r")
        assert r >= 0.85 * r_nb, f"{name}: junction {j} radius {r:.3g} vs its branches' {r_nb:.3g}"
        assert deeper <= 1.5 * r, f"{name}: junction {j}: a point {deeper / r:.2f} x deeper lies beside it"


def _box(h=(1.0, 1.0, 1.0), n=3):
    """Closed, outward triangulated box [-h, h] (subdivided n times)."""
    V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * np.asarray(h)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    V, F = igl.upsample(V, F, n)
    if igl.signed_distance(np.zeros((1, 3)), V, F)[0][0] > 0:
        F = F[:, ::-1]
    return V, F


@pytest.mark.parametrize("shape", ["sphere", "cube"])
def test_centre_junctions_reaches_the_inscribed_ball_centre(shape):
    """Analytic: inside a unit sphere and a cube of half-side 1 the deepest point is the centre
    (wall distance 1). Points started 0.7 and 0.5 off it (wall 0.3 and 0.5 away) get there."""
    if shape == "sphere":
        V, F = igl.icosahedron()
        V, F = igl.upsample(V, F, 4)
        V = V / np.linalg.norm(V, axis=1)[:, None]
    else:
        V, F = _box()
    start = np.array([[0.7, 0.0, 0.0], [0.3, -0.3, 0.3]])
    out = _centre_junctions(start, np.ones(2), V, F, 16)
    d = np.sqrt(igl.point_mesh_squared_distance(out, V, F)[0])
    assert np.all(np.linalg.norm(out, axis=1) < 0.05), out
    assert np.all(d > 0.95)


def test_centre_junctions_keeps_close_junctions_apart():
    """Two junction points 0.5 apart in one unit sphere would both climb to its centre; bounded
    moves keep them at least 0.2 x their first distance apart, each still deeper than before."""
    V, F = igl.icosahedron()
    V, F = igl.upsample(V, F, 4)
    V = V / np.linalg.norm(V, axis=1)[:, None]
    start = np.array([[0.25, 0.1, 0.0], [-0.25, 0.1, 0.0]])
    out = _centre_junctions(start, np.ones(2), V, F, 16, max_move=np.full(2, 0.4 * 0.5))
    assert np.linalg.norm(out[0] - out[1]) >= 0.2 * 0.5 - 1e-12
    d0 = np.sqrt(igl.point_mesh_squared_distance(start, V, F)[0])
    d1 = np.sqrt(igl.point_mesh_squared_distance(out, V, F)[0])
    assert np.all(d1 > d0)

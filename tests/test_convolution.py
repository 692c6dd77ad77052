"""Convolution surface: field vs adaptive quadrature, gradient vs finite differences, radius control,
terminal extension, junction bulge, projection accuracy, cost independent of skeleton size."""
from __future__ import annotations


import numpy as np
import pytest
from scipy import ndimage
from scipy.integrate import quad
from scipy.optimize import brentq

import vesselhex.implicit.convolution as conv
from vesselhex.errors import InputError, OptionError
from vesselhex.implicit.base import ImplicitSurface
from vesselhex.implicit.convolution import ConvolutionSurface, lambda_factor
from vesselhex.implicit.projection import ray_to_surface
from vesselhex.skeleton.graph import Skeleton


def _skel(points, radii, edges) -> Skeleton:
    return Skeleton(np.asarray(points, float), np.asarray(radii, float), np.asarray(edges))


def star(dirs, R=1.0, L=8.0, n=4) -> Skeleton:
    """Branches from the origin along the given directions, each cut into n segments."""
    pts, ed = [[0.0, 0.0, 0.0]], []
    for d in np.asarray(dirs, float):
        prev = 0
        for k in range(1, n + 1):
            pts.append(d / np.linalg.norm(d) * L * k / n)
            ed.append([prev, len(pts) - 1])
            prev = len(pts) - 1
    return _skel(pts, np.full(len(pts), R), ed)


def y_skeleton(R=1.0) -> Skeleton:
    a = np.deg2rad([90.0, 210.0, 330.0])
    return star(np.stack([np.cos(a), np.sin(a), 0 * a], 1), R)


def t_skeleton(R=1.0) -> Skeleton:
    return star([[1, 0, 0], [-1, 0, 0], [0, 1, 0]], R)


def quad_field(a, b, r0, r1, kappa, x):
    """Field and gradient of one segment by adaptive quadrature (the definition, not the code).

    The support ends are found by brentq on a fine sampling so that quad never has to resolve
    the gradient integrand's C1 kinks there (it would lose ~1e-10 of accuracy)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    L = np.linalg.norm(b - a)
    e = (b - a) / L

    def lam(t):
        return kappa * (r0 + (r1 - r0) * t / L)

    def excess(t):
        g = x - (a + t * e)
        return g @ g - lam(t) ** 2

    def f(t, comp):
        g = x - (a + t * e)
        q = g @ g / lam(t) ** 2
        if q >= 1.0:
            return 0.0
        if comp < 0:
            return 35 / 16 * (1 - q) ** 3 / lam(t)
        return -105 / 8 * (1 - q) ** 2 * g[comp] / lam(t) ** 3

    ts = np.linspace(0.0, L, 2001)
    ex = np.array([excess(t) for t in ts])
    cuts = [0.0] + [brentq(excess, ts[i], ts[i + 1], xtol=1e-15, rtol=1e-15)
                    for i in np.flatnonzero(np.sign(ex[:-1]) * np.sign(ex[1:]) < 0)] + [L]
    kw = dict(epsabs=0.0, epsrel=2e-14, limit=200)
    F, G = 0.0, np.zeros(3)
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        if excess(0.5 * (lo + hi)) <= 0:
            F += quad(f, lo, hi, args=(-1,), **kw)[0]
            G += [quad(f, lo, hi, args=(c,), **kw)[0] for c in range(3)]
    return F, G


def test_protocol():
    assert isinstance(ConvolutionSurface(y_skeleton()), ImplicitSurface)


@pytest.mark.filterwarnings("ignore::scipy.integrate.IntegrationWarning")
@pytest.mark.parametrize(
    "r0,r1,L",
    [(1.0, 1.0, 5.0), (2.0, 1.0, 10.0), (1.0, 1.05, 3.0), (1.0, 1.3, 2.0), (1.0, 0.2, 3.0),
     (0.5, 2.0, 1.5), (1.0, 3.0, 0.6)],
)
def test_field_and_gradient_match_quadrature(r0, r1, L):
    # last cases taper faster than lam grows with arc length (|dlam/dt| > 1): two support pieces
    sk = _skel([[0, 0, 0], [L, 0.3 * L, -0.2 * L]], [r0, r1], [[0, 1]])
    cs = ConvolutionSurface(sk, 1.0, extend_terminals=False)
    rng = np.random.default_rng(1)
    a, b = sk.points
    base = a + rng.uniform(-0.3, 1.3, (40, 1)) * (b - a)
    x = base + rng.normal(size=(40, 3)) * cs.kappa * max(r0, r1) * 0.6
    F, G = cs._eval(x, True)
    nonzero = 0
    for i in range(len(x)):
        fq, gq = quad_field(a, b, r0, r1, cs.kappa, x[i])
        assert abs(F[i] - fq) <= 1e-12 * max(fq, 1e-6), (i, F[i], fq)
        assert np.abs(G[i] - gq).max() <= 1e-12 * max(np.abs(gq).max(), 1e-6), (i, G[i], gq)
        nonzero += fq > 1e-6
    assert nonzero >= 10


def test_gradient_matches_finite_differences():
    sk = y_skeleton()
    sk = _skel(sk.points, 1.0 + 0.1 * np.arange(sk.n_points) / sk.n_points, sk.edges)  # tapering
    cs = ConvolutionSurface(sk, 0.8)
    rng = np.random.default_rng(2)
    x = sk.points[rng.integers(0, sk.n_points, 200)] + rng.normal(size=(200, 3)) * 1.2
    v, g = cs.value_and_gradient(x)
    np.testing.assert_allclose(v, cs.value(x), rtol=0, atol=0)
    h = 1e-5
    fd = np.stack([(cs.value(x + h * ei) - cs.value(x - h * ei)) / (2 * h) for ei in np.eye(3)], 1)
    scale = np.abs(g).max()
    assert scale > 0.1
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-8 * scale)


@pytest.mark.parametrize("level", [0.2, 0.6, 1.0, 1.4, 1.9])
def test_radius_control_straight_segment(level):
    R = 1.7
    sk = _skel([[0, 0, 0], [30 * R, 0, 0], [60 * R, 0, 0]], [R, R, R], [[0, 1], [1, 2]])
    cs = ConvolutionSurface(sk, level)
    ang = np.linspace(0, 2 * np.pi, 7, endpoint=False)
    for x0 in (10 * R, 30 * R):  # mid-segment and at the degree-2 joint
        o = np.tile([x0, 0.0, 0.0], (ang.size, 1))
        d = np.stack([0 * ang, np.cos(ang), np.sin(ang)], 1)
        t, hit = ray_to_surface(cs, o, d, 3 * R)
        assert hit.all()
        np.testing.assert_allclose(t, R, rtol=1e-6)
    assert lambda_factor(level) > 1


def test_tapering_segment_radius_at_middle():
    sk = _skel([[0, 0, 0], [20, 0, 0]], [2.0, 1.0], [[0, 1]])
    cs = ConvolutionSurface(sk, 1.0)
    ang = np.linspace(0, 2 * np.pi, 5, endpoint=False)
    o = np.tile([10.0, 0, 0], (5, 1))
    t, hit = ray_to_surface(cs, o, np.stack([0 * ang, np.cos(ang), np.sin(ang)], 1), 4.0)
    assert hit.all()
    np.testing.assert_allclose(t, 1.5, rtol=0.01)
    np.testing.assert_allclose(cs.local_radius(np.array([[10.0, 0.5, 0]])), 1.5, rtol=1e-12)


@pytest.mark.parametrize("extend", [True, False])
def test_terminal_keeps_radius_in_terminal_plane(extend):
    R = 1.2
    sk = _skel([[0, 0, 0], [6, 0, 0], [10, 4, 0]], [R, R, R], [[0, 1], [1, 2]])
    cs = ConvolutionSurface(sk, 1.0, extend_terminals=extend)
    tip, prev = sk.points[2], sk.points[1]
    u = (tip - prev) / np.linalg.norm(tip - prev)
    n1 = np.cross(u, [0, 0, 1.0])
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    d = np.cos(ang)[:, None] * n1 + np.sin(ang)[:, None] * np.array([0, 0, 1.0])
    # in the terminal plane, from a point just inside the tip along the plane
    t, hit = ray_to_surface(cs, np.tile(tip - 1e-9 * u, (8, 1)), d, 3 * R)
    if extend:
        assert hit.all()
        np.testing.assert_allclose(t, R, rtol=0.01)
    else:  # the field halves at a free end: no wall at radius R there
        assert not np.any(hit & (np.abs(t - R) < 0.01 * R))


def _surface_samples(cs: ConvolutionSurface, sk: Skeleton, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.integers(0, sk.edges.shape[0], n)
    u = rng.random(n)[:, None]
    base = sk.points[sk.edges[s, 0]] * (1 - u) + sk.points[sk.edges[s, 1]] * u
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return cs.project(base + sk.radii.max() * d)


@pytest.mark.parametrize("name,make", [("Y", y_skeleton), ("T", t_skeleton)])
def test_junction_bulge_bounded_single_tube(name, make):
    sk = make()
    cs = ConvolutionSurface(sk, 1.0)
    pr = _surface_samples(cs, sk)
    assert pr.converged.all()
    seg, _, dist = cs.nearest_segment(pr.points)
    real = seg < cs.n_real
    dev = dist[real] / 1.0 - 1.0
    print(f"{name}: max junction bulge {dev.max():.3f} R")  # measured: Y 0.308, T 0.346 (level 1)
    assert dev.min() > -1e-8
    assert 0.05 < dev.max() < 0.4
    # far from the junction the tube has its radius
    far = np.linalg.norm(pr.points[real], axis=1) > 5.0
    assert np.abs(dev[far]).max() < 1e-6
    # one inside component, one outside component (no blobs, no cavities)
    g = np.linspace(-11, 11, 89)
    X, Y, Z = np.meshgrid(g, g, np.linspace(-3, 3, 25), indexing="ij")
    v = cs.value(np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)).reshape(X.shape)
    assert ndimage.label(v < 0)[1] == 1
    assert ndimage.label(v >= 0)[1] == 1


def test_projection_accuracy_and_far_points():
    sk = y_skeleton()
    sk = _skel(sk.points, np.linspace(1.2, 0.8, sk.n_points), sk.edges)
    cs = ConvolutionSurface(sk, 1.0)
    rng = np.random.default_rng(5)
    near = sk.points[rng.integers(0, sk.n_points, 3000)] + rng.uniform(-1.5, 1.5, (3000, 3))
    far = rng.normal(size=(50, 3))
    far = 40.0 * far / np.linalg.norm(far, axis=1, keepdims=True)
    x = np.concatenate([near, far])
    pr = cs.project(x)
    c = pr.converged
    assert c[:3000].mean() > 0.97  # misses only points at the axis (zero gradient)
    assert not c[3000:].any()
    assert np.all(np.isinf(pr.residual[3000:]))
    F = cs.field(pr.points[c])
    gF = np.linalg.norm(cs.field_gradient(pr.points[c]), axis=1)
    lr = cs.local_radius(pr.points[c])
    assert np.all(np.abs(F - 1.0) / gF <= 1e-9 * lr)
    # non-converged near points really are at a critical point of the field, not silently off
    bad = np.flatnonzero(~c[:3000])
    if bad.size:
        assert np.all(np.isinf(pr.residual[bad]) | (pr.residual[bad] > 1e-9 * cs.local_radius(pr.points[bad])))


def test_projection_in_plane():
    sk = t_skeleton()
    cs = ConvolutionSurface(sk, 1.0)
    rng = np.random.default_rng(6)
    x = np.column_stack([rng.uniform(2, 6, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.5, 1.5, 200)])
    x = x[np.linalg.norm(x[:, 1:], axis=1) > 0.2]
    nrm = np.array([1.0, 0, 0])
    pr = cs.project(x, plane_normal=nrm)
    assert pr.converged.all()
    np.testing.assert_allclose(pr.points[:, 0], x[:, 0], atol=1e-12)
    assert np.abs(cs.value(pr.points)).max() < 1e-8


def test_chunking_gives_same_result(monkeypatch):
    cs = ConvolutionSurface(y_skeleton())
    x = np.random.default_rng(3).uniform(-9, 9, (1000, 3))
    v, g = cs.value_and_gradient(x)
    monkeypatch.setattr(conv, "_CHUNK", 77)
    v2, g2 = cs.value_and_gradient(x)
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(g, g2)
    np.testing.assert_array_equal(cs.local_radius(x), cs.local_radius(x[::-1])[::-1])


def test_cells_give_same_field_as_all_segments():
    """Culling drops nothing: compare with the sum over every segment (no grid)."""
    sk = y_skeleton()
    cs = ConvolutionSurface(sk, 1.0)
    x = np.random.default_rng(4).uniform(-12, 12, (3000, 3))
    F = cs.field(x)
    ns = cs._L.size
    ref = np.zeros(len(x))
    out = np.empty(len(x))
    g = np.empty((0, 3))
    allseg = np.arange(ns, dtype=np.int64)
    for s in range(ns):
        conv._field_kernel(x, np.full(len(x), s), np.full(len(x), s + 1), allseg, cs._a, cs._e, cs._L,
                           cs._lam0, cs._dlam, cs._lmax, cs._const, cs._fade, conv._GL_X, conv._GL_W, False, out, g)
        ref += out
    np.testing.assert_allclose(F, ref, rtol=1e-13, atol=1e-15)
    assert (F > 0).sum() > 50


def parallel_tubes(n_tubes: int, R=1.0, length=6.0, gap=20.0) -> Skeleton:
    k = int(np.ceil(np.sqrt(n_tubes)))
    i = np.arange(n_tubes)
    off = np.column_stack([gap * (i % k), gap * (i // k), np.zeros(n_tubes)])
    pts = np.concatenate([off, off + [0, 0, length]])
    edges = np.column_stack([i, i + n_tubes])
    return _skel(pts, np.full(2 * n_tubes, R), edges)


def test_cost_does_not_grow_with_skeleton_size():
    """Spatial culling: the work per point (candidate segments evaluated) does not grow with the
    skeleton. Wall-clock speed is measured in bench/bench_convolution.py, not asserted here."""
    rng = np.random.default_rng(7)
    npts = 100_000
    counts = {}
    for n_tubes in (100, 10_000):
        sk = parallel_tubes(n_tubes)
        cs = ConvolutionSurface(sk, 1.0)
        tube = rng.integers(0, n_tubes, npts)
        ang = rng.uniform(0, 2 * np.pi, npts)
        x = sk.points[tube] + np.column_stack([np.cos(ang), np.sin(ang), rng.uniform(0.5, 5.5, npts)])
        v, _ = cs.value_and_gradient(x)
        assert np.abs(v).max() < 1e-9  # every point on its own tube's wall: no cross-talk
        counts[n_tubes] = cs.candidate_counts(x).mean()
    print("candidates per point", counts)
    assert counts[10_000] <= 1.5 * counts[100]
    assert counts[100] < 4


def test_user_errors():
    sk = y_skeleton()
    for bad in (0.0, 2.0, -1.0):
        with pytest.raises(OptionError):
            ConvolutionSurface(sk, bad)
    with pytest.raises(InputError):
        ConvolutionSurface(_skel([[0, 0, 0], [1, 0, 0]], [1.0, -1.0], [[0, 1]]))
    with pytest.raises(InputError):
        ConvolutionSurface(_skel([[0, 0, 0], [0, 0, 0]], [1.0, 1.0], [[0, 1]]))
    with pytest.raises(InputError):
        ConvolutionSurface(_skel([[0, 0, 0], [1, 0, 0]], [1.0, 1.0], np.zeros((0, 2), int)))
    with pytest.raises(OptionError):
        ConvolutionSurface(sk).value(np.zeros((4, 2)))


def test_terminal_extension_does_not_bulge_a_neighbour_past_its_plane():
    # tube A ends at z = 0; tube B runs on beside it (walls 0.3 apart). Past A's terminal plane
    # there is no vessel A, so B must keep its radius there; inside A (z <= 0) A keeps its own.
    R, gap = 1.0, 0.3
    xa, xb = 0.0, 2 * R + gap
    sk = _skel([[xa, 0, -12], [xa, 0, 0], [xb, 0, -12], [xb, 0, 12]], [R] * 4, [[0, 1], [2, 3]])
    cs = ConvolutionSurface(sk, 0.25)
    towards_a = np.array([[-1.0, 0, 0]])
    for z in (1.0, 1.5, 3.0):  # beyond A's real end blob (lam = 1.49 R) but within its extension
        t, hit = ray_to_surface(cs, np.array([[xb, 0, z]]), towards_a, 3 * R)
        assert hit.all()
        np.testing.assert_allclose(t, R, rtol=2e-3, err_msg=f"B bulged towards A's extension at z={z}")
    # A keeps its radius in its terminal plane, also on the side away from B
    t, hit = ray_to_surface(cs, np.array([[xa, 0, -1e-9]]), np.array([[-1.0, 0, 0]]), 3 * R)
    np.testing.assert_allclose(t, R, rtol=1e-3)
    # the faded field stays C1: finite differences of the field match the gradient across the fade
    x = np.column_stack([np.full(7, xa + 0.7), np.zeros(7), np.linspace(-0.2, 0.7, 7)])
    h = 1e-6
    fd = (cs.field(x + [0, 0, h]) - cs.field(x - [0, 0, h])) / (2 * h)
    np.testing.assert_allclose(cs.field_gradient(x)[:, 2], fd, rtol=1e-5, atol=1e-8)

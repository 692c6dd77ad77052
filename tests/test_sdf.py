"""Signed distance surface: analytic sphere, open surfaces, plane-constrained projection."""
from __future__ import annotations

import igl
import numpy as np
import pytest

from conftest import data_path
from vesselhex.implicit.base import ImplicitSurface
from vesselhex.implicit.sdf import SignedDistanceSurface
from vesselhex.surface import prepare_surface


def icosphere(level=4, r=1.0):
    V, F = igl.icosahedron()
    V, F = igl.upsample(V, F, level)
    return V / np.linalg.norm(V, axis=1)[:, None] * r, F.astype(np.int64)


@pytest.fixture(scope="module")
def sphere():
    V, F = icosphere(4, 2.0)
    # the polyhedron lies between radius r_in (nearest face plane) and 2.0 (vertices)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    r_in = np.min(np.abs(np.einsum("ij,ij->i", V[F[:, 0]], n / np.linalg.norm(n, axis=1)[:, None])))
    return SignedDistanceSurface(V, F), 2.0 - r_in


def pts(n=20000, seed=0):
    x = np.random.default_rng(seed).normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1)[:, None] * np.random.default_rng(seed + 1).uniform(0.2, 4.0, n)[:, None]


def test_protocol(sphere):
    assert isinstance(sphere[0], ImplicitSurface)
    assert sphere[0].watertight


def test_sphere_distance_vs_analytic(sphere):
    s, sag = sphere
    x = pts()
    r = np.linalg.norm(x, axis=1)
    d = s.value(x)
    assert np.all(np.abs(d - (r - 2.0)) <= sag + 1e-12)
    far = np.abs(r - 2.0) > sag
    assert np.all(np.sign(d[far]) == np.sign(r[far] - 2.0))
    g = s.gradient(x)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)
    assert np.min(np.einsum("ij,ij->i", g, x / r[:, None])) > 0.99


def test_gradient_on_surface_is_face_normal(sphere):
    s, _ = sphere
    c = s.V[s.F[:10]].mean(1)
    g = s.gradient(c)
    np.testing.assert_allclose(g, s.face_normals[:10], atol=1e-9)


def test_chunking_gives_same_answer():
    V, F = icosphere(3)
    x = pts(5000)
    a = SignedDistanceSurface(V, F).value(x)
    b = SignedDistanceSurface(V, F, chunk=777).value(x)
    np.testing.assert_array_equal(a, b)


def test_projection_lands_on_surface(sphere):
    s, _ = sphere
    x = pts()
    p = s.project(x)
    assert p.converged.all()
    # oracle: libigl's brute-force-free point/mesh distance of the projected points
    d2, _, _ = igl.point_mesh_squared_distance(p.points, s.V, s.F)
    assert np.sqrt(d2).max() < 1e-12
    # and it is the closest point: never farther than the analytic bound
    assert np.all(np.linalg.norm(p.points - x, axis=1) <= np.abs(np.linalg.norm(x, axis=1) - 2.0) + 1e-9 + 0.05)


def test_plane_constrained_projection(sphere):
    s, _ = sphere
    rng = np.random.default_rng(3)
    x = pts(5000)
    n = rng.normal(size=x.shape)
    n /= np.linalg.norm(n, axis=1)[:, None]
    # keep planes that cut the sphere well (distance from the centre < 1.5 of radius 2)
    keep = np.abs(np.einsum("ij,ij->i", x, n)) < 1.5
    x, n = x[keep], n[keep]
    p = s.project(x, scale=np.full(len(x), 2.0), plane_normal=n, tol=1e-9)
    assert p.converged.mean() > 0.999
    c = p.converged
    off_plane = np.abs(np.einsum("ij,ij->i", p.points - x, n))
    assert off_plane.max() < 1e-12
    d2, _, _ = igl.point_mesh_squared_distance(p.points[c], s.V, s.F)
    assert np.sqrt(d2).max() <= 2e-9 * 1.0001
    np.testing.assert_array_less(p.residual[c], 2e-9 + 1e-15)


def test_plane_projection_reports_failure(sphere):
    s, _ = sphere
    x = np.array([[0, 0, 3.0]])
    p = s.project(x, scale=np.array([2.0]), plane_normal=np.array([[0, 0, 1.0]]))
    assert not p.converged[0] and p.residual[0] > 0.9
    np.testing.assert_allclose(p.points[0, 2], 3.0)


def test_open_surface_uses_winding_sign():
    V, F = icosphere(3)
    s = SignedDistanceSurface(V, F[1:])  # one face missing
    assert not s.watertight
    x = pts(3000)
    r = np.linalg.norm(x, axis=1)
    ok = np.abs(r - 1) > 0.1
    d = s.value(x[ok])
    assert np.mean(np.sign(d) == np.sign(r[ok] - 1)) > 0.995
    # distance magnitude is the exact closest-point distance
    c, _ = s.closest(x[ok])
    np.testing.assert_allclose(np.abs(d), np.linalg.norm(x[ok] - c, axis=1), rtol=1e-12)


def test_cap_rim_projection_on_real_vessel():
    ps = prepare_surface(data_path("surfaces", "abdominal-aorta-open.stl"))
    s = SignedDistanceSurface.from_prepared(ps)
    assert s.watertight
    for cap in ps.caps:
        # points on a circle slightly inside the rim, in the cap plane
        a = np.cross(cap.normal, [1.0, 0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(cap.normal, a)
        t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        x = cap.centre + 0.9 * cap.radius * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
        p = s.project(x, scale=np.full(len(x), cap.radius), plane_normal=np.tile(cap.normal, (len(x), 1)))
        assert p.converged.all()
        assert np.abs((p.points - cap.centre) @ cap.normal).max() < 1e-9 * cap.radius
        # landed on the rim (wall, not the cap interior): close to the rim polygon
        A = ps.V[cap.loop]
        B = np.roll(A, -1, axis=0)
        AB = B - A
        t = np.clip(np.einsum("pkj,kj->pk", p.points[:, None] - A, AB) / np.einsum("kj,kj->k", AB, AB), 0, 1)
        dseg = np.linalg.norm(p.points[:, None] - (A + t[..., None] * AB), axis=2).min(1)
        assert dseg.max() < 1e-8 * cap.radius
        # inside/outside: just inside the vessel is negative
        assert s.value((cap.centre - 0.1 * cap.radius * cap.normal)[None])[0] < 0


@pytest.fixture(scope="module")
def aorta():
    ps = prepare_surface(data_path("surfaces", "abdominal-aorta-open.stl"))
    return ps, SignedDistanceSurface.from_prepared(ps, wall_only=False), SignedDistanceSurface.from_prepared(ps)


def test_value_equals_libigl_signed_distance_on_real_vessel(aorta):
    ps, s, _ = aorta
    rng = np.random.default_rng(5)
    lo, hi = ps.V.min(0), ps.V.max(0)
    x = np.vstack([lo + rng.random((20000, 3)) * (hi - lo),
                   ps.V[rng.integers(0, len(ps.V), 20000)] + rng.normal(scale=0.3, size=(20000, 3))])
    ref, _, _, _ = igl.signed_distance(x, ps.V, ps.F, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    d = s.value(x)
    np.testing.assert_allclose(d, ref, rtol=0, atol=1e-12 * s.diagonal)
    # sign oracle independent of pseudonormals: the exact winding number
    w = igl.winding_number(ps.V, ps.F, x)
    far = np.abs(d) > 1e-6 * s.diagonal
    assert np.all((w[far] > 0.5) == (d[far] < 0))
    v, g = s.value_and_gradient(x)
    np.testing.assert_array_equal(v, d)
    np.testing.assert_array_equal(g, s.gradient(x))


def test_wall_only_keeps_rim_nodes_off_the_caps(aorta):
    ps, full, wall = aorta
    cap_set = set(ps.cap_faces.tolist())
    for cap in ps.caps:
        # 95% of the way from the centre to the (not circular) rim, just inside
        ring = cap.centre + 0.95 * (ps.V[cap.loop] - cap.centre)
        # just inside the vessel next to the rim: the closest face of the closed surface is the cap
        x = ring - 0.02 * cap.radius * cap.normal
        _, I_full = full.closest(x)
        assert np.mean([i in cap_set for i in I_full]) > 0.5
        p = wall.project(x)
        _, I_wall = wall.closest(x)
        assert not any(i in cap_set for i in I_wall)
        d2, _, _ = igl.point_mesh_squared_distance(p.points, ps.V, ps.F[ps.wall_faces])
        assert np.sqrt(d2).max() < 1e-9 * cap.radius
        # still inside (negative), outside beyond the cap plane (positive)
        assert np.all(wall.value(x) < 0)
        assert np.all(wall.value(cap.centre[None] + 0.05 * cap.radius * cap.normal) > 0)


def test_projection_into_a_plane_nearly_parallel_to_the_wall_converges():
    """Near a sphere's pole the plane z = 0.995 is within 6 degrees of the wall's faces:
    alternating projections (wall, plane, wall, ...) crawl there (residual 4e-3 after 100 steps);
    with the step to where the face's plane meets the plane, the points converge onto the
    circle where the plane cuts the (faceted) sphere."""
    s = SignedDistanceSurface(*icosphere(4))
    x = np.array([[0.02, 0.01, 0.995], [0.0, 0.03, 0.995], [-0.01, -0.005, 0.995]])
    pr = s.project(x, scale=np.ones(3), plane_normal=np.tile([0.0, 0.0, 1.0], (3, 1)), max_iter=20)
    assert pr.converged.all()
    np.testing.assert_allclose(pr.points[:, 2], 0.995, atol=1e-15)
    assert np.abs(s.value(pr.points)).max() <= 1e-9
    # on the cut circle (radius sqrt(1 - 0.995^2) = 0.0999 on the sphere, a little less on its facets)
    rho = np.linalg.norm(pr.points[:, :2], axis=1)
    assert np.all((rho > 0.095) & (rho <= np.sqrt(1 - 0.995**2) + 1e-12))


@pytest.mark.parametrize("name", ["abdominal-aorta-open.stl", "abdominal-aorta-capped.stl"])
def test_projection_in_cap_plane_from_beyond_a_rim_vertex_converges(name):
    """Points in a cap's plane around its rim's vertices (a rim node's start from the
    transfinite map near a bend of the rim): for those beyond the rim the closest wall point is a rim vertex or edge,
    where the wall face's plane is not the surface. The step to where that face's plane meets the
    cap plane stood still there 0.017 r off the wall (abdominal aorta capped, p=2 n_el=4);
    the projection must land on the wall, in the plane, at the rim."""
    ps = prepare_surface(data_path("surfaces", name))
    s = SignedDistanceSurface.from_prepared(ps)
    for cap in ps.caps:
        A = ps.V[cap.loop]
        u = np.cross(cap.normal, [1.0, 0, 0])
        u /= np.linalg.norm(u)
        v = np.cross(cap.normal, u)
        for eps in (0.005, 0.02):
            th = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            x = (A[:, None] + eps * cap.radius * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)).reshape(-1, 3)
            p = s.project(x, scale=np.full(len(x), cap.radius), plane_normal=np.tile(cap.normal, (len(x), 1)))
            assert p.converged.all(), (name, eps, int((~p.converged).sum()), float(p.residual.max() / cap.radius))
            assert np.abs((p.points - cap.centre) @ cap.normal).max() < 1e-9 * cap.radius
            B = np.roll(A, -1, axis=0)
            AB = B - A
            t = np.clip(np.einsum("pkj,kj->pk", p.points[:, None] - A, AB) / np.einsum("kj,kj->k", AB, AB), 0, 1)
            dseg = np.linalg.norm(p.points[:, None] - (A + t[..., None] * AB), axis=2).min(1)
            # where the wall dips across the cap plane beside the rim, on the wall there
            assert dseg.max() < 0.01 * cap.radius
            d2, _, _ = igl.point_mesh_squared_distance(p.points, ps.V, ps.F[ps.wall_faces])
            assert np.sqrt(d2).max() < 1e-8 * cap.radius


@pytest.mark.parametrize("tol", [1e-12, 1e-9])
@pytest.mark.parametrize("tilt", [1e-4, 1e-5, 0.0])
def test_projection_into_a_plane_the_wall_lies_in_converges(tilt, tol):
    """A wall face all but in the plane (a sliver of a cut surface lying in its cap's plane; a
    tree of 5 generations cut open by marching cubes had one tilted by ~1e-6): neither the
    alternating projection (rate cos^2 of the tilt, ~1) nor the step to where the face's plane
    meets the plane (their normals 1e-10 from parallel) moves a point, so 100 steps left a rim
    node 1.6e-6 radii off the wall, more than implicit.base.ON_SURFACE. With tol = 1e-9 the
    points stand still (steps < 0.1 tol) rather than run out of iterations (vessel_tree(5,
    seed=41): a cap section's wall point lost). The points must land on the face's line x = 0
    in the plane, or, for a face exactly in the plane, stay."""
    V = np.array([[-1.0, -1, -tilt], [1, -1, tilt], [1, 1, tilt], [-1, 1, -tilt]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    s = SignedDistanceSurface(V, F)
    x = np.array([[0.3, -0.2, 0.0], [-0.3, -0.6, 0.0], [-0.2, 0.7, 0.0]])  # over both faces, >= 2e-6 off
    pr = s.project(x, scale=np.ones(3), plane_normal=np.tile([0.0, 0.0, 1.0], (3, 1)), tol=tol)
    assert pr.converged.all(), pr.residual
    np.testing.assert_allclose(pr.points[:, 2], 0.0, atol=1e-15)
    d2, _, _ = igl.point_mesh_squared_distance(pr.points, V, F)
    assert np.sqrt(d2).max() <= 1e-12
    if tilt:
        np.testing.assert_allclose(pr.points[:, 0], 0.0, atol=1e-9)  # where the face crosses z = 0
        np.testing.assert_allclose(pr.points[:, 1], x[:, 1], atol=1e-9)  # nearest on that line
    else:
        np.testing.assert_allclose(pr.points, x, atol=1e-15)  # already on it


def test_projection_into_a_cap_plane_the_wall_only_runs_beside_lands_on_the_rim():
    """A flap of wall parallel to a cap's plane, 2e-6 inside it, next to the rim (vessel_tree(5,
    seed=41): a cap section's wall point stood still 1.65e-6 r off such a face, which never
    reaches the plane). The only wall in that plane is the rim: the point must land on it."""
    h, dx = 2e-6, 1e-3
    V = np.array([[0.0, 0, -h], [1, 0, -h], [1, 1, -h], [0, 1, -h], [1 + dx, 0, 0], [1 + dx, 1, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    s = SignedDistanceSurface(V, F)
    x = np.array([[0.9, 0.5, 0.0], [0.95, 0.2, 0.0]])
    pr = s.project(x, scale=np.ones(2), plane_normal=np.tile([0.0, 0.0, 1.0], (2, 1)))
    assert pr.converged.all(), pr.residual
    np.testing.assert_allclose(pr.points, [[1 + dx, 0.5, 0.0], [1 + dx, 0.2, 0.0]], atol=1e-12)

"""Generic Newton projection and ray/surface crossing, against the exact analytic surfaces."""
from __future__ import annotations

import numpy as np
import pytest

from vesselhex.errors import OptionError
from vesselhex.implicit.analytic import Cylinder, Sphere
from vesselhex.implicit.base import ImplicitSurface
from vesselhex.implicit.projection import newton_project, ray_to_surface


class Ellipsoid:
    """Not an SDF: value = |A x|^2 - 1 (Newton needs several steps, gradient varies)."""

    def __init__(self, axes):
        self.s = 1.0 / np.asarray(axes, float) ** 2
        self.calls = 0

    def value(self, x):
        self.calls += len(x)
        return (x * x) @ self.s - 1.0

    def gradient(self, x):
        return 2.0 * x * self.s


def test_analytic_surfaces_follow_protocol():
    assert isinstance(Cylinder([0, 0, 0], [0, 0, 1], 1.0), ImplicitSurface)
    assert isinstance(Sphere([0, 0, 0], 1.0), ImplicitSurface)


def test_cylinder_value_gradient_project():
    cyl = Cylinder([1.0, 2.0, 3.0], [1.0, 1.0, 0.0], 2.0)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3)) * 4
    h = 1e-6
    fd = np.stack([(cyl.value(x + h * e) - cyl.value(x - h * e)) / (2 * h) for e in np.eye(3)], 1)
    np.testing.assert_allclose(cyl.gradient(x), fd, atol=1e-8)
    pr = cyl.project(x)
    assert pr.converged.all()
    np.testing.assert_allclose(cyl.value(pr.points), 0, atol=1e-12)
    # closest point: the move is along the gradient, by |value|
    np.testing.assert_allclose(np.linalg.norm(pr.points - x, axis=1), np.abs(cyl.value(x)), atol=1e-12)
    on_axis = cyl.project(np.array([[1.0, 2.0, 3.0], [3.0, 4.0, 3.0]]))
    assert not on_axis.converged.any()


def test_sphere_project_with_and_without_plane():
    sph = Sphere([0.5, 0, -1], 3.0)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 3)) * 2
    pr = sph.project(x)
    assert pr.converged.all()
    np.testing.assert_allclose(np.linalg.norm(pr.points - sph.centre, axis=1), 3.0, rtol=1e-14)
    n = rng.normal(size=(300, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pp = sph.project(x, plane_normal=n)
    ok = pp.converged
    assert ok.mean() > 0.8
    np.testing.assert_allclose(np.einsum("ij,ij->i", pp.points[ok] - x[ok], n[ok]), 0, atol=1e-12)
    np.testing.assert_allclose(sph.value(pp.points[ok]), 0, atol=1e-12)
    # exact in-plane closest point equals Newton's in-plane answer
    nw = newton_project(sph, x[ok], scale=3.0, plane_normal=n[ok], tol=1e-13)
    assert nw.converged.all()
    np.testing.assert_allclose(nw.points, pp.points[ok], atol=1e-9)
    # a plane missing the sphere: reported
    miss = sph.project(np.array([[0.5, 0, 5.0]]), plane_normal=np.array([0, 0, 1.0]))
    assert not miss.converged[0]


def test_newton_converges_on_non_sdf_with_tolerance():
    ell = Ellipsoid([3.0, 1.0, 0.5])
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2000, 3)) * [3, 1, 0.5] * 1.5
    pr = newton_project(ell, x, scale=0.5, tol=1e-10)
    assert pr.converged.all()
    g = np.linalg.norm(ell.gradient(pr.points), axis=1)
    assert np.all(np.abs(ell.value(pr.points)) / g <= 1e-10 * 0.5)
    np.testing.assert_array_less(pr.residual, 1e-10 * 0.5 + 1e-300)


def test_newton_step_limit_and_iteration_cap_reported():
    ell = Ellipsoid([1.0, 1.0, 1.0])
    x = np.array([[50.0, 0, 0], [0.0, 0, 0]])  # far away; at the centre (zero gradient)
    pr = newton_project(ell, x, scale=1.0, max_iter=3, max_step=0.5)
    assert not pr.converged.any()
    assert np.isinf(pr.residual[1])
    assert pr.points[0, 0] >= 50.0 - 3 * 0.5 - 1e-12  # at most 3 limited steps
    pr = newton_project(ell, x[:1], scale=1.0, max_iter=200, max_step=0.5)
    assert pr.converged[0]
    np.testing.assert_allclose(pr.points[0], [1, 0, 0], atol=1e-8)


def test_newton_plane_constraint_on_cylinder():
    cyl = Cylinder([0, 0, 0], [0, 0, 1], 1.0)
    rng = np.random.default_rng(3)
    x = rng.uniform(-2, 2, (400, 3))
    n = np.tile([0.0, 0.6, 0.8], (400, 1))  # oblique planes: ellipse sections
    pr = cyl.project(x, plane_normal=n, scale=1.0, tol=1e-12)
    ok = pr.converged
    assert ok.mean() > 0.95
    np.testing.assert_allclose((pr.points[ok] - x[ok]) @ n[0], 0, atol=1e-12)
    np.testing.assert_allclose(cyl.value(pr.points[ok]), 0, atol=1e-11)


def test_only_active_points_are_evaluated():
    ell = Ellipsoid([1.0, 1.0, 1.0])
    x = np.concatenate([np.tile([[1.0, 0, 0]], (1000, 1)), [[3.0, 0, 0]]])
    ell.calls = 0
    pr = newton_project(ell, x, scale=1.0)
    assert pr.converged.all()
    assert ell.calls < 1000 + 200  # the 1000 converged points are evaluated once


def test_ray_to_surface_sphere_exact():
    sph = Sphere([0, 0, 0], 2.0)
    rng = np.random.default_rng(4)
    o = rng.uniform(-0.5, 0.5, (1000, 3))
    d = rng.normal(size=(1000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, hit = ray_to_surface(sph, o, d, 5.0)
    assert hit.all()
    b = np.einsum("ij,ij->i", o, d)
    exact = -b + np.sqrt(b * b - (o * o).sum(1) + 4.0)
    np.testing.assert_allclose(t, exact, rtol=1e-12, atol=0)


def test_ray_first_crossing_and_misses():
    sph = Sphere([0, 0, 0], 1.0)
    # origin outside: enters at t=2, leaves at t=4 -> first < 0 to >= 0 crossing is t=4
    t, hit = ray_to_surface(sph, np.array([[-3.0, 0, 0], [-3.0, 5.0, 0]]),
                            np.array([[1.0, 0, 0], [1.0, 0, 0]]), np.array([10.0, 10.0]), n_samples=50)
    assert hit[0] and not hit[1]
    assert abs(t[0] - 4.0) < 1e-9 and np.isnan(t[1])
    # too short a ray
    t, hit = ray_to_surface(sph, np.zeros((1, 3)), np.array([[0, 0, 1.0]]), 0.5)
    assert not hit[0]


def test_bad_shapes():
    sph = Sphere([0, 0, 0], 1.0)
    with pytest.raises(OptionError):
        newton_project(sph, np.zeros((3, 2)))
    with pytest.raises(OptionError):
        ray_to_surface(sph, np.zeros((3, 3)), np.zeros((2, 3)), 1.0)
    with pytest.raises(OptionError):
        Sphere([0, 0, 0], 0.0)
    with pytest.raises(OptionError):
        Cylinder([0, 0, 0], [0, 0, 0], 1.0)


def test_directional_project_outside_support_uses_the_wall_crossing():
    # a convolution surface has no gradient outside its kernel support: Newton cannot start there,
    # the line through the point still meets the wall (radius 1 cylinder)
    from vesselhex.implicit.convolution import ConvolutionSurface
    from vesselhex.implicit.projection import directional_project
    from vesselhex.skeleton import synthetic

    surf = ConvolutionSurface(synthetic.straight(radius=1.0, length=10.0), level=0.25)  # support 1.49
    x = np.array([[1.9, 0.0, 0.0], [0.0, -1.8, 0.0]]) + np.array([0.0, 0.0, 5.0])
    assert np.all(np.linalg.norm(surf.gradient(x), axis=1) == 0)  # outside the support
    d = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = directional_project(surf, x, d, scale=1.0, tol=1e-9)
    assert p.converged.all()
    np.testing.assert_allclose(np.abs(surf.value(p.points)), 0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p.points[:, :2], axis=1), 1.0, atol=2e-2)
    np.testing.assert_allclose(p.points[:, 2], 5.0, atol=1e-12)  # moved along its line only

"""mvee against analytic ellipses/ellipsoids: semi-axes, directions, centre, enclosing property."""
from __future__ import annotations

import numpy as np
import pytest

from vesselhex.ellipse import mvee
from vesselhex.errors import InputError, OptionError


def _rot2(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _sample_ellipse(rng, a, b, n, noise):
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False) + rng.uniform(0, 2 * np.pi / n)
    th = rng.uniform(0.0, np.pi)
    c = rng.normal(size=2) * 50.0
    R = _rot2(th)
    p = np.stack([a * np.cos(t), b * np.sin(t)], axis=1) @ R.T + c
    p += rng.normal(size=p.shape) * noise * a
    return p, c, R


@pytest.mark.parametrize("aspect", [1.0, 1.5, 2.0, 4.0, 7.0, 10.0])
@pytest.mark.parametrize("method", ["auto", "newton"])
def test_known_ellipses(aspect, method):
    rng = np.random.default_rng(int(aspect * 10))
    a = rng.uniform(0.5, 20.0)
    b = a / aspect
    p, c, R = _sample_ellipse(rng, a, b, 1500, 1e-5)
    e = mvee(p, method=method)
    np.testing.assert_allclose(e.semi_axes, [a, b], rtol=1e-3)
    np.testing.assert_allclose(e.centre, c, atol=1e-3 * a)
    assert np.all(e.level(p) <= 1.0 + 1e-12)
    if aspect >= 1.5:  # the major-axis direction is defined
        assert abs(abs(e.axes[:, 0] @ R[:, 0]) - 1.0) < 1e-5
    assert np.linalg.det(e.axes) > 0
    np.testing.assert_allclose(e.axes.T @ e.axes, np.eye(2), atol=1e-12)


def test_interior_points_do_not_matter_and_enclosing():
    rng = np.random.default_rng(1)
    p, c, R = _sample_ellipse(rng, 5.0, 2.0, 400, 0.0)
    inner = c + (rng.uniform(-1, 1, size=(3000, 2)) * [3.0, 1.0]) @ R.T
    e = mvee(np.concatenate([inner, p]))
    np.testing.assert_allclose(e.semi_axes, [5.0, 2.0], rtol=1e-6)
    assert np.all(e.contains(inner)) and np.all(e.contains(p))


def test_khachiyan_and_newton_agree_on_irregular_sets():
    rng = np.random.default_rng(2)
    for _ in range(5):
        p = rng.normal(size=(200, 2)) * rng.uniform(0.2, 3.0, size=2)
        ek = mvee(p, method="khachiyan", tol=1e-9)
        en = mvee(p, method="newton", tol=1e-10)
        np.testing.assert_allclose(ek.semi_axes, en.semi_axes, rtol=1e-5)
        np.testing.assert_allclose(ek.centre, en.centre, atol=1e-5)
        assert np.all(ek.level(p) <= 1 + 1e-12) and np.all(en.level(p) <= 1 + 1e-12)
        # minimality (an outside check): some hull points touch the ellipse
        assert np.sum(en.level(p) > 1 - 1e-6) >= 3


def test_square_and_triangle_analytic():
    # MVEE of a square of side 2 is the circumscribed circle (radius sqrt 2)
    sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) + [3.0, -2.0]
    e = mvee(sq)
    np.testing.assert_allclose(e.semi_axes, [np.sqrt(2)] * 2, rtol=1e-6)
    np.testing.assert_allclose(e.centre, [3.0, -2.0], atol=1e-7)
    # MVEE of a triangle: circumcircle for an equilateral one (Steiner circumellipse)
    tri = np.array([[np.cos(a), np.sin(a)] for a in (0.3, 0.3 + 2 * np.pi / 3, 0.3 + 4 * np.pi / 3)]) * 2.5
    e = mvee(tri)
    np.testing.assert_allclose(e.semi_axes, [2.5, 2.5], rtol=1e-6)


def test_ellipsoid_3d():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    semi = np.array([6.0, 3.0, 1.0])
    p = (u * semi) @ Q.T + [1.0, 2.0, 3.0]
    e = mvee(p)
    np.testing.assert_allclose(e.semi_axes, semi, rtol=1e-3)
    assert np.all(e.level(p) <= 1 + 1e-12)
    assert abs(abs(e.axes[:, 0] @ Q[:, 0]) - 1) < 1e-4


def test_boundary_and_area():
    e = mvee(np.array([[-3, 0], [3, 0], [0, -1], [0, 1], [2.9, 0.1]], float))
    pts = e.boundary(50)
    np.testing.assert_allclose(e.level(pts), 1.0, atol=1e-9)
    assert e.volume == pytest.approx(np.pi * np.prod(e.semi_axes))


@pytest.mark.parametrize(
    "pts",
    [
        np.zeros((0, 2)),
        np.array([[0.0, 0.0], [1.0, 1.0]]),
        np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0000000000001]]),
        np.array([[1.0, 2.0]] * 5),
        np.array([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]]),
        np.ones(4),
    ],
    ids=["empty", "two", "collinear", "coincident", "nan", "1d-array"],
)
def test_degenerate_input(pts):
    with pytest.raises(InputError):
        mvee(pts)


def test_bad_method():
    with pytest.raises(OptionError):
        mvee(np.eye(3)[:, :2], method="simplex")

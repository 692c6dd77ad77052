"""mvee against analytic ellipses/ellipsoids: semi-axes, directions, centre, enclosing property."""
from __future__ import annotations

import numpy as np
import pytest

from meshfactory import tube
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


# ----------------------------------------------------------------------------- plane sections
from vesselhex.sections import lumen_boundary, plane_frame, plane_section, section_ellipse  # noqa: E402


def _tube(R: float, L: float, n: int, m: int, shift=(0.0, 0.0, 0.0), capped: bool = True):
    """Closed (or open), outward-oriented cylinder along z centred at z = 0."""
    return tube(R, L, n, m, z0=-L / 2, shift=shift, capped=capped)


def _torus(Rc: float, r: float, n: int, m: int):
    u = np.linspace(0, 2 * np.pi, m, endpoint=False)
    v = np.linspace(0, 2 * np.pi, n, endpoint=False)
    U, W = np.meshgrid(u, v, indexing="ij")
    V = np.stack([(Rc + r * np.cos(W)) * np.cos(U), (Rc + r * np.cos(W)) * np.sin(U), r * np.sin(W)], -1).reshape(-1, 3)
    i = np.arange(m)[:, None]
    j = np.arange(n)[None, :]
    idx = lambda a, b: ((a % m) * n + (b % n)).ravel()  # noqa: E731
    F = np.concatenate([np.stack([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], 1), np.stack([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)], 1)])
    return V, F


def _signed_volume(V, F):
    return np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0


def test_mesh_helpers_are_outward():
    V, F = _tube(2.0, 20.0, 64, 20)
    assert _signed_volume(V, F) > 0
    V, F = _torus(5.0, 1.0, 32, 64)
    assert _signed_volume(V, F) > 0


@pytest.mark.parametrize("angle", [0.0, 15.0, 30.0, 45.0, 60.0])
def test_oblique_cylinder_cut_is_ellipse(angle):
    R = 2.0
    V, F = _tube(R, 30.0, 256, 60)
    a = np.radians(angle)
    normal = np.array([np.sin(a) * np.cos(0.4), np.sin(a) * np.sin(0.4), np.cos(a)])
    origin = np.array([0.05, -0.03, 0.37])
    loops = plane_section(V, F, origin, normal)
    assert len(loops) == 1
    # every point is on the plane and on the cylinder wall (up to the chord sagitta)
    p = loops[0]
    np.testing.assert_allclose((p - origin) @ normal, 0.0, atol=1e-12)
    rad = np.hypot(p[:, 0], p[:, 1])
    assert np.all(rad <= R + 1e-12) and np.all(rad >= R * np.cos(np.pi / 256) - 1e-12)
    centre, semi, axes3d, bnd = section_ellipse(V, F, origin, normal)
    np.testing.assert_allclose(semi, [R / np.cos(a), R], rtol=1e-3)
    np.testing.assert_allclose(axes3d @ normal, 0.0, atol=1e-9)
    np.testing.assert_allclose(axes3d @ axes3d.T, np.eye(2), atol=1e-9)
    # the ellipse centre is on the cylinder axis
    np.testing.assert_allclose(centre[:2], 0.0, atol=1e-3)
    if angle > 10:  # major axis along the tilt direction, projected into the plane
        tilt = np.array([np.cos(0.4), np.sin(0.4), 0.0])
        tilt -= (tilt @ normal) * normal
        assert abs(axes3d[0] @ tilt / np.linalg.norm(tilt)) > 1 - 1e-6
    # boundary3d is counter-clockwise about the normal
    rel = bnd - centre
    assert np.einsum("ij,j->", np.cross(rel, np.roll(rel, -1, axis=0)), normal) > 0


def test_against_vtk_cutter():
    pv = pytest.importorskip("pyvista")
    V, F = _torus(5.0, 1.5, 48, 96)
    normal = np.array([0.3, 1.0, 0.2])
    origin = np.array([0.2, 0.1, 0.3])
    loops = plane_section(V, F, origin, normal)
    mesh = pv.PolyData(V, np.hstack([np.full((len(F), 1), 3), F]).ravel())
    cut = mesh.slice(normal=normal, origin=origin)
    lines = cut.lines.reshape(-1, 3)[:, 1:]
    vtk_len = np.linalg.norm(cut.points[lines[:, 0]] - cut.points[lines[:, 1]], axis=1).sum()
    ours = sum(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1).sum() for q in loops)
    assert len(loops) == 2 == np.unique(cut.connectivity()["RegionId"]).size
    assert ours == pytest.approx(vtk_len, rel=1e-9)


def test_torus_and_two_tubes_give_two_loops():
    V, F = _torus(5.0, 1.0, 48, 96)
    loops = plane_section(V, F, [0, 0, 0], [0, 1, 0])  # plane through the torus axis
    assert len(loops) == 2
    for q in loops:
        c = q.mean(axis=0)
        assert abs(np.hypot(c[0], c[2]) - 5.0) < 0.05
    # two separate tubes: lumen_boundary picks the one around the origin
    V1, F1 = _tube(1.0, 10.0, 64, 10)
    V2, F2 = _tube(2.0, 10.0, 64, 10, shift=(6.0, 0.0, 0.0))
    V = np.vstack([V1, V2])
    F = np.vstack([F1, F2 + len(V1)])
    loops = plane_section(V, F, [0, 0, 0.1], [0, 0, 1])
    assert len(loops) == 2
    p2, frame = lumen_boundary(V, F, [6.0, 0.0, 0.1], [0, 0, 1])
    pts = [6.0, 0.0, 0.1] + p2 @ frame
    assert np.all(np.abs(np.hypot(pts[:, 0] - 6.0, pts[:, 1]) - 2.0) < 0.01)
    # origin outside both: the nearest loop
    p2, frame = lumen_boundary(V, F, [3.5, 0.0, 0.1], [0, 0, 1])
    pts = [3.5, 0.0, 0.1] + p2 @ frame
    assert np.all(pts[:, 0] > 3.5)


def test_plane_through_vertices():
    V, F = _tube(1.0, 10.0, 40, 11)  # rings at integer z
    loops = plane_section(V, F, [0, 0, 0.0], [0, 0, 1])
    assert len(loops) == 1
    p = loops[0]
    assert p.shape[0] == 40  # each ring vertex once, no duplicates
    np.testing.assert_allclose(np.hypot(p[:, 0], p[:, 1]), 1.0, atol=1e-12)


def test_open_surface_and_misses():
    V, F = _tube(1.0, 10.0, 40, 11, capped=False)
    with pytest.raises(InputError):
        plane_section(V, F, [0, 0, 0], [1, 0, 0])  # cuts along the open tube
    chains = plane_section(V, F, [0, 0, 0], [1, 0, 0], allow_open=True)
    assert len(chains) == 2
    assert plane_section(V, F, [0, 0, 100], [0, 0, 1]) == []
    with pytest.raises(InputError):
        lumen_boundary(V, F, [0, 0, 100], [0, 0, 1])
    with pytest.raises(InputError):
        plane_section(V, F, [0, 0, 0], [0, 0, 0])


def test_inconsistent_orientation_is_reported():
    V, F = _tube(1.0, 10.0, 40, 11)
    F = F.copy()
    F[5] = F[5, ::-1]
    z = V[F[5], 2].mean()
    with pytest.raises(InputError):
        plane_section(V, F, [0, 0, z], [0, 0, 1])


def test_plane_frame_right_handed():
    rng = np.random.default_rng(5)
    for _ in range(10):
        n = rng.normal(size=3)
        fr = plane_frame(n)
        np.testing.assert_allclose(fr @ fr.T, np.eye(2), atol=1e-12)
        assert np.linalg.det(np.vstack([fr, n / np.linalg.norm(n)])) == pytest.approx(1.0)

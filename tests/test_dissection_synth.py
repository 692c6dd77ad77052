"""Synthetic dissected aorta: determinism, closed outward surfaces, separation, section shapes."""
from __future__ import annotations

import json

import igl
import meshio
import numpy as np
import pytest

from vesselhex.ellipse import mvee
from vesselhex.errors import OptionError
from vesselhex.sections import lumen_boundary, plane_section
from vesselhex.synth import DissectionParams, generate_dissection, write_dissection


@pytest.fixture(scope="module")
def diss():
    return generate_dissection(DissectionParams(seed=3))


def _signed_volume(V, F):
    return np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0


def _lumina(d):
    return {"true": d.true_lumen, "false": d.false_lumen}


def test_deterministic():
    p = DissectionParams(n_stations=40, n_around=32, seed=7)
    d1, d2 = generate_dissection(p), generate_dissection(p)
    for a, b in ((d1.true_lumen, d2.true_lumen), (d1.false_lumen, d2.false_lumen)):
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert np.array_equal(d1.false_skeleton.points, d2.false_skeleton.points)
    d3 = generate_dissection(DissectionParams(n_stations=40, n_around=32, seed=8))
    assert not np.allclose(d1.false_lumen[0], d3.false_lumen[0])
    assert not np.allclose(d1.true_lumen[0], d3.true_lumen[0])


def test_size_and_closed_manifold(diss):
    for name, (V, F) in _lumina(diss).items():
        assert 20_000 <= F.shape[0] <= 60_000, name
        assert F.dtype == np.int32
        e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        assert np.all(counts == 2), name
        # consistently oriented: every directed edge appears once
        de = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        assert np.unique(de, axis=0).shape[0] == de.shape[0], name
        assert igl.is_edge_manifold(F.astype(np.int64))[0] if hasattr(igl, "is_edge_manifold") else True
        areas = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        assert areas.min() > 1e-6, name


def test_outward_volumes(diss):
    p = diss.params
    L = np.sum(np.linalg.norm(np.diff(diss.true_skeleton.points, axis=0), axis=1))
    vt = _signed_volume(*diss.true_lumen)
    vf = _signed_volume(*diss.false_lumen)
    # true lumen: area pi R^2 along the centreline (a polygon inscribed in the ellipse is a bit smaller)
    assert vt == pytest.approx(np.pi * p.true_radius**2 * L, rel=0.01)
    # false lumen: the integral of its section areas
    A = diss.stations["false_area"]
    seg = np.linalg.norm(np.diff(diss.stations["centre"], axis=0), axis=1)
    assert vf == pytest.approx(np.sum(0.5 * (A[1:] + A[:-1]) * seg), rel=0.02)
    assert vf > 0 and vt > 0


def test_no_self_overlap(diss):
    # winding numbers of a closed, non self-intersecting, outward surface are 0 or 1 everywhere
    rng = np.random.default_rng(0)
    for name, (V, F) in _lumina(diss).items():
        lo, hi = V.min(axis=0), V.max(axis=0)
        q = rng.uniform(lo, hi, size=(20_000, 3))
        w = igl.fast_winding_number(V, F.astype(np.int64), q)
        near = np.minimum(np.abs(w), np.abs(w - 1.0))
        assert np.quantile(near, 0.999) < 0.02 and w.max() < 1.2 and w.min() > -0.2, name


def test_lumina_separated_by_flap(diss):
    g = diss.params.flap_thickness
    (Vt, Ft), (Vf, Ff) = diss.true_lumen, diss.false_lumen
    wf = igl.fast_winding_number(Vt, Ft.astype(np.int64), Vf)
    wt = igl.fast_winding_number(Vf, Ff.astype(np.int64), Vt)
    assert np.abs(wf).max() < 0.05 and np.abs(wt).max() < 0.05
    d1 = igl.signed_distance(Vf, Vt, Ft.astype(np.int64))[0]
    d2 = igl.signed_distance(Vt, Vf, Ff.astype(np.int64))[0]
    assert d1.min() > 0.95 * g and d2.min() > 0.95 * g
    assert min(d1.min(), d2.min()) < 1.1 * g  # the flap is as thin as asked


def test_true_lumen_aspect_ratio_range(diss):
    st = diss.stations
    Vt, Ft = diss.true_lumen
    lo, hi = diss.params.aspect_range
    inner = slice(1, -1)  # the end stations are the cap planes
    jmin, jmax = 1 + int(np.argmin(st["aspect"][inner])), 1 + int(np.argmax(st["aspect"][inner]))
    for j in (jmin, jmax, 57, 131):
        c, T = st["centre"][j], st["tangent"][j]
        p2, _ = lumen_boundary(Vt, Ft, c, T)
        e = mvee(p2)
        assert e.aspect_ratio == pytest.approx(st["aspect"][j], rel=2e-3)
        np.testing.assert_allclose(e.semi_axes, st["semi_axes"][j], rtol=2e-3)
        np.testing.assert_allclose(e.centre, 0.0, atol=1e-6 * diss.params.true_radius)
    assert st["aspect"].min() == pytest.approx(lo) and st["aspect"].max() == pytest.approx(hi)
    assert st["aspect"][jmax] > hi - 0.05 and st["aspect"][jmin] < lo + 0.05
    # between stations too (mid planes): the sections stay elliptic with the interpolated ratio
    j = int(np.argmax(st["aspect"]))
    j = min(j, len(st["aspect"]) - 2)
    c = 0.5 * (st["centre"][j] + st["centre"][j + 1])
    T = st["tangent"][j] + st["tangent"][j + 1]
    e = mvee(lumen_boundary(Vt, Ft, c, T)[0])
    assert e.aspect_ratio == pytest.approx(0.5 * (st["aspect"][j] + st["aspect"][j + 1]), rel=0.02)


def _polar_span_deg(p2):
    ang = np.sort(np.arctan2(p2[:, 1], p2[:, 0]))
    gaps = np.append(np.diff(ang), ang[0] + 2 * np.pi - ang[-1])
    return np.degrees(2 * np.pi - gaps.max())


def test_false_lumen_span_and_shape(diss):
    st = diss.stations
    Vf, Ff = diss.false_lumen
    lo, hi = diss.params.span_range
    spans = []
    for j in range(5, diss.params.n_stations - 5, 12):
        c, T = st["centre"][j], st["tangent"][j]
        assert len(plane_section(Vf, Ff, c, T)) >= 1  # the plane may cut the other arm too
        p2 = lumen_boundary(Vf, Ff, c, T)[0]
        # the centreline point is outside the false lumen, and the section is non-convex
        x, y = p2[:, 0], p2[:, 1]
        area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
        from scipy.spatial import ConvexHull

        assert area < 0.9 * ConvexHull(p2).volume
        s = _polar_span_deg(p2)
        assert s == pytest.approx(st["span_deg"][j], abs=1.0)
        spans.append(s)
    assert lo - 1 <= min(spans) and max(spans) <= hi + 1
    assert max(spans) - min(spans) > 0.5 * (hi - lo)  # the span really varies along the length
    # thickness range is honoured
    assert st["thickness"].min() == pytest.approx(diss.params.thickness_range[0])
    assert st["thickness"].max() == pytest.approx(diss.params.thickness_range[1])


def test_skeletons_inside_and_caps(diss):
    for name, skel, (V, F) in (
        ("true", diss.true_skeleton, diss.true_lumen),
        ("false", diss.false_skeleton, diss.false_lumen),
    ):
        w = igl.fast_winding_number(V, F.astype(np.int64), skel.points)
        assert np.all(w[1:-1] > 0.99), name
        np.testing.assert_allclose(w[[0, -1]], 0.5, atol=0.02)  # the ends lie on the cap planes
        assert skel.edges.shape == (skel.n_points - 1, 2)
        assert set(skel.terminals().tolist()) == {0, skel.n_points - 1}
        # distance to the wall is positive and below the equivalent radius
        dist = -igl.signed_distance(skel.points[1:-1], V, F.astype(np.int64))[0]
        assert np.all(dist > 0) and np.all(dist <= skel.radii[1:-1] * 1.01)
        for cap in diss.caps[f"{name}_lumen"]:
            c, n = np.asarray(cap["centre"]), np.asarray(cap["normal"])
            on = np.abs((V - c) @ n) < 1e-9
            assert on.sum() == diss.params.n_around  # the cap ring is planar
            near = np.linalg.norm(V - c, axis=1) < 3 * skel.radii.max() + 15
            assert np.all((V[near] - c) @ n < 1e-9)  # outward normal: the nearby surface is behind the cap
    # the false skeleton's radius is the crescent's equivalent radius
    np.testing.assert_allclose(diss.false_skeleton.radii, np.sqrt(diss.stations["false_area"] / np.pi))


def test_write_dissection(tmp_path):
    p = DissectionParams(n_stations=30, n_around=24, seed=1)
    paths = write_dissection(tmp_path, p)
    d = generate_dissection(p)
    for lumen, (V, F) in (("true_lumen", d.true_lumen), ("false_lumen", d.false_lumen)):
        m = meshio.read(paths[lumen])
        tri = m.points[m.cells_dict["triangle"]]
        np.testing.assert_allclose(tri, V[F], atol=1e-4)
        assert paths[lumen].read_bytes()[:80].startswith(b"vesselhex")
    sk = json.loads(paths["false_skeleton"].read_text())
    np.testing.assert_allclose(sk["points"], d.false_skeleton.points)
    np.testing.assert_allclose(sk["radii"], d.false_skeleton.radii)
    assert np.array_equal(sk["edges"], d.false_skeleton.edges)
    assert json.loads(paths["params"].read_text())["seed"] == 1
    caps = json.loads(paths["caps"].read_text())
    assert [c["name"] for c in caps["true_lumen"]] == ["inlet", "outlet"]
    assert not list(tmp_path.glob(".*.part"))


@pytest.mark.parametrize(
    "kw",
    [
        {"n_around": 31},
        {"span_range": (100.0, 350.0)},
        {"aspect_range": (3.0, 2.0)},
        {"flap_thickness": 0.0},
        {"arch_radius": 12.0},
    ],
)
def test_bad_params(kw):
    with pytest.raises(OptionError):
        generate_dissection(DissectionParams(**kw))

"""Surface input: reading, repair, topology checks, rims and caps (real vessel surfaces)."""
from __future__ import annotations

import igl
import meshio
import numpy as np
import pytest

from conftest import data_path
from meshfactory import tube
from vesselhex.errors import InputError
from vesselhex.surface import prepare_surface, read_surface
from vesselhex.surface.caps import boundary_loops
from vesselhex.surface.clean import clean_surface, edge_table, signed_volume

OPEN = {
    "abdominal-aorta-open.stl": 3,
    "carotid-bifurcation-metres.stl": 3,
    "coronary-phantom.stl": 7,
}
CLOSED = {"abdominal-aorta-capped.stl": 3, "aorta-segment-closed.stl": 2}  # rounded ends, cut flat


def surf(name: str):
    return data_path("surfaces", name)


def icosphere(level: int = 3, centre=(0.0, 0.0, 0.0), r: float = 1.0):
    V, F = igl.icosahedron()
    V, F = igl.upsample(V, F, level)
    V = V / np.linalg.norm(V, axis=1)[:, None] * r + np.asarray(centre)
    return V, F.astype(np.int64)


def assert_closed_oriented(V, F):
    """Outside oracles: libigl's manifold test and Euler characteristic, winding number inside."""
    _, _, count = edge_table(F)
    assert np.all(count == 2)
    assert igl.is_edge_manifold(F)
    assert igl.euler_characteristic(F) == 2
    # consistent orientation: every directed edge appears exactly once
    he = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    assert len(np.unique(he, axis=0)) == len(he)
    assert signed_volume(V, F) > 0


# ---------------------------------------------------------------- reading
def test_read_binary_stl_matches_meshio():
    p = surf("abdominal-aorta-open.stl")
    V, F = read_surface(p)
    m = meshio.read(p)
    assert F.shape == (11887, 3)
    tri = m.points[m.cells_dict["triangle"]]
    np.testing.assert_allclose(np.sort(V[F].reshape(-1, 3), axis=0), np.sort(tri.reshape(-1, 3), axis=0))


@pytest.mark.parametrize("fmt", ["stl-ascii", "obj", "ply", "vtk", "vtp"])
def test_read_other_formats_same_surface(tmp_path, fmt):
    V, F = icosphere(2)
    ext = {"stl-ascii": ".stl"}.get(fmt, "." + fmt)
    p = tmp_path / f"s{ext}"
    if fmt in ("vtk", "vtp"):  # written by VTK itself (pyvista), polydata
        import pyvista as pv

        pv.PolyData(V, np.hstack([np.full((len(F), 1), 3), F]).ravel()).save(p)
    else:
        kw = {"binary": False} if fmt == "stl-ascii" else {}
        meshio.write(p, meshio.Mesh(V, [("triangle", F)]), file_format="stl" if fmt == "stl-ascii" else None, **kw)
    V2, F2 = read_surface(p)
    Va, Fa = clean_surface(V2, F2)
    assert len(Fa) == len(F) and len(Va) == len(V)
    assert abs(signed_volume(Va, Fa)) == pytest.approx(abs(signed_volume(V, F)), rel=1e-6)


def test_read_quads_are_triangulated(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    p = tmp_path / "q.obj"
    meshio.write(p, meshio.Mesh(V, [("quad", np.array([[0, 1, 2, 3]]))]))
    _, F = read_surface(p)
    assert F.shape == (2, 3)


@pytest.mark.parametrize(
    "case, words",
    [
        ("empty", "empty"),
        ("garbage", "not a valid stl"),
        ("truncated", "truncated"),
        ("missing", "not found"),
        ("txt", "unsupported"),
        ("ascii-garbled", "garbled"),
        ("tets", "not a triangle surface"),
    ],
)
def test_read_bad_files(tmp_path, case, words):
    p = tmp_path / "bad.stl"
    if case == "empty":
        p.write_bytes(b"")
    elif case == "garbage":
        p.write_bytes(np.random.default_rng(1).integers(0, 256, 3001, dtype=np.uint8).tobytes())
    elif case == "truncated":
        p.write_bytes(surf("carotid-bifurcation-metres.stl").read_bytes()[:5000])
    elif case == "missing":
        p = tmp_path / "nope.stl"
    elif case == "txt":
        p = tmp_path / "bad.txt"
        p.write_text("hello")
    elif case == "ascii-garbled":
        p.write_text("solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 zero 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid\n")
    elif case == "tets":
        p = tmp_path / "tets.vtk"
        meshio.write(p, meshio.Mesh(np.eye(4, 3), [("tetra", np.array([[0, 1, 2, 3]]))]))
    with pytest.raises(InputError) as e:
        read_surface(p)
    msg = str(e.value)
    assert words in msg.lower() and str(p.name) in msg and "\n" not in msg


# ---------------------------------------------------------------- repair and topology errors
def test_merge_and_drop_duplicates():
    V, F = icosphere(2)
    Vs = V[F].reshape(-1, 3) + 1e-13  # every corner separate, tiny noise
    Fs = np.arange(len(Vs)).reshape(-1, 3)
    Fs = np.vstack([Fs, Fs[:5, ::-1], [[0, 0, 1]]])  # duplicates (flipped) and a degenerate one
    V2, F2 = clean_surface(Vs, Fs)
    assert len(V2) == len(V) and len(F2) == len(F)


def test_two_disjoint_components():
    V1, F1 = icosphere(2)
    V2, F2 = icosphere(1, centre=(5, 0, 0))
    with pytest.raises(InputError, match=r"2 disjoint components.*320, 80"):
        prepare_surface((np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)])))


def test_non_manifold_edge():
    V, F = icosphere(2)
    a, b = F[0, 0], F[0, 1]
    V = np.vstack([V, [[0, 0, 3.0]]])
    F = np.vstack([F, [[a, b, len(V) - 1]]])
    with pytest.raises(InputError, match=r"1 non-manifold edges .* near"):
        prepare_surface((V, F))


def test_non_manifold_vertex():
    V1, F1 = icosphere(1)
    top = np.argmax(V1[:, 2])
    V2 = V1 * np.array([1, 1, -1]) + np.array([0, 0, 2 * V1[top, 2]])  # mirrored: touches at `top`
    F2 = F1[:, ::-1] + len(V1)
    V, F = np.vstack([V1, V2]), np.vstack([F1, F2])
    with pytest.raises(InputError, match="non-manifold vertices"):
        prepare_surface((V, F))


def test_missing_wall_triangle():
    V, F = clean_surface(*read_surface(surf("abdominal-aorta-open.stl")))
    on_rim = np.zeros(len(V), bool)
    for lp in boundary_loops(F):
        on_rim[lp] = True
    # the triangle farthest from every rim
    from scipy.spatial import cKDTree

    d, _ = cKDTree(V[on_rim]).query(V[F].mean(1))
    k = int(np.argmax(d))
    F = np.delete(F, k, axis=0)
    with pytest.raises(InputError, match=r"hole that is not an open end \(3 edges near"):
        prepare_surface((V, F))


def test_non_orientable_moebius():
    n = 24
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = []
    for s in (-0.3, 0.3):
        ring.append(np.stack([(1 + s * np.cos(t / 2)) * np.cos(t), (1 + s * np.cos(t / 2)) * np.sin(t), s * np.sin(t / 2)], 1))
    V = np.vstack(ring)
    i = np.arange(n)
    j = (i + 1) % n
    top_j = np.where(j == 0, 0, j + n)  # the twist: the last strip edge joins top to bottom
    bot_j = np.where(j == 0, n, j)
    F = np.vstack([np.stack([i, bot_j, i + n], 1), np.stack([i + n, bot_j, top_j], 1)])
    with pytest.raises(InputError, match="not orientable|hole"):
        prepare_surface((V, F))


# ---------------------------------------------------------------- rims and caps
@pytest.mark.parametrize("name", list(OPEN) + list(CLOSED))
def test_surfaces_are_capped(name):
    s = prepare_surface(surf(name))
    assert s.was_open == (name in OPEN)
    assert len(s.caps) == {**OPEN, **CLOSED}[name]
    assert_closed_oriented(s.V, s.F)
    # outside oracle for "normal points out": libigl winding number just outside / inside each cap
    for c in s.caps:
        h = 0.2 * c.radius
        w = igl.winding_number(s.V, s.F, np.array([c.centre + h * c.normal, c.centre - h * c.normal]))
        assert w[0] == pytest.approx(0, abs=0.05) and w[1] == pytest.approx(1, abs=0.05)
        # planar: the rim and the cap vertices lie in the cap plane
        capv = np.unique(s.F[c.faces])
        dist = np.abs((s.V[capv] - c.centre) @ c.normal)
        assert dist.max() <= 1e-3 * c.radius
        r = np.linalg.norm(s.V[c.loop] - c.centre, axis=1)
        assert r.mean() == pytest.approx(c.radius)
        # cap faces are consistently oriented outward: their normals agree with c.normal
        n = np.cross(s.V[s.F[c.faces, 1]] - s.V[s.F[c.faces, 0]], s.V[s.F[c.faces, 2]] - s.V[s.F[c.faces, 0]])
        assert np.all(n @ c.normal > 0)
        # cap area equals the area enclosed by the rim (no overlap, no gap)
        P = s.V[c.loop]
        rim_area = 0.5 * np.linalg.norm(np.cross(P, np.roll(P, -1, axis=0)).sum(0))
        assert 0.5 * np.linalg.norm(n, axis=1).sum() == pytest.approx(rim_area, rel=1e-6)


def test_abdominal_rim_radii_match_readme():
    s = prepare_surface(surf("abdominal-aorta-open.stl"))
    np.testing.assert_allclose(sorted(c.radius for c in s.caps), [4.4, 4.4, 7.7], atol=0.1)


def test_carotid_metres_vs_millimetres():
    a = prepare_surface(surf("carotid-bifurcation-metres.stl"))
    b = prepare_surface(surf("carotid-bifurcation-metres.stl"), scale=1000.0)
    assert len(a.caps) == len(b.caps) == 3
    np.testing.assert_allclose(b.V, a.V * 1000.0, rtol=1e-12)
    np.testing.assert_array_equal(a.F, b.F)
    for ca, cb in zip(a.caps, b.caps):
        np.testing.assert_allclose(cb.centre, ca.centre * 1000, rtol=1e-9)
        np.testing.assert_allclose(cb.normal, ca.normal, atol=1e-9)
        assert cb.radius == pytest.approx(ca.radius * 1000, rel=1e-9)
    np.testing.assert_allclose(sorted(c.radius for c in b.caps), [1.3, 1.4, 2.5], atol=0.1)


def test_bad_scale():
    with pytest.raises(InputError, match="scale"):
        prepare_surface(surf("carotid-bifurcation-metres.stl"), scale=-1)


def test_capped_aorta_caps_match_open_version():
    """The vmtk capped aorta (rounded ends) gives the same three ends as the open one."""
    a = prepare_surface(surf("abdominal-aorta-open.stl"))
    b = prepare_surface(surf("abdominal-aorta-capped.stl"))
    for ca in a.caps:
        d = [np.linalg.norm(cb.centre - ca.centre) for cb in b.caps]
        cb = b.caps[int(np.argmin(d))]
        assert min(d) < 1.0 * ca.radius
        assert cb.radius == pytest.approx(ca.radius, rel=0.1)
        assert np.dot(ca.normal, cb.normal) > 0.7  # vmtk cut the open iliacs ~35 deg off our axis cut


def test_a_spike_on_a_rim_is_trimmed_before_capping():
    """An open tube whose rim has a spike: a wall triangle (a, p, b) with two rim edges lying in
    the rim's plane (as a plane cut leaves one). Capping it as it is would repeat the triangle in
    the cap; trimmed, the tube is capped and closed, and the spike's corner p is gone."""
    n, m = 24, 8
    V, F = tube(1.0, 4.0, n, m)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    # the spike below rim edge (0, 1) of the ring z = 0, in the plane z = 0, pointing outwards
    p = len(V)
    V = np.vstack([V, [[1.3 * np.cos(t[0] / 2 + t[1] / 2), 1.3 * np.sin(t[0] / 2 + t[1] / 2), 0.0]]])
    F = np.vstack([F, [[1, 0, p]]])
    assert (edge_table(F)[2] == 1).sum() == 2 * n + 1  # the spike adds one rim edge
    ps = prepare_surface((V, F))
    assert_closed_oriented(ps.V, ps.F)
    assert len(ps.caps) == 2
    assert not np.any(np.all(np.isclose(ps.V, V[p]), axis=1))  # p trimmed away with its triangle
    np.testing.assert_allclose([c.radius for c in ps.caps], 1.0, rtol=0.02)


@pytest.mark.parametrize("width", [2, 3])
def test_unique_rows_matches_numpy_unique(width):
    """The lexsort-based unique rows used for edge tables and duplicate triangles gives exactly
    what np.unique(axis=0) gives: rows, first occurrences, inverse, counts (many repeats)."""
    from vesselhex.surface.clean import unique_rows

    A = np.random.default_rng(width).integers(-5, 40, size=(30000, width))
    u, i, inv, c = np.unique(A, axis=0, return_index=True, return_inverse=True, return_counts=True)
    U, I, INV, C = unique_rows(A)
    np.testing.assert_array_equal(U, u)
    np.testing.assert_array_equal(I, i)
    np.testing.assert_array_equal(INV, inv.reshape(-1))
    np.testing.assert_array_equal(C, c)
    assert unique_rows(A[:0])[0].shape == (0, width)

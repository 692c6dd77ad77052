"""Mesh contraction and curve-skeleton extraction: generated tubes and the shared vessel surfaces.

Oracles: the analytic axis of a generated cylinder / Y-tube, VTK's vtkImplicitPolyDataDistance
(inside test and distance to the wall), graph theory (a genus-0 surface with k ends and only
bifurcations has k - 2 junctions), scipy's connected components (tree check).
"""
from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from tests.conftest import data_path
from vesselhex.errors import InputError, OptionError
from vesselhex.skeleton.contraction import contract, face_areas
from vesselhex.skeleton.extract import extract_skeleton, merge_duplicate_vertices


# ----------------------------------------------------------------------------- generated surfaces
def cylinder_mesh(radius=1.0, length=10.0, n_theta=32, n_cap=4):
    """Closed capped cylinder along +z from z=0 to z=length: structured wall, ringed flat caps."""
    h = 2 * np.pi * radius / n_theta
    n_z = max(2, int(round(length / h)))
    th = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    ring = np.column_stack([np.cos(th), np.sin(th)])
    V = [np.column_stack([np.tile(ring * radius, (n_z + 1, 1)), np.repeat(np.linspace(0, length, n_z + 1), n_theta)])]
    F = []
    j = np.arange(n_theta)
    for k in range(n_z):
        a, b = k * n_theta + j, k * n_theta + (j + 1) % n_theta
        F += [np.column_stack([a, b, b + n_theta]), np.column_stack([a, b + n_theta, a + n_theta])]
    nv = (n_z + 1) * n_theta
    for z, first in ((0.0, 0), (length, n_z * n_theta)):
        prev = first + j
        for q in range(1, n_cap):
            V.append(np.column_stack([ring * radius * (1 - q / n_cap), np.full(n_theta, z)]))
            cur = nv + j
            nv += n_theta
            tri = [np.column_stack([prev, np.roll(prev, -1), np.roll(cur, -1)]),
                   np.column_stack([prev, np.roll(cur, -1), cur])]
            F += [t[:, ::-1] if z == 0.0 else t for t in tri]  # normals -z at the bottom
            prev = cur
        V.append(np.array([[0.0, 0.0, z]]))
        tri = np.column_stack([prev, np.roll(prev, -1), np.full(n_theta, nv)])
        F.append(tri[:, ::-1] if z == 0.0 else tri)
        nv += 1
    return np.concatenate(V), np.concatenate(F).astype(np.int64)


def _capped_cylinder_sdf(X, a, b, r):
    """Exact-enough implicit of a flat-ended cylinder from a to b (negative inside)."""
    e = (b - a) / np.linalg.norm(b - a)
    t = (X - a) @ e
    radial = np.linalg.norm(X - a - t[:, None] * e, axis=1) - r
    axial = np.maximum(-t, t - np.linalg.norm(b - a))
    return np.maximum(radial, axial)


def y_tube(h=0.35):
    """Y-shaped closed tube by marching cubes (VTK) of a union of three flat-ended cylinders.

    Parent radius 2 along z from (0,0,-18) to the junction at the origin; daughters radius 1.5,
    length 16, at +-35 degrees in the x-z plane. Returns V, F, caps (centre, normal, radius, faces),
    and the three axis segments.
    """
    import pyvista as pv

    ang = np.radians(35.0)
    O = np.zeros(3)
    segs = [(np.array([0, 0, -18.0]), O, 2.0),
            (O, 16 * np.array([np.sin(ang), 0, np.cos(ang)]), 1.5),
            (O, 16 * np.array([-np.sin(ang), 0, np.cos(ang)]), 1.5)]
    lo, hi = np.array([-12.0, -3.0, -19.5]), np.array([12.0, 3.0, 15.0])
    dims = np.ceil((hi - lo) / h).astype(int) + 1
    grid = pv.ImageData(dimensions=dims, spacing=(h, h, h), origin=lo)
    X = np.asarray(grid.points)
    # interior ends are extended by a radius so the union has no notch at the junction
    f = np.minimum.reduce([
        _capped_cylinder_sdf(X, segs[0][0], segs[0][1] + [0, 0, 1.5], 2.0),
        _capped_cylinder_sdf(X, segs[1][0] - 1.0 * segs[1][1] / 16, segs[1][1], 1.5),
        _capped_cylinder_sdf(X, segs[2][0] - 1.0 * segs[2][1] / 16, segs[2][1], 1.5),
        np.linalg.norm(X, axis=1) - 2.0])
    grid.point_data["f"] = f
    surf = grid.contour([0.0], scalars="f").triangulate().clean()
    V = np.asarray(surf.points, dtype=np.float64)
    F = np.asarray(surf.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    V, F = merge_duplicate_vertices(V, F)
    if np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() < 0:
        F = F[:, ::-1].copy()  # outward
    caps = []
    fc = V[F].mean(axis=1)
    for (a, b, r), end, out in ((segs[0], segs[0][0], -1), (segs[1], segs[1][1], 1), (segs[2], segs[2][1], 1)):
        n = out * (b - a) / np.linalg.norm(b - a)
        # marching cubes bevels the rim: a cap triangle has its corners within a cell of the plane
        on_plane = np.all(np.abs((V[F] - end) @ n) < 0.5 * h, axis=1)
        faces = np.flatnonzero(on_plane & (np.linalg.norm(fc - end, axis=1) < 1.05 * r))
        caps.append(SimpleNamespace(centre=end, normal=n, radius=r, faces=faces))
    return V, F, caps, segs


# ----------------------------------------------------------------------------- oracles
def _vtk_distance(V, F, P):
    """Signed distance of points P to the triangle surface (V, F) with VTK (negative inside)."""
    import pyvista as pv
    import vtk

    poly = pv.PolyData(V, np.column_stack([np.full(len(F), 3), F]).ravel())
    imp = vtk.vtkImplicitPolyDataDistance()
    imp.SetInput(poly)
    return np.array([imp.EvaluateFunction(*p) for p in P])


def _point_segment_distance(P, a, b):
    e = b - a
    t = np.clip((P - a) @ e / (e @ e), 0, 1)
    return np.linalg.norm(P - a - t[:, None] * e, axis=1)


def check_skeleton(sk, V, F, caps=None, spacing=1.0, n_junctions=None, n_terminals=None, winding=False):
    """Assert the properties vessel meshing needs; returns the VTK signed distance of the points."""
    n = sk.n_points
    deg = sk.degree()
    # a tree: connected, n - 1 edges
    A = sp.coo_matrix((np.ones(len(sk.edges)), (sk.edges[:, 0], sk.edges[:, 1])), shape=(n, n))
    assert connected_components(A, directed=False)[0] == 1
    assert len(sk.edges) == n - 1
    assert np.all(deg >= 1) and deg.max() <= 3, "junctions must have degree exactly 3"
    if n_junctions is not None:
        assert len(sk.junctions()) == n_junctions
    if n_terminals is not None:
        assert len(sk.terminals()) == n_terminals
    cap_ids = np.zeros(0, dtype=np.int64)
    if caps:
        T = sk.terminals()
        scale = np.ptp(V, axis=0).max()
        cap_ids = []
        for c in caps:
            d = np.linalg.norm(sk.points[T] - np.asarray(c.centre), axis=1)
            assert d.min() < 1e-9 * scale, "every cap centre must be a terminal point"
            cap_ids.append(T[np.argmin(d)])
            assert sk.radii[cap_ids[-1]] == pytest.approx(c.radius)
        cap_ids = np.asarray(cap_ids)
    inner = np.setdiff1d(np.arange(n), cap_ids)
    sd = _vtk_distance(V, F, sk.points[inner])
    if winding:  # self-intersecting surface: the nearest face's side is no inside test there
        import igl

        inside = igl.winding_number(V, F, sk.points[inner]) > 0.5
    else:
        inside = sd < 0
    assert np.all(inside), f"{np.sum(~inside)} skeleton points outside the surface"
    # radius = distance to the wall (cap triangles excluded)
    if caps:
        wall = np.ones(len(F), dtype=bool)
        wall[np.concatenate([np.asarray(c.faces, dtype=np.int64) for c in caps])] = False
        dw = np.abs(_vtk_distance(V, F[wall], sk.points[inner]))
    else:
        dw = np.abs(sd)
    rel = np.abs(sk.radii[inner] - dw) / dw
    assert rel.max() < 0.2, f"radius off the wall distance by {rel.max():.0%}"
    # consecutive spacing within [0.5, 2] x spacing x local radius
    a, b = sk.edges[:, 0], sk.edges[:, 1]
    length = np.linalg.norm(sk.points[a] - sk.points[b], axis=1)
    local = spacing * 0.5 * (sk.radii[a] + sk.radii[b])
    ratio = length / local
    assert ratio.min() >= 0.5 and ratio.max() <= 2.0, f"spacing ratio in [{ratio.min():.2f}, {ratio.max():.2f}]"
    return sd


def _quiet_extract(*args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return extract_skeleton(*args, **kw)


# ----------------------------------------------------------------------------- contraction
def test_contract_cylinder_reaches_axis():
    V, F = cylinder_mesh(radius=1.0, length=10.0)
    Vc, info = contract(V, F)
    assert info["area_ratio"] < 1e-6 and info["converged"]
    assert face_areas(Vc, F).sum() < 1e-6 * face_areas(V, F).sum()
    r = np.linalg.norm(Vc[:, :2], axis=1)
    assert r.mean() < 0.05 * 1.0
    # contraction shrinks length only near the caps (about a radius)
    assert Vc[:, 2].min() > 0 and Vc[:, 2].max() < 10 and np.ptp(Vc[:, 2]) > 8


def test_contract_is_unit_independent():
    V, F = cylinder_mesh(radius=1.0, length=6.0, n_theta=24)
    Vc1, i1 = contract(V, F, max_iter=6)
    Vc2, i2 = contract(V * 1e-3, F, max_iter=6)
    assert i1["iterations"] == i2["iterations"]
    np.testing.assert_allclose(Vc2 * 1e3, Vc1, atol=1e-6)


def test_contract_rejects_bad_input():
    V, F = cylinder_mesh()
    with pytest.raises(InputError):
        contract(V[:, :2], F)
    with pytest.raises(InputError):
        contract(V, F + len(V))
    Vn = V.copy()
    Vn[0, 0] = np.nan
    with pytest.raises(InputError):
        contract(Vn, F)


# ----------------------------------------------------------------------------- extraction, generated
def test_extract_cylinder_without_caps():
    R = 1.0
    V, F = cylinder_mesh(radius=R, length=10.0)
    sk = _quiet_extract(V, F, spacing=1.0)
    check_skeleton(sk, V, F, spacing=1.0, n_junctions=0, n_terminals=2)
    assert np.linalg.norm(sk.points[:, :2], axis=1).max() < 0.05 * R
    assert np.ptp(sk.points[:, 2]) > 8.0
    interior = (sk.points[:, 2] > 2) & (sk.points[:, 2] < 8)
    np.testing.assert_allclose(sk.radii[interior], R, rtol=0.02)


@pytest.mark.parametrize("spacing,max_tri", [(0.7, 25_000), (1.5, 25_000), (1.0, 3_000)])
def test_extract_y_tube_with_caps(spacing, max_tri):
    V, F, caps, segs = y_tube()
    assert len(F) > 3_000  # the last case contracts a decimated copy
    sk, info = _quiet_extract(V, F, caps=caps, spacing=spacing, max_triangles=max_tri, return_info=True)
    assert info["n_triangles_contracted"] == min(len(F), max_tri)
    check_skeleton(sk, V, F, caps=caps, spacing=spacing, n_junctions=1, n_terminals=3)
    # points follow the true axes (off by < 25% of the local radius away from the junction)
    d = np.min([_point_segment_distance(sk.points, a, b) for a, b, _ in segs], axis=0)
    far = np.linalg.norm(sk.points, axis=1) > 5.0  # 2.5 parent radii: the crotch bends the axis
    assert np.all(d[far] < 0.25 * sk.radii[far])
    # the junction lies near the true branch point
    j = sk.junctions()[0]
    assert np.linalg.norm(sk.points[j]) < 2.5  # 1.25 parent radii


def test_extract_options_and_open_surface():
    V, F = cylinder_mesh()
    with pytest.raises(OptionError):
        extract_skeleton(V, F, spacing=0.0)
    with pytest.raises(InputError, match="not closed"):
        extract_skeleton(V, F[:-5])


# ----------------------------------------------------------------------------- shared vessel surfaces
def _read_stl(name):
    import meshio

    m = meshio.read(data_path("surfaces", name))
    tri = np.concatenate([c.data for c in m.cells if c.type == "triangle"])
    return merge_duplicate_vertices(m.points, tri)


@pytest.mark.parametrize("name,n_j,n_t", [("abdominal-aorta-capped.stl", 1, 3),
                                          ("aorta-segment-closed.stl", 0, 2)])
def test_closed_surfaces_without_caps(name, n_j, n_t):
    V, F = _read_stl(name)
    sk = _quiet_extract(V, F, max_triangles=12_000)  # the segment (24k) goes through decimation
    # VMTK's capped aorta is stored inward-oriented: the oracle needs outward faces
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum()
    check_skeleton(sk, V, F if vol > 0 else F[:, ::-1], n_junctions=n_j, n_terminals=n_t)


def _prepared(name):
    data_path("surfaces", name)
    prep = pytest.importorskip("vesselhex.surface")
    return prep.prepare_surface(data_path("surfaces", name))


# coronary phantom: 7 open ends (1 inlet, 6 outlets). Rendered off-screen (pyvista) from two
# sides, the surface shows 5 side branches leaving the tree, all simple bifurcations; the capped
# surface is genus 0 (checked below), so a tree with 7 ends and only bifurcations has 7 - 2 = 5.
# Its branches are tubes pushed into their parents (internal walls at the joins, seen in close-up
# renders): near them the nearest face's side is not an inside test, the winding number is.
@pytest.mark.parametrize("name,n_j,n_t", [("abdominal-aorta-open.stl", 1, 3),
                                          ("carotid-bifurcation-metres.stl", 1, 3),
                                          ("coronary-phantom.stl", 5, 7),
                                          ("aorta-segment-closed.stl", 0, 2)])
def test_prepared_surfaces_with_caps(name, n_j, n_t):
    ps = _prepared(name)
    e = np.unique(np.sort(np.concatenate([ps.F[:, [0, 1]], ps.F[:, [1, 2]], ps.F[:, [2, 0]]]), axis=1), axis=0)
    assert len(ps.V) - len(e) + len(ps.F) == 2, "capped surface must be genus 0"
    assert len(ps.caps) == n_t
    sk = _quiet_extract(ps.V, ps.F, caps=ps.caps, max_triangles=12_000)
    check_skeleton(sk, ps.V, ps.F, caps=ps.caps, n_junctions=n_j, n_terminals=n_t,
                   winding=name.startswith("coronary"))
    assert set(sk.names.values()) == {f"cap_{i}" for i in range(n_t)}

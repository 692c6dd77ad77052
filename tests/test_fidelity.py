"""fidelity.wall_fidelity against exact geometry: a tube meshed from its own triangulation, then
measured against that surface widened by a known factor, or with a bump of known height; the mesh
volume against gmsh's Gauss integration and against pi R^2 L; the coronary phantom's missed
fin against an independent thickness (igl's signed distance along the normal)."""
from __future__ import annotations

import warnings

import igl
import meshio
import numpy as np
import pytest

from conftest import data_path
from meshfactory import tube as cylinder
from vesselhex.blocks.build import BlockOptions
from vesselhex.fidelity import describe, far_message, local_radius, mesh_volume, wall_fidelity
from vesselhex.io.msh import write_msh
from vesselhex.skeleton.graph import Skeleton
from vesselhex.surface import prepare_surface
from vesselhex.surface_pipeline import mesh_surface_file

R, L, N_AROUND, N_ALONG = 1.0, 8.0, 128, 65


def closed_tube(tmp_path):
    """A closed, outward triangulated cylinder (radius R, length L, fan caps) as an STL file."""
    V, F = cylinder(R, L, N_AROUND, N_ALONG, capped=True)
    path = tmp_path / "tube.stl"
    meshio.write_points_cells(str(path), V, [("triangle", F)])
    return path


def axis() -> Skeleton:
    """The tube's exact skeleton: its axis, radius R (distances are then in units of R)."""
    return Skeleton(points=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, L]]), radii=np.array([R, R]),
                    edges=np.array([[0, 1]]), names={})


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    path = closed_tube(tmp_path_factory.mktemp("fidelity"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mesh_surface_file(path, order=2, n_el=2)
    return r, prepare_surface(path)


def test_a_mesh_on_its_own_surface_is_faithful(tube):
    r, ps = tube
    fid = r.report["fidelity"]
    assert fid["nodes_to_surface_max"] <= 1e-6
    # the mesh wall is measured as flat triangles through its nodes: at p = 2, n_el = 2 there are
    # 8 x 2 x 2 = 32 node intervals around, whose sagitta is 1 - cos(pi / 32) = 4.8e-3 R
    assert fid["surface_to_wall"]["max"] <= 1 - np.cos(np.pi / 32) + 1e-3
    assert fid["surface_to_wall"]["n_over"] == 0 and fid["far"] == []
    assert far_message(fid) is None
    assert abs(fid["volume_ratio"] - 1) <= 2e-3
    assert "volume" in describe(fid)


def test_a_widened_surface_is_missed_by_the_widening(tube):
    """The same mesh against the surface scaled radially by 1.05: every distance is 0.05 R."""
    r, ps = tube
    V = ps.V.copy()
    V[:, :2] *= 1.05
    fid = wall_fidelity(r.mesh, V, ps.F, ps.wall_faces, axis(), n_samples=4000)
    s = fid["surface_to_wall"]
    # 0.05 R, plus up to the sagitta of the flat triangles the mesh wall is measured by (above),
    # less up to the input 128-gon's own, 3e-4 R
    sag = 1 - np.cos(np.pi / 32)
    for q in (s["median"], s["max"], fid["nodes_to_surface_max"]):
        assert 0.05 - 1e-3 <= q <= 0.05 + sag + 1e-3, q
    assert s["n_over"] == 0  # 0.05 < tol 0.1
    assert abs(fid["volume_ratio"] - 1 / 1.05**2) <= 2e-3


def test_a_bump_the_mesh_does_not_follow_is_found_where_it_is(tube):
    """A smooth outward bump of height 0.3 R on the input wall, 0.8 R wide: one far place, at the bump."""
    r, ps = tube
    V = ps.V.copy()
    P = np.array([R, 0.0, 0.4 * L])
    wall_v = np.unique(ps.F[ps.wall_faces])
    d = np.linalg.norm(V[wall_v] - P, axis=1)
    h = 0.3 * R * np.clip(1 - (d / (0.8 * R)) ** 2, 0, None) ** 2
    radial = V[wall_v].copy()
    radial[:, 2] = 0
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    V[wall_v] += h[:, None] * radial
    fid = wall_fidelity(r.mesh, V, ps.F, ps.wall_faces, axis(), n_samples=40000)
    assert len(fid["far"]) == 1
    c = fid["far"][0]
    assert np.linalg.norm(np.array(c["centre"]) - np.array([1.3 * R, 0.0, 0.4 * L])) <= 0.15 * R  # the bump's top
    assert 0.25 <= c["max"] <= 0.31
    assert c["samples"] == fid["surface_to_wall"]["n_over"] > 0
    msg = far_message(fid)
    assert msg is not None and "1 place" in msg


def test_mesh_volume_equals_gmsh_gauss_integration(tube, gmsh_api, tmp_path):
    r, _ = tube
    path = tmp_path / "tube.msh"
    write_msh(path, r.mesh)
    gmsh_api.clear()
    gmsh_api.open(str(path))
    (t,), _, _ = gmsh_api.model.mesh.getElements(3)
    lc, w = gmsh_api.model.mesh.getIntegrationPoints(int(t), "Gauss9")
    det = np.asarray(gmsh_api.model.mesh.getJacobians(int(t), lc)[1]).reshape(-1, len(w))
    v_gmsh = float((det @ np.asarray(w)).sum())
    assert abs(mesh_volume(r.mesh) / v_gmsh - 1) <= 1e-10
    assert abs(mesh_volume(r.mesh) / (np.pi * R**2 * L) - 1) <= 2e-3


def test_the_coronary_fin_is_reported_with_its_thickness():
    """A miss at a fin finer than the blocks: the coronary phantom's knife-edge lip (0.085 r
    thick) meshed with the half-tube junction (attach=0; the default flared attachment follows
    it), wall nodes left where they were projected (capture=False): reported as a far place, its
    thickness equal to igl's signed distance along the normal."""
    path = data_path("surfaces", "coronary-phantom.stl")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        r = mesh_surface_file(path, order=1, n_el=2, block_options=BlockOptions(attach=0.0), capture=False)
    fid = r.report["fidelity"]
    assert fid["surface_to_wall"]["n_over"] > 0
    worst = fid["far"][0]
    assert any("misses the input surface" in str(x.message) for x in w)
    # independent thickness: igl's signed distance to the capped surface along the outward normal
    ps = prepare_surface(path)
    x = np.array(worst["thickness_at"])  # the place's worst sample inside a triangle
    _, f, _ = igl.point_mesh_squared_distance(x[None], ps.V, ps.F)
    a, b, c = ps.V[ps.F[f[0]]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    rr = float(local_radius(r.skeleton, x[None])[0])
    t = np.linspace(1e-4, 2.0, 20001) * rr
    sd = igl.signed_distance(x + t[:, None] * n, ps.V, ps.F)[0]
    back_inside = np.flatnonzero(sd < 0)
    assert len(back_inside), "the solid at the fin should be thin"
    th = t[back_inside[0]] / rr
    assert worst["thickness"] is not None
    assert abs(worst["thickness"] - th) <= 2e-3, (worst["thickness"], th)
    assert worst["thickness"] < 0.15  # the lip, not some other place

"""Quality measures against VTK (Verdict) and gmsh Jacobians."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from meshfactory import structured_hex_mesh
from vesselhex import quality as Q
from vesselhex.errors import InputError, OptionError
from vesselhex.io import ordering as o
from vesselhex.io.msh import write_msh
from vesselhex.io.readers import read_hex_mesh
from oracles import vtk_scaled_jacobian

CUBE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                 [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)




@pytest.mark.parametrize("noise", [0.05, 0.2, 0.5])
def test_verdict_equals_vtk_random(noise):
    rng = np.random.default_rng(7)
    P = (CUBE[None] * rng.uniform(0.2, 3.0, (1500, 1, 3))
         + noise * rng.standard_normal((1500, 8, 3))).reshape(-1, 3)
    h = np.arange(len(P)).reshape(-1, 8)
    ours = Q.scaled_jacobian_linear(P, h)
    np.testing.assert_allclose(ours, vtk_scaled_jacobian(P, h), rtol=0, atol=1e-9)
    if noise >= 0.5:
        assert (ours < 0).any()  # distorted set contains inverted elements


def test_verdict_cube_and_inverted():
    h = np.arange(8)[None]
    assert Q.scaled_jacobian_linear(CUBE, h)[0] == pytest.approx(1.0)
    assert Q.scaled_jacobian_linear(CUBE[[4, 5, 6, 7, 0, 1, 2, 3]], h)[0] == pytest.approx(-1.0)
    with pytest.raises(InputError):
        Q.scaled_jacobian_linear(CUBE, np.arange(6)[None])


@pytest.mark.parametrize("ref,smin,smed", [(1, 0.31, 0.84), (8, 0.11, 0.96)])
def test_synthaorta_verdict(ref, smin, smed):
    m = read_hex_mesh(data_path("synthaorta", "reference_meshes", "MeshNodes_1.bin"), ref=ref)
    sj = Q.scaled_jacobian(m)
    s = Q.summarize(sj)
    assert round(s["min"], 2) == smin and round(s["median"], 2) == smed and s["n_invalid"] == 0
    hex8 = m.cells[:, o.tensor_to_vtk_hex(1)]
    np.testing.assert_allclose(sj, vtk_scaled_jacobian(m.points, hex8), atol=1e-9)




@pytest.mark.parametrize("p", [1, 2, 3, 4])
def test_high_order_against_gmsh_jacobians(gmsh_api, tmp_path, p):
    m = structured_hex_mesh(3, p, warp=0.6, bend=0.4)
    m.points[:, 1] += 0.2 * np.sin(3 * m.points[:, 0]) * m.points[:, 2]
    write_msh(tmp_path / "q.msh", m, binary=True)
    gmsh_api.clear()
    gmsh_api.open(str(tmp_path / "q.msh"))
    t = o.GMSH_HEX_TYPES[p]
    local = gmsh_api.model.mesh.getElementProperties(t)[4]  # the element's own nodes
    jac, det, _ = gmsh_api.model.mesh.getJacobians(t, local)
    J = jac.reshape(m.n_cells, -1, 3, 3)  # rows: d x / d u, d x / d v, d x / d w
    det = det.reshape(m.n_cells, -1)
    sj_ref = (np.linalg.det(J) / np.prod(np.linalg.norm(J, axis=3), axis=2)).min(axis=1)
    sj, dmin, dmax = Q.jacobian_extremes(m)
    np.testing.assert_allclose(sj, sj_ref, atol=1e-9)
    np.testing.assert_allclose(dmin, det.min(axis=1), atol=1e-9 * np.abs(det).max())
    np.testing.assert_allclose(Q.jacobian_ratio(m), det.min(1) / det.max(1), atol=1e-9)
    np.testing.assert_allclose(Q.min_det_jacobian(m), det.min(1), atol=1e-9 * np.abs(det).max())
    if p >= 2:
        np.testing.assert_allclose(Q.scaled_jacobian(m), sj_ref, atol=1e-9)
    # Gauss samples: compare with gmsh at its Gauss points
    xg = np.polynomial.legendre.leggauss(p + 1)[0]
    G = np.stack(np.meshgrid(xg, xg, xg, indexing="ij")[::-1], -1).reshape(-1, 3)
    jac, det, _ = gmsh_api.model.mesh.getJacobians(t, G.ravel())
    J = jac.reshape(m.n_cells, -1, 3, 3)
    sj_g = (np.linalg.det(J) / np.prod(np.linalg.norm(J, axis=3), axis=2)).min(axis=1)
    np.testing.assert_allclose(Q.jacobian_extremes(m, "gauss")[0], sj_g, atol=1e-9)


def test_inverted_high_order_element():
    m = structured_hex_mesh(2, 3, warp=0.2)
    m.cells[3] = m.cells[3].reshape(4, 4, 4)[::-1].ravel()  # mirrored in zeta
    sj = Q.scaled_jacobian(m)
    assert sj[3] < 0 and np.delete(sj, 3).min() > 0
    assert Q.jacobian_ratio(m)[3] < 0
    assert Q.quality_report(m)["scaled_jacobian"]["n_invalid"] == 1


def test_chunking_consistent(monkeypatch):
    m = structured_hex_mesh(4, 2, warp=0.5)
    full = Q.jacobian_extremes(m)  # compiled kernel
    monkeypatch.setattr(Q, "CHUNK", 5)
    monkeypatch.setattr(Q, "USE_NUMBA", False)  # chunked numpy sum factorisation
    for a, b in zip(full, Q.jacobian_extremes(m)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_linear_kernel_equals_the_numpy_reference(monkeypatch):
    """The compiled Verdict scaled Jacobian of linear hexes against the chunked numpy one, on
    warped, inverted and degenerate elements."""
    m = structured_hex_mesh(4, 1, warp=0.6)
    H = m.cells[:, o.tensor_to_vtk_hex(1)].copy()
    H[2] = H[2][[4, 5, 6, 7, 0, 1, 2, 3]]  # inverted
    H[5, 1] = H[5, 0]  # a collapsed edge
    fast = Q.scaled_jacobian_linear(m.points, H)
    monkeypatch.setattr(Q, "USE_NUMBA", False)
    ref = Q.scaled_jacobian_linear(m.points, H)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-13)
    assert fast[2] < 0 and fast[5] == ref[5]


def test_summarize_histogram_report():
    v = np.array([-0.5, 0.0, 0.3, 0.55, 0.9, 1.0, 1.0 + 1e-15, np.nan])
    s = Q.summarize(v[:-1])
    assert s["n"] == 7 and s["n_invalid"] == 2 and s["min"] == -0.5
    assert s["median"] == pytest.approx(0.55)
    edges, counts = Q.histogram(v)
    assert counts.sum() == v.size and edges[0] == -1 and edges[-1] == 1
    assert np.all(np.diff(edges)[np.searchsorted(edges, 0.5):] <= 0.05 + 1e-12)
    assert counts[-1] == 2  # 1.0 and 1 + 1e-15 (clipped) in [0.95, 1]
    assert counts[0] == 2  # -0.5 and NaN in the invalid bin [-1, 0)
    rep = Q.quality_report(structured_hex_mesh(3, 2, warp=0.5))
    assert rep["n_cells"] == 27 and rep["scaled_jacobian"]["n_invalid"] == 0
    assert sum(rep["histogram"]["counts"]) == 27
    assert 0 < rep["jacobian_ratio"]["min"] <= rep["jacobian_ratio"]["max"] <= 1
    with pytest.raises(OptionError):
        Q.scaled_jacobian(structured_hex_mesh(1, 2), samples="everywhere")

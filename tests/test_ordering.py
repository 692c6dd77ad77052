"""Node-order permutations against gmsh's and VTK's own reference nodes."""
from __future__ import annotations

import numpy as np
import pytest

from vesselhex.errors import OptionError
from vesselhex.io import ordering as o


@pytest.mark.parametrize("p", range(1, 10))
def test_gmsh_hex_matches_reference_nodes(gmsh_api, p):
    name, dim, order, nn, ref, _ = gmsh_api.model.mesh.getElementProperties(o.GMSH_HEX_TYPES[p])
    assert (dim, order, nn) == (3, p, (p + 1) ** 3)
    ref = np.asarray(ref).reshape(-1, 3)
    mine = 2.0 * o.tensor_reference_coords(p)[o.tensor_to_gmsh_hex(p)] - 1.0  # gmsh: [-1, 1]^3
    np.testing.assert_allclose(mine, ref, atol=1e-12)


@pytest.mark.parametrize("p", range(1, 11))
def test_gmsh_quad_matches_reference_nodes(gmsh_api, p):
    name, dim, order, nn, ref, _ = gmsh_api.model.mesh.getElementProperties(o.GMSH_QUAD_TYPES[p])
    assert (dim, order, nn) == (2, p, (p + 1) ** 2)
    ref = np.asarray(ref).reshape(-1, 2)
    mine = 2.0 * o.tensor_reference_coords(p, 2)[o.tensor_to_gmsh_quad(p)] - 1.0
    np.testing.assert_allclose(mine, ref, atol=1e-12)


def _vtk_pcoords(cls, n: int, dim: int) -> np.ndarray:
    cell = cls()
    cell.GetPointIds().SetNumberOfIds(n)
    cell.GetPoints().SetNumberOfPoints(n)
    for m in range(n):
        cell.GetPointIds().SetId(m, m)
        cell.GetPoints().SetPoint(m, 0.0, 0.0, 0.0)
    cell.SetUniformOrderFromNumPoints(n)
    cell.Initialize()
    ptr = cell.GetParametricCoords()
    return np.array([ptr[m] for m in range(3 * n)]).reshape(-1, 3)[:, :dim]


@pytest.mark.parametrize("p", range(1, 8))
def test_vtk_hex_matches_vtk(p):
    vtk = pytest.importorskip("vtk")
    perm = o.tensor_to_vtk_hex(p)
    ijk = np.rint(o.tensor_reference_coords(p)[perm] * p).astype(int)
    idx = [vtk.vtkLagrangeHexahedron.PointIndexFromIJK(int(i), int(j), int(k), [p, p, p])
           for i, j, k in ijk]
    assert idx == list(range(len(perm)))
    pc = _vtk_pcoords(vtk.vtkLagrangeHexahedron, (p + 1) ** 3, 3)
    np.testing.assert_allclose(o.tensor_reference_coords(p)[perm], pc, atol=1e-12)


@pytest.mark.parametrize("p", range(1, 8))
def test_vtk_quad_matches_vtk(p):
    vtk = pytest.importorskip("vtk")
    perm = o.tensor_to_vtk_quad(p)
    ij = np.rint(o.tensor_reference_coords(p, 2)[perm] * p).astype(int)
    idx = [vtk.vtkLagrangeQuadrilateral.PointIndexFromIJK(int(i), int(j), [p, p]) for i, j in ij]
    assert idx == list(range(len(perm)))
    pc = _vtk_pcoords(vtk.vtkLagrangeQuadrilateral, (p + 1) ** 2, 2)
    np.testing.assert_allclose(o.tensor_reference_coords(p, 2)[perm], pc, atol=1e-12)


def test_inverse_and_tensor_coords():
    p = 3
    perm = o.tensor_to_gmsh_hex(p)
    inv = o.inverse(perm)
    assert np.array_equal(perm[inv], np.arange(64))
    x = o.tensor_reference_coords(p)
    # first coordinate fastest: node 1 is (1/p, 0, 0), node p+1 is (0, 1/p, 0)
    np.testing.assert_allclose(x[1], [1 / 3, 0, 0])
    np.testing.assert_allclose(x[4], [0, 1 / 3, 0])
    np.testing.assert_allclose(x[16], [0, 0, 1 / 3])


def test_bad_order():
    with pytest.raises(OptionError):
        o.tensor_to_gmsh_hex(10)
    with pytest.raises(OptionError):
        o.tensor_to_vtk_hex(0)

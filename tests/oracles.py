"""Outside oracles shared by the tests: VTK's Verdict quality on the same hexahedra, gmsh's
minDetJac (Bezier bounds of det J) on a written .msh."""
from __future__ import annotations

import numpy as np
import pytest


def vtk_scaled_jacobian(points: np.ndarray, hex8: np.ndarray) -> np.ndarray:
    """(ne,) scaled Jacobian of linear hexes (VTK corner order) from vtkMeshQuality."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy

    ug = vtk.vtkUnstructuredGrid()
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    ug.SetPoints(pts)
    ca = vtk.vtkCellArray()
    off = np.arange(0, 8 * len(hex8) + 1, 8, dtype=np.int64)
    ca.SetData(numpy_to_vtkIdTypeArray(off, deep=True),
               numpy_to_vtkIdTypeArray(np.ascontiguousarray(hex8, dtype=np.int64).ravel(), deep=True))
    ug.SetCells(vtk.VTK_HEXAHEDRON, ca)
    f = vtk.vtkMeshQuality()
    f.SetInputData(ug)
    f.SetHexQualityMeasureToScaledJacobian()
    f.Update()
    return vtk_to_numpy(f.GetOutput().GetCellData().GetArray("Quality")).copy()


def gmsh_min_det_jac(api, mesh, path) -> np.ndarray:
    """gmsh's minDetJac (Bezier bounds with adaptive subdivision) of every hexahedron of `mesh`,
    written to `path` (binary .msh) and read back by gmsh, in element-tag order."""
    from vesselhex.io.msh import write_msh

    write_msh(path, mesh, binary=True)
    api.clear()
    api.open(str(path))
    types, _, _ = api.model.mesh.getElements(3)
    assert len(types) == 1, f"expected one hexahedron type, gmsh found {list(types)}"
    tags = np.sort(np.asarray(api.model.mesh.getElementsByType(int(types[0]))[0], dtype=np.int64))
    assert tags.size == mesh.n_cells
    return np.asarray(api.model.mesh.getElementQualities(tags, "minDetJac"))

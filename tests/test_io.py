"""Writers and readers checked by gmsh, meshio and VTK."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from meshfactory import structured_hex_mesh
from vesselhex.errors import InputError, OptionError
from vesselhex.io import ordering as o
from vesselhex.io.msh import format_ints, write_msh
from vesselhex.io.readers import boundary_faces, read_hex_mesh
from vesselhex.io.vtu import write_vtu
from vesselhex.quality import scaled_jacobian

VARIANTS = [("4.1", False), ("4.1", True), ("2.2", False), ("2.2", True)]


def _curved(n: int, p: int):
    m = structured_hex_mesh(n, p, warp=0.4, bend=0.2)
    # a volume-changing curved boundary, so the volume is not trivially 1
    m.points[:, 1] += 0.3 * np.sin(2 * m.points[:, 0]) * m.points[:, 1]
    return m


def test_format_ints_roundtrip():
    a = np.random.default_rng(1).integers(0, 10**12, size=(300, 7))
    a[0, :] = [0, 9, 10, 99, 100, 999, 1000]
    back = np.array([list(map(int, r.split())) for r in format_ints(a).decode().splitlines()])
    assert np.array_equal(back, a)


@pytest.mark.parametrize("p", [1, 2, 3, 4])
@pytest.mark.parametrize("version,binary", VARIANTS)
def test_gmsh_opens_msh(gmsh_api, tmp_path, p, version, binary):
    m = structured_hex_mesh(2, p, warp=0.5, bend=0.3, n_regions=2)
    f = tmp_path / "m.msh"
    write_msh(f, m, version=version, binary=binary)
    gmsh_api.clear()
    gmsh_api.open(str(f))
    tags, coords, _ = gmsh_api.model.mesh.getNodes()
    assert tags.size == m.n_points
    srt = np.argsort(tags)
    np.testing.assert_array_equal(coords.reshape(-1, 3)[srt], m.points)  # bit exact, also ASCII
    types, etags, _ = gmsh_api.model.mesh.getElements()
    counts = dict(zip(map(int, types), map(len, etags)))
    assert counts == {o.GMSH_HEX_TYPES[p]: m.n_cells, o.GMSH_QUAD_TYPES[p]: m.bfaces.shape[0]}
    groups = {(d, gmsh_api.model.getPhysicalName(d, t)) for d, t in gmsh_api.model.getPhysicalGroups()}
    assert groups == {(3, "lumen_0"), (3, "lumen_1"), (2, "wall"), (2, "inlet"), (2, "outlet_1")}
    for name, tag in (("inlet", 2), ("wall", 1)):
        ents = gmsh_api.model.getEntitiesForPhysicalGroup(2, tag)
        nq = sum(len(gmsh_api.model.mesh.getElementsByType(o.GMSH_QUAD_TYPES[p], e)[0]) for e in ents)
        assert nq == np.count_nonzero(m.bface_tag == tag)
    hexes = etags[list(types).index(o.GMSH_HEX_TYPES[p])]
    q = gmsh_api.model.mesh.getElementQualities(hexes, "minDetJac")
    assert q.min() > 0


@pytest.mark.parametrize("version,binary", VARIANTS)
def test_inverted_element_detected_by_gmsh(gmsh_api, tmp_path, version, binary):
    m = structured_hex_mesh(2, 2, warp=0.2)
    # mirror one element's nodes through its centre plane x: inverted orientation
    m.cells[0] = m.cells[0].reshape(3, 3, 3)[:, :, ::-1].ravel()
    f = tmp_path / "inv.msh"
    write_msh(f, m, version=version, binary=binary)
    gmsh_api.clear()
    gmsh_api.open(str(f))
    _, etags, _ = gmsh_api.model.mesh.getElements(3)
    q = gmsh_api.model.mesh.getElementQualities(etags[0], "minDetJac")
    assert q[0] < 0 and q[1:].min() > 0
    assert scaled_jacobian(m)[0] < 0


@pytest.mark.parametrize("version", ["4.1", "2.2"])
def test_meshio_reads_msh(tmp_path, version):
    meshio = pytest.importorskip("meshio")
    m = structured_hex_mesh(2, 3, warp=0.3, n_regions=2)
    f = tmp_path / "m.msh"
    write_msh(f, m, version=version, binary=True)
    mm = meshio.read(f, file_format="gmsh")
    cells = {}
    for c in mm.cells:  # meshio keeps one block per entity
        cells[c.type] = np.concatenate([cells[c.type], c.data]) if c.type in cells else c.data
    assert cells["hexahedron64"].shape == (m.n_cells, 64)
    assert cells["quad16"].shape == (m.bfaces.shape[0], 16)
    perm = o.tensor_to_gmsh_hex(3)
    by_region = np.argsort(m.regions(), kind="stable")  # the writer groups cells by region
    np.testing.assert_array_equal(cells["hexahedron64"], m.cells[by_region][:, perm])
    names = {"lumen_0", "lumen_1", "wall", "inlet", "outlet_1"}
    if version == "4.1":
        assert names <= set(mm.cell_sets)
        assert sum(len(v) for v in mm.cell_sets["lumen_1"]) == np.count_nonzero(m.regions() == 1)
    else:  # meshio gives 2.2 groups as field_data + gmsh:physical
        assert names <= set(mm.field_data)
        phys = np.concatenate([d for d, c in zip(mm.cell_data["gmsh:physical"], mm.cells)
                               if c.type == "hexahedron64"])
        assert np.count_nonzero(phys == mm.field_data["lumen_1"][0]) == np.count_nonzero(m.regions() == 1)
    np.testing.assert_allclose(mm.points, m.points)


def test_bad_options(tmp_path):
    m = structured_hex_mesh(1, 1)
    with pytest.raises(OptionError):
        write_msh(tmp_path / "x.msh", m, version="3.0")
    assert not list(tmp_path.iterdir())


def test_atomic_on_failure(tmp_path):
    m = structured_hex_mesh(2, 2)
    m.bface_tag[:] = 0  # invalid physical tag: fails before/while writing
    with pytest.raises(OptionError):
        write_msh(tmp_path / "x.msh", m)
    bad = structured_hex_mesh(2, 2)
    with pytest.raises(OptionError):
        write_vtu(tmp_path / "x.vtu", bad, {"q": np.zeros(3)})
    assert not list(tmp_path.iterdir())


# ---------------------------------------------------------------- VTU
def _vtk_read(path):
    vtk = pytest.importorskip("vtk")
    r = vtk.vtkXMLUnstructuredGridReader()
    r.SetFileName(str(path))
    r.Update()
    return r.GetOutput()


def _vtk_volume(ug, p: int) -> float:
    """Volume by Gauss quadrature with VTK's own cell shape-function derivatives."""
    from vtk.util.numpy_support import vtk_to_numpy
    xg, wg = np.polynomial.legendre.leggauss(3 * p // 2 + 1)
    xg, wg = (xg + 1) / 2, wg / 2
    X = np.stack(np.meshgrid(xg, xg, xg, indexing="ij"), -1).reshape(-1, 3)
    W = np.einsum("i,j,k->ijk", wg, wg, wg).ravel()
    vol = 0.0
    for c in range(ug.GetNumberOfCells()):
        cell = ug.GetCell(c)
        P = vtk_to_numpy(cell.GetPoints().GetData())
        nn = P.shape[0]
        d = [0.0] * (3 * nn)
        for x, w in zip(X, W):
            cell.InterpolateDerivs(list(x), d)
            # vtkHexahedron lays derivatives out (3, nn); Lagrange cells (nn, 3)
            D = np.reshape(d, (3, nn)) if nn == 8 else np.reshape(d, (nn, 3)).T
            vol += w * np.linalg.det(D @ P)
    return vol


def _gmsh_volume(gmsh_api, path, p: int, ne: int) -> float:
    gmsh_api.clear()
    gmsh_api.open(str(path))
    t = o.GMSH_HEX_TYPES[p]
    loc, w = gmsh_api.model.mesh.getIntegrationPoints(t, f"Gauss{3 * p}")
    _, det, _ = gmsh_api.model.mesh.getJacobians(t, loc)
    return float((det.reshape(ne, -1) @ w).sum())


@pytest.mark.parametrize("p", [1, 2, 3])
def test_vtu_volume_matches_gmsh(gmsh_api, tmp_path, p):
    m = _curved(2, p)
    sj = scaled_jacobian(m)
    write_vtu(tmp_path / "m.vtu", m, {"scaled_jacobian": sj})
    write_msh(tmp_path / "m.msh", m, binary=True)
    ug = _vtk_read(tmp_path / "m.vtu")
    assert ug.GetNumberOfCells() == m.n_cells and ug.GetNumberOfPoints() == m.n_points
    assert ug.GetCellType(0) == (12 if p == 1 else 72)
    from vtk.util.numpy_support import vtk_to_numpy
    np.testing.assert_array_equal(vtk_to_numpy(ug.GetCellData().GetArray("scaled_jacobian")), sj)
    np.testing.assert_array_equal(vtk_to_numpy(ug.GetCellData().GetArray("block_id")), m.cell_block)
    v_vtk = _vtk_volume(ug, p)
    v_gmsh = _gmsh_volume(gmsh_api, tmp_path / "m.msh", p, m.n_cells)
    assert abs(v_vtk - 1.0) > 1e-3  # really curved: not the unit cube's volume
    assert abs(v_vtk - v_gmsh) <= 1e-9 * v_gmsh


def test_vtu_wrong_order_would_fail(gmsh_api, tmp_path):
    """The volume oracle detects a wrong node order (here: gmsh order written as VTK)."""
    m = _curved(2, 2)
    wrong = structured_hex_mesh(2, 2)
    wrong.points = m.points
    wrong.cells = m.cells[:, o.tensor_to_gmsh_hex(2)][:, o.inverse(o.tensor_to_vtk_hex(2))]
    write_vtu(tmp_path / "w.vtu", wrong)
    write_msh(tmp_path / "m.msh", m)
    v_bad = _vtk_volume(_vtk_read(tmp_path / "w.vtu"), 2)
    assert abs(v_bad - _gmsh_volume(gmsh_api, tmp_path / "m.msh", 2, m.n_cells)) > 1e-6


# ---------------------------------------------------------------- readers
def _same_mesh(a, b):
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.cells, b.cells)
    assert a.order == b.order


@pytest.mark.parametrize("p", [1, 2, 3])
@pytest.mark.parametrize("version,binary", VARIANTS)
def test_msh_roundtrip(tmp_path, p, version, binary):
    m = structured_hex_mesh(2, p, warp=0.3, n_regions=2)
    write_msh(tmp_path / "m.msh", m, version=version, binary=binary)
    r = read_hex_mesh(tmp_path / "m.msh")
    _same_mesh(m, r)
    np.testing.assert_array_equal(r.regions(), m.regions())
    assert r.region_names == m.region_names
    np.testing.assert_array_equal(r.bfaces, m.bfaces)
    np.testing.assert_array_equal(r.bface_tag, m.bface_tag)
    assert r.tag_names == m.tag_names


@pytest.mark.parametrize("p", [1, 3])
def test_vtu_roundtrip_and_boundary(tmp_path, p):
    m = structured_hex_mesh(2, p, warp=0.3)
    write_vtu(tmp_path / "m.vtu", m)
    r = read_hex_mesh(tmp_path / "m.vtu")
    _same_mesh(m, r)
    np.testing.assert_array_equal(r.cell_block, m.cell_block)
    # recomputed boundary: the same quads, with the same outward orientation
    assert sorted(map(tuple, r.bfaces)) == sorted(map(tuple, m.bfaces))


def test_boundary_faces_count():
    m = structured_hex_mesh(3, 2)
    bf, cell, face = boundary_faces(m.cells, 2)
    assert bf.shape == (6 * 9, 9)


def test_reader_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_hex_mesh(tmp_path / "none.msh")
    (tmp_path / "bad.msh").write_text("$MeshFormat\ngarbage\n")
    with pytest.raises(InputError):
        read_hex_mesh(tmp_path / "bad.msh")
    (tmp_path / "bad.vtu").write_text("<VTKFile nonsense")
    with pytest.raises(InputError):
        read_hex_mesh(tmp_path / "bad.vtu")
    (tmp_path / "MeshNodes_1.bin").write_bytes(b"\0" * 10)
    with pytest.raises(InputError, match="garbled"):
        read_hex_mesh(tmp_path / "MeshNodes_1.bin", ref=8)
    (tmp_path / "MeshNodes_1.bin").write_bytes(np.zeros(24, "<f4").tobytes())
    with pytest.raises(InputError, match="missing"):
        read_hex_mesh(tmp_path / "MeshNodes_1.bin", ref=8)
    (tmp_path / "x.stl").write_text("solid")
    with pytest.raises(InputError, match="unknown mesh format"):
        read_hex_mesh(tmp_path / "x.stl")


def test_synthaorta_reader():
    folder = data_path("synthaorta", "reference_meshes")
    m1 = read_hex_mesh(folder / "MeshNodes_1.bin", ref=1)
    assert (m1.n_cells, m1.n_points) == (224, 360)
    m8 = read_hex_mesh(folder / "ConnMat_Ord_1_Ref_8.bin", case=1)
    assert (m8.n_cells, m8.n_points) == (114688, 121593)
    assert np.count_nonzero(m8.bface_tag == 1) == 13312
    # nested meshes: Ref-1 nodes are Ref-8 nodes
    assert np.isin(m1.points.view("f8,f8,f8"), m8.points.view("f8,f8,f8")).all()
    assert scaled_jacobian(m1).min() > 0

"""Skeleton readers: JSON round trip, SWC, SynthAorta .bin, VMTK centreline .vtp (written with VTK)."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import data_path
from vesselhex.errors import InputError
from vesselhex.pipeline import is_surface_path, mesh_file
from vesselhex.skeleton import synthetic as S
from vesselhex.skeleton.graph import Skeleton
from vesselhex.skeleton.readers import read_skeleton, write_skeleton_json


def edge_set(sk: Skeleton) -> set[tuple[int, int]]:
    return {tuple(sorted(map(int, e))) for e in sk.edges}


def same_graph(a: Skeleton, b: Skeleton, atol: float = 0.0) -> None:
    """Equal as graphs up to a renumbering of the points (matched by coordinates)."""
    assert a.n_points == b.n_points and len(a.edges) == len(b.edges)
    d = np.linalg.norm(a.points[:, None] - b.points[None], axis=2)
    match = d.argmin(axis=1)
    assert np.unique(match).size == a.n_points and d.min(axis=1).max() <= atol
    np.testing.assert_allclose(b.radii[match], a.radii, rtol=0, atol=atol + 1e-12)
    assert {tuple(sorted(e)) for e in match[a.edges].tolist()} == edge_set(b)


def test_json_round_trip(tmp_path):
    sk = S.aortic_arch()
    write_skeleton_json(tmp_path / "a.json", sk, units="mm")
    back = read_skeleton(tmp_path / "a.json")
    np.testing.assert_array_equal(back.points, sk.points)  # repr of floats round-trips exactly
    np.testing.assert_array_equal(back.radii, sk.radii)
    np.testing.assert_array_equal(back.edges, sk.edges)
    assert back.names == sk.names == {0: "inlet"}
    assert back.edges.dtype == np.int64 and back.points.dtype == np.float64


def test_json_minimal_and_errors(tmp_path):
    p = tmp_path / "m.json"
    p.write_text('{"points": [[0,0,0],[0,0,2],[0,0,4]], "radii": [1,1,0.5], "edges": [[0,1],[1,2]]}')
    sk = read_skeleton(p)
    assert sk.n_points == 3 and sk.names == {} and sk.radii[2] == 0.5
    p.write_text('{"points": [[0,0,0],[0,0,2]], "radii": [1,1]}')
    with pytest.raises(InputError, match="needs 'points', 'radii' and 'edges'"):
        read_skeleton(p)
    p.write_text('{"points": [[0,0,0],[0,0,2]], "radii": [1,1], "edges": [[0, 1.5]]}')
    with pytest.raises(InputError, match="integers"):
        read_skeleton(p)
    with pytest.raises(InputError, match="unknown skeleton format"):
        read_skeleton(p.rename(tmp_path / "m.txt"))
    with pytest.raises(InputError, match="folder"):
        read_skeleton(tmp_path)


def test_swc(tmp_path):
    # a Y in SWC: ids start at 1 and are not contiguous, parents listed before children
    text = """# SWC written by hand
# id type x y z radius parent
1 1 0 0 -6 1.0 -1
2 3 0 0 -3 1.0 1
5 3 0 0 0 1.0 2
7 3 1.5 0 2.6 0.8 5
8 3 3.0 0 5.2 0.7 7
9 3 -1.5 0 2.6 0.6 5   # trailing comment
10 3 -3.0 0 5.2 0.5 9
"""
    (tmp_path / "y.swc").write_text(text)
    sk = read_skeleton(tmp_path / "y.swc")
    assert sk.n_points == 7 and len(sk.edges) == 6
    np.testing.assert_array_equal(sk.points[4], [3.0, 0, 5.2])
    np.testing.assert_array_equal(sk.radii, [1.0, 1.0, 1.0, 0.8, 0.7, 0.6, 0.5])
    assert edge_set(sk) == {(0, 1), (1, 2), (2, 3), (3, 4), (2, 5), (5, 6)}
    assert sk.junctions().tolist() == [2] and sorted(sk.terminals().tolist()) == [0, 4, 6]
    (tmp_path / "bad.swc").write_text("1 1 0 0 0 1 -1\n2 1 0 0 1 1 4\n")
    with pytest.raises(InputError, match="unknown parent id 4"):
        read_skeleton(tmp_path / "bad.swc")


@pytest.mark.shared_data
def test_synthaorta_bin_case1():
    path = data_path("synthaorta", "skeletons", "SkeletonNodes_1.bin")
    sk = read_skeleton(path)
    assert sk.n_points == 28 and len(sk.edges) == 27
    assert len(sk.junctions()) == 3 and len(sk.terminals()) == 5
    assert sk.degree().max() == 3
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 3)
    np.testing.assert_array_equal(sk.points, raw.astype(np.float64))
    rad = np.fromfile(path.with_name("SkeletonRadii_1.bin"), dtype="<f4")
    np.testing.assert_array_equal(sk.radii, rad.astype(np.float64))
    conn = np.fromfile(path.with_name("Skeleton_ConnMat.bin"), dtype="<u4").reshape(-1, 2)
    assert conn.min() == 1  # 1-based in the file, 0-based in the skeleton
    np.testing.assert_array_equal(sk.edges, conn.astype(np.int64) - 1)
    # an aorta in millimetres: radii of a few mm to ~15 mm, segments of a few mm
    assert 1.0 < sk.radii.min() < sk.radii.max() < 25.0
    # the radii file names the same case
    same_graph(sk, read_skeleton(path.with_name("SkeletonRadii_1.bin")))


@pytest.mark.shared_data
@pytest.mark.parametrize("case", range(1, 11))
def test_synthaorta_all_cases_read(case):
    sk = read_skeleton(data_path("synthaorta", "skeletons", f"SkeletonNodes_{case}.bin"))
    assert (sk.n_points, len(sk.edges), len(sk.junctions()), len(sk.terminals())) == (28, 27, 3, 5)


def test_synthaorta_missing_partner_file(tmp_path):
    np.zeros(9, "<f4").tofile(tmp_path / "SkeletonNodes_3.bin")
    with pytest.raises(InputError, match="SkeletonRadii_3.bin"):
        read_skeleton(tmp_path / "SkeletonNodes_3.bin")


# ---------------------------------------------------------------- VMTK-style centreline
def write_vmtk_centreline(path, sk: Skeleton, binary: bool = True) -> int:
    """Write sk as VMTK writes centrelines: one polyline per inlet -> outlet path, the shared parts
    repeated in every line (duplicated points), radius in MaximumInscribedSphereRadius.
    Returns the number of points written."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import numpy_to_vtk

    nb = sk.neighbours()
    inlet = int(sk.terminals()[0])
    parent = {inlet: -1}
    order = [inlet]
    for i in order:  # breadth-first tree
        for j in nb[i].tolist():
            if j not in parent:
                parent[j] = i
                order.append(j)
    paths = []
    for t in sk.terminals().tolist():
        if t == inlet:
            continue
        p = [t]
        while parent[p[-1]] != -1:
            p.append(parent[p[-1]])
        paths.append(p[::-1])
    ids = np.concatenate(paths)
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(sk.points[ids]), deep=True))
    lines = vtk.vtkCellArray()
    start = 0
    for p in paths:
        lines.InsertNextCell(len(p))
        for k in range(len(p)):
            lines.InsertCellPoint(start + k)
        start += len(p)
    pd = vtk.vtkPolyData()
    pd.SetPoints(pts)
    pd.SetLines(lines)
    r = numpy_to_vtk(np.ascontiguousarray(sk.radii[ids]), deep=True)
    r.SetName("MaximumInscribedSphereRadius")
    pd.GetPointData().AddArray(r)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(path))
    w.SetInputData(pd)
    if not binary:
        w.SetDataModeToAscii()
    assert w.Write() == 1
    return int(ids.size)


@pytest.mark.parametrize("binary", [True, False], ids=["appended", "ascii"])
def test_vmtk_vtp_merges_duplicated_points(tmp_path, binary):
    sk = S.bifurcation(40, 25, 1.0, 0.8, 0.6)
    path = tmp_path / "centerlines.vtp"
    n_written = write_vmtk_centreline(path, sk, binary=binary)
    assert n_written > sk.n_points  # the parent is written twice
    assert not is_surface_path(path)  # told apart from a surface .vtp by its content
    back = read_skeleton(path)
    same_graph(sk, back, atol=1e-12)
    assert back.junctions().size == 1 and back.terminals().size == 3


def test_vmtk_vtp_arch(tmp_path):
    sk = S.aortic_arch()
    path = tmp_path / "arch.vtp"
    write_vmtk_centreline(path, sk)
    back = read_skeleton(path)
    same_graph(sk, back, atol=1e-12)
    assert back.junctions().size == 3 and back.terminals().size == 5


def test_vtp_without_radius_is_an_error(tmp_path):
    vtk = pytest.importorskip("vtk")
    pd = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    for z in (0.0, 1.0, 2.0):
        pts.InsertNextPoint(0.0, 0.0, z)
    pd.SetPoints(pts)
    lines = vtk.vtkCellArray()
    lines.InsertNextCell(3)
    for k in range(3):
        lines.InsertCellPoint(k)
    pd.SetLines(lines)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "plain.vtp"))
    w.SetInputData(pd)
    w.Write()
    with pytest.raises(InputError, match="MaximumInscribedSphereRadius"):
        read_skeleton(tmp_path / "plain.vtp")


def test_mesh_file_reads_each_format(tmp_path):
    """The same straight vessel through JSON and SWC gives the same mesh."""
    sk = S.straight(radius=1.0, length=4.0, n_points=5)
    write_skeleton_json(tmp_path / "s.json", sk)
    rows = [f"{i + 1} 3 {x} {y} {z} {r} {i if i else -1}" for i, ((x, y, z), r) in enumerate(zip(sk.points, sk.radii))]
    (tmp_path / "s.swc").write_text("\n".join(rows) + "\n")
    a = mesh_file(tmp_path / "s.json", order=1, n_el=1)
    b = mesh_file(tmp_path / "s.swc", order=1, n_el=1)
    assert a.mesh.n_cells == b.mesh.n_cells > 0
    np.testing.assert_allclose(a.mesh.points, b.mesh.points, atol=1e-12)
    assert "read" in a.timings

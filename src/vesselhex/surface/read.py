"""Read a triangulated surface from STL (ASCII or binary), OBJ, PLY, VTP or VTK polydata.

STL is parsed here (binary: fixed 50-byte records, checked against the file size; ASCII: the
`vertex` lines). VTP/VTK go through VTK's own readers (polydata or unstructured grid, surface extracted
and triangulated); OBJ/PLY through meshio, with polygons fan-triangulated.
Every failure raises InputError with one line naming the file and the problem.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from vesselhex.errors import InputError

SUPPORTED = (".stl", ".obj", ".ply", ".vtp", ".vtk")

_STL_RECORD = np.dtype(
    [("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]
)
_FLOAT = rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_VERTEX_RE = re.compile(rb"vertex\s+(" + _FLOAT + rb")\s+(" + _FLOAT + rb")\s+(" + _FLOAT + rb")")


def read_surface(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle surface.

    Returns V (n, 3) float64 vertex coordinates (file units) and F (m, 3) int64 triangles.
    STL triangles keep their own corners (3 vertices per triangle): merge them with
    `clean.merge_vertices` (prepare_surface does).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: surface file not found")
    if not p.is_file():
        raise InputError(f"{p}: not a file")
    ext = p.suffix.lower()
    if ext not in SUPPORTED:
        raise InputError(
            f"{p}: unsupported surface format '{ext or '(none)'}' (use one of {', '.join(SUPPORTED)})"
        )
    if p.stat().st_size == 0:
        raise InputError(f"{p}: file is empty")
    if ext == ".stl":
        V, F = _read_stl(p)
    elif ext in (".vtp", ".vtk"):
        V, F = _read_vtk(p)
    else:
        V, F = _read_meshio(p)
    _check(p, V, F)
    return V, F


def _check(p: Path, V: np.ndarray, F: np.ndarray) -> None:
    if F.shape[0] == 0:
        raise InputError(f"{p}: no triangles in file")
    if V.ndim != 2 or V.shape[1] != 3:
        raise InputError(f"{p}: vertices are not 3-D points")
    if not np.all(np.isfinite(V)):
        raise InputError(f"{p}: non-finite (NaN/inf) vertex coordinates")
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise InputError(f"{p}: triangle refers to a vertex that does not exist")


def _read_stl(p: Path) -> tuple[np.ndarray, np.ndarray]:
    data = p.read_bytes()
    size = len(data)
    if size >= 84:
        n = int(np.frombuffer(data, "<u4", count=1, offset=80)[0])
        if size == 84 + 50 * n:
            if n == 0:
                raise InputError(f"{p}: binary STL with no triangles")
            rec = np.frombuffer(data, _STL_RECORD, count=n, offset=84)
            V = rec["v"].reshape(-1, 3).astype(np.float64)
            return V, np.arange(3 * n, dtype=np.int64).reshape(n, 3)
    head = data[:512].lstrip().lower()
    if head.startswith(b"solid"):
        coords = _VERTEX_RE.findall(data)
        n_vertex_words = len(re.findall(rb"\bvertex\b", data))
        if n_vertex_words != len(coords):
            raise InputError(f"{p}: garbled ASCII STL ({n_vertex_words - len(coords)} unreadable vertex lines)")
        if len(coords) == 0:
            raise InputError(f"{p}: ASCII STL with no triangles")
        if len(coords) % 3:
            raise InputError(f"{p}: garbled ASCII STL (vertex count {len(coords)} is not a multiple of 3)")
        if len(re.findall(rb"\bendloop\b", data)) * 3 != len(coords):
            raise InputError(f"{p}: ASCII STL has facets that are not triangles")
        V = np.array(coords, dtype=np.float64).reshape(-1, 3)
        m = V.shape[0] // 3
        return V, np.arange(3 * m, dtype=np.int64).reshape(m, 3)
    if size >= 84:
        n = int(np.frombuffer(data, "<u4", count=1, offset=80)[0])
        raise InputError(
            f"{p}: not a valid STL (binary header says {n} triangles = {84 + 50 * n} bytes, "
            f"file has {size} bytes: truncated or garbled)"
        )
    raise InputError(f"{p}: not a valid STL (too short, {size} bytes)")


def _read_meshio(p: Path) -> tuple[np.ndarray, np.ndarray]:
    import meshio

    try:
        m = meshio.read(p)
    except Exception as e:  # meshio raises many types for bad files
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{p}: cannot read surface ({msg})") from None
    V = np.asarray(m.points, dtype=np.float64)
    if V.ndim == 2 and V.shape[1] == 2:
        V = np.hstack([V, np.zeros((V.shape[0], 1))])
    tris: list[np.ndarray] = []
    other: set[str] = set()
    for block in m.cells:
        c = np.asarray(block.data, dtype=np.int64)
        if block.type == "triangle":
            tris.append(c)
        elif block.type in ("quad", "polygon") or block.type.startswith("polygon"):
            k = c.shape[1]
            fan = np.stack(
                [np.repeat(c[:, :1], k - 2, 1), c[:, 1:-1], c[:, 2:]], axis=2
            ).reshape(-1, 3)
            tris.append(fan)
        elif block.type in ("vertex", "line"):
            continue
        else:
            other.add(block.type)
    if other:
        raise InputError(
            f"{p}: not a triangle surface (contains {', '.join(sorted(other))} cells)"
        )
    if not tris:
        raise InputError(f"{p}: no triangles or polygons in file")
    return V, np.vstack(tris)


def _read_vtk(p: Path) -> tuple[np.ndarray, np.ndarray]:
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    if p.suffix.lower() == ".vtp":
        reader = vtk.vtkXMLPolyDataReader()
    else:
        reader = vtk.vtkGenericDataObjectReader()
    reader.SetFileName(str(p))
    err = _VtkErrors()
    reader.AddObserver("ErrorEvent", err)
    reader.GetExecutive().AddObserver("ErrorEvent", err)
    shown = vtk.vtkObject.GetGlobalWarningDisplay()
    vtk.vtkObject.GlobalWarningDisplayOff()  # the one-line InputError below replaces VTK's log
    try:
        reader.Update()
    finally:
        vtk.vtkObject.SetGlobalWarningDisplay(shown)
    data = reader.GetOutputDataObject(0)
    if err.message or data is None:
        raise InputError(f"{p}: cannot read VTK file ({err.message or 'no data'})")
    if not isinstance(data, vtk.vtkPolyData):
        if isinstance(data, vtk.vtkDataSet) and data.GetNumberOfCells():
            cell_dims = {data.GetCell(i).GetCellDimension() for i in range(min(data.GetNumberOfCells(), 1000))}
            if 3 in cell_dims:
                raise InputError(f"{p}: not a triangle surface (contains volume cells)")
            geo = vtk.vtkGeometryFilter()
            geo.SetInputData(data)
            geo.Update()
            data = geo.GetOutput()
        else:
            raise InputError(f"{p}: no triangles or polygons in file")
    if data.GetNumberOfPolys() == 0 and data.GetNumberOfStrips() == 0:
        raise InputError(f"{p}: no triangles or polygons in file")
    tri = vtk.vtkTriangleFilter()
    tri.SetInputData(data)
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.Update()
    out = tri.GetOutput()
    V = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    conn = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).astype(np.int64)
    offs = vtk_to_numpy(out.GetPolys().GetOffsetsArray())
    if not np.all(np.diff(offs) == 3):
        raise InputError(f"{p}: polygons could not be triangulated")
    return V, conn.reshape(-1, 3)


class _VtkErrors:
    def __init__(self) -> None:
        self.message = ""

    def __call__(self, obj, event, calldata=None) -> None:
        if not self.message:
            self.message = "VTK reader error"

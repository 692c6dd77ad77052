"""VTK XML UnstructuredGrid (.vtu) writer for Lagrange hexahedral meshes.

Cells: VTK_HEXAHEDRON (12) for p = 1, VTK_LAGRANGE_HEXAHEDRON (72) in the VTK >= 9.1 node
order otherwise; the file declares version="2.2" so that VTK reads that order. Data are
raw little-endian binary in an appended block (UInt64 headers), streamed in chunks.
Cell data always holds `block_id` and `region`, plus any arrays the caller passes.
"""
from __future__ import annotations

import os
from xml.sax.saxutils import quoteattr

import numpy as np

from vesselhex.errors import OptionError
from vesselhex.io.atomic import atomic_open
from vesselhex.io.ordering import tensor_to_vtk_hex, vtk_cell_type
from vesselhex.mesh.hexmesh import HexMesh

CHUNK = 1 << 17
_VTK_TYPES = {np.dtype("float64"): "Float64", np.dtype("float32"): "Float32",
              np.dtype("int64"): "Int64", np.dtype("int32"): "Int32",
              np.dtype("int16"): "Int16", np.dtype("int8"): "Int8",
              np.dtype("uint8"): "UInt8", np.dtype("uint16"): "UInt16",
              np.dtype("uint32"): "UInt32", np.dtype("uint64"): "UInt64"}


def _cell_arrays(mesh: HexMesh, cell_data: dict | None) -> dict[str, np.ndarray]:
    arrays = {"block_id": np.asarray(mesh.cell_block, dtype=np.int32),
              "region": np.asarray(mesh.regions(), dtype=np.int32)}
    for name, arr in (cell_data or {}).items():
        a = np.asarray(arr)
        if a.dtype == bool:
            a = a.astype(np.uint8)
        if a.dtype not in _VTK_TYPES:
            a = a.astype(np.float64)
        if a.shape != (mesh.n_cells,):
            raise OptionError(f"cell data {name!r} has shape {a.shape}, expected ({mesh.n_cells},)")
        arrays[str(name)] = a
    return arrays


def write_vtu(path: str | os.PathLike, mesh: HexMesh,
              cell_data: dict[str, np.ndarray] | None = None) -> None:
    """Write `mesh` (volume cells only) as a binary .vtu, atomically.

    cell_data: {name: (ne,) array}, e.g. {"scaled_jacobian": q}."""
    p = int(mesh.order)
    ne, n = mesh.n_cells, mesh.n_points
    npc = (p + 1) ** 3
    perm = tensor_to_vtk_hex(p)
    ctype = vtk_cell_type(p)
    conn_dt = np.dtype("<i4") if n < 2**31 else np.dtype("<i8")
    off_dt = np.dtype("<i4") if ne * npc < 2**31 else np.dtype("<i8")
    arrays = _cell_arrays(mesh, cell_data)

    # (xml attributes, nbytes, writer) for every appended array, in file order
    entries = []

    def add(attrs: str, nbytes: int, writer) -> str:
        offset = sum(8 + e[1] for e in entries)
        entries.append((attrs, nbytes, writer))
        return f'<DataArray {attrs} format="appended" offset="{offset}"/>'

    def w_points(fh):
        for lo in range(0, n, CHUNK * 8):
            np.ascontiguousarray(mesh.points[lo:lo + CHUNK * 8], dtype="<f8").tofile(fh)

    def w_conn(fh):
        for lo in range(0, ne, CHUNK):
            np.ascontiguousarray(mesh.cells[lo:lo + CHUNK][:, perm], dtype=conn_dt).tofile(fh)

    def w_off(fh):
        for lo in range(0, ne, CHUNK * 8):
            hi = min(lo + CHUNK * 8, ne)
            (np.arange(lo + 1, hi + 1, dtype=np.int64) * npc).astype(off_dt).tofile(fh)

    def w_types(fh):
        np.full(ne, ctype, dtype=np.uint8).tofile(fh)

    xml_points = add('type="Float64" NumberOfComponents="3"', n * 24, w_points)
    xml_cells = [
        add(f'type="{_VTK_TYPES[conn_dt.newbyteorder("=")]}" Name="connectivity"',
            ne * npc * conn_dt.itemsize, w_conn),
        add(f'type="{_VTK_TYPES[off_dt.newbyteorder("=")]}" Name="offsets"',
            ne * off_dt.itemsize, w_off),
        add('type="UInt8" Name="types"', ne, w_types),
    ]
    xml_cd = []
    for name, a in arrays.items():
        a_le = a.astype(a.dtype.newbyteorder("<"), copy=False)
        xml_cd.append(add(f'type="{_VTK_TYPES[a.dtype.newbyteorder("=")]}" Name={quoteattr(name)}',
                          a.nbytes, lambda fh, a_le=a_le: a_le.tofile(fh)))
    head = "\n".join([
        '<?xml version="1.0"?>',
        '<VTKFile type="UnstructuredGrid" version="2.2" byte_order="LittleEndian" '
        'header_type="UInt64">',
        "<UnstructuredGrid>",
        f'<Piece NumberOfPoints="{n}" NumberOfCells="{ne}">',
        "<Points>", xml_points, "</Points>",
        "<Cells>", *xml_cells, "</Cells>",
        "<CellData>", *xml_cd, "</CellData>",
        "</Piece>", "</UnstructuredGrid>",
        '<AppendedData encoding="raw">',
        "_",
    ])
    with atomic_open(path, "wb") as fh:
        fh.write(head.encode())
        for _, nbytes, writer in entries:
            fh.write(np.uint64(nbytes).astype("<u8").tobytes())
            writer(fh)
        fh.write(b"\n</AppendedData>\n</VTKFile>\n")

"""Read any hexahedral mesh into a HexMesh: gmsh .msh (2.2/4.1, any order), VTK .vtu
(linear or Lagrange hexahedra) and the SynthAorta raw binary format."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from vesselhex.errors import InputError, OptionError
from vesselhex.io.ordering import (GMSH_HEX_ORDER, GMSH_QUAD_TYPES, VTK_HEXAHEDRON,
                                   VTK_LAGRANGE_HEXAHEDRON, hex_face_nodes, inverse,
                                   tensor_to_gmsh_hex, tensor_to_gmsh_quad, tensor_to_vtk_hex)
from vesselhex.mesh.hexmesh import HexMesh


def _index_dtype(n: int):
    return np.int32 if n < 2**31 else np.int64


# ---------------------------------------------------------------- boundary extraction
def boundary_faces(cells: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces used by exactly one cell. cells: (ne, (p+1)^3) tensor-ordered.
    Returns (bfaces (nf, (p+1)^2) tensor-ordered, outward as in HexMesh; cell (nf,); local face (nf,))."""
    p = int(order)
    fn = hex_face_nodes(p)  # (6, (p+1)^2)
    corner = np.array([0, p, (p + 1) ** 2 - 1, p * (p + 1)])
    keys = np.sort(cells[:, fn[:, corner]].reshape(-1, 4).astype(np.int64), axis=1)  # (6ne, 4)
    order_ = np.lexsort(keys.T[::-1])
    k = keys[order_]
    same_next = np.r_[np.all(k[1:] == k[:-1], axis=1), False]
    same_prev = np.r_[False, same_next[:-1]]
    single = order_[~(same_next | same_prev)]
    single.sort()
    cell, face = np.divmod(single, 6)
    bf = cells[cell[:, None], fn[face]]
    return bf, cell.astype(np.int64), face.astype(np.int8)


def _face_keys(quads: np.ndarray, corner_cols) -> np.ndarray:
    k = np.sort(quads[:, corner_cols].astype(np.int64), axis=1)
    return np.ascontiguousarray(k).view([("", np.int64)] * 4).ravel()


def _with_boundary(points, cells, order, **kw) -> HexMesh:
    bf, _, _ = boundary_faces(cells, order)
    return HexMesh(points=points, cells=cells, order=order,
                   cell_block=kw.pop("cell_block", np.zeros(cells.shape[0], np.int32)),
                   bfaces=bf, bface_tag=np.ones(bf.shape[0], np.int32),
                   tag_names={1: "wall"}, **kw)


# ---------------------------------------------------------------- gmsh
def _read_msh(path: Path) -> HexMesh:
    import gmsh

    started = not gmsh.isInitialized()
    if started:
        gmsh.initialize(readConfigFiles=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.model.add("vesselhex_read")
    try:
        try:
            gmsh.merge(str(path))
        except Exception as exc:  # gmsh raises a bare Exception with its last error
            raise InputError(f"{path}: gmsh cannot read this file ({exc})") from None
        tags, coords, _ = gmsh.model.mesh.getNodes()
        if tags.size == 0:
            raise InputError(f"{path}: no nodes")
        srt = np.argsort(tags)
        tags_s = tags[srt]
        pts = coords.reshape(-1, 3)[srt]
        idt = _index_dtype(tags.size)

        def idx(nodes):
            i = np.searchsorted(tags_s, nodes)
            return i.astype(idt)

        hex_types = [t for t in gmsh.model.mesh.getElementTypes(3) if t in GMSH_HEX_ORDER]
        other3 = [t for t in gmsh.model.mesh.getElementTypes(3) if t not in GMSH_HEX_ORDER]
        if not hex_types:
            raise InputError(f"{path}: no Lagrange hexahedra (complete Lagrange hexes of order 1..9)")
        if len(hex_types) > 1 or other3:
            raise InputError(f"{path}: mixed volume element types {hex_types + other3}; "
                             "one hexahedron order expected")
        htype = hex_types[0]
        p = GMSH_HEX_ORDER[htype]
        hinv = inverse(tensor_to_gmsh_hex(p))
        cells, region, names, ctags = [], [], {}, []
        for dim, ent in gmsh.model.getEntities(3):
            etags, enodes = gmsh.model.mesh.getElementsByType(htype, ent)
            if etags.size == 0:
                continue
            phys = gmsh.model.getPhysicalGroupsForEntity(dim, ent)
            r = int(phys[0]) - 1 if len(phys) else 0
            if len(phys):
                names[r] = gmsh.model.getPhysicalName(3, int(phys[0])) or f"volume_{r}"
            cells.append(idx(enodes).reshape(etags.size, -1)[:, hinv])
            region.append(np.full(etags.size, r, np.int32))
            ctags.append(etags)
        by_tag = np.argsort(np.concatenate(ctags), kind="stable")  # the file's element order
        cells = np.concatenate(cells)[by_tag]
        region = np.concatenate(region)[by_tag]
        qtype = GMSH_QUAD_TYPES.get(p)
        qinv = inverse(tensor_to_gmsh_quad(p))
        bfaces, btag, tnames, ftags = [], [], {}, []
        for dim, ent in gmsh.model.getEntities(2):
            etags, enodes = gmsh.model.mesh.getElementsByType(qtype, ent)
            if etags.size == 0:
                continue
            phys = gmsh.model.getPhysicalGroupsForEntity(dim, ent)
            t = int(phys[0]) if len(phys) else int(ent)
            tnames[t] = (gmsh.model.getPhysicalName(2, t) if len(phys) else "") or f"boundary_{t}"
            bfaces.append(idx(enodes).reshape(etags.size, -1)[:, qinv])
            btag.append(np.full(etags.size, t, np.int32))
            ftags.append(etags)
    finally:
        gmsh.model.remove()
        if started:
            gmsh.finalize()
    kw = dict(cell_region=region if np.any(region != region[0]) or names else None,
              region_names=names or {0: "volume"})
    if not bfaces:
        return _with_boundary(pts, cells, p, **kw)
    by_tag = np.argsort(np.concatenate(ftags), kind="stable")
    return HexMesh(points=pts, cells=cells, order=p, cell_block=np.zeros(cells.shape[0], np.int32),
                   bfaces=np.concatenate(bfaces)[by_tag], bface_tag=np.concatenate(btag)[by_tag],
                   tag_names=tnames, **kw)


# ---------------------------------------------------------------- VTK
def _read_vtu(path: Path) -> HexMesh:
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    rdr = vtk.vtkXMLUnstructuredGridReader()
    if not rdr.CanReadFile(str(path)):
        raise InputError(f"{path}: not a VTK XML UnstructuredGrid file")
    rdr.SetFileName(str(path))
    rdr.Update()
    ug = rdr.GetOutput()
    if ug is None or ug.GetNumberOfCells() == 0:
        raise InputError(f"{path}: no cells (garbled or empty .vtu)")
    types = np.unique(vtk_to_numpy(ug.GetDistinctCellTypesArray()))
    if len(types) != 1 or types[0] not in (VTK_HEXAHEDRON, VTK_LAGRANGE_HEXAHEDRON):
        raise InputError(f"{path}: expected only hexahedra (VTK types 12 or 72), got {types.tolist()}")
    ca = ug.GetCells()
    off = vtk_to_numpy(ca.GetOffsetsArray())
    conn = vtk_to_numpy(ca.GetConnectivityArray())
    npc = np.unique(np.diff(off))
    if npc.size != 1:
        raise InputError(f"{path}: hexahedra of different orders")
    p = int(round(npc[0] ** (1 / 3))) - 1
    if (p + 1) ** 3 != npc[0]:
        raise InputError(f"{path}: {npc[0]} points per cell is not a complete Lagrange hexahedron")
    pts = vtk_to_numpy(ug.GetPoints().GetData()).astype(np.float64)
    cells = conn.reshape(-1, npc[0])[:, inverse(tensor_to_vtk_hex(p))].astype(_index_dtype(len(pts)))
    cd = ug.GetCellData()
    kw = {}
    for name, key in (("region", "cell_region"), ("block_id", "cell_block")):
        arr = cd.GetArray(name)
        if arr is not None:
            kw[key] = vtk_to_numpy(arr).astype(np.int32)
    return _with_boundary(pts, cells, p, **kw)


# ---------------------------------------------------------------- SynthAorta
def _fromfile(path: Path, dtype, width: int) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"missing file: {path}")
    nbytes = path.stat().st_size
    item = np.dtype(dtype).itemsize
    if nbytes == 0 or nbytes % (item * width):
        raise InputError(f"{path}: size {nbytes} bytes is not a whole number of "
                         f"{width}-value records (garbled?)")
    return np.fromfile(path, dtype=dtype).reshape(-1, width)


def _read_synthaorta(path: Path, ref: int | None = None, case: int | None = None) -> HexMesh:
    m_nodes = re.fullmatch(r"MeshNodes_(\d+)\.bin", path.name)
    m_conn = re.fullmatch(r"ConnMat_Ord_1_Ref_(\d+)\.bin", path.name)
    folder = path.parent
    if m_nodes:
        case = int(m_nodes.group(1))
        ref = 8 if ref is None else int(ref)
    else:
        ref_file = int(m_conn.group(1))
        if ref is not None and int(ref) != ref_file:
            raise OptionError(f"ref={ref} contradicts the file name {path.name}")
        ref = ref_file
        if case is None:
            found = sorted(folder.glob("MeshNodes_*.bin"))
            if not found:
                raise InputError(f"no MeshNodes_<i>.bin beside {path}")
            case = int(re.search(r"(\d+)", found[0].name.split("_")[1]).group(1))
    nodes = _fromfile(folder / f"MeshNodes_{case}.bin", "<f4", 3).astype(np.float64)
    conn = _fromfile(folder / f"ConnMat_Ord_1_Ref_{ref}.bin", "<u4", 8).astype(np.int64)
    if ref < 8:
        g = _fromfile(folder / f"GlobalInds_Ord_1_Ref_{ref}.bin", "<u4", 1).ravel().astype(np.int64)
        if g.min() < 1 or g.max() > len(nodes):
            raise InputError(f"GlobalInds_Ord_1_Ref_{ref}.bin indexes beyond the {len(nodes)} nodes")
        nodes = nodes[g - 1]
    if conn.min() < 1 or conn.max() > len(nodes):
        raise InputError(f"ConnMat_Ord_1_Ref_{ref}.bin indexes outside 1..{len(nodes)} "
                         f"(wrong ref for these nodes?)")
    idt = _index_dtype(len(nodes))
    cells = (conn - 1)[:, inverse(tensor_to_vtk_hex(1))].astype(idt)
    bf, _, _ = boundary_faces(cells, 1)
    tag = np.full(bf.shape[0], 2, np.int32)
    wall_file = folder / f"ConnMatBdry_Ord_1_Ref_{ref}.bin"
    names = {2: "cap"}
    if wall_file.is_file():
        wall = _fromfile(wall_file, "<u4", 4).astype(np.int64) - 1
        is_wall = np.isin(_face_keys(bf, [0, 1, 3, 2]), _face_keys(wall, [0, 1, 2, 3]))
        tag[is_wall] = 1
        names[1] = "wall"
    else:
        tag[:] = 1
        names = {1: "wall"}
    names = {t: nm for t, nm in names.items() if np.any(tag == t)}
    return HexMesh(points=nodes, cells=cells, order=1, cell_block=np.zeros(len(cells), np.int32),
                   bfaces=bf, bface_tag=tag, tag_names=names)


def read_hex_mesh(path: str | os.PathLike, **kw) -> HexMesh:
    """Read a hexahedral mesh: .msh (gmsh 2.2/4.1, Lagrange hexahedra of one order), .vtu
    (VTK 12 or 72) or SynthAorta raw data (MeshNodes_<i>.bin with ref=<r>, default 8, or
    ConnMat_Ord_1_Ref_<r>.bin with case=<i>). Missing boundary quads are recomputed
    (tag 1 'wall'; SynthAorta: 'wall' from ConnMatBdry, the rest 'cap')."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"mesh file not found: {path}")
    name = path.name
    if name.endswith(".msh"):
        if kw:
            raise OptionError(f"unexpected options for .msh: {sorted(kw)}")
        return _read_msh(path)
    if name.endswith(".vtu"):
        if kw:
            raise OptionError(f"unexpected options for .vtu: {sorted(kw)}")
        return _read_vtu(path)
    if re.fullmatch(r"(MeshNodes_\d+|ConnMat_Ord_1_Ref_\d+)\.bin", name):
        bad = set(kw) - {"ref", "case"}
        if bad:
            raise OptionError(f"unexpected options for SynthAorta data: {sorted(bad)}")
        return _read_synthaorta(path, **kw)
    raise InputError(f"{path}: unknown mesh format (expected .msh, .vtu, MeshNodes_<i>.bin "
                     "or ConnMat_Ord_1_Ref_<r>.bin)")

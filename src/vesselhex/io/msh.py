"""Gmsh .msh writer (4.1 ASCII/binary, 2.2 ASCII/binary) for Lagrange hexahedral meshes.

Physical groups: one 3-D group per volume region (tag = region + 1, name from region_names)
and one 2-D group per boundary tag (tag = bface tag, name from tag_names). In 4.1 files each
group has its own entity (volume entity tag = region + 1, surface entity tag = boundary tag).
Element blocks are grouped by region / boundary tag, but element tags keep the mesh order:
cell c has tag c + 1, boundary quad f has tag ne + f + 1. Big arrays are streamed in chunks.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from vesselhex.errors import OptionError
from vesselhex.io.atomic import atomic_open
from vesselhex.io.ordering import (GMSH_HEX_TYPES, GMSH_QUAD_TYPES, tensor_to_gmsh_hex,
                                   tensor_to_gmsh_quad)
from vesselhex.mesh.hexmesh import HexMesh

CHUNK = 1 << 17  # rows per streamed chunk


# ---------------------------------------------------------------- text formatting
def format_ints(a: np.ndarray) -> bytes:
    """ASCII rows of non-negative integers: (n, m) -> b'a b c\\n...' (vectorised, no per-value
    Python objects). 1-D input gives one value per line."""
    a = np.asarray(a)
    if a.ndim == 1:
        a = a[:, None]
    n, m = a.shape
    v = a.ravel().astype(np.int64, copy=False)
    if v.size == 0:
        return b""
    if v.min() < 0:
        raise ValueError("format_ints: negative value")
    pow10 = 10 ** np.arange(1, 19, dtype=np.int64)
    nd = 1 + np.searchsorted(pow10, v, side="right")  # number of digits
    width = nd + 1
    end = np.cumsum(width) - 1  # position of the separator after each value
    buf = np.empty(int(end[-1]) + 1, dtype=np.uint8)
    sep = np.full(v.size, ord(" "), dtype=np.uint8)
    sep[m - 1::m] = ord("\n")
    buf[end] = sep
    rest = v.copy()
    pos = end - 1
    for d in range(int(nd.max())):
        live = nd > d if d else slice(None)
        idx = pos[live] - d
        buf[idx] = (rest[live] % 10 + 48).astype(np.uint8)
        rest //= 10
    return buf.tobytes()


def format_floats(a: np.ndarray) -> bytes:
    """ASCII rows of floats with 17 significant digits (round-trip exact)."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    n, m = a.shape
    row = " ".join(["%.17g"] * m) + "\n"
    return ((row * n) % tuple(a.ravel().tolist())).encode()


# ---------------------------------------------------------------- plan
@dataclass
class _Block:
    dim: int
    entity: int
    gmsh_type: int
    rows: np.ndarray | slice  # which rows of cells / bfaces
    count: int
    first_tag: int


def _plan(mesh: HexMesh):
    p = mesh.order
    if p not in GMSH_HEX_TYPES:
        raise OptionError(f"gmsh has no Lagrange hexahedron of order {p} (1..9)")
    region = mesh.regions()
    regions = np.unique(region)
    tags = np.unique(mesh.bface_tag) if mesh.bfaces.size else np.zeros(0, np.int32)
    if regions.size and regions.min() < 0:
        raise OptionError("volume regions must be >= 0")
    if tags.size and tags.min() < 1:
        raise OptionError("boundary tags must be >= 1 to become gmsh physical groups")
    blocks = []  # first_tag: offset added to the row index (cells 1, quads ne + 1)
    for r in regions:
        rows = slice(None) if regions.size == 1 else np.flatnonzero(region == r)
        cnt = mesh.n_cells if regions.size == 1 else rows.size
        blocks.append(_Block(3, int(r) + 1, GMSH_HEX_TYPES[p], rows, cnt, 1))
    for t in tags:
        rows = slice(None) if tags.size == 1 else np.flatnonzero(mesh.bface_tag == t)
        cnt = mesh.bfaces.shape[0] if tags.size == 1 else rows.size
        blocks.append(_Block(2, int(t), GMSH_QUAD_TYPES[p], rows, cnt, mesh.n_cells + 1))
    return regions, tags, blocks


def _names(mesh: HexMesh, regions, tags) -> list[tuple[int, int, str]]:
    out = [(3, int(r) + 1, str(mesh.region_names.get(int(r), f"volume_{int(r)}")))
           for r in regions]
    out += [(2, int(t), str(mesh.tag_names.get(int(t), f"boundary_{int(t)}"))) for t in tags]
    for _, _, name in out:
        if '"' in name or "\n" in name:
            raise OptionError(f"physical name {name!r} contains a quote or newline")
    return out


def _entities(mesh: HexMesh, regions, tags):
    """Per volume: (tag, bbox(6), bounding surface tags); per surface: (tag, bbox)."""
    pts = mesh.points
    vols, surfs = [], []
    region = mesh.regions()
    for t in tags:
        nodes = np.unique(mesh.bfaces[mesh.bface_tag == t])
        q = pts[nodes]
        surfs.append((int(t), np.r_[q.min(0), q.max(0)]))
    for r in regions:
        if regions.size == 1:
            vols.append((int(r) + 1, np.r_[pts.min(0), pts.max(0)], [int(t) for t in tags]))
            continue
        mask = np.zeros(mesh.n_points, dtype=bool)
        mask[mesh.cells[region == r].ravel()] = True
        q = pts[mask]
        bound = [int(t) for t in tags if mask[mesh.bfaces[mesh.bface_tag == t][:, 0]].any()]
        vols.append((int(r) + 1, np.r_[q.min(0), q.max(0)], bound))
    return vols, surfs


def _conn_chunks(mesh: HexMesh, b: _Block, chunk: int = CHUNK):
    """Yield (tags (c,), gmsh-ordered 1-based connectivity (c, nn)) in chunks."""
    src = mesh.cells if b.dim == 3 else mesh.bfaces
    perm = tensor_to_gmsh_hex(mesh.order) if b.dim == 3 else tensor_to_gmsh_quad(mesh.order)
    for lo in range(0, b.count, chunk):
        hi = min(lo + chunk, b.count)
        rows = np.arange(lo, hi) if isinstance(b.rows, slice) else b.rows[lo:hi]
        conn = src[lo:hi] if isinstance(b.rows, slice) else src[rows]
        conn = conn[:, perm].astype(np.int64) + 1
        # element tag = 1 + cell index (quads follow the cells): readers restore the order
        yield rows.astype(np.int64) + b.first_tag, conn


# ---------------------------------------------------------------- 4.1
def _write41(fh, mesh: HexMesh, binary: bool) -> None:
    regions, tags, blocks = _plan(mesh)
    names = _names(mesh, regions, tags)
    vols, surfs = _entities(mesh, regions, tags)
    n, ne = mesh.n_points, sum(b.count for b in blocks)
    w = fh.write
    i4 = lambda *x: np.asarray(x, dtype="<i4").tobytes()  # noqa: E731
    u8 = lambda *x: np.asarray(x, dtype="<u8").tobytes()  # noqa: E731
    f8 = lambda x: np.asarray(x, dtype="<f8").tobytes()  # noqa: E731

    if binary:
        w(b"$MeshFormat\n4.1 1 8\n" + i4(1) + b"\n$EndMeshFormat\n")
    else:
        w(b"$MeshFormat\n4.1 0 8\n$EndMeshFormat\n")
    w(b"$PhysicalNames\n%d\n" % len(names))
    for d, t, name in names:
        w(f'{d} {t} "{name}"\n'.encode())
    w(b"$EndPhysicalNames\n$Entities\n")
    if binary:
        w(u8(0, 0, len(surfs), len(vols)))
        for t, bb in surfs:
            w(i4(t) + f8(bb) + u8(1) + i4(t) + u8(0))
        for t, bb, bound in vols:
            w(i4(t) + f8(bb) + u8(1) + i4(t) + u8(len(bound)) + i4(*bound))
        w(b"\n")
    else:
        w(b"0 0 %d %d\n" % (len(surfs), len(vols)))
        for t, bb in surfs:
            w(("%d " % t + " ".join("%.17g" % x for x in bb) + " 1 %d 0\n" % t).encode())
        for t, bb, bound in vols:
            w(("%d " % t + " ".join("%.17g" % x for x in bb) + " 1 %d %d" % (t, len(bound))
               + "".join(" %d" % s for s in bound) + "\n").encode())
    w(b"$EndEntities\n$Nodes\n")
    # All nodes in one block on the first volume entity (gmsh resolves node tags globally).
    vol0 = vols[0][0]
    if binary:
        w(u8(1, n, 1, n) + i4(3, vol0, 0) + u8(n))
        for lo in range(0, n, CHUNK * 8):
            np.arange(lo + 1, min(lo + CHUNK * 8, n) + 1, dtype="<u8").tofile(fh)
        for lo in range(0, n, CHUNK * 8):
            np.ascontiguousarray(mesh.points[lo:lo + CHUNK * 8], dtype="<f8").tofile(fh)
        w(b"\n")
    else:
        w(b"1 %d 1 %d\n3 %d 0 %d\n" % (n, n, vol0, n))
        for lo in range(0, n, CHUNK * 8):
            w(format_ints(np.arange(lo + 1, min(lo + CHUNK * 8, n) + 1)))
        for lo in range(0, n, CHUNK // 4):
            w(format_floats(mesh.points[lo:lo + CHUNK // 4]))
    w(b"$EndNodes\n$Elements\n")
    if binary:
        w(u8(len(blocks), ne, 1, ne))
    else:
        w(b"%d %d 1 %d\n" % (len(blocks), ne, ne))
    for b in blocks:
        if binary:
            w(i4(b.dim, b.entity, b.gmsh_type) + u8(b.count))
        else:
            w(b"%d %d %d %d\n" % (b.dim, b.entity, b.gmsh_type, b.count))
        # ASCII formatting keeps several int64 temporaries: ~1M values per chunk
        chunk = CHUNK if binary else max(1, (1 << 20) // (mesh.cells.shape[1] + 1))
        for etags, conn in _conn_chunks(mesh, b, chunk):
            rows = np.concatenate([etags[:, None], conn], axis=1)
            if binary:
                rows.astype("<u8", copy=False).tofile(fh)
            else:
                w(format_ints(rows))
    if binary:
        w(b"\n")
    w(b"$EndElements\n")


# ---------------------------------------------------------------- 2.2
def _write22(fh, mesh: HexMesh, binary: bool) -> None:
    regions, tags, blocks = _plan(mesh)
    names = _names(mesh, regions, tags)
    n, ne = mesh.n_points, sum(b.count for b in blocks)
    if binary and (n >= 2**31 or ne >= 2**31):
        raise OptionError("msh 2.2 binary uses 32-bit tags: mesh too large, use version 4.1")
    w = fh.write
    if binary:
        w(b"$MeshFormat\n2.2 1 8\n" + np.int32(1).tobytes() + b"\n$EndMeshFormat\n")
    else:
        w(b"$MeshFormat\n2.2 0 8\n$EndMeshFormat\n")
    w(b"$PhysicalNames\n%d\n" % len(names))
    for d, t, name in names:
        w(f'{d} {t} "{name}"\n'.encode())
    w(b"$EndPhysicalNames\n$Nodes\n%d\n" % n)
    node_dt = np.dtype([("tag", "<i4"), ("x", "<f8", (3,))])
    for lo in range(0, n, CHUNK):
        hi = min(lo + CHUNK, n)
        if binary:
            rec = np.empty(hi - lo, dtype=node_dt)
            rec["tag"] = np.arange(lo + 1, hi + 1)
            rec["x"] = mesh.points[lo:hi]
            rec.tofile(fh)
        else:
            tag_txt = format_ints(np.arange(lo + 1, hi + 1)).split(b"\n")
            xyz = format_floats(mesh.points[lo:hi]).split(b"\n")
            w(b"\n".join(t + b" " + x for t, x in zip(tag_txt[:-1], xyz[:-1])) + b"\n")
    if binary:
        w(b"\n")
    w(b"$EndNodes\n$Elements\n%d\n" % ne)
    for b in blocks:
        if binary:
            w(np.array([b.gmsh_type, b.count, 2], dtype="<i4").tobytes())
        chunk = CHUNK if binary else max(1, (1 << 20) // (mesh.cells.shape[1] + 5))
        for etags, conn in _conn_chunks(mesh, b, chunk):
            c = etags.size
            if binary:
                ph = np.full((c, 1), b.entity, dtype=np.int64)
                np.concatenate([etags[:, None], ph, ph, conn], axis=1).astype("<i4").tofile(fh)
            else:
                head = np.empty((c, 5), dtype=np.int64)
                head[:, 0] = etags
                head[:, 1] = b.gmsh_type
                head[:, 2] = 2
                head[:, 3] = b.entity  # physical tag
                head[:, 4] = b.entity  # elementary tag
                w(format_ints(np.concatenate([head, conn], axis=1)))
    if binary:
        w(b"\n")
    w(b"$EndElements\n")


def write_msh(path: str | os.PathLike, mesh: HexMesh, version: str = "4.1",
              binary: bool = False) -> None:
    """Write `mesh` as a gmsh .msh file (version "4.1" or "2.2", ASCII or binary), atomically.

    Hexahedra of order p become gmsh Lagrange hexahedra (types 5, 12, 92..98), boundary quads
    gmsh quadrangles of the same order; see the module docstring for groups and tags."""
    version = str(version)
    if version not in ("4.1", "2.2", "4", "2"):
        raise OptionError(f"unsupported msh version {version!r} (4.1 or 2.2)")
    writer = _write41 if version.startswith("4") else _write22
    with atomic_open(path, "wb") as fh:
        writer(fh, mesh, bool(binary))

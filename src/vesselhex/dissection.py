"""Meshing dissected aortas: each lumen on its own (non-circular block template) and both in one mesh.

mesh_lumen meshes one closed lumen surface along its skeleton chain (blocks.lumen); the surface is
wrapped in an exact signed-distance surface whose plane-constrained projections avoid the cap
triangles (so cap-rim nodes land on the rim). mesh_dissection meshes the true and false lumen of a
synth.Dissection and merges them into one HexMesh with two volume regions (0 true_lumen,
1 false_lumen) and boundary tags named <lumen>_wall, <lumen>_inlet, <lumen>_outlet.
"""
from __future__ import annotations

import numpy as np

from vesselhex.blocks.lumen import build_lumen_blocks
from vesselhex.blocks.structure import FACE_CAP0, FACE_WALL, BlockStructure
from vesselhex.errors import InputError
from vesselhex.implicit.sdf import SignedDistanceSurface
from vesselhex.mesh.generate import generate_mesh
from vesselhex.mesh.hexmesh import HexMesh
from vesselhex.skeleton.graph import Skeleton

LUMINA = ("true_lumen", "false_lumen")


def cap_faces(V: np.ndarray, F: np.ndarray, caps: list[dict], rel_tol: float = 1e-7) -> np.ndarray:
    """(j,) ids of the triangles lying in one of the cap planes (all three corners within rel_tol x
    the bounding-box diagonal of the plane, normal parallel to the cap normal)."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    tol = rel_tol * float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    mask = np.zeros(len(F), dtype=bool)
    for c in caps or []:
        cn = np.asarray(c["normal"], dtype=float)
        cn = cn / np.linalg.norm(cn)
        dist = np.abs((V - np.asarray(c["centre"], dtype=float)) @ cn)
        mask |= np.all(dist[F] <= tol, axis=1) & (np.abs(n @ cn) > 0.999)
    return np.flatnonzero(mask)


def lumen_surface(V: np.ndarray, F: np.ndarray, caps: list[dict] | None) -> SignedDistanceSurface:
    """Signed distance to the lumen triangles; plane-constrained projections use the wall triangles."""
    cf = cap_faces(V, F, caps) if caps else np.zeros(0, dtype=np.int64)
    wall = np.setdiff1d(np.arange(len(F)), cf) if cf.size else None
    return SignedDistanceSurface(V, F, wall_faces=wall)


def _named(mesh: HexMesh, name: str | None) -> HexMesh:
    if name is None:
        return mesh
    mesh.region_names = {0: name}
    mesh.tag_names = {t: f"{name}_{n}" for t, n in mesh.tag_names.items()}
    return mesh


def mesh_lumen(
    V: np.ndarray,
    F: np.ndarray,
    skeleton: Skeleton,
    caps: list[dict] | None,
    order: int = 2,
    n_el: int = 1,
    name: str | None = None,
    return_sections: bool = False,
    **block_kw,
) -> tuple[BlockStructure, HexMesh]:
    """Mesh one unbranched lumen.

    V (nv, 3), F (nf, 3): closed, outward-oriented surface (mm); skeleton: chain through the lumen;
    caps: [{"name", "centre", "normal" (outward)}] planar end caps (or None: planes perpendicular to
    the end segments). order, n_el: Lagrange order and elements per block edge. name: if given,
    the volume's physical name and the prefix of its boundary tag names ("<name>_wall", ...).
    block_kw go to blocks.lumen.build_lumen_blocks. Returns (blocks, mesh), plus the section
    diagnostics (blocks.lumen.LumenSections) when return_sections.
    """
    surface = lumen_surface(V, F, caps)
    blocks, sections = build_lumen_blocks(skeleton, V, F, surface, caps=caps, return_sections=True, **block_kw)
    mesh = generate_mesh(blocks, surface, order=order, n_el=n_el)
    if return_sections:
        return blocks, _named(mesh, name), sections
    return blocks, _named(mesh, name)


def merge_meshes(meshes: list[HexMesh], names: list[str]) -> HexMesh:
    """One HexMesh from several single-region meshes of the same order (nodes not shared):
    region r = meshes[r], named names[r]; boundary tags renumbered (wall first, then caps, per
    mesh) and named "<names[r]>_<tag name>" (names that already carry that prefix are kept)."""
    if len(meshes) != len(names) or not meshes:
        raise InputError("merge_meshes needs one name per mesh")
    p = meshes[0].order
    if any(m.order != p for m in meshes):
        raise InputError("merge_meshes: all meshes must have the same order")
    pts, cells, cblock, creg, bf, bt = [], [], [], [], [], []
    tag_names: dict[int, str] = {}
    off, boff, next_tag = 0, 0, FACE_WALL
    for r, (m, nm) in enumerate(zip(meshes, names)):
        pts.append(m.points)
        cells.append(m.cells.astype(np.int64) + off)
        cblock.append(m.cell_block.astype(np.int64) + boff)
        creg.append(np.full(m.n_cells, r, dtype=np.int32))
        bf.append(m.bfaces.astype(np.int64) + off)
        old = sorted(np.unique(m.bface_tag).tolist(), key=lambda t: (t != FACE_WALL, t))
        remap = {}
        for t in old:
            remap[t] = next_tag
            base = m.tag_names.get(t, "wall" if t == FACE_WALL else f"cap_{t - FACE_CAP0}")
            tag_names[next_tag] = base if base.startswith(f"{nm}_") else f"{nm}_{base}"
            next_tag += 1
        lut = np.zeros(max(old) + 1 if old else 1, dtype=np.int32)
        for t, nt in remap.items():
            lut[t] = nt
        bt.append(lut[m.bface_tag])
        off += m.n_points
        boff += int(m.cell_block.max()) + 1 if m.n_cells else 0
    npts = off
    idt = np.int32 if npts < 2**31 - 1 else np.int64
    return HexMesh(
        points=np.concatenate(pts),
        cells=np.concatenate(cells).astype(idt),
        order=p,
        cell_block=np.concatenate(cblock).astype(np.int32),
        bfaces=np.concatenate(bf).astype(idt),
        bface_tag=np.concatenate(bt).astype(np.int32),
        tag_names=tag_names,
        cell_region=np.concatenate(creg),
        region_names={r: nm for r, nm in enumerate(names)},
    )


def guide_normals(guide: Skeleton, points: np.ndarray) -> np.ndarray:
    """(n, 3) unit direction of the guide chain (bisector of its segments) at its point nearest
    to each of points (n, 3): section normals for a lumen that runs along the guide's vessel."""
    from vesselhex.blocks.lumen import chain_order

    order = chain_order(guide)
    P = guide.points[order]
    t = np.diff(P, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.vstack([t[:1], t[:-1] + t[1:], t[-1:]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    from scipy.spatial import cKDTree

    _, j = cKDTree(P).query(np.asarray(points, dtype=np.float64))
    return n[j]


def mesh_dissection_lumina(dissection, order: int = 2, n_el: int = 1, follow_true: bool = True,
                           return_sections: bool = False, **block_kw) -> dict[str, tuple]:
    """{"true_lumen": (blocks, mesh), "false_lumen": (blocks, mesh)}, each mesh named after its lumen
    (triples with the section diagnostics when return_sections).
    follow_true: the false lumen's section planes are perpendicular to the true lumen's skeleton
    (the aorta's axis) rather than to its own, which winds around the true lumen."""
    out = {}
    tsk, fsk = dissection.true_skeleton, dissection.false_skeleton
    for name, surf, sk, nrm in ((LUMINA[0], dissection.true_lumen, tsk, None),
                                (LUMINA[1], dissection.false_lumen, fsk, guide_normals(tsk, fsk.points))):
        kw = dict(block_kw)
        if nrm is not None and follow_true:
            kw.setdefault("normals", nrm)
        out[name] = mesh_lumen(surf[0], surf[1], sk, dissection.caps.get(name), order=order, n_el=n_el, name=name,
                               return_sections=return_sections, **kw)
    return out


def mesh_dissection(dissection, order: int = 2, n_el: int = 1, follow_true: bool = True, **block_kw) -> HexMesh:
    """Both lumina of a synth.Dissection in one HexMesh: regions 0 true_lumen / 1 false_lumen,
    boundary tags true_lumen_wall, true_lumen_inlet, true_lumen_outlet, false_lumen_wall, ..."""
    parts = mesh_dissection_lumina(dissection, order=order, n_el=n_el, follow_true=follow_true, **block_kw)
    return merge_meshes([parts[n][1] for n in LUMINA], list(LUMINA))

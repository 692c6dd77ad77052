"""Small structured meshes for tests: the unit cube, optionally warped (still valid)."""
from __future__ import annotations

import numpy as np

from vesselhex.io.ordering import hex_face_nodes
from vesselhex.mesh.hexmesh import HexMesh

TAG_NAMES = {1: "wall", 2: "inlet", 3: "outlet_1"}


def structured_hex_mesh(n: int, order: int, warp: float = 0.0, bend: float = 0.0,
                        n_regions: int = 1) -> HexMesh:
    """n^3 Lagrange hexahedra of order `order` filling the unit cube.

    warp: interior bulge  d = warp/pi * sin(pi x) sin(pi y) sin(pi z) * (1, -0.7, 0.5); it
          vanishes on the boundary, so the mesh volume stays exactly 1; valid for warp < ~0.7.
    bend: volume-preserving shear z += bend * x^2 (curved boundary; exact for order >= 2).
    n_regions: cells split into slabs along x, region r named 'lumen_<r>'.
    Boundary quads: x=0 'inlet' (2), x=1 'outlet_1' (3), the other four faces 'wall' (1).
    cell_block: octant of the cube (0..7)."""
    p = order
    m = n * p + 1
    x = np.linspace(0.0, 1.0, m)
    Z, Y, X = np.meshgrid(x, x, x, indexing="ij")  # global node (I, J, K) -> I + m J + m^2 K
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    if warp:
        s = np.prod(np.sin(np.pi * pts), axis=1) * (warp / np.pi)
        pts = pts + s[:, None] * np.array([1.0, -0.7, 0.5])
    if bend:
        pts[:, 2] += bend * pts[:, 0] ** 2
    idx_t = np.int32 if m**3 < 2**31 else np.int64
    e = np.arange(n)
    ek, ej, ei = (a.ravel() for a in np.meshgrid(e, e, e, indexing="ij"))
    loc = np.arange(p + 1)
    lk, lj, li = (a.ravel() for a in np.meshgrid(loc, loc, loc, indexing="ij"))
    I = ei[:, None] * p + li[None, :]
    J = ej[:, None] * p + lj[None, :]
    K = ek[:, None] * p + lk[None, :]
    cells = (I + m * J + m * m * K).astype(idx_t)
    half = max(n // 2, 1)
    block = ((ei >= half) + 2 * (ej >= half) + 4 * (ek >= half)).astype(np.int32)

    fnodes = hex_face_nodes(p)
    bf, tags = [], []
    for f, (axis, side) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]):
        eidx = (ei, ej, ek)[axis]
        sel = eidx == (0 if side == 0 else n - 1)
        bf.append(cells[sel][:, fnodes[f]])
        tag = {(0, 0): 2, (0, 1): 3}.get((axis, side), 1)
        tags.append(np.full(int(sel.sum()), tag, dtype=np.int32))
    region = None
    names = {0: "volume"}
    if n_regions > 1:
        region = np.minimum(ei * n_regions // n, n_regions - 1).astype(np.int32)
        names = {r: f"lumen_{r}" for r in range(n_regions)}
    return HexMesh(points=pts, cells=cells, order=p, cell_block=block,
                   bfaces=np.concatenate(bf), bface_tag=np.concatenate(tags),
                   tag_names=dict(TAG_NAMES), cell_region=region, region_names=names)


def tube(R: float = 1.0, L: float = 6.0, n: int = 24, m: int = 12, z0: float = 0.0, shift=(0.0, 0.0, 0.0),
         capped: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated cylinder along z from z0 to z0 + L (radius R, n vertices around, m rings),
    outward oriented; open at both ends, or closed by a fan cap from each end's centre."""
    th = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    z = z0 + np.linspace(0.0, L, m)
    V = np.stack([np.tile(R * np.cos(th), m), np.tile(R * np.sin(th), m), np.repeat(z, n)], axis=1)
    i = np.arange(m - 1)[:, None] * n
    j = np.arange(n)[None, :]
    jn = (j + 1) % n
    a, b, c, d = (i + j).ravel(), (i + jn).ravel(), (i + n + jn).ravel(), (i + n + j).ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    if capped:
        V = np.vstack([V, [0, 0, z0], [0, 0, z0 + L]])
        c0, c1 = len(V) - 2, len(V) - 1
        j, jn = j.ravel(), jn.ravel()
        F = np.concatenate([F, np.stack([np.full(n, c0), jn, j], 1),
                            np.stack([np.full(n, c1), (m - 1) * n + j, (m - 1) * n + jn], 1)])
    return V + np.asarray(shift), F

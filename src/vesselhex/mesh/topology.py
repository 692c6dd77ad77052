"""Topological numbering of a block structure: vertices, edges, faces, and the global node ids.

Every shared node is created exactly once by topology, never by geometric de-duplication.

Canonical orientations
- Global edge: runs from its smaller to its larger vertex id.
- Global face: canonical corners (c0, c1, c2, c3): c0 is the smallest vertex id, c1 the smaller of
  c0's two neighbours on the face, c2 opposite c0, c3 the other neighbour. Canonical face coordinates
  (A, B) have c0 = (0,0), c1 = (1,0), c2 = (1,1), c3 = (0,1). Its boundary edges, in the order the
  quad transfinite map takes them: E0 = c0->c1 (B=0), E1 = c1->c2 (A=1), E2 = c3->c2 (B=1),
  E3 = c0->c3 (A=0).
- A block's local face f has local (a, b) axes (see blocks.structure.HEX_FACES). Its transform to the
  canonical frame: optionally reverse a (flip_a), optionally reverse b (flip_b), then optionally
  swap: (A, B) = (b', a') if swap else (a', b').

Node numbering for n_edge = n nodes per edge, m = n - 2:
    [used vertices | edge interiors (ne*m) | face interiors (nf*m^2) | block interiors (nb*m^3)]
edge g interior node t (canonical, 1..n-2):          edge_base + g*m + (t-1)
face g interior node (I, J) (canonical, 1..n-2):     face_base + g*m^2 + (I-1) + m*(J-1)
block b interior node (i, j, k) (local, 1..n-2):     block_base + b*m^3 + (i-1) + m*(j-1) + m^2*(k-1)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vesselhex.blocks.structure import (
    FACE_CAP0,
    FACE_INTERIOR,
    FACE_WALL,
    HEX_EDGES,
    HEX_FACES,
    BlockStructure,
)
from vesselhex.errors import MeshingError

# Block-local corner coordinates (xi, eta, zeta) of the 8 corners.
CORNER_COORDS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
    dtype=np.int64,
)
# Axis (0 xi, 1 eta, 2 zeta) each local edge runs along.
EDGE_AXIS = np.argmax(CORNER_COORDS[HEX_EDGES[:, 1]] - CORNER_COORDS[HEX_EDGES[:, 0]], axis=1)
# Face f is normal to axis FACE_AXIS[f] at side FACE_SIDE[f]; (a, b) are the other two axes in order.
FACE_AXIS = np.array([0, 0, 1, 1, 2, 2])
FACE_SIDE = np.array([0, 1, 0, 1, 0, 1])
FACE_AB = np.array([[1, 2], [1, 2], [0, 2], [0, 2], [0, 1], [0, 1]])
# Faces whose (a x b) points into the block: boundary quads of these are transposed to face outward.
FACE_INWARD = np.array([True, False, False, True, True, False])


@dataclass
class Topology:
    """Unique topological entities of a block structure (all ids refer to blocks.vertices).

    vertex_ids:      (nvu,) original ids of the used vertices; vertex node id = position here.
    vertex_node:     (nv,) node id of each original vertex, -1 if no block uses it.
    edges:           (ne, 2) vertex ids (lo, hi): canonical direction lo -> hi.
    faces:           (nf, 4) vertex ids of canonical corners c0..c3.
    face_tag:        (nf,) int32 tag (FACE_INTERIOR for faces between two blocks).
    face_blocks:     (nf, 2) block ids sharing the face (second = -1 on the boundary).
    face_edges:      (nf, 4) global edge ids of E0..E3; face_edge_flip: (nf, 4) bool, True where
                     E_k runs against the edge's canonical direction.
    block_edges:     (nb, 12) global edge of each local edge; block_edge_flip: (nb, 12) bool.
    block_faces:     (nb, 6) global face of each local face.
    face_flip_a, face_flip_b, face_swap: (nb, 6) bool, local (a, b) -> canonical (A, B) transform.
    edge_wall:       (ne,) bool, edge of a wall face; edge_cap: (ne,) int cap index or -1
                     (edge of a cap face); edge_rim = edge_wall & (edge_cap >= 0).
    vertex_wall:     (nv,) bool; vertex_cap: (nv,) int cap index or -1.
    block_corners:   (nb, 8) corner vertex ids (blocks.hexes).
    """

    n_vertices_total: int
    vertex_ids: np.ndarray
    vertex_node: np.ndarray
    edges: np.ndarray
    faces: np.ndarray
    face_tag: np.ndarray
    face_blocks: np.ndarray
    face_edges: np.ndarray
    face_edge_flip: np.ndarray
    block_edges: np.ndarray
    block_edge_flip: np.ndarray
    block_faces: np.ndarray
    face_flip_a: np.ndarray
    face_flip_b: np.ndarray
    face_swap: np.ndarray
    edge_wall: np.ndarray
    edge_cap: np.ndarray
    vertex_wall: np.ndarray
    vertex_cap: np.ndarray
    block_corners: np.ndarray

    @property
    def n_blocks(self) -> int:
        return int(self.block_faces.shape[0])

    @property
    def n_used_vertices(self) -> int:
        return int(self.vertex_ids.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def edge_rim(self) -> np.ndarray:
        return self.edge_wall & (self.edge_cap >= 0)

    @property
    def face_wall(self) -> np.ndarray:
        return self.face_tag == FACE_WALL

    def layout(self, n_edge: int) -> "NodeLayout":
        return NodeLayout.of(self, n_edge)


@dataclass(frozen=True)
class NodeLayout:
    """Offsets of the node-id ranges for n_edge nodes per block edge."""

    n_edge: int
    edge_base: int
    face_base: int
    block_base: int
    n_nodes: int

    @staticmethod
    def of(topo: Topology, n_edge: int) -> "NodeLayout":
        m = n_edge - 2
        eb = topo.n_used_vertices
        fb = eb + topo.n_edges * m
        bb = fb + topo.n_faces * m * m
        return NodeLayout(n_edge, eb, fb, bb, bb + topo.n_blocks * m**3)

    @property
    def dtype(self) -> type:
        return np.int32 if self.n_nodes <= np.iinfo(np.int32).max else np.int64


def _check_input(blocks: BlockStructure) -> tuple[np.ndarray, np.ndarray]:
    hexes = np.asarray(blocks.hexes)
    tags = np.asarray(blocks.face_tags)
    nv = int(np.asarray(blocks.vertices).shape[0])
    if hexes.ndim != 2 or hexes.shape[1] != 8:
        raise MeshingError(f"block hexes must have shape (nb, 8), got {hexes.shape}")
    if tags.shape != (hexes.shape[0], 6):
        raise MeshingError(f"face_tags must have shape ({hexes.shape[0]}, 6), got {tags.shape}")
    verts = np.asarray(blocks.vertices)
    if verts.ndim != 2 or verts.shape[1] != 3 or not np.all(np.isfinite(verts)):
        raise MeshingError("block vertices must be a finite (nv, 3) array")
    if hexes.shape[0] == 0:
        raise MeshingError("the block structure has no blocks")
    if hexes.min() < 0 or hexes.max() >= nv:
        raise MeshingError("block corner ids out of range of the vertex array")
    s = np.sort(hexes, axis=1)
    bad = np.flatnonzero(np.any(s[:, 1:] == s[:, :-1], axis=1))
    if bad.size:
        raise MeshingError(f"{bad.size} degenerate block(s) with a repeated corner: blocks {format_ids(bad)}")
    return hexes.astype(np.int64), tags.astype(np.int64)


def format_ids(a: np.ndarray, k: int = 10) -> str:
    a = np.unique(np.asarray(a))
    s = ", ".join(str(int(x)) for x in a[:k])
    return s + (f", ... ({a.size} in all)" if a.size > k else "")


def _canonical_face(c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """c: (n, 4) corners in cyclic (a, b) order. Returns canonical corners (n, 4), position k of c0
    in c (n,), and whether c1 is the *next* corner in the cycle (n,) bool."""
    n = c.shape[0]
    k = np.argmin(c, axis=1)
    r = np.arange(n)
    nxt = c[r, (k + 1) % 4]
    prv = c[r, (k + 3) % 4]
    fwd = nxt < prv
    step = np.where(fwd, 1, 3)
    canon = np.stack([c[r, (k + q * step) % 4] for q in range(4)], axis=1)
    return canon, k, fwd


def build_topology(blocks: BlockStructure) -> Topology:
    """Number the entities of `blocks` and validate conformity (raises MeshingError)."""
    hexes, tags = _check_input(blocks)
    nb = hexes.shape[0]
    nv = int(np.asarray(blocks.vertices).shape[0])

    # --- vertices
    used = np.zeros(nv, dtype=bool)
    used[hexes.ravel()] = True
    vertex_ids = np.flatnonzero(used)
    vertex_node = np.full(nv, -1, dtype=np.int64)
    vertex_node[vertex_ids] = np.arange(vertex_ids.size)

    # --- edges
    le = hexes[:, HEX_EDGES]  # (nb, 12, 2)
    lo = le.min(axis=2)
    hi = le.max(axis=2)
    key = (lo * nv + hi).ravel()
    ukey, inv = np.unique(key, return_inverse=True)
    edges = np.stack([ukey // nv, ukey % nv], axis=1)
    block_edges = inv.reshape(nb, 12)
    block_edge_flip = le[:, :, 0] > le[:, :, 1]

    # --- faces
    lf = hexes[:, HEX_FACES].reshape(nb * 6, 4)  # (nb*6, 4) in local (a,b) cyclic order
    canon, k, fwd = _canonical_face(lf)
    fkey = np.sort(lf, axis=1)
    ufk, finv, fcount = np.unique(fkey, axis=0, return_inverse=True, return_counts=True)
    finv = finv.ravel()
    nf = ufk.shape[0]
    loc_block = np.repeat(np.arange(nb), 6)
    over = np.flatnonzero(fcount > 2)
    if over.size:
        bad = loc_block[np.isin(finv, over)]
        raise MeshingError(f"{over.size} face(s) shared by more than two blocks: blocks {format_ids(bad)}")
    # All local faces mapped to the same global face must agree on its canonical corners.
    faces = np.empty((nf, 4), dtype=np.int64)
    faces[finv] = canon
    mism = np.any(faces[finv] != canon, axis=1)
    if mism.any():
        raise MeshingError(
            f"{int(mism.sum())} block face(s) share four vertices with another face in a twisted order: "
            f"blocks {format_ids(loc_block[mism])}"
        )
    ltag = tags.ravel()
    bound = fcount[finv] == 1
    bad = bound & (ltag == FACE_INTERIOR)
    if bad.any():
        raise MeshingError(
            f"{int(bad.sum())} boundary block face(s) tagged interior: blocks {format_ids(loc_block[bad])}"
        )
    bad = ~bound & (ltag != FACE_INTERIOR)
    if bad.any():
        raise MeshingError(
            f"{int(bad.sum())} interior block face(s) (shared by two blocks) tagged as boundary: "
            f"blocks {format_ids(loc_block[bad])}"
        )
    bad = (ltag != FACE_INTERIOR) & (ltag != FACE_WALL) & (ltag < FACE_CAP0)
    ncap = int(np.asarray(blocks.cap_normal).reshape(-1, 3).shape[0])
    bad |= ltag >= FACE_CAP0 + ncap
    if bad.any():
        raise MeshingError(f"{int(bad.sum())} block face(s) with an unknown tag: blocks {format_ids(loc_block[bad])}")
    face_tag = np.zeros(nf, dtype=np.int32)
    face_tag[finv] = ltag
    face_blocks = np.full((nf, 2), -1, dtype=np.int64)
    order = np.argsort(finv, kind="stable")
    sf = finv[order]
    first = np.ones(sf.size, dtype=bool)
    first[1:] = sf[1:] != sf[:-1]
    face_blocks[sf[first], 0] = loc_block[order[first]]
    face_blocks[sf[~first], 1] = loc_block[order[~first]]

    # Local (a,b) -> canonical (A,B): c0 sits at local corner k; its (a,b) coordinates decide the
    # flips; the canonical A axis runs along local a iff c1 differs from c0 in a.
    corner_ab = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
    c0ab = corner_ab[k]
    c1ab = corner_ab[np.where(fwd, (k + 1) % 4, (k + 3) % 4)]
    face_flip_a = (c0ab[:, 0] == 1).reshape(nb, 6)
    face_flip_b = (c0ab[:, 1] == 1).reshape(nb, 6)
    face_swap = (c1ab[:, 0] == c0ab[:, 0]).reshape(nb, 6)
    block_faces = finv.reshape(nb, 6)

    # --- face boundary edges E0..E3 in canonical face frame
    fe_from = faces[:, [0, 1, 3, 0]]
    fe_to = faces[:, [1, 2, 2, 3]]
    fe_key = np.minimum(fe_from, fe_to) * nv + np.maximum(fe_from, fe_to)
    face_edges = np.searchsorted(ukey, fe_key)
    face_edge_flip = fe_from > fe_to

    # --- wall / cap flags
    edge_wall = np.zeros(edges.shape[0], dtype=bool)
    edge_cap = np.full(edges.shape[0], -1, dtype=np.int64)
    vertex_wall = np.zeros(nv, dtype=bool)
    vertex_cap = np.full(nv, -1, dtype=np.int64)
    wf = face_tag == FACE_WALL
    edge_wall[face_edges[wf].ravel()] = True
    vertex_wall[faces[wf].ravel()] = True
    cf = face_tag >= FACE_CAP0
    cap_of_face = face_tag[cf].astype(np.int64) - FACE_CAP0
    edge_cap[face_edges[cf].ravel()] = np.repeat(cap_of_face, 4)
    vertex_cap[faces[cf].ravel()] = np.repeat(cap_of_face, 4)

    return Topology(
        n_vertices_total=nv,
        vertex_ids=vertex_ids,
        vertex_node=vertex_node,
        edges=edges,
        faces=faces,
        face_tag=face_tag,
        face_blocks=face_blocks,
        face_edges=face_edges,
        face_edge_flip=face_edge_flip,
        block_edges=block_edges,
        block_edge_flip=block_edge_flip,
        block_faces=block_faces,
        face_flip_a=face_flip_a,
        face_flip_b=face_flip_b,
        face_swap=face_swap,
        edge_wall=edge_wall,
        edge_cap=edge_cap,
        vertex_wall=vertex_wall,
        vertex_cap=vertex_cap,
        block_corners=hexes,
    )


def local_to_canonical(
    ia: np.ndarray, ib: np.ndarray, flip_a: np.ndarray, flip_b: np.ndarray, swap: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Map local face node indices (ia, ib) to canonical (I, J); all arguments broadcast."""
    a2 = np.where(flip_a, n - 1 - ia, ia)
    b2 = np.where(flip_b, n - 1 - ib, ib)
    return np.where(swap, b2, a2), np.where(swap, a2, b2)


def block_node_ids(topo: Topology, n_edge: int, blocks: np.ndarray | slice | None = None) -> np.ndarray:
    """(nbc, n, n, n) global node ids of the selected blocks, indexed [block, i, j, k] (xi, eta, zeta).

    Vectorised over blocks: loops only over the 8 corners, 12 edges and 6 faces.
    """
    lay = topo.layout(n_edge)
    n, m = n_edge, n_edge - 2
    sel = np.arange(topo.n_blocks)[blocks if blocks is not None else slice(None)]
    nbc = sel.size
    out = np.empty((nbc, n, n, n), dtype=lay.dtype)
    # interiors
    if m > 0:
        loc = np.arange(m**3).reshape(m, m, m).transpose(2, 1, 0)  # [i,j,k] -> i + m j + m^2 k
        out[:, 1:-1, 1:-1, 1:-1] = lay.block_base + sel[:, None, None, None] * m**3 + loc[None]
    # faces
    if m > 0:
        ia = np.arange(1, n - 1)[:, None]
        ib = np.arange(1, n - 1)[None, :]
        for f in range(6):
            g = topo.block_faces[sel, f][:, None, None]
            I, J = local_to_canonical(
                ia[None], ib[None],
                topo.face_flip_a[sel, f][:, None, None],
                topo.face_flip_b[sel, f][:, None, None],
                topo.face_swap[sel, f][:, None, None], n,
            )
            ids = lay.face_base + g * m * m + (I - 1) + m * (J - 1)
            idx = [slice(None)] * 4
            idx[1 + FACE_AXIS[f]] = 0 if FACE_SIDE[f] == 0 else n - 1
            a_ax, b_ax = FACE_AB[f]
            idx[1 + a_ax] = slice(1, n - 1)
            idx[1 + b_ax] = slice(1, n - 1)
            out[tuple(idx)] = ids
    # edges
    if m > 0:
        t = np.arange(1, n - 1)[None, :]
        for e in range(12):
            g = topo.block_edges[sel, e][:, None]
            tc = np.where(topo.block_edge_flip[sel, e][:, None], n - 1 - t, t)
            ids = lay.edge_base + g * m + (tc - 1)
            c = CORNER_COORDS[HEX_EDGES[e, 0]]
            idx: list = [slice(None)] + [0 if c[d] == 0 else n - 1 for d in range(3)]
            idx[1 + EDGE_AXIS[e]] = slice(1, n - 1)
            out[tuple(idx)] = ids
    # corners
    hexes = topo.block_corners[sel]
    for c in range(8):
        cc = CORNER_COORDS[c] * (n - 1)
        out[:, cc[0], cc[1], cc[2]] = topo.vertex_node[hexes[:, c]]
    return out


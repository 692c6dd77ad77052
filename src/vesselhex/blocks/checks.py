"""Checks and topology of block structures (shared by every block template)."""
from __future__ import annotations

import numpy as np

from vesselhex.blocks.structure import FACE_CAP0, FACE_INTERIOR, FACE_WALL, HEX_FACES

# For each corner: the three neighbouring corners along +xi, +eta, +zeta (or - where the corner is
# on the + side; the sign keeps the frame right-handed).
_CORNER_NB = np.array([[1, 3, 4], [0, 2, 5], [3, 1, 6], [2, 0, 7], [5, 7, 0], [4, 6, 1], [7, 5, 2], [6, 4, 3]])
_CORNER_SIGN = np.array([1, -1, 1, -1, -1, 1, -1, 1], dtype=float)
_CHUNK = 4096  # blocks per chunk in corner_jacobians


def corner_jacobians(V: np.ndarray, H: np.ndarray, scaled: bool = True) -> np.ndarray:
    """(nb, 8) Jacobian determinants of the trilinear map at the 8 corners of each block
    (scaled by the edge lengths when `scaled`: the Verdict corner values)."""
    out = np.empty((len(H), 8))
    for lo in range(0, len(H), _CHUNK):  # chunks: the (c, 8, 3, 3) temporaries stay in cache
        X = V[H[lo:lo + _CHUNK]]  # (c, 8, 3)
        e = X[:, _CORNER_NB, :] - X[:, :, None, :]  # (c, 8, 3, 3): edges leaving each corner
        if scaled:
            e = e / np.maximum(np.linalg.norm(e, axis=3, keepdims=True), 1e-300)
        out[lo:lo + _CHUNK] = np.einsum("ijk,ijk->ij", e[:, :, 0], np.cross(e[:, :, 1], e[:, :, 2])) * _CORNER_SIGN
    return out


def face_keys(H: np.ndarray) -> np.ndarray:
    """(nb*6, 4) sorted corner ids of every local block face."""
    return np.sort(H[:, HEX_FACES].reshape(-1, 4), axis=1)


def tag_faces(H: np.ndarray, vertex_cap: np.ndarray) -> np.ndarray:
    """(nb, 6) face tags from topology: faces used by two blocks are interior; boundary faces
    whose four corners all belong to cap k get FACE_CAP0 + k, the others FACE_WALL."""
    keys = face_keys(H)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if np.any(counts > 2):
        raise ValueError(f"{int((counts > 2).sum())} block face(s) shared by more than two blocks")
    boundary = counts[inv] == 1
    tags = np.full(len(keys), FACE_INTERIOR, dtype=np.int32)
    caps = vertex_cap[H[:, HEX_FACES].reshape(-1, 4)]
    is_cap = boundary & np.all(caps == caps[:, :1], axis=1) & (caps[:, 0] >= 0)
    tags[boundary] = FACE_WALL
    tags[is_cap] = FACE_CAP0 + caps[is_cap, 0]
    return tags.reshape(-1, 6)


def boundary_euler(H: np.ndarray, face_tags: np.ndarray) -> int:
    """Euler characteristic V - E + F of the boundary quad surface (2 for a closed sphere-like one)."""
    quads = H[:, HEX_FACES][face_tags != FACE_INTERIOR]
    edges = np.sort(np.stack([quads, np.roll(quads, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    ue, ec = np.unique(edges, axis=0, return_counts=True)
    if np.any(ec != 2):
        return -10**9  # open or non-manifold boundary
    return len(np.unique(quads)) - len(ue) + len(quads)


def block_volume(V: np.ndarray, H: np.ndarray) -> float:
    """Volume of the trilinear blocks (2x2x2 Gauss quadrature is exact for trilinear maps)."""
    g = np.array([0.5 - 0.5 / np.sqrt(3), 0.5 + 0.5 / np.sqrt(3)])
    X = V[H]
    vol = 0.0
    for a in g:
        for b in g:
            for c in g:
                # derivatives of trilinear shape functions at (a, b, c)
                xi = np.array([[-(1 - b) * (1 - c), (1 - b) * (1 - c), b * (1 - c), -b * (1 - c),
                                -(1 - b) * c, (1 - b) * c, b * c, -b * c],
                               [-(1 - a) * (1 - c), -a * (1 - c), a * (1 - c), (1 - a) * (1 - c),
                                -(1 - a) * c, -a * c, a * c, (1 - a) * c],
                               [-(1 - a) * (1 - b), -a * (1 - b), -a * b, -(1 - a) * b,
                                (1 - a) * (1 - b), a * (1 - b), a * b, (1 - a) * b]])
                J = np.einsum("dk,nkx->nxd", xi, X)
                vol += np.linalg.det(J).sum() / 8.0
    return float(vol)

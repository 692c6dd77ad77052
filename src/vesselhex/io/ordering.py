"""Node orderings: our tensor-lexicographic order <-> gmsh and VTK Lagrange orders.

Our order (see `vesselhex.mesh.hexmesh`): local node (i, j, k) of an order-p hexahedron is
column i + (p+1) j + (p+1)^2 k; quads likewise with (a, b) -> a + (p+1) b.

Every permutation here is an int array `perm` with `other_conn = tensor_conn[:, perm]`, i.e.
perm[m] is the tensor index of the node that the other format lists at position m. The
inverse (`np.argsort(perm)`) maps the other way: `tensor_conn = other_conn[:, inv]`.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from vesselhex.errors import OptionError

# gmsh Lagrange element types by order (index = order).
GMSH_HEX_TYPES = {1: 5, 2: 12, 3: 92, 4: 93, 5: 94, 6: 95, 7: 96, 8: 97, 9: 98}
GMSH_QUAD_TYPES = {1: 3, 2: 10, 3: 36, 4: 37, 5: 38, 6: 47, 7: 48, 8: 49, 9: 50, 10: 51}
GMSH_HEX_ORDER = {t: p for p, t in GMSH_HEX_TYPES.items()}
GMSH_QUAD_ORDER = {t: p for p, t in GMSH_QUAD_TYPES.items()}

VTK_QUAD = 9
VTK_HEXAHEDRON = 12
VTK_LAGRANGE_QUADRILATERAL = 70
VTK_LAGRANGE_HEXAHEDRON = 72

# Unit-cube corners in the order gmsh and VTK share (counter-clockwise bottom, then top).
_HEX_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]
)
_QUAD_CORNERS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])

# gmsh: edges run from their first to their second corner; face corners give the face's
# local frame (origin, u towards the 2nd corner, v towards the 4th).
_GMSH_HEX_EDGES = [(0, 1), (0, 3), (0, 4), (1, 2), (1, 5), (2, 3),
                   (2, 6), (3, 7), (4, 5), (4, 7), (5, 6), (6, 7)]
_GMSH_HEX_FACES = [(0, 3, 2, 1), (0, 1, 5, 4), (0, 4, 7, 3),
                   (1, 2, 6, 5), (2, 3, 7, 6), (4, 5, 6, 7)]
_GMSH_QUAD_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0)]

# VTK >= 9.1 (file version 2.2): edges in the + direction of their parameter.
_VTK_HEX_EDGES = [(0, 1), (1, 2), (3, 2), (0, 3), (4, 5), (5, 6),
                  (7, 6), (4, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
_VTK_QUAD_EDGES = [(0, 1), (1, 2), (3, 2), (0, 3)]


def _check_order(p: int, pmax: int | None = None) -> None:
    if int(p) != p or p < 1 or (pmax is not None and p > pmax):
        raise OptionError(f"unsupported element order {p!r} (1..{pmax or 'any'})")


def _edge_interior(c0: np.ndarray, c1: np.ndarray, p: int) -> list[np.ndarray]:
    """Integer grid points strictly between corner grid points c0 and c1, from c0."""
    step = (c1 - c0) // p
    return [c0 + t * step for t in range(1, p)]


def gmsh_quad_ijk(p: int) -> np.ndarray:
    """(n, 2) integer grid coordinates (0..p) of the nodes of an order-p quad in gmsh order.

    Corners, then edge interiors, then the interior recursively as an order p-2 quad."""
    if p == 0:
        return np.zeros((1, 2), dtype=np.int64)
    c = _QUAD_CORNERS * p
    pts = list(c)
    for a, b in _GMSH_QUAD_EDGES:
        pts += _edge_interior(c[a], c[b], p)
    if p >= 2:
        pts += list(1 + gmsh_quad_ijk(p - 2))
    return np.array(pts, dtype=np.int64)


def gmsh_hex_ijk(p: int) -> np.ndarray:
    """(n, 3) integer grid coordinates (0..p) of an order-p hexahedron's nodes in gmsh order.

    Corners, edges, then each face's interior ordered as an order p-2 gmsh quad in the face's
    frame, then the interior recursively as an order p-2 hexahedron."""
    if p == 0:
        return np.zeros((1, 3), dtype=np.int64)
    c = _HEX_CORNERS * p
    pts = list(c)
    for a, b in _GMSH_HEX_EDGES:
        pts += _edge_interior(c[a], c[b], p)
    if p >= 2:
        sub = gmsh_quad_ijk(p - 2) + 1  # (m, 2) in 1..p-1
        for f in _GMSH_HEX_FACES:
            o = c[f[0]]
            u = (c[f[1]] - o) // p
            v = (c[f[3]] - o) // p
            pts += list(o + sub[:, :1] * u + sub[:, 1:] * v)
        pts += list(1 + gmsh_hex_ijk(p - 2))
    return np.array(pts, dtype=np.int64)


def vtk_quad_ijk(p: int) -> np.ndarray:
    """(n, 2) grid coordinates of a VTK Lagrange quadrilateral's nodes in VTK order."""
    c = _QUAD_CORNERS * p
    pts = list(c)
    for a, b in _VTK_QUAD_EDGES:
        pts += _edge_interior(c[a], c[b], p)
    r = np.arange(1, p)
    jj, ii = np.meshgrid(r, r, indexing="ij")  # i fastest
    pts += list(np.stack([ii.ravel(), jj.ravel()], axis=1))
    return np.array(pts, dtype=np.int64).reshape(-1, 2)


def vtk_hex_ijk(p: int) -> np.ndarray:
    """(n, 3) grid coordinates of a VTK (>= 9.1) Lagrange hexahedron's nodes in VTK order.

    Corners; edges (+ direction each); faces x=0, x=1, y=0, y=1, z=0, z=1 with the lower free
    axis fastest; interior with i fastest."""
    c = _HEX_CORNERS * p
    pts = list(c)
    for a, b in _VTK_HEX_EDGES:
        pts += _edge_interior(c[a], c[b], p)
    r = np.arange(1, p)
    s, t = (g.ravel() for g in np.meshgrid(r, r, indexing="xy"))  # s fastest
    for axis in range(3):
        free = [ax for ax in range(3) if ax != axis]
        for val in (0, p):
            f = np.zeros((s.size, 3), dtype=np.int64)
            f[:, axis] = val
            f[:, free[0]] = s
            f[:, free[1]] = t
            pts += list(f)
    kk, jj, ii = np.meshgrid(r, r, r, indexing="ij")
    pts += list(np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1))
    return np.array(pts, dtype=np.int64).reshape(-1, 3)


def _tensor_index(ijk: np.ndarray, p: int) -> np.ndarray:
    n = p + 1
    idx = ijk[:, 0].copy()
    for d in range(1, ijk.shape[1]):
        idx += ijk[:, d] * n**d
    return idx.astype(np.int64)


@lru_cache(maxsize=None)
def _perm(kind: str, p: int) -> np.ndarray:
    fn = {"gmsh_hex": gmsh_hex_ijk, "gmsh_quad": gmsh_quad_ijk,
          "vtk_hex": vtk_hex_ijk, "vtk_quad": vtk_quad_ijk}[kind]
    perm = _tensor_index(fn(p), p)
    dim = 3 if kind.endswith("hex") else 2
    assert np.array_equal(np.sort(perm), np.arange((p + 1) ** dim))
    perm.setflags(write=False)
    return perm


def tensor_to_gmsh_hex(p: int) -> np.ndarray:
    """((p+1)^3,) perm: gmsh_conn = tensor_conn[:, perm] (gmsh types 5, 12, 92..98)."""
    _check_order(p, 9)
    return _perm("gmsh_hex", p)


def tensor_to_gmsh_quad(p: int) -> np.ndarray:
    """((p+1)^2,) perm: gmsh_conn = tensor_conn[:, perm] (gmsh types 3, 10, 36..38, 47..51)."""
    _check_order(p, 10)
    return _perm("gmsh_quad", p)


def tensor_to_vtk_hex(p: int) -> np.ndarray:
    """((p+1)^3,) perm: vtk_conn = tensor_conn[:, perm] (VTK_HEXAHEDRON for p=1, else type 72)."""
    _check_order(p)
    return _perm("vtk_hex", p)


def tensor_to_vtk_quad(p: int) -> np.ndarray:
    """((p+1)^2,) perm: vtk_conn = tensor_conn[:, perm] (VTK_QUAD for p=1, else type 70)."""
    _check_order(p)
    return _perm("vtk_quad", p)


def inverse(perm: np.ndarray) -> np.ndarray:
    """Inverse permutation: tensor_conn = other_conn[:, inverse(perm)]."""
    return np.argsort(perm).astype(np.int64)


def tensor_reference_coords(p: int, dim: int = 3) -> np.ndarray:
    """((p+1)^dim, dim) reference coordinates in [0, 1]^dim of our tensor-ordered nodes."""
    return _tensor_coords(np.linspace(0.0, 1.0, p + 1), dim)


def _tensor_coords(x: np.ndarray, dim: int) -> np.ndarray:
    # Last meshgrid axis fastest; our order has the first coordinate fastest.
    grids = np.meshgrid(*([x] * dim), indexing="ij")  # grids[0] varies along axis 0 (slowest)
    cols = [g.ravel() for g in grids]  # cols[0] slowest ... cols[-1] fastest
    return np.stack(cols[::-1], axis=1)


def vtk_cell_type(p: int, dim: int = 3) -> int:
    """VTK cell type for an order-p hexahedron (dim=3) or quadrilateral (dim=2)."""
    if dim == 3:
        return VTK_HEXAHEDRON if p == 1 else VTK_LAGRANGE_HEXAHEDRON
    return VTK_QUAD if p == 1 else VTK_LAGRANGE_QUADRILATERAL


@lru_cache(maxsize=None)
def hex_face_nodes(p: int) -> np.ndarray:
    """(6, (p+1)^2) tensor indices of each local face's nodes, as a tensor-ordered quad whose
    da x db points out of the hexahedron. Faces: xi=0, xi=1, eta=0, eta=1, zeta=0, zeta=1."""
    n = p + 1
    g = np.arange(n**3).reshape(n, n, n)  # g[k, j, i]
    # Each entry: the (n, n) array of node ids indexed [b, a] (a fastest after ravel).
    faces = [
        g[:, :, 0].T,    # xi=0:   a=k, b=j  (z x y = -x)
        g[:, :, p],      # xi=1:   a=j, b=k  (y x z = +x)
        g[:, 0, :],      # eta=0:  a=i, b=k  (x x z = -y)
        g[:, p, :].T,    # eta=1:  a=k, b=i  (z x x = +y)
        g[0, :, :].T,    # zeta=0: a=j, b=i  (y x x = -z)
        g[p, :, :],      # zeta=1: a=i, b=j  (x x y = +z)
    ]
    out = np.stack([f.ravel() for f in faces]).astype(np.int64)
    out.setflags(write=False)
    return out

"""Repair and check a triangle surface: merge vertices, drop bad triangles, check topology.

All functions take and return plain arrays: V (n, 3) float64, F (m, 3) int64.
Tolerances are relative to the bounding-box diagonal, so units do not matter.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from vesselhex.errors import InputError


def bbox_diagonal(V: np.ndarray) -> float:
    return float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 0.0


def merge_vertices(V: np.ndarray, F: np.ndarray, rel_tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than rel_tol * bbox diagonal; returns (V', F') with F' re-indexed."""
    Vu, inv = np.unique(V, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    tol = rel_tol * bbox_diagonal(V)
    if tol > 0 and len(Vu) > 1:
        pairs = cKDTree(Vu).query_pairs(tol, output_type="ndarray")
        if len(pairs):
            n = len(Vu)
            g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            _, lab = connected_components(g, directed=False)
            # representative = first vertex of each cluster
            rep = np.full(lab.max() + 1, -1, dtype=np.int64)
            order = np.arange(n)[::-1]
            rep[lab[order]] = order
            Vu = Vu[rep]
            inv = lab[inv]
    return Vu, inv[F].astype(np.int64)


def triangle_double_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m,) twice the triangle areas."""
    return np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)


def unique_rows(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """np.unique(A, axis=0, return_index, return_inverse, return_counts) for an integer (k, w)
    array, by one lexsort: the same rows in the same order (first column first), about 10x
    faster (np.unique sorts the rows as opaque records). Returns (rows, index of each row's first
    occurrence, inverse (k,), counts)."""
    A = np.asarray(A)
    if A.shape[0] == 0:
        z = np.zeros(0, dtype=np.int64)
        return A.copy(), z, z, z
    order = np.lexsort(A.T[::-1])
    S = A[order]
    start = np.r_[True, np.any(S[1:] != S[:-1], axis=1)]
    group = np.cumsum(start) - 1
    inverse = np.empty(A.shape[0], dtype=np.int64)
    inverse[order] = group
    first = order[start]  # lexsort is stable: the smallest original index of each group
    counts = np.diff(np.r_[np.flatnonzero(start), A.shape[0]])
    return S[start], first, inverse, counts


def drop_bad_triangles(V: np.ndarray, F: np.ndarray, rel_tol: float = 1e-12) -> tuple[np.ndarray, dict]:
    """Drop triangles with a repeated vertex, with zero area (< (rel_tol*diag)^2) and duplicates.

    Returns (F', counts) where counts has keys 'repeated', 'zero_area', 'duplicate'.
    """
    rep = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    F = F[~rep]
    d = rel_tol * bbox_diagonal(V)
    zero = triangle_double_areas(V, F) <= d * d
    F = F[~zero]
    _, first, _, _ = unique_rows(np.sort(F, axis=1))
    keep = np.sort(first)
    counts = {"repeated": int(rep.sum()), "zero_area": int(zero.sum()), "duplicate": int(len(F) - len(keep))}
    return F[keep], counts


def remove_unreferenced(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used, inv = np.unique(F, return_inverse=True)
    return V[used], inv.reshape(F.shape).astype(np.int64)


def edge_table(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique undirected edges.

    Returns E (k, 2) sorted vertex pairs, he2e (3m,) edge id of each half-edge
    (half-edge 3f+j goes F[f,j] -> F[f,(j+1)%3]), count (k,) faces per edge.
    """
    he = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    E, _, he2e, count = unique_rows(np.sort(he, axis=1))
    return E, he2e, count


def edge_faces(he2e: np.ndarray, count: np.ndarray) -> np.ndarray:
    """(k, 2) the two triangles of each edge shared by exactly two, in edge order (the edges
    E[count == 2] of edge_table's (E, he2e, count))."""
    order = np.argsort(he2e, kind="stable")
    return (order[count[he2e[order]] == 2] // 3).reshape(-1, 2)


def face_components(F: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of faces sharing a vertex: (count, label per face)."""
    m = len(F)
    n = int(F.max()) + 1
    rows = np.repeat(np.arange(m), 3)
    g = sp.coo_matrix((np.ones(3 * m), (rows, F.reshape(-1))), shape=(m, n)).tocsr()
    k, lab = connected_components(sp.bmat([[None, g], [g.T, None]]), directed=False)
    lab_f = lab[:m]
    _, lab_f = np.unique(lab_f, return_inverse=True)
    return int(lab_f.max()) + 1, lab_f


def check_single_component(V: np.ndarray, F: np.ndarray) -> None:
    k, lab = face_components(F)
    if k > 1:
        sizes = np.sort(np.bincount(lab))[::-1]
        shown = ", ".join(str(s) for s in sizes[:8]) + (", ..." if k > 8 else "")
        raise InputError(f"surface has {k} disjoint components (triangles per component: {shown})")


def check_manifold_edges(V: np.ndarray, F: np.ndarray) -> None:
    E, _, count = edge_table(F)
    bad = count > 2
    if bad.any():
        e = E[np.argmax(bad)]
        x = 0.5 * (V[e[0]] + V[e[1]])
        raise InputError(
            f"surface has {int(bad.sum())} non-manifold edges (shared by more than 2 triangles), "
            f"one near {x[0]:.6g},{x[1]:.6g},{x[2]:.6g}"
        )


def check_manifold_vertices(V: np.ndarray, F: np.ndarray) -> None:
    """Each vertex's triangles must form one fan (no two cones touching at a vertex).

    Corners (face, vertex) are linked when their faces share an edge through that vertex; a
    manifold vertex has all its corners in one linked group.
    """
    m = len(F)
    E, he2e, count = edge_table(F)
    # for each half-edge: the two corners it touches (at its start and end vertex)
    f = np.repeat(np.arange(m), 3)
    j = np.tile(np.arange(3), m)
    c_start = 3 * f + j
    c_end = 3 * f + (j + 1) % 3
    order = np.argsort(he2e, kind="stable")
    e_sorted = he2e[order]
    # edges with exactly 2 half-edges: link matching corners of the two faces
    two = count[e_sorted] == 2
    idx = order[two].reshape(-1, 2)
    a, b = idx[:, 0], idx[:, 1]
    Fv = F.reshape(-1)
    # match corners by vertex id, independent of the half-edges' directions
    same = Fv[c_start[a]] == Fv[c_start[b]]
    src = np.concatenate([c_start[a], c_end[a]])
    dst = np.concatenate([np.where(same, c_start[b], c_end[b]), np.where(same, c_end[b], c_start[b])])
    g = sp.coo_matrix((np.ones(len(src)), (src, dst)), shape=(3 * m, 3 * m))
    _, lab = connected_components(g, directed=False)
    groups = unique_rows(np.stack([Fv, lab], axis=1))[0]
    fans = np.bincount(groups[:, 0], minlength=len(V))
    bad = np.flatnonzero(fans > 1)
    if len(bad):
        x = V[bad[0]]
        raise InputError(
            f"surface has {len(bad)} non-manifold vertices (two surface sheets touching at a point), "
            f"one at {x[0]:.6g},{x[1]:.6g},{x[2]:.6g}"
        )


def orient_consistently(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Flip faces so every interior edge is used in opposite directions by its two faces.

    Raises InputError if the surface is not orientable. The global sign is NOT fixed here
    (use `orient_outward` once the surface is closed).
    """
    import igl

    F2, _ = igl.bfs_orient(np.ascontiguousarray(F, dtype=np.int64))
    F2 = np.asarray(F2, dtype=np.int64)
    n_bad = count_inconsistent_edges(F2)
    if n_bad:
        raise InputError(f"surface is not orientable ({n_bad} edges cannot be oriented consistently)")
    return F2


def count_inconsistent_edges(F: np.ndarray) -> int:
    """Number of 2-face edges whose two faces traverse it in the same direction."""
    E, he2e, count = edge_table(F)
    he = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    fwd = (he[:, 0] < he[:, 1]).astype(np.int64)
    nfwd = np.bincount(he2e, weights=fwd, minlength=len(E))
    return int(np.sum((count == 2) & (nfwd != 1)))


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Volume enclosed by a closed surface (positive when oriented outward)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def orient_outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Flip all faces if the closed surface's signed volume is negative."""
    return F[:, ::-1].copy() if signed_volume(V, F) < 0 else F


def clean_surface(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge, drop bad triangles, remove unreferenced vertices, check topology, orient consistently.

    Raises InputError for several components, non-manifold edges/vertices, non-orientable input.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        raise InputError("surface has no triangles")
    V, F = merge_vertices(V, F)
    F, _ = drop_bad_triangles(V, F)
    if len(F) == 0:
        raise InputError("surface has no non-degenerate triangles")
    V, F = remove_unreferenced(V, F)
    check_single_component(V, F)
    check_manifold_edges(V, F)
    check_manifold_vertices(V, F)
    F = orient_consistently(V, F)
    return V, F

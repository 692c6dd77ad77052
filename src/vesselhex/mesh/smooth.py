"""Local untangling by Laplacian smoothing with the wall kept on the surface.

Near concave wall regions (saddles between branches) the projected wall nodes of a coarse block
face can fold the first element layer. Smoothing the nodes around the worst elements (wall nodes
re-projected onto the surface, cap nodes kept in their planes) removes most such folds while
leaving the rest of the mesh untouched.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from vesselhex.mesh.hexmesh import HexMesh


def _tensor_pairs(p: int) -> np.ndarray:
    """(k, 2) pairs of local node columns that are grid neighbours inside one tensor cell."""
    n = p + 1
    idx = np.arange(n ** 3).reshape(n, n, n)  # [k, j, i]
    pairs = [np.stack([idx[:, :, :-1].ravel(), idx[:, :, 1:].ravel()], 1),
             np.stack([idx[:, :-1, :].ravel(), idx[:, 1:, :].ravel()], 1),
             np.stack([idx[:-1, :, :].ravel(), idx[1:, :, :].ravel()], 1)]
    return np.concatenate(pairs)


def smooth_bad_regions(mesh: HexMesh, surface, quality_fn, cap_centre: np.ndarray, cap_normal: np.ndarray,
                       threshold: float = 0.2, layers: int = 3, iterations: int = 30, relax: float = 0.5,
                       scale: np.ndarray | None = None, tol: float = 1e-9) -> dict:
    """Smooth the nodes within `layers` element layers of elements whose quality is below
    `threshold`; modifies mesh.points in place and keeps the best state seen.

    quality_fn(mesh) -> (ne,) per-element quality (e.g. scaled Jacobian).
    cap_centre, cap_normal: (nc, 3) cap planes (boundary tag 2 + k is cap k).
    scale: (N,) local radius per node for projection tolerances (default: 1).
    Returns {"before": min quality, "after": min quality, "moved": number of nodes smoothed}.
    """
    q0 = quality_fn(mesh)
    report = {"before": float(q0.min()) if q0.size else 1.0, "after": float(q0.min()) if q0.size else 1.0,
              "moved": 0}
    bad = np.flatnonzero(q0 < threshold)
    if bad.size == 0:
        return report
    cells = mesh.cells
    N = mesh.n_points
    # node graph from cell-local grid neighbours
    pl = _tensor_pairs(mesh.order)
    # region: nodes of bad cells dilated through shared nodes
    in_cells = np.zeros(mesh.n_cells, dtype=bool)
    in_cells[bad] = True
    node_in = np.zeros(N, dtype=bool)
    for _ in range(layers):
        node_in[cells[in_cells].ravel()] = True
        in_cells = node_in[cells].any(axis=1)
    node_in[cells[in_cells].ravel()] = True
    region_cells = np.flatnonzero(in_cells)
    # free nodes: in the region but not on the region's outer boundary (nodes also used by cells outside)
    outside = np.zeros(N, dtype=bool)
    outside[cells[~in_cells].ravel()] = True
    free = node_in & ~outside
    c = cells[region_cells]
    a = c[:, pl[:, 0]].ravel()
    b = c[:, pl[:, 1]].ravel()
    A = sp.coo_matrix((np.ones(a.size * 2), (np.concatenate([a, b]), np.concatenate([b, a]))), shape=(N, N)).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(axis=1)).ravel()
    fid = np.flatnonzero(free & (deg > 0))
    # boundary classification of free nodes
    tag_of = np.zeros(N, dtype=np.int64)  # 0 interior, 1 wall, 2 cap, 3 rim
    cap_of = np.full(N, -1, dtype=np.int64)
    for t in np.unique(mesh.bface_tag):
        nodes = np.unique(mesh.bfaces[mesh.bface_tag == t])
        if t == 1:
            tag_of[nodes] |= 1
        else:
            tag_of[nodes] |= 2
            cap_of[nodes] = t - 2
    sc = np.ones(N) if scale is None else scale
    X = mesh.points
    best = X[fid].copy()
    best_q = report["before"]
    Asub = A[fid]
    for it in range(iterations):
        target = (Asub @ X) / deg[fid][:, None]
        new = X[fid] + relax * (target - X[fid])
        kind = tag_of[fid]
        w = kind == 1
        if w.any():
            new[w] = surface.project(new[w], scale=sc[fid][w], tol=tol).points
        capn = (kind & 2) > 0
        if capn.any():
            k = cap_of[fid][capn]
            nrm, cen = cap_normal[k], cap_centre[k]
            new[capn] -= np.sum((new[capn] - cen) * nrm, axis=1, keepdims=True) * nrm
            rim = kind[capn] == 3
            if rim.any():
                sel = np.flatnonzero(capn)[rim]
                new[sel] = surface.project(new[sel], scale=sc[fid][sel], plane_normal=nrm[rim], tol=tol).points
        X[fid] = new
        if it % 5 == 4 or it == iterations - 1:
            q = quality_fn(mesh)[region_cells]
            if q.min() > best_q:
                best_q = float(q.min())
                best = X[fid].copy()
    X[fid] = best
    report["after"] = float(quality_fn(mesh).min())
    report["moved"] = int(fid.size)
    return report

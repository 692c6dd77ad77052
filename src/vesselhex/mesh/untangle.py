"""Local untangling of folded elements (Escobar-style smooth untangling functional).

Where wall projection folds the first element layer at a concave saddle, the interior nodes
around the folded elements are moved to minimise, over every corner of every (sub-)hexahedron
in the region, |J|_F^2 / (3 h(det J)^(2/3)) with h(s) = (s + sqrt(s^2 + 4 delta^2)) / 2: a smooth
function that is finite for inverted corners and penalises them, so the minimiser untangles
(Escobar, Rodriguez, Montenegro, Montero, Gonzalez-Yuste 2003). Wall and cap nodes, and nodes
shared with elements outside the region, do not move. Curved elements are handled through the
linear sub-hexahedra of their node lattice (which does not guarantee valid curved elements: the
pipeline applies it to linear meshes).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from vesselhex.mesh.hexmesh import HexMesh

_NB = np.array([[1, 3, 4], [0, 2, 5], [3, 1, 6], [2, 0, 7], [5, 7, 0], [4, 6, 1], [7, 5, 2], [6, 4, 3]])
_SIGN = np.array([1, -1, 1, -1, -1, 1, -1, 1], dtype=float)


def sub_hexes(cells: np.ndarray, p: int) -> np.ndarray:
    """(ne * p^3, 8) linear sub-hexahedra (VTK corner order) of the tensor node lattice of each cell."""
    n = p + 1
    t = np.arange(n ** 3).reshape(n, n, n)  # [k, j, i]
    cols = []
    for k in range(p):
        for j in range(p):
            for i in range(p):
                cols.append([t[k, j, i], t[k, j, i + 1], t[k, j + 1, i + 1], t[k, j + 1, i],
                             t[k + 1, j, i], t[k + 1, j, i + 1], t[k + 1, j + 1, i + 1], t[k + 1, j + 1, i]])
    cols = np.asarray(cols)  # (p^3, 8)
    return cells[:, cols].reshape(-1, 8)


def _corner_dets(X: np.ndarray, H: np.ndarray) -> np.ndarray:
    x = X[H]
    e = x[:, _NB, :] - x[:, :, None, :]
    return np.einsum("ijk,ijk->ij", e[:, :, 0], np.cross(e[:, :, 1], e[:, :, 2])) * _SIGN


def _energy(X, H, delta):
    """Energy and gradient (N, 3) of the untangling functional over hexes H."""
    x = X[H]  # (m, 8, 3)
    e = x[:, _NB, :] - x[:, :, None, :]  # (m, 8, 3 edges, 3)
    e1, e2, e3 = e[:, :, 0], e[:, :, 1], e[:, :, 2]
    c23, c31, c12 = np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)
    s = _SIGN[None, :]
    sig = np.einsum("ijk,ijk->ij", e1, c23) * s
    F = np.einsum("ijkl,ijkl->ij", e, e)
    root = np.sqrt(sig * sig + 4 * delta * delta)
    h = 0.5 * (sig + root)
    h23 = h ** (2.0 / 3.0)
    E = F / (3 * h23)
    dE_dF = 1.0 / (3 * h23)
    dE_dh = -2.0 / 9.0 * F / (h23 * h)
    dh_ds = 0.5 * (1 + sig / root)
    g_sig = (dE_dh * dh_ds * s)[..., None]  # d E / d (e1 . e2 x e3)
    ge1 = 2 * dE_dF[..., None] * e1 + g_sig * c23
    ge2 = 2 * dE_dF[..., None] * e2 + g_sig * c31
    ge3 = 2 * dE_dF[..., None] * e3 + g_sig * c12
    nbr = H[:, _NB]  # (m, 8, 3)
    idx = np.concatenate([nbr[:, :, 0].ravel(), nbr[:, :, 1].ravel(), nbr[:, :, 2].ravel(), H.ravel()])
    tot = -(ge1 + ge2 + ge3)
    val = np.concatenate([ge1.reshape(-1, 3), ge2.reshape(-1, 3), ge3.reshape(-1, 3), tot.reshape(-1, 3)])
    G = np.stack([np.bincount(idx, weights=val[:, c], minlength=X.shape[0]) for c in range(3)], axis=1)
    return float(E.sum()), G


def untangle(mesh: HexMesh, layers: int = 2, max_iter: int = 300) -> dict:
    """Untangle the folded elements of `mesh` in place (mesh.points). Returns
    {"before": folded sub-hexes, "after": folded sub-hexes, "moved": free nodes}."""
    p = int(mesh.order)
    H_all = sub_hexes(mesh.cells, p)
    X = mesh.points
    det = _corner_dets(X, H_all)
    bad = np.any(det <= 0, axis=1)
    rep = {"before": int(bad.sum()), "after": int(bad.sum()), "moved": 0}
    if not bad.any():
        return rep
    N = X.shape[0]
    node_in = np.zeros(N, dtype=bool)
    in_h = bad.copy()
    for _ in range(layers * p):
        node_in[H_all[in_h].ravel()] = True
        in_h = node_in[H_all].any(axis=1)
    node_in[H_all[in_h].ravel()] = True
    boundary = np.zeros(N, dtype=bool)
    boundary[mesh.bfaces.ravel()] = True
    outside = np.zeros(N, dtype=bool)
    outside[H_all[~in_h].ravel()] = True
    free = np.flatnonzero(node_in & ~boundary & ~outside)
    if free.size == 0:
        return rep
    H = H_all[in_h]
    # local numbering for speed
    used = np.unique(H)
    loc = np.full(N, -1, dtype=np.int64)
    loc[used] = np.arange(used.size)
    Hl = loc[H]
    Xl = X[used].copy()
    fl = loc[free]
    scale = float(np.median(np.linalg.norm(Xl[Hl[:, 1]] - Xl[Hl[:, 0]], axis=1)))
    Xl /= scale
    d0 = _corner_dets(Xl, Hl)
    typical = float(np.median(np.abs(d0)))
    best = Xl[fl].copy()
    best_bad = int(np.any(d0 <= 0, axis=1).sum())
    for delta_f in (0.1, 0.02, 0.003):
        delta = delta_f * typical

        def f(z):
            Xl[fl] = z.reshape(-1, 3)
            E, G = _energy(Xl, Hl, delta)
            return E, G[fl].ravel()

        res = minimize(f, Xl[fl].ravel(), jac=True, method="L-BFGS-B", options={"maxiter": max_iter})
        Xl[fl] = res.x.reshape(-1, 3)
        nb = int(np.any(_corner_dets(Xl, Hl) <= 0, axis=1).sum())
        if nb <= best_bad:
            best_bad, best = nb, Xl[fl].copy()
        if nb == 0:
            break
    X[free] = best * scale
    rep["after"] = int(np.any(_corner_dets(X, H_all) <= 0, axis=1).sum())
    rep["moved"] = int(free.size)
    return rep


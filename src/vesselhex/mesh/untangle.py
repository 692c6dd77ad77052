"""Local untangling of folded elements (Escobar-style smooth untangling functional).

Where wall projection folds the first element layer at a concave saddle, the interior nodes
around the folded elements are moved to minimise sum |J|_F^2 / (3 h(det J)^(2/3)) with
h(s) = (s + sqrt(s^2 + 4 delta^2)) / 2: a smooth function that is finite for inverted Jacobians
and penalises them, so the minimiser untangles (Escobar, Rodriguez, Montenegro, Montero,
Gonzalez-Yuste 2003). For linear meshes J is taken at the 8 corners of each hexahedron (the
original corner-tetrahedron form); for curved (p >= 2) elements J is the true Jacobian of the
Lagrange map at a tensor grid of sample points, and validity is certified by Bezier bounds of
det J (a polynomial of degree 3p - 1 per direction) with adaptive subdivision (Johnen, Remacle,
Geuzaine 2013), the criterion gmsh's minDetJac uses. Wall and cap nodes, and nodes shared with
elements outside the region, do not move.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from vesselhex.mesh.hexmesh import HexMesh

RELEASE_STEP = 0.3  # released wall nodes (untangle's last resort) move at most this x the element size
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


def one_blas_thread():
    """Context manager: BLAS on one thread (restored after). L-BFGS-B's vector operations are
    small: on the shared 2-core machine OpenBLAS's threads spun in them for 60% of the
    untangling time (SynthAorta case 1, p=3 n_el=4: 93 energy evaluations in 40 s, 481 with one
    thread)."""
    return threadpool_limits(limits=1, user_api="blas")


def untangle(mesh: HexMesh, layers: int = 2, max_iter: int = 300, time_limit: float = 60.0,
             surface=None, seed: np.ndarray | None = None, release: bool = False,
             pinned: np.ndarray | None = None) -> dict:
    """Untangle the folded elements of `mesh` in place (mesh.points): linear meshes through
    the corner form (untangle_linear: first with the wall fixed, then, where folds remain and a
    surface is given, with wall nodes sliding along it), curved ones through their true Jacobian
    (untangle_curved, after the node lattice where it folds); all of it, setup and certification
    included, within about time_limit seconds (OpenBLAS on one thread meanwhile: one_blas_thread).

    seed: (ne,) bool, the elements to repair (folded or not proven valid); computed when not
    given (corner Jacobians for p = 1, Bezier bounds for p >= 2: a pass over the whole mesh).
    Everything else costs in proportion to the seed: the work is done on the sub-mesh of the
    seed grown by layers + 2 layers of elements, whose nodes shared with the rest stay fixed.
    Returns the report of the stage applied ("before" / "after": folded or uncertified
    elements, all of which are in the seed) with "cells": (k,) the sub-mesh's elements (the only
    ones whose geometry can have changed), "undo": (node ids, their positions before) and
    "seconds". pinned: (N,) bool nodes that never move.

    release: the last resort where folds survive all that (a wall face straddling a feature
    finer than its elements, such as a thin sheet's edge): the wall nodes of the seed's elements
    (not of caps or their rims) move freely, off the surface, in one curved stage."""
    with one_blas_thread():
        return _untangle(mesh, layers, max_iter, time_limit, surface, seed, release, pinned)


def _untangle(mesh: HexMesh, layers: int = 2, max_iter: int = 300, time_limit: float = 60.0,
              surface=None, seed: np.ndarray | None = None, release: bool = False,
              pinned: np.ndarray | None = None) -> dict:
    """untangle without the BLAS thread setting."""
    t0 = time.perf_counter()
    left = lambda: max(0.0, time_limit - (time.perf_counter() - t0))  # noqa: E731
    p = int(mesh.order)
    if seed is None:
        seed = (_folded(mesh.points, sub_hexes(mesh.cells, 1)) if p == 1
                else curved_validity(mesh) <= 0)
    seed = np.asarray(seed, dtype=bool)
    if not seed.any():
        return {"before": 0, "after": 0, "moved": 0, "cells": np.zeros(0, dtype=np.int64),
                "undo": (np.zeros(0, dtype=np.int64), np.zeros((0, 3))), "seconds": time.perf_counter() - t0}
    cid = np.flatnonzero(_element_neighbourhood(mesh.cells, seed, layers + 2, mesh.n_points, p))
    sub, used, shared = _submesh(mesh, cid)
    pinned = shared if pinned is None else shared | pinned[used]
    undo = (used, sub.points.copy())
    if release:
        rep = untangle_curved(sub, layers, max_iter, time_limit=left(), pinned=pinned, surface=surface,
                              release=True)
    elif p == 1:
        rep = untangle_linear(sub, layers, max_iter, time_limit=0.5 * left(), pinned=pinned)
        if rep["after"] and surface is not None:
            slid = untangle_linear(sub, layers, max_iter, surface=surface, time_limit=0.5 * left(), pinned=pinned)
            rep = {**slid, "before": rep["before"], "slid": True}
        if np.any(curved_validity(sub) <= 0):
            # folds left, or positive corners but det J of the trilinear map dipping below 0
            # inside (the Bezier bound, gmsh's criterion): through the true Jacobian, as curved
            # elements are
            rep = {**untangle_curved(sub, layers, max_iter, time_limit=left(), pinned=pinned, surface=surface),
                   "corners": rep}
    else:
        first = None
        if surface is not None:
            # folds of the node lattice first, wall nodes sliding (a folded wall). It may leave
            # more elements unproven than before, but undoing it then was worse (SynthAorta
            # case 7, p=2 n_el=2: 7 unproven at the end instead of 3)
            first = untangle_linear(sub, layers, max_iter, surface=surface, time_limit=0.5 * left(),
                                    pinned=pinned)
            if first["before"] == 0:
                first = None
        rep = untangle_curved(sub, layers, max_iter, time_limit=left(), pinned=pinned, surface=surface)
        if first is not None:
            rep = {**rep, "lattice": first}
    mesh.points[used] = sub.points
    return {**rep, "cells": cid, "undo": undo, "seconds": time.perf_counter() - t0}


def _submesh(mesh: HexMesh, cid: np.ndarray) -> tuple[HexMesh, np.ndarray, np.ndarray]:
    """The cells cid of `mesh` as a mesh of their own: (sub-mesh with local node numbers, its
    nodes' global ids (k,), (k,) bool pinned: nodes shared with cells outside cid). The boundary
    quads kept are those whose nodes are all in the sub-mesh."""
    N = mesh.n_points
    inside = np.zeros(N, dtype=bool)
    C = mesh.cells[cid]
    inside[C.ravel()] = True
    used = np.flatnonzero(inside)
    # nodes of the cells touching the sub-mesh from outside (corner adjacency: conforming cells
    # that share a node share a corner of the entity holding it)
    ring = _element_neighbourhood(mesh.cells, _mask(mesh.n_cells, cid), 1, N, int(mesh.order))
    ring[cid] = False
    outside = np.zeros(N, dtype=bool)
    outside[mesh.cells[ring].ravel()] = True
    bsel = np.flatnonzero(inside[mesh.bfaces[:, 0]])
    bsel = bsel[inside[mesh.bfaces[bsel]].all(axis=1)]
    dt = np.int32 if used.size < 2**31 else np.int64
    sub = HexMesh(points=mesh.points[used], cells=np.searchsorted(used, C).astype(dt), order=mesh.order,
                  cell_block=mesh.cell_block[cid], bfaces=np.searchsorted(used, mesh.bfaces[bsel]).astype(dt),
                  bface_tag=mesh.bface_tag[bsel], tag_names=mesh.tag_names)
    return sub, used, outside[used]


def sampled_validity(mesh: HexMesh, cells: np.ndarray | None = None,
                     gauss: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(scaled Jacobian, Jacobian ratio min det J / max |det J|), each (k,), of the elements
    `cells` (all by default) from one pass over their nodes; curved elements' scaled Jacobian is
    also sampled at Gauss points when `gauss` (default: meshes of fewer than 2M cell-node
    entries). sj <= 0 (or NaN) is a sampled fold (pipeline.mesh_validity counts them)."""
    from vesselhex.quality import _ratio, jacobian_extremes, scaled_jacobian

    p = int(mesh.order)
    conn = mesh.cells if cells is None else mesh.cells[cells]
    sj, dmin, dmax = jacobian_extremes((mesh.points, conn, p))
    if p == 1:  # Verdict's linear scaled Jacobian (corners and the centre), as quality reports it
        sj = scaled_jacobian((mesh.points, conn, 1))
    if gauss is None:
        gauss = mesh.cells.size < 2_000_000
    if p > 1 and gauss:
        sj = np.minimum(sj, jacobian_extremes((mesh.points, conn, p), "gauss")[0])
    return sj, _ratio(dmin, dmax)


def _mask(n: int, idx: np.ndarray) -> np.ndarray:
    out = np.zeros(n, dtype=bool)
    out[idx] = True
    return out


def _folded(X: np.ndarray, H: np.ndarray, chunk: int = 1 << 18) -> np.ndarray:
    """(m,) sub-hexes with a non-positive corner determinant, in chunks (bounded memory)."""
    out = np.empty(len(H), dtype=bool)
    for c in range(0, len(H), chunk):
        out[c:c + chunk] = np.any(_corner_dets(X, H[c:c + chunk]) <= 0, axis=1)
    return out


def _region(mesh: HexMesh, H_all: np.ndarray, seed: np.ndarray, layers: int,
            slide: bool = False, pinned: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-hexes of the seed grown by layers x order rings (mask), the nodes free to move in
    them (in no sub-hex outside the region, not pinned (mask over nodes), and on no boundary face
    or, with `slide`, on wall faces only: not on a cap or its rim), and which of those are wall
    nodes (mask over free)."""
    p = int(mesh.order)
    N = mesh.points.shape[0]
    node_in = np.zeros(N, dtype=bool)
    in_h = seed.copy()
    for _ in range(layers * p):
        node_in[H_all[in_h].ravel()] = True
        in_h = node_in[H_all].any(axis=1)
    node_in[H_all[in_h].ravel()] = True
    boundary = np.zeros(N, dtype=bool)
    boundary[mesh.bfaces.ravel()] = True
    fixed = boundary.copy()
    if slide:
        fixed[:] = False
        fixed[mesh.bfaces[mesh.bface_tag != 1].ravel()] = True  # caps and their rims stay
    outside = np.zeros(N, dtype=bool) if pinned is None else pinned.copy()
    outside[H_all[~in_h].ravel()] = True
    free = np.flatnonzero(node_in & ~fixed & ~outside)
    return in_h, free, boundary[free]


def tangent_frames(surface, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two (n, 3) unit tangent directions of the implicit surface at points x (n, 3) on it."""
    g = np.asarray(surface.gradient(x), dtype=float)
    g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
    t1 = np.cross(g, np.where(np.abs(g[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-300)
    return t1, np.cross(g, t1)


def back_onto(surface, x: np.ndarray, fallback: np.ndarray, reach: float) -> np.ndarray:
    """x (n, 3) projected onto the surface (search scale `reach`, a length); points whose
    projection does not converge get `fallback` (n, 3), their last position on it."""
    pr = surface.project(x, scale=np.full(len(x), reach))
    ok = np.asarray(pr.converged, dtype=bool)
    return np.where(ok[:, None], pr.points, fallback)


class _Sliding:
    """The unknowns of one L-BFGS-B stage: interior nodes Y[fi] by their coordinates, wall nodes
    Y[fw] by two offsets in the surface's tangent plane at their current place, bounded by
    +-step. Y is in normalised lengths: surface coordinates are Y * scale + offset."""

    def __init__(self, Y, fi, fw, surface, scale: float, offset, step: float):
        self.Y, self.fi, self.fw, self.surface, self.scale, self.offset = Y, fi, fw, surface, scale, offset
        self.base = Y[fw].copy()
        self.t1 = self.t2 = np.zeros((0, 3))
        if fw.size:
            self.t1, self.t2 = tangent_frames(surface, self.base * scale + offset)
        self.z0 = np.concatenate([Y[fi].ravel(), np.zeros(2 * fw.size)])
        self.bounds = [(None, None)] * (3 * fi.size) + [(-step, step)] * (2 * fw.size)

    def put(self, z: np.ndarray) -> None:
        """Y from the unknowns z."""
        self.Y[self.fi] = z[: 3 * self.fi.size].reshape(-1, 3)
        if self.fw.size:
            a = z[3 * self.fi.size:].reshape(-1, 2)
            self.Y[self.fw] = self.base + a[:, :1] * self.t1 + a[:, 1:] * self.t2

    def gradient(self, G: np.ndarray) -> np.ndarray:
        """The energy's gradient over the unknowns, from its gradient G (N, 3) over Y."""
        gw = G[self.fw]
        return np.concatenate([G[self.fi].ravel(),
                               np.stack([(gw * self.t1).sum(1), (gw * self.t2).sum(1)], 1).ravel()])

    def back_onto_surface(self) -> None:
        """Wall nodes projected back onto the surface (where that fails: their stage's start)."""
        if self.fw.size:
            s, o = self.scale, self.offset
            self.Y[self.fw] = (back_onto(self.surface, self.Y[self.fw] * s + o, self.base * s + o, 20.0 * s) - o) / s


def _optimise_region(X, H_all, in_h, free, deltas, max_iter, better, on_wall=None, surface=None,
                     step: float = 0.5, time_limit: float = np.inf) -> np.ndarray:
    """Minimise the untangling functional over the free nodes of the region for each delta (a
    fraction of the region's typical corner determinant); returns the best free-node positions by
    `better(old_best, new, H)`, starting from the current ones. Free wall nodes (mask on_wall)
    move in their tangent plane, at most `step` x the median edge per stage, and are projected
    back onto `surface` after each stage. Stops after `time_limit` seconds (the best state so
    far is returned)."""
    deadline = time.perf_counter() + time_limit

    def stop(_xk):
        if time.perf_counter() > deadline:
            raise StopIteration

    H = H_all[in_h]
    used = np.unique(H)
    loc = np.full(X.shape[0], -1, dtype=np.int64)
    loc[used] = np.arange(used.size)
    Hl = loc[H]
    Xl = X[used].copy()
    fl = loc[free]
    scale = float(np.median(np.linalg.norm(Xl[Hl[:, 1]] - Xl[Hl[:, 0]], axis=1)))
    Xl /= scale
    typical = float(np.median(np.abs(_corner_dets(Xl, Hl))))
    best, best_state = Xl[fl].copy(), Xl.copy()
    w = np.zeros(fl.size, dtype=bool) if on_wall is None or surface is None else np.asarray(on_wall)
    fi, fw = fl[~w], fl[w]
    for delta_f in deltas:
        if time.perf_counter() > deadline:
            break
        delta = delta_f * typical
        u = _Sliding(Xl, fi, fw, surface, scale, 0.0, step)

        def f(z):
            u.put(z)
            E, G = _energy(Xl, Hl, delta)
            return E, u.gradient(G)

        res = minimize(f, u.z0, jac=True, method="L-BFGS-B", bounds=u.bounds, options={"maxiter": max_iter},
                       callback=stop)
        u.put(res.x)
        u.back_onto_surface()
        done, improved = better(best_state, Xl, Hl)
        if improved:
            best, best_state = Xl[fl].copy(), Xl.copy()
        if done or time.perf_counter() > deadline:
            break
    return best * scale


def untangle_linear(mesh: HexMesh, layers: int = 2, max_iter: int = 300, surface=None,
                    time_limit: float = np.inf, pinned: np.ndarray | None = None) -> dict:
    """Untangle the folded elements of `mesh` in place (mesh.points) through the linear
    sub-hexahedra of its node lattice (their 8 corner Jacobians). With `surface`, wall nodes of
    the region may slide along it (caps and rims stay); pinned (N,) bool nodes never move. Returns
    {"before": folded sub-hexes, "after": folded sub-hexes, "moved": free nodes}."""
    H_all = sub_hexes(mesh.cells, int(mesh.order))
    X = mesh.points
    bad = _folded(X, H_all)
    rep = {"before": int(bad.sum()), "after": int(bad.sum()), "moved": 0}
    if not bad.any():
        return rep
    in_h, free, on_wall = _region(mesh, H_all, bad, layers, slide=surface is not None, pinned=pinned)
    if free.size == 0:
        return rep

    def fewer_folds(old, new, Hl):
        nb = int(np.any(_corner_dets(new, Hl) <= 0, axis=1).sum())
        return nb == 0, nb <= int(np.any(_corner_dets(old, Hl) <= 0, axis=1).sum())

    X[free] = _optimise_region(X, H_all, in_h, free, (0.1, 0.02, 0.003), max_iter, fewer_folds, on_wall, surface,
                               time_limit=time_limit)
    bad[in_h] = _folded(X, H_all[in_h])  # the only sub-hexes whose nodes moved
    rep["after"] = int(bad.sum())
    rep["moved"] = int(free.size)
    return rep


# ---------------------------------------------------------------- curved elements: Jacobians
def lagrange_1d(p: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equispaced 1-D Lagrange basis of order p on [0, 1] at points t (q,): (values (q, p+1),
    derivatives (q, p+1)); quality.lagrange_matrices mapped from [-1, 1]."""
    from vesselhex.quality import lagrange_matrices

    t = np.asarray(t, dtype=np.float64).ravel()
    V, dV = lagrange_matrices(p, 2.0 * t - 1.0)
    return V, 2.0 * dV


def _tensor(Xe: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Xe (m, n, n, n, 3) [k, j, i] -> (m, qk, qj, qi, 3): A (qi, n) along i, B along j, C along k;
    A, B, C may also be per element (m, q, n)."""
    if A.ndim == 2:
        return np.einsum("ai,bj,ck,mkjid->mcbad", A, B, C, Xe, optimize=True)
    return np.einsum("mai,mbj,mck,mkjid->mcbad", A, B, C, Xe, optimize=True)


def _jacobian(Xe: np.ndarray, V: tuple, D: tuple) -> np.ndarray:
    """(m, qk, qj, qi, 3 components, 3 derivatives) Jacobian of the Lagrange map on [0, 1]^3."""
    (Vi, Vj, Vk), (Di, Dj, Dk) = V, D
    return np.stack([_tensor(Xe, Di, Vj, Vk), _tensor(Xe, Vi, Dj, Vk), _tensor(Xe, Vi, Vj, Dk)], axis=-1)


def _det_cof(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """det J (...) and its derivative d det / dJ = cofactor matrix (..., 3, 3)."""
    a, b, c = J[..., 0], J[..., 1], J[..., 2]  # columns
    bc, ca, ab = np.cross(b, c), np.cross(c, a), np.cross(a, b)
    det = np.einsum("...i,...i->...", a, bc)
    return det, np.stack([bc, ca, ab], axis=-1)


def element_nodes(points: np.ndarray, cells: np.ndarray, p: int) -> np.ndarray:
    """(m, n, n, n, 3) [k, j, i] node coordinates of tensor-ordered cells."""
    n = p + 1
    return points[cells].reshape(-1, n, n, n, 3)


# ---------------------------------------------------------------- Bezier bounds of det J
def _bernstein_inverse(d: int) -> np.ndarray:
    """(d+1, d+1) matrix taking the values of a degree-d polynomial at d+1 equispaced points of
    [0, 1] to its Bernstein (Bezier) coefficients."""
    from math import comb

    t = np.linspace(0.0, 1.0, d + 1)
    l = np.arange(d + 1)
    Bm = np.array([comb(d, k) for k in l])[None, :] * t[:, None] ** l[None, :] * (1 - t[:, None]) ** (d - l[None, :])
    return np.linalg.inv(Bm)


def det_bounds(Xe: np.ndarray, p: int, depth: int = 3, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Per element (lower bound of det J over the element, min of det J sampled) for curved
    elements Xe (m, n, n, n, 3) (reference cube [0, 1]^3).

    det J is a tensor polynomial of degree 3p - 1 per direction: its Bezier coefficients on a
    sub-box bound it from below (and above). Boxes whose bound is <= 0 while every sample is
    positive are split in eight, up to `depth` times. bound > 0 certifies a valid element;
    sampled <= 0 proves an invalid one."""
    m = Xe.shape[0]
    q = 3 * p
    Minv = _bernstein_inverse(q - 1)
    t = np.linspace(0.0, 1.0, q)
    bound = np.full(m, np.inf)
    sampled = np.full(m, np.inf)
    elem = np.arange(m)
    origin = np.zeros((m, 3))
    size = np.ones(m)
    for level in range(depth + 1):
        if elem.size == 0:
            break
        lo_all = np.empty(elem.size)
        smin_all = np.empty(elem.size)
        for s in range(0, elem.size, chunk):
            sl = slice(s, s + chunk)
            e, o, h = elem[sl], origin[sl], size[sl]
            VD = [lagrange_1d(p, (o[:, a, None] + h[:, None] * t[None, :]).ravel()) for a in range(3)]
            V = [v.reshape(e.size, q, p + 1) for v, _ in VD]
            D = [d.reshape(e.size, q, p + 1) for _, d in VD]
            X = Xe[e]
            J = np.stack([_tensor(X, D[0], V[1], V[2]), _tensor(X, V[0], D[1], V[2]),
                          _tensor(X, V[0], V[1], D[2])], axis=-1)
            det, _ = _det_cof(J)  # (c, qk, qj, qi)
            coef = np.einsum("ai,bj,ck,mkji->mcba", Minv, Minv, Minv, det, optimize=True)
            lo_all[sl] = coef.reshape(e.size, -1).min(axis=1)
            smin_all[sl] = det.reshape(e.size, -1).min(axis=1)
        np.minimum.at(sampled, elem, smin_all)
        split = (lo_all <= 0) & (smin_all > 0) & (level < depth)
        keep = ~split
        np.minimum.at(bound, elem[keep], lo_all[keep])
        # children of the split boxes (elements already proven invalid are not refined)
        proven = np.zeros(m, dtype=bool)
        proven[elem[smin_all <= 0]] = True
        split &= ~proven[elem]
        if not split.any():
            break
        off = np.array([[a, b, c] for c in (0, 1) for b in (0, 1) for a in (0, 1)], dtype=np.float64)
        h = size[split] / 2
        origin = (origin[split][:, None, :] + h[:, None, None] * off[None]).reshape(-1, 3)
        size = np.repeat(h, 8)
        elem = np.repeat(elem[split], 8)
    return bound, sampled


# ---------------------------------------------------------------- curved elements: untangling
def _ho_energy(Xl: np.ndarray, C: np.ndarray, p: int, V: tuple, D: tuple, delta: float,
               bezier: tuple | None = None, chunk: int = 1024):
    """Untangling functional summed over the sample points of the curved cells C (m, n^3) (local
    node numbers into Xl (N, 3)); returns (energy, gradient (N, 3)).

    bezier = (Minv, floor, weight): the samples are the 3p equispaced points per direction and
    weight * sum(max(0, floor - c)^2) over the Bezier coefficients c of det J is added (pushes
    the certificate of validity, min c > 0, not only the samples)."""
    E, G = 0.0, np.zeros_like(Xl)
    for s in range(0, C.shape[0], chunk):
        e, g = _ho_energy_chunk(Xl, C[s:s + chunk], p, V, D, delta, bezier)
        E += e
        G += g
    return E, G


def _along_i(X, A):
    return X @ A.T


def _along_j(X, A):
    return A @ X


def _along_k(X, A):
    sh = X.shape
    return (A @ X.reshape(*sh[:-3], sh[-3], sh[-2] * sh[-1])).reshape(*sh[:-3], A.shape[0], sh[-2], sh[-1])


def _cross0(a, b):
    """Cross product of component-major arrays (3, ...)."""
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _bezier3(f, M):
    """Apply the 1-D matrix M along the last three axes of f (..., q, q, q)."""
    return _along_k(_along_j(_along_i(f, M), M), M)


def _ho_energy_chunk(Xl, C, p, V, D, delta, bezier=None):
    """Component-major sum factorisation: X (3, m, k, j, i); Jacobian columns a, b, c (3, m, q, q, q)."""
    (Vi, Vj, Vk), (Di, Dj, Dk) = V, D
    n = p + 1
    X = np.moveaxis(Xl[C], -1, 0).reshape(3, C.shape[0], n, n, n)
    XV, XD = _along_i(X, Vi), _along_i(X, Di)
    XVV = _along_j(XV, Vj)
    a = _along_k(_along_j(XD, Vj), Vk)
    b = _along_k(_along_j(XV, Dj), Vk)
    c = _along_k(XVV, Dk)
    bc, ca, ab = _cross0(b, c), _cross0(c, a), _cross0(a, b)
    sig = (a * bc).sum(0)
    F = (a * a).sum(0) + (b * b).sum(0) + (c * c).sum(0)
    root = np.sqrt(sig * sig + 4 * delta * delta)
    h = 0.5 * (sig + root)
    h23 = h ** (2.0 / 3.0)
    E = float((F / (3 * h23)).sum())
    dE_dh = -2.0 / 9.0 * F / (h23 * h)
    dE_ds = dE_dh * 0.5 * (1 + sig / root)
    if bezier is not None:
        Minv, floor, weight = bezier
        r = np.maximum(floor - _bezier3(sig, Minv), 0.0)
        E += float(weight * (r * r).sum())
        dE_ds = dE_ds + _bezier3(-2 * weight * r, Minv.T)
    dF = 2.0 / (3 * h23)
    Ga, Gb, Gc = dF * a + dE_ds * bc, dF * b + dE_ds * ca, dF * c + dE_ds * ab
    # adjoint of the three tensor products
    Gk = _along_k(Ga, Vk.T)
    GX = _along_i(_along_j(Gk, Vj.T), Di.T)
    GX += _along_i(_along_j(_along_k(Gb, Vk.T), Dj.T), Vi.T)
    GX += _along_i(_along_j(_along_k(Gc, Dk.T), Vj.T), Vi.T)
    Ge = np.moveaxis(GX.reshape(3, -1), 0, -1)  # (m n^3, 3) in the order of C.ravel()
    idx = C.ravel()
    G = np.stack([np.bincount(idx, weights=Ge[:, k], minlength=Xl.shape[0]) for k in range(3)], axis=1)
    return E, G


BEZIER_FLOOR = 0.05  # Bezier coefficients of det J pushed above this fraction of the typical det J
BEZIER_WEIGHT = 1000.0  # strong: the certificate matters more than the shape term


class _Stop(Exception):
    """Raised inside the objective to end a minimisation (time out, or region certified)."""


def _element_neighbourhood(cells: np.ndarray, seed: np.ndarray, layers: int, n_nodes: int,
                           p: int | None = None) -> np.ndarray:
    """(ne,) bool: the seed cells grown by `layers` layers of cells sharing a node. With the
    order p given, only the 8 corner nodes are looked at (conforming cells sharing any node share
    a corner): a pass over 8 columns, not (p+1)^3."""
    if p is not None and p > 1:
        n = p + 1
        cells = cells[:, [0, p, p * n, p * n + p, p * n * n, p * n * n + p, p * n * n + p * n, n**3 - 1]]
    in_el = seed.copy()
    for _ in range(layers):
        node_in = np.zeros(n_nodes, dtype=bool)
        node_in[cells[in_el].ravel()] = True
        in_el = node_in[cells].any(axis=1)
    return in_el


def curved_validity(mesh: HexMesh, candidates: float = 0.3, depth: int = 3,
                    ratio: np.ndarray | None = None, cells: np.ndarray | None = None) -> np.ndarray:
    """(ne,) lower bound of det J per element on [0, 1]^3 (Bezier bounds, adaptive), computed only
    for the candidate cells whose nodal Jacobian ratio (`ratio`, computed if not given) is below
    `candidates`; +inf elsewhere. bound <= 0 marks an element that is (or could not be proven not
    to be) folded. With `cells` (k,) element indices, only those are looked at and the result
    is (k,) (ratio, if given, is then (k,) too)."""
    from vesselhex.quality import jacobian_ratio

    p = int(mesh.order)
    conn = mesh.cells if cells is None else mesh.cells[cells]
    out = np.full(conn.shape[0], np.inf)
    cand = np.flatnonzero((jacobian_ratio((mesh.points, conn, p)) if ratio is None else ratio) < candidates)
    for s in range(0, cand.size, 4096):
        c = cand[s:s + 4096]
        out[c] = det_bounds(element_nodes(mesh.points, conn[c], p), p, depth)[0]
    return out


def untangle_curved(mesh: HexMesh, layers: int = 2, max_iter: int = 300, time_limit: float = 60.0,
                    depth: int = 3, check_every: int = 25, pinned: np.ndarray | None = None,
                    surface=None, step: float = 0.15, release: bool = False) -> dict:
    """Untangle the folded curved (p >= 2) elements of `mesh` in place (mesh.points).

    Folded cells (Bezier lower bound of det J <= 0, see curved_validity) are grown by `layers`
    layers; the nodes of that region that are on no boundary and in no cell outside it move to
    minimise the untangling functional at (3p)^3 equispaced points per cell plus a penalty on
    the Bezier coefficients of det J below a small positive floor (L-BFGS, delta decreasing in
    three stages). The region is checked every `check_every` evaluations and the run stops as
    soon as every cell of it is certified; otherwise the best state found (fewest uncertified
    cells, then largest minimum bound) is kept. Stops after `time_limit` seconds.
    Returns {"before", "after": uncertified cells of the mesh, "moved": nodes moved, "region":
    cells in the region, "seconds"}. Nodes `pinned` (N,) bool never move. With `surface`, the
    region's wall nodes (not those of caps or their rims) slide too: in their tangent plane, at
    most `step` x the element size per stage, projected back onto the surface after each stage
    (a fold at a wall face's corner or edge comes from the wall face itself: the interior nodes
    alone cannot repair it). With `release`, the wall nodes of the folded cells move freely
    instead (off the surface; see untangle). The final
    certification of the region is inside time_limit (it costs at most what one check of the
    region does)."""
    t0 = time.perf_counter()
    p = int(mesh.order)
    X = mesh.points
    N = X.shape[0]
    bound0 = curved_validity(mesh, depth=depth)
    bad = bound0 <= 0
    rep = {"before": int(bad.sum()), "after": int(bad.sum()), "moved": 0, "region": 0, "seconds": 0.0}
    if not bad.any():
        rep["seconds"] = time.perf_counter() - t0
        return rep
    region = _element_neighbourhood(mesh.cells, bad, layers, N)
    C = mesh.cells[region]
    fixed = np.zeros(N, dtype=bool)
    wall = np.zeros(N, dtype=bool)
    if surface is None:
        fixed[mesh.bfaces.ravel()] = True
    else:
        wall[mesh.bfaces[mesh.bface_tag == 1].ravel()] = True
        fixed[mesh.bfaces[mesh.bface_tag != 1].ravel()] = True  # caps and their rims stay
    fixed[mesh.cells[~region].ravel()] = True
    if pinned is not None:
        fixed |= pinned
    freed = np.zeros(N, dtype=bool)
    if release:
        freed[mesh.cells[bad].ravel()] = True
        freed &= wall & ~fixed
        wall[freed] = False  # free like interior nodes, within RELEASE_STEP of where they were
    used = np.unique(C)
    loc = np.full(N, -1, dtype=np.int64)
    loc[used] = np.arange(used.size)
    Cl = loc[C]
    free = loc[used[~fixed[used]]]
    on_wall = wall[used][free]
    fi, fw = free[~on_wall], free[on_wall]
    rep["region"] = int(C.shape[0])
    if free.size == 0:
        rep["seconds"] = time.perf_counter() - t0
        return rep
    # lengths normalised (element size ~ 1), so that delta and the floor are relative
    scale = float(np.median(np.linalg.norm(X[C[:, 1]] - X[C[:, 0]], axis=1))) * p
    origin = X[used].mean(axis=0)
    X0 = (X[used] - origin) / scale
    Y = X0.copy()
    q = 3 * p  # the points whose det J values give the Bezier coefficients
    Vt, Dt = lagrange_1d(p, np.linspace(0.0, 1.0, q))
    V, D = (Vt, Vt, Vt), (Dt, Dt, Dt)
    typical = float(np.median(np.abs(_det_cof(_jacobian(element_nodes(Y, Cl, p), V, D))[0])))
    bezier = (_bernstein_inverse(q - 1), BEZIER_FLOOR * typical, BEZIER_WEIGHT / typical ** 2)

    def quality(Z):
        b = det_bounds(element_nodes(Z, Cl, p), p, depth)[0]
        return int(np.count_nonzero(b <= 0)), float(b.min())

    tq = time.perf_counter()
    best_q, best = quality(Y), Y.copy()
    deadline = t0 + time_limit - (time.perf_counter() - tq)  # room for the certification after
    calls = [0]
    for delta_f in (0.1, 0.02, 0.003):
        if time.perf_counter() > deadline:
            break
        delta = delta_f * typical
        u = _Sliding(Y, fi, fw, surface, scale, origin, step)
        for i in np.flatnonzero(freed[used[fi]]):
            for c in range(3):
                u.bounds[3 * i + c] = (X0[fi[i], c] - RELEASE_STEP, X0[fi[i], c] + RELEASE_STEP)

        def f(z):
            u.put(z)
            calls[0] += 1
            if time.perf_counter() > deadline:
                raise _Stop
            if calls[0] % check_every == 0 and quality(Y)[0] == 0:
                raise _Stop
            E, G = _ho_energy(Y, Cl, p, V, D, delta, bezier)
            return E, u.gradient(G)

        try:
            minimize(f, u.z0, jac=True, method="L-BFGS-B", bounds=u.bounds, options={"maxiter": max_iter})
        except _Stop:
            pass
        u.back_onto_surface()
        qy = quality(Y)
        if (qy[0], -qy[1]) < (best_q[0], -best_q[1]):
            best_q, best = qy, Y.copy()
        if qy[0] == 0 or time.perf_counter() > deadline:
            break
    X[used[free]] = best[free] * scale + origin  # only free nodes: fixed ones keep their exact bits
    inner = np.flatnonzero(region)  # the only cells whose nodes moved
    bound0[inner] = curved_validity(mesh, depth=depth, cells=inner)
    rep["after"] = int(np.count_nonzero(bound0 <= 0))
    rep["moved"] = int(np.count_nonzero(np.any(best[free] != X0[free], axis=1)))
    rep["seconds"] = time.perf_counter() - t0
    return rep

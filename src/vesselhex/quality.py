"""Element quality of hexahedral meshes: scaled Jacobian and Jacobian ratio, with summaries.

Conventions: determinants of J are taken with respect to gmsh's reference cube [-1, 1]^3
(so `min_det_jacobian` is comparable to gmsh's getJacobians); the scaled Jacobian and the
Jacobian ratio are dimensionless and independent of that choice.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from vesselhex.errors import InputError, OptionError
from vesselhex.io.ordering import tensor_to_vtk_hex
from vesselhex.mesh.hexmesh import HexMesh

CHUNK = 8192  # elements per chunk: bounded memory for any mesh size
USE_NUMBA = True  # compiled kernels (node samples, linear scaled Jacobian); the numpy paths (chunked) are the reference

# For each corner (VTK/gmsh corner order) the three neighbours forming a right-handed frame.
_CORNER_FRAMES = np.array([[1, 3, 4], [2, 0, 5], [3, 1, 6], [0, 2, 7],
                           [7, 5, 0], [4, 6, 1], [5, 7, 2], [6, 4, 3]])


def _det3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, np.cross(b, c))


def _scaled(a, b, c) -> np.ndarray:
    """det[a b c] / (|a||b||c|); 0 where a vector vanishes (degenerate element)."""
    den = np.sqrt(np.einsum("...i,...i->...", a, a) * np.einsum("...i,...i->...", b, b)
                  * np.einsum("...i,...i->...", c, c))
    det = _det3(a, b, c)
    return np.divide(det, den, out=np.zeros_like(det), where=den > 0)


@njit(cache=True)
def det_components(a0, a1, a2, b0, b1, b2, c0, c1, c2):  # pragma: no cover (compiled)
    """det [a b c] of three 3-vectors given by their components (compiled kernels)."""
    return a0 * (b1 * c2 - b2 * c1) + a1 * (b2 * c0 - b0 * c2) + a2 * (b0 * c1 - b1 * c0)


@njit(cache=True)
def _det_scaled(a0, a1, a2, b0, b1, b2, c0, c1, c2):  # pragma: no cover (compiled)
    """(det [a b c], det / (|a||b||c|), 0 where a vector vanishes): _scaled in compiled kernels."""
    det = det_components(a0, a1, a2, b0, b1, b2, c0, c1, c2)
    den = np.sqrt((a0 * a0 + a1 * a1 + a2 * a2) * (b0 * b0 + b1 * b1 + b2 * b2) * (c0 * c0 + c1 * c1 + c2 * c2))
    return det, (det / den if den > 0 else 0.0)


@njit(parallel=True, cache=True, fastmath=False)
def _linear_kernel(points, hex8, frames, out):  # pragma: no cover (compiled)
    """scaled_jacobian_linear, one element per iteration: the 8 corner frames and the centre's."""
    for e in prange(hex8.shape[0]):
        P = np.empty((8, 3))
        for c in range(8):
            q = hex8[e, c]
            for d in range(3):
                P[c, d] = points[q, d]
        best = np.inf
        a = np.empty(3)
        b = np.empty(3)
        g = np.empty(3)
        for c in range(9):
            for d in range(3):
                if c < 8:
                    a[d] = P[frames[c, 0], d] - P[c, d]
                    b[d] = P[frames[c, 1], d] - P[c, d]
                    g[d] = P[frames[c, 2], d] - P[c, d]
                else:  # principal axes at the centre
                    a[d] = (P[1, d] - P[0, d]) + (P[2, d] - P[3, d]) + (P[5, d] - P[4, d]) + (P[6, d] - P[7, d])
                    b[d] = (P[3, d] - P[0, d]) + (P[2, d] - P[1, d]) + (P[7, d] - P[4, d]) + (P[6, d] - P[5, d])
                    g[d] = (P[4, d] - P[0, d]) + (P[5, d] - P[1, d]) + (P[6, d] - P[2, d]) + (P[7, d] - P[3, d])
            best = min(best, _det_scaled(a[0], a[1], a[2], b[0], b[1], b[2], g[0], g[1], g[2])[1])
        out[e] = best


def scaled_jacobian_linear(points: np.ndarray, hex8: np.ndarray) -> np.ndarray:
    """Verdict scaled Jacobian of linear hexahedra (the one VTK's vtkMeshQuality computes).

    points: (N, 3); hex8: (ne, 8) corner indices in the usual VTK/gmsh corner order
    (0-1-2-3 counter-clockwise bottom, 4-7 above them). Returns (ne,): the minimum over the
    8 corners and the centre (principal axes) of det of the normalised frame; 1 for a cube."""
    points = np.asarray(points, dtype=np.float64)
    hex8 = np.asarray(hex8)
    if hex8.ndim != 2 or hex8.shape[1] != 8:
        raise InputError(f"hex8 connectivity must have shape (ne, 8), got {hex8.shape}")
    out = np.empty(hex8.shape[0])
    if USE_NUMBA:
        _linear_kernel(np.ascontiguousarray(points), np.ascontiguousarray(hex8), _CORNER_FRAMES, out)
        return out
    for lo in range(0, hex8.shape[0], CHUNK * 4):
        P = points[hex8[lo:lo + CHUNK * 4]]  # (c, 8, 3)
        e = P[:, _CORNER_FRAMES] - P[:, :, None, :]  # (c, 8, 3, 3): frame vectors per corner
        sj = _scaled(e[:, :, 0], e[:, :, 1], e[:, :, 2]).min(axis=1)
        x1 = (P[:, 1] - P[:, 0]) + (P[:, 2] - P[:, 3]) + (P[:, 5] - P[:, 4]) + (P[:, 6] - P[:, 7])
        x2 = (P[:, 3] - P[:, 0]) + (P[:, 2] - P[:, 1]) + (P[:, 7] - P[:, 4]) + (P[:, 6] - P[:, 5])
        x3 = (P[:, 4] - P[:, 0]) + (P[:, 5] - P[:, 1]) + (P[:, 6] - P[:, 2]) + (P[:, 7] - P[:, 3])
        out[lo:lo + CHUNK * 4] = np.minimum(sj, _scaled(x1, x2, x3))
    return out


# ---------------------------------------------------------------- Lagrange Jacobians
def lagrange_matrices(p: int, x: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """1-D equispaced Lagrange basis of order p on [-1, 1]: (values (q, p+1), derivatives
    (q, p+1)) at points x (default: the nodes themselves, values = identity)."""
    nodes = np.linspace(-1.0, 1.0, p + 1)
    diff = nodes[:, None] - nodes[None, :]
    np.fill_diagonal(diff, 1.0)
    w = 1.0 / diff.prod(axis=1)  # barycentric weights
    if x is None:
        D = (w[None, :] / w[:, None]) / diff  # D[a, b] = l_b'(x_a), a != b
        np.fill_diagonal(D, 0.0)
        np.fill_diagonal(D, -D.sum(axis=1))
        return np.eye(p + 1), D
    x = np.asarray(x, dtype=np.float64)
    q, n = x.size, p + 1
    V = np.ones((q, n))
    dV = np.zeros((q, n))
    for b in range(n):  # product rule, n <= 11: tiny
        others = [c for c in range(n) if c != b]
        for c in others:
            V[:, b] *= (x - nodes[c]) / (nodes[b] - nodes[c])
        for c in others:
            t = np.full(q, 1.0 / (nodes[b] - nodes[c]))
            for d in others:
                if d != c:
                    t *= (x - nodes[d]) / (nodes[b] - nodes[d])
            dV[:, b] += t
    return V, dV


def _along(X: np.ndarray, M: np.ndarray, axis: int) -> np.ndarray:
    """Apply the 1-D matrix M (q, n) along tensor axis 0 (i), 1 (j) or 2 (k) of
    X (3, c, nk, nj, ni) (component-major) by a plain matmul on a reshaped view."""
    d, c, nk, nj, ni = X.shape
    if axis == 0:
        return X @ M.T  # contracts ni (last axis)
    if axis == 1:
        return M @ X  # contracts nj (second to last)
    Y = M @ X.reshape(d, c, nk, nj * ni)
    return Y.reshape(d, c, -1, nj, ni)


def _frame_measures(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """a, b, c: (3, ...) component-major columns of J. Returns (det, scaled det)."""
    det = (a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2])
           + a[2] * (b[0] * c[1] - b[1] * c[0]))
    den = np.sqrt((a * a).sum(0) * (b * b).sum(0) * (c * c).sum(0))
    return det, np.divide(det, den, out=np.zeros_like(det), where=den > 0)


@njit(cache=True)
def element_lattice(points, cells, e, n):  # pragma: no cover (compiled)
    """(n, n, n, 3) node coordinates X[k, j, i] of element e (tensor order, i fastest)."""
    X = np.empty((n, n, n, 3))
    for k in range(n):
        for j in range(n):
            for i in range(n):
                q = cells[e, i + n * j + n * n * k]
                for d in range(3):
                    X[k, j, i, d] = points[q, d]
    return X


@njit(parallel=True, cache=True, fastmath=False)
def _nodes_kernel(points, cells, D, sj, dmin, dmax):  # pragma: no cover (compiled)
    """Jacobian columns at the element's own nodes: dX/dxi at node (i, j, k) is
    sum_m D[i, m] X[k, j, m] (and likewise along j, k); minimum scaled det, min/max det."""
    n = D.shape[0]
    for e in prange(cells.shape[0]):
        X = element_lattice(points, cells, e, n)
        smin = np.inf
        mn = np.inf
        mx = -np.inf
        for k in range(n):
            for j in range(n):
                for i in range(n):
                    a0 = a1 = a2 = b0 = b1 = b2 = c0 = c1 = c2 = 0.0
                    for m in range(n):
                        w = D[i, m]
                        a0 += w * X[k, j, m, 0]
                        a1 += w * X[k, j, m, 1]
                        a2 += w * X[k, j, m, 2]
                        w = D[j, m]
                        b0 += w * X[k, m, i, 0]
                        b1 += w * X[k, m, i, 1]
                        b2 += w * X[k, m, i, 2]
                        w = D[k, m]
                        c0 += w * X[m, j, i, 0]
                        c1 += w * X[m, j, i, 1]
                        c2 += w * X[m, j, i, 2]
                    det, s = _det_scaled(a0, a1, a2, b0, b1, b2, c0, c1, c2)
                    smin = min(smin, s)
                    mn = min(mn, det)
                    mx = max(mx, det)
        sj[e] = smin
        dmin[e] = mn
        dmax[e] = mx


def _as_arrays(mesh_or_tuple) -> tuple[np.ndarray, np.ndarray, int]:
    if isinstance(mesh_or_tuple, HexMesh):
        return mesh_or_tuple.points, mesh_or_tuple.cells, int(mesh_or_tuple.order)
    try:
        points, cells, order = mesh_or_tuple
    except (TypeError, ValueError):
        raise InputError("expected a HexMesh or a (points, cells, order) tuple") from None
    return np.asarray(points), np.asarray(cells), int(order)


def jacobian_extremes(mesh_or_tuple, samples: str = "nodes"):
    """Per element (min scaled Jacobian, min det J, max det J) over the sample points.

    samples: "nodes" (the element's (p+1)^3 nodes) or "gauss" ((p+1)^3 Gauss-Legendre points).
    Derivatives by sum factorisation; det J w.r.t. the reference cube [-1, 1]^3."""
    points, cells, p = _as_arrays(mesh_or_tuple)
    n = p + 1
    if cells.ndim != 2 or cells.shape[1] != n**3:
        raise InputError(f"cells of order {p} need {n**3} nodes each, got shape {cells.shape}")
    if samples == "nodes":
        V, D = lagrange_matrices(p)
        interp = False
    elif samples == "gauss":
        V, D = lagrange_matrices(p, np.polynomial.legendre.leggauss(n)[0])
        interp = True
    else:
        raise OptionError(f"samples must be 'nodes' or 'gauss', got {samples!r}")
    ne = cells.shape[0]
    sj = np.empty(ne)
    dmin = np.empty(ne)
    dmax = np.empty(ne)
    if not interp and USE_NUMBA:
        _nodes_kernel(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(cells),
                      np.ascontiguousarray(D), sj, dmin, dmax)
        return sj, dmin, dmax
    for lo in range(0, ne, CHUNK):
        X = np.moveaxis(points[cells[lo:lo + CHUNK]], -1, 0).reshape(3, -1, n, n, n)
        if interp:
            Xi = _along(_along(_along(X, D, 0), V, 1), V, 2)
            Xj = _along(_along(_along(X, V, 0), D, 1), V, 2)
            Xk = _along(_along(_along(X, V, 0), V, 1), D, 2)
        else:
            Xi, Xj, Xk = _along(X, D, 0), _along(X, D, 1), _along(X, D, 2)
        c = X.shape[1]
        Xi, Xj, Xk = (a.reshape(3, c, -1) for a in (Xi, Xj, Xk))
        det, scaled = _frame_measures(Xi, Xj, Xk)
        sj[lo:lo + c] = scaled.min(axis=1)
        dmin[lo:lo + c] = det.min(axis=1)
        dmax[lo:lo + c] = det.max(axis=1)
    return sj, dmin, dmax


def scaled_jacobian(mesh_or_tuple, samples: str = "nodes") -> np.ndarray:
    """(ne,) scaled Jacobian per element: Verdict's definition for p = 1, otherwise the minimum
    of det J / (|J1||J2||J3|) over the samples ("nodes" or "gauss")."""
    points, cells, p = _as_arrays(mesh_or_tuple)
    if p == 1:
        return scaled_jacobian_linear(points, cells[:, tensor_to_vtk_hex(1)])
    return jacobian_extremes((points, cells, p), samples)[0]


def min_det_jacobian(mesh_or_tuple, samples: str = "nodes") -> np.ndarray:
    """(ne,) minimum det J over the samples (reference cube [-1, 1]^3)."""
    return jacobian_extremes(mesh_or_tuple, samples)[1]


def _ratio(dmin: np.ndarray, dmax: np.ndarray) -> np.ndarray:
    den = np.maximum(np.abs(dmin), np.abs(dmax))
    return np.divide(dmin, den, out=np.zeros_like(dmin), where=den > 0)


def jacobian_ratio(mesh_or_tuple, samples: str = "nodes") -> np.ndarray:
    """(ne,) min det J / max det J over the samples; in [-1, 1], <= 0 iff some sample is
    inverted (computed as min / max(|min|, |max|))."""
    _, dmin, dmax = jacobian_extremes(mesh_or_tuple, samples)
    return _ratio(dmin, dmax)


# ---------------------------------------------------------------- summaries
def summarize(values: np.ndarray) -> dict:
    """min, p5, median, max, n_invalid (values <= 0) and n of a quality array (plain floats)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return {"min": float("nan"), "p5": float("nan"), "median": float("nan"),
                "max": float("nan"), "n_invalid": 0, "n": 0}
    q = np.percentile(v, [5, 50])
    return {"min": float(v.min()), "p5": float(q[0]), "median": float(q[1]),
            "max": float(v.max()), "n_invalid": int(np.count_nonzero(~(v > 0))), "n": int(v.size)}


HIST_EDGES = np.r_[-1.0, np.linspace(0.0, 0.5, 6)[:-1], np.linspace(0.5, 1.0, 11)]


def histogram(values: np.ndarray, edges: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Histogram over [-1, 1]: one bin for invalid values (< 0), 0.1-wide bins up to 0.5 and
    0.05-wide bins over [0.5, 1]. Values outside [-1, 1] (or NaN) land in the end bins, so
    the counts sum to the number of values. Returns (edges (nb+1,), counts (nb,))."""
    e = HIST_EDGES if edges is None else np.asarray(edges, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64).ravel()
    v = np.clip(np.nan_to_num(v, nan=e[0]), e[0], e[-1])
    counts, _ = np.histogram(v, bins=e)
    return e.copy(), counts


def quality_report(mesh: HexMesh, samples: str = "nodes", n_not_proven: int | None = None) -> dict:
    """Summaries of the scaled Jacobian and the Jacobian ratio, plus the histogram of the
    scaled Jacobian (JSON-ready), and "det_jacobian_bound": how many elements the Bezier lower
    bound of det J does not prove positive (gmsh's minDetJac criterion; sampled values, even the
    8 corners of a linear hex, can miss a fold between samples). n_not_proven: that count when
    the caller already has it (the pipeline's validity check), else it is computed here."""
    from vesselhex.mesh.untangle import curved_validity

    sj_min, dmin, dmax = jacobian_extremes(mesh, samples)
    sj = scaled_jacobian(mesh, samples) if mesh.order == 1 else sj_min
    ratio = _ratio(dmin, dmax)
    edges, counts = histogram(sj)
    if n_not_proven is None:  # trilinear det J too can dip below 0 between positive corners
        bound = curved_validity(mesh, ratio=ratio if samples == "nodes" else None)
        n_not_proven = int(np.count_nonzero(~(bound > 0)))
    return {
        "n_cells": mesh.n_cells,
        "order": int(mesh.order),
        "samples": samples,
        "scaled_jacobian": summarize(sj),
        "jacobian_ratio": summarize(ratio),
        "det_jacobian_bound": {"n_not_positive": int(n_not_proven)},
        "min_det_jacobian": float(dmin.min()) if dmin.size else float("nan"),
        "histogram": {"edges": edges.tolist(), "counts": counts.tolist()},
    }

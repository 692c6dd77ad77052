"""Geometry contraction of a closed surface towards its curve skeleton (Au et al. 2008).

Each iteration solves, in the least-squares sense,

    [ W_L L ]        [ 0       ]
    [ W_H   ] V' =   [ W_H V_t ]

through its normal equations (W_L^2 L^T L + W_H^2) V' = W_H^2 V_t, with L the Laplacian of the
CURRENT mesh (intrinsic-Delaunay cotangent Laplacian from ``robust_laplacian``, which stays finite on
the needle and zero-area triangles that contraction produces). After each step W_L <- s_L W_L
(capped) and W_H,i <- W_H,0 sqrt(A_i^0 / A_i^t), A_i the one-ring area.

Weight convention. The paper sets W_L^0 = 1e-3 sqrt(A) (A the mean face area). The cotangent
weights are dimensionless, so that value depends on the model's units (it contracts a model in
metres 1000x more slowly than the same model in millimetres). We therefore evaluate the paper's
formula after scaling the model to a mean face area of ``_REF_AREA`` = 1e4, i.e. W_L^0 = 0.1: the
result is independent of the input's units (a vessel in metres contracts like the same vessel in
mm). Measured on the vessel surfaces here: 0.1 contracts in ~8 iterations; the paper's value taken
literally in mm (about 1e-3) needs ~11, in metres never within 20. An explicit ``w_l0`` is used as
given (dimensionless, for the cotangent L).
"""
from __future__ import annotations

import igl
import numpy as np
import robust_laplacian
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from vesselhex.errors import InputError

# mean face area of the internally rescaled model at which the paper's W_L^0 formula is applied
_REF_AREA = 1e4
# largest off-diagonal cotangent weight (0.5 (cot a + cot b)) accepted from the plain cot matrix
_MAX_COT = 50.0


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(nf,) triangle areas of the mesh (V (n, 3), F (nf, 3))."""
    e1 = V[F[:, 1]] - V[F[:, 0]]
    e2 = V[F[:, 2]] - V[F[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def one_ring_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n,) sum of the areas of the triangles around each vertex."""
    a = face_areas(V, F)
    return np.bincount(F.ravel(), weights=np.repeat(a, 3), minlength=V.shape[0])


def _laplacian(V: np.ndarray, F: np.ndarray) -> tuple[sp.csr_matrix, bool]:
    """Cotangent Laplacian (positive semi-definite, no mass matrix) and whether the robust one was used.

    The plain cotangent matrix (igl, ~10x faster) is used while every weight is moderate; once the
    contracting mesh has needle triangles (|cot| > _MAX_COT, angles below ~0.6 degrees) the
    intrinsic-Delaunay Laplacian of ``robust_laplacian`` (finite on degenerate triangles) takes over.
    """
    C = sp.csr_matrix(-igl.cotmatrix(V, F))
    off = C.data[C.indices != np.repeat(np.arange(C.shape[0]), np.diff(C.indptr))]
    if np.all(np.isfinite(C.data)) and (off.size == 0 or np.abs(off).max() < _MAX_COT):
        return C, False
    L, _M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(V), np.ascontiguousarray(F))
    L = sp.csr_matrix(L)
    if not np.all(np.isfinite(L.data)):
        L.data[~np.isfinite(L.data)] = 0.0
    return L, True


def contract(
    V: np.ndarray,
    F: np.ndarray,
    max_iter: int = 20,
    s_l: float = 3.0,
    w_l0: float | None = None,
    w_h0: float = 1.0,
    area_ratio: float = 1e-6,
    w_l_max: float = 2048.0,
    stall: float = 0.1,
) -> tuple[np.ndarray, dict]:
    """Contract a closed, consistently oriented triangle surface towards its curve skeleton.

    V: (n, 3) float vertex coordinates (any length unit); F: (nf, 3) int triangle indices.
    max_iter: maximum number of linear solves; s_l: growth factor of the contraction weight W_L;
    w_l0: initial W_L (dimensionless, for the cotangent Laplacian); None = the paper's
    1e-3 sqrt(mean face area) evaluated in unit-independent scaling (see module docstring);
    w_h0: initial attraction weight; area_ratio: stop when total area < area_ratio * initial area;
    w_l_max: cap of W_L; stall: once W_L is capped, stop when an iteration removes less than this
    fraction of the area (on vessels the area plateaus near 1e-3 of the original: a ribbon about
    1e-3 of the perimeter wide, thin enough for the skeleton).

    Returns (Vc (n, 3) contracted positions in the input units, info) with info keys:
    ``iterations``, ``area_history`` (total area after each iteration, first = initial),
    ``area_ratio`` (final / initial area), ``w_l`` (final W_L), ``converged`` (ratio reached),
    ``stop_reason``.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"contract: expected V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    if not np.all(np.isfinite(V)):
        raise InputError("contract: vertex coordinates contain NaN or infinity")
    if F.size == 0 or F.min() < 0 or F.max() >= V.shape[0]:
        raise InputError("contract: face indices out of range or no faces")
    n = V.shape[0]

    # work in a unit-independent frame: centred, mean face area = _REF_AREA
    mean_area = float(face_areas(V, F).mean())
    if not mean_area > 0:
        raise InputError("contract: all triangles have zero area")
    centre = V.mean(axis=0)
    scale = np.sqrt(_REF_AREA / mean_area)
    X = (V - centre) * scale

    a0 = face_areas(X, F)
    area0 = float(a0.sum())
    ring0 = one_ring_areas(X, F)
    ring0 = np.maximum(ring0, 1e-12 * area0 / n)
    w_l = 1e-3 * np.sqrt(a0.mean()) if w_l0 is None else float(w_l0)
    w_h = np.full(n, float(w_h0))

    history = [area0]
    best = X.copy()
    stop = "max_iter"
    n_robust = 0
    it = 0
    for it in range(1, max_iter + 1):
        L, robust = _laplacian(X, F)
        n_robust += robust
        A = (w_l * w_l) * (L.T @ L) + sp.diags(w_h * w_h)
        rhs = (w_h * w_h)[:, None] * X
        try:
            # SPD system: symmetric-mode SuperLU with a minimum-degree ordering of A + A^T is
            # 2-3x faster than the default COLAMD used by factorized()
            lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
            Xn = lu.solve(rhs)
        except RuntimeError:  # singular factor: stop with what we have
            stop = "solver_failed"
            break
        if not np.all(np.isfinite(Xn)):
            stop = "nan"
            break
        area = float(face_areas(Xn, F).sum())
        if area >= history[-1] or (w_l >= w_l_max and area > history[-1] * (1.0 - stall)):
            # no longer decreasing. Early steps (small W_L) decrease slowly but steadily; once W_L
            # is capped the growing W_H pins the (ribbon-thin) mesh and the area creeps down.
            history.append(area)
            stop = "area_stalled"
            if area < history[-2]:
                best = Xn
            break
        X = best = Xn
        history.append(area)
        if area < area_ratio * area0:
            stop = "area_ratio"
            break
        w_l = min(w_l * s_l, w_l_max)
        ring = one_ring_areas(X, F)
        w_h = w_h0 * np.sqrt(ring0 / np.maximum(ring, 1e-30 * area0))
        # bound the attraction weights: nearly-zero rings otherwise make the system stiff
        np.minimum(w_h, 1e4 * w_h0, out=w_h)

    final_area = float(face_areas(best, F).sum())
    Vc = best / scale + centre
    info = {
        "iterations": it,
        "area_history": np.asarray(history),
        "area_ratio": final_area / area0,
        "w_l": w_l,
        "converged": final_area < area_ratio * area0,
        "stop_reason": stop,
        "robust_laplacian_iterations": n_robust,
    }
    return Vc, info

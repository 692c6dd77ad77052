"""Vectorised transfinite maps: edges (linear / quadratic), quads (Coons patch), hexes.

All maps take node *parameters* (from a distribution) rather than assuming equispaced nodes, and are
batched over entities. Node arrays are indexed by local node indices: a quad's nodes x[f, i, j]
(i along a, j along b); a hex's nodes x[b, i, j, k] (i along xi, j along eta, k along zeta).
"""
from __future__ import annotations

import numpy as np


def edge_linear(x0: np.ndarray, x1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Straight edges. x0, x1: (ne, d); t: (n,) or (ne, n) parameters -> (ne, n, d)."""
    t = np.broadcast_to(np.asarray(t, dtype=float), (x0.shape[0], np.shape(t)[-1]))[..., None]
    return x0[:, None, :] * (1.0 - t) + x1[:, None, :] * t


def edge_quadratic(x0: np.ndarray, xm: np.ndarray, x1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Quadratic edges through x0 (t=0), xm (t=1/2), x1 (t=1) (order elevation).

    x0, xm, x1: (ne, d); t: (n,) or (ne, n) -> (ne, n, d).
    """
    t = np.broadcast_to(np.asarray(t, dtype=float), (x0.shape[0], np.shape(t)[-1]))[..., None]
    l0 = 2.0 * (t - 0.5) * (t - 1.0)
    lm = -4.0 * t * (t - 1.0)
    l1 = 2.0 * t * (t - 0.5)
    return x0[:, None, :] * l0 + xm[:, None, :] * lm + x1[:, None, :] * l1


def quad_parameters(ta0: np.ndarray, ta1: np.ndarray, tb0: np.ndarray, tb1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blending parameters (r, s) of the face nodes, each (nf, n, n) indexed [f, i, j].

    ta0, ta1: (nf, n) parameters of the edges b=0 and b=1 (running along a);
    tb0, tb1: (nf, n) parameters of the edges a=0 and a=1 (running along b).
    Node (i, j) sits where the parameter-space lines joining (ta0[i], 0)-(ta1[i], 1) and
    (0, tb0[j])-(1, tb1[j]) cross, so r = t along every boundary edge (matching distributions on
    opposite edges give r = t_i, s = t_j exactly).
    """
    a = ta0[:, :, None]
    da = (ta1 - ta0)[:, :, None]
    c = tb0[:, None, :]
    dc = (tb1 - tb0)[:, None, :]
    r = (a + da * c) / (1.0 - da * dc)
    s = c + dc * r
    return r, s


def quad_coons(edges: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Coons patch (the paper's eq. 1) of batched quads.

    edges: (nf, 4, n, d) boundary curves E0 (b=0, along a), E1 (a=1, along b), E2 (b=1, along a),
           E3 (a=0, along b), each running in + direction of its axis; corners must agree.
    r, s: (nf, n, n) or (n, n) blending parameters of node (i, j) (see quad_parameters).
    Returns (nf, n, n, d) indexed [f, i, j]; boundary nodes reproduce the edges.
    (The result is a view of a coordinate-first array: numpy is much faster with the long node
    axis innermost than with the 3 coordinates innermost.)
    """
    nf, _, n, d = edges.shape
    e = np.moveaxis(edges, -1, 0)  # (d, nf, 4, n)
    e0, e1, e2, e3 = (np.ascontiguousarray(e[:, :, q]) for q in range(4))  # (d, nf, n)
    r = np.broadcast_to(r, (nf, n, n))
    s = np.broadcast_to(s, (nf, n, n))
    p00, p10 = e0[:, :, :1, None], e0[:, :, -1:, None]
    p01, p11 = e2[:, :, :1, None], e2[:, :, -1:, None]
    # (1-s) E0(i) + s E2(i) + (1-r) E3(j) + r E1(j) - bilinear(corners)
    x = e0[:, :, :, None] + s * (e2 - e0)[:, :, :, None]
    x += e3[:, :, None, :] + r * (e1 - e3)[:, :, None, :]
    x -= p00 + r * (p10 - p00) + s * (p01 - p00) + (r * s) * (p11 - p10 - p01 + p00)
    # Reproduce the boundary curves bit-exactly (the blend is exact only up to rounding).
    x[:, :, :, 0] = e0
    x[:, :, :, -1] = e2
    x[:, :, 0, :] = e3
    x[:, :, -1, :] = e1
    return np.moveaxis(x, 0, -1)


def hex_interior(faces: list[np.ndarray], r: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Interior nodes of batched hexes by trilinear transfinite interpolation (Boolean sum).

    faces: 6 arrays (nb, n, n, d) of the block faces in the order xi=0, xi=1, eta=0, eta=1, zeta=0,
           zeta=1, each indexed by the two remaining block axes in increasing order ([j,k], [i,k], [i,j]).
           Edges and corners are taken from the faces (they must agree where faces meet).
    r, s, t: (nb, n) blending parameters along xi, eta, zeta.
    Returns (nb, n-2, n-2, n-2, d) indexed [b, i, j, k] for the interior nodes 1..n-2: a view of a
    C-contiguous (d, nb, k, j, i) array (see hex_interior_kji).
    """
    return hex_interior_kji(faces, r, s, t).transpose(1, 4, 3, 2, 0)


def hex_interior_kji(faces: list[np.ndarray], r: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """As hex_interior, but returns the C-contiguous (d, nb, m, m, m) array indexed [d, b, k, j, i]
    (i fastest: the order of the block-interior node range).

    P_xi + P_eta (I - P_xi) + P_zeta (I - P_xi)(I - P_eta): the residuals are evaluated on the faces
    only, so the 3-D work is three rank-one updates of the interior.
    """
    fi0, fi1, fj0, fj1, fk0, fk1 = (np.moveaxis(f, -1, 0) for f in faces)  # (d, nb, n, n)
    rc = r[None, :, :, None]  # weight along the first face axis (i) of eta / zeta faces

    def res_xi(face):  # face [d, b, i, *]: residual after interpolation along i
        return face - face[:, :, :1] - rc * (face[:, :, -1:] - face[:, :, :1])

    dj0, dj1 = res_xi(fj0), res_xi(fj1)  # [d, b, i, k]
    dk0, dk1 = res_xi(fk0), res_xi(fk1)  # [d, b, i, j]
    sc = s[None, :, None, :]
    dk0 = dk0 - dk0[:, :, :, :1] - sc * (dk0[:, :, :, -1:] - dk0[:, :, :, :1])
    dk1 = dk1 - dk1[:, :, :, :1] - sc * (dk1[:, :, :, -1:] - dk1[:, :, :, :1])

    inner = slice(1, -1)
    tr = lambda a: np.ascontiguousarray(a[:, :, inner, inner].transpose(0, 1, 3, 2))  # noqa: E731
    # interior face arrays, transposed to [d, b, k, j] / [d, b, k, i] / [d, b, j, i]
    a_i0, a_i1 = tr(fi0), tr(fi1)
    b_j0, b_j1 = tr(dj0), tr(dj1)
    c_k0, c_k1 = tr(dk0), tr(dk1)
    d, nb, m = a_i0.shape[0], a_i0.shape[1], a_i0.shape[2]
    wr = r[None, :, None, None, 1:-1]
    ws = s[None, :, None, 1:-1, None]
    wt = t[None, :, 1:-1, None, None]
    x = np.empty((d, nb, m, m, m))
    tmp = np.empty_like(x)
    np.multiply(wr, (a_i1 - a_i0)[..., None], out=x)
    x += a_i0[..., None]
    x += b_j0[:, :, :, None, :]
    x += np.multiply(ws, (b_j1 - b_j0)[:, :, :, None, :], out=tmp)
    x += c_k0[:, :, None]
    x += np.multiply(wt, (c_k1 - c_k0)[:, :, None], out=tmp)
    return x

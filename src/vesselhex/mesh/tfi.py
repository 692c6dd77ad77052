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
    """
    e0, e1, e2, e3 = (edges[:, q] for q in range(4))
    r = np.broadcast_to(r, (edges.shape[0],) + r.shape[-2:])[..., None]
    s = np.broadcast_to(s, (edges.shape[0],) + s.shape[-2:])[..., None]
    p00 = e0[:, None, None, 0]
    p10 = e0[:, None, None, -1]
    p01 = e2[:, None, None, 0]
    p11 = e2[:, None, None, -1]
    x = (1.0 - s) * e0[:, :, None] + s * e2[:, :, None]
    x += (1.0 - r) * e3[:, None, :] + r * e1[:, None, :]
    x -= (1.0 - r) * (1.0 - s) * p00 + r * (1.0 - s) * p10 + r * s * p11 + (1.0 - r) * s * p01
    out = x
    # Reproduce boundary curves bit-exactly (the blend is exact only up to rounding).
    out[:, :, 0] = e0
    out[:, :, -1] = e2
    out[:, 0, :] = e3
    out[:, -1, :] = e1
    return out


def hex_interior(faces: list[np.ndarray], r: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Interior nodes of batched hexes by trilinear transfinite interpolation (Boolean sum).

    faces: 6 arrays (nb, n, n, d) of the block faces in the order xi=0, xi=1, eta=0, eta=1, zeta=0,
           zeta=1, each indexed by the two remaining block axes in increasing order ([j,k], [i,k], [i,j]).
           Edges and corners are taken from the faces (they must agree where faces meet).
    r, s, t: (nb, n) blending parameters along xi, eta, zeta.
    Returns (nb, n-2, n-2, n-2, d) indexed [b, i, j, k] for the interior nodes 1..n-2.

    Implementation: P_xi + P_eta (I - P_xi) + P_zeta (I - P_xi)(I - P_eta); the residuals are
    evaluated on the faces only, so the work is one pass over the interior.
    """
    fi0, fi1, fj0, fj1, fk0, fk1 = faces
    ri, rr = 1.0 - r, r  # (nb, n)
    si, ss = 1.0 - s, s
    ti, tt = 1.0 - t, t
    w = lambda v: v[:, 1:-1, None]  # noqa: E731  interior blend weights as (nb, m, 1)

    # eta faces [i, k]: residual after xi-interpolation
    def res_xi_on(face):  # face indexed [i, *]
        return face - ri[:, :, None, None] * face[:, :1] - rr[:, :, None, None] * face[:, -1:]

    dj0 = res_xi_on(fj0)[:, 1:-1, 1:-1]  # (nb, m, m, d) [i, k]
    dj1 = res_xi_on(fj1)[:, 1:-1, 1:-1]
    dk0 = res_xi_on(fk0)  # [i, j]
    dk1 = res_xi_on(fk1)
    # then eta-interpolation residual on zeta faces
    dk0 = (dk0 - si[:, None, :, None] * dk0[:, :, :1] - ss[:, None, :, None] * dk0[:, :, -1:])[:, 1:-1, 1:-1]
    dk1 = (dk1 - si[:, None, :, None] * dk1[:, :, :1] - ss[:, None, :, None] * dk1[:, :, -1:])[:, 1:-1, 1:-1]

    m = fi0.shape[1] - 2
    # [b, i, j, k, d]
    x = w(ri)[:, :, :, None, None] * fi0[:, None, 1:-1, 1:-1]
    x += w(rr)[:, :, :, None, None] * fi1[:, None, 1:-1, 1:-1]
    x += w(si)[:, None, :, :, None] * dj0[:, :, None]
    x += w(ss)[:, None, :, :, None] * dj1[:, :, None]
    x += w(ti)[:, None, None, :, 0, None] * dk0[:, :, :, None]
    x += w(tt)[:, None, None, :, 0, None] * dk1[:, :, :, None]
    assert x.shape[1:4] == (m, m, m)
    return x

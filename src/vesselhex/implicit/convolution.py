"""Convolution surface of a skeleton with the compact kernel K(r) = 35/16 (1 - r^2)^3 on [0, 1].

Field of the skeleton: F(x) = sum over segments of  int_0^L (1/lam(t)) K(|x - Gamma(t)| / lam(t)) dt,
Gamma(t) = a + t e (arc length), lam linear along each segment. The surface is F = c (the level);
value(x) = c - F(x) is negative inside. Radius control (REFERENCE.md §1): lam = R / sqrt(1 - (c/2)^(2/7))
puts the level set at distance R from a long straight segment of radius R.

Segments of constant lam use the closed form; tapering ones use Gauss-Legendre on the exact support
interval(s) (roots of a quadratic in t), split so that the pole of 1/lam(t) stays far from every piece.
A uniform cell grid lists, per cell, the segments whose support (segment inflated by its largest
lam) meets the cell, so the cost per point does not depend on the skeleton's size.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from vesselhex.errors import InputError, OptionError
from vesselhex.implicit.base import Projection
from vesselhex.implicit.projection import _as_points, newton_project
from vesselhex.skeleton.graph import Skeleton

_CHUNK = 1 << 20  # query points per chunk (bounds temporary memory to ~100 MB)
# Gauss-Legendre for the tapering integrands (degree <= 6 numerators over lam(t)^7): nodes per piece
# n = ceil(_GL_C / ln rho) + 5, rho the Bernstein radius of lam's root; measured on model integrands
# to give <= 1e-15 relative error for every rho (needs n = 32 at z = 1.5, 15 at z = 4, 5 at z = 1e6).
_Z_POLE = 4.0  # split so that each piece's (mid -> pole) distance is >= _Z_POLE half-lengths
_N_MIN, _N_MAX = 5, 20
_GL_C = 0.5 * (math.log(1e16) + 6.0 * math.log(16.0))
_EXTEND = 2.0  # virtual terminal extension length, in units of the terminal's lam
# An extension's field fades out (C2 smoothstep) over this distance past its terminal plane, in
# terminal radii: inside the vessel (up to the plane, where the mesh is cut) the radius is kept, but
# a neighbouring vessel that runs on past the plane (two carotids side by side, one ending earlier)
# is not bulged towards a vessel that is not there.
_FADE = 0.5


def _gl_table() -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre rules for n = 0.._N_MAX packed in rows: nodes (N+1, N), weights (N+1, N)."""
    X = np.zeros((_N_MAX + 1, _N_MAX))
    W = np.zeros((_N_MAX + 1, _N_MAX))
    for n in range(1, _N_MAX + 1):
        X[n, :n], W[n, :n] = np.polynomial.legendre.leggauss(n)
    return X, W


_GL_X, _GL_W = _gl_table()


def lambda_factor(level: float) -> float:
    """lam / R for level c: 1 / sqrt(1 - (c/2)^(2/7)) (REFERENCE.md §1)."""
    return 1.0 / math.sqrt(1.0 - (level / 2.0) ** (2.0 / 7.0))


# --------------------------------------------------------------------------- numba kernels


@nb.njit(cache=True, inline="always")
def _prim_f(u, r2):
    # int (r2 - u^2)^3 du
    u2 = u * u
    return u * (r2 * r2 * r2 - r2 * r2 * u2 + 0.6 * r2 * u2 * u2 - u2 * u2 * u2 / 7.0)


@nb.njit(cache=True, inline="always")
def _prim_g(u, r2):
    # int (r2 - u^2)^2 du
    u2 = u * u
    return u * (r2 * r2 - (2.0 / 3.0) * r2 * u2 + 0.2 * u2 * u2)


@nb.njit(cache=True)
def _integrate_taper(al, be, t0, h2, l0, dl, glx, glw, want_grad):
    """int over [al, be] of (1/lam)(1 - q/lam^2)^3 and of (1 - q/lam^2)^2/lam^3 * (1, t - t0).

    The integrands are degree-6/7 polynomials over lam(t)^k with lam's root (the pole) at
    tp = -l0/dl outside [0, L]: Gauss-Legendre converges like rho^(-2n), rho the Bernstein radius
    of the pole (with a degree-dependent factor); split into k pieces so that the pole is at least
    _Z_POLE half-lengths from each piece's middle, and pick n from rho."""
    hl = 0.5 * (be - al)
    tp = -l0 / dl
    dmin = min(abs(tp - al), abs(tp - be))
    k = int(math.ceil((_Z_POLE - 1.0) * hl / dmin))
    k = min(max(k, 1), 512)
    half = hl / k
    z = 1.0 + dmin / half  # nearest piece: (mid -> pole) distance in half-lengths
    ng = int(math.ceil(_GL_C / math.log(z + math.sqrt(z * z - 1.0)))) + 5
    ng = min(max(ng, _N_MIN), _N_MAX)
    F = 0.0
    S1 = 0.0
    S2 = 0.0
    for p in range(k):
        mid = al + (2 * p + 1) * half
        for g in range(ng):
            t = mid + half * glx[ng, g]
            w = half * glw[ng, g]
            lam = l0 + dl * t
            il2 = 1.0 / (lam * lam)
            dt = t - t0
            sf = 1.0 - (h2 + dt * dt) * il2
            s2 = sf * sf
            F += w * sf * s2 / lam
            if want_grad:
                wl = w * s2 * il2 / lam
                S1 += wl
                S2 += wl * dt
    return F, S1, S2


@nb.njit(cache=True)
def _segment_contrib(x0, x1, x2, s, a, e, L, lam0, dlam, lmax, const, glx, glw, want_grad):
    """Field F and gradient of F of segment s at x: returns (F, dF/dx0, dF/dx1, dF/dx2)."""
    d0 = x0 - a[s, 0]
    d1 = x1 - a[s, 1]
    d2 = x2 - a[s, 2]
    e0 = e[s, 0]
    e1 = e[s, 1]
    e2 = e[s, 2]
    t0 = d0 * e0 + d1 * e1 + d2 * e2
    hv0 = d0 - t0 * e0
    hv1 = d1 - t0 * e1
    hv2 = d2 - t0 * e2
    h2 = hv0 * hv0 + hv1 * hv1 + hv2 * hv2
    Ls = L[s]
    tc = min(max(t0, 0.0), Ls)
    lm = lmax[s]
    if h2 + (t0 - tc) * (t0 - tc) >= lm * lm:
        return 0.0, 0.0, 0.0, 0.0
    if const[s]:
        lam = lam0[s]
        r2 = 1.0 - h2 / (lam * lam)
        if r2 <= 0.0:
            return 0.0, 0.0, 0.0, 0.0
        rho = math.sqrt(r2)
        ulo = max(-rho, -t0 / lam)
        uhi = min(rho, (Ls - t0) / lam)
        if uhi <= ulo:
            return 0.0, 0.0, 0.0, 0.0
        F = 35.0 / 16.0 * (_prim_f(uhi, r2) - _prim_f(ulo, r2))
        if not want_grad:
            return F, 0.0, 0.0, 0.0
        A = _prim_g(uhi, r2) - _prim_g(ulo, r2)
        wh = r2 - uhi * uhi
        wl = r2 - ulo * ulo
        B = -(wh * wh * wh - wl * wl * wl) / 6.0
        c = -105.0 / 8.0 / (lam * lam)
        return (F, c * (hv0 * A - lam * B * e0), c * (hv1 * A - lam * B * e1),
                c * (hv2 * A - lam * B * e2))

    # tapering: support {t : |d - t e|^2 <= (l0 + t dl)^2} = {Aq t^2 - 2 Bq t + Cq <= 0};
    # cut [0, L] at the roots inside it and integrate the pieces where the quadratic is <= 0
    l0 = lam0[s]
    dl = dlam[s]
    Aq = 1.0 - dl * dl
    Bq = t0 + l0 * dl
    Cq = h2 + t0 * t0 - l0 * l0
    ra = Ls
    rb = Ls
    disc = Bq * Bq - Aq * Cq
    if disc > 0.0:
        sq = math.sqrt(disc)
        qq = Bq + sq if Bq >= 0.0 else Bq - sq
        if Aq != 0.0:
            r = qq / Aq
            if 0.0 < r < Ls:
                ra = r
        if qq != 0.0:
            r = Cq / qq
            if 0.0 < r < Ls:
                rb = r
    if ra > rb:
        ra, rb = rb, ra
    F = 0.0
    S1 = 0.0
    S2 = 0.0
    lo = 0.0
    for j in range(3):
        hi = ra if j == 0 else (rb if j == 1 else Ls)
        if hi > lo:
            tm = 0.5 * (lo + hi)
            if Aq * tm * tm - 2.0 * Bq * tm + Cq <= 0.0:
                f_, s1_, s2_ = _integrate_taper(lo, hi, t0, h2, l0, dl, glx, glw, want_grad)
                F += f_
                S1 += s1_
                S2 += s2_
            lo = hi
    F *= 35.0 / 16.0
    if not want_grad:
        return F, 0.0, 0.0, 0.0
    c = -105.0 / 8.0
    return F, c * (hv0 * S1 - e0 * S2), c * (hv1 * S1 - e1 * S2), c * (hv2 * S1 - e2 * S2)


@nb.njit(parallel=True, cache=True)
def _field_kernel(px, starts, ends, cell_segs, a, e, L, lam0, dlam, lmax, const, fade, glx, glw,
                  want_grad, out_f, out_g):
    n = px.shape[0]
    for i in nb.prange(n):
        F = 0.0
        g0 = 0.0
        g1 = 0.0
        g2 = 0.0
        for k in range(starts[i], ends[i]):
            s = cell_segs[k]
            w = 1.0
            dw = 0.0
            if fade[s] > 0.0:  # a terminal extension: faded out past its terminal plane
                sp = ((px[i, 0] - a[s, 0]) * e[s, 0] + (px[i, 1] - a[s, 1]) * e[s, 1]
                      + (px[i, 2] - a[s, 2]) * e[s, 2])
                if sp >= fade[s]:
                    continue
                if sp > 0.0:
                    t = sp / fade[s]
                    w = 1.0 - t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
                    dw = -30.0 * t * t * (1.0 - t) * (1.0 - t) / fade[s]
            f_, a0, a1, a2 = _segment_contrib(px[i, 0], px[i, 1], px[i, 2], s, a, e, L,
                                              lam0, dlam, lmax, const, glx, glw, want_grad)
            if w < 1.0:
                a0 = w * a0 + f_ * dw * e[s, 0]
                a1 = w * a1 + f_ * dw * e[s, 1]
                a2 = w * a2 + f_ * dw * e[s, 2]
                f_ = w * f_
            F += f_
            g0 += a0
            g1 += a1
            g2 += a2
        out_f[i] = F
        if want_grad:
            out_g[i, 0] = g0
            out_g[i, 1] = g1
            out_g[i, 2] = g2


@nb.njit(parallel=True, cache=True)
def _nearest_kernel(px, starts, ends, cell_segs, a, e, L, out_seg, out_t, out_d2):
    n = px.shape[0]
    for i in nb.prange(n):
        best = np.inf
        bs = -1
        bt = 0.0
        for k in range(starts[i], ends[i]):
            s = cell_segs[k]
            d0 = px[i, 0] - a[s, 0]
            d1 = px[i, 1] - a[s, 1]
            d2 = px[i, 2] - a[s, 2]
            t0 = d0 * e[s, 0] + d1 * e[s, 1] + d2 * e[s, 2]
            tc = min(max(t0, 0.0), L[s])
            q0 = d0 - tc * e[s, 0]
            q1 = d1 - tc * e[s, 1]
            q2 = d2 - tc * e[s, 2]
            dd = q0 * q0 + q1 * q1 + q2 * q2
            if dd < best:
                best = dd
                bs = s
                bt = tc
        out_seg[i] = bs
        out_t[i] = bt
        out_d2[i] = best


@nb.njit(parallel=True, cache=True)
def _ranges_kernel(px, origin, h, dims, keys, cstart, cend, out_s, out_e):
    nk = keys.shape[0]
    for i in nb.prange(px.shape[0]):
        out_s[i] = 0
        out_e[i] = 0
        fx = (px[i, 0] - origin[0]) / h
        fy = (px[i, 1] - origin[1]) / h
        fz = (px[i, 2] - origin[2]) / h
        # also rejects nan
        if not (0.0 <= fx < dims[0] and 0.0 <= fy < dims[1] and 0.0 <= fz < dims[2]):
            continue
        key = int(fx) + dims[0] * (int(fy) + dims[1] * int(fz))
        lo = 0
        hi = nk
        while lo < hi:
            mid = (lo + hi) >> 1
            if keys[mid] < key:
                lo = mid + 1
            else:
                hi = mid
        if lo < nk and keys[lo] == key:
            out_s[i] = cstart[lo]
            out_e[i] = cend[lo]


# --------------------------------------------------------------------------- cell grid


class _CellGrid:
    """Uniform grid: for each occupied cell, the segments whose support meets it (CSR)."""

    def __init__(self, a: np.ndarray, e: np.ndarray, L: np.ndarray, lmax: np.ndarray):
        h = float(max(2.0 * np.median(lmax), 0.25 * lmax.max()))
        self.h = h
        n_pc = np.maximum(1, np.ceil(L / h)).astype(np.int64)  # pieces no longer than a cell
        seg = np.repeat(np.arange(L.size), n_pc)
        j = np.arange(seg.size) - np.repeat(np.cumsum(n_pc) - n_pc, n_pc)
        ta = j * (L[seg] / n_pc[seg])
        tb = (j + 1) * (L[seg] / n_pc[seg])
        pa = a[seg] + ta[:, None] * e[seg]
        pb = a[seg] + tb[:, None] * e[seg]
        lm = lmax[seg][:, None]
        lo = np.minimum(pa, pb) - lm
        hi = np.maximum(pa, pb) + lm
        self.origin = lo.min(axis=0)
        ilo = np.floor((lo - self.origin) / h).astype(np.int64)
        ihi = np.floor((hi - self.origin) / h).astype(np.int64)
        self.dims = ihi.max(axis=0) + 1
        if float(np.prod(self.dims.astype(np.float64))) > 2.0**62:
            raise InputError("skeleton extent too large for its radii (cell grid overflow)")
        ext = ihi - ilo + 1
        cnt = ext.prod(axis=1)
        piece = np.repeat(np.arange(seg.size), cnt)
        loc = np.arange(piece.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ex = ext[piece]
        ix = ilo[piece, 0] + loc % ex[:, 0]
        iy = ilo[piece, 1] + (loc // ex[:, 0]) % ex[:, 1]
        iz = ilo[piece, 2] + loc // (ex[:, 0] * ex[:, 1])
        # keep cells whose centre is within lmax + half-diagonal of the piece
        cc = self.origin + (np.stack([ix, iy, iz], axis=1) + 0.5) * h
        dp = cc - pa[piece]
        ln = tb[piece] - ta[piece]
        ep = e[seg[piece]]
        tt = np.clip(np.einsum("ij,ij->i", dp, ep), 0.0, ln)
        dist = np.linalg.norm(dp - tt[:, None] * ep, axis=1)
        keep = dist <= lmax[seg[piece]] + 0.5 * math.sqrt(3.0) * h * (1 + 1e-9)
        key = ix[keep] + self.dims[0] * (iy[keep] + self.dims[1] * iz[keep])
        sg = seg[piece[keep]]
        order = np.lexsort((sg, key))
        key, sg = key[order], sg[order]
        first = np.ones(key.size, dtype=bool)
        first[1:] = (key[1:] != key[:-1]) | (sg[1:] != sg[:-1])
        key, sg = key[first], sg[first]
        self.keys, start = np.unique(key, return_index=True)
        self.start = start.astype(np.int64)
        self.end = np.append(self.start[1:], key.size).astype(np.int64)
        self.segs = np.ascontiguousarray(sg, dtype=np.int64)

    def ranges(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) -> start, end (n,) into self.segs of the candidate segments of each point."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        st = np.empty(x.shape[0], dtype=np.int64)
        en = np.empty(x.shape[0], dtype=np.int64)
        _ranges_kernel(x, self.origin, self.h, self.dims, self.keys, self.start, self.end, st, en)
        return st, en


# --------------------------------------------------------------------------- the surface


def junction_end_radii(E: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Radii (m,), (m,) at the two ends of each segment, where an end at a bifurcation point
    (degree >= 3) takes the smaller of the segment's two end radii."""
    deg = np.bincount(E.ravel(), minlength=R.shape[0])
    R0, R1 = R[E[:, 0]].copy(), R[E[:, 1]].copy()
    j0, j1 = deg[E[:, 0]] >= 3, deg[E[:, 1]] >= 3
    R0[j0] = np.minimum(R0[j0], R1[j0])
    R1[j1] = np.minimum(R1[j1], R[E[j1, 0]])
    return R0, R1


class ConvolutionSurface:
    """Convolution surface of a skeleton (ImplicitSurface protocol: value < 0 inside).

    skeleton: the centreline graph (radii at its points set the local vessel radius).
    level: the iso-value c of the field, 0 < c < 2.
    extend_terminals: continue each terminal segment virtually past its terminal point (straight,
        the terminal's radius, length 2 lam) so that the surface keeps the vessel's radius up to the
        terminal plane (the mesh is cut there); the extension's field fades out within half a
        radius past the plane, so it does not reach vessels beside the one that ends.
    junction_radius: "branch" (default): a segment that meets a bifurcation point starts there with
        the smaller of the two radii of its ends, so a daughter branch keeps its own radius up to the
        junction instead of flaring into a cone of the parent's radius; "point": use the point's radius.
    """

    def __init__(self, skeleton: Skeleton, level: float = 1.0, extend_terminals: bool = True,
                 junction_radius: str = "branch"):
        level = float(level)
        if not 0.0 < level < 2.0:
            raise OptionError(f"convolution level must be in (0, 2), got {level}")
        self.skeleton = skeleton
        self.level = level
        self.extend_terminals = bool(extend_terminals)
        self.kappa = lambda_factor(level)
        P = np.asarray(skeleton.points, dtype=np.float64)
        R = np.asarray(skeleton.radii, dtype=np.float64)
        E = np.asarray(skeleton.edges, dtype=np.int64).reshape(-1, 2)
        _check_skeleton(P, R, E)

        a, b = P[E[:, 0]], P[E[:, 1]]
        R0, R1 = R[E[:, 0]], R[E[:, 1]]
        if junction_radius == "branch":
            R0, R1 = junction_end_radii(E, R)
        elif junction_radius != "point":
            raise OptionError(f"junction_radius must be 'branch' or 'point', got {junction_radius!r}")
        if self.extend_terminals:
            deg = np.bincount(E.ravel(), minlength=P.shape[0])
            ends = []
            for col in (0, 1):  # terminal at this end of the edge: extend away from the other end
                m = deg[E[:, col]] == 1
                p, q = P[E[m, col]], P[E[m, 1 - col]]
                u = (p - q) / np.linalg.norm(p - q, axis=1, keepdims=True)
                rp = R[E[m, col]]
                ends.append((p, p + (_EXTEND * self.kappa * rp)[:, None] * u, rp))
            fade = np.concatenate([np.zeros(E.shape[0])] + [_FADE * t[2] for t in ends])
            a = np.concatenate([a] + [t[0] for t in ends])
            b = np.concatenate([b] + [t[1] for t in ends])
            R0 = np.concatenate([R0] + [t[2] for t in ends])
            R1 = np.concatenate([R1] + [t[2] for t in ends])
        else:
            fade = np.zeros(E.shape[0])
        self.n_real = E.shape[0]
        self._fade = fade
        d = b - a
        L = np.linalg.norm(d, axis=1)
        self._a = np.ascontiguousarray(a)
        self._e = np.ascontiguousarray(d / L[:, None])
        self._L = L
        self._R0, self._R1 = R0, R1
        lam0, lam1 = self.kappa * R0, self.kappa * R1
        self._lam0 = lam0
        self._dlam = (lam1 - lam0) / L
        self._const = np.abs(lam1 - lam0) <= 1e-14 * np.maximum(lam0, lam1)
        self._lmax = np.maximum(lam0, lam1)
        self._grid = _CellGrid(self._a, self._e, L, self._lmax)

    # ---- evaluation

    def _eval(self, x: np.ndarray, want_grad: bool) -> tuple[np.ndarray, np.ndarray | None]:
        x = _as_points(x)
        n = x.shape[0]
        F = np.empty(n)
        G = np.empty((n, 3)) if want_grad else np.empty((0, 3))
        for c0 in range(0, n, _CHUNK):
            c1 = min(n, c0 + _CHUNK)
            xc = np.ascontiguousarray(x[c0:c1])
            st, en = self._grid.ranges(xc)
            gc = np.empty((c1 - c0, 3)) if want_grad else np.empty((0, 3))
            fc = np.empty(c1 - c0)
            _field_kernel(xc, st, en, self._grid.segs, self._a, self._e, self._L, self._lam0,
                          self._dlam, self._lmax, self._const, self._fade, _GL_X, _GL_W, want_grad,
                          fc, gc)
            F[c0:c1] = fc
            if want_grad:
                G[c0:c1] = gc
        return F, (G if want_grad else None)

    def field(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) convolution field F(x) (>= 0; 2 on the axis of a long segment)."""
        return self._eval(x, False)[0]

    def field_gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) gradient of F."""
        return self._eval(x, True)[1]

    def value(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) c - F(x): negative inside, 0 on the wall."""
        return self.level - self.field(x)

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) gradient of value (= -grad F; zero outside the support)."""
        return -self._eval(x, True)[1]

    def value_and_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) -> value (n,), gradient (n, 3) in one pass."""
        F, G = self._eval(x, True)
        return self.level - F, -G

    def project(
        self,
        x: np.ndarray,
        scale: np.ndarray | None = None,
        plane_normal: np.ndarray | None = None,
        tol: float = 1e-9,
        max_iter: int = 50,
    ) -> Projection:
        """Newton projection onto F = c (see projection.newton_project); scale defaults to
        local_radius(x). Points outside the support (zero gradient) come back not converged."""
        x = _as_points(x)
        if scale is None:
            scale = self.local_radius(x)
        return newton_project(self, x, scale=scale, plane_normal=plane_normal, tol=tol,
                              max_iter=max_iter)

    # ---- skeleton look-ups

    def nearest_segment(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n, 3) -> segment index (n,) (indices >= n_real are terminal extensions), foot arc
        parameter t (n,) and distance (n,) to the nearest segment. Candidates come from the cell
        grid; points outside every support fall back to a brute-force search."""
        x = _as_points(x)
        n = x.shape[0]
        seg = np.empty(n, dtype=np.int64)
        t = np.empty(n)
        d2 = np.empty(n)
        for c0 in range(0, n, _CHUNK):
            c1 = min(n, c0 + _CHUNK)
            xc = np.ascontiguousarray(x[c0:c1])
            st, en = self._grid.ranges(xc)
            _nearest_kernel(xc, st, en, self._grid.segs, self._a, self._e, self._L,
                            seg[c0:c1], t[c0:c1], d2[c0:c1])
        far = np.flatnonzero(seg < 0)
        if far.size:
            seg[far], t[far], d2[far] = self._brute_nearest(x[far])
        return seg, t, np.sqrt(d2)

    def _brute_nearest(self, x: np.ndarray):
        ns = self._L.size
        step = max(1, (1 << 22) // max(ns, 1))
        seg = np.empty(x.shape[0], dtype=np.int64)
        tt = np.empty(x.shape[0])
        dd = np.empty(x.shape[0])
        for c0 in range(0, x.shape[0], step):
            xc = x[c0:c0 + step]
            d = xc[:, None, :] - self._a[None]
            t = np.clip(np.einsum("psk,sk->ps", d, self._e), 0.0, self._L)
            q = d - t[..., None] * self._e[None]
            d2 = np.einsum("psk,psk->ps", q, q)
            k = np.argmin(d2, axis=1)
            r = np.arange(xc.shape[0])
            seg[c0:c0 + step], tt[c0:c0 + step], dd[c0:c0 + step] = k, t[r, k], d2[r, k]
        return seg, tt, dd

    def local_radius(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) vessel radius of the nearest skeleton segment at the foot point."""
        seg, t, _ = self.nearest_segment(x)
        s = t / self._L[seg]
        return self._R0[seg] + s * (self._R1[seg] - self._R0[seg])

    def candidate_counts(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) number of segments the cell grid offers each point (diagnostics)."""
        st, en = self._grid.ranges(_as_points(x))
        return en - st


def _check_skeleton(P: np.ndarray, R: np.ndarray, E: np.ndarray) -> None:
    if P.ndim != 2 or P.shape[1] != 3 or R.shape != (P.shape[0],):
        raise InputError("skeleton points must be (n, 3) with radii (n,)")
    if E.shape[0] == 0:
        raise InputError("skeleton has no segments")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(R))):
        raise InputError("skeleton points or radii are not finite")
    if np.any(R <= 0):
        raise InputError(f"skeleton radius must be positive (point {int(np.argmin(R))})")
    if E.min() < 0 or E.max() >= P.shape[0]:
        raise InputError("skeleton edge refers to a missing point")
    L = np.linalg.norm(P[E[:, 1]] - P[E[:, 0]], axis=1)
    tiny = 1e-12 * max(1.0, float(np.abs(P).max()))
    if np.any(L <= tiny):
        raise InputError(f"skeleton segment {int(np.argmin(L))} has zero length")

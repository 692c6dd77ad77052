"""Signed distance to a triangle surface, behind the ImplicitSurface protocol.

The AABB tree is built once (igl.AABB) and reused by every query: libigl's `signed_distance`
rebuilds its tree per call, which dominated ray casting and projection.
Sign: the angle-weighted pseudonormal test (Baerentzen & Aanaes 2005) at the exact closest point
for a watertight, outward-oriented surface: face normal in a face's interior, the sum of the two
face normals on an edge, the angle-weighted vertex normal at a vertex. Otherwise (open surfaces)
the fast winding number of the face-centroid point cloud (octree expansion precomputed once),
with the distance taken from the exact closest point.
value < 0 inside. Queries are processed in chunks of `chunk` points to bound memory.

wall_only: the distance (and every closest point and unconstrained projection) is to the wall
faces only, the sign still from the closed surface; the zero set is then the wall, not the caps,
so wall nodes near a rim never snap onto a cap triangle. The value jumps across the cap planes.
"""
from __future__ import annotations

import igl
import numpy as np

from vesselhex.implicit.base import ON_SURFACE, Projection
from vesselhex.surface.clean import edge_table

_BARY_EPS = 1e-9  # barycentric coordinate below which the closest point is on an edge / vertex


class SignedDistanceSurface:
    """Exact signed distance to the triangles (V (n, 3), F (m, 3)), in the surface's units.

    wall_faces: optional (k,) ids of the wall faces (e.g. PreparedSurface.wall_faces). A
        plane-constrained projection always lands on them (cap-rim nodes land on the rim, not
        inside a cap that lies in the very plane they are constrained to). Default: all faces.
    wall_only: also measure the distance (value, gradient, closest, unconstrained projection) to
        the wall faces only; the sign stays that of the closed surface (see module docstring).
    """

    def __init__(
        self,
        V: np.ndarray,
        F: np.ndarray,
        wall_faces: np.ndarray | None = None,
        chunk: int = 1_000_000,
        wall_only: bool = False,
    ) -> None:
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        self.chunk = int(chunk)
        _, he2e, count = edge_table(self.F)
        self.watertight = bool(np.all(count == 2))
        n = np.cross(self.V[self.F[:, 1]] - self.V[self.F[:, 0]], self.V[self.F[:, 2]] - self.V[self.F[:, 0]])
        area2 = np.linalg.norm(n, axis=1)
        self.face_normals = n / np.maximum(area2, 1e-300)[:, None]
        self.diagonal = float(np.linalg.norm(self.V.max(0) - self.V.min(0)))
        self._tree = igl.AABB()
        self._tree.init(self.V, self.F)
        if self.watertight:
            self._setup_pseudonormals(he2e)
        else:
            self._setup_winding(area2)
        if wall_faces is None:
            self._wall_ids = None
            self._wallF = self.F
            self._wall_tree = self._tree
            self.wall_only = False
        else:
            self._wall_ids = np.asarray(wall_faces, dtype=np.int64)
            self._wallF = np.ascontiguousarray(self.F[self._wall_ids])
            self._wall_tree = igl.AABB()
            self._wall_tree.init(self.V, self._wallF)
            self.wall_only = bool(wall_only)
        self._is_wall = np.zeros(len(self.F), dtype=bool)
        self._is_wall[self._wall_ids if self._wall_ids is not None else slice(None)] = True

    @classmethod
    def from_prepared(cls, surf, wall_only: bool = True, **kw) -> "SignedDistanceSurface":
        """From a surface.PreparedSurface: projections (and by default the distance) avoid its caps."""
        return cls(surf.V, surf.F, wall_faces=surf.wall_faces if surf.caps else None, wall_only=wall_only, **kw)

    # -- set-up ------------------------------------------------------------------------------
    def _setup_pseudonormals(self, he2e: np.ndarray) -> None:
        m = len(self.F)
        self._vn = igl.per_vertex_normals(self.V, self.F, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE)
        en = np.zeros((int(he2e.max()) + 1, 3))
        np.add.at(en, he2e, np.repeat(self.face_normals, 3, axis=0))
        self._en = en
        # half-edge (f, i) runs F[f, i] -> F[f, i+1]: the edge opposite corner k is half-edge (k+1) % 3
        self._opp_edge = he2e.reshape(m, 3)[:, [1, 2, 0]]

    def _setup_winding(self, area2: np.ndarray) -> None:
        P = self.V[self.F].mean(axis=1)
        self._wn = (P, self.face_normals.copy(), 0.5 * area2)
        point_indices, CH, _, _ = igl.octree(P)
        CM, R, EC = igl.fast_winding_number_precompute(P, self._wn[1], self._wn[2], point_indices, CH, 2)
        self._wn_tree = (point_indices, CH, CM, R, EC)

    # -- queries ------------------------------------------------------------------------------
    def _chunks(self, x: np.ndarray):
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        for s in range(0, len(x), self.chunk):
            yield s, x[s : s + self.chunk]

    def _sign(self, x: np.ndarray, I: np.ndarray, C: np.ndarray) -> np.ndarray:
        """(n,) +1 outside / -1 inside for points x with closest point C on face I (of all faces)."""
        if not self.watertight:
            P, N, A = self._wn
            w = igl.fast_winding_number(P, N, A, *self._wn_tree, x, 2.0)
            return np.where(w > 0.5, -1.0, 1.0)
        T = self.V[self.F[I]]  # (n, 3, 3)
        e0, e1, d = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0], C - T[:, 0]
        d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
        d20, d21 = (d * e0).sum(1), (d * e1).sum(1)
        den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
        B = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
        small = B <= _BARY_EPS
        ns = small.sum(1)
        N = self.face_normals[I].copy()
        on_edge = ns == 1
        if on_edge.any():
            k = np.argmax(small[on_edge], axis=1)
            N[on_edge] = self._en[self._opp_edge[I[on_edge], k]]
        at_vertex = ns >= 2
        if at_vertex.any():
            k = np.argmax(B[at_vertex], axis=1)
            N[at_vertex] = self._vn[self.F[I[at_vertex], k]]
        return np.where(np.einsum("ij,ij->i", x - C, N) < 0, -1.0, 1.0)

    def _query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance (n,), closest face (n,, global id), closest point (n, 3) on the distance surface."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        S = np.empty(len(x))
        I = np.empty(len(x), dtype=np.int64)
        C = np.empty((len(x), 3))
        for s, xc in self._chunks(x):
            d2, i, c = self._tree.squared_distance(self.V, self.F, xc)
            sgn = self._sign(xc, i, c)
            if self.wall_only:
                off = np.flatnonzero(~self._is_wall[i])
                if off.size:
                    d2w, iw, cw = self._wall_tree.squared_distance(self.V, self._wallF, xc[off])
                    d2[off], i[off], c[off] = d2w, self._wall_ids[iw], cw
            e = s + len(xc)
            S[s:e] = sgn * np.sqrt(d2)
            I[s:e] = i
            C[s:e] = c
        return S, I, C

    def value(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed distance, negative inside (length units)."""
        return self._query(x)[0]

    def closest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) -> closest points (n, 3) on the distance surface (the wall if wall_only), face ids (n,)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        if self.wall_only:
            return self._closest_wall(x)
        return self._closest(x, self._tree, self.F)

    def _closest(self, x, tree, F) -> tuple[np.ndarray, np.ndarray]:
        C = np.empty((len(x), 3))
        I = np.empty(len(x), dtype=np.int64)
        for s, xc in self._chunks(x):
            _, i, c = tree.squared_distance(self.V, F, xc)
            C[s : s + len(xc)] = c
            I[s : s + len(xc)] = i
        return C, I

    def _onto_rim(self, y: np.ndarray, x0: np.ndarray, N: np.ndarray, on: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point to each y (k, 3) on the wall's boundary edges (its rims) that lie in the
        plane through x0 (k, 3) with unit normal N (k, 3), both ends within on (k,) of it (a cap's
        plane: rims are flattened into theirs). Returns (points (k, 3), found (k,))."""
        if "_rim_edges" not in self.__dict__:
            E, _, count = edge_table(self._wallF)
            self._rim_edges = E[count == 1]
        E = self._rim_edges
        out, found = y.copy(), np.zeros(len(y), dtype=bool)
        if not len(E):
            return out, found
        A, B = self.V[E[:, 0]], self.V[E[:, 1]]
        AB = B - A
        for k in range(len(y)):  # few points: those the iterations left off the wall
            inplane = (np.abs((A - x0[k]) @ N[k]) <= on[k]) & (np.abs((B - x0[k]) @ N[k]) <= on[k])
            if not inplane.any():
                continue
            a, ab = A[inplane], AB[inplane]
            t = np.clip(((y[k] - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
            q = a + t[:, None] * ab
            j = int(np.argmin(np.linalg.norm(q - y[k], axis=1)))
            out[k] = q[j] - ((q[j] - x0[k]) @ N[k]) * N[k]
            found[k] = True
        return out, found

    def _closest_wall(self, x) -> tuple[np.ndarray, np.ndarray]:
        C, I = self._closest(x, self._wall_tree, self._wallF)
        return C, (I if self._wall_ids is None else self._wall_ids[I])

    def _gradient_from(self, x, S, I, C) -> np.ndarray:
        d = x - C
        L = np.linalg.norm(d, axis=1)
        small = L <= 1e-12 * max(self.diagonal, 1e-300)
        g = np.where(small[:, None], self.face_normals[I], d / np.where(small, 1.0, L)[:, None])
        # (x - c)/|x - c| points away from the surface; outside that is the gradient, inside it is -grad
        g[~small] *= np.where(S[~small] < 0, -1.0, 1.0)[:, None]
        return g

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) unit gradient sign(d) (x - closest) / |d|; the face normal where d ~ 0."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        return self._gradient_from(x, *self._query(x))

    def value_and_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both from one closest-point query: ((n,), (n, 3))."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        S, I, C = self._query(x)
        return S, self._gradient_from(x, S, I, C)

    def project(
        self,
        x: np.ndarray,
        scale: np.ndarray | None = None,
        plane_normal: np.ndarray | None = None,
        tol: float = 1e-9,
        max_iter: int = 100,
    ) -> Projection:
        """Closest-point projection of (n, 3) points onto the surface.

        Without plane_normal: one exact query (residual 0, all converged), onto the wall faces
        if wall_only, else onto all faces.
        With plane_normal (n, 3): alternate closest point on the wall faces and orthogonal
        projection back into the plane through each start point, until the point moves less
        than tol * scale; the result lies exactly in the plane and within the residual of the surface.
        scale: (n,) length scale (default: the surface's bounding-box diagonal).
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        n = len(x)
        if plane_normal is None:
            C, _ = self.closest(x)
            return Projection(points=C, converged=np.ones(n, dtype=bool), residual=np.zeros(n))
        sc = np.full(n, self.diagonal) if scale is None else np.broadcast_to(np.asarray(scale, float), (n,)).copy()
        N = np.asarray(plane_normal, dtype=np.float64).reshape(-1, 3)
        N = N / np.linalg.norm(N, axis=1, keepdims=True)
        y = x.copy()
        res = np.full(n, np.inf)
        active = np.arange(n)
        wall_normals = self.face_normals if self._wall_ids is None else self.face_normals[self._wall_ids]
        for _ in range(max_iter):
            ya, xa, Na = y[active], x[active], N[active]
            c, i = self._closest(ya, self._wall_tree, self._wallF)
            # back into the plane through the start point
            ynew = c - np.einsum("ij,ij->i", c - xa, Na)[:, None] * Na
            # or, where the wall's face is not parallel to the plane, straight to where the face's
            # plane meets the plane (a Newton step: alternating alone crawls when they are nearly so)
            nf = wall_normals[i]
            g = np.einsum("ij,ij->i", nf, Na)
            det = 1.0 - g * g
            r1 = np.einsum("ij,ij->i", ya - c, nf)
            r2 = np.einsum("ij,ij->i", ya - xa, Na)
            l1 = (r1 - g * r2) / np.where(det > 1e-6, det, 1.0)
            l2 = (r2 - g * r1) / np.where(det > 1e-6, det, 1.0)
            z = ya - l1[:, None] * nf - l2[:, None] * Na
            # only where the closest point is inside its face (y - c along the face normal): at an
            # edge or a corner (a cap's rim) the face's plane is not the surface, and the step
            # can stand still off it
            dist = np.linalg.norm(ya - c, axis=1)
            interior = np.abs(r1) >= 0.999 * dist
            use = (det > 1e-6) & interior & (np.linalg.norm(z - ya, axis=1) <= 0.5 * sc[active])
            ynew[use] = z[use]
            res[active] = np.linalg.norm(ynew - c, axis=1)
            step = np.linalg.norm(ynew - ya, axis=1)
            y[active] = ynew
            done = (res[active] <= tol * sc[active]) | (step <= 0.1 * tol * sc[active])
            active = active[~done]
            if len(active) == 0:
                break
        if len(active):
            c, _ = self._closest(y[active], self._wall_tree, self._wallF)
            res[active] = np.linalg.norm(y[active] - c, axis=1)
        # still off the wall (> ON_SURFACE), at the iteration limit or standing still, on a face
        # all but parallel to the plane (a sliver of a cut surface lying in its cap's plane):
        # alternating does not move there (rate g^2 ~ 1). As a last resort, in a cap's plane the
        # point goes onto the cap's rim, which lies in it; in other planes, to the nearest point
        # of that face's crossing with the plane
        left = np.flatnonzero(res > ON_SURFACE * sc)
        if left.size:
            z, ok = self._onto_rim(y[left], x[left], N[left], ON_SURFACE * sc[left])
            on_rim = left[ok]
            y[on_rim] = z[ok]
            if on_rim.size:
                c, _ = self._closest(y[on_rim], self._wall_tree, self._wallF)
                res[on_rim] = np.linalg.norm(y[on_rim] - c, axis=1)
            left = left[~ok]
        stale = False  # y[left] moved since res[left] was measured
        for _ in range(3):
            if not left.size:
                break
            c, i = self._closest(y[left], self._wall_tree, self._wallF)
            res[left] = np.linalg.norm(y[left] - c, axis=1)
            stale = False
            g = np.einsum("ij,ij->i", wall_normals[i], N[left])
            flat = np.flatnonzero((1.0 - g * g <= 1e-6) & (res[left] > ON_SURFACE * sc[left]))
            if not flat.size:
                break
            a = left[flat]
            z, ok = _face_plane_nearest(self.V[self._wallF[i[flat]]], x[a], N[a], y[a], c[flat])
            if not ok.any():
                break
            y[a[ok]] = z[ok]
            stale = True
        if stale:
            c, _ = self._closest(y[left], self._wall_tree, self._wallF)
            res[left] = np.linalg.norm(y[left] - c, axis=1)
        conv = res <= tol * sc
        return Projection(points=y, converged=conv, residual=res)


def _face_plane_nearest(T: np.ndarray, x0: np.ndarray, N: np.ndarray, y: np.ndarray, c: np.ndarray,
                        eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point to y (k, 3) of where each triangle T (k, 3, 3) meets the plane through x0
    (k, 3) with unit normal N (k, 3): the segment between its edges' crossings (vertices within
    eps x the triangle's size of the plane count as on it), or, for a triangle in the plane,
    c (k, 3), y's closest point on it. Returns (points (k, 3), found (k,)); found is False where
    the triangle does not reach the plane."""
    s = np.einsum("kvj,kj->kv", T - x0[:, None, :], N)
    size = np.linalg.norm(T[:, 1] - T[:, 0], axis=1) + np.linalg.norm(T[:, 2] - T[:, 0], axis=1)
    s = np.where(np.abs(s) <= eps * size[:, None], 0.0, s)
    cand = np.full((len(T), 6, 3), np.nan)
    for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        sa, sb = s[:, a], s[:, b]
        cross = sa * sb < 0
        t = np.where(cross, sa / np.where(cross, sa - sb, 1.0), 0.0)
        cand[cross, k] = (T[:, a] + t[:, None] * (T[:, b] - T[:, a]))[cross]
        on = s[:, a] == 0
        cand[on, 3 + a] = T[on, a]
    have = ~np.isnan(cand[..., 0])
    found = have.any(axis=1)
    # the crossing is a segment: its two ends are the pair of candidates farthest apart
    diff = np.linalg.norm(cand[:, :, None, :] - cand[:, None, :, :], axis=3)
    diff = np.where(np.isnan(diff), -1.0, diff)
    flat = diff.reshape(len(T), -1).argmax(axis=1)
    i0, i1 = np.divmod(flat, 6)
    rows = np.arange(len(T))
    P, Q = cand[rows, i0], cand[rows, i1]
    PQ = Q - P
    u = np.clip(np.einsum("kj,kj->k", y - P, PQ) / np.maximum(np.einsum("kj,kj->k", PQ, PQ), 1e-300), 0.0, 1.0)
    out = np.where((s == 0).all(axis=1)[:, None], c, P + u[:, None] * PQ)
    out = out - np.einsum("kj,kj->k", out - x0, N)[:, None] * N  # exactly in the plane
    found &= np.all(np.isfinite(out), axis=1)
    return np.where(found[:, None], out, y), found


"""Signed distance to a triangle surface (libigl), behind the ImplicitSurface protocol.

Sign: pseudonormal test for a watertight, outward-oriented surface; otherwise the
winding-number sign with the distance taken from the exact closest point (libigl's
winding-number modes return only an approximate magnitude, REFERENCE.md section 6).
value < 0 inside. Queries are processed in chunks of `chunk` points to bound memory.
"""
from __future__ import annotations

import igl
import numpy as np

from vesselhex.implicit.base import Projection
from vesselhex.surface.clean import edge_table


class SignedDistanceSurface:
    """Exact signed distance to the triangles (V (n, 3), F (m, 3)), in the surface's units.

    wall_faces: optional (k,) ids of the faces a plane-constrained projection may land on
        (e.g. PreparedSurface.wall_faces, so cap-rim nodes land on the rim, not inside a cap
        that lies in the very plane they are constrained to). Default: all faces.
    """

    def __init__(
        self,
        V: np.ndarray,
        F: np.ndarray,
        wall_faces: np.ndarray | None = None,
        chunk: int = 1_000_000,
    ) -> None:
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.F = np.ascontiguousarray(F, dtype=np.int64)
        self.chunk = int(chunk)
        _, _, count = edge_table(self.F)
        self.watertight = bool(np.all(count == 2))
        n = np.cross(self.V[self.F[:, 1]] - self.V[self.F[:, 0]], self.V[self.F[:, 2]] - self.V[self.F[:, 0]])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
        self.diagonal = float(np.linalg.norm(self.V.max(0) - self.V.min(0)))
        self._tree = igl.AABB()
        self._tree.init(self.V, self.F)
        if wall_faces is None:
            self._wallF = self.F
            self._wall_tree = self._tree
            self._wall_ids = None
        else:
            self._wall_ids = np.asarray(wall_faces, dtype=np.int64)
            self._wallF = np.ascontiguousarray(self.F[self._wall_ids])
            self._wall_tree = igl.AABB()
            self._wall_tree.init(self.V, self._wallF)

    @classmethod
    def from_prepared(cls, surf, **kw) -> "SignedDistanceSurface":
        """From a surface.PreparedSurface; plane-constrained projections avoid its cap faces."""
        return cls(surf.V, surf.F, wall_faces=surf.wall_faces if surf.caps else None, **kw)

    # -- queries ------------------------------------------------------------------------------
    def _chunks(self, x: np.ndarray):
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        for s in range(0, len(x), self.chunk):
            yield s, x[s : s + self.chunk]

    def _query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance (n,), closest face (n,), closest point (n, 3)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        S = np.empty(len(x))
        I = np.empty(len(x), dtype=np.int64)
        C = np.empty((len(x), 3))
        mode = (
            igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL
            if self.watertight
            else igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
        )
        for s, xc in self._chunks(x):
            sd, i, c, _ = igl.signed_distance(xc, self.V, self.F, sign_type=mode)
            e = s + len(xc)
            I[s:e] = i
            C[s:e] = c
            if self.watertight:
                S[s:e] = sd
            else:
                S[s:e] = np.where(sd < 0, -1.0, 1.0) * np.linalg.norm(xc - c, axis=1)
        return S, I, C

    def value(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed distance, negative inside (length units)."""
        return self._query(x)[0]

    def closest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) -> closest surface points (n, 3), their face ids (n,)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        return self._closest(x, self._tree, self.F)

    def _closest(self, x, tree, F) -> tuple[np.ndarray, np.ndarray]:
        C = np.empty((len(x), 3))
        I = np.empty(len(x), dtype=np.int64)
        for s, xc in self._chunks(x):
            _, i, c = tree.squared_distance(self.V, F, xc)
            C[s : s + len(xc)] = c
            I[s : s + len(xc)] = i
        return C, I

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) unit gradient sign(d) (x - closest) / |d|; the face normal where d ~ 0."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        S, I, C = self._query(x)
        d = x - C
        L = np.linalg.norm(d, axis=1)
        small = L <= 1e-12 * max(self.diagonal, 1e-300)
        g = np.where(small[:, None], self.face_normals[I], d / np.where(small, 1.0, L)[:, None])
        # (x - c)/|x - c| points away from the surface; outside that is the gradient, inside it is -grad
        g[~small] *= np.where(S[~small] < 0, -1.0, 1.0)[:, None]
        return g

    def project(
        self,
        x: np.ndarray,
        scale: np.ndarray | None = None,
        plane_normal: np.ndarray | None = None,
        tol: float = 1e-9,
        max_iter: int = 100,
    ) -> Projection:
        """Closest-point projection of (n, 3) points onto the surface.

        Without plane_normal: one exact query (residual 0, all converged).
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
        for _ in range(max_iter):
            ya = y[active]
            c, _ = self._closest(ya, self._wall_tree, self._wallF)
            # back into the plane through the start point
            ynew = c - np.einsum("ij,ij->i", c - x[active], N[active])[:, None] * N[active]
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
        conv = res <= tol * sc
        return Projection(points=y, converged=conv, residual=res)

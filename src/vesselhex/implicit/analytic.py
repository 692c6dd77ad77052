"""Small exact surfaces (signed distance functions) for tests of the later pipeline stages."""
from __future__ import annotations

import numpy as np

from vesselhex.errors import OptionError
from vesselhex.implicit.base import Projection
from vesselhex.implicit.projection import _as_points, newton_project


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not n > 0:
        raise OptionError(f"{what} must be a non-zero vector")
    return v / n


def _positive(r: float, what: str) -> float:
    r = float(r)
    if not r > 0:
        raise OptionError(f"{what} must be positive, got {r}")
    return r


class Cylinder:
    """Infinite circular cylinder: value = distance to the axis - radius (exact SDF)."""

    def __init__(self, axis_point, axis_dir, radius: float):
        self.axis_point = np.asarray(axis_point, dtype=np.float64).reshape(3)
        self.axis_dir = _unit(axis_dir, "axis_dir")
        self.radius = _positive(radius, "radius")

    def _radial(self, x: np.ndarray) -> np.ndarray:
        d = _as_points(x) - self.axis_point
        return d - (d @ self.axis_dir)[:, None] * self.axis_dir

    def value(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed distance."""
        return np.linalg.norm(self._radial(x), axis=1) - self.radius

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) unit radial direction (zero on the axis)."""
        r = self._radial(x)
        n = np.linalg.norm(r, axis=1, keepdims=True)
        return np.divide(r, n, out=np.zeros_like(r), where=n > 0)

    def local_radius(self, x: np.ndarray) -> np.ndarray:
        return np.full(_as_points(x).shape[0], self.radius)

    def project(self, x, scale=None, plane_normal=None, tol: float = 1e-9) -> Projection:
        """Exact radial projection; with plane_normal, Newton within each plane (the plane's
        section is an ellipse). Points on the axis are reported not converged."""
        x = _as_points(x)
        if plane_normal is not None:
            return newton_project(self, x, scale=scale, plane_normal=plane_normal, tol=tol)
        r = self._radial(x)
        n = np.linalg.norm(r, axis=1)
        ok = n > 1e-12 * self.radius  # on the axis (up to rounding) the direction is undefined
        p = x.copy()
        p[ok] += (self.radius / n[ok] - 1.0)[:, None] * r[ok]
        res = np.where(ok, 0.0, np.inf)
        return Projection(p, ok, res)


class Sphere:
    """Sphere: value = distance to the centre - radius (exact SDF)."""

    def __init__(self, centre, radius: float):
        self.centre = np.asarray(centre, dtype=np.float64).reshape(3)
        self.radius = _positive(radius, "radius")

    def value(self, x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(_as_points(x) - self.centre, axis=1) - self.radius

    def gradient(self, x: np.ndarray) -> np.ndarray:
        d = _as_points(x) - self.centre
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.divide(d, n, out=np.zeros_like(d), where=n > 0)

    def local_radius(self, x: np.ndarray) -> np.ndarray:
        return np.full(_as_points(x).shape[0], self.radius)

    def project(self, x, scale=None, plane_normal=None, tol: float = 1e-9) -> Projection:
        """Exact closest point on the sphere, or with plane_normal on the circle where the plane
        through x cuts the sphere. Not converged: x at the centre (of the circle), or the plane
        misses the sphere."""
        x = _as_points(x)
        if plane_normal is None:
            c = np.broadcast_to(self.centre, x.shape)
            r = np.full(x.shape[0], self.radius)
            ok = np.ones(x.shape[0], dtype=bool)
        else:
            nrm = np.broadcast_to(np.asarray(plane_normal, dtype=np.float64), x.shape)
            nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
            off = np.einsum("ij,ij->i", x - self.centre, nrm)
            c = self.centre + off[:, None] * nrm
            r2 = self.radius**2 - off**2
            ok = r2 > 0
            r = np.sqrt(np.maximum(r2, 0.0))
        d = x - c
        n = np.linalg.norm(d, axis=1)
        ok &= n > 1e-12 * self.radius
        p = x.copy()
        p[ok] = c[ok] + (r[ok] / n[ok])[:, None] * d[ok]
        return Projection(p, ok, np.where(ok, 0.0, np.inf))

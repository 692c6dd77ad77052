"""Reference directions carried along a branch with minimal twist, and polyline arc length."""
from __future__ import annotations

import numpy as np


def arclength(pts: np.ndarray) -> np.ndarray:
    """(k,) arc length at each vertex of the polyline pts (k, 3), from 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def any_perpendicular(n: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit vector n (3,)."""
    a = np.zeros(3)
    a[int(np.argmin(np.abs(n)))] = 1.0
    v = np.cross(n, a)
    return v / np.linalg.norm(v)


def rotation_minimising(points: np.ndarray, tangents: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """Double-reflection rotation-minimising frame (Wang et al. 2008).

    points, tangents: (k, 3) (tangents unit); r0: (3,) unit, perpendicular to tangents[0].
    Returns (k, 3) reference vectors, each unit and perpendicular to its tangent.
    """
    k = len(points)
    r = np.empty((k, 3))
    r[0] = r0
    for i in range(k - 1):
        v1 = points[i + 1] - points[i]
        c1 = v1 @ v1
        if c1 > 0:
            rl = r[i] - (2.0 / c1) * (v1 @ r[i]) * v1
            tl = tangents[i] - (2.0 / c1) * (v1 @ tangents[i]) * v1
        else:
            rl, tl = r[i], tangents[i]
        v2 = tangents[i + 1] - tl
        c2 = v2 @ v2
        ri = rl - (2.0 / c2) * (v2 @ rl) * v2 if c2 > 1e-30 else rl
        ri = ri - (ri @ tangents[i + 1]) * tangents[i + 1]
        r[i + 1] = ri / np.linalg.norm(ri)
    return r


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of v (k, 3) about unit axes (k, 3) by angles (k,)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - c)


def signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> float:
    """Angle rotating a to b about axis (all (3,), a and b perpendicular to axis)."""
    return float(np.arctan2(np.cross(a, b) @ axis, a @ b))


def reduce_quarter(angle: float) -> float:
    """Reduce an angle modulo 90 deg into [-45, 45) deg (the template's symmetry)."""
    q = np.pi / 2
    return float((angle + q / 2) % q - q / 2)

"""Geometry shared by the block builders (blocks/build.py, blocks/sidebranch.py): branch
polylines, wall rays and cross-section wall points (lengths in the skeleton's units)."""
from __future__ import annotations

import numpy as np

from vesselhex.errors import MeshingError
from vesselhex.implicit.projection import ray_to_surface

RAY_WINDOW = (0.7, 1.4)  # accepted wall-ray length, in section radii; else in-plane projection


class Polyline:
    """A branch's polyline with arc length, radius and tangent lookup."""

    def __init__(self, points: np.ndarray, radii: np.ndarray):
        self.p = points
        self.r = radii
        seg = np.diff(points, axis=0)
        self.len = np.linalg.norm(seg, axis=1)
        self.dir = seg / self.len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.len)])
        self.length = float(self.s[-1])

    def at(self, t: np.ndarray):
        """Positions (k,3), radii (k,), segment tangents (k,3) at arc lengths t (k,)."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.length)
        j = np.clip(np.searchsorted(self.s, t, side="right") - 1, 0, len(self.len) - 1)
        w = ((t - self.s[j]) / self.len[j])[:, None]
        pos = self.p[j] * (1 - w) + self.p[j + 1] * w
        rad = self.r[j] * (1 - w[:, 0]) + self.r[j + 1] * w[:, 0]
        return pos, rad, self.dir[j]


def branch_radii(R: np.ndarray, path: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """Radii along a branch; at a bifurcation end the branch keeps its own radius (the smaller of
    the junction's and its neighbour's), as the convolution surface does (junction_radius="branch")."""
    r = R[path].astype(float).copy()
    if deg[path[0]] >= 3:
        r[0] = min(r[0], r[1])
    if deg[path[-1]] >= 3:
        r[-1] = min(r[-1], r[-2])
    return r


def rays(surface, origins, dirs, tmax):
    t, hit = ray_to_surface(surface, origins, dirs, tmax)
    return np.asarray(t, dtype=float), np.asarray(hit, dtype=bool)


def plane_dirs(e1: np.ndarray, e2: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(k, a, 3) in-plane directions at the given angles for frames e1, e2 (k, 3)."""
    c, s = np.cos(angles), np.sin(angles)
    return e1[:, None, :] * c[None, :, None] + e2[:, None, :] * s[None, :, None]


def section_rays(surface, centre: np.ndarray, e1: np.ndarray, e2: np.ndarray, radius: np.ndarray,
                 n_rays: int) -> np.ndarray:
    """(k, n_rays) distance to the wall along n_rays rays in the planes (e1, e2) (k, 3) from
    centres (k, 3), at angles 2 pi j / n_rays from e1, reaching 2.5 x radius (k,); inf where a ray
    misses."""
    dirs = plane_dirs(e1, e2, np.arange(n_rays) * (2 * np.pi / n_rays))
    t, hit = rays(surface, np.repeat(centre, n_rays, axis=0), dirs.reshape(-1, 3), np.repeat(2.5 * radius, n_rays))
    return np.where(hit, t, np.inf).reshape(-1, n_rays)


def roundness(t: np.ndarray, ref: np.ndarray, miss: float = np.inf) -> np.ndarray:
    """(k,) worst deviation max_j |log(t_kj / ref_k)| of the ray lengths t (k, n) (section_rays)
    from a reference length ref (k,); a missing ray (inf) counts as the ratio `miss`. A section
    is clean (one round lumen) when it is at most log(clean_ratio)."""
    ratio = np.where(np.isinf(t), miss, t / ref[:, None])
    return np.max(np.abs(np.log(np.maximum(ratio, 1e-12))), axis=1)


def wall_points(surface, centre, dirs, radius, normal, on_cap=None):
    """Wall points along in-plane rays (k, a, 3) from centres (k, 3); falls back to a projection
    within the section plane from the nominal circle where a ray misses or is far off.
    on_cap: (k, 3) inward unit normals of sections that lie on a cap of a closed surface (zero
    rows elsewhere): their rays start just inside the vessel and their points are projected back
    into the section plane."""
    k, a, _ = dirs.shape
    r = np.repeat(radius, a)
    nrm = np.repeat(normal, a, axis=0)
    o = np.repeat(centre, a, axis=0)
    d = dirs.reshape(-1, 3)
    inward = np.zeros((k * a, 3)) if on_cap is None else np.repeat(on_cap, a, axis=0)
    cap = np.any(inward != 0, axis=1)
    t, hit = rays(surface, o + 0.02 * r[:, None] * inward, d, 2.5 * r)
    ok = hit & (t > RAY_WINDOW[0] * r) & (t < RAY_WINDOW[1] * r)
    pts = o + d * np.where(ok, t, r)[:, None]
    redo = ~ok | cap
    if redo.any():
        idx = np.flatnonzero(redo)
        proj = surface.project(pts[idx], scale=r[idx], plane_normal=nrm[idx])
        good = proj.placed(r[idx])
        pts[idx[good]] = proj.points[good]
        # where the in-plane projection fails, a ray hit outside the usual window still lies on the wall
        far = idx[~good & hit[idx] & ~cap[idx]]
        pts[far] = o[far] + d[far] * t[far, None]
        lost = idx[~good & ~(hit[idx] & ~cap[idx])]
        if lost.size:
            raise MeshingError(f"{lost.size} cross-section wall point(s) could not be placed on the surface "
                               f"(near {np.round(pts[lost[0]], 3).tolist()})")
    return pts.reshape(k, a, 3)

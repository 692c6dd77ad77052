"""Skeleton validation: every problem a user can make gets one clear InputError."""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from vesselhex.errors import InputError
from vesselhex.skeleton.graph import Skeleton

MAX_DEGREE = 3  # until n-furcations exist


def validate(sk: Skeleton, source: str = "skeleton") -> Skeleton:
    """Check a skeleton; return it with arrays in canonical dtypes or raise InputError.

    Checks: shapes, finite coordinates, unknown point ids, radius <= 0 or not finite,
    self-loops and zero-length segments, duplicate segments, several components, cycles,
    points of degree > 3, isolated points.
    """
    pts = np.asarray(sk.points, dtype=np.float64)
    rad = np.asarray(sk.radii, dtype=np.float64).reshape(-1)
    edges = np.asarray(sk.edges)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{source}: points must be an (n, 3) array, got shape {pts.shape}")
    n = pts.shape[0]
    if n < 2:
        raise InputError(f"{source}: a skeleton needs at least 2 points, got {n}")
    if rad.shape[0] != n:
        raise InputError(f"{source}: {rad.shape[0]} radii for {n} points")
    if not np.all(np.isfinite(pts)):
        i = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise InputError(f"{source}: point {i} has a non-finite coordinate")
    bad = ~np.isfinite(rad) | (rad <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{source}: radius of point {i} is {rad[i]!r} (radii must be finite and > 0)"
                         + (f"; {int(bad.sum())} points affected" if bad.sum() > 1 else ""))
    if edges.size == 0:
        raise InputError(f"{source}: no segments")
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise InputError(f"{source}: segments must be pairs of point ids, got shape {edges.shape}")
    if not np.issubdtype(edges.dtype, np.integer):
        if not np.all(np.isfinite(edges)) or np.any(edges != np.round(edges)):
            raise InputError(f"{source}: segment point ids must be integers")
    edges = edges.astype(np.int64)
    unknown = (edges < 0) | (edges >= n)
    if unknown.any():
        k = int(np.flatnonzero(unknown.any(axis=1))[0])
        raise InputError(f"{source}: segment {k} refers to unknown point id {int(edges[k][unknown[k]][0])} "
                         f"(valid ids 0..{n - 1})")
    if np.any(edges[:, 0] == edges[:, 1]):
        k = int(np.flatnonzero(edges[:, 0] == edges[:, 1])[0])
        raise InputError(f"{source}: segment {k} joins point {int(edges[k, 0])} to itself")
    length = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1)
    scale = float(np.max(rad))
    short = length <= 1e-9 * max(scale, float(np.ptp(pts, axis=0).max()))
    if short.any():
        k = int(np.flatnonzero(short)[0])
        raise InputError(f"{source}: segment {k} ({int(edges[k, 0])}-{int(edges[k, 1])}) has zero length")
    key = np.sort(edges, axis=1)
    uniq = np.unique(key, axis=0)
    if uniq.shape[0] != key.shape[0]:
        raise InputError(f"{source}: {key.shape[0] - uniq.shape[0]} duplicate segment(s)")
    deg = np.bincount(edges.ravel(), minlength=n)
    if np.any(deg == 0):
        i = int(np.flatnonzero(deg == 0)[0])
        raise InputError(f"{source}: point {i} belongs to no segment ({int((deg == 0).sum())} isolated point(s))")
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    ncomp, labels = connected_components(adj, directed=False)
    if ncomp > 1:
        sizes = np.bincount(labels)
        raise InputError(f"{source}: skeleton has {ncomp} disconnected components "
                         f"(sizes {', '.join(map(str, sorted(sizes.tolist(), reverse=True)[:6]))}); mesh one tree at a time")
    if len(edges) != n - 1:
        raise InputError(f"{source}: skeleton has {len(edges) - n + 1} cycle(s); vessel skeletons must be trees")
    if np.any(deg > MAX_DEGREE):
        i = int(np.flatnonzero(deg > MAX_DEGREE)[0])
        raise InputError(f"{source}: point {i} joins {int(deg[i])} segments; only bifurcations "
                         f"(degree <= {MAX_DEGREE}) are supported")
    return Skeleton(points=pts, radii=rad, edges=edges, names=dict(sk.names))

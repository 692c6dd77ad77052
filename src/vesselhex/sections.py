"""Plane cross-sections of triangle meshes, and the lumen's boundary ellipse in a section plane.

The plane {x : (x - origin) . normal = 0} cuts every triangle whose vertices lie on both sides.
A vertex exactly on the plane counts as being on the positive side (symbolic perturbation), so
every crossing triangle has exactly two crossing edges and the segments chain into loops by
topology alone (no geometric merging). On a consistently oriented manifold every crossed edge
is entered by one triangle's segment and left by its neighbour's, so loops are ordered by list
ranking (pointer jumping), vectorised over all crossed edges at once.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from vesselhex.ellipse import mvee
from vesselhex.errors import InputError


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"{what} must be 3 finite numbers, got {v!r}")
    nrm = float(np.linalg.norm(v))
    if nrm == 0.0:
        raise InputError(f"{what} must not be the zero vector")
    return v / nrm


def plane_frame(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane directions (e1, e2) with (e1, e2, normal) right-handed."""
    n = _unit(normal, "normal")
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])


def plane_section(
    V: np.ndarray, F: np.ndarray, origin: np.ndarray, normal: np.ndarray, allow_open: bool = False
) -> list[np.ndarray]:
    """Intersect a triangle mesh with a plane.

    V: (nv, 3) vertices, F: (nf, 3) triangles (consistently oriented, manifold where cut).
    Returns a list of closed polylines, each (k_i, 3) (the closing segment from the last point
    back to the first is implied), longest first. For an outward-oriented surface, loops around
    material run counter-clockwise seen from the side the normal points to.
    A plane that contains a planar part of the mesh (an end cap) counts it as on the positive
    side: to section at a cap, move the origin slightly inwards.
    Chains that end on a mesh boundary (open surfaces) raise InputError unless allow_open=True,
    in which case they are returned too (as open polylines).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise InputError(f"plane_section needs V (n, 3) and F (m, 3), got {V.shape} and {F.shape}")
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    n = _unit(normal, "normal")
    s = (V - o) @ n
    # round-off around a plane through vertices (e.g. a ring of a swept tube): snap to exactly 0,
    # so such vertices all count as on the positive side
    s[np.abs(s) <= 1e-12 * max(float(np.abs(V - o).max()), 1e-300)] = 0.0
    pos = s >= 0.0
    pf = pos[F]
    cut = pf.any(axis=1) & ~pf.all(axis=1)
    if not np.any(cut):
        return []
    Fc = F[cut].astype(np.int64)
    a = Fc  # directed edges a -> b of each triangle: (0,1), (1,2), (2,0)
    b = np.roll(Fc, -1, axis=1)
    pa, pb = pos[a], pos[b]
    enter = ~pa & pb  # - -> + edge: where the triangle's segment starts
    leave = pa & ~pb  # + -> - edge: where it ends
    rows = np.arange(Fc.shape[0])
    ie = np.argmax(enter, axis=1)
    il = np.argmax(leave, axis=1)
    nv = np.int64(V.shape[0])

    def key(i: np.ndarray) -> np.ndarray:
        va, vb = a[rows, i], b[rows, i]
        return np.minimum(va, vb) * nv + np.maximum(va, vb)

    k_start, k_end = key(ie), key(il)
    keys, inv = np.unique(np.concatenate([k_start, k_end]), return_inverse=True)
    m = keys.size
    start, end = inv[: rows.size], inv[rows.size :]
    if np.bincount(start, minlength=m).max() > 1 or np.bincount(end, minlength=m).max() > 1:
        raise InputError("plane_section: the mesh is non-manifold or not consistently oriented where the plane cuts it")
    succ = np.full(m, -1, dtype=np.int64)
    succ[start] = end
    pred = np.full(m, -1, dtype=np.int64)
    pred[end] = start

    # intersection point on each crossed edge (computed from its lower-index vertex: symmetric)
    v0, v1 = keys // nv, keys % nv
    t = s[v0] / (s[v0] - s[v1])
    pts = V[v0] + t[:, None] * (V[v1] - V[v0])

    ncomp, label = connected_components(coo_matrix((np.ones(rows.size), (start, end)), shape=(m, m)), directed=True, connection="weak")
    is_open = np.zeros(ncomp, dtype=bool)
    is_open[label[succ < 0]] = True
    if np.any(is_open) and not allow_open:
        raise InputError("plane_section: the plane cuts the mesh's boundary (open surface); cap it or pass allow_open=True")
    # break every cycle just before its smallest node, then rank by distance to the chain's end
    root = np.full(ncomp, m, dtype=np.int64)
    np.minimum.at(root, label, np.arange(m))
    nxt = succ.copy()
    closed_roots = root[~is_open]
    nxt[pred[closed_roots]] = -1
    dist = (nxt >= 0).astype(np.int64)
    while True:
        active = nxt >= 0
        if not np.any(active):
            break
        idx = np.flatnonzero(active)
        dist[idx] += dist[nxt[idx]]
        nxt[idx] = nxt[nxt[idx]]
    # segments run clockwise about the normal around material: list each chain end-first instead
    order = np.lexsort((dist, label))
    bounds = np.flatnonzero(np.diff(label[order])) + 1
    loops = []
    scale = max(float(np.abs(pts).max()), 1.0)
    for chunk in np.split(order, bounds):
        p = pts[chunk]
        # vertices on the plane give repeated points: drop them (cyclically for closed loops)
        closed = not is_open[label[chunk[0]]]
        nb = np.roll(p, -1, axis=0) if closed else np.vstack([p[1:], p[-1:] + np.inf])
        keep = np.linalg.norm(p - nb, axis=1) > 1e-13 * scale
        p = p[keep] if np.any(keep) else p[:1]
        loops.append(p)
    loops.sort(key=lambda q: -q.shape[0])
    return loops


def _polygon_area(p2: np.ndarray) -> float:
    x, y = p2[:, 0], p2[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _contains_origin(p2: np.ndarray) -> bool:
    """Crossing-number test of (0, 0) against the closed polygon p2 (k, 2)."""
    x0, y0 = p2[:, 0], p2[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    straddle = (y0 > 0.0) != (y1 > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (0.0 - y0) * (x1 - x0) / (y1 - y0)
    return bool(np.count_nonzero(straddle & (xc > 0.0)) % 2)


def _distance_to_origin(p2: np.ndarray) -> float:
    a, b = p2, np.roll(p2, -1, axis=0)
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.where(dd > 0, -np.einsum("ij,ij->i", a, d) / dd, 0.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * d, axis=1)))


def lumen_boundary(
    V: np.ndarray, F: np.ndarray, origin: np.ndarray, normal: np.ndarray, frame: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The section loop around `origin`, in 2-D plane coordinates.

    Returns (points2d (k, 2), frame (2, 3)): points2d[i] = ((x_i - origin) . e1, (x_i - origin) . e2)
    for the loop x_i that encloses the origin (the innermost one if several do), or else the loop
    nearest to it; counter-clockwise in (e1, e2). frame: (2, 3) orthonormal in-plane directions
    (default plane_frame(normal)); it is re-orthonormalised against the normal.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    n = _unit(normal, "normal")
    if frame is None:
        frame = plane_frame(n)
    else:
        frame = np.asarray(frame, dtype=np.float64).reshape(2, 3)
        e1 = frame[0] - (frame[0] @ n) * n
        if np.linalg.norm(e1) < 1e-12:
            raise InputError("lumen_boundary: frame[0] is parallel to the normal")
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        if frame[1] @ e2 < 0:
            e2 = -e2
        frame = np.stack([e1, e2])
    loops = plane_section(V, F, o, n)
    if not loops:
        raise InputError(f"lumen_boundary: the plane through {o.tolist()} does not cut the surface")
    loops2 = [(q - o) @ frame.T for q in loops]
    inside = [i for i, q in enumerate(loops2) if q.shape[0] >= 3 and _contains_origin(q)]
    if inside:
        best = min(inside, key=lambda i: abs(_polygon_area(loops2[i])))
    else:
        best = int(np.argmin([_distance_to_origin(q) for q in loops2]))
    p2 = loops2[best]
    if _polygon_area(p2) < 0:
        p2 = p2[::-1]
    return p2, frame


def section_ellipse(
    V: np.ndarray, F: np.ndarray, origin: np.ndarray, normal: np.ndarray, frame: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-area enclosing ellipse of the lumen boundary in a section plane, in 3-D.

    Returns (centre3d (3,), semi_axes (2,) descending, axes3d (2, 3) unit directions of the
    semi-axes (rows; axes3d[0] is the major axis), boundary3d (k, 3) the loop, counter-clockwise
    about `normal`). The ellipse lies in the plane and encloses every boundary point.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    p2, frame = lumen_boundary(V, F, o, normal, frame)
    e = mvee(p2)
    centre = o + e.centre @ frame
    axes3d = e.axes.T @ frame
    return centre, e.semi_axes.copy(), axes3d, o + p2 @ frame

"""Open ends (rims) and planar caps of a vessel surface; `prepare_surface` runs the whole input stage.

A rim is a boundary loop of the cleaned surface that looks like a vessel opening: planar
(relative to its radius), with the wall leaving it roughly perpendicular to its plane.
Each rim is closed by a planar triangulation in its fitted plane. Already closed inputs are
searched for flat caps (connected coplanar, roughly circular regions); if there are none, the
rounded ends (smoothed caps) are found as geodesic-distance maxima, cut off by a plane
perpendicular to the vessel axis where the wall becomes tube-like, and capped flat.
All tolerances are relative to the loop or vessel size, so metres and millimetres behave alike.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from vesselhex.errors import InputError
from vesselhex.surface import clean
from vesselhex.surface.read import read_surface

# A boundary loop is an opening when all of these hold (dimensionless):
RIM_MIN_EDGES = 6          # fewer edges: a missing triangle or two
RIM_MAX_PLANARITY = 0.25   # max distance of the rim to its plane / rim radius
RIM_MAX_WALL_TILT = 0.6    # mean |wall face normal . plane normal| along the rim (0 = wall perpendicular)
RIM_MIN_RADIUS_EDGES = 1.5 # rim radius / mean rim edge length (a tiny hole is ~1)

# Flat caps of closed inputs:
CAP_MAX_ANGLE_DEG = 2.0    # adjacent faces in one flat region
CAP_MIN_FACES = 4
CAP_MAX_PLANARITY = 0.02   # max distance of region vertices to its plane / radius
CAP_AREA_RATIO = (0.6, 1.3)  # region area / (pi r^2)
CAP_MAX_RADIUS_SPREAD = 0.5  # (max - min) rim distance to centre / mean
CAP_MAX_WALL_TILT = 0.6


@dataclass
class Cap:
    """A planar end of the vessel (inlet/outlet).

    centre: (3,) point in the cap plane (rim centroid projected onto the fitted plane).
    normal: (3,) unit normal pointing OUT of the vessel.
    radius: mean distance of the rim vertices to centre (length units).
    loop:   (k,) vertex ids of the rim, in order (into PreparedSurface.V).
    faces:  (j,) ids of the cap triangles (into PreparedSurface.F).
    """

    centre: np.ndarray
    normal: np.ndarray
    radius: float
    loop: np.ndarray
    faces: np.ndarray


@dataclass
class PreparedSurface:
    """A closed, manifold, outward-oriented, single-component vessel surface with its caps.

    V: (n, 3) float64 vertices (input units times scale); F: (m, 3) int64 triangles, outward.
    caps: one Cap per vessel end; was_open: True if the input had open rims that were capped here.
    """

    V: np.ndarray
    F: np.ndarray
    caps: list[Cap] = field(default_factory=list)
    was_open: bool = False

    @property
    def cap_faces(self) -> np.ndarray:
        """(j,) ids of all cap triangles."""
        if not self.caps:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([c.faces for c in self.caps]).astype(np.int64)

    @property
    def wall_faces(self) -> np.ndarray:
        """(m - j,) ids of triangles that are not on a cap."""
        mask = np.ones(len(self.F), dtype=bool)
        mask[self.cap_faces] = False
        return np.flatnonzero(mask)


def prepare_surface(
    path_or_arrays: str | Path | tuple[np.ndarray, np.ndarray], scale: float = 1.0
) -> PreparedSurface:
    """Read (or take (V, F)), clean, check, cap open ends and orient a vessel surface outward.

    scale multiplies the coordinates (unit conversion, e.g. 1000 for metres -> millimetres).
    Raises InputError for unreadable files, several components, non-manifold or non-orientable
    surfaces, and holes that are not vessel openings.
    """
    if isinstance(path_or_arrays, (str, Path)):
        V, F = read_surface(path_or_arrays)
    else:
        V, F = path_or_arrays
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
            raise InputError("surface arrays must be V (n, 3) and F (m, 3)")
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"surface scale must be a positive number, got {scale}")
    V, F = clean.clean_surface(V * float(scale), F)
    loops = boundary_loops(F)
    was_open = bool(loops)
    if not was_open:
        F = clean.orient_outward(V, F)
        caps = find_flat_caps(V, F)
        if not caps:
            # rounded ends (e.g. smoothed caps): cut each flat, then cap like open ends
            V, F, n_cut = cut_dome_ends(V, F)
            loops = boundary_loops(F) if n_cut else []
    if loops:
        F = trim_rim_ears(F)
        V, F = clean.remove_unreferenced(V, F)
        loops = boundary_loops(F)
        V, F, caps = cap_open_ends(V, F, loops)
    F = clean.orient_outward(V, F)
    for c in caps:
        c.normal = _outward_normal(V, F[c.faces], c.normal)
    return PreparedSurface(V=V, F=F, caps=caps, was_open=was_open)


def trim_rim_ears(F: np.ndarray) -> np.ndarray:
    """F without the wall triangles that have two edges on an open rim (a spike of the rim: its
    three corners are consecutive rim vertices, so a cap would have to repeat it), repeated
    until there are none (at most 8 passes); the rim then runs along the spike's third edge."""
    for _ in range(8):
        E, he2e, count = clean.edge_table(F)
        on_rim = (count[he2e] == 1).reshape(-1, 3).sum(axis=1)
        ear = on_rim == 2
        if not ear.any():
            break
        F = F[~ear]
    return F


def boundary_loops(F: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops of edges used by one triangle (F consistently oriented, vertex-manifold).

    Each loop follows the triangles' own direction along the boundary.
    """
    E, he2e, count = clean.edge_table(F)
    he = np.stack([F, np.roll(F, -1, axis=1)], axis=2).reshape(-1, 2)
    b = he[count[he2e] == 1]
    if len(b) == 0:
        return []
    nxt = {int(a): int(c) for a, c in b}  # boundary vertices only (small)
    if len(nxt) != len(b):
        raise InputError("surface boundary is not a set of simple loops")
    loops: list[np.ndarray] = []
    seen: set[int] = set()
    for start in nxt:
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            if v in seen or v not in nxt:
                raise InputError("surface boundary is not a set of simple loops")
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def fit_plane(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane through points (k, 3): (centroid (3,), unit normal (3,))."""
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    return c, vt[2]


def face_normals(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals (m, 3), areas (m,))."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    a = np.linalg.norm(n, axis=1)
    return n / np.maximum(a, 1e-300)[:, None], 0.5 * a


@dataclass
class LoopStats:
    n_edges: int
    centre: np.ndarray
    normal: np.ndarray
    radius: float
    planarity: float       # max |distance to plane| / radius
    wall_tilt: float       # mean |n_wall . n_plane| of the faces along the loop
    radius_edges: float    # radius / mean edge length


def loop_stats(V: np.ndarray, F: np.ndarray, loop: np.ndarray, Fn: np.ndarray | None = None) -> LoopStats:
    P = V[loop]
    seg = np.roll(P, -1, axis=0) - P
    L = np.linalg.norm(seg, axis=1)
    mid = P + 0.5 * seg
    # length-weighted centroid is insensitive to uneven rim sampling
    c0 = (mid * L[:, None]).sum(0) / max(L.sum(), 1e-300)
    _, n = fit_plane(P)
    c = c0 - np.dot(c0 - P.mean(0), n) * n
    r = float(np.linalg.norm(P - c, axis=1).mean())
    planarity = float(np.abs((P - c) @ n).max() / max(r, 1e-300))
    if Fn is None:
        Fn, _ = face_normals(V, F)
    onloop = np.zeros(len(V), dtype=bool)
    onloop[loop] = True
    adj = np.flatnonzero(onloop[F].sum(1) >= 2)
    tilt = float(np.abs(Fn[adj] @ n).mean()) if len(adj) else 1.0
    return LoopStats(len(loop), c, n, r, planarity, tilt, r / max(L.mean(), 1e-300))


def is_rim(s: LoopStats) -> bool:
    return (
        s.n_edges >= RIM_MIN_EDGES
        and s.planarity <= RIM_MAX_PLANARITY
        and s.wall_tilt <= RIM_MAX_WALL_TILT
        and s.radius_edges >= RIM_MIN_RADIUS_EDGES
    )


def cap_open_ends(
    V: np.ndarray, F: np.ndarray, loops: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, list[Cap]]:
    """Close every boundary loop with a planar cap; InputError for loops that are not openings.

    Returns (V', F', caps); cap normals are provisional until the surface is oriented outward.
    """
    Fn, _ = face_normals(V, F)
    stats = [loop_stats(V, F, lp, Fn) for lp in loops]
    for lp, s in zip(loops, stats):
        if not is_rim(s):
            x = s.centre
            why = (
                "far from planar" if s.planarity > RIM_MAX_PLANARITY and s.n_edges >= RIM_MIN_EDGES
                else "too small" if s.n_edges < RIM_MIN_EDGES or s.radius_edges < RIM_MIN_RADIUS_EDGES
                else "the wall does not leave it like a vessel end"
            )
            raise InputError(
                f"surface has a hole that is not an open end ({s.n_edges} edges near "
                f"{x[0]:.6g},{x[1]:.6g},{x[2]:.6g}; {why})"
            )
    V = snap_rims_to_planes(V, F, loops, stats, Fn)
    newV = [V]
    newF = [F]
    caps: list[Cap] = []
    nv, nf = len(V), len(F)
    E, _, _ = clean.edge_table(F)
    for lp, s in zip(loops, stats):
        on = np.isin(E, lp).all(axis=1)  # wall edges between two rim vertices: no cap diagonal there
        cv, cf = triangulate_loop(V, lp, s.centre, s.normal, nv, forbidden={tuple(e) for e in np.sort(E[on], 1)})
        ids = np.arange(nf, nf + len(cf), dtype=np.int64)
        newV.append(cv)
        newF.append(cf)
        nv += len(cv)
        nf += len(cf)
        caps.append(Cap(centre=s.centre, normal=s.normal, radius=s.radius, loop=lp, faces=ids))
    return np.vstack(newV), np.vstack(newF), caps


def snap_rims_to_planes(
    V: np.ndarray, F: np.ndarray, loops: list[np.ndarray], stats: list[LoopStats], Fn: np.ndarray
) -> np.ndarray:
    """Move each rim vertex onto its loop's fitted plane (caps must be exactly planar).

    Raises InputError if that would fold a wall triangle (the rim is too far from planar).
    """
    V = V.copy()
    moved = np.zeros(len(V), dtype=bool)
    for lp, s in zip(loops, stats):
        V[lp] -= ((V[lp] - s.centre) @ s.normal)[:, None] * s.normal
        moved[lp] = True
    touched = np.flatnonzero(moved[F].any(1))
    n_new, _ = face_normals(V, F[touched])
    if np.any(np.einsum("ij,ij->i", n_new, Fn[touched]) <= 0.0):
        x = V[F[touched[np.argmin(np.einsum("ij,ij->i", n_new, Fn[touched]))], 0]]
        raise InputError(
            f"an open end near {x[0]:.6g},{x[1]:.6g},{x[2]:.6g} is too far from planar to cap "
            "(flattening its rim folds the wall)"
        )
    return V


def _plane_coords(P: np.ndarray, c: np.ndarray, n: np.ndarray) -> np.ndarray:
    a = np.cross(n, [1.0, 0, 0])
    if np.linalg.norm(a) < 0.5:
        a = np.cross(n, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    d = P - c
    return np.stack([d @ a, d @ b], axis=1)


def triangulate_loop(
    V: np.ndarray, loop: np.ndarray, c: np.ndarray, n: np.ndarray, first_new: int,
    forbidden: set | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Planar cap for an oriented boundary loop: (new vertices (k, 3), triangles (j, 3)).

    The cap triangles traverse each rim edge opposite to the wall, so the closed surface stays
    consistently oriented. A fan from the centre is used when it is valid in the plane
    (the rim is star-shaped around the centre); otherwise the loop is ear-clipped, with no
    diagonal along an edge in `forbidden` (sorted vertex-id pairs: edges the wall already has,
    which a cap diagonal would make non-manifold).
    """
    a = loop
    b = np.roll(loop, -1)
    uv = _plane_coords(V[loop], c, n)
    uvb = np.roll(uv, -1, axis=0)
    cross = uv[:, 0] * uvb[:, 1] - uv[:, 1] * uvb[:, 0]  # signed area of (centre, a, b) in plane
    if np.all(cross > 0) or np.all(cross < 0):
        tris = np.stack([b, a, np.full_like(a, first_new)], axis=1)
        return c[None, :].copy(), tris
    return np.zeros((0, 3)), ear_clip(uv, loop, forbidden)


def ear_clip(uv: np.ndarray, ids: np.ndarray, forbidden: set | None = None) -> np.ndarray:
    """Ear-clipping of a simple polygon uv (k, 2); triangles of ids, wound opposite to the loop.
    forbidden: sorted pairs of ids no diagonal may join (edges the surface has already)."""
    forbidden = forbidden or set()
    area = 0.5 * np.sum(uv[:, 0] * np.roll(uv[:, 1], -1) - np.roll(uv[:, 0], -1) * uv[:, 1])
    sgn = 1.0 if area > 0 else -1.0
    idx = list(range(len(uv)))
    tris = []
    guard = 0
    while len(idx) > 3 and guard < 10 * len(uv) ** 2:
        guard += 1
        k = len(idx)
        P = uv[idx]
        Pp, Pn = np.roll(P, 1, axis=0), np.roll(P, -1, axis=0)
        conv = sgn * ((P[:, 0] - Pp[:, 0]) * (Pn[:, 1] - Pp[:, 1]) - (P[:, 1] - Pp[:, 1]) * (Pn[:, 0] - Pp[:, 0])) > 0
        clipped = False
        # prefer the ear with the largest minimum angle proxy: try convex vertices in order of area
        for i in np.flatnonzero(conv):
            a, b, c = Pp[i], P[i], Pn[i]
            others = np.delete(P, [(i - 1) % k, i, (i + 1) % k], axis=0)
            if len(others) and _points_in_triangle(others, a, b, c).any():
                continue
            if k > 3 and tuple(sorted((int(ids[idx[(i - 1) % k]]), int(ids[idx[(i + 1) % k]])))) in forbidden:
                continue
            tris.append((idx[(i - 1) % k], idx[i], idx[(i + 1) % k]))
            del idx[i]
            clipped = True
            break
        if not clipped:
            raise InputError("cannot triangulate an open end: its rim is not a simple planar loop")
    tris.append(tuple(idx))
    T = ids[np.array(tris)]
    return T[:, ::-1].copy()  # loop order (a, b) -> cap uses (b, a)


def _points_in_triangle(P: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    def s(p, q, r):
        return (p[:, 0] - r[0]) * (q[1] - r[1]) - (q[0] - r[0]) * (p[:, 1] - r[1])

    d1, d2, d3 = s(P, a, b), s(P, b, c), s(P, c, a)
    neg = (d1 < 0) | (d2 < 0) | (d3 < 0)
    pos = (d1 > 0) | (d2 > 0) | (d3 > 0)
    return ~(neg & pos)


def _outward_normal(V: np.ndarray, Fcap: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Area-weighted normal of the (outward oriented) cap faces, unit length, aligned with n's line."""
    s = np.cross(V[Fcap[:, 1]] - V[Fcap[:, 0]], V[Fcap[:, 2]] - V[Fcap[:, 0]]).sum(0)
    if np.linalg.norm(s) == 0:
        return n
    s = s / np.linalg.norm(s)
    return n if np.dot(n, s) > 0 else -n


def find_flat_caps(V: np.ndarray, F: np.ndarray) -> list[Cap]:
    """Flat, roughly circular regions of a closed surface that look like vessel end caps."""
    Fn, A = face_normals(V, F)
    E, he2e, count = clean.edge_table(F)
    m = len(F)
    pairs = clean.edge_faces(he2e, count)
    cosang = np.einsum("ij,ij->i", Fn[pairs[:, 0]], Fn[pairs[:, 1]])
    link = pairs[cosang > np.cos(np.radians(CAP_MAX_ANGLE_DEG))]
    g = sp.coo_matrix((np.ones(len(link)), (link[:, 0], link[:, 1])), shape=(m, m))
    k, lab = connected_components(g, directed=False)
    sizes = np.bincount(lab, minlength=k)
    area = np.bincount(lab, weights=A, minlength=k)
    E_len = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean()
    caps: list[Cap] = []
    # a cap's radius spans a few edges at least
    for r in np.flatnonzero((sizes >= CAP_MIN_FACES) & (area >= np.pi * (1.5 * E_len) ** 2)):
        faces = np.flatnonzero(lab == r)
        cap = _flat_region_cap(V, F, Fn, A, faces)
        if cap is not None:
            caps.append(cap)
    return caps


def _flat_region_cap(V, F, Fn, A, faces) -> Cap | None:
    sub = F[faces]
    try:
        loops = boundary_loops(sub)
    except InputError:  # region touches itself at a vertex: not a disc
        return None
    if len(loops) != 1:
        return None
    loop = loops[0]
    s = loop_stats(V, F, loop, Fn)
    verts = np.unique(sub)
    if np.abs((V[verts] - s.centre) @ s.normal).max() > CAP_MAX_PLANARITY * s.radius:
        return None
    d = np.linalg.norm(V[loop] - s.centre, axis=1)
    if (d.max() - d.min()) / d.mean() > CAP_MAX_RADIUS_SPREAD:
        return None
    ratio = A[faces].sum() / (np.pi * s.radius**2)
    if not (CAP_AREA_RATIO[0] <= ratio <= CAP_AREA_RATIO[1]):
        return None
    # wall tilt: faces touching the rim that are not in the region
    onloop = np.zeros(len(V), dtype=bool)
    onloop[loop] = True
    inreg = np.zeros(len(F), dtype=bool)
    inreg[faces] = True
    adj = np.flatnonzero((onloop[F].sum(1) >= 2) & ~inreg)
    if len(adj) == 0 or np.abs(Fn[adj] @ s.normal).mean() > CAP_MAX_WALL_TILT:
        return None
    # loop of a region boundary follows the region's faces; keep as is
    return Cap(centre=s.centre, normal=s.normal, radius=s.radius, loop=loop, faces=faces.astype(np.int64))


# ---------------------------------------------------------------- rounded (dome) ends of closed inputs
DOME_MAX_TILT = 0.3        # wall along the cut: mean |n . axis| (0 = wall parallel to the axis)
DOME_MAX_AREA = 4.0        # dome area / (pi r^2)
DOME_MARGIN = 0.25         # cut this many radii beyond where the wall becomes tube-like
TIP_RINGS = 6              # a tip is a geodesic-distance maximum over this many vertex rings
APEX_REACH = 0.15          # an end's axis from the faces within this fraction of the way to the nearest other tip
SHAPE_REACH = 0.3          # ... or from the shape of the surface within this fraction
APEX_STEPS = 6             # ... re-centred on the furthest vertex along it at most this often


def _vertex_graph(V: np.ndarray, F: np.ndarray):
    E, _, _ = clean.edge_table(F)
    w = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    n = len(V)
    g = sp.coo_matrix((np.r_[w, w], (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)).tocsr()
    return E, w, g


def find_tips(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Candidate vessel ends: vertices of maximal geodesic distance from one end in their neighbourhood."""
    from scipy.sparse.csgraph import dijkstra

    E, w, g = _vertex_graph(V, F)
    d0 = dijkstra(g, indices=0)
    t0 = int(np.argmax(d0))
    D = dijkstra(g, indices=t0)
    M = D.copy()
    for _ in range(TIP_RINGS):
        Mn = M.copy()
        np.maximum.at(Mn, E[:, 0], M[E[:, 1]])
        np.maximum.at(Mn, E[:, 1], M[E[:, 0]])
        M = Mn
    cand = np.flatnonzero(D >= M)
    return np.r_[t0, cand[np.argsort(-D[cand])]].astype(np.int64)


def _tip_distances(g, t: int, tips: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(geodesic distances (n,) from vertex t, distance to the nearest other tip), or None when
    no other tip is reachable: the scale of the end's neighbourhood for _apex / _apex_by_shape."""
    from scipy.sparse.csgraph import dijkstra

    D = dijkstra(g, indices=int(t))
    others = D[tips[tips != t]]
    others = others[np.isfinite(others) & (others > 0)]
    return (D, float(others.min())) if len(others) else None


def _vertex_weights(F: np.ndarray, A: np.ndarray, n: int) -> np.ndarray:
    """(n,) sum of the areas A of the triangles F at each of n vertices."""
    return np.bincount(F.ravel(), np.repeat(A, 3), n)


def _apex(V, F, Fn, A, g, t: int, D: np.ndarray, nearest: float) -> tuple[int, np.ndarray] | None:
    """(apex vertex, axis into the vessel) of the end around tip t, from the faces within
    APEX_REACH x nearest (the geodesic distance to the nearest other tip; D: distances from t)
    of it: their area-weighted normal is the end's outward axis, and the apex the vertex
    furthest along it. A geodesic extreme can lie on the rim of a blunt end, where its own
    faces' normals point sideways."""
    from scipy.sparse.csgraph import dijkstra

    reach = APEX_REACH * nearest
    for _ in range(APEX_STEPS):  # re-centred on the apex: its neighbourhood becomes symmetric
        near = D <= reach
        faces = near[F].all(axis=1)
        out = (Fn[faces] * A[faces, None]).sum(0)
        if not faces.any() or np.linalg.norm(out) == 0:
            return None
        out /= np.linalg.norm(out)
        cand = np.flatnonzero(near)
        # the end's extreme near the neighbourhood's axis line (through its centroid, along
        # out): from a blunt end's rim this steps towards the end's centre
        wv = _vertex_weights(F[faces], A[faces], len(V))[cand]
        w = V[cand] - (V[cand] * wv[:, None]).sum(0) / wv.sum()
        along = w @ out
        perp = np.linalg.norm(w - along[:, None] * out, axis=1)
        apex = int(cand[np.argmax(along - 2.0 * perp)])
        if apex == t:
            break
        t = apex
        D = dijkstra(g, indices=t, limit=2 * reach)
    return t, -out


def _apex_by_shape(V, F, Fn, A, g, t: int, D: np.ndarray, nearest: float) -> tuple[int, np.ndarray] | None:
    """(apex vertex, axis into the vessel) of the end around tip t from the shape of the surface
    within SHAPE_REACH x nearest (as _apex): a stretch of tube whose longest principal axis
    (area-weighted vertex positions) is the vessel's; the apex is the vertex furthest along it.
    For thin branches, where the normals' neighbourhood is too short."""
    near = np.flatnonzero(D <= SHAPE_REACH * nearest)
    if len(near) < 10:
        return None
    w = _vertex_weights(F, A, len(V))[near]
    w = w / w.sum()
    c = (V[near] * w[:, None]).sum(0)
    X = V[near] - c
    axis = np.linalg.eigh((X * w[:, None]).T @ X)[1][:, -1]
    if (V[t] - c) @ axis < 0:
        axis = -axis
    return int(near[np.argmax(V[near] @ axis)]), -axis


def _dome_cut(V, F, Fn, A, E, t, axis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Find where to cut the rounded end at tip vertex t.

    Walks a plane from the tip along the vessel axis (re-estimated from the cross-section
    centroid) until the wall crossing it is tube-like. Returns (dome vertex ids, plane point,
    axis pointing into the vessel) or None if t is not a vessel end.
    """
    h = float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean())
    if axis is None:
        tri_t = np.flatnonzero((F == t).any(1))
        a = -(Fn[tri_t] * A[tri_t, None]).sum(0)
        a /= np.linalg.norm(a)
    else:
        a = np.asarray(axis, dtype=float)
    total = A.sum()
    n = len(V)
    s = h
    found = None
    for _ in range(400):
        hv = (V - V[t]) @ a
        inside = hv < s
        keep = inside[E[:, 0]] & inside[E[:, 1]]
        g = sp.coo_matrix((np.ones(keep.sum()), (E[keep, 0], E[keep, 1])), shape=(n, n))
        _, lab = connected_components(g, directed=False)
        region = inside & (lab == lab[t])
        rf = region[F]
        cross = np.flatnonzero(rf.any(1) & ~rf.all(1))
        if A[rf.all(1)].sum() > 0.25 * total or len(cross) == 0:
            return None
        # crossing points of the edges leaving the region
        ce = E[region[E[:, 0]] != region[E[:, 1]]]
        ce = ce[(region[ce[:, 0]] & (np.abs(hv[ce[:, 1]] - s) < 2 * h)) | (region[ce[:, 1]] & (np.abs(hv[ce[:, 0]] - s) < 2 * h))]
        if len(ce) >= 6:
            ta = (s - hv[ce[:, 0]]) / (hv[ce[:, 1]] - hv[ce[:, 0]])
            X = V[ce[:, 0]] + ta[:, None] * (V[ce[:, 1]] - V[ce[:, 0]])
            c = X.mean(0)
            rho = float(np.linalg.norm(X - c, axis=1).mean())
            tilt = float(np.abs(Fn[cross] @ a).mean())
            if found is None and tilt < DOME_MAX_TILT and rho > 2 * h:
                found = s + DOME_MARGIN * rho
            if found is not None and s >= found:
                dome_area = A[rf.any(1)].sum()
                if dome_area > DOME_MAX_AREA * np.pi * rho**2 or tilt > DOME_MAX_TILT:
                    return None
                return np.flatnonzero(region), V[t] + s * a, a
            if len(X) >= 6 and np.linalg.norm(c - V[t]) > 0:
                a_new = (c - V[t]) / np.linalg.norm(c - V[t])
                if found is None:
                    a = a_new
        s += 0.5 * h
    return None


def _plane_split(V: np.ndarray, F: np.ndarray, region: np.ndarray, p0: np.ndarray, a: np.ndarray, h: float):
    """Cut the surface along the plane (p0, a), dropping the part on the region side (h.a < 0).

    Vertices within 0.25 h of the plane are first moved onto it (no sliver triangles); crossing
    edges get a new vertex in the plane. Returns (V', F') with the new rim exactly in the plane.
    """
    V = V.copy()
    local = np.zeros(len(V), dtype=bool)
    local[F[region[F].any(1)]] = True
    hv = (V - p0) @ a
    snap = local & (np.abs(hv) < 0.25 * h)
    V[snap] -= hv[snap, None] * a
    hv[snap] = 0.0
    side = np.where(hv < 0, -1, np.where(hv > 0, 1, 0))
    # the dome: the region side connected to the tip region through local faces
    inn = (side < 0) & local
    sf = side[F]
    touch = inn[F].any(1)
    drop = touch & (sf <= 0).all(1)
    mixed = touch & (sf > 0).any(1) & (sf < 0).any(1)
    keepF = F[~drop & ~mixed]
    M = F[mixed]
    sm = side[M]
    # rotate each mixed face so that corner 0 is the unique vertex of its kind:
    # case A: one 'in' vertex (others out or on), case B: one 'out' vertex (others in or on)
    n_in = (sm < 0).sum(1)
    n_out = (sm > 0).sum(1)
    caseA = n_in == 1
    lone = np.where(caseA, np.argmax(sm < 0, axis=1), np.argmax(sm > 0, axis=1))
    # (1 in, 1 out, 1 on): use case B with the out vertex as lone corner
    both = (n_in == 1) & (n_out == 1)
    caseA = caseA & ~both
    lone = np.where(both, np.argmax(sm > 0, axis=1), lone)
    r = (lone[:, None] + np.arange(3)) % 3
    R = np.take_along_axis(M, r, axis=1)
    Rs = np.take_along_axis(sm, r, axis=1)
    # new points on edges (0,1) and (0,2) where they cross the plane
    e01 = np.sort(R[:, [0, 1]], axis=1)
    e02 = np.sort(R[:, [0, 2]], axis=1)
    cross01 = Rs[:, 0] * Rs[:, 1] < 0
    cross02 = Rs[:, 0] * Rs[:, 2] < 0
    allE = np.vstack([e01[cross01], e02[cross02]])
    uE, _, inv, _ = clean.unique_rows(allE)
    t = hv[uE[:, 0]] / (hv[uE[:, 0]] - hv[uE[:, 1]])
    P = V[uE[:, 0]] + t[:, None] * (V[uE[:, 1]] - V[uE[:, 0]])
    P -= ((P - p0) @ a)[:, None] * a
    pid = len(V) + inv.reshape(-1)
    q01 = np.where(cross01, 0, R[:, 1]).astype(np.int64)
    q02 = np.where(cross02, 0, R[:, 2]).astype(np.int64)
    q01[cross01] = pid[: cross01.sum()]
    q02[cross02] = pid[cross01.sum() :]
    new = []
    # case A (corner 0 'in', dropped): keep quad (q01, R1, R2, q02) where R1,R2 are out/on
    A_ = caseA
    new.append(np.stack([q01[A_], R[A_, 1], R[A_, 2]], 1))
    new.append(np.stack([q01[A_], R[A_, 2], q02[A_]], 1))
    # case B (corner 0 'out', kept): keep triangle (R0, q01, q02)
    B_ = ~caseA
    new.append(np.stack([R[B_, 0], q01[B_], q02[B_]], 1))
    F2 = np.vstack([keepF] + new)
    F2 = F2[(F2[:, 0] != F2[:, 1]) & (F2[:, 1] != F2[:, 2]) & (F2[:, 0] != F2[:, 2])]
    return np.vstack([V, P]), F2


def cut_dome_ends(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Cut the rounded end at each detected vessel tip with a plane, leaving open planar rims.

    Returns (V', F', number of ends cut).
    """
    removed = np.zeros(len(V), dtype=bool)
    n_cut = 0
    tips = find_tips(V, F)
    V0, F0, g0 = V, F, None
    for t in tips:
        if t >= len(removed) or removed[t]:
            continue
        Fn, A = face_normals(V, F)
        E, _, _ = clean.edge_table(F)
        cut = _dome_cut(V, F, Fn, A, E, t)
        if cut is None:  # perhaps a blunt end's rim: from its apex, along its axis
            if g0 is None:  # on the surface before any cut (the other ends' tips are on it)
                g0 = _vertex_graph(V0, F0)[2]
                Fn0, A0 = face_normals(V0, F0)
            dist = _tip_distances(g0, t, tips)
            for find in (_apex, _apex_by_shape) if dist is not None else ():
                apex = find(V0, F0, Fn0, A0, g0, t, *dist)
                if apex is not None and not removed[apex[0]]:
                    cut = _dome_cut(V, F, Fn, A, E, apex[0], axis=apex[1])
                if cut is not None:
                    break
            if cut is not None:  # again along the axis the walk found, from the end's extreme on it
                ids, _, a1 = cut
                t2 = int(ids[np.argmax(V[ids] @ -a1)])
                cut = _dome_cut(V, F, Fn, A, E, t2, axis=a1) or cut
        if cut is None:
            continue
        region_ids, p0, a = cut
        region = np.zeros(len(V), dtype=bool)
        region[region_ids] = True
        if removed[region_ids].any():
            continue
        h = float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean())
        V, F = _plane_split(V, F, region, p0, a, h)
        removed = np.r_[removed, np.zeros(len(V) - len(removed), dtype=bool)]
        removed[region_ids] = True
        n_cut += 1
    if n_cut == 0:
        return V, F, 0
    V2, F2 = clean.remove_unreferenced(V, F)
    return V2, F2, n_cut

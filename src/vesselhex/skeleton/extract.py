"""Curve skeleton of a closed vessel surface: contraction, connectivity, refinement, vessel clean-up.

Pipeline of `extract_skeleton`:
1. geometry contraction (`contraction.contract`, Au et al. 2008);
2. connectivity (our replacement for the paper's edge-collapse surgery, same role): the contracted
   vertices are covered greedily by balls of radius ``cluster_factor`` x local thickness (the
   distance a vertex travelled during contraction, about the vessel radius), visiting vertices in
   geodesic order from an extremity so the balls are laid one after another along each branch;
   each ball is split into its connected pieces on the surface (two vessels that touch after
   contraction never merge); two clusters are adjacent when a surface edge joins them, and the
   minimum spanning tree of that adjacency (weights: distance between contracted centroids)
   removes the small cycles that three regions meeting at a point create. Vessel trees have no
   loops, so the tree is the right topology (the paper's surgery preserves genus, which vessels
   do not need);
3. embedding refinement: each node moves to the area-weighted centroid of the ORIGINAL vertices
   it represents (for a band around a tube, a point on its axis);
4. vessel post-processing: spurs shorter than ``spur_factor`` x the junction radius pruned;
   with caps, terminals matched to caps (the cap centre becomes the terminal point), without
   caps the free ends are the terminals; junctions of degree > 3 split into degree-3 ones and
   junctions closer than their radii reported (kept apart) via `warnings`; side-branch junctions
   slid along their parent to where the side branch's axis meets it; each branch smoothed and
   resampled at ``spacing`` x local radius; radius = distance to the vessel wall (cap triangles
   excluded, cap radius at cap terminals).
"""
from __future__ import annotations

import warnings
from collections.abc import Sequence

import igl
import numpy as np
import scipy.sparse as sp
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

from vesselhex.errors import InputError, MeshingError, OptionError
from vesselhex.skeleton.contraction import contract, one_ring_areas
from vesselhex.skeleton.graph import Skeleton
from vesselhex.surface.clean import edge_table, unique_rows


class SkeletonWarning(UserWarning):
    """A questionable but usable skeleton feature (close junctions, split n-furcation, ...)."""


# ----------------------------------------------------------------------------- surface helpers
def merge_duplicate_vertices(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bit-identical vertices (STL stores corners per triangle), drop collapsed faces.

    V (n, 3), F (m, 3) -> (V' (n', 3) float64, F' (m', 3) int64), unreferenced vertices removed.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    uniq, inv = np.unique(V, axis=0, return_inverse=True)
    F = inv.reshape(-1)[F]
    keep = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])
    F = F[keep]
    used = np.zeros(len(uniq), dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return uniq[used], remap[F]


def _check_closed(F: np.ndarray) -> None:
    counts = edge_table(F)[2]
    if np.any(counts != 2):
        n_open = int(np.sum(counts == 1))
        raise InputError(
            f"surface is not closed and manifold ({n_open} boundary edges, "
            f"{int(np.sum(counts > 2))} non-manifold): cap it first (vesselhex.surface.prepare_surface)"
        )


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def _edge_graph(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """Unique undirected edges (k, 2) and the symmetric edge-length matrix (n, n)."""
    e = edge_table(F)[0]
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1) + 1e-300
    n = V.shape[0]
    G = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return e, G.tocsr()


def wall_distance(P: np.ndarray, V: np.ndarray, F: np.ndarray, cap_faces: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points P (k, 3) to the vessel wall, and the signed distance to the whole surface.

    The wall is the surface minus its cap triangles (so points near an inlet get the vessel radius,
    not their distance to the cap plane). Returns (wall distance (k,), signed distance (k,), < 0 inside).
    """
    P = np.ascontiguousarray(P, dtype=np.float64)
    # igl's default (winding-number) sign mode scales the returned distance: take only the sign
    # from it and the distance from the closest point it returns
    s, _, C, _ = igl.signed_distance(P, V, F)
    d = np.linalg.norm(P - C, axis=1)
    s = np.where(s < 0, -d, d)
    if cap_faces is None or len(cap_faces) == 0:
        return d, s
    wall = np.ones(F.shape[0], dtype=bool)
    wall[np.asarray(cap_faces, dtype=np.int64)] = False
    d2, _, _ = igl.point_mesh_squared_distance(P, V, np.ascontiguousarray(F[wall]))
    return np.sqrt(d2), s


def _coarsened(V: np.ndarray, F: np.ndarray, max_triangles: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, F) decimated to max_triangles when larger (the input itself if decimation breaks it),
    and (m',) the input face each output face descends from."""
    if len(F) <= max_triangles:
        return V, F, np.arange(len(F))
    try:
        U, G, J, _ = igl.decimate(V, np.asarray(F, dtype=np.int32), int(max_triangles))
        U, G = np.ascontiguousarray(U), np.ascontiguousarray(G, dtype=np.int64)
        _check_closed(G)
        if connected_components(_edge_graph(U, G)[1], directed=False)[0] != 1:
            raise InputError("decimation split the surface")
        if _signed_volume(U, G) * _signed_volume(V, F) <= 0:
            raise InputError("decimation flipped the surface")
    except (InputError, RuntimeError, ValueError):
        warnings.warn("skeleton: could not decimate the surface; contracting it at full size",
                      SkeletonWarning, stacklevel=3)
        return V, F, np.arange(len(F))
    return U, G, np.asarray(J, dtype=np.int64)


# ----------------------------------------------------------------------------- connectivity
def _cluster(Vc: np.ndarray, thick: np.ndarray, G: sp.csr_matrix, factor: float) -> np.ndarray:
    """(n,) cluster label of each vertex: greedy ball cover of the contracted points."""
    n = Vc.shape[0]
    # visiting order: geodesic distance from the vertex farthest (geodesically) from vertex 0
    d0 = dijkstra(G, indices=0)
    seed = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    order = np.argsort(dijkstra(G, indices=seed), kind="stable")
    tree = cKDTree(Vc)
    labels = np.full(n, -1, dtype=np.int64)
    rho = factor * thick
    k = 0
    for i in order:  # one iteration per cluster (label already set for covered vertices)
        if labels[i] >= 0:
            continue
        nb = np.asarray(tree.query_ball_point(Vc[i], rho[i]), dtype=np.int64)
        nb = nb[labels[nb] < 0]
        labels[nb] = k
        labels[i] = k
        k += 1
    # split clusters into surface-connected pieces
    e_i, e_j = G.nonzero()
    same = labels[e_i] == labels[e_j]
    H = sp.coo_matrix((np.ones(int(same.sum())), (e_i[same], e_j[same])), shape=(n, n))
    _, comp = connected_components(H, directed=False)
    return comp


def _cluster_tree(labels: np.ndarray, edges: np.ndarray, Vc: np.ndarray, V: np.ndarray,
                  vert_area: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Node positions (refined), contracted centroids and tree edges (m, 2) of the clusters."""
    k = int(labels.max()) + 1
    w = np.bincount(labels, weights=vert_area, minlength=k)
    pos = np.column_stack([np.bincount(labels, weights=vert_area * V[:, d], minlength=k) for d in range(3)])
    pos /= w[:, None]
    cnt = np.bincount(labels, minlength=k).astype(float)
    cpos = np.column_stack([np.bincount(labels, weights=Vc[:, d], minlength=k) for d in range(3)])
    cpos /= cnt[:, None]
    a, b = labels[edges[:, 0]], labels[edges[:, 1]]
    m = a != b
    pairs = unique_rows(np.sort(np.column_stack([a[m], b[m]]), axis=1))[0]
    if k == 1:
        return pos, cpos, np.zeros((0, 2), dtype=np.int64)
    dist = np.linalg.norm(cpos[pairs[:, 0]] - cpos[pairs[:, 1]], axis=1)
    # 1 + distance keeps every weight > 0 (csgraph drops zeros); ties broken by distance
    scale = dist.max() + 1e-300
    W = sp.coo_matrix((1.0 + dist / scale, (pairs[:, 0], pairs[:, 1])), shape=(k, k)).tocsr()
    T = minimum_spanning_tree(W).tocoo()
    tree_edges = np.column_stack([T.row, T.col]).astype(np.int64)
    return pos, cpos, tree_edges


# ----------------------------------------------------------------------------- graph surgery
def _adjacency(n: int, edges: np.ndarray) -> list[set]:
    adj: list[set] = [set() for _ in range(n)]
    for a, b in edges:
        adj[a].add(int(b))
        adj[b].add(int(a))
    return adj


def _walk(adj: list[set], start: int, first: int) -> list[int]:
    """Nodes from start through first along degree-2 nodes to the next non-degree-2 node."""
    path = [start, first]
    while len(adj[path[-1]]) == 2:
        a, b = adj[path[-1]]
        nxt = a if a != path[-2] else b
        if nxt == start:  # a cycle (should not occur in a tree)
            break
        path.append(nxt)
    return path


def _path_length(pos: np.ndarray, path: list[int]) -> float:
    p = pos[path]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _remove_nodes(adj: list[set], alive: np.ndarray, nodes) -> None:
    for v in nodes:
        for u in adj[v]:
            adj[u].discard(v)
        adj[v] = set()
        alive[v] = False


def _prune_spurs(adj, alive, pos, rad, factor, protected) -> int:
    """Remove terminal branches shorter than factor x the radius at their junction. Returns count."""
    removed = 0
    changed = True
    while changed:
        changed = False
        for t in np.flatnonzero(alive):
            if len(adj[t]) != 1 or t in protected:
                continue
            path = _walk(adj, int(t), next(iter(adj[t])))
            j = path[-1]
            if len(adj[j]) < 3:
                continue
            if _path_length(pos, path) < factor * rad[j]:
                _remove_nodes(adj, alive, path[:-1])
                removed += 1
                changed = True
    return removed


def _split_high_degree(adj, pos, rad, alive_list) -> tuple[np.ndarray, np.ndarray]:
    """Split nodes of degree > 3 into chains of degree-3 junctions (warns). Returns new pos, rad."""
    pos = list(pos)
    rad = list(rad)
    for j in range(len(adj)):
        while len(adj[j]) > 3:
            nb = sorted(adj[j])
            d = np.array([pos[u] - pos[j] for u in nb])
            d /= np.linalg.norm(d, axis=1)[:, None] + 1e-300
            cos = d @ d.T
            np.fill_diagonal(cos, -np.inf)
            a, b = np.unravel_index(np.argmax(cos), cos.shape)
            ua, ub = nb[a], nb[b]
            new = len(pos)
            direction = d[a] + d[b]
            direction /= np.linalg.norm(direction) + 1e-300
            pos.append(pos[j] + 0.5 * rad[j] * direction)
            rad.append(rad[j])
            adj.append(set())
            alive_list.append(True)
            for u in (ua, ub):
                adj[j].discard(u)
                adj[u].discard(j)
                adj[u].add(new)
                adj[new].add(u)
            adj[j].add(new)
            adj[new].add(j)
            warnings.warn(
                f"skeleton: a junction of degree {len(adj[j]) + 1} was split into degree-3 junctions "
                f"{0.5 * rad[j]:.3g} apart", SkeletonWarning, stacklevel=3)
    return np.asarray(pos), np.asarray(rad)


def _branches(adj: list[set], alive: np.ndarray) -> list[list[int]]:
    """Maximal chains between nodes of degree != 2 (each listed once)."""
    ends = [v for v in np.flatnonzero(alive) if len(adj[v]) != 2]
    seen_edges: set = set()
    out = []
    for s in ends:
        for f in adj[s]:
            if (s, f) in seen_edges:
                continue
            path = _walk(adj, int(s), int(f))
            seen_edges.add((path[-1], path[-2]))
            seen_edges.add((s, f))
            out.append(path)
    return out


# ----------------------------------------------------------------------------- resampling
def _densify(P: np.ndarray, R: np.ndarray, spacing: float, smooth_iter: int) -> np.ndarray:
    """Smooth the interior of polyline P (k, 3) and subdivide it finely (steps ~0.25 x spacing x R)."""
    P = P.copy()
    for _ in range(smooth_iter):
        if len(P) < 3:
            break
        P[1:-1] = 0.25 * P[:-2] + 0.5 * P[1:-1] + 0.25 * P[2:]
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    Rm = np.maximum(np.minimum(R[1:], R[:-1]), 1e-300)
    m = np.maximum(1, np.ceil(seg / (0.25 * spacing * Rm))).astype(np.int64)
    t = np.concatenate([np.arange(mi) / mi + i for i, mi in enumerate(m)] + [[len(P) - 1.0]])
    i = np.minimum(t.astype(np.int64), len(P) - 2)
    f = (t - i)[:, None]
    return (1 - f) * P[i] + f * P[i + 1]


def _centre(dense: list[np.ndarray], r_branch: list[float], V: np.ndarray, F: np.ndarray,
            cap_faces, n_iter: int) -> list[np.ndarray]:
    """Move interior branch points towards the wall-distance maximum of their normal plane.

    Each step moves a point by eta_k x (branch radius) x the in-plane part of the unit direction
    away from its nearest wall point (towards it from outside); eta_k = 0.3 x 0.7^k damps the
    overshoot (final offset on a circular section about 0.01 radius).
    End points (shared junction / terminal nodes) stay.
    """
    sizes = [len(d) for d in dense]
    P = np.concatenate(dense)
    T = np.concatenate([np.gradient(d, axis=0) if len(d) > 1 else np.zeros_like(d) for d in dense])
    T /= np.linalg.norm(T, axis=1)[:, None] + 1e-300
    R = np.repeat(np.asarray(r_branch), sizes)
    fixed = np.zeros(len(P), dtype=bool)
    ends = np.cumsum(sizes)
    fixed[ends - 1] = True
    fixed[np.r_[0, ends[:-1]]] = True
    wall = np.ones(len(F), dtype=bool)
    if cap_faces is not None and len(cap_faces):
        wall[np.asarray(cap_faces, dtype=np.int64)] = False
    Fw = np.ascontiguousarray(F[wall])
    free = np.flatnonzero(~fixed)
    for k in range(n_iter):
        q = P[free]
        _, _, C = igl.point_mesh_squared_distance(q, V, Fw)
        s, _, _, _ = igl.signed_distance(q, V, F)
        u = (q - C) * np.where(s < 0, 1.0, -1.0)[:, None]
        u /= np.linalg.norm(u, axis=1)[:, None] + 1e-300
        t = T[free]
        # in-plane part only, not renormalised: a nearest wall point ahead (a closed end) barely moves it
        u -= np.sum(u * t, axis=1)[:, None] * t
        P[free] = q + (0.3 * 0.7 ** k) * R[free, None] * u
    return np.split(P, np.cumsum(sizes)[:-1])


def _centre_junctions(P: np.ndarray, rho: np.ndarray, V: np.ndarray, F: np.ndarray,
                      n_iter: int, max_move: np.ndarray | None = None,
                      goal: np.ndarray | None = None) -> np.ndarray:
    """Junction points P (j, 3) moved up the wall distance, towards the local maximal inscribed ball.

    The refined position of a junction cluster is a surface centroid; where a side branch leaves
    its parent at an acute angle the centroid is pulled into the crotch, next to the wall. Each
    step moves a point by eta_k x rho (its branches' radius, (j,)) along the unit direction away
    from its nearest surface point, eta_k = 0.3 x 0.75^k (total travel < 1.2 rho, so a junction
    cannot leave its own tube); the deepest position met is kept (at the inscribed-ball centre
    the direction flips from side to side and the damped steps settle there).
    max_move: optional (j,) bound on each point's displacement (two junctions closer than their
    radii share one inscribed ball and would otherwise meet there).
    goal: optional (j,) wall distance at which a point stops (it is already central enough: the
    largest ball of a bulb or sinus beside a bifurcation is no place for its junction); a point
    as deep as its goal from the start does not move.
    V (n, 3), F (m, 3): closed, outward-oriented surface. Returns (j, 3).
    """
    P = np.asarray(P, dtype=np.float64).copy()
    if len(P) == 0 or n_iter <= 0:
        return P
    F = np.ascontiguousarray(F, dtype=np.int64)
    tree = igl.AABB()
    tree.init(V, F)
    N = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    start = P.copy()
    best = P.copy()
    best_d = np.full(len(P), -np.inf)
    goal = np.full(len(P), np.inf) if goal is None else np.asarray(goal, dtype=np.float64)
    moving = np.ones(len(P), dtype=bool)
    for k in range(n_iter + 1):
        d2, I, C = tree.squared_distance(V, F, P)
        v = P - C
        # side from the nearest face's normal (outward surface): cheap, exact away from edges;
        # the winding number below certifies the result
        inside = np.einsum("ij,ij->i", v, N[I]) <= 0
        depth = np.where(inside, np.sqrt(d2), -np.sqrt(d2))
        better = moving & (depth > best_d)
        best[better], best_d[better] = P[better], depth[better]
        moving &= best_d < goal
        if k == n_iter or not moving.any():
            break
        u = v * np.where(inside, 1.0, -1.0)[:, None]
        u /= np.linalg.norm(u, axis=1)[:, None] + 1e-300
        P = P + ((0.3 * 0.75 ** k) * rho * moving)[:, None] * u
    if max_move is not None:
        step = best - start
        L = np.linalg.norm(step, axis=1)
        f = np.minimum(1.0, np.asarray(max_move, dtype=np.float64) / np.maximum(L, 1e-300))
        best = start + f[:, None] * step
    out = igl.winding_number(V, F, best) < 0.5
    best[out] = start[out]
    return best


def _arc(Q: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))]


def _at(Q: np.ndarray, s: np.ndarray, t: float) -> np.ndarray:
    return np.array([np.interp(t, s, Q[:, d]) for d in range(3)])


SIDE_RATIO = 0.6      # a side branch is at most this x its parent's radius (branch medians)
SIDE_PARENT_ANGLE = 120.0  # deg, smallest angle between the two halves of the parent
PLACE_PASSES = 2  # the second starts from straight stubs (one junction was 9 mm off: 5.0 -> 0.6 mm)


def _line(Q: np.ndarray, s: np.ndarray, lo: float, hi: float):
    """(centre, unit direction) of the least-squares line through the points of Q with arc
    length in [lo, hi], or None where fewer than three."""
    sel = (s >= lo) & (s <= hi)
    if sel.sum() < 3:
        return None
    c = Q[sel].mean(axis=0)
    return c, np.linalg.svd(Q[sel] - c, full_matrices=False)[2][0]


def _place_junctions(dense: list[np.ndarray], branches: list[list[int]], adj: list[set],
                     rad: np.ndarray, pos: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Side-branch junctions moved along their parent to where the side branch's axis meets it.

    On a tube every point of the axis is as deep as any other, so a junction found as a deep
    point of the lumen is free to slide along its parent, and where the cluster centroid of the
    contracted surface started decides where it ends. On a decimated copy of a large surface that
    start is chaotic: 1e-5 mm of noise on a synthetic aortic arch (152k triangles) moved a
    supra-aortic junction by 9 mm along a 12 mm aorta. The side branch's own axis does not
    depend on it.

    A junction qualifies when its thinnest branch (median radius r_k) is at most SIDE_RATIO x
    the other two, which meet at more than SIDE_PARENT_ANGLE (the parent). A line is fitted to
    the side branch's points at arc length [a, a + 2 r_k] from the junction, a = r_j + r_k (past
    the shared lumen); the junction moves to the point of the parent's centreline within r_j of
    it nearest to that line. The parent's two halves are re-cut there (their points are kept),
    and the side branch's part inside a becomes a straight chord from the new junction (inside
    the shared lumen its centred points turn onto the parent's axis).

    dense: per-branch (k_i, 3) polylines from `branches[i][0]` to `branches[i][-1]`;
    rad: (n,) wall distance of the skeleton nodes; pos: (n, 3) node positions.
    Returns the new dense polylines and positions.
    """
    dense = [d.copy() for d in dense]
    pos = pos.copy()
    r_branch = np.array([float(np.median(rad[path])) for path in branches])
    ends: dict[int, list] = {}
    for k, p in enumerate(branches):
        if p[0] != p[-1]:
            ends.setdefault(p[0], []).append((k, 0))
            ends.setdefault(p[-1], []).append((k, 1))
    for j in sorted(ends):
        inc = sorted(ends[j], key=lambda ke: (ke[1], ke[0]))
        if len(adj[j]) != 3 or len(inc) != 3:
            continue
        X = pos[j].copy()
        rj = float(rad[j])
        order = np.argsort(r_branch[[k for k, _ in inc]], kind="stable")
        side, par = inc[order[0]], [inc[order[1]], inc[order[2]]]
        if r_branch[side[0]] > SIDE_RATIO * r_branch[[k for k, _ in par]].min():
            continue
        Q = {(k, end): dense[k] if end == 0 else dense[k][::-1] for k, end in inc}
        S = {kk: _arc(q) for kk, q in Q.items()}
        # parent halves' directions from the junction, one branch radius out
        u = [_at(Q[h], S[h], min(r_branch[h[0]], S[h][-1])) - X for h in par]
        u = [v / (np.linalg.norm(v) + 1e-300) for v in u]
        if u[0] @ u[1] > np.cos(np.radians(SIDE_PARENT_ANGLE)):
            continue
        rk = float(r_branch[side[0]])
        a = rj + rk
        Ls = float(S[side][-1])
        other = branches[side[0]][-1] if side[1] == 0 else branches[side[0]][0]
        limit = 0.5 * Ls if len(adj[other]) >= 3 else Ls - 0.5 * rk
        b = min(a + 2.0 * rk, limit)
        fit = _line(Q[side], S[side], a, b)
        if fit is None or b - a < rk:
            continue
        c, e = fit
        best = (np.linalg.norm((X - c) - ((X - c) @ e) * e), None, 0.0)
        for h in par:
            sel = (S[h] > 0) & (S[h] <= min(rj, 0.5 * S[h][-1]))
            v = Q[h][sel] - c
            d = np.linalg.norm(v - (v @ e)[:, None] * e, axis=1)
            if d.size and d.min() < best[0]:
                i = int(np.argmin(d))
                best = (float(d[i]), h, float(S[h][sel][i]))
        _, h, t = best
        if h is not None:  # re-cut the parent at arc length t of half h
            X = Q[h][S[h] == t][0]
            g = [q for q in par if q != h][0]
            Q[g] = np.concatenate([Q[h][S[h] <= t][::-1], Q[g][1:]])
            Q[h] = Q[h][S[h] >= t]
        # the side branch: a chord from X to its point at arc length a
        qs, ss = Q[side], S[side]
        A = _at(qs, ss, a)
        n = max(2, int(np.ceil(np.linalg.norm(A - X) / (0.25 * rk))) + 1)
        Q[side] = np.concatenate([X + np.linspace(0.0, 1.0, n)[:, None] * (A - X), qs[ss > a * (1 + 1e-9)]])
        for (k, end), q in Q.items():
            dense[k] = q if end == 0 else q[::-1]
        pos[j] = X
    return dense, pos


def _resample(P: np.ndarray, R: np.ndarray, spacing: float) -> np.ndarray:
    """Interior points (q, 3) of the dense polyline P (k, 3) resampled at spacing x radius R (k,).

    End points are excluded (they are shared nodes). Radii below 0.05 x the branch median (the
    distance to a closed end's wall) are raised to it so points do not crowd into the end.
    """
    R = np.maximum(R, 0.05 * np.median(R))
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    Rm = np.maximum(0.5 * (R[1:] + R[:-1]), 1e-300)
    tau = np.r_[0.0, np.cumsum(seg / (spacing * Rm))]
    n_seg = max(1, int(round(tau[-1])))
    t = np.linspace(0.0, tau[-1], n_seg + 1)[1:-1]
    if t.size == 0:
        return np.zeros((0, 3))
    return np.column_stack([np.interp(t, tau, P[:, d]) for d in range(3)])


# ----------------------------------------------------------------------------- public entry
def extract_skeleton(
    V: np.ndarray,
    F: np.ndarray,
    caps: Sequence | None = None,
    spacing: float = 1.0,
    *,
    cluster_factor: float = 1.0,
    spur_factor: float = 1.0,
    smooth_iter: int = 3,
    max_triangles: int = 25_000,
    centre_iter: int = 8,
    contraction: dict | None = None,
    place_junctions: bool = True,
    return_info: bool = False,
) -> Skeleton | tuple[Skeleton, dict]:
    """Curve skeleton with radii of a closed, outward-oriented vessel surface.

    V: (n, 3) vertices (any length unit); F: (m, 3) triangles (duplicate STL corners are merged).
    caps: optional list of objects with ``centre`` (3,), ``normal`` (3,) out of the vessel,
      ``radius`` and optionally ``faces`` (cap triangle ids into F, excluded from the wall), e.g.
      `vesselhex.surface.Cap`. Each cap centre becomes a terminal point; terminals not matched to a
      cap are pruned. Without caps the free ends of the skeleton are the terminals.
    spacing: distance between consecutive skeleton points in units of the local radius (> 0).
    cluster_factor: cluster ball radius / local thickness during connectivity building.
    spur_factor: terminal branches shorter than this x junction radius are removed.
    smooth_iter: smoothing passes on each branch before resampling.
    centre_iter: damped distance-ascent steps that re-centre the branch points in their normal
      planes (chords between nodes cut corners at junction crotches and sharp bends); 0 = off.
    max_triangles: surfaces with more triangles are contracted and clustered on a copy decimated to
      this many (igl.decimate, shortest-edge collapses); radii and checks use the full surface.
    contraction: keyword arguments for `contract`.
    place_junctions: slide each side-branch junction along its parent to where the side
      branch's axis meets it (`_place_junctions`).

    Returns a `Skeleton` (points (k, 3), radii (k,) = distance to the wall, edges (e, 2) forming a
    tree, junctions of degree 3, names {terminal index: "cap_<i>"} when caps are given);
    with return_info=True also a dict of diagnostics (contraction info, cluster count, prunings).
    """
    if not spacing > 0:
        raise OptionError(f"spacing must be > 0, got {spacing}")
    if not cluster_factor > 0 or not spur_factor >= 0:
        raise OptionError("cluster_factor must be > 0 and spur_factor >= 0")
    if max_triangles < 100:
        raise OptionError(f"max_triangles must be >= 100, got {max_triangles}")
    V_in = np.asarray(V, dtype=np.float64)
    F_in = np.asarray(F, dtype=np.int64)
    if V_in.ndim != 2 or V_in.shape[1] != 3 or F_in.ndim != 2 or F_in.shape[1] != 3 or len(F_in) < 4:
        raise InputError(f"surface: expected V (n, 3) and F (m >= 4, 3), got {V_in.shape}, {F_in.shape}")
    V0, F0 = merge_duplicate_vertices(V_in, F_in)
    cap_faces = None
    if caps:
        if len(F0) != len(F_in):
            # cap face ids refer to the input triangles
            raise InputError("surface has collapsed triangles: clean it before passing caps")
        faces = [np.asarray(getattr(c, "faces", []), dtype=np.int64) for c in caps]
        cap_faces = np.concatenate(faces) if faces else np.zeros(0, np.int64)
    _check_closed(F0)
    if _signed_volume(V0, F0) < 0:  # inward-oriented (e.g. some VMTK STLs): flip, ids unchanged
        F0 = F0[:, ::-1].copy()
    _, G = _edge_graph(V0, F0)
    n_comp, _ = connected_components(G, directed=False)
    if n_comp != 1:
        raise InputError(f"surface has {n_comp} connected components; expected one vessel surface")

    # the topology and the node positions come from a coarser copy of a large surface (the
    # contraction's cost grows faster than linearly); wall distances use the full surface
    Vs, Fs, birth = _coarsened(V0, F0, max_triangles)
    cap_faces_s = None if cap_faces is None else np.flatnonzero(np.isin(birth, cap_faces))
    edges, G = _edge_graph(Vs, Fs)

    # 1. contraction
    Vc, cinfo = contract(Vs, Fs, **(contraction or {}))
    thick = np.linalg.norm(Vs - Vc, axis=1)
    thick = np.maximum(thick, 1e-3 * np.median(thick))

    # 2. connectivity + 3. embedding refinement
    labels = _cluster(Vc, thick, G, cluster_factor)
    vert_area = one_ring_areas(Vs, Fs) / 3.0
    pos, cpos, tedges = _cluster_tree(labels, edges, Vc, Vs, vert_area)
    k = len(pos)
    rad, _ = wall_distance(pos, V0, F0, cap_faces)
    adj = _adjacency(k, tedges)
    # the surface centroid of an end cluster (the dome of a closed end) or of a junction cluster
    # (pulled towards the crotch) can lie near the wall; the contracted centroid sits on the
    # medial curve there: keep whichever is deeper
    rc, sc = wall_distance(cpos, V0, F0, cap_faces)
    deeper = (rc > rad) & (sc < 0)
    pos[deeper] = cpos[deeper]
    rad[deeper] = rc[deeper]
    alive = np.ones(k, dtype=bool)

    # 4a. end nodes lying (almost) on the surface: a single vertex or a flat end disk
    changed = True
    while changed:
        changed = False
        for t in np.flatnonzero(alive):
            if len(adj[t]) == 1:
                u = next(iter(adj[t]))
                if len(adj[u]) == 2 and rad[t] < 0.3 * rad[u]:
                    _remove_nodes(adj, alive, [t])
                    changed = True
    # spurs
    n_spurs = _prune_spurs(adj, alive, pos, rad, spur_factor, protected=set())

    # 4b. terminals at caps
    names: dict = {}
    cap_nodes: list[int] = []
    if caps:
        pos, rad, cap_nodes = _attach_caps(adj, alive, pos, rad, caps)
        # unmatched terminals may leave new spurs of degree-2 junctions: prune again
        n_spurs += _prune_spurs(adj, alive, pos, rad, spur_factor, protected=set(cap_nodes))

    # 4c. junction degree 3
    alive_list = list(alive)
    pos, rad = _split_high_degree(adj, pos, rad, alive_list)
    alive = np.asarray(alive_list, dtype=bool)
    # 4c'. junctions out of crotches: the cluster centroid of an acute side branch sits next to
    # the wall; it climbs the wall distance (towards the maximal inscribed ball) until it is as
    # deep as its branches (median of its neighbours' wall distances), no further. Step scale:
    # the larger of that and its own wall distance
    junc = np.array([v for v in np.flatnonzero(alive) if len(adj[v]) >= 3], dtype=np.int64)
    if centre_iter > 0 and len(junc):
        r_nb = np.array([float(np.median(rad[list(adj[j])])) for j in junc])
        rho = np.maximum(rad[junc], r_nb)
        # each moves less than 0.4 x the distance to the nearest other junction: close junctions
        # (a split n-furcation, a short branch between two) stay apart
        if len(junc) > 1:
            gap = cKDTree(pos[junc]).query(pos[junc], k=2)[0][:, 1]
            max_move = 0.4 * gap
        else:
            max_move = None
        pos = pos.copy()
        pos[junc] = _centre_junctions(pos[junc], rho, Vs, Fs, 2 * centre_iter, max_move, goal=r_nb)
        rad = rad.copy()
        rad[junc], _ = wall_distance(pos[junc], V0, F0, cap_faces)
    for path in _branches(adj, alive):
        a, b = path[0], path[-1]
        if len(adj[a]) >= 3 and len(adj[b]) >= 3:
            L = _path_length(pos, path)
            if L < max(rad[a], rad[b]):
                warnings.warn(
                    f"skeleton: two junctions only {L:.3g} apart (radii {rad[a]:.3g}, {rad[b]:.3g}); "
                    "kept apart", SkeletonWarning, stacklevel=2)

    # 4d. resample branches; kept nodes = branch ends (junctions, terminals)
    branches = _branches(adj, alive)
    if not branches:
        raise MeshingError("skeleton extraction produced a single point (surface too small or too coarse?)")
    end_nodes = sorted({p[0] for p in branches} | {p[-1] for p in branches})
    new_id = {v: i for i, v in enumerate(end_nodes)}
    pts = [pos[end_nodes]]
    n_pts = len(end_nodes)
    out_edges = []
    dense = [_densify(pos[path], rad[path], spacing, smooth_iter) for path in branches]
    if centre_iter > 0:
        # on the contracted (coarse) copy: one search tree per step on <= max_triangles faces
        dense = _centre(dense, [float(np.median(rad[path])) for path in branches],
                        Vs, Fs, cap_faces_s, centre_iter)
    if place_junctions:
        for _ in range(PLACE_PASSES):
            dense, pos = _place_junctions(dense, branches, adj, rad, pos)
        pts[0] = pos[end_nodes]
    dense_r, _ = wall_distance(np.concatenate(dense), V0, F0, cap_faces)
    dense_r = np.split(dense_r, np.cumsum([len(d) for d in dense])[:-1])
    is_cap = set(cap_nodes)
    for path, P, R in zip(branches, dense, dense_r):
        for end, idx in ((path[0], 0), (path[-1], -1)):
            if end in is_cap:
                R[idx] = rad[end]
        inner = _resample(P, R, spacing)
        ids = [new_id[path[0]]] + list(range(n_pts, n_pts + len(inner))) + [new_id[path[-1]]]
        n_pts += len(inner)
        pts.append(inner)
        out_edges.append(np.column_stack([ids[:-1], ids[1:]]))
    points = np.concatenate(pts)
    out_edges = np.concatenate(out_edges).astype(np.int64)

    # 4e. radii = distance to the wall; cap terminals get the cap radius
    radii, sd = wall_distance(points, V0, F0, cap_faces)
    for ci, node in enumerate(cap_nodes):
        if node in new_id:
            radii[new_id[node]] = float(caps[ci].radius)
            names[new_id[node]] = f"cap_{ci}"
    cap_ids = np.array([new_id[v] for v in cap_nodes if v in new_id], dtype=np.int64)
    inner_mask = np.ones(len(points), dtype=bool)
    inner_mask[cap_ids] = False
    n_out = int(np.sum(sd[inner_mask] >= 0))
    if n_out:
        warnings.warn(f"skeleton: {n_out} points lie outside the surface", SkeletonWarning, stacklevel=2)
    bad = ~(radii > 0)
    if np.any(bad):
        radii[bad] = np.min(radii[~bad]) if np.any(~bad) else 1.0

    skel = Skeleton(points=points, radii=radii, edges=out_edges, names=names)
    if return_info:
        info = {"contraction": cinfo, "n_clusters": k, "n_spurs_pruned": n_spurs,
                "contracted": Vc, "labels": labels, "n_triangles_contracted": len(Fs)}
        return skel, info
    return skel


def _attach_caps(adj, alive, pos, rad, caps) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Match terminals to caps, prune unmatched terminal branches, end each branch at its cap centre.

    Returns extended (pos, rad) and the node id of each cap's terminal (cap order).
    """
    centres = np.array([np.asarray(c.centre, dtype=float) for c in caps])
    normals = np.array([np.asarray(c.normal, dtype=float) for c in caps])
    normals /= np.linalg.norm(normals, axis=1)[:, None] + 1e-300
    cr = np.array([float(c.radius) for c in caps])
    terms = [int(v) for v in np.flatnonzero(alive) if len(adj[v]) == 1]
    pos = list(pos)
    rad = list(rad)
    cost = np.linalg.norm(np.asarray(pos)[terms][None, :, :] - centres[:, None, :], axis=2) / cr[:, None]
    rows, cols = linear_sum_assignment(cost)
    matched = {int(r): terms[c] for r, c in zip(rows, cols)}
    # unmatched terminals: remove their branch back to the junction
    for t in set(terms) - set(matched.values()):
        if not alive[t] or len(adj[t]) != 1:
            continue
        path = _walk(adj, t, next(iter(adj[t])))
        if len(adj[path[-1]]) >= 3:
            L = _path_length(np.asarray(pos), path)
            if L > rad[path[-1]]:
                warnings.warn(f"skeleton: removed a branch of length {L:.3g} that ends at no cap",
                              SkeletonWarning, stacklevel=3)
            _remove_nodes(adj, alive, path[:-1])
    alive_list = list(alive)
    cap_nodes = []
    P = np.asarray(pos)
    for ci in range(len(caps)):
        c, nrm = centres[ci], normals[ci]
        if ci in matched:
            t = matched[ci]
            # drop end nodes within half a cap radius of the cap plane (end clusters bend there)
            while len(adj[t]) == 1:
                nb = next(iter(adj[t]))
                if np.dot(c - P[t], nrm) < 0.5 * cr[ci] and len(adj[nb]) <= 2:
                    _remove_nodes(adj, alive_list, [t])
                    t = nb
                else:
                    break
            anchor = t
        else:
            live = np.flatnonzero(np.asarray(alive_list))
            anchor = int(live[np.argmin(np.linalg.norm(P[live] - c, axis=1))])
            warnings.warn(f"skeleton: cap {ci} has no skeleton end; attached to the nearest node",
                          SkeletonWarning, stacklevel=3)
        new = len(pos)
        pos.append(c.copy())
        rad.append(cr[ci])
        adj.append({anchor})
        adj[anchor].add(new)
        alive_list.append(True)
        cap_nodes.append(new)
    alive.resize(len(alive_list), refcheck=False)
    alive[:] = alive_list
    return np.asarray(pos), np.asarray(rad), cap_nodes

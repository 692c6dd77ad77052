"""Pull wall nodes onto the places of the input surface that the mesh wall misses (surface input).

A sharp crest of a triangulated surface (the tip of a carina, a spike vertex of a coarse
triangulation) is a place the closest-point projection of the wall nodes does not reach: the
nodes come from inside the vessel, land on the crest's flanks, and the mesh wall cuts across the
tip. capture() takes the given points of the input wall (fidelity.wall_samples) that are further
than `tol` local radii from the mesh wall, worst first, and moves a wall node near each onto it.
The move is spread to the nodes around (a compactly supported Wendland weight of the distance),
whose wall nodes are then put back on the surface by closest point; nodes on a cap and nodes
already moved onto a point stay where they are. A move is kept only if every element it touches
stays provably valid (Bezier lower bound of det J > 0) and its scaled Jacobian stays at least
min(SJ_FLOOR, what it was); of the candidate moves (the CANDIDATES nearest wall nodes, each with
SUPPORTS spreads) the one leaving the best scaled Jacobian is kept.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from vesselhex.mesh.hexmesh import HexMesh

TOL = 0.1              # local radii: input points further from the mesh wall are captured
SJ_FLOOR = 0.2         # a move may not bring an element's scaled Jacobian below this (or below what it was)
CANDIDATES = 4         # wall nodes tried per point, nearest first
SUPPORTS = (2.0, 3.0, 4.5)  # spread radius, in units of max(move length, the node's wall spacing)
BACK_OFF = (0.6, 0.3, 0.0)  # x tol local radii: a node goes onto the surface this far from the point, towards where it was
RELAX_TRIES = 2         # folded moves untangled per point, when no move is valid as it is
RELAX_SECONDS = 2.0
PASSES = 3             # passes over the points still missed
SKIP = 0.1             # local radii
CAPTURED = 0.8         # x tol: a move counts when it leaves the point at most this far from the wall
MAX_MOVES = 200        # at most this many points captured per mesh
DEBUG = False
REASONS: list = []
FLIP = 0.0             # a re-projected wall node whose surface normal turned to this cosine or less crossed a crest: rejected


def _wendland(s: np.ndarray) -> np.ndarray:
    """C2 Wendland weight (1 - s)^4 (4 s + 1) for s in [0, 1], 0 beyond."""
    s = np.clip(s, 0.0, 1.0)
    return (1.0 - s) ** 4 * (4.0 * s + 1.0)


def _wall_triangles(bfaces: np.ndarray, p: int) -> np.ndarray:
    from vesselhex.fidelity import wall_triangles

    return wall_triangles(HexMesh(points=np.zeros((0, 3)), cells=np.zeros((0, 1), np.int64), order=p,
                                  cell_block=np.zeros(0, np.int32), bfaces=bfaces,
                                  bface_tag=np.ones(len(bfaces), np.int32)))


def _lattice_graph(X: np.ndarray, cells: np.ndarray, p: int) -> sp.csr_matrix:
    """(N, N) symmetric sparse graph of the node lattice edges of the cells, weighted by length."""
    n = p + 1
    C = cells.reshape(-1, n, n, n)
    pairs = [np.stack([C[:, 1:].ravel(), C[:, :-1].ravel()], 1), np.stack([C[:, :, 1:].ravel(), C[:, :, :-1].ravel()], 1),
             np.stack([C[:, :, :, 1:].ravel(), C[:, :, :, :-1].ravel()], 1)]
    e = np.unique(np.sort(np.concatenate(pairs), axis=1), axis=0)
    w = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(X), len(X)))
    return (G + G.T).tocsr()


def _face_normals(surface) -> np.ndarray:
    """(m, 3) unit normals of the faces surface.closest() names."""
    V, F = np.asarray(surface.V), np.asarray(surface.F)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _distances(x: np.ndarray, points: np.ndarray, T: np.ndarray) -> np.ndarray:
    import igl

    return np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(x), points, T)[0])


def _quality(mesh: HexMesh, points: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Bezier lower bound of det J, sampled scaled Jacobian) of `cells` with node positions `points`."""
    from vesselhex.mesh.untangle import curved_validity, sampled_validity

    m = dataclasses.replace(mesh, points=points)
    return curved_validity(m, candidates=np.inf, cells=cells), sampled_validity(m, cells=cells)[0]


def _try_move(X, n0, dest, rho, graph, pinned, on_wall, surface, normals, node_cells, mesh, folded=None):
    """Node n0 onto dest (3,), nodes within rho moving with it by the Wendland weight, wall nodes
    back on the surface. Returns (min scaled Jacobian of the cells touched, the nodes moved (m,),
    their new positions (m, 3)), or None when a wall node crossed a crest or a touched cell is
    not provably valid or its scaled Jacobian fell below min(SJ_FLOOR, what it was)."""
    move = dest - X[n0]
    from scipy.sparse.csgraph import dijkstra

    # distance along the element lattice: nodes across a thin sheet of the input (the wall of
    # another branch) are near in space but not in the mesh
    g = dijkstra(graph, indices=n0, limit=rho)
    nb = np.flatnonzero(np.isfinite(g))
    w = _wendland(g[nb] / rho)
    w[pinned[nb]] = 0.0
    w[nb == n0] = 1.0
    keep = w > 0
    nb, w = nb[keep], w[keep]
    Y = X[nb] + w[:, None] * move
    ow = on_wall[nb] & (nb != n0)
    if ow.any():
        back, fb = surface.closest(Y[ow])
        # a wall node pulled past a crest lands on its far flank: the surface there faces away
        # from where the node was
        if np.any(np.einsum("ij,ij->i", normals[fb], normals[surface.closest(X[nb[ow]])[1]]) < FLIP):
            if DEBUG: REASONS.append("flip")
            return None
        Y[ow] = back
    Y[nb == n0] = dest
    return _judge(X, nb, Y, node_cells, mesh, folded)


def _judge(X, nb, Y, node_cells, mesh, folded=None):
    """(min scaled Jacobian of the cells touched, nb, Y) for nodes nb moved to Y, or None when a
    touched cell is not provably valid (appended to `folded` as (count, nb, Y, cells, bound)
    when a list is given) or its scaled Jacobian fell below min(SJ_FLOOR, what it was)."""
    cells = np.unique(node_cells[nb].indices)
    X_try = X.copy()
    X_try[nb] = Y
    sj0 = _quality(mesh, X, cells)[1]
    bound, sj = _quality(mesh, X_try, cells)
    if np.any(~(bound > 0)):
        if DEBUG: REASONS.append("invalid")
        if folded is not None:
            folded.append((int(np.count_nonzero(~(bound > 0))), nb, Y, cells, bound))
        return None
    if sj.min() < min(SJ_FLOOR, sj0.min()):
        if DEBUG: REASONS.append(f"sj{sj.min():.2f}<{sj0.min():.2f}")
        return None
    return float(sj.min()), nb, Y


def _relaxed(X, folded, node_cells, mesh, time_limit: float):
    """A folded move (see _judge) with the nodes around untangled (mesh.untangle, every boundary
    node fixed): (min scaled Jacobian, nodes moved, their positions), or None."""
    from vesselhex.mesh.untangle import untangle

    _, nb, Y, cells, bound = folded
    Xt = X.copy()
    Xt[nb] = Y
    m = dataclasses.replace(mesh, points=Xt)
    seed = np.zeros(mesh.n_cells, dtype=bool)
    seed[cells[~(bound > 0)]] = True
    rep = untangle(m, seed=seed, time_limit=time_limit)
    if rep["after"]:
        if DEBUG: REASONS.append("untangle failed")
        return None
    changed = np.flatnonzero(np.any(Xt != X, axis=1))
    return _judge(X, changed, Xt[changed], node_cells, mesh)


def _best_move(X, k, t, rk, d, targets, radius, target_tree, tol, slack, movable, pinned, on_wall, wall_tree, tri_tree, T, graph, surface,
               normals, node_cells, mesh):
    """Of the candidate moves for the point t (3,) (missed by dk local radii rk), the one leaving
    the touched cells the best scaled Jacobian and t within CAPTURED x tol of the wall: (min
    scaled Jacobian, node, nodes moved (m,), their positions (m, 3)), or None."""
    best = None
    _, near = wall_tree.query(t, k=min(CANDIDATES + 4, len(movable)))
    cand = movable[np.atleast_1d(near)]
    cand = cand[~pinned[cand]]
    cand = cand[np.argsort(np.linalg.norm(X[cand] - t, axis=1))][:CANDIDATES]
    R = d[k] * rk + slack

    def fits(n0, nb, Y, spacing, tri) -> bool:
        """t within CAPTURED x tol of the wall after the move, and no other point left over tol
        by it (or further than it was)."""
        X_try = X.copy()
        X_try[nb] = Y
        if float(_distances(t[None], X_try, T[tri])[0]) / rk > CAPTURED * tol:
            if DEBUG: REASONS.append("miss")
            return False
        reach = float(np.linalg.norm(Y - X[n0], axis=1).max()) + spacing
        pts = np.asarray(target_tree.query_ball_point(X[n0], reach), dtype=np.int64)
        if pts.size:
            tri2 = np.asarray(tri_tree.query_ball_point(X[n0], 2.0 * reach + slack + (d[pts] * radius[pts]).max()),
                              dtype=np.int64)
            dn = _distances(targets[pts], X_try, T[tri2]) / radius[pts]
            if np.any(dn > np.maximum(d[pts], tol)):
                if DEBUG: REASONS.append("others")
                return False
        return True

    folded: list = []
    for n0 in cand:
        spacing = float(wall_tree.query(X[n0], k=2)[0][1])
        tri = np.asarray(tri_tree.query_ball_point(t, R + (2.0 + max(SUPPORTS)) * spacing), dtype=np.int64)
        away = X[n0] - t
        for back_off in BACK_OFF:
            dest = t if back_off == 0 else surface.closest(t + back_off * tol * rk * away / np.linalg.norm(away))[0][0]
            for f in SUPPORTS:
                seen = len(folded)
                got = _try_move(X, n0, dest, f * max(float(np.linalg.norm(dest - X[n0])), spacing), graph,
                                pinned, on_wall, surface, normals, node_cells, mesh, folded)
                if len(folded) > seen:
                    folded[-1] = folded[-1] + (n0, spacing, tri)
                if got is None or (best is not None and got[0] <= best[0]):
                    continue
                if fits(n0, got[1], got[2], spacing, tri):
                    best = (got[0], n0, got[1], got[2])
    if best is None and folded:
        # the folds a move makes come mostly from the interior nodes, which the weight moves
        # too little or too much: untangle them, the wall as moved, for the moves that fold
        # least and would capture the point
        folded.sort(key=lambda f: (f[0], -float(np.min(f[4]))))
        tries = 0
        for fo in folded:
            if tries >= RELAX_TRIES:
                break
            n0, spacing, tri = fo[5:]
            if not fits(n0, fo[1], fo[2], spacing, tri):
                continue
            tries += 1
            got = _relaxed(X, fo[:5], node_cells, mesh, RELAX_SECONDS)
            if got is not None:
                return (got[0], n0, got[1], got[2])
    return best


def capture(mesh: HexMesh, surface, targets: np.ndarray, radius: np.ndarray, tol: float = TOL,
            max_moves: int = MAX_MOVES) -> tuple[np.ndarray, dict]:
    """Move wall nodes of `mesh` onto the points `targets` (k, 3) of the input wall that the
    mesh wall misses by more than tol x radius (k,) (local radii, length units).

    surface: the SignedDistanceSurface the wall nodes lie on (V, F, closest(x) -> (points, faces)).
    Returns (new points (N, 3), info) with info = {"points_over": how many targets were over
    tol before, "captured": points a node was moved onto, "not_captured": points no candidate
    move could take validly, "nodes_moved": nodes displaced (the captured and those around),
    "max_move": the longest node move in local radii}. mesh is not modified.
    """
    p = int(mesh.order)
    X = np.array(mesh.points, dtype=np.float64)
    wall = mesh.bface_tag == 1
    T = _wall_triangles(mesh.bfaces[wall], p)
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    radius = np.asarray(radius, dtype=np.float64).reshape(-1)
    d = _distances(targets, X, T) / radius
    over = np.flatnonzero(d > tol)
    info = {"points_over": int(over.size), "captured": 0, "not_captured": 0, "nodes_moved": 0, "max_move": 0.0}
    if over.size == 0:
        return X, info
    wall_nodes = np.unique(mesh.bfaces[wall])
    pinned = np.zeros(len(X), dtype=bool)
    pinned[np.unique(mesh.bfaces[~wall])] = True
    on_wall = np.zeros(len(X), dtype=bool)
    on_wall[wall_nodes] = True
    movable = wall_nodes[~pinned[wall_nodes]]
    node_cells = sp.csr_matrix((np.ones(mesh.cells.size, dtype=np.int8),
                                (mesh.cells.ravel(), np.repeat(np.arange(mesh.n_cells), mesh.cells.shape[1]))),
                               shape=(len(X), mesh.n_cells))
    graph, wall_tree = _lattice_graph(X, mesh.cells, p), cKDTree(X[movable])
    normals = _face_normals(surface)
    tri_tree, target_tree = cKDTree(X[T[:, 0]]), cKDTree(targets)
    # points a move may bring over tol: those not far under it (the rest are measured at the end
    # by the caller's fidelity check)
    watch = np.flatnonzero(d > 0.5 * tol)
    moved = np.zeros(len(X), dtype=bool)
    slack = 0.0  # the longest move so far: the trees hold the starting positions
    done = 0
    for _ in range(PASSES):
        # worst first; a point near one no move could take (within SKIP radii) is left to the
        # next pass, which comes only if this one moved something
        failed: list[np.ndarray] = []
        before = info["captured"]
        for k in watch[np.argsort(-d[watch])]:
            if done >= max_moves:
                break
            if d[k] <= tol:
                continue
            t, rk = targets[k], radius[k]
            if failed and np.min(np.linalg.norm(np.asarray(failed) - t, axis=1)) <= SKIP * rk:
                continue
            done += 1
            best = _best_move(X, k, t, rk, d, targets, radius, target_tree, tol, slack, movable, pinned, on_wall, wall_tree, tri_tree, T,
                              graph, surface, normals, node_cells, mesh)
            if best is None:
                if DEBUG:
                    import collections
                    print("FAIL", k, round(d[k], 3), t, collections.Counter(REASONS)); REASONS.clear()
                failed.append(t)
                continue
            _, n0, nb, Y = best
            step = np.linalg.norm(Y - X[nb], axis=1)
            slack = max(slack, float(step.max()))
            info["max_move"] = max(info["max_move"], float(step.max() / rk))
            X[nb] = Y
            moved[nb] = True
            pinned[n0] = True
            info["captured"] += 1
            # the watched points near the move, to the wall triangles near them
            reach = float(np.linalg.norm(X[nb] - X[n0], axis=1).max()) + slack
            near = watch[np.linalg.norm(targets[watch] - X[n0], axis=1) <= 2.0 * reach + 2.0 * rk]
            if near.size:
                tri = np.asarray(tri_tree.query_ball_point(X[n0], 3.0 * reach + 2.0 * rk + (d[near] * radius[near]).max()),
                                 dtype=np.int64)
                d[near] = _distances(targets[near], X, T[tri]) / radius[near]
        if info["captured"] == before or done >= max_moves:
            break
    over_after = watch[d[watch] > tol]
    info["not_captured"] = int(over_after.size)
    info["nodes_moved"] = int(moved.sum())
    return X, info

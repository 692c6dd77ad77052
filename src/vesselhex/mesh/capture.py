"""Pull wall nodes onto the places of the input surface that the mesh wall misses (surface input).

A sharp crest of a triangulated surface (the tip of a carina, a spike vertex of a coarse
triangulation) is a place the closest-point projection of the wall nodes does not reach: the
nodes come from inside the vessel, land on the crest's flanks, and the mesh wall cuts across the
tip. capture() takes given points of the input wall (fidelity.wall_samples and
fidelity.crest_samples) that are further than `tol` local radii from the mesh wall, worst first,
and moves a wall node near each onto the input there:

- candidates: the CANDIDATES nearest wall nodes not on a cap (nor moved onto a point before),
  each sent to the point itself or to the surface BACK_OFF x tol short of it (towards the node:
  a node exactly on a knife edge leaves its two elements nearly flat there), by at most
  MAX_STEP local radii;
- the move is spread to the nodes around it by a Wendland weight of their distance along the
  node lattice (SUPPORTS radii; along the lattice, so that the wall of another branch across a
  thin sheet of the input does not follow), and the wall nodes moved are put back on the surface
  by closest point (a node landing on a face turned away from its own has crossed a crest: the
  move is rejected);
- a move counts only if it leaves the point within CAPTURED x tol of the wall and no other
  point over tol that was not (or further than it was), every element it touches is provably
  valid (Bezier lower bound of det J > 0) and keeps a scaled Jacobian of at least
  min(SJ_FLOOR, what it was). Of the moves of the nearest candidate that has any that count,
  the one leaving the best scaled Jacobian is made. When every candidate move folds an element,
  the RELAX_TRIES least folded (of those that would capture the point) are tried again with
  the nodes around untangled (mesh.untangle, RELAX_ITER iterations per stage): the interior
  ones, every boundary node fixed; then the wall nodes sliding too.

Every wall node stays on the surface; cap nodes do not move. The work is done on the cells
within REGION local radii of the points missed. PASSES passes, each over the points still over
tol; a point whose moves all failed (and those within SKIP of it) is tried again only after a
node near it moved; at most MAX_POINTS points, and none after STALL failures in a row.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from vesselhex.fidelity import wall_triangles
from vesselhex.mesh.hexmesh import HexMesh
from vesselhex.mesh.untangle import _submesh, curved_validity, sampled_validity, untangle

TOL = 0.1              # local radii: input points further from the mesh wall are captured
CAPTURED = 0.8         # x tol: a move counts when it leaves its point at most this far from the wall
SJ_FLOOR = 0.2         # a move may not bring an element's scaled Jacobian below this (or below what it was)
CANDIDATES = 3         # wall nodes tried per point, nearest first
BACK_OFF = (0.6, 0.3, 0.0)  # x tol local radii: where a node goes, short of its point
SUPPORTS = (2.0, 3.0, 4.5)  # spread radius, x max(move length, the node's wall spacing)
FLIP = 0.0             # cosine: a re-projected wall node on a face turned this far from its own crossed a crest
RELAX_TRIES = 1        # folded moves untangled per point, when no move is valid as it is
RELAX_ITER = 20        # iterations per stage of one such untangling (what bounds it, so that a slower
RELAX_SECONDS = 5.0    # machine gives the same mesh; the time limit is only a guard)
PASSES = 3             # passes over the points still missed
RETRY_NEAR = 1.0       # local radii: a failed point is tried again after a node this near it moved
SKIP = 0.1             # local radii: nor is a point this near a failed one tried before that
MAX_POINTS = 200       # at most this many points tried per mesh
TIME_LIMIT = 60.0      # seconds: no point is tried after this (a guard: max_points and STALL bound it)
STALL = 25             # nor after this many points in a row that no move could take
REGION = 3.0           # local radii around the points missed: the cells worked on
MAX_STEP = 0.5         # local radii: the longest move of a node onto a point


def _wendland(s: np.ndarray) -> np.ndarray:
    """C2 Wendland weight (1 - s)^4 (4 s + 1) for s in [0, 1], 0 beyond."""
    s = np.clip(s, 0.0, 1.0)
    return (1.0 - s) ** 4 * (4.0 * s + 1.0)


def lattice_graph(X: np.ndarray, cells: np.ndarray, p: int) -> sp.csr_matrix:
    """(N, N) symmetric sparse graph of the node lattice edges of the cells (tensor-ordered,
    order p), weighted by their lengths in X (N, 3)."""
    n = p + 1
    C = cells.reshape(-1, n, n, n)
    pairs = [np.stack([C[:, 1:].ravel(), C[:, :-1].ravel()], 1),
             np.stack([C[:, :, 1:].ravel(), C[:, :, :-1].ravel()], 1),
             np.stack([C[:, :, :, 1:].ravel(), C[:, :, :, :-1].ravel()], 1)]
    e = np.sort(np.concatenate(pairs), axis=1).astype(np.int64)
    key = np.unique(e[:, 0] * len(X) + e[:, 1])
    e = np.stack([key // len(X), key % len(X)], axis=1)
    w = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(X), len(X)))
    return (G + G.T).tocsr()


def _distances(x: np.ndarray, points: np.ndarray, T: np.ndarray) -> np.ndarray:
    import igl

    return np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(x), points, T)[0])


class _Capture:
    """The state of one capture() run: node positions X, the fixed structures built once, and
    the distance d (local radii) of every watched point to the current wall."""

    def __init__(self, mesh: HexMesh, surface, targets: np.ndarray, radius: np.ndarray, tol: float,
                 d: np.ndarray, pinned: np.ndarray):
        self.mesh, self.surface, self.tol = mesh, surface, tol
        self.X = np.array(mesh.points, dtype=np.float64)
        self.targets, self.radius, self.d = targets, radius, d
        wall = mesh.bface_tag == 1
        self.T = wall_triangles(mesh)
        wall_nodes = np.unique(mesh.bfaces[wall])
        self.pinned = pinned.copy()
        self.pinned[np.unique(mesh.bfaces[~wall])] = True
        self.on_wall = np.zeros(len(self.X), dtype=bool)
        self.on_wall[wall_nodes] = True
        self.movable = wall_nodes[~self.pinned[wall_nodes]]
        nc = mesh.cells.shape[1]
        self.node_cells = sp.csr_matrix((np.ones(mesh.cells.size, dtype=np.int8),
                                         (mesh.cells.ravel(), np.repeat(np.arange(mesh.n_cells), nc))),
                                        shape=(len(self.X), mesh.n_cells))
        self.graph = lattice_graph(self.X, mesh.cells, int(mesh.order))
        # the trees hold the starting positions: queries add `slack`, the longest move so far
        self.wall_tree, self.tri_tree = cKDTree(self.X[self.movable]), cKDTree(self.X[self.T[:, 0]])
        self.target_tree = cKDTree(targets)
        self.slack = 0.0
        self.sj = np.full(mesh.n_cells, np.inf)  # scaled Jacobian of the cells, where computed
        self._sj_known = np.zeros(mesh.n_cells, dtype=bool)

    # ------------------------------------------------------------------ quality of a trial
    def _sj_before(self, cells: np.ndarray) -> float:
        new = cells[~self._sj_known[cells]]
        if new.size:
            self.sj[new] = sampled_validity(dataclasses.replace(self.mesh, points=self.X), cells=new)[0]
            self._sj_known[new] = True
        return float(self.sj[cells].min())

    def judge(self, nb: np.ndarray, Y: np.ndarray, folded: list | None = None):
        """(min scaled Jacobian of the cells touched, nb, Y) for nodes nb moved to Y (m, 3), or
        None when a touched cell is folded or not provably valid (then (count, nb, Y, those
        cells) is appended to `folded`, if given) or its scaled Jacobian fell below
        min(SJ_FLOOR, before). The Bezier bound is computed only for moves that pass the rest."""
        cells = np.unique(self.node_cells[nb].indices)
        X_try = self.X.copy()
        X_try[nb] = Y
        m = dataclasses.replace(self.mesh, points=X_try)
        sj = sampled_validity(m, cells=cells)[0]
        bad = ~(sj > 0)
        if not bad.any():
            if sj.min() < min(SJ_FLOOR, self._sj_before(cells)):
                return None
            bad = ~(curved_validity(m, candidates=np.inf, cells=cells) > 0)
            if not bad.any():
                return float(sj.min()), nb, Y
        if folded is not None:
            folded.append((int(np.count_nonzero(bad)), nb, Y, cells[bad]))
        return None

    # ------------------------------------------------------------------ one move
    def spread(self, n0: int, dest: np.ndarray, rho: float):
        """Node n0 onto dest (3,), the nodes within rho of it along the lattice moving with it
        by the Wendland weight, wall nodes back on the surface: (nodes (m,), positions (m, 3)),
        or None when a wall node crossed a crest."""
        X = self.X
        move = dest - X[n0]
        g = dijkstra(self.graph, indices=n0, limit=rho)
        nb = np.flatnonzero(np.isfinite(g))
        w = _wendland(g[nb] / rho)
        w[self.pinned[nb]] = 0.0
        w[nb == n0] = 1.0
        keep = w > 0
        nb, w = nb[keep], w[keep]
        Y = X[nb] + w[:, None] * move
        ow = self.on_wall[nb] & (nb != n0)
        if ow.any():
            back, fb = self.surface.closest(Y[ow])
            own = self.surface.closest(X[nb[ow]])[1]
            if np.any(np.einsum("ij,ij->i", self.surface.face_normals[fb], self.surface.face_normals[own]) < FLIP):
                return None
            Y[ow] = back
        Y[nb == n0] = dest
        return nb, Y

    def fits(self, k: int, n0: int, nb: np.ndarray, Y: np.ndarray, spacing: float) -> bool:
        """Point k within CAPTURED x tol of the wall after nodes nb moved to Y, and no other
        point left over tol by it (or further than it was)."""
        X_try = self.X.copy()
        X_try[nb] = Y
        t, rk = self.targets[k], self.radius[k]
        reach = float(np.linalg.norm(Y - self.X[n0], axis=1).max()) + spacing
        pts = np.union1d(np.asarray(self.target_tree.query_ball_point(self.X[n0], reach), dtype=np.int64), [k])
        far = float((self.d[pts] * self.radius[pts]).max())
        tri = np.asarray(self.tri_tree.query_ball_point(self.X[n0], 2.0 * reach + self.slack + far), dtype=np.int64)
        dn = _distances(self.targets[pts], X_try, self.T[tri]) / self.radius[pts]
        mine = pts == k
        return bool(dn[mine][0] <= CAPTURED * self.tol and
                    np.all(dn[~mine] <= np.maximum(self.d[pts[~mine]], self.tol)))

    def relaxed(self, k: int, n0: int, folded: tuple, spacing: float, time_limit: float):
        """A folded move (see judge) with the nodes around untangled (mesh.untangle): first the
        interior ones, every boundary node fixed; then with the wall nodes sliding on the
        surface too (n0, caps and the nodes moved onto points before stay). As judge, or None
        (also when the sliding took the wall off point k or another point: fits)."""
        _, nb, Y, bad = folded
        seed = np.zeros(self.mesh.n_cells, dtype=bool)
        seed[bad] = True
        pinned = self.pinned.copy()
        pinned[n0] = True
        for surface in (None, self.surface):
            Xt = self.X.copy()
            Xt[nb] = Y
            rep = untangle(dataclasses.replace(self.mesh, points=Xt), seed=seed, time_limit=time_limit,
                           surface=surface, pinned=pinned, max_iter=RELAX_ITER)
            if rep["after"]:
                continue
            changed = np.flatnonzero(np.any(Xt != self.X, axis=1))
            got = self.judge(changed, Xt[changed])
            if got is not None and (surface is None or self.fits(k, n0, changed, Xt[changed], spacing)):
                return got
        return None

    def best_move(self, k: int):
        """The move that captures point k (see the module's docstring): (node, nodes moved (m,),
        their positions (m, 3)), or None."""
        X, t, rk = self.X, self.targets[k], self.radius[k]
        _, near = self.wall_tree.query(t, k=min(CANDIDATES + 4, len(self.movable)))
        cand = self.movable[np.atleast_1d(near)]
        cand = cand[~self.pinned[cand]]
        cand = cand[np.argsort(np.linalg.norm(X[cand] - t, axis=1))][:CANDIDATES]
        best, folded = None, []
        for n0 in cand:
            spacing = float(self.wall_tree.query(X[n0], k=2)[0][1])
            away = (X[n0] - t) / max(float(np.linalg.norm(X[n0] - t)), 1e-300)
            for back_off in BACK_OFF:
                dest = t if back_off == 0 else self.surface.closest(t + back_off * self.tol * rk * away)[0][0]
                if np.linalg.norm(dest - X[n0]) > MAX_STEP * rk:
                    continue
                for f in SUPPORTS:
                    moved = self.spread(n0, dest, f * max(float(np.linalg.norm(dest - X[n0])), spacing))
                    if moved is None:
                        continue
                    seen = len(folded)
                    got = self.judge(*moved, folded)
                    if len(folded) > seen:
                        folded[-1] = folded[-1] + (n0, spacing)
                    if got is not None and (best is None or got[0] > best[0]) and self.fits(k, n0, got[1], got[2], spacing):
                        best = (got[0], n0, got[1], got[2])
            if best is not None:  # the nearest node that can take the point does
                return best[1:]
        # every move folds: the folds come mostly from interior nodes the weight moved too much
        # or too little
        folded.sort(key=lambda f: f[0])
        tries = 0
        for fo in folded:
            if tries >= RELAX_TRIES:
                break
            n0, spacing = fo[4:]
            if not self.fits(k, n0, fo[1], fo[2], spacing):
                continue
            tries += 1
            got = self.relaxed(k, n0, fo[:4], spacing, RELAX_SECONDS)
            if got is not None:
                return n0, got[1], got[2]
        return None

    def make(self, n0: int, nb: np.ndarray, Y: np.ndarray) -> float:
        """Move nodes nb to Y, pin n0, update the distances of the watched points near: the
        longest node move (length units)."""
        step = float(np.linalg.norm(Y - self.X[nb], axis=1).max())
        self.slack = max(self.slack, step)
        self.X[nb] = Y
        self.pinned[n0] = True
        cells = np.unique(self.node_cells[nb].indices)
        self._sj_known[cells] = False
        reach = float(np.linalg.norm(self.X[nb] - self.X[n0], axis=1).max()) + self.slack
        near = np.asarray(self.target_tree.query_ball_point(self.X[n0], 2.0 * reach), dtype=np.int64)
        if near.size:
            far = float((self.d[near] * self.radius[near]).max())
            tri = np.asarray(self.tri_tree.query_ball_point(self.X[n0], 3.0 * reach + far), dtype=np.int64)
            self.d[near] = _distances(self.targets[near], self.X, self.T[tri]) / self.radius[near]
        return step


def capture(mesh: HexMesh, surface, targets: np.ndarray, radius: np.ndarray, tol: float = TOL,
            max_points: int = MAX_POINTS, time_limit: float = TIME_LIMIT) -> tuple[np.ndarray, dict]:
    """Move wall nodes of `mesh` onto the points `targets` (k, 3) of the input wall that the
    mesh wall misses by more than tol x radius (k,) (local radii in length units), as the
    module's docstring says.

    surface: the SignedDistanceSurface the wall nodes lie on (closest, face_normals). At most
    max_points points are tried, and none after time_limit seconds or STALL failures in a
    row. mesh is not modified.
    Returns (points (N, 3), info) with info = {"tol", "points_over": targets over tol before,
    "captured": points a node was moved onto, "still_over": targets over tol after,
    "max_after": the targets' largest distance after (local radii), "nodes_moved",
    "max_move": the longest node move in local radii}.
    """
    targets = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    radius = np.asarray(radius, dtype=np.float64).reshape(-1)
    X = np.array(mesh.points, dtype=np.float64)
    d = _distances(targets, X, wall_triangles(mesh)) / radius
    over = np.flatnonzero(d > tol)
    info = {"tol": float(tol), "points_over": int(over.size), "captured": 0, "still_over": int(over.size),
            "max_after": float(d.max()) if d.size else 0.0, "nodes_moved": 0, "max_move": 0.0}
    if over.size == 0:
        return X, info
    # the work is done on the cells within REGION local radii of the points missed, as a mesh of
    # their own (untangle._submesh) whose nodes shared with the other cells stay where they are;
    # its points are those whose nearest wall point is on its wall
    near = cKDTree(X[mesh.cells[:, 0]]).query_ball_point(targets[over], REGION * radius[over])
    cid = np.unique(np.concatenate([np.asarray(c, dtype=np.int64) for c in near]))
    sub, used, shared = _submesh(mesh, cid)
    d_sub = _distances(targets, sub.points, wall_triangles(sub)) / radius
    mine = np.flatnonzero(d_sub <= d * (1.0 + 1e-12))
    c = _Capture(sub, surface, targets[mine], radius[mine], tol, d[mine], shared)
    targets, radius = c.targets, c.radius
    start = c.X.copy()
    failed_at: dict[int, int] = {}  # point -> moves made when it failed
    moves: list[np.ndarray] = []  # where nodes were moved to
    tried, streak, t0 = 0, 0, time.perf_counter()
    for _ in range(PASSES):
        made = len(moves)
        for k in np.flatnonzero(c.d > tol)[np.argsort(-c.d[c.d > tol])]:
            if tried >= max_points or time.perf_counter() - t0 > time_limit:
                break
            if c.d[k] <= tol:
                continue
            # a point at (or next to) one whose moves all failed waits for a node near that to move
            if any(np.linalg.norm(targets[j] - targets[k]) <= SKIP * radius[k]
                   and not any(np.linalg.norm(x - targets[j]) <= RETRY_NEAR * radius[j] for x in moves[m:])
                   for j, m in failed_at.items()):
                continue
            tried += 1
            got = c.best_move(int(k))
            if got is None:
                failed_at[int(k)] = len(moves)
                streak += 1
                if streak >= STALL:
                    break
                continue
            streak = 0
            step = c.make(*got)
            info["max_move"] = max(info["max_move"], float(step / radius[k]))
            moves.append(c.X[got[0]].copy())
            info["captured"] += 1
        if len(moves) == made or tried >= max_points or time.perf_counter() - t0 > time_limit or streak >= STALL:
            break
    d[mine] = c.d
    X[used] = c.X
    info.update(still_over=int(np.count_nonzero(d > tol)), max_after=float(d.max()),
                nodes_moved=int(np.count_nonzero(np.any(c.X != start, axis=1))))
    return X, info

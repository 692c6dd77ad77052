"""Block structure of a vessel tree from its skeleton and implicit surface.

Construction (../shared/BLOCKS.md, paper section 2):
- the tree is split into branches (chains between terminals and junctions);
- along each branch, cross-sections (the O-grid of template.py) sit in bisecting planes at the
  skeleton points, perpendicular to the segment at subdivision points and terminals; their
  reference direction is carried with minimal twist (rotation-minimising frames), and the
  mismatch between two junctions is spread along the branch modulo 90 deg;
- at a bifurcation X the reference line X + t d, d = u1 x u2 + u2 x u3 + u3 x u1 (unit
  directions u_i), runs from wall to wall; each branch's first section (pushed out along the branch
  until its cross-section is a clean single lumen) has a diameter parallel to d; between branches
  that follow each other around d lies a half-tube of two 6-block layers whose middle half-section
  stands on the reference line: 36 blocks per bifurcation;
- wall vertices are found by casting rays in the section plane onto the implicit surface, so every
  wall vertex lies on the surface and each section stays planar.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from vesselhex.blocks import sidebranch as SB
from vesselhex.blocks import template as T
from vesselhex.blocks.checks import corner_jacobians, tag_faces
from vesselhex.blocks.geometry import (RAY_WINDOW, Polyline, branch_radii, plane_dirs, rays, roundness,
                                       section_rays, wall_points)
from vesselhex.blocks.frames import (any_perpendicular, arclength, reduce_quarter, rotate_about,
                                     rotation_minimising, signed_angle)
from vesselhex.blocks.structure import BlockStructure
from vesselhex.errors import MeshingError, OptionError
from vesselhex.skeleton.graph import Skeleton




@dataclass
class BlockOptions:
    """Parameters of the block structure (lengths in local vessel radii).

    spacing:     largest distance between consecutive cross-sections.
    clean_ratio: a junction's first section is placed where every wall ray of the section is within
                 [1/clean_ratio, clean_ratio] x the radius (a single, round lumen).
    margin:      extra distance added beyond that clean position.
    min_gap:     smallest distance between consecutive sections.
    merge:       bifurcations joined by a branch shorter than merge x (sum of their smallest branch
                 radii, merge_by="branch", or of their own radii, "point") are meshed as one
                 junction of higher degree: their openings overlap (0 disables merging).
    junction_layers: block layers per half-tube of a junction, 2 (the paper's) or 4 (an extra
                 half-section on each side: shorter blocks along the sweep);
    four_layers_near: points (k, 3), in the skeleton's units: junctions whose centre is within
                 NEAR_RADII of their radius of one of them get four layers whatever
                 junction_layers says (the surface path's retry: only where the mesh missed);
    sharp:       junctions whose two closest branches diverge by less than this angle (deg) are
                 centred further towards the carina (0 disables);
    carina:      ... that far (in branch radii) before the carina.
    side:        T-like bifurcations whose thinnest branch is thinner than side x the other two (a
                 side branch leaving a through-going parent) are centred off the parent's axis,
                 side_depth x the side branch's radius inside the parent's wall: the junction's
                 footprint along the parent is then set by the side branch (0 disables).
    attach:      bifurcations whose two thickest branches continue each other (>= 120 deg apart)
                 and whose third is thinner than attach x their radius are built as a side branch
                 on a parent meshed straight through (blocks/sidebranch.py: pillowed opening and a
                 flaring layer); those that overlap a neighbour or fold fall back to the half-tube
                 junction. 0 disables. Attachment blocks have block_branch ids after the junctions'
                 (-(n_junctions + 1 + i)).
    inlet:       skeleton point id of the inlet terminal (default: the terminal of largest radius,
                 or the one named "inlet" in the skeleton).
    push_out:    ((x, y, z, a), ...): the junction centred within half its radius of (x, y, z) has
                 its branches' first sections a x their radius further out (build_blocks sets
                 these itself where a junction's blocks fold).
    """

    spacing: float = 2.0
    clean_ratio: float = 1.3
    margin: float = 0.25
    min_gap: float = 0.35
    merge: float = 1.5
    merge_by: str = "branch"
    junction_layers: int = 2
    four_layers_near: tuple = ()
    sharp: float = 50.0
    carina: float = 1.5
    side: float = 0.0
    side_depth: float = 1.2
    attach: float = 0.75
    inlet: int | None = None
    push_out: tuple = ()

    def check(self) -> None:
        if not self.spacing > 0.05:
            raise OptionError(f"spacing must be > 0.05 radii, got {self.spacing}")
        if not self.clean_ratio > 1.0:
            raise OptionError(f"clean_ratio must be > 1, got {self.clean_ratio}")
        if self.margin < 0 or self.min_gap <= 0:
            raise OptionError("margin must be >= 0 and min_gap > 0")
        near = np.asarray(self.four_layers_near, dtype=float)
        if near.size and (near.ndim != 2 or near.shape[1] != 3 or not np.all(np.isfinite(near))):
            raise OptionError("four_layers_near must be a list of (x, y, z) points")
        push = np.asarray(self.push_out, dtype=float)
        if push.size and (push.ndim != 2 or push.shape[1] != 4 or not np.all(np.isfinite(push)) or np.any(push[:, 3] < 0)):
            raise OptionError("push_out must be a list of (x, y, z, radii >= 0)")


NEAR_RADII = 3.0  # BlockOptions.four_layers_near: a point this far (x the junction's radius) or closer


def within_reach(places: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(p, c) bool: place i within NEAR_RADII x radii[j] of junction centre j (places (p, 3),
    centres (c, 3), radii (c,)), the rule of BlockOptions.four_layers_near."""
    places = np.asarray(places, dtype=float).reshape(-1, 3)
    centres = np.asarray(centres, dtype=float).reshape(-1, 3)
    d = np.linalg.norm(places[:, None, :] - centres[None], axis=2)
    return d <= NEAR_RADII * np.asarray(radii, dtype=float).reshape(1, -1)


# ----------------------------------------------------------------------------- polylines
def branch_paths(sk: Skeleton) -> list[np.ndarray]:
    """Chains of point ids between key points (terminals and junctions), each starting at a key point."""
    deg = sk.degree()
    nbrs = sk.neighbours()
    key = deg != 2
    seen: set[tuple[int, int]] = set()
    paths = []
    for k in np.flatnonzero(key):
        for nb in nbrs[k]:
            e = (min(k, nb), max(k, nb))
            if e in seen:
                continue
            seen.add(e)
            path = [int(k), int(nb)]
            prev, cur = int(k), int(nb)
            while not key[cur]:
                a, b = nbrs[cur]
                nxt = int(b if a == prev else a)
                seen.add((min(cur, nxt), max(cur, nxt)))
                path.append(nxt)
                prev, cur = cur, nxt
            paths.append(np.array(path))
    return paths


def _reference_direction(u: np.ndarray) -> np.ndarray:
    """Unit reference-line direction of a junction from its unit branch directions u (n, 3):
    d = u1 x u2 + u2 x u3 + u3 x u1 for a bifurcation (the common line of the three bisecting
    planes); for n > 3 the normal of the plane that best contains all directions."""
    if len(u) == 3:
        d = np.cross(u[0], u[1]) + np.cross(u[1], u[2]) + np.cross(u[2], u[0])
    else:
        d = np.linalg.eigh(u.T @ u)[1][:, 0]
    if np.linalg.norm(d) < 1e-6:
        c = np.cross(u[0], u[1])
        d = c if np.linalg.norm(c) > 1e-6 else any_perpendicular(u[0])
    return d / np.linalg.norm(d)


def _hubs(sk: Skeleton, paths: list[np.ndarray], opt):
    """Junction hubs. Bifurcations closer to each other than the sum of their radii (times
    opt.merge) are merged into one hub of higher degree, centred on the cluster's middle junction;
    the branches between them disappear and the branches leaving the cluster start at the centre
    (their polyline runs through the cluster, and no section is placed before they leave it).
    A merged hub is centred at the point of the cluster's internal polyline nearest to the
    centroid of its junctions (a new point appended to the point arrays).
    Returns (points, radii, degrees) extended by the hub centres, the new branch paths, and hubs
    {point, out (first points outside), branch_end {slot: (branch, end)}, prefix {slot: arc length
    inside the cluster}}."""
    P, R = sk.points, sk.radii
    deg = sk.degree()
    nbrs = sk.neighbours()
    jun = np.flatnonzero(deg >= 3)
    parent = {int(j): int(j) for j in jun}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    internal = set()
    for b, path in enumerate(paths):
        a, c = int(path[0]), int(path[-1])
        if deg[a] >= 3 and deg[c] >= 3:
            L = float(np.linalg.norm(np.diff(P[path], axis=0), axis=1).sum())
            # the smallest branch at each junction sets how far its opening reaches along the others
            ra = min(float(R[n]) for n in nbrs[a] if n not in (path[1],)) if opt.merge_by == "branch" else R[a]
            rc = min(float(R[n]) for n in nbrs[c] if n not in (path[-2],)) if opt.merge_by == "branch" else R[c]
            if L < opt.merge * (ra + rc):
                internal.add(b)
                parent[find(a)] = find(c)
    clusters: dict[int, list[int]] = {}
    for j in jun:
        clusters.setdefault(find(int(j)), []).append(int(j))
    # tree paths inside each cluster (through the internal branches)
    adj: dict[int, list[tuple[int, np.ndarray]]] = {}
    for b in internal:
        path = paths[b]
        for a_, c_ in zip(path[:-1], path[1:]):
            adj.setdefault(int(a_), []).append((int(c_), np.array([a_, c_])))
            adj.setdefault(int(c_), []).append((int(a_), np.array([c_, a_])))
    centre_of, route = {}, {}
    P_ext, R_ext = [P], [R]
    n_ext = len(P)
    for root, members in clusters.items():
        if len(members) > 1:
            ctr = np.mean(P[members], axis=0)
            # nearest point to the centroid on the cluster's internal segments
            best = None
            for b in internal:
                path = paths[b]
                if find(int(path[0])) != root:
                    continue
                for a_, c_ in zip(path[:-1], path[1:]):
                    e = P[c_] - P[a_]
                    t = float(np.clip((ctr - P[a_]) @ e / (e @ e), 0.0, 1.0))
                    q = P[a_] + t * e
                    dist = float(np.linalg.norm(q - ctr))
                    if best is None or dist < best[0]:
                        best = (dist, int(a_), int(c_), t, q)
            _, a_, c_, t, q = best
            centre = n_ext
            n_ext += 1
            P_ext.append(q[None])
            R_ext.append(np.array([R[a_] + t * (R[c_] - R[a_])]))
            adj.setdefault(centre, []).extend([(a_, np.array([centre, a_])), (c_, np.array([centre, c_]))])
            adj[a_] = [(x, pth) for x, pth in adj.get(a_, []) if x != c_] + [(centre, np.array([a_, centre]))]
            adj[c_] = [(x, pth) for x, pth in adj.get(c_, []) if x != a_] + [(centre, np.array([c_, centre]))]
            warnings.warn(f"{len(members)} bifurcations closer than their radii near "
                    f"{np.round(q, 3).tolist()} are meshed as one junction of degree {len(members) + 2}",
                    stacklevel=4)
        else:
            centre = members[0]
        # walk from the centre through the cluster's internal points: route[m] = centre -> m
        route[centre] = np.array([centre])
        todo = [centre]
        while todo:
            a = todo.pop()
            for c, path in adj.get(a, []):
                if c not in route:
                    route[c] = np.concatenate([route[a], path[1:]])
                    todo.append(c)
        for m in members:
            centre_of[m] = centre
    P = np.concatenate(P_ext)
    R = np.concatenate(R_ext)
    new_paths = []
    hubs: dict[int, dict] = {}
    for b, path in enumerate(paths):
        if b in internal:
            continue
        path = np.asarray(path)
        prefixes = [0.0, 0.0]
        for end in (0, 1):
            pt = int(path[0] if end == 0 else path[-1])
            if deg[pt] >= 3 and centre_of[pt] != pt:
                pre = route[pt]
                path = np.concatenate([pre, path[1:]]) if end == 0 else np.concatenate([path[:-1], pre[::-1]])
                prefixes[end] = float(np.linalg.norm(np.diff(P[pre], axis=0), axis=1).sum())
        nb = len(new_paths)
        new_paths.append(path)
        for end in (0, 1):
            pt = int(path[0] if end == 0 else path[-1])
            if pt >= len(deg) or deg[pt] >= 3:
                hub = hubs.setdefault(pt, dict(point=pt, out=[], branch_end={}, prefix={}))
                k = len(hub["out"])
                # first point of the branch outside the cluster
                pre_len = prefixes[end]
                seq = path if end == 0 else path[::-1]
                s = arclength(P[seq])
                idx = int(np.searchsorted(s, pre_len + 1e-12 * (1 + pre_len)))
                hub["out"].append(int(seq[min(idx, len(seq) - 1)]))
                hub["branch_end"][k] = (nb, end)
                hub["prefix"][k] = pre_len
    deg_ext = np.concatenate([deg, np.zeros(len(P) - len(deg), dtype=deg.dtype)])
    for k, hub in hubs.items():
        deg_ext[k] = max(deg_ext[k], len(hub["out"]))
    return P, R, deg_ext, new_paths, [hubs[k] for k in sorted(hubs)]


def _hub_frame(P: np.ndarray, R: np.ndarray, paths: list, hub: dict) -> dict:
    """Reference direction d, unit branch directions u, their angles around d and ccw order.

    A branch's direction is taken towards its point 2.5 branch radii beyond the hub (or its first
    point outside a merged cluster, if further): dense skeletons wiggle near a junction, and the
    immediate neighbours can point well away from where the branches go."""
    X = P[hub["point"]]
    u = np.empty((len(hub["out"]), 3))
    for slot, (b, end) in hub["branch_end"].items():
        seq = paths[b] if end == 0 else paths[b][::-1]
        pts = P[seq]
        s = arclength(pts)
        first = float(np.linalg.norm(P[hub["out"][slot]] - X))
        target = max(hub["prefix"].get(slot, 0.0) + 2.5 * float(R[hub["out"][slot]]), first)
        target = min(target, s[-1])
        j = int(np.clip(np.searchsorted(s, target) - 1, 0, len(s) - 2))
        w = (target - s[j]) / max(s[j + 1] - s[j], 1e-300)
        u[slot] = pts[j] * (1 - w) + pts[j + 1] * w - X
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    d = _reference_direction(u)
    w = u - (u @ d)[:, None] * d
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    b2 = np.cross(d, w[0])
    ang = np.arctan2(w @ b2, w @ w[0]) % (2 * np.pi)
    ang[0] = 0.0
    return dict(X=X.copy(), d=d, u=u, w=w, order=np.argsort(ang, kind="stable"), ang=ang)


def _advance_sharp_junctions(P, R, deg, paths, hubs, surface, opt):
    """Move the centre of sharp junctions towards the carina.

    Where two branches leave a junction at a small angle (sector < opt.sharp degrees around d),
    the crotch between them is deep and the half-tube there would be a thin wedge. The junction is
    then centred at X' = X + s b on the bisector b of that sector, s = (distance from X to the
    wall along b) - opt.carina x (their mean radius): seen from X' the two branches diverge at a
    wide angle. The other branches run through X to X' (no section before they reach X)."""
    if opt.sharp <= 0:
        return P, R, deg
    n0 = len(P)
    for hub in hubs:
        if any(v > 0 for v in hub["prefix"].values()):
            continue  # a merged hub: its narrow sectors are branches leaving side by side, not a crotch
        f = _hub_frame(P, R, paths, hub)
        order = [int(k) for k in f["order"]]
        sect = [((f["ang"][order[(k + 1) % len(order)]] - f["ang"][order[k]]) % (2 * np.pi), k)
                for k in range(len(order))]
        sector, k = min(sect)
        if np.degrees(sector) >= opt.sharp:
            continue
        si, sj = order[k], order[(k + 1) % len(order)]
        phi = f["ang"][si] + 0.5 * sector
        b0 = f["w"][0]
        b1 = np.cross(f["d"], b0)
        bis = np.cos(phi) * b0 + np.sin(phi) * b1
        X = f["X"]
        r_d = 0.5 * float(R[hub["out"][si]] + R[hub["out"][sj]])
        reach = 20.0 * max(r_d, float(R[hub["point"]]))
        t, hit = rays(surface, X[None], bis[None], np.array([reach]))
        if not hit[0]:
            continue
        shift = float(t[0]) - opt.carina * r_d
        if shift < 0.2 * r_d:
            continue
        Xn = X + shift * bis
        idx = len(P)
        P = np.concatenate([P, Xn[None]])  # at once: the next hub's frame may use this point
        R = np.concatenate([R, [R[hub["point"]]]])
        old = hub["point"]
        for slot, (b, end) in hub["branch_end"].items():
            path = paths[b]
            if slot in (si, sj):  # the diverging branches now start at X'
                path = path.copy()
                if end == 0:
                    path[0] = idx
                else:
                    path[-1] = idx
            else:  # the others run on through the old centre to X'
                path = np.concatenate([[idx], path]) if end == 0 else np.concatenate([path, [idx]])
                hub["prefix"][slot] = hub["prefix"].get(slot, 0.0) + shift
            paths[b] = path
        hub["point"] = idx
        hub["advanced_from"] = int(old)
    if len(P) == n0:
        return P, R, deg
    return P, R, _moved_degrees(deg, len(P), hubs)


def _offset_side_junctions(P, R, deg, paths, hubs, opt):
    """Centre side-branch junctions near the parent's wall.

    At a junction whose two thickest branches (radius >= r_p) continue each other (more than
    120 deg apart) and whose other branches k (radii r_k) are all thinner than opt.side x r_p and
    leave the parent at more than 60 deg (one side branch; merged hubs stay on the parent's axis,
    off it they folded more on the SynthAorta arches), the centre moves from X to X' = X + (r_p - opt.side_depth max r_k) v, v the mean side
    branch direction made normal to the parent's axis. Seen from X', the parent's half-sections
    facing the side branches are short, so the parent's first sections can stand about one side
    branch radius from the opening instead of one parent radius, and the reference line is a
    chord near the wall rather than a parent diameter. The parent's branches run on from X'
    through X; each side branch starts at X' and continues with its own points beyond X' (those
    inside a merged cluster dropped)."""
    if opt.side <= 0:
        return P, R, deg
    n0 = len(P)
    # frames before any centre moves: a moved neighbour would bend the parent's direction here
    frames = [_hub_frame(P, R, paths, hub) for hub in hubs]
    for hub, f in zip(hubs, frames):
        nout = len(hub["out"])
        if "advanced_from" in hub or nout > 3:  # merged hubs off-axis folded more (SynthAorta arches)
            continue
        r_out = np.array([float(R[o]) for o in hub["out"]])
        order = np.argsort(-r_out, kind="stable")
        par = [int(order[0]), int(order[1])]
        side = [s_ for s_ in range(nout) if s_ not in par]
        r_p = float(r_out[par].min())
        r_k = float(r_out[side].max())
        if r_k >= opt.side * r_p:
            continue
        u = f["u"]
        if (u[par[0]] @ u[par[1]] > np.cos(np.radians(120.0))
                or max(float(u[k] @ u[p_]) for k in side for p_ in par) > np.cos(np.radians(45.0))):
            continue
        axis = u[par[0]] - u[par[1]]
        axis /= np.linalg.norm(axis)
        vk = u[side] - (u[side] @ axis)[:, None] * axis
        vk /= np.linalg.norm(vk, axis=1, keepdims=True)
        v = vk.sum(axis=0)
        if np.linalg.norm(v) < 1e-6 or np.min(vk @ (v / np.linalg.norm(v))) < 0.5:
            continue  # side branches leaving to different sides of the parent
        v /= np.linalg.norm(v)
        shift = r_p - opt.side_depth * r_k
        if shift < 0.2 * r_k:
            continue
        Xn = f["X"] + shift * v
        idx = len(P)
        P = np.concatenate([P, Xn[None]])  # at once: the next hub's frame may use this point
        R = np.concatenate([R, [R[hub["point"]]]])
        old = hub["point"]
        for slot, (b, end) in hub["branch_end"].items():
            path = paths[b]
            if slot in side:
                seq = path if end == 0 else path[::-1]
                pre = hub["prefix"].get(slot, 0.0)
                s_ = arclength(P[seq])
                j0 = int(np.searchsorted(s_, pre * (1 + 1e-9) + 1e-12))
                rest = seq[max(j0, 1):]
                rk = float(R[hub["out"][slot]])
                far = ((P[rest] - Xn) @ v > 0.25 * rk) & (np.linalg.norm(P[rest] - Xn, axis=1) > 0.5 * rk)
                keep = rest[np.maximum.accumulate(far)] if far.any() else seq[-1:]
                seq = np.concatenate([[idx], keep])
                path = seq if end == 0 else seq[::-1]
                hub["prefix"][slot] = 0.0
            else:
                path = np.concatenate([[idx], path]) if end == 0 else np.concatenate([path, [idx]])
                hub["prefix"][slot] = hub["prefix"].get(slot, 0.0) + shift
            paths[b] = path
        hub["point"] = idx
        hub["advanced_from"] = int(old)
        hub["side_slots"] = side
    if len(P) == n0:
        return P, R, deg
    return P, R, _moved_degrees(deg, len(P), hubs)


def _moved_degrees(deg: np.ndarray, n_points: int, hubs: list) -> np.ndarray:
    """Degrees after junction centres moved to new points: a hub's new centre has the hub's
    degree, the point it moved from becomes an ordinary branch point."""
    deg2 = np.concatenate([deg, np.zeros(n_points - len(deg), dtype=deg.dtype)])
    for hub in hubs:
        deg2[hub["point"]] = max(deg2[hub["point"]], len(hub["out"]))
        if "advanced_from" in hub:
            deg2[hub["advanced_from"]] = 2
    return deg2


# ----------------------------------------------------------------------------- main
def build_blocks(skeleton: Skeleton, surface, options: BlockOptions | None = None,
                 terminal_planes: dict | None = None) -> BlockStructure:
    """Build the block structure of a (validated) skeleton tree fitted to an implicit surface.

    terminal_planes: optional {terminal point id: (centre (3,), outward normal (3,))}: the cap
    plane of that terminal (e.g. an open rim's plane); default: the plane through the terminal
    point perpendicular to its end segment.
    Side branches attached by a flare (options.attach) whose blocks come out folded fall back to
    the half-tube junction (the structure is built again without them)."""
    opt = options or BlockOptions()
    opt.check()
    exclude: set = set()
    for _ in range(4 if opt.attach > 0 else 1):
        try:
            result = _build_blocks(skeleton, surface, opt, terminal_planes, frozenset(exclude))
        except MeshingError:
            if opt.attach <= 0:
                raise
            break  # an attachment could not be laid out: none at all
        if isinstance(result, BlockStructure):
            return _warn_folds(_push_folded_junctions(skeleton, surface, opt, terminal_planes, frozenset(exclude),
                                                      result))
        exclude |= result
    return _warn_folds(_build_blocks(skeleton, surface, replace(opt, attach=0.0), terminal_planes, frozenset()))


def _warn_folds(blocks: BlockStructure) -> BlockStructure:
    """Warn of blocks with a non-positive corner Jacobian (the mesh check downstream decides)."""
    J = corner_jacobians(blocks.vertices, blocks.hexes)
    bad = np.flatnonzero(np.any(J <= 0, axis=1))
    if len(bad):
        V, H = blocks.vertices, blocks.hexes
        warnings.warn(f"{len(bad)} block(s) with a non-positive corner Jacobian (first: block {int(bad[0])} "
                      f"near {np.round(V[H[bad[0]]].mean(axis=0), 3).tolist()})", stacklevel=3)
    return blocks


PUSH_STEP = 0.25  # branch radii: a folded junction's first sections move this much further out per round
PUSH_ROUNDS = 3
PUSH_MAX_BLOCKS = 20_000  # larger structures are not rebuilt for it (a rebuild per round): their
# few folded junctions are left to the variants and the untangling


def _folded_junctions(blocks: BlockStructure) -> tuple[np.ndarray, int]:
    """(ids j of junctions with a block folded at a corner, number of folded blocks in all)."""
    folded = corner_jacobians(blocks.vertices, blocks.hexes).min(axis=1) <= 0
    nj = len(blocks.junction_centres)
    jb = -blocks.block_branch[folded].astype(np.int64) - 1
    return np.unique(jb[(jb >= 0) & (jb < nj)]), int(folded.sum())


def _push_folded_junctions(skeleton, surface, opt: BlockOptions, terminal_planes, exclude: frozenset,
                           blocks: BlockStructure) -> BlockStructure:
    """Where a junction's blocks fold at a corner (its branches' first sections too close to it
    for the half-tubes between them, e.g. behind the carina), build again with those sections
    further out (BlockOptions.push_out, PUSH_STEP radii per round, at most PUSH_ROUNDS); a
    rebuild is kept only while it has fewer folded blocks."""
    if blocks.n_blocks > PUSH_MAX_BLOCKS:
        return blocks
    push = {tuple(p[:3]): p[3] for p in np.asarray(opt.push_out, dtype=float).reshape(-1, 4)}
    js, n_folded = _folded_junctions(blocks)
    for _ in range(PUSH_ROUNDS):
        if not js.size:
            break
        for j in js:
            key = tuple(float(c) for c in blocks.junction_centres[j])
            push[key] = push.get(key, 0.0) + PUSH_STEP
        trial = replace(opt, push_out=tuple((*k, a) for k, a in push.items()))
        try:
            with warnings.catch_warnings():  # the same as the first build's, or about what is not kept
                warnings.simplefilter("ignore")
                again = _build_blocks(skeleton, surface, trial, terminal_planes, exclude)
        except MeshingError:
            break
        if not isinstance(again, BlockStructure):
            break
        js_again, n_again = _folded_junctions(again)
        if n_again >= n_folded:
            break
        blocks, js, n_folded = again, js_again, n_again
    return blocks


def _build_blocks(skeleton: Skeleton, surface, opt: BlockOptions, terminal_planes, exclude: frozenset):
    """build_blocks' body; returns the set of side-branch junctions to leave out instead of a
    structure when their attachment blocks fold."""
    sk = skeleton
    paths = branch_paths(sk)
    plan = SB.plan_attachments(sk, paths, surface, opt, exclude) if opt.attach > 0 else None
    if plan is not None:
        paths = plan.paths
    P, R, deg, paths, hubs = _hubs(SB.DegreeView(sk, plan.degree) if plan else sk, paths, opt)
    P, R, deg = _advance_sharp_junctions(P, R, deg, paths, hubs, surface, opt)
    P, R, deg = _offset_side_junctions(P, R, deg, paths, hubs, opt)
    radii = [branch_radii(R, p, deg) for p in paths]
    for hub in hubs:  # inside a merged cluster a branch keeps the radius it leaves the cluster with
        for slot, (b, end) in hub["branch_end"].items():
            pre = hub["prefix"].get(slot, 0.0)
            if pre <= 0:
                continue
            pts = P[paths[b]] if end == 0 else P[paths[b]][::-1]
            s_ = arclength(pts)
            k = int(np.searchsorted(s_, pre * (1 + 1e-9)))
            if k < len(s_):
                r = radii[b] if end == 0 else radii[b][::-1]
                r[:k] = r[k]
    atts = SB.locate(plan, P, paths) if plan is not None else []
    SB.keep_side_radii(atts, radii)
    lines = [Polyline(P[p], r) for p, r in zip(paths, radii)]
    for hub in hubs:  # a merged cluster's branches start inside it: no section before they leave it
        for slot, (b, end) in hub["branch_end"].items():
            hub.setdefault("inside", {})[slot] = hub["prefix"].get(slot, 0.0)

    # --- junction frames: reference direction d and the angular order of the branches around it
    jinfo = []
    for hub in hubs:
        hub.update(_hub_frame(P, R, paths, hub))
        jinfo.append(hub)

    # --- clearance: distance from each junction to its branches' first sections
    clear = _junction_clearances(surface, lines, paths, jinfo, deg, opt)
    _apply_push_out(clear, opt.push_out, jinfo, lines, paths, deg, R)
    chain_atts = SB.flare_clearances(atts, clear)
    shared = _shared_positions(surface, lines, clear, opt)

    # --- sections along every branch
    sec_pos, sec_nrm, sec_rad, sec_branch = [], [], [], []
    branch_secs = []
    end_section = {}  # (branch, end) -> global section id
    for b, (path, pl) in enumerate(zip(paths, lines)):
        d0 = clear.get((b, 0))
        d1 = clear.get((b, 1))
        s_list, n_list = _place_sections(pl, d0, d1, opt, shared.get(b))
        local = {}
        if b in chain_atts:
            s_list, n_list, local = SB.insert_sections(pl, path, P, s_list, n_list, chain_atts[b], opt)
        pos, rad, _ = pl.at(np.asarray(s_list))
        base = len(sec_pos)
        for a in chain_atts.get(b, ()):
            a.local = local[a.X]
            a.secs = base + np.asarray(local[a.X])
        sec_pos.extend(pos)
        sec_rad.extend(rad)
        sec_nrm.extend(n_list)
        sec_branch.extend([b] * len(s_list))
        ids = np.arange(base, base + len(s_list))
        branch_secs.append((ids, np.asarray(s_list)))
        end_section[(b, 0)] = int(ids[0])
        end_section[(b, 1)] = int(ids[-1])
    sec_pos = np.asarray(sec_pos)
    sec_nrm = np.asarray(sec_nrm)
    sec_rad = np.asarray(sec_rad)
    SB.tilt_first_sections(atts, branch_secs, end_section, sec_pos, sec_nrm, sec_rad)
    on_cap = np.zeros((len(sec_pos), 3))  # inward unit normal of sections lying on a cap, else 0
    for (b, end), sid in end_section.items():
        pt = int(paths[b][0] if end == 0 else paths[b][-1])
        if deg[pt] == 1 and terminal_planes and pt in terminal_planes:
            c, n_out = (np.asarray(v, dtype=float) for v in terminal_planes[pt])
            n_out = n_out / np.linalg.norm(n_out)
            sec_pos[sid] = c
            sec_nrm[sid] = n_out if end == 1 else -n_out
            on_cap[sid] = -n_out
    ns = len(sec_pos)

    # --- required axes at junction ends: d projected into the section plane
    required: dict[tuple[int, int], np.ndarray] = {}
    for info in jinfo:
        for slot, (b, end) in info["branch_end"].items():
            n = sec_nrm[end_section[(b, end)]]
            e = info["d"] - (info["d"] @ n) * n
            required[(b, end)] = e / np.linalg.norm(e)

    # --- frames along branches
    SB.side_axes(atts, required, end_section, sec_pos, sec_nrm)
    sec_e1 = np.zeros((ns, 3))
    for b, (ids, s) in enumerate(branch_secs):
        if b in chain_atts:
            sec_e1[ids] = SB.chain_frames(sec_pos[ids], sec_nrm[ids], s, required.get((b, 0)),
                                          required.get((b, 1)), SB.fixed_axes(chain_atts[b], sec_nrm),
                                          _branch_frames)
        else:
            sec_e1[ids] = _branch_frames(sec_pos[ids], sec_nrm[ids], s, required.get((b, 0)), required.get((b, 1)))
    sec_e2 = np.cross(sec_nrm, sec_e1)

    # --- section vertices
    dirs = plane_dirs(sec_e1, sec_e2, T.WALL_ANGLES)
    SB.aim_opening_nodes(atts, dirs)
    walls = wall_points(surface, sec_pos, dirs, sec_rad, sec_nrm, on_cap)
    sec_v = np.empty((ns, T.N_SECTION, 3))
    sec_v[:, 9:] = walls
    sec_v[:, T.inner_id(0, 0)] = sec_pos
    SB.place_virtual_walls(atts, sec_v, sec_pos)
    for k in range(9):
        if k == T.inner_id(0, 0):
            continue
        wid, f = int(T.INNER_RAY[k, 0]), T.INNER_RAY[k, 1]
        sec_v[:, k] = sec_pos + f * (sec_v[:, wid] - sec_pos)
    if atts:  # the opening's rim nodes k-1, k+1 at +-alpha from k on the three sections
        SB.set_rims(surface, atts, sec_v, sec_pos, sec_e1, sec_e2, sec_rad, sec_nrm)
    vertices = [sec_v.reshape(-1, 3)]
    scale = [np.repeat(sec_rad, T.N_SECTION)]
    sec_vid = np.arange(ns * T.N_SECTION).reshape(ns, T.N_SECTION)
    nv = ns * T.N_SECTION

    # --- branch blocks
    hexes, hbranch = [], []
    offset, n_h = {}, 0
    for b, (ids, _) in enumerate(branch_secs):
        if len(ids) < 2:
            continue
        offset[b] = n_h
        n_h += 12 * (len(ids) - 1)
        a, c = sec_vid[ids[:-1]], sec_vid[ids[1:]]
        h = np.concatenate([a[:, T.SECTION_QUADS], c[:, T.SECTION_QUADS]], axis=2).reshape(-1, 8)
        hexes.append(h)
        hbranch.append(np.full(len(h), b))

    # --- junction blocks
    # built side by side, each numbering its new vertices from `first` (it refers to no other
    # junction's): renumbered after the ones before it
    first = nv
    def layers(info) -> int:
        near = within_reach(opt.four_layers_near, info["X"], [R[info["point"]]])
        return 4 if near.any() else opt.junction_layers

    built = _batched_rays(surface, [
        _junction_blocks(surface, info, end_section, sec_v, sec_vid, sec_nrm, sec_e1, sec_e2, sec_rad, R,
                         first, layers=layers(info)) for info in jinfo])
    for jn, (info, (jv, jh)) in enumerate(zip(jinfo, built)):
        jh = np.where(jh >= first, jh + (nv - first), jh)
        vertices.append(jv)
        scale.append(np.full(len(jv), float(R[info["point"]])))
        nv += len(jv)
        hexes.append(jh)
        hbranch.append(np.full(len(jh), -(jn + 1)))

    # --- side-branch attachments: pillowed opening + flare (replacing 4 of the chain's ring blocks)
    removed = []
    for i, a in enumerate(atts):
        b, end = a.side
        out_n = sec_nrm[end_section[a.side]] * (1.0 if end == 0 else -1.0)
        av, ah, centre = SB.attachment_blocks(surface, a, sec_v, sec_vid, sec_pos, sec_e1, sec_e2,
                                              end_section[a.side], out_n, nv)
        vertices[0][sec_vid[a.secs[1], 9 + a.m_k]] = centre
        vertices.append(av)
        scale.append(np.full(len(av), float(a.r_p)))
        nv += len(av)
        hexes.append(ah)
        hbranch.append(np.full(len(ah), -(len(jinfo) + 1 + i)))
        removed.append(SB.removed_rows(a, a.local, offset[a.chain]))

    V = np.concatenate(vertices)
    H = np.concatenate(hexes).astype(np.int64)
    hb = np.concatenate(hbranch).astype(np.int32)
    if removed:
        keep = np.ones(len(H), dtype=bool)
        keep[np.concatenate(removed)] = False
        H, hb = H[keep], hb[keep]
    bad = SB.folded(atts, V, H, hb, len(jinfo) + 1)
    if bad:  # folded attachment blocks: build again without those side branches
        return bad
    H = _orient(V, H)

    # --- caps
    terms = np.flatnonzero(deg == 1)
    cap_sections = []
    for b, path in enumerate(paths):
        for end in (0, 1):
            pt = path[0] if end == 0 else path[-1]
            if deg[pt] == 1:
                cap_sections.append((int(pt), end_section[(b, end)], end))
    cap_sections.sort()
    names = _cap_names(sk, [c[0] for c in cap_sections], opt.inlet)
    cap_centre = np.array([sec_pos[s] for _, s, _ in cap_sections]).reshape(-1, 3)
    cap_normal = np.array([sec_nrm[s] * (1.0 if end == 1 else -1.0) for _, s, end in cap_sections])
    cap_radius = np.array([sec_rad[s] for _, s, _ in cap_sections])
    vertex_cap = np.full(len(V), -1, dtype=np.int64)
    for k, (_, s, _) in enumerate(cap_sections):
        vertex_cap[sec_vid[s]] = k
    face_tags = tag_faces(H, vertex_cap)
    assert len(terms) == len(cap_sections)
    return BlockStructure(vertices=V, hexes=H, face_tags=face_tags, vertex_scale=np.concatenate(scale),
                          block_branch=hb, cap_centre=cap_centre, cap_normal=cap_normal,
                          cap_radius=cap_radius, cap_names=names,
                          junction_centres=np.array([info["X"] for info in jinfo]).reshape(-1, 3),
                          push_out=tuple(tuple(float(v) for v in p) for p in opt.push_out))


def _reach_limit(lines, paths, deg, b: int, end: int) -> float:
    """Farthest a junction's first section goes along branch b from its end `end` (0 or 1):
    half the branch where its other end is a junction too (that one needs the other half), else
    0.9 of it."""
    other = paths[b][-1] if end == 0 else paths[b][0]
    return (0.5 if deg[other] >= 3 else 0.9) * lines[b].length


def _apply_push_out(clear: dict, push_out, jinfo, lines, paths, deg, R) -> None:
    """BlockOptions.push_out: move the first sections of the junctions named there further out,
    in place (clear: (branch, end) -> distance), no further than _junction_clearances' limit."""
    push = np.asarray(push_out, dtype=float).reshape(-1, 4)
    if not len(push):
        return
    for info in jinfo:
        dist = np.linalg.norm(push[:, :3] - info["X"], axis=1)
        k = int(np.argmin(dist))
        if dist[k] > 0.5 * float(R[info["point"]]) or push[k, 3] <= 0:
            continue
        for b, end in info["branch_end"].values():
            if (b, end) not in clear:
                continue
            pl = lines[b]
            r = float(pl.r[0] if end == 0 else pl.r[-1])
            tmax = _reach_limit(lines, paths, deg, b, end)
            clear[(b, end)] = min(clear[(b, end)] + push[k, 3] * r, max(tmax, clear[(b, end)]))


def _cap_names(sk: Skeleton, term_points: list[int], inlet: int | None) -> list[str]:
    named = {int(k): v for k, v in sk.names.items()}
    if inlet is None:
        inlet = next((k for k, v in named.items() if v == "inlet"), None)
    if inlet is None:
        inlet = max(term_points, key=lambda p: (sk.radii[p], -p))
    if inlet not in term_points:
        raise OptionError(f"inlet point {inlet} is not a terminal of the skeleton (terminals: {term_points})")
    names, k = [], 0
    for p in term_points:
        if p == inlet:
            names.append("inlet")
        else:
            k += 1
            names.append(named.get(p, f"outlet_{k}"))
    return names


def _shared_positions(surface, lines, clear, opt) -> dict:
    """For a branch between two junctions too close for a section each: the arc length, in the
    middle half of the branch, where its one shared cross-section is roundest (the smallest worst
    wall-ray deviation from the radius: the least of the side openings in it)."""
    out = {}
    for b, pl in enumerate(lines):
        d0, d1 = clear.get((b, 0)), clear.get((b, 1))
        if d0 is None or d1 is None:
            continue
        gap = opt.min_gap * 0.5 * (pl.r[0] + pl.r[-1])
        if d0 + d1 + gap <= pl.length:
            continue
        ts = np.linspace(0.25, 0.75, 11) * pl.length
        pos, rad, tan = pl.at(ts)
        e1 = np.array([any_perpendicular(n) for n in tan])
        bad = roundness(section_rays(surface, pos, e1, np.cross(tan, e1), rad, 8), rad, miss=2.5)
        # prefer the proportional split among near-equal candidates
        prop = pl.length * d0 / (d0 + d1)
        score = bad + 0.05 * np.abs(ts - prop) / pl.length
        out[b] = float(ts[int(np.argmin(score))])
    return out


def _place_sections(pl: Polyline, d0: float | None, d1: float | None, opt: BlockOptions,
                    shared_s: float | None = None):
    """Arc-length positions and plane normals of a branch's sections.

    d0, d1: distance of the junction's first section from the start / end (None: terminal end).
    """
    L = pl.length
    s_list: list[float] = []
    n_list: list[np.ndarray] = []
    # candidates: interior skeleton points (bisecting planes) and subdivisions of long segments
    cand_s, cand_n = [], []
    for j in range(1, len(pl.p) - 1):
        n = pl.dir[j - 1] + pl.dir[j]
        cand_s.append(pl.s[j])
        cand_n.append(n / np.linalg.norm(n))
    for j, seg_len in enumerate(pl.len):
        r_mean = 0.5 * (pl.r[j] + pl.r[j + 1])
        m = int(np.ceil(seg_len / (opt.spacing * r_mean) - 1e-9))
        for q in range(1, m):
            cand_s.append(pl.s[j] + q * seg_len / m)
            cand_n.append(pl.dir[j])
    order = np.argsort(cand_s)
    cand_s = [cand_s[i] for i in order]
    cand_n = [cand_n[i] for i in order]
    _, r_at, _ = pl.at(np.asarray(cand_s)) if cand_s else (None, np.zeros(0), None)

    lo = d0 if d0 is not None else 0.0
    hi = L - d1 if d1 is not None else L
    r0 = float(pl.r[0])
    r1 = float(pl.r[-1])
    gap0 = opt.min_gap * r0
    gap1 = opt.min_gap * r1
    if d0 is not None and d1 is not None and lo + 0.5 * (gap0 + gap1) > hi:
        # two junctions closer than their clearances: one shared section
        s = shared_s if shared_s is not None else L * d0 / (d0 + d1)
        return [s], [pl.at(np.array([s]))[2][0]]
    if d0 is not None and d1 is None and hi - lo < gap1:
        lo = L  # the terminal section is the junction's first section
    if d1 is not None and d0 is None and hi - lo < gap0:
        hi = 0.0
    if d0 is None:
        s_list.append(0.0)
        n_list.append(pl.dir[0])
    elif lo < L:
        s_list.append(lo)
        n_list.append(pl.at(np.array([lo]))[2][0])
    for s, n, r in zip(cand_s, cand_n, r_at):
        g = opt.min_gap * r
        if s > (s_list[-1] if s_list else -np.inf) + g and s < (hi if d1 is not None else L) - g:
            s_list.append(s)
            n_list.append(n)
    if d1 is None:
        if not s_list or L - s_list[-1] > 1e-9 * L:
            s_list.append(L)
            n_list.append(pl.dir[-1])
    elif hi > 0.0:
        s_list.append(hi)
        n_list.append(pl.at(np.array([hi]))[2][0])
    return _untilted(pl, s_list, n_list, d0 is not None, d1 is not None)


def _untilted(pl: Polyline, s_list: list, n_list: list, junction0: bool, junction1: bool):
    """Drop sections that would cut through their neighbour inside the vessel: consecutive
    section planes (centres c_a, c_b, unit normals n_a, n_b at angle theta) are apart enough when
    (c_b - c_a) . n >= 1.25 r sin(theta) for both normals (r the larger radius). An interior
    section goes first; a junction's first section too close to the terminal section is replaced
    by the terminal section itself (it becomes the junction's first section)."""
    while len(s_list) >= 2:
        pos, rad, _ = pl.at(np.asarray(s_list))
        N = np.asarray(n_list)
        gap = np.diff(pos, axis=0)
        sin = np.linalg.norm(np.cross(N[:-1], N[1:]), axis=1)
        need = 1.25 * np.maximum(rad[:-1], rad[1:]) * sin
        ok = (np.einsum("ij,ij->i", gap, N[:-1]) >= need) & (np.einsum("ij,ij->i", gap, N[1:]) >= need)
        if ok.all():
            break
        i = int(np.flatnonzero(~ok)[0])
        fixed = {0: True, len(s_list) - 1: True}
        drop = i + 1 if (i + 1) not in fixed else (i if i not in fixed else None)
        if drop is None:
            if junction0 and not junction1 and len(s_list) == 2:
                return s_list[1:], n_list[1:]
            if junction1 and not junction0 and len(s_list) == 2:
                return s_list[:1], n_list[:1]
            break
        del s_list[drop], n_list[drop]
    return s_list, n_list


def _branch_frames(pos, nrm, s, a0, a1) -> np.ndarray:
    """Reference directions e1 (k, 3) along a branch's sections; a0 / a1 the required axes at the
    start / end (None where free). The template's 90-deg symmetry absorbs most of the mismatch; the
    rest is spread linearly in arc length."""
    k = len(pos)
    if k == 1:
        if a0 is not None and a1 is not None:
            phi = reduce_quarter(signed_angle(a0, a1, nrm[0]))
            return rotate_about(a0[None], nrm[:1], np.array([0.5 * phi]))
        a = a0 if a0 is not None else (a1 if a1 is not None else any_perpendicular(nrm[0]))
        return a[None]
    if a0 is None and a1 is not None:
        return _branch_frames(pos[::-1], nrm[::-1], s[-1] - s[::-1], a1, None)[::-1]
    r0 = a0 if a0 is not None else any_perpendicular(nrm[0])
    e1 = rotation_minimising(pos, nrm, r0)
    if a1 is not None:
        phi = reduce_quarter(signed_angle(e1[-1], a1, nrm[-1]))
        frac = (s - s[0]) / max(s[-1] - s[0], 1e-300)
        e1 = rotate_about(e1, nrm, phi * frac)
    return e1


CLEAN_RAYS = 16  # rays of the clean-section test
CLEAN_ROUND = 8  # candidate sections per branch end tested in one round (the first clean one ends the search)


def _junction_clearances(surface, lines, paths, jinfo, deg, opt):
    """Distance from each junction along each of its branches to the branch's first section."""
    out = {}
    queries = []  # (key, pl, reversed, t candidates)
    def exit_of(info, slot):
        # where the branch leaves its hub (after the part inside a merged cluster): position,
        # radius, and its direction over the next radius (where its first section can stand)
        b, end = info["branch_end"][slot]
        pl = lines[b]
        inside = info.get("inside", {}).get(slot, 0.0)
        t = np.array([inside, inside + float(pl.r[1] if end == 0 else pl.r[-2])])
        pos, rad, _ = pl.at(t if end == 0 else pl.length - t)
        r = float(rad[0]) if inside > 0 else float(pl.r[1] if end == 0 else pl.r[-2])
        d = pos[1] - pos[0]
        return pos[0], r, d / max(np.linalg.norm(d), 1e-300)

    for info in jinfo:
        exits = {slot: exit_of(info, slot) for slot in info["branch_end"]}
        u = {slot: e[2] for slot, e in exits.items()}
        for slot, (b, end) in info["branch_end"].items():
            pl = lines[b]
            x_i, r_i, _ = exits[slot]
            geo = 0.0
            for other, (b2, end2) in info["branch_end"].items():
                if other == slot:
                    continue
                x_j, r_j, _ = exits[other]
                if np.linalg.norm(x_i - x_j) > r_i + r_j:
                    continue  # they leave a merged hub at separate places: no common apex
                cos = float(np.clip(u[slot] @ u[other], -1, 1))
                sin = max(np.sqrt(1 - cos * cos), 0.05)
                g = (r_j + r_i * cos) / sin
                # branches leaving backwards: j is a half-tube from X, cleared within about r_j
                geo = max(geo, min(g, r_j) if cos < 0 else g)
            if slot in info.get("side_slots", ()):  # centred inside the parent, near its wall
                geo = (opt.side_depth + 0.5) * r_i
            tmax = _reach_limit(lines, paths, deg, b, end)
            inside = info.get("inside", {}).get(slot, 0.0)
            if inside > 0:
                tmax = max(tmax, min(0.9 * pl.length, inside + 3 * r_i))
            t0 = min(max(0.5 * r_i + inside, geo), tmax)
            step = max(0.15 * r_i, (tmax - t0) / 60.0)
            ts = np.unique(np.clip(t0 + step * np.arange(61), None, tmax))
            queries.append(((b, end), pl, end == 1, ts, r_i, tmax, info["d"]))
    if not queries:
        return out
    cen, nrm, rad, owner, col, ref = [], [], [], [], [], []
    for q, (key, pl, rev, ts, r_i, tmax, d) in enumerate(queries):
        tt = pl.length - ts if rev else ts
        pos, rr, tan = pl.at(tt)
        cen.append(pos)
        nrm.append(tan)
        rad.append(rr)
        owner.append(np.full(len(ts), q))
        col.append(np.arange(len(ts)))
        ref.append(np.repeat(d[None], len(ts), axis=0))
    cen, nrm, rad, owner, col, ref = map(np.concatenate, (cen, nrm, rad, owner, col, ref))
    # CLEAN_RAYS rays from the junction's line d (in the section plane): the test is blind to the
    # skeleton's orientation. Ray lengths are compared with their own median, not the skeleton
    # radius (the inscribed one), so that an oval lumen is clean while two merging ones are not
    e1 = ref - np.einsum("ij,ij->i", ref, nrm)[:, None] * nrm
    norm = np.linalg.norm(e1, axis=1)
    flat = norm < 1e-6
    e1[flat] = np.array([any_perpendicular(n) for n in nrm[flat]]).reshape(-1, 3)
    e1[~flat] /= norm[~flat, None]
    e2 = np.cross(nrm, e1)
    limit = np.log(opt.clean_ratio)
    # candidates are tested outwards in rounds of CLEAN_ROUND per branch end, all ends in one
    # batch; an end stops at its first clean candidate (most do in the first round). Untested
    # candidates keep nan: only an end with no clean candidate needs them all (its best is kept)
    bad = np.full(len(cen), np.nan)
    todo = np.ones(len(queries), dtype=bool)
    for lo in range(0, int(col.max()) + 1, CLEAN_ROUND):
        sel = np.flatnonzero(todo[owner] & (col >= lo) & (col < lo + CLEAN_ROUND))
        if not len(sel):
            break
        t = section_rays(surface, cen[sel], e1[sel], e2[sel], rad[sel], CLEAN_RAYS)
        med = np.median(t, axis=1)
        b = roundness(t, np.where(np.isfinite(med), med, 1.0))
        b[~np.isfinite(med)] = np.inf
        bad[sel] = b
        todo[np.unique(owner[sel][b <= limit])] = False
    for q, (key, pl, rev, ts, r_i, tmax, _) in enumerate(queries):
        bq = bad[owner == q]
        ok = np.flatnonzero(bq <= limit)  # nan (untested, beyond the first clean) compares False
        t_clean = ts[ok[0]] if len(ok) else ts[int(np.argmin(bq))]
        if not len(ok):
            warnings.warn(f"junction near {np.round(pl.p[0] if not rev else pl.p[-1], 3).tolist()}: no clean "
                          f"cross-section found along a branch within {tmax:.3g}; mesh quality may suffer",
                          stacklevel=3)
        out[key] = float(min(t_clean + opt.margin * r_i, tmax))
    _separate_footprints(out, lines, paths, jinfo, deg, opt, surface)
    return out


def _separate_footprints(D, lines, paths, jinfo, deg, opt, surface=None, kappa: float = 0.85,
                         max_iter: int = 80, min_share: float = 0.5, directed: bool = True):
    """Push first sections out along their branches until every half-tube of every junction can be
    laid out without folding. Seen along the reference line (projection onto the plane normal to d),
    the half-tube between consecutive branches i, j is two quads (M, C_i, A_i, W) and (M, W, A_j, C_j):
    M the junction centre, C the section centres, A the apexes of the facing half-sections and W the
    middle section's wall point, on the wall along the bisector of the apexes. Both quads must be
    convex, and the half-sections' angular footprints atan(r_i / |C_i - M|) must fit in kappa x sector.
    Where the footprints overlap only because the other branch is wide and cannot move further
    (capped), a branch whose footprint is below min_share x the other's is not pushed: its stem would
    grow long (the long stems' blocks fold inside) while its share of the sector hardly changes.
    directed: where only one quad of a half-tube is not convex, its own branch is pushed (before
    the other, only if that one cannot move); else (False) the branch of the wider footprint first."""
    def tmax_of(b, end):
        return _reach_limit(lines, paths, deg, b, end)

    def effective(b, end):
        pl = lines[b]
        other = (b, 1 - end)
        if other in D:
            da, db = D[(b, end)], D[other]
            gap = opt.min_gap * 0.5 * (pl.r[0] + pl.r[-1])
            if da + db + gap > pl.length:
                return pl.length * da / (da + db)
        return D[(b, end)]

    def section(b, end):
        pl = lines[b]
        t = effective(b, end)
        c, r, tan = pl.at(np.array([t if end == 0 else pl.length - t]))
        return c[0], float(r[0]), tan[0] * (1.0 if end == 0 else -1.0)

    def cross2(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def convex(q):
        z = [cross2(q[k], q[(k + 1) % 4], q[(k + 2) % 4]) for k in range(4)]
        return min(z) > 0

    def grow(ends, weight, overlap=False, which=(True, True)):
        capped = [D[e] >= tmax_of(*e) * (1 - 1e-9) for e in ends]
        for idx in np.argsort(weight)[::-1]:
            if not which[idx]:
                continue
            b, end = ends[idx]
            cap = tmax_of(b, end)
            if overlap and capped[1 - idx] and weight[idx] < min_share * weight[1 - idx]:
                # the footprints overlap because the other (capped) branch is wide here: pushing
                # this thin one far out hardly shrinks its share and only makes a long stem
                continue
            if D[(b, end)] < cap * (1 - 1e-9):
                r = float(lines[b].r[0] if end == 0 else lines[b].r[-1])
                D[(b, end)] = min(cap, 1.08 * D[(b, end)] + 0.05 * r)
                return True
        return False

    for _ in range(max_iter):
        changed = False
        pairs = []
        for info in jinfo:
            order = [int(s) for s in info["order"]]
            X, d = info["X"], info["d"]
            b1 = np.cross(d, any_perpendicular(d))
            b0 = np.cross(b1, d)
            for k in range(len(order)):
                si, sj = order[k], order[(k + 1) % len(order)]
                ends = [info["branch_end"][si], info["branch_end"][sj]]
                secs = [section(b, e) for b, e in ends]
                pairs.append((info, X, d, b0, b1, si, sj, ends, secs))
        if not pairs:
            return
        # apex rays: from each section centre, in-plane, towards the neighbouring branch
        o, dirs, tm = [], [], []
        for info, X, d, b0, b1, si, sj, ends, secs in pairs:
            for (c, r, n_out), sign in zip(secs, (1.0, -1.0)):
                ed = d - (d @ n_out) * n_out
                ed /= np.linalg.norm(ed)
                o.append(c)
                dirs.append(sign * np.cross(ed, n_out))
                tm.append(2.5 * r)
        t, hit = rays(surface, np.array(o), np.array(dirs), np.array(tm))
        r_ = np.array(tm) / 2.5
        t = np.where(hit & (t > RAY_WINDOW[0] * r_) & (t < RAY_WINDOW[1] * r_), t, r_)
        apex = np.array(o) + t[:, None] * np.array(dirs)
        # middle rays along the bisector of the apexes
        mo, md, mt = [], [], []
        for p_i, (info, X, d, b0, b1, si, sj, ends, secs) in enumerate(pairs):
            ai = np.arctan2((apex[2 * p_i] - X) @ b1, (apex[2 * p_i] - X) @ b0)
            aj = np.arctan2((apex[2 * p_i + 1] - X) @ b1, (apex[2 * p_i + 1] - X) @ b0)
            phi = ai + 0.5 * ((aj - ai) % (2 * np.pi))
            mo.append(X)
            md.append(np.cos(phi) * b0 + np.sin(phi) * b1)
            mt.append(3.0 * max(np.linalg.norm(secs[0][0] - X), np.linalg.norm(secs[1][0] - X)) + 3 * secs[0][1])
        tw, hw = rays(surface, np.array(mo), np.array(md), np.array(mt))
        for p_i, (info, X, d, b0, b1, si, sj, ends, secs) in enumerate(pairs):
            sector = (info["ang"][sj] - info["ang"][si]) % (2 * np.pi)
            foot = [np.arctan2(r, np.linalg.norm(c - X)) for c, r, _ in secs]

            def pr(x):
                v = x - X
                return np.array([v @ b0, v @ b1])

            # the sector is the angle between the two fins (centre to section centres); for a
            # centre off the parent's axis the half-sections' spans are their real ones (centre to apex)
            vi, vj = pr(secs[0][0]) - pr(X), pr(secs[1][0]) - pr(X)
            sector = (np.arctan2(vj[1], vj[0]) - np.arctan2(vi[1], vi[0])) % (2 * np.pi)
            if "side_slots" in info:
                foot = []
                for v_, a_ in ((vi, apex[2 * p_i]), (vj, apex[2 * p_i + 1])):
                    va = pr(a_) - pr(X)
                    foot.append(abs(np.arctan2(v_[0] * va[1] - v_[1] * va[0], v_ @ va)))
            ok = foot[0] + foot[1] <= kappa * sector if kappa > 0 else True
            overlap = not ok
            which = (True, True)
            if ok and hw[p_i]:
                W = X + tw[p_i] * np.asarray(md[p_i])
                qi = [pr(X), pr(secs[0][0]), pr(apex[2 * p_i]), pr(W)]
                qj = [pr(X), pr(W), pr(apex[2 * p_i + 1]), pr(secs[1][0])]
                concave = (not convex(qi), not convex(qj))
                ok = not any(concave)
                which = concave if directed else (True, True)
            # a non-convex quad is made convex by moving its own branch's section out; pushing the
            # other (wider) branch first only grows a long half-tube (its wall edges leave the vessel)
            if not ok and (grow(ends, foot, overlap, which) or (not all(which) and grow(ends, foot, overlap))):
                changed = True
        if not changed:
            break


def _batched_rays(surface, steps: list) -> list:
    """Run generators that yield wall-ray requests (origins (k, 3), dirs (k, 3), t_max (k,)) and
    receive (t, hit), one `rays` call per round for all of them (a call per junction and ray
    costs more than the rays); returns each generator's return value."""
    out = [None] * len(steps)
    pending = {}

    def advance(i, value):
        try:
            pending[i] = steps[i].send(value)
        except StopIteration as stop:
            out[i] = stop.value

    for i in range(len(steps)):
        advance(i, None)
    while pending:
        keys = sorted(pending)
        reqs = [pending.pop(i) for i in keys]
        t, hit = rays(surface, *(np.concatenate([r[j] for r in reqs]) for j in range(3)))
        ends = np.cumsum([len(r[0]) for r in reqs])
        for i, a, b in zip(keys, np.r_[0, ends[:-1]], ends):
            advance(i, (t[a:b], hit[a:b]))
    return out


def _junction_blocks(surface, info, end_section, sec_v, sec_vid, sec_nrm, sec_e1, sec_e2, sec_rad, R, v0,
                     layers: int = 2):
    """Vertices (new) and hexes of one junction: 12 (layers=2) or 24 (layers=4) per branch.

    A generator (driven by _batched_rays): each wall ray it needs is yielded as (origins, dirs,
    t_max) and answered with (t, hit)."""
    d = info["d"]
    Xp = info["X"]
    slots = [int(s) for s in info["order"]]  # ccw around d
    secs = [end_section[info["branch_end"][s]] for s in slots]
    outward = []
    for s, sec in zip(slots, secs):
        b, end = info["branch_end"][s]
        outward.append(sec_nrm[sec] * (1.0 if end == 0 else -1.0))
    rmax = float(max(sec_rad[s] for s in secs))
    reach = float(max(np.linalg.norm(sec_v[s, 4] - Xp) for s in secs)) + 2 * rmax
    # reference segment from wall to wall along d
    t, hit = yield np.array([Xp, Xp]), np.array([d, -d]), np.array([reach, reach])
    if not hit.all():
        raise MeshingError(f"bifurcation at {np.round(Xp, 3).tolist()}: the reference line does not reach the wall")
    top, bot = Xp + t[0] * d, Xp - t[1] * d
    M = 0.5 * (top + bot)
    ref = np.array([bot, M + T.F_MID * (bot - M), M, M + T.F_MID * (top - M), top])
    # half-sections of each branch's first section
    grid = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
    halves = {}
    for k, (sec, n_out) in enumerate(zip(secs, outward)):
        e1, e2 = sec_e1[sec], sec_e2[sec]
        ed = d - (d @ sec_nrm[sec]) * sec_nrm[sec]
        ed /= np.linalg.norm(ed)
        cand = grid @ np.array([e1, e2])
        gx = grid[int(np.argmax(cand @ ed))]
        gy = np.array([-gx[1], gx[0]])
        y_ccw = np.cross(ed, n_out)
        if (gy[0] * e1 + gy[1] * e2) @ y_ccw < 0:
            gy = -gy
        halves[(k, +1)] = sec_vid[sec][T.half_ids(gx, gy)]    # facing the next branch (ccw)
        halves[(k, -1)] = sec_vid[sec][T.half_ids(gx, -gy)]   # facing the previous branch
    # middle half-sections between consecutive branches
    new_v = [ref]
    ref_ids = v0 + np.arange(5)
    nxt = v0 + 5
    H = []
    b1 = np.cross(d, any_perpendicular(d))
    b0 = np.cross(b1, d)

    def ang(v):
        v = v - (v @ d) * d
        return float(np.arctan2(v @ b1, v @ b0))

    nh = len(slots)
    mids_ids = []
    for k in range(nh):
        kn = (k + 1) % nh
        hi = halves[(k, +1)]
        hj = halves[(kn, -1)]
        allv = sec_v.reshape(-1, 3)
        a_i = ang(allv[hi[T.W2]] - M)
        a_j = ang(allv[hj[T.W2]] - M)
        delta = (a_j - a_i) % (2 * np.pi)
        sector = (info["ang"][slots[kn]] - info["ang"][slots[k]]) % (2 * np.pi)
        if delta > sector + 0.5 * (2 * np.pi - sector):
            # the facing half-sections overlap around d (their apexes are in the wrong order): fall
            # back to the bisector of the branch directions; the blocks may fold, and the mesh
            # check downstream decides
            a_i = ang(info["u"][slots[k]])
            delta = sector
        phi = a_i + 0.5 * delta
        w = np.cos(phi) * b0 + np.sin(phi) * b1
        t2, h2 = yield M[None], w[None], np.array([reach])
        if not h2[0]:
            raise MeshingError(f"bifurcation at {np.round(Xp, 3).tolist()}: middle section does not reach the wall"
                               f" (value at centre {float(surface.value(M[None])[0]):.3g}, reach {reach:.3g}, "
                               f"angles {a_i:.3f} {a_j:.3f})")
        W2 = M + t2[0] * w
        mids = []
        for A, B in ((top, W2), (W2, bot)):
            c = 0.5 * (A + B)
            chord = B - A
            nrm = np.cross(np.cross(d, w), chord)  # in-plane normal of the chord
            nrm /= np.linalg.norm(nrm)
            if nrm @ (c - M) < 0:
                nrm = -nrm
            tt, hh = yield c[None], nrm[None], np.array([reach])
            mids.append(c + (tt[0] if hh[0] else 0.0) * nrm)
        W1, W3 = mids
        Tn = [M + T.F_CORNER * (W3 - M), M + T.F_MID * (W2 - M), M + T.F_CORNER * (W1 - M)]
        own = np.array([Tn[0], Tn[1], Tn[2], W1, W2, W3])
        new_v.append(own)
        mid = np.concatenate([ref_ids, nxt + np.arange(6)])
        nxt += 6
        mids_ids.append(mid)
    allv = sec_v.reshape(-1, 3)
    if layers == 2:
        for k in range(nh):
            kn = (k + 1) % nh
            H.append(np.concatenate([halves[(k, +1)][T.HALF_QUADS], mids_ids[k][T.HALF_QUADS]], axis=1))
            H.append(np.concatenate([mids_ids[k][T.HALF_QUADS], halves[(kn, -1)][T.HALF_QUADS]], axis=1))
        return np.concatenate(new_v), np.concatenate(H)
    # four layers per half-tube: an intermediate half-section halfway between each branch's
    # half-section and the middle section (shorter blocks along the sweep at concave saddles)
    newpos = np.concatenate(new_v)

    def pos(ids):
        ids = np.asarray(ids)
        return np.where((ids < v0)[:, None], allv[np.minimum(ids, len(allv) - 1)],
                        newpos[np.clip(ids - v0, 0, len(newpos) - 1)])

    def on_wall(x, scale):
        pr = surface.project(x, scale=np.full(len(x), scale))
        return np.where(pr.converged[:, None], pr.points, x)

    inter = {}
    for k in range(nh):
        sec = secs[k]
        r_k = float(sec_rad[sec])
        dia = pos(halves[(k, +1)][T.HALF_DIAMETER])
        dmid = 0.5 * (dia + ref)
        ends = on_wall(dmid[[0, 4]], r_k)
        C = dmid[2]
        dnodes = np.array([ends[0], C + T.F_MID * (ends[0] - C), C, C + T.F_MID * (ends[1] - C), ends[1]])
        new_v.append(dnodes)
        d_ids = nxt + np.arange(5)
        nxt += 5
        for side, mk in ((+1, k), (-1, (k - 1) % nh)):
            half = halves[(k, side)]
            m_ids = mids_ids[mk]
            wq = on_wall(0.5 * (pos(half[[T.W1, T.W2, T.W3]]) + pos(m_ids[[T.W1, T.W2, T.W3]])), r_k)
            W1, W2, W3 = wq
            tq = np.array([C + T.F_CORNER * (W3 - C), C + T.F_MID * (W2 - C), C + T.F_CORNER * (W1 - C)])
            new_v.append(np.concatenate([tq, wq]))
            inter[(k, side)] = np.concatenate([d_ids, nxt + np.arange(6)])
            nxt += 6
    for k in range(nh):
        kn = (k + 1) % nh
        seq = [halves[(k, +1)], inter[(k, +1)], mids_ids[k], inter[(kn, -1)], halves[(kn, -1)]]
        for a, b in zip(seq[:-1], seq[1:]):
            H.append(np.concatenate([a[T.HALF_QUADS], b[T.HALF_QUADS]], axis=1))
    return np.concatenate(new_v), np.concatenate(H)


def _orient(V: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Flip blocks whose corner Jacobians are all negative (build_blocks reports those not valid)."""
    J = corner_jacobians(V, H)
    flip = np.all(J < 0, axis=1)
    H = H.copy()
    H[flip] = H[flip][:, [4, 5, 6, 7, 0, 1, 2, 3]]
    return H

"""Side branches attached to a through-going parent by a flaring block layer ("T-attachment").

At a bifurcation whose two thickest branches continue each other (angle >= PARENT_ANGLE between
them) and whose third branch is thin (radius <= BlockOptions.attach x the parent's, leaving at
>= SIDE_ANGLE from the parent's axis), the three half-tubes are replaced by:
- the parent meshed straight through the junction as one branch (a "chain"); three of its sections
  are forced: `mid` where the side branch's axis leaves the parent's tube (the opening's centre),
  `lo` and `hi` before / after the opening: the first sections beyond the raw footprint
  r_b / sin(theta) that are clean and whose rim stands at the fillet's foot. `mid`'s template is
  turned so that a mid-edge wall node k points at the side branch; wall nodes k-1, k+1 of the three
  sections are cast at +-alpha from k, alpha = asin(1.3 r_b / r_p) clamped to [12, 60] deg (their
  inner corner nodes follow halfway), so that the 2 x 2 patch of wall quads around node k of `mid`
  is the opening's rim;
- the 4 parent ring blocks under that patch are pillowed: 4 shrunken blocks and 12 pillow blocks
  (8 on the sides, 4 at the bottom) whose outer faces are the region's own (the rest of the parent
  is unchanged) and whose top is a 12-quad O-grid disk inside the opening, its perimeter the rim,
  its centre (node k of `mid`, moved onto the parent's virtual wall) no longer a wall vertex. The
  disk sinks below the wall (DISK_SLOPE at the rim): the wall is smooth across the rim, and a disk
  lying on it would give the flare's ring blocks a flat angle there. At a knife-edge lip (the flare's
  wall leaving the parent's at a sharp angle, e.g. downstream of a branch at 50 deg) the sunk disk
  would fold the flare's first block at the rim instead: there the disk is raised to the bisector
  of the pillow's and the flare's faces (_lip_disk), where that leaves the blocks better;
- a flare of FLARE_LAYERS x 12 blocks joining the disk to the side branch's first section (clean,
  FLARE_GAP r_b outside the parent's tube; an inclined branch's leans towards the parent); the
  intermediate rings' wall nodes are cast onto the fillet.
Two side branches one after the other share the section between their patches (where the wall
between them is lowest) or keep plain layers between them; side branches whose footprints overlap,
or whose blocks come out folded (build_blocks checks), keep the half-tube construction.
Coordinates: (a, b, c) lattice of the pillowed region, a along the parent (lo, mid, hi), b around
it (wall nodes k-1, k, k+1), c = 0 at the inner nodes, 1 at the wall.
"""
from __future__ import annotations

import copy
import hashlib
import weakref
from dataclasses import dataclass, field

import numpy as np

from vesselhex.blocks import template as T
from vesselhex.blocks.checks import corner_jacobians
from vesselhex.blocks.frames import any_perpendicular, arclength
from vesselhex.blocks.geometry import (Polyline, branch_radii, plane_dirs, rays, roundness, section_rays,
                                       wall_points)

PARENT_ANGLE = 120.0   # deg, smallest angle between the two parent branches
SIDE_ANGLE = 25.0      # deg, smallest angle between the side branch and the parent's axis
RIM_FACTOR = 1.3       # rim half-width around the parent: asin(RIM_FACTOR r_b / r_p)
RIM_ANGLES = (12.0, 60.0)  # deg, clamp of that half-angle
RIM_CORNER = 0.85      # the lo / hi sections' rim nodes at this fraction of alpha: rounds the patch's corners
                       # (swept 0.7 / 0.8 / 0.85 / 0.9 / 1 over SynthAorta 1-10)
SHARED_AT = "lowest"   # where two openings' shared section stands: "lowest" wall between them, or "middle"
SHARED_RIM = "mean"     # rim angle of a section shared by two openings: "max" or "mean"
BUMP = 0.15            # the rim stands at most this far (x r_b) above the parent's wall
FLARE_GAP = 0.3        # side branch section's lowest point this far (x r_b) outside the parent's tube
SHRINK = 0.7           # (a, b) extent of the shrunken region, fraction of the patch's
LIFT = 0.5             # bottom pillow thickness, fraction of the parent's ring thickness
N_RAYS = 16            # rays of the clean-section test
FLARE_LAYERS = 3       # block layers of the flare
TILT = 0.5             # the first section leans by this fraction of the branch's inclination
DISK_SLOPE = 75.0      # deg, the disk's ring quads dip below the parent's wall at the rim by this angle (swept
                       # 55 / 65 / 75 over SynthAorta 1-10: a steeper dip opens the angle at a ridge rim),
DEPTH_CAP = 0.6        # ... sinking at most this fraction of the way down to the inner nodes
LIP_DISK = True        # raise the disk's nodes at a sharp lip (_lip_disk), where that leaves the blocks better
FLARE_MAX = 150.0      # deg, ... a lip: the flare's first block would open wider than this at the rim
RING_PROFILE = "linear"  # flare rings between disk and section: "linear" (equal layers) or "smoothstep"


@dataclass
class Attachment:
    """One side branch attached to its parent chain (offsets in arc length from the junction X)."""

    X: int                  # skeleton point id of the junction
    u: np.ndarray           # (3,) unit side-branch direction
    r_b: float
    r_p: float
    off: np.ndarray         # (3,) arc offsets of sections lo, mid, hi along the chain from X
    raw: tuple              # (lo, hi) arc offsets of the raw footprint
    t_flare: float          # arc length along the side branch of its first section
    alpha: float            # rad, rim half-angle around the parent
    # filled by locate / the builder
    chain: int = -1
    side: tuple = (-1, -1)
    secs: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.int64))  # global section ids
    m_k: int = 0            # wall node of the mid section facing the side branch
    local: tuple = ()       # (lo, mid, hi) section indices within the chain
    dir_k: np.ndarray = field(default_factory=lambda: np.zeros(3))  # direction of wall node k (mid)


@dataclass
class Plan:
    paths: list
    degree: np.ndarray
    atts: list


class DegreeView:
    """A skeleton seen with some junctions made ordinary points of their parent chain."""

    def __init__(self, sk, degree):
        self.points, self.radii, self._sk, self._deg = sk.points, sk.radii, sk, degree

    def degree(self) -> np.ndarray:
        return self._deg.copy()

    def neighbours(self):
        return self._sk.neighbours()


def _dist_to_polyline(x: np.ndarray, P: np.ndarray):
    """Distance (n,) of points x (n, 3) to the polyline P (m, 3) and the arc length (n,) of the
    nearest point on it."""
    a, e = P[:-1], np.diff(P, axis=0)
    L2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-300)
    t = np.clip(np.einsum("nmj,mj->nm", x[:, None] - a[None], e) / L2, 0.0, 1.0)
    q = a[None] + t[..., None] * e[None]
    d = np.linalg.norm(x[:, None] - q, axis=2)
    j = np.argmin(d, axis=1)
    s = arclength(P)
    n = np.arange(len(x))
    return d[n, j], s[j] + t[n, j] * np.sqrt(L2[j])


def smooth_tangent(pl, s: np.ndarray, window: np.ndarray) -> np.ndarray:
    """Unit tangents (k, 3) of polyline pl at arc lengths s (k,), blended linearly across each
    interior vertex over +-window (k,) (a bent skeleton's sections then turn gradually)."""
    s = np.asarray(s, dtype=float)
    _, _, t = pl.at(s)
    t = t.copy()
    for j in range(1, len(pl.p) - 1):
        near = np.abs(s - pl.s[j]) < window
        if not near.any():
            continue
        f = np.clip((s[near] - pl.s[j] + window[near]) / (2 * window[near]), 0.0, 1.0)[:, None]
        t[near] = (1 - f) * pl.dir[j - 1] + f * pl.dir[j]
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _section_rays(surface, centre, normal, radius, n_rays=N_RAYS):
    """(k, n_rays) wall distances of in-plane rays (inf where a ray misses), frames by any_perpendicular."""
    e1 = np.array([any_perpendicular(n) for n in normal])
    return section_rays(surface, centre, e1, np.cross(normal, e1), radius, n_rays)


def _rim_flat(surface, centre, normal, radius, u, alpha, tol, with_centre: bool = True) -> np.ndarray:
    """(k,) whether the wall along rays at 0, +-alpha from u (projected into each section plane)
    is within tol of the section's own radius (median of the rays facing away from u)."""

    w = u[None] - (normal @ u)[:, None] * normal
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    v = np.cross(normal, w)
    ang = np.concatenate([[-alpha, 0.0, alpha], np.radians([90, 135, 180, 225, 270])])
    dirs = np.cos(ang)[None, :, None] * w[:, None] + np.sin(ang)[None, :, None] * v[:, None]
    n = len(ang)
    t, hit = rays(surface, np.repeat(centre, n, axis=0), dirs.reshape(-1, 3), np.repeat(2.5 * radius, n))
    t = np.where(hit, t, np.inf).reshape(-1, n)
    ref = np.median(t[:, 3:], axis=1)
    rim = t[:, :3] if with_centre else t[:, [0, 2]]
    return np.max(rim, axis=1) <= ref + tol


# ----------------------------------------------------------------------------- planning
def _branch_dir(pts: np.ndarray, dist: float) -> np.ndarray:
    s = arclength(pts)
    target = min(dist, s[-1])
    j = int(np.clip(np.searchsorted(s, target) - 1, 0, len(s) - 2))
    w = (target - s[j]) / max(s[j + 1] - s[j], 1e-300)
    v = pts[j] * (1 - w) + pts[j + 1] * w - pts[0]
    return v / np.linalg.norm(v)


def _candidates(sk, paths, opt) -> dict:
    """{X: (parent slot a, parent slot b, side slot)}, slots (path index, end)."""
    deg = sk.degree()
    P, R = sk.points, sk.radii
    ends: dict[int, list] = {}
    for b, path in enumerate(paths):
        for end in (0, 1):
            ends.setdefault(int(path[0] if end == 0 else path[-1]), []).append((b, end))
    out = {}
    for X in np.flatnonzero(deg == 3):
        slots = ends.get(int(X), [])
        if len(slots) != 3:
            continue
        seqs = [paths[b] if e == 0 else paths[b][::-1] for b, e in slots]
        r = np.array([float(R[q[1]]) for q in seqs])
        u = np.array([_branch_dir(P[q], 2.5 * ri) for q, ri in zip(seqs, r)])
        k = int(np.argmin(r))
        par = [i for i in range(3) if i != k]
        if r[k] > opt.attach * r[par].min():
            continue
        if u[par[0]] @ u[par[1]] > np.cos(np.radians(PARENT_ANGLE)):
            continue
        axis = u[par[1]] - u[par[0]]
        axis /= np.linalg.norm(axis)
        if abs(float(u[k] @ axis)) > np.cos(np.radians(SIDE_ANGLE)):
            continue
        out[int(X)] = (slots[par[0]], slots[par[1]], slots[k])
    return out


def join_chains(paths: list, through: dict) -> tuple[list, dict]:
    """Join the two parent paths of every junction in `through` {X: (slot a, slot b, side)} into one
    chain. Returns the new paths (chains first, then the untouched ones) and {X: chain index}."""
    link = {}
    for X, (sa, sb, _) in through.items():
        link[sa], link[sb] = sb, sa
    used = set()
    out, chain_of = [], {}
    for b in range(len(paths)):
        if b in used:
            continue
        if (b, 0) not in link and (b, 1) not in link:
            continue
        # walk to one free end of this chain
        cur, end = b, 0
        seen = {b}
        while (cur, end) in link:
            nb, ne = link[(cur, end)]
            if nb in seen:
                break
            seen.add(nb)
            cur, end = nb, 1 - ne
        # from (cur, end) (a free end) walk through
        seq = []
        start_end = end
        while True:
            used.add(cur)
            p = paths[cur] if start_end == 0 else paths[cur][::-1]
            seq.append(p if not seq else p[1:])
            far = (cur, 1 - start_end)
            if far not in link:
                break
            cur, ne = link[far]
            start_end = ne
        chain = np.concatenate(seq)
        for X in through:
            if X in chain[1:-1]:
                chain_of[X] = len(out)
        out.append(chain)
    rest = [p for b, p in enumerate(paths) if b not in used]
    return out + rest, chain_of


def plan_attachments(sk, paths: list, surface, opt, exclude=frozenset()):
    """Choose the side-branch junctions, join their parents into chains and lay out each opening.
    Returns a Plan (paths, degree view, attachments) or None when no junction qualifies."""

    cand = {X: v for X, v in _candidates(sk, paths, opt).items() if X not in exclude}
    P, R = sk.points, sk.radii
    for _ in range(6):
        if not cand:
            return None
        deg = sk.degree().copy()
        for X in cand:
            deg[X] = 2
        new_paths, chain_of = join_chains(paths, cand)
        atts, drop = [], set()
        for X, (_, _, (sb, se)) in cand.items():
            chain = new_paths[chain_of[X]]
            side = paths[sb] if se == 0 else paths[sb][::-1]
            a = _layout(surface, P, R, deg, chain, side, X, opt)
            if a is None:
                drop.add(X)
            else:
                a.chain = chain_of[X]
                atts.append(a)
        # neighbours on one chain: share a section, or fall back when their footprints overlap
        for c in set(a.chain for a in atts):
            on = sorted([a for a in atts if a.chain == c], key=lambda a: _arc_of(new_paths[c], P, a.X) + a.off[1])
            for a, b in zip(on[:-1], on[1:]):
                sa, sb = _arc_of(new_paths[c], P, a.X), _arc_of(new_paths[c], P, b.X)
                a_hi, b_lo = sa + a.off[2], sb + b.off[0]
                a_raw, b_raw = sa + a.raw[1], sb + b.raw[0]
                gap = opt.min_gap * 0.5 * (a.r_p + b.r_p)
                if a_raw + 0.1 * (a.r_b + b.r_b) >= b_raw:
                    drop.update((a.X, b.X))
                elif a_hi + gap > b_lo:
                    m = _shared_section(surface, new_paths[c], P, R, deg, a, b, a_raw, b_raw)
                    a.off[2], b.off[0] = m - sa, m - sb
        if not drop:
            return Plan(paths=new_paths, degree=deg, atts=atts)
        cand = {X: v for X, v in cand.items() if X not in drop}
    return None


def _shared_section(surface, chain, P, R, deg, a, b, s_lo: float, s_hi: float) -> float:
    """Arc length between two neighbouring openings' footprints (s_lo < s_hi) of the section they
    share: where the wall between them is lowest (rays at 0, +-alpha towards both side branches),
    in the middle half of the gap when SHARED_AT is "lowest", else the gap's midpoint."""
    if SHARED_AT != "lowest":
        return 0.5 * (s_lo + s_hi)

    ch = Polyline(P[chain], branch_radii(R, chain, deg))
    ts = s_lo + (s_hi - s_lo) * np.linspace(0.25, 0.75, 9)
    c, rr, _ = ch.at(ts)
    nrm = smooth_tangent(ch, ts, rr)
    score = np.zeros(len(ts))
    for att in (a, b):
        w = att.u[None] - (nrm @ att.u)[:, None] * nrm
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        v = np.cross(nrm, w)
        ang = np.array([-att.alpha, 0.0, att.alpha, np.pi])
        dirs = np.cos(ang)[None, :, None] * w[:, None] + np.sin(ang)[None, :, None] * v[:, None]
        t, hit = rays(surface, np.repeat(c, 4, axis=0), dirs.reshape(-1, 3), np.repeat(2.5 * rr, 4))
        t = np.where(hit, t, 2.5 * np.repeat(rr, 4)).reshape(-1, 4)
        score = np.maximum(score, (t[:, :3].max(axis=1) - t[:, 3]) / att.r_b)
    return float(ts[int(np.argmin(score + 0.02 * np.abs(ts - 0.5 * (s_lo + s_hi)) / (s_hi - s_lo)))])


def _arc_of(path: np.ndarray, P: np.ndarray, X: int) -> float:
    i = int(np.flatnonzero(path == X)[0])
    return float(arclength(P[path[: i + 1]])[-1])


# layouts already computed, per surface: the block variants that differ only in options the
# layout does not read (four-layer junctions, merging, side offsets) plan the same attachments
_LAYOUTS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _layout(surface, P, R, deg, chain, side, X, opt):
    """`_layout_uncached`, remembered per surface (a copy each time: the plan edits it)."""
    h = hashlib.sha1()
    for a in (P, R, deg, chain, side):
        h.update(np.ascontiguousarray(a).tobytes())
    key = (int(X), float(opt.clean_ratio), h.digest())
    try:
        memo = _LAYOUTS.setdefault(surface, {})
    except TypeError:  # a surface that cannot be weakly referenced: no memo
        return _layout_uncached(surface, P, R, deg, chain, side, X, opt)
    if key not in memo:
        memo[key] = _layout_uncached(surface, P, R, deg, chain, side, X, opt)
    return copy.deepcopy(memo[key])


def _layout_uncached(surface, P, R, deg, chain, side, X, opt):
    """Opening, footprint and flare position of one side branch; None if it does not fit."""
    ch = Polyline(P[chain], branch_radii(R, chain, deg))
    r_side = R[side].astype(float).copy()
    r_side[0] = r_side[1]
    sd = Polyline(P[side], r_side)
    r_b = float(r_side[1])
    sX = _arc_of(chain, P, X)
    u = _branch_dir(P[side], 2.5 * r_b)
    # the opening: where the side branch's axis leaves the parent's tube
    ts = np.linspace(0.0, min(0.9 * sd.length, 4.0 * float(R[X])), 161)
    pos, _, _ = sd.at(ts)
    dist, arc = _dist_to_polyline(pos, ch.p)
    _, r_loc, _ = ch.at(arc)
    out = np.flatnonzero(dist >= r_loc)
    if not len(out):
        return None
    t_exit = float(ts[out[0]])
    s0 = float(arc[out[0]])
    r_p = float(r_loc[out[0]])
    tan = smooth_tangent(ch, np.array([s0]), np.array([r_p]))[0]
    sin = float(np.linalg.norm(np.cross(u, tan)))
    if sin < np.sin(np.radians(SIDE_ANGLE)):
        return None
    foot = r_b / sin
    alpha = float(np.clip(np.degrees(np.arcsin(min(1.0, RIM_FACTOR * r_b / r_p))), *RIM_ANGLES))
    # lo / hi: the first clean parent sections beyond the footprint whose rim (rays at 0, +-alpha
    # from the side branch) stands at most BUMP r_b above the parent's wall (the fillet's foot)
    steps = foot + r_b * (0.15 + 0.1 * np.arange(40))
    off = []
    for sign in (-1.0, 1.0):
        s_c = s0 + sign * steps
        okr = (s_c > 0) & (s_c < ch.length)
        if not okr.any():
            return None
        s_c = s_c[okr]
        c, rr, _ = ch.at(s_c)
        nrm = smooth_tangent(ch, s_c, rr)
        clean = roundness(_section_rays(surface, c, nrm, rr), rr) <= np.log(opt.clean_ratio)
        clean &= _rim_flat(surface, c, nrm, rr, u, np.radians(alpha), BUMP * r_b)
        if not clean.any():
            return None
        off.append(float(s_c[int(np.argmax(clean))]) - sX)
    # room to the chain's ends (a junction there needs its own clearance)
    for end, o in ((0, sX + off[0]), (1, ch.length - (sX + off[1]))):
        pt = chain[0] if end == 0 else chain[-1]
        r_e = float(ch.r[0] if end == 0 else ch.r[-1])
        need = (2.5 if deg[pt] >= 3 else 0.5) * r_e
        if o < need:
            return None
    # the flare's top: the side branch's first section, clean and outside the parent's tube
    cap = (0.45 if deg[side[-1]] >= 3 else 0.8) * sd.length
    tc = t_exit + r_b * 0.1 * np.arange(60)
    tc = tc[tc < cap]
    if not len(tc):
        return None
    c, rr, tt = sd.at(tc)
    nrm = smooth_tangent(sd, tc, rr)
    e1 = np.array([any_perpendicular(n) for n in nrm])
    e2 = np.cross(nrm, e1)
    ph = np.arange(N_RAYS) * (2 * np.pi / N_RAYS)
    ring = c[:, None] + rr[:, None, None] * (np.cos(ph)[None, :, None] * e1[:, None] + np.sin(ph)[None, :, None] * e2[:, None])
    dd, aa = _dist_to_polyline(ring.reshape(-1, 3), ch.p)
    _, rl, _ = ch.at(aa)
    outside = np.all((dd - rl - FLARE_GAP * r_b).reshape(len(tc), -1) >= 0, axis=1)
    clean = roundness(_section_rays(surface, c, nrm, rr), rr) <= np.log(opt.clean_ratio)
    good = np.flatnonzero(outside & clean)
    if not len(good):
        return None
    t_flare = float(min(tc[good[0]] + 0.1 * r_b, cap))
    return Attachment(X=int(X), u=u, r_b=r_b, r_p=r_p, off=np.array([off[0], s0 - sX, off[1]]),
                      raw=(s0 - foot - sX, s0 + foot - sX), t_flare=t_flare, alpha=np.radians(alpha))


def locate(plan: Plan, P: np.ndarray, paths: list) -> list:
    """After the hub stage: each attachment's chain (X inside it) and side slot (X at an end)."""
    for a in plan.atts:
        a.chain, a.side = -1, (-1, -1)
        for b, path in enumerate(paths):
            if a.X in path[1:-1]:
                a.chain = b
            elif path[0] == a.X:
                a.side = (b, 0)
            elif path[-1] == a.X:
                a.side = (b, 1)
        if a.chain < 0 or a.side[0] < 0:
            from vesselhex.errors import MeshingError
            raise MeshingError(f"side-branch junction {a.X}: its parent chain or branch was lost")
    return plan.atts


# ----------------------------------------------------------------------------- sections
def insert_sections(pl, path, P, s_list, n_list, atts, opt):
    """Put the attachments' forced sections (lo, mid, hi) into a chain's section list, dropping the
    others inside or too close to their windows, and those that cut a forced neighbour. Returns
    (s_list, n_list, {X: (lo, mid, hi) local indices})."""
    from vesselhex.errors import MeshingError

    forced = []
    for a in atts:
        sX = _arc_of(path, P, a.X)
        forced.extend(sX + a.off)
    forced = np.unique(np.round(np.asarray(forced), 12))
    r_f = pl.at(forced)[1]
    nrm_f = smooth_tangent(pl, forced, r_f)
    keep_s, keep_n = [], []
    wins = [(_arc_of(path, P, a.X) + a.off[0], _arc_of(path, P, a.X) + a.off[2]) for a in atts]
    first, last = s_list[0], s_list[-1]
    for i, (s, n) in enumerate(zip(s_list, n_list)):
        r = float(pl.at(np.array([s]))[1][0])
        g = opt.min_gap * r
        inside = any(lo - g < s < hi + g for lo, hi in wins)
        if inside and (i == 0 or i == len(s_list) - 1):
            raise MeshingError(f"side-branch opening reaches the end section of its parent chain near "
                               f"{np.round(pl.at(np.array([s]))[0][0], 3).tolist()}")
        if not inside:
            keep_s.append(s)
            keep_n.append(np.asarray(n))
    if not (first < forced.min() and forced.max() < last):
        raise MeshingError("side-branch opening outside its parent chain's sections")
    S = np.concatenate([keep_s, forced])
    N = np.concatenate([np.asarray(keep_n).reshape(-1, 3), nrm_f])
    is_f = np.concatenate([np.zeros(len(keep_s), bool), np.ones(len(forced), bool)])
    o = np.argsort(S, kind="stable")
    S, N, is_f = list(S[o]), list(N[o]), list(is_f[o])
    def cuts(S, N):
        pos, rad, _ = pl.at(np.asarray(S))
        NN = np.asarray(N)
        gap = np.diff(pos, axis=0)
        sin = np.linalg.norm(np.cross(NN[:-1], NN[1:]), axis=1)
        need = 1.25 * np.maximum(rad[:-1], rad[1:]) * sin
        return ~((np.einsum("ij,ij->i", gap, NN[:-1]) >= need) & (np.einsum("ij,ij->i", gap, NN[1:]) >= need))

    # forced sections turning too fast (a bend inside a window): smooth their normals along the chain
    for _ in range(40):
        bad = np.flatnonzero(cuts(S, N))
        if not any(is_f[i] or is_f[i + 1] for i in bad):
            break
        NN = np.asarray(N)
        sm = NN.copy()
        sm[1:-1] = NN[:-2] + 2 * NN[1:-1] + NN[2:]
        sm /= np.linalg.norm(sm, axis=1, keepdims=True)
        for i in range(1, len(S) - 1):
            if is_f[i]:
                N[i] = sm[i]
    # drop unforced sections that cut a neighbour inside the vessel
    while True:
        bad = np.flatnonzero(cuts(S, N))
        drop = None
        for i in bad:
            for j in (i + 1, i) if not is_f[i + 1] else (i, i + 1):
                if not is_f[j] and 0 < j < len(S) - 1:
                    drop = j
                    break
            if drop is not None:
                break
        if drop is None:
            break
        del S[drop], N[drop], is_f[drop]
    S = np.asarray(S)
    idx = {}
    for a in atts:
        sX = _arc_of(path, P, a.X)
        idx[a.X] = tuple(int(np.argmin(np.abs(S - (sX + o_)))) for o_ in a.off)
    return list(S), list(N), idx


def tilted_normal(n: np.ndarray, t: np.ndarray, u: np.ndarray, c: np.ndarray, r: float, nxt=None) -> np.ndarray:
    """The side branch's first-section normal n (3,) turned towards the parent's outward normal by
    TILT x (90 deg - the branch's angle to the parent's axis t): the flare's wedge on the acute side
    (the carina of an inclined branch) opens up. Less where the next section (centre, normal) would
    then cut it (the 1.25 r sin rule of _untilted)."""
    t = t / np.linalg.norm(t)
    n_out = n if n @ u > 0 else -n
    theta = np.arccos(min(1.0, abs(float(n_out @ t))))
    tau = TILT * (0.5 * np.pi - theta)
    w = u - (u @ t) * t
    w = w - (w @ n_out) * n_out
    if tau <= 0 or np.linalg.norm(w) < 1e-9:
        return n
    w /= np.linalg.norm(w)
    for f in (1.0, 0.5, 0.0):
        m = np.cos(f * tau) * n_out + np.sin(f * tau) * w
        if nxt is None:
            break
        cn, nn = nxt
        sin = np.linalg.norm(np.cross(m, nn))
        gap = cn - c
        if abs(gap @ m) >= 1.25 * r * sin and abs(gap @ nn) >= 1.25 * r * sin:
            break
    return m if n @ u > 0 else -m


def chain_frames(pos, nrm, s, a0, a1, fixed: dict, branch_frames) -> np.ndarray:
    """Reference directions e1 (k, 3) of a chain's sections with required axes at its ends (a0, a1,
    None where free) and at interior sections fixed {index: axis} (each met modulo 90 deg)."""
    k = len(pos)
    cuts = sorted(fixed)
    e1 = np.zeros((k, 3))
    start, axis = 0, a0
    for c in cuts + [k - 1]:
        target = fixed.get(c, a1 if c == k - 1 else None)
        if c == start:
            continue
        seg = branch_frames(pos[start:c + 1], nrm[start:c + 1], s[start:c + 1], axis, target)
        if start > 0:
            seg[0] = e1[start]
        e1[start:c + 1] = seg
        start, axis = c, seg[-1]
    if not cuts and k == 1:
        e1[:] = branch_frames(pos, nrm, s, a0, a1)
    return e1


def opening_node(dirs_mid: np.ndarray, u: np.ndarray) -> int:
    """Mid-edge wall node (0, 2, 4, 6) of a section (its 8 wall directions (8, 3)) facing u."""
    return int(2 * np.argmax(dirs_mid[0::2] @ u))


def virtual_radius(sec_v: np.ndarray, centre: np.ndarray, m_k: int) -> float:
    """The parent's radius at a section away from the opening: median distance of the wall nodes
    other than k-1, k, k+1."""
    others = [(m_k + j) % 8 for j in range(2, 7)]
    return float(np.median(np.linalg.norm(sec_v[[9 + m for m in others]] - centre, axis=1)))


def set_rims(surface, atts, sec_v, sec_pos, sec_e1, sec_e2, sec_rad, sec_nrm) -> None:
    """Cast the rim nodes k-1, k+1 of each attachment's three sections at +-alpha from node k (on
    the wall, in place in sec_v (ns, 17, 3)); their inner corner nodes follow to angle
    (alpha + 45 deg) / 2, at the template's fraction of the new wall distance (the ring quads on
    both sides stay convex for alpha down to ~12 deg)."""

    ss, dd, gg = [], [], []
    # a section shared by two openings (same node k) takes the combination SHARED_RIM of their angles
    per_sec: dict = {}
    for a in atts:
        for ia, sec in enumerate(a.secs):
            # lo / hi: the patch's corners stand ~sqrt(2) further out than its edge midpoints; pulling
            # them in rounds the rim towards the side branch's circular section (the flare's diagonal
            # wall nodes otherwise move 30-37% inward over the first layer, against 2-25% for the others)
            al = a.alpha if ia == 1 else max(RIM_CORNER * a.alpha, np.radians(RIM_ANGLES[0]))
            per_sec.setdefault((int(sec), a.m_k), []).append(al)
    for a in atts:
        for sec in a.secs:
            base = T.WALL_ANGLES[a.m_k]
            al = per_sec[(int(sec), a.m_k)]
            alpha = max(al) if SHARED_RIM == "max" else float(np.mean(al))
            ang = base + np.array([-alpha, alpha])
            gam = base + 0.5 * (np.array([-alpha, alpha]) + np.array([-np.pi / 4, np.pi / 4]))
            dd.append(plane_dirs(sec_e1[sec][None], sec_e2[sec][None], ang)[0])
            gg.append(plane_dirs(sec_e1[sec][None], sec_e2[sec][None], gam)[0])
            ss.append(sec)
    ss = np.asarray(ss)
    rim = wall_points(surface, sec_pos[ss], np.asarray(dd), sec_rad[ss], sec_nrm[ss])
    q = 0
    for a in atts:
        for sec in a.secs:
            for j, mm in enumerate(((a.m_k - 1) % 8, (a.m_k + 1) % 8)):
                sec_v[sec, 9 + mm] = rim[q, j]
                dist = np.linalg.norm(rim[q, j] - sec_pos[sec])
                sec_v[sec, T.inner_id(*T.WALL_GRID[mm])] = sec_pos[sec] + T.F_CORNER * dist * gg[q][j]
            q += 1


# ----------------------------------------------------------------------------- blocks
def attachment_blocks(surface, a: Attachment, sec_v: np.ndarray, sec_vid: np.ndarray, sec_pos: np.ndarray,
                      sec_e1: np.ndarray, sec_e2: np.ndarray, side_sec: int, side_out: np.ndarray, v0: int):
    """_attachment_blocks with the disk raised at sharp lips (_lip_disk), kept only where that
    leaves the attachment's worst block corner better (larger smallest corner Jacobian)."""
    args = (surface, a, sec_v, sec_vid, sec_pos, sec_e1, sec_e2, side_sec, side_out, v0)
    raised = _attachment_blocks(*args, lip=LIP_DISK)
    if not raised[3]:
        return raised[:3]
    plain = _attachment_blocks(*args, lip=False)
    allv = sec_v.reshape(-1, 3)

    def worst(out):
        new_v, H, centre, _ = out
        V = np.concatenate([allv, np.zeros((max(0, v0 - len(allv)), 3)), new_v])
        V[sec_vid[a.secs[1], 9 + a.m_k]] = centre
        return float(_oriented_min_jacobian(V, H).min())

    return (raised if worst(raised) > worst(plain) else plain)[:3]


def _attachment_blocks(surface, a: Attachment, sec_v: np.ndarray, sec_vid: np.ndarray, sec_pos: np.ndarray,
                       sec_e1: np.ndarray, sec_e2: np.ndarray, side_sec: int, side_out: np.ndarray, v0: int,
                       lip: bool = True):
    """New vertices (17 + 17 (FLARE_LAYERS - 1), 3) and hexes (16 + 12 FLARE_LAYERS, 8) of one attachment: 4 shrunken + 12 pillow blocks
    replacing the parent's 2 x 2 ring blocks under the opening, and the 12-block flare joining
    their O-grid top to the side branch's first section (side_sec, outward normal side_out).
    Vertex ids >= v0 are the new vertices; node k of the mid section is reused (moved) as the
    disk's centre by the caller."""
    secs = a.secs
    m = [(a.m_k + b) % 8 for b in (-1, 0, 1)]
    # lattice ids and positions: O[a, b, c]
    O = np.empty((3, 3, 2), dtype=np.int64)
    for ia, sec in enumerate(secs):
        for ib, mm in enumerate(m):
            O[ia, ib, 0] = sec_vid[sec, T.inner_id(*T.WALL_GRID[mm])]
            O[ia, ib, 1] = sec_vid[sec, 9 + mm]
    allv = sec_v.reshape(-1, 3)
    bot = allv[O[:, :, 0]]
    # the top for interpolation: the parent's virtual wall (rays of the wall nodes at the section's radius)
    top = np.empty((3, 3, 3))
    for ia, sec in enumerate(secs):
        rv = virtual_radius(sec_v[sec], sec_pos[sec], a.m_k)
        for ib, mm in enumerate(m):
            d = sec_v[sec, 9 + mm] - sec_pos[sec]
            top[ia, ib] = sec_pos[sec] + rv * d / np.linalg.norm(d)
    lam = SHRINK

    def w1(i):  # weights over lattice index 0..2 of the shrunken parameter at lattice index i
        w = np.zeros(3)
        w[1] = 1.0 - lam if i != 1 else 1.0
        if i != 1:
            w[i] = lam
        return w

    # the disk sinks below the virtual wall so that the flare's ring blocks meet the wall at the rim
    # at DISK_SLOPE (the wall is smooth there: a disk on it would give them a flat angle at the rim)
    h_a = 0.5 * (np.linalg.norm(top[2, 1] - top[1, 1]) + np.linalg.norm(top[0, 1] - top[1, 1]))
    h_b = 0.5 * (np.linalg.norm(top[1, 2] - top[1, 1]) + np.linalg.norm(top[1, 0] - top[1, 1]))
    depth = np.tan(np.radians(DISK_SLOPE)) * (1.0 - lam) * min(h_a, h_b)
    S_pos = np.empty((3, 3, 2, 3))
    for ia in range(3):
        for ib in range(3):
            W = np.outer(w1(ia), w1(ib))
            tb = np.einsum("ij,ijk->k", W, top)
            bb = np.einsum("ij,ijk->k", W, bot)
            inward = bb - tb
            tb = tb + min(depth, DEPTH_CAP * np.linalg.norm(inward)) * inward / np.linalg.norm(inward)
            S_pos[ia, ib, 0] = bb + LIFT * (tb - bb)
            S_pos[ia, ib, 1] = tb
    S = np.empty((3, 3, 2), dtype=np.int64)
    new_v, nxt = [], v0
    for ia in range(3):
        for ib in range(3):
            for ic in range(2):
                if ia == 1 and ib == 1 and ic == 1:
                    S[ia, ib, ic] = O[1, 1, 1]  # node k of the mid section, moved to S_pos by the caller
                    continue
                S[ia, ib, ic] = nxt
                nxt += 1
                new_v.append(S_pos[ia, ib, ic])
    H = []

    def cell(L, ia, ib):
        return [L[ia, ib, 0], L[ia + 1, ib, 0], L[ia + 1, ib + 1, 0], L[ia, ib + 1, 0],
                L[ia, ib, 1], L[ia + 1, ib, 1], L[ia + 1, ib + 1, 1], L[ia, ib + 1, 1]]

    for ia in range(2):
        for ib in range(2):
            H.append(cell(S, ia, ib))                       # shrunken
            H.append([O[ia, ib, 0], O[ia + 1, ib, 0], O[ia + 1, ib + 1, 0], O[ia, ib + 1, 0],
                      S[ia, ib, 0], S[ia + 1, ib, 0], S[ia + 1, ib + 1, 0], S[ia, ib + 1, 0]])  # bottom pillow
    for ia in (0, 2):       # side pillows on the lo / hi sections
        for ib in range(2):
            q = [(ia, ib, 0), (ia, ib + 1, 0), (ia, ib + 1, 1), (ia, ib, 1)]
            H.append([O[x] for x in q] + [S[x] for x in q])
    for ib in (0, 2):       # side pillows on the k-1 / k+1 ray faces
        for ia in range(2):
            q = [(ia, ib, 0), (ia + 1, ib, 0), (ia + 1, ib, 1), (ia, ib, 1)]
            H.append([O[x] for x in q] + [S[x] for x in q])
    # the disk as an O-grid section: grid (gx, gy) = (a - 1, b - 1)
    disk = np.empty(T.N_SECTION, dtype=np.int64)
    for gx in (-1, 0, 1):
        for gy in (-1, 0, 1):
            disk[T.inner_id(gx, gy)] = S[gx + 1, gy + 1, 1]
            if gx or gy:
                disk[T.wall_id(gx, gy)] = O[gx + 1, gy + 1, 1]
    # the side branch's section nodes in the disk's grid: the disk axes seen in the section's frame
    ax_a = top[2, 1] - top[0, 1]
    ax_b = top[1, 2] - top[1, 0]
    e1, e2 = sec_e1[side_sec], sec_e2[side_sec]

    def grid_of(v):
        c = np.array([v @ e1, v @ e2])
        g = np.zeros(2, dtype=int)
        i = int(np.argmax(np.abs(c)))
        g[i] = int(np.sign(c[i]))
        return g

    ga = grid_of(ax_a)
    perp = np.array([-ga[1], ga[0]])
    gb = perp if perp @ np.array([ax_b @ e1, ax_b @ e2]) >= 0 else -perp
    sec_nodes = np.empty(T.N_SECTION, dtype=np.int64)
    for gx in (-1, 0, 1):
        for gy in (-1, 0, 1):
            g = gx * ga + gy * gb
            sec_nodes[T.inner_id(gx, gy)] = sec_vid[side_sec, T.inner_id(int(g[0]), int(g[1]))]
            if gx or gy:
                sec_nodes[T.wall_id(gx, gy)] = sec_vid[side_sec, T.wall_id(int(g[0]), int(g[1]))]
    # the flare: FLARE_LAYERS layers; the intermediate rings interpolate the disk and the section,
    # their wall nodes cast onto the wall from the ring's centre (they follow the fillet)

    pos_of = {}
    for ia in range(3):
        for ib in range(3):
            pos_of[int(O[ia, ib, 1])] = allv[O[ia, ib, 1]]
            for ic in range(2):
                pos_of[int(S[ia, ib, ic])] = S_pos[ia, ib, ic]
    D_pos = np.array([pos_of[int(i)] for i in disk])
    B_pos = allv[sec_nodes]
    rings = [disk]
    # rings between disk and section, their wall nodes cast onto the wall from the ring's centre.
    # Equal layers: the fillet's bend is shared by all of them (a smoothstep put half the flare's
    # height, and most of the bend, into the middle layer, whose wall face then curved far inward
    # of its straight edges and squeezed the wall elements; SynthAorta p1n4 folds 14 -> 7)
    moved = False
    if lip:
        inner = np.array([allv[O[gx + 1, gy + 1, 0]] for gx, gy in T.WALL_GRID])
        D_new = _lip_disk(D_pos, _ring(surface, D_pos, B_pos, 1.0 / FLARE_LAYERS), inner)
        for gx, gy in T.WALL_GRID:
            k = T.inner_id(int(gx), int(gy))
            if np.any(D_new[k] != D_pos[k]):
                moved = True
                new_v[int(S[gx + 1, gy + 1, 1]) - v0] = D_new[k]
        D_pos = D_new
    for f in np.arange(1, FLARE_LAYERS) / FLARE_LAYERS:
        X = _ring(surface, D_pos, B_pos, f)
        ids = np.arange(nxt, nxt + T.N_SECTION)
        nxt += T.N_SECTION
        new_v.extend(X)
        rings.append(ids)
    rings.append(sec_nodes)
    flare = np.concatenate([np.concatenate([r0[T.SECTION_QUADS], r1[T.SECTION_QUADS]], axis=1)
                            for r0, r1 in zip(rings[:-1], rings[1:])])
    H = np.concatenate([np.array(H, dtype=np.int64), flare])
    return np.array(new_v), H, S_pos[1, 1, 1], moved


def _ring(surface, D_pos: np.ndarray, B_pos: np.ndarray, f: float) -> np.ndarray:
    """(17, 3) flare ring at fraction f between the disk (D_pos) and the side branch's section
    (B_pos): interpolated, its wall nodes cast onto the wall from the ring's centre (they follow
    the fillet), its inner nodes along their wall node's ray as in the template."""
    g = f if RING_PROFILE == "linear" else 3 * f**2 - 2 * f**3
    X = (1 - g) * D_pos + g * B_pos
    c = X[T.inner_id(0, 0)]
    d = X[9:] - c
    L = np.linalg.norm(d, axis=1)
    t, hit = rays(surface, np.repeat(c[None], 8, axis=0), d / L[:, None], 2.0 * L)
    X[9:] = np.where(hit[:, None], c + t[:, None] * d / L[:, None], X[9:])
    for k in range(9):
        if k != T.inner_id(0, 0):
            wid, fr = int(T.INNER_RAY[k, 0]), T.INNER_RAY[k, 1]
            X[k] = c + fr * (X[wid] - c)
    return X


def _unit_across(v: np.ndarray, tang: np.ndarray) -> np.ndarray:
    """v without its component along the unit vector tang, normalised."""
    v = v - (v @ tang) * tang
    return v / np.linalg.norm(v)


def _lip_disk(D_pos: np.ndarray, ring1: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """The disk (17, 3) with its nodes next to a sharp lip raised. At rim node R (disk node 9 + m)
    the side pillow lies between the section's inward direction a (R -> inner[m], the section's
    inner node under R) and the disk (R -> disk node), the flare's first block between the disk
    and its wall edge f (R -> ring 1's wall node). Where the flare's wall leaves the parent's
    at a sharp angle (a knife-edge lip: the thin wall between the side branch and the parent
    downstream), the sunk disk leaves that block wider than FLARE_MAX at R, flat or folded;
    there the disk node moves, at the same distance from R, to the bisector of a and f (seen
    along the rim): pillow and flare block get the same angle."""
    D = D_pos.copy()
    for m in range(8):
        R = D[9 + m]
        dn = T.inner_id(*(int(g) for g in T.WALL_GRID[m]))
        tang = D[9 + (m + 1) % 8] - D[9 + (m - 1) % 8]
        tang /= np.linalg.norm(tang)
        a_, f_, q_ = (_unit_across(v - R, tang) for v in (inner[m], ring1[9 + m], D[dn]))
        flare = np.degrees(np.arccos(np.clip(q_ @ f_, -1.0, 1.0)))
        pillow = np.degrees(np.arccos(np.clip(q_ @ a_, -1.0, 1.0)))
        if flare <= FLARE_MAX or np.linalg.norm(a_ + f_) < 1e-9:
            continue
        b = (a_ + f_) / np.linalg.norm(a_ + f_)
        if flare + pillow > 180.0:  # the disk side of a and f is the reflex one
            b = -b
        vec = D[dn] - R
        along = (vec @ tang) * tang
        D[dn] = R + along + np.linalg.norm(vec - along) * b
    return D

def removed_rows(a: Attachment, local: tuple, offset: int) -> np.ndarray:
    """Rows of the chain's ring blocks under the opening (2 layers x quads (k-1,k), (k,k+1)) in the
    block list, the chain's blocks starting at `offset` (12 per layer, layer j between sections j, j+1)."""
    lo, mid, hi = local
    q = [4 + (a.m_k - 1) % 8, 4 + a.m_k]
    return np.array([offset + 12 * j + qq for j in (lo, mid) for qq in q], dtype=np.int64)


# ---------------------------------------------------------------- build_blocks' hooks, in its order
def keep_side_radii(atts: list, radii: list) -> None:
    """A side branch keeps its own radius up to the junction (radii: per-branch arrays, in place)."""
    for a in atts:
        r = radii[a.side[0]]
        if a.side[1] == 0:
            r[0] = r[1]
        else:
            r[-1] = r[-2]


def flare_clearances(atts: list, clear: dict) -> dict:
    """Each side branch's first section at the flare's end (clear: {(branch, end): arc length}, in
    place); returns {chain branch: its attachments}."""
    chain_atts: dict[int, list] = {}
    for a in atts:
        clear[a.side] = a.t_flare
        chain_atts.setdefault(a.chain, []).append(a)
    return chain_atts


def tilt_first_sections(atts: list, branch_secs: list, end_section: dict, sec_pos, sec_nrm, sec_rad) -> None:
    """An inclined side branch's first section leans towards the parent's wall (sec_nrm in place)."""
    for a in atts:
        b, end = a.side
        ids = branch_secs[b][0]
        nb_sec = ids[1] if end == 0 else ids[-2] if len(ids) > 1 else None
        sid = end_section[a.side]
        sec_nrm[sid] = tilted_normal(sec_nrm[sid], sec_nrm[a.secs[1]], a.u, sec_pos[sid], sec_rad[sid],
                                     None if nb_sec is None else (sec_pos[nb_sec], sec_nrm[nb_sec]))


def side_axes(atts: list, required: dict, end_section: dict, sec_pos, sec_nrm) -> None:
    """The side branch's first section has e1 along the parent's axis (required: {(branch, end):
    unit e1}, in place)."""
    for a in atts:
        n = sec_nrm[end_section[a.side]]
        lo, hi = sec_pos[a.secs[0]], sec_pos[a.secs[2]]
        e = (hi - lo) - ((hi - lo) @ n) * n
        required[a.side] = e / np.linalg.norm(e)


def fixed_axes(atts: list, sec_nrm) -> dict:
    """{local section index in the chain: unit e1}: each mid section's e1 points at its side branch."""
    fixed = {}
    for a in atts:
        n = sec_nrm[a.secs[1]]
        e = a.u - (a.u @ n) * n
        fixed[a.local[1]] = e / np.linalg.norm(e)
    return fixed


def aim_opening_nodes(atts: list, dirs: np.ndarray) -> None:
    """Node k of each mid section looks into the opening (a.m_k, a.dir_k); its ray in dirs (in
    place) is a dummy, the node is set by place_virtual_walls."""
    for a in atts:
        a.m_k = opening_node(dirs[a.secs[1]], a.u)
        a.dir_k = dirs[a.secs[1], a.m_k].copy()
        dirs[a.secs[1], a.m_k] = dirs[a.secs[1], (a.m_k + 4) % 8]


def place_virtual_walls(atts: list, sec_v: np.ndarray, sec_pos) -> None:
    """Node k of each mid section on the parent's virtual wall across the opening (sec_v in place)."""
    for a in atts:
        sm = a.secs[1]
        sec_v[sm, 9 + a.m_k] = sec_pos[sm] + virtual_radius(sec_v[sm], sec_pos[sm], a.m_k) * a.dir_k


def _oriented_min_jacobian(V: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(n,) smallest corner Jacobian of each block, sign-flipped for blocks whose corners are all
    negative (merely inverted: _orient turns them later)."""
    J = corner_jacobians(V, H)
    return np.where(np.all(J < 0, axis=1)[:, None], -J, J).min(axis=1)


def folded(atts: list, V: np.ndarray, H: np.ndarray, hb: np.ndarray, first: int) -> set:
    """Junction points X of the attachments with a folded block (attachment i's blocks have
    block_branch -(first + i)); corner Jacobians all negative count as merely inverted."""
    if not atts:
        return set()
    ok = _oriented_min_jacobian(V, H) > 0
    return {atts[-int(b) - first].X for b in np.unique(hb[~ok]) if -int(b) >= first}

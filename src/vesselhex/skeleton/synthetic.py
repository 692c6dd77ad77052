"""Synthetic skeletons for tests, benchmarks and the demo (built from parameters, not data)."""
from __future__ import annotations

import numpy as np

from vesselhex.skeleton.graph import Skeleton


def straight(radius: float = 1.0, length: float = 5.0, n_points: int = 6) -> Skeleton:
    """A straight vessel along +z from the origin."""
    z = np.linspace(0.0, length, n_points)
    pts = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    edges = np.stack([np.arange(n_points - 1), np.arange(1, n_points)], axis=1)
    return Skeleton(points=pts, radii=np.full(n_points, float(radius)), edges=edges)


def bifurcation(angle1: float = 30.0, angle2: float = 30.0, r_parent: float = 1.0, r1: float = 0.8,
                r2: float = 0.8, length: float = 6.0, n_per_branch: int = 6, out_of_plane: float = 0.0) -> Skeleton:
    """A parent along +z ending at the origin and two daughters leaving at angle1 (towards +x) and
    angle2 (towards -x) degrees from the parent's direction; lengths in parent radii.
    The junction point carries the parent's radius. out_of_plane tilts daughter 2 about z (deg)."""
    L = length * r_parent
    t = np.linspace(0.0, 1.0, n_per_branch)
    parent = np.stack([np.zeros_like(t), np.zeros_like(t), -L * (1 - t)], axis=1)  # ends at origin
    a1, a2 = np.radians(angle1), np.radians(angle2)
    d1 = np.array([np.sin(a1), 0.0, np.cos(a1)])
    rot = np.radians(out_of_plane)
    d2 = np.array([-np.sin(a2) * np.cos(rot), np.sin(a2) * np.sin(rot), np.cos(a2)])
    b1 = t[1:, None] * L * d1
    b2 = t[1:, None] * L * d2
    pts = np.concatenate([parent, b1, b2])
    n = n_per_branch
    jp = n - 1
    e = [(i, i + 1) for i in range(n - 1)]
    e += [(jp, n)] + [(n + i, n + i + 1) for i in range(n - 2)]
    e += [(jp, 2 * n - 1)] + [(2 * n - 1 + i, 2 * n + i) for i in range(n - 2)]
    radii = np.concatenate([np.full(n, r_parent), np.full(n - 1, r1), np.full(n - 1, r2)])
    return Skeleton(points=pts, radii=radii, edges=np.array(e, dtype=np.int64))


def aortic_arch(scale: float = 1.0) -> Skeleton:
    """The demo vessel: an aortic arch with three supra-aortic branches, from textbook adult
    dimensions (mm): ascending aorta radius 14, arch 12.5, descending 11; brachiocephalic trunk 6,
    left common carotid 4, left subclavian 5; arch curvature radius 32 mm."""
    pts, rad, edges = [], [], []

    def add(p, r):
        pts.append(np.asarray(p, dtype=float))
        rad.append(float(r))
        return len(pts) - 1

    Rc = 32.0
    # ascending aorta (from the aortic root upwards), arch, descending aorta: a planar curve in x-z
    prev = None
    ids = {}
    asc = [(30.0, -55.0), (30.0, -38.0), (31.0, -22.0), (32.0, -8.0)]
    for k, (x, z) in enumerate(asc):
        i = add((x, 0.0, z), 14.0 - 0.4 * k)
        if prev is not None:
            edges.append((prev, i))
        prev = i
    for k, th in enumerate(np.linspace(0.0, np.pi, 13)[1:]):
        x, z = Rc * np.cos(th), 6.0 + Rc * np.sin(th) * 0.95
        r = 12.5 - 1.5 * k / 11
        i = add((x, 0.0, z), r)
        edges.append((prev, i))
        ids[k] = i
        prev = i
    for z in (-10.0, -26.0, -42.0, -58.0, -74.0):
        i = add((-Rc - 1.0, 0.0, z), 11.0)
        edges.append((prev, i))
        prev = i
    # branches leave from arch points 2, 5, 8 (of 12, about 25 mm apart), up and slightly outwards
    for k, r, tilt in ((2, 6.0, 14.0), (5, 4.0, 0.0), (8, 5.0, -16.0)):
        j = ids[k]
        base = pts[j]
        up = np.array([np.sin(np.radians(tilt)), 0.0, np.cos(np.radians(tilt))])
        prev = j
        for s in (10.0, 20.0, 30.0, 42.0, 54.0):
            i = add(base + (s + 10.0) * up + np.array([0, 0.08 * s, 0]), r)
            edges.append((prev, i))
            prev = i
    P = np.asarray(pts) * scale
    names = {0: "inlet"}
    return Skeleton(points=P, radii=np.asarray(rad) * scale, edges=np.asarray(edges, dtype=np.int64), names=names)



def vessel_tree(generations: int = 6, seed: int = 0, radius: float = 3.0, length: float = 40.0,
                taper: float = 0.8, shrink: float = 0.85, spread: float = 35.0, points_per_branch: int = 6,
                clearance: float = 1.5, tries: int = 12) -> Skeleton:
    """A random binary tree of tapering vessels that keep clear of each other.

    The root runs along +z from the origin with `radius` and `length`; each branch ends with
    taper x its start radius and has two daughters, each leaving at `spread` deg from it in a
    random direction, shrink x its length, starting with its end radius, for `generations`
    generations (at most 2^generations - 1 branches). A daughter is kept only if it stays
    clearance x (sum of radii) away from every vessel outside the ball of 2 clearance x its start
    radius around its junction; up to `tries` directions are drawn, else that daughter is left
    out (its parent then continues as a plain vessel or ends). Lengths in the units of radius
    and length; points_per_branch skeleton points per branch (its first shared with the parent)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    pts, rad, edges = [np.zeros(3)], [float(radius)], []
    probes: list[tuple[np.ndarray, np.ndarray]] = []  # dense samples (x, r) of each kept vessel
    cos_s, sin_s = np.cos(np.radians(spread)), np.sin(np.radians(spread))

    def samples(a, d, L, r0):
        n = max(8, int(np.ceil(2.0 * L / (taper * r0))))
        u = np.linspace(0.0, 1.0, n)[1:, None]
        return a + u * L * d, r0 * (1.0 + u[:, 0] * (taper - 1.0))

    def clear(xs, rs, a, r0):
        """Whether the samples (xs, rs) of a daughter starting at a (radius r0) keep clear of
        every vessel kept so far, outside the ball of 2 clearance r0 around a."""
        keep = np.linalg.norm(xs - a, axis=1) >= 2.0 * clearance * r0
        xs, rs = xs[keep], rs[keep]
        if not xs.size:
            return True
        mine = cKDTree(xs)
        for X, Rx, tree in index():
            pairs = mine.sparse_distance_matrix(tree, clearance * (rs.max() + r_max), output_type="ndarray")
            i, j, dist = pairs["i"], pairs["j"], pairs["v"]
            if np.any((dist < clearance * (rs[i] + Rx[j])) & (np.linalg.norm(X[j] - a, axis=1) >= 2.0 * clearance * r0)):
                return False
        return True

    r_max = float(radius)  # no vessel is thicker than the root
    indexed = [0, None]  # probes[:indexed[0]] are in the k-d tree indexed[1] = (X, R, tree)

    def index():
        """(X, R, k-d tree) of the probes: one tree rebuilt every 16 vessels, one of those since."""
        if len(probes) - indexed[0] > 16:
            X = np.concatenate([p[0] for p in probes])
            R = np.concatenate([p[1] for p in probes])
            indexed[:] = [len(probes), (X, R, cKDTree(X))]
        out = [indexed[1]] if indexed[1] is not None else []
        if len(probes) > indexed[0]:
            X = np.concatenate([p[0] for p in probes[indexed[0]:]])
            out.append((X, np.concatenate([p[1] for p in probes[indexed[0]:]]), cKDTree(X)))
        return out

    queue = [(0, np.array([0.0, 0.0, 1.0]), float(length), float(radius), 0)]
    probes.append(samples(pts[0], queue[0][1], queue[0][2], queue[0][3]))
    while queue:
        start, d, L, r0, gen = queue.pop(0)
        prev = start
        for u in np.linspace(0.0, 1.0, points_per_branch)[1:]:
            pts.append(pts[start] + u * L * d)
            rad.append(r0 * (1.0 + u * (taper - 1.0)))
            edges.append((prev, len(pts) - 1))
            prev = len(pts) - 1
        if gen + 1 >= generations:
            continue
        end, r_end = pts[prev], r0 * taper
        for _ in range(2):  # against every vessel kept so far, queued ones too
            for _ in range(tries):
                perp = np.cross(d, rng.normal(size=3))
                perp /= np.linalg.norm(perp)
                nd = cos_s * d + sin_s * perp
                xs, rs = samples(end, nd, shrink * L, r_end)
                if clear(xs, rs, end, r_end):
                    probes.append((xs, rs))
                    queue.append((prev, nd, shrink * L, r_end, gen + 1))
                    break
    return Skeleton(points=np.asarray(pts), radii=np.asarray(rad), edges=np.asarray(edges, dtype=np.int64))

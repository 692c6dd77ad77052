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

"""Block structure of one unbranched, possibly non-circular lumen (elliptic, crescent, kidney).

Cross-section template (m >= 1; m = 1 is the circular 12-quad O-grid of template.py, same ids):
an inner grid of (2m + 1) x 3 nodes, id (2m + 1)(gy + 1) + (gx + m) for gx in -m..m, gy in -1..1,
then 4m + 4 wall nodes, counter-clockwise from (m, 0): the perimeter positions of the inner grid.
Quads: the 2m x 2 inner grid, then one ring quad per wall segment (8m + 4 quads).

Layout in a section (2-D, the section plane):
- the boundary loop is split at two anchors into chain A (counter-clockwise from anchor 0 to
  anchor 1, the gy = -1 side) and chain B (the gy = +1 side). Convex sections: the anchors are the
  boundary points on the line through the MVEE centre along the major axis (along the carried
  reference direction below `circular_threshold`). Non-convex sections (crescents): the split that
  minimises the mean distance between A(u) and B(u) at equal arc-length fractions u (the band's
  two long sides), kept close to the previous section's anchors;
- the ruled map x(u, v) = M(u) + v (B(u) - A(u)) / 2, M = (A + B) / 2 the midline, places the inner
  nodes; wall nodes lie on the loop itself (arc-length positions). Distances are in units of the
  half-width W: on a circle of radius W every node lands exactly where template.py puts it, the
  ends of an elongated section are the two halves of that O-grid and the 2m - 1 inner columns
  between them are spread evenly along the midline.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vesselhex.blocks.checks import corner_jacobians, tag_faces
from vesselhex.blocks.structure import BlockStructure
from vesselhex.blocks.template import F_CORNER, F_MID
from vesselhex.ellipse import mvee
from vesselhex.errors import InputError, MeshingError, OptionError
from vesselhex.sections import lumen_boundary
from vesselhex.skeleton.graph import Skeleton

# the circle template in half-width units, measured from the tip along the midline
_XC = F_CORNER / np.sqrt(2.0)
D_MID = 1.0 - F_MID  # inner node (+-m, 0)
D_CORNER = 1.0 - _XC  # inner corner nodes (+-m, +-1)
V_CORNER = _XC / np.sqrt(1.0 - _XC**2)  # their offset as a fraction of the local half-width
V_ROW = F_MID  # inner rows of the interior columns
C_WALL = np.pi / 4.0  # arc length from the tip to the wall corner node
_CHECK = True  # raise on invalid sections / blocks (off only for debugging plots)


# ----------------------------------------------------------------------------- template
def template_grid(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Topology of the m-template: inner grid coords (3(2m+1), 2), wall grid coords (4m+4, 2)
    (counter-clockwise from (m, 0)) and quads (8m + 4, 4), counter-clockwise in (x, y)."""
    if int(m) != m or m < 1:
        raise OptionError(f"lumen template size m must be an integer >= 1, got {m}")
    m = int(m)
    nx = 2 * m + 1
    gx, gy = np.meshgrid(np.arange(-m, m + 1), np.arange(-1, 2))
    inner = np.stack([gx.ravel(), gy.ravel()], axis=1)
    wall = [(m, 0)] + [(x, 1) for x in range(m, -m - 1, -1)] + [(-m, 0)] + [(x, -1) for x in range(-m, m + 1)]
    wall = np.array(wall)

    def iid(x, y):
        return nx * (y + 1) + (x + m)

    quads = []
    for y in (-1, 0):
        for x in range(-m, m):
            quads.append([iid(x, y), iid(x + 1, y), iid(x + 1, y + 1), iid(x, y + 1)])
    nw = len(wall)
    for k in range(nw):
        a, b = wall[k], wall[(k + 1) % nw]
        quads.append([iid(*a), 3 * nx + k, 3 * nx + (k + 1) % nw, iid(*b)])
    return inner, wall, np.array(quads, dtype=np.int64)


def n_section_nodes(m: int) -> int:
    return 3 * (2 * m + 1) + 4 * m + 4


# ----------------------------------------------------------------------------- closed polylines
class _Loop:
    """A closed 2-D polygon (k, 2) with arc-length lookup (positions taken modulo the perimeter)."""

    def __init__(self, p2: np.ndarray):
        self.p = np.asarray(p2, dtype=np.float64)
        q = np.vstack([self.p, self.p[:1]])
        self.c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
        self.q = q
        self.P = float(self.c[-1])

    def at(self, s: np.ndarray) -> np.ndarray:
        s = np.mod(np.asarray(s, dtype=np.float64), self.P)
        shape = s.shape
        s = s.ravel()
        return np.stack([np.interp(s, self.c, self.q[:, 0]), np.interp(s, self.c, self.q[:, 1])], axis=-1).reshape(
            *shape, 2)

    def arc_of_edge(self, i: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.c[i] + t * (self.c[i + 1] - self.c[i])


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _convexity(p: np.ndarray) -> float:
    """Area over convex-hull area (1 for convex polygons)."""
    from scipy.spatial import ConvexHull

    return abs(_polygon_area(p)) / ConvexHull(p).volume


def _line_anchors(loop: _Loop, c: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """Arc positions where the line c + t d leaves the (convex) loop: (t < 0 side, t > 0 side)."""
    a, b = loop.q[:-1], loop.q[1:]
    nrm = np.array([-d[1], d[0]])
    sa, sb = (a - c) @ nrm, (b - c) @ nrm
    cross = (sa > 0) != (sb > 0)
    i = np.flatnonzero(cross)
    t = sa[i] / (sa[i] - sb[i])
    x = a[i] + t[:, None] * (b[i] - a[i])
    along = (x - c) @ d
    if not np.any(along > 0) or not np.any(along < 0):
        raise MeshingError("lumen section: the axis line through the ellipse centre does not cross the boundary twice")
    kp = np.flatnonzero(along > 0)[np.argmin(along[along > 0])]
    km = np.flatnonzero(along < 0)[np.argmax(along[along < 0])]
    return float(loop.arc_of_edge(i[km], t[km])), float(loop.arc_of_edge(i[kp], t[kp]))


def _band_cost(loop: _Loop, s0: np.ndarray, la: np.ndarray, q: int) -> np.ndarray:
    """Mean squared distance between the chains A (s0 -> s0 + la) and B (s0 -> s0 - (P - la)) at
    equal arc fractions, for arrays of splits (any shape)."""
    f = np.linspace(0.0, 1.0, q)
    A = loop.at(s0[..., None] + f * la[..., None])
    B = loop.at(s0[..., None] - f * (loop.P - la[..., None]))
    return np.mean(np.sum((A - B) ** 2, axis=-1), axis=-1)


def _band_anchors(loop: _Loop, prev: tuple[np.ndarray, np.ndarray] | None, k: int = 64,
                  kappa: float = 0.02) -> tuple[float, float]:
    """Split of a non-convex loop into the two long sides of a band (see module doc); prev: the
    previous section's anchors (2-D points in this plane) to stay close to."""
    P = loop.P
    s = np.arange(k) * (P / k)
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    la = np.mod(j - i, k) * (P / k)
    ok = (la > 0.1 * P) & (la < 0.9 * P)

    def penalty(s0, s1):
        if prev is None:
            return 0.0
        p0, p1 = loop.at(s0), loop.at(s1)
        return kappa * (np.sum((p0 - prev[0]) ** 2, axis=-1) + np.sum((p1 - prev[1]) ** 2, axis=-1)) / P**2

    cost = np.where(ok, _band_cost(loop, s[i], la, 16) / P**2 + penalty(s[i], s[j]), np.inf)
    b = np.unravel_index(np.argmin(cost), cost.shape)
    s0, s1 = s[b[0]], s[b[1]]
    # refine on a finer grid around the coarse optimum
    off = np.linspace(-1.5, 1.5, 13) * (P / k)
    a0, a1 = np.meshgrid(s0 + off, s1 + off, indexing="ij")
    la = np.mod(a1 - a0, P)
    cost = _band_cost(loop, a0, la, 48) / P**2 + penalty(a0, a1)
    b = np.unravel_index(np.argmin(cost), cost.shape)
    return float(np.mod(a0[b], P)), float(np.mod(a1[b], P))


# ----------------------------------------------------------------------------- one section
@dataclass
class SectionShape:
    """A section's boundary split at its anchors, with midline and half-width (plane coords).

    loop: the boundary; s0, s1: anchor arc positions; la, lb: chain lengths; u (nu,) fractions,
    A, B, M (nu, 2) chains and midline; h (nu,) half-width; d (nu,) midline arc length from tip 0;
    W: half-width scale (the largest h); elongation L_mid / (2 W) (the aspect ratio of an ellipse).
    """

    loop: _Loop
    s0: float
    s1: float
    la: float
    lb: float
    u: np.ndarray
    A: np.ndarray
    B: np.ndarray
    M: np.ndarray
    h: np.ndarray
    d: np.ndarray
    W: float

    @property
    def length(self) -> float:
        return float(self.d[-1])

    @property
    def elongation(self) -> float:
        return self.length / (2.0 * self.W)

    def chain_a(self, u):
        return self.loop.at(self.s0 + np.asarray(u) * self.la)

    def chain_b(self, u):
        return self.loop.at(self.s0 - np.asarray(u) * self.lb)


def section_shape(p2: np.ndarray, s0: float, s1: float, nu: int = 257) -> SectionShape:
    loop = _Loop(p2)
    la = float(np.mod(s1 - s0, loop.P))
    lb = loop.P - la
    u = np.linspace(0.0, 1.0, nu)
    A = loop.at(s0 + u * la)
    B = loop.at(s0 - u * lb)
    M = 0.5 * (A + B)
    h = 0.5 * np.linalg.norm(B - A, axis=1)
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(M, axis=0), axis=1))])
    W = min(float(h.max()), 0.5 * float(d[-1]))
    return SectionShape(loop, s0, s1, la, lb, u, A, B, M, h, d, W)


def layout_section(sh: SectionShape, m: int) -> np.ndarray:
    """(n_section_nodes(m), 2) template node positions in the section plane."""
    inner, wall, _ = template_grid(m)
    L = sh.length
    W = min(sh.W, L / (2.0 * m))  # end radius: room for 2m - 1 inner columns of width >= W
    dd = np.maximum.accumulate(sh.d + 1e-15 * np.arange(sh.d.size))

    def u_of(dist):
        return np.interp(dist, dd, sh.u)

    # inner columns: distance from tip 0 along the midline per (gx, gy)
    if m == 1:
        mid_cols = np.array([0.5 * L])
    else:
        mid_cols = W + (L - 2.0 * W) * np.arange(2 * m - 1) / (2 * m - 2)
    col_d = np.empty((2 * m + 1, 2))  # [gx + m, (gy == 0, gy != 0)]
    col_d[1:-1, 0] = col_d[1:-1, 1] = mid_cols
    col_d[0] = [D_MID * W, D_CORNER * W]
    col_d[-1] = [L - D_MID * W, L - D_CORNER * W]
    gxi, gyi = inner[:, 0] + m, inner[:, 1]
    ui = u_of(col_d[gxi, (gyi != 0).astype(int)])
    v = np.where(gyi == 0, 0.0, np.where(np.abs(inner[:, 0]) == m, V_CORNER, V_ROW)) * gyi
    A, B = sh.chain_a(ui), sh.chain_b(ui)
    X_in = 0.5 * (A + B) + v[:, None] * 0.5 * (B - A)
    # wall nodes
    c0 = min(C_WALL * W, 0.45 * sh.la, 0.45 * sh.lb)
    X_w = np.empty((len(wall), 2))
    for k, (gx, gy) in enumerate(wall):
        if gy == 0:
            X_w[k] = sh.loop.at(sh.s1 if gx > 0 else sh.s0)
        elif abs(gx) == m:
            run = sh.la if gy < 0 else sh.lb
            t = c0 if gx < 0 else run - c0
            X_w[k] = sh.loop.at(sh.s0 + t) if gy < 0 else sh.loop.at(sh.s0 - t)
        else:
            uc = u_of(mid_cols[gx + m - 1])
            X_w[k] = sh.chain_a(uc) if gy < 0 else sh.chain_b(uc)
    return np.vstack([X_in, X_w])


def _neighbour_table(m: int) -> np.ndarray:
    """(n_inner, 4) neighbours of each inner node along the template's grid lines (inner grid
    neighbours, plus the wall node of perimeter positions); -1 pads."""
    inner, wall, _ = template_grid(m)
    ni = len(inner)
    idx = {tuple(g): k for k, g in enumerate(inner)}
    widx = {tuple(g): ni + k for k, g in enumerate(wall)}
    out = np.full((ni, 4), -1, dtype=np.int64)
    for k, (gx, gy) in enumerate(inner):
        nb = [idx[(gx + a, gy + b)] for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1)) if (gx + a, gy + b) in idx]
        if (gx, gy) in widx:
            nb.append(widx[(gx, gy)])
        out[k, : len(nb)] = nb
    return out


def repair_section(X: np.ndarray, m: int, min_jac: float = 0.05, max_iter: int = 200) -> np.ndarray:
    """Move the inner nodes of poor quads (2-D scaled corner value < min_jac) and their
    neighbours towards the average of their grid neighbours until every quad is above min_jac
    (wall nodes stay). Returns the repaired copy (unchanged if no quad is poor)."""
    _, _, quads = template_grid(m)
    nbt = _neighbour_table(m)
    ni = len(nbt)
    X = X.copy()
    cnt = np.maximum((nbt >= 0).sum(axis=1), 1)
    for _ in range(max_iter):
        J = quad_jacobians_2d(X, quads).min(axis=1)
        poor = quads[J < min_jac]
        if poor.size == 0:
            break
        move = np.zeros(ni, dtype=bool)
        ids = poor.ravel()
        move[ids[ids < ni]] = True
        move[np.unique(nbt[move][nbt[move] >= 0])[np.unique(nbt[move][nbt[move] >= 0]) < ni]] = True
        avg = np.where(nbt[..., None] >= 0, X[np.maximum(nbt, 0)], 0.0).sum(axis=1) / cnt[:, None]
        X[:ni][move] = 0.5 * X[:ni][move] + 0.5 * avg[move]
    return X


def quad_jacobians_2d(X: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(nq, 4) scaled corner cross products of 2-D quads (> 0: valid, counter-clockwise)."""
    Q = X[quads]
    e_next = np.roll(Q, -1, axis=1) - Q
    e_prev = np.roll(Q, 1, axis=1) - Q
    cr = e_next[..., 0] * e_prev[..., 1] - e_next[..., 1] * e_prev[..., 0]
    return cr / np.maximum(np.linalg.norm(e_next, axis=-1) * np.linalg.norm(e_prev, axis=-1), 1e-300)


# ----------------------------------------------------------------------------- chains and planes
def chain_order(skeleton: Skeleton) -> np.ndarray:
    """(k,) point ids of an unbranched skeleton chain, from the terminal named "inlet" (else the
    lower id terminal) to the other end."""
    deg = skeleton.degree()
    if skeleton.n_points < 2 or np.any(deg > 2) or np.count_nonzero(deg == 1) != 2 or np.any(deg == 0):
        raise InputError("lumen skeleton must be a single unbranched chain (two terminals, no junctions)")
    terms = np.flatnonzero(deg == 1)
    start = next((int(k) for k, v in skeleton.names.items() if v == "inlet" and int(k) in terms), int(terms[0]))
    nbrs = skeleton.neighbours()
    order = [start]
    prev = -1
    while len(order) < skeleton.n_points:
        nxt = [int(x) for x in nbrs[order[-1]] if x != prev]
        if not nxt:
            break
        prev = order[-1]
        order.append(nxt[0])
    if len(order) != skeleton.n_points:
        raise InputError("lumen skeleton is not connected")
    return np.array(order)


def _cap_for(caps: list[dict] | None, point: np.ndarray, out: np.ndarray) -> dict | None:
    """The cap closest to a terminal whose normal agrees with the outward end direction."""
    if not caps:
        return None
    best = None
    for c in caps:
        n = np.asarray(c["normal"], dtype=float)
        if n @ out <= 0:
            continue
        dist = float(np.linalg.norm(np.asarray(c["centre"], dtype=float) - point))
        if best is None or dist < best[0]:
            best = (dist, c)
    return None if best is None else best[1]


# ----------------------------------------------------------------------------- main
@dataclass
class LumenSections:
    """Diagnostics of build_lumen_blocks: per section origin (k, 3), normal (k, 3), frame (k, 2, 3),
    MVEE aspect (k,) and semi-axes (k, 2), convexity (k,), elongation (k,), half-width (k,),
    template size m, and the 2-D node positions (k, n, 2)."""

    origin: np.ndarray
    normal: np.ndarray
    frame: np.ndarray
    aspect: np.ndarray
    semi_axes: np.ndarray
    convexity: np.ndarray
    elongation: np.ndarray
    half_width: np.ndarray
    m: int
    nodes2d: np.ndarray


def build_lumen_blocks(
    skeleton_chain: Skeleton,
    V: np.ndarray,
    F: np.ndarray,
    surface=None,
    caps: list[dict] | None = None,
    circular_threshold: float = 1.15,
    m: int | None = None,
    normals: np.ndarray | None = None,
    convex_threshold: float = 0.9,
    inset: float = 1e-3,
    repair_below: float = 0.3,
    return_sections: bool = False,
):
    """Block structure of an unbranched lumen with arbitrary (simply connected) cross-sections.

    skeleton_chain: chain through the lumen (points (k, 3), names {id: "inlet" | "outlet"}).
    V (nv, 3), F (nf, 3): the closed, outward-oriented lumen surface (length units, e.g. mm).
    surface: the implicit surface the mesh will be projected on (not needed for the layout: every
        wall vertex already lies on the triangles); accepted for symmetry with build_blocks.
    caps: [{"name", "centre" (3,), "normal" (3,) outward}] end-cap planes; terminal sections lie in
        them (the cut is made `inset` x the local half-width inside and moved back). Default: planes
        through the terminals perpendicular to the end segments (the surface must reach them).
    circular_threshold: sections whose MVEE aspect ratio is below it are treated as circular (the
        reference direction is carried along instead of taken from the ellipse axes).
    normals: optional (n_points, 3) section-plane normals per skeleton point (any sign), e.g. the
        aorta's centreline direction for a false lumen whose own skeleton meanders around it;
        default: bisectors of the chain segments (end segments at the terminals).
    m: template size (default: the largest section elongation rounded, 1 for circular lumina).
    repair_below: sections with a 2-D quad corner value below it get their inner nodes smoothed
        locally (pointed crescent tips).
    Returns a BlockStructure (and the LumenSections diagnostics when return_sections).
    """
    if not circular_threshold >= 1.0:
        raise OptionError(f"circular_threshold must be >= 1, got {circular_threshold}")
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    order = chain_order(skeleton_chain)
    pts = np.asarray(skeleton_chain.points, dtype=np.float64)[order]
    k = len(pts)
    seg = np.diff(pts, axis=0)
    sl = np.linalg.norm(seg, axis=1)
    if np.any(sl <= 0):
        raise InputError("lumen skeleton has repeated consecutive points")
    tan = seg / sl[:, None]
    normal = np.empty((k, 3))
    normal[0], normal[-1] = tan[0], tan[-1]
    bis = tan[:-1] + tan[1:]
    normal[1:-1] = bis / np.linalg.norm(bis, axis=1, keepdims=True)
    if normals is not None:
        given = np.asarray(normals, dtype=np.float64)
        if given.shape != (skeleton_chain.n_points, 3) or not np.all(np.isfinite(given)):
            raise InputError(f"normals must be ({skeleton_chain.n_points}, 3) finite, got {given.shape}")
        given = given[order] / np.maximum(np.linalg.norm(given[order], axis=1, keepdims=True), 1e-300)
        given *= np.where(np.sum(given * normal, axis=1) < 0, -1.0, 1.0)[:, None]
        if np.any(np.sum(given * normal, axis=1) < 0.2):
            raise InputError("normals: some section normals are nearly perpendicular to the skeleton chain")
        normal = given
    origin = pts.copy()
    cap_sel: list[dict | None] = [None, None]
    for end, (idx, out) in enumerate(((0, -tan[0]), (k - 1, tan[-1]))):
        c = _cap_for(caps, pts[idx], out)
        cap_sel[end] = c
        if c is not None:
            n_out = np.asarray(c["normal"], dtype=float)
            n_out = n_out / np.linalg.norm(n_out)
            cc = np.asarray(c["centre"], dtype=float)
            # the skeleton point moved into the cap plane along the cap normal
            origin[idx] = pts[idx] - ((pts[idx] - cc) @ n_out) * n_out
            normal[idx] = -n_out if end == 0 else n_out
    if caps and any(c is None for c in cap_sel):
        raise InputError("lumen caps: no cap plane matches one end of the skeleton (normals must point outward)")
    radius = np.asarray(skeleton_chain.radii, dtype=np.float64)[order]
    shift = np.zeros(k)
    shift[0] = inset * radius[0]
    shift[-1] = -inset * radius[-1]
    cut_origin = origin + shift[:, None] * normal  # terminal cuts slightly inside

    frames = np.empty((k, 2, 3))
    aspect = np.empty(k)
    semi = np.empty((k, 2))
    convex = np.empty(k)
    loops, ells = [], []
    for i in range(k):
        try:
            p2, frames[i] = lumen_boundary(V, F, cut_origin[i], normal[i])
        except InputError as exc:
            raise MeshingError(f"lumen section {i} at {np.round(cut_origin[i], 3).tolist()}: {exc}") from exc
        e = mvee(p2)
        aspect[i], semi[i] = e.aspect_ratio, e.semi_axes
        convex[i] = _convexity(p2)
        loops.append(_Loop(p2))
        ells.append(e)
    # anchors are tracked from the most elongated section (a well-defined axis) towards both ends,
    # so circular stretches inherit the direction of the elliptic ones next to them
    i0 = int(np.argmax(aspect)) if aspect.max() >= circular_threshold else 0
    visit = list(range(i0, -1, -1)) + list(range(i0 + 1, k))
    shapes: list[SectionShape | None] = [None] * k
    for i in visit:
        if i == i0 + 1:
            anchors_prev = anchors_of[i0]
        elif i == i0:
            anchors_prev, anchors_of = None, {}
        loop, e, frame = loops[i], ells[i], frames[i]
        prev2 = None if anchors_prev is None else tuple((a - cut_origin[i]) @ frame.T for a in anchors_prev)
        if convex[i] >= convex_threshold:
            if aspect[i] >= circular_threshold:
                d = e.axes[:, 0].copy()
                if prev2 is not None and d @ (prev2[1] - prev2[0]) < 0:
                    d = -d
            elif prev2 is not None:
                d = prev2[1] - prev2[0]
                d /= np.linalg.norm(d)
            else:
                d = np.array([1.0, 0.0])
            s0, s1 = _line_anchors(loop, e.centre, d)
        else:
            s0, s1 = _band_anchors(loop, prev2)
            if prev2 is not None:
                p0, p1 = loop.at(s0), loop.at(s1)
                keep = np.sum((p0 - prev2[0]) ** 2) + np.sum((p1 - prev2[1]) ** 2)
                swap = np.sum((p1 - prev2[0]) ** 2) + np.sum((p0 - prev2[1]) ** 2)
                if swap < keep:
                    s0, s1 = s1, s0
        shapes[i] = section_shape(loop.p, s0, s1)
        anchors_prev = [cut_origin[i] + loop.at(sv) @ frame for sv in (s0, s1)]
        anchors_of[i] = anchors_prev

    elong = np.array([sh.elongation for sh in shapes])
    if m is None:
        m = 1 if aspect.max() < circular_threshold else max(1, int(np.round(elong.max())))
    inner, wall, quads = template_grid(m)
    ns = n_section_nodes(m)
    X2 = np.empty((k, ns, 2))
    for i, sh in enumerate(shapes):
        X2[i] = layout_section(sh, m)
        J = quad_jacobians_2d(X2[i], quads)
        if np.any(J < repair_below):
            X2[i] = repair_section(X2[i], m, repair_below)
            J = quad_jacobians_2d(X2[i], quads)
        if np.any(J <= 0) and _CHECK:
            bad = int(np.flatnonzero(np.any(J <= 0, axis=1))[0])
            raise MeshingError(f"lumen section {i} at {np.round(origin[i], 3).tolist()}: template quad {bad} is "
                               f"not valid in 2-D (aspect {aspect[i]:.2f}, convexity {convex[i]:.2f}, m={m})")
    X3 = cut_origin[:, None, :] + np.einsum("kna,kad->knd", X2, frames)
    X3[[0, -1]] -= shift[[0, -1], None, None] * normal[[0, -1], None, :]  # terminal sections into the caps

    vid = np.arange(k * ns).reshape(k, ns)
    H = np.concatenate([vid[:-1][:, quads], vid[1:][:, quads]], axis=2).reshape(-1, 8)
    Vb = X3.reshape(-1, 3)
    Jc = corner_jacobians(Vb, H)
    flip = np.all(Jc < 0, axis=1)
    H[flip] = H[flip][:, [4, 5, 6, 7, 0, 1, 2, 3]]
    bad = np.flatnonzero(np.any(corner_jacobians(Vb, H) <= 0, axis=1))
    if bad.size and _CHECK:
        b = int(bad[0])
        raise MeshingError(f"{bad.size} lumen block(s) with a non-positive corner Jacobian (first: block {b} between "
                           f"sections {b // len(quads)} and {b // len(quads) + 1})")
    vertex_cap = np.full(len(Vb), -1, dtype=np.int64)
    vertex_cap[vid[0]] = 0
    vertex_cap[vid[-1]] = 1
    face_tags = tag_faces(H, vertex_cap)
    names = [str(cap_sel[0]["name"]) if cap_sel[0] else "inlet", str(cap_sel[1]["name"]) if cap_sel[1] else "outlet"]
    width = np.array([sh.W for sh in shapes])
    out_n = np.stack([-normal[0], normal[-1]])
    blocks = BlockStructure(
        vertices=Vb,
        hexes=H.astype(np.int64),
        face_tags=face_tags,
        vertex_scale=np.repeat(width, ns),
        block_branch=np.zeros(len(H), dtype=np.int32),
        cap_centre=origin[[0, -1]].copy(),
        cap_normal=out_n,
        cap_radius=np.sqrt(np.abs([_polygon_area(shapes[0].loop.p), _polygon_area(shapes[-1].loop.p)]) / np.pi),
        cap_names=names,
    )
    if return_sections:
        return blocks, LumenSections(origin=origin, normal=normal, frame=frames, aspect=aspect, semi_axes=semi,
                                     convexity=convex, elongation=elong, half_width=width, m=int(m), nodes2d=X2)
    return blocks

"""Mesh generation from a block structure and an implicit surface (the paper's Section 2, last part).

Order of work: vertices (wall vertices projected once) -> edge nodes (straight, or for wall edges
order-elevated: midpoint projected, nodes placed on the quadratic through the ends and the projected
midpoint, then projected; rim edges stay in their cap plane) -> face nodes (Coons patch; wall faces'
interior nodes projected) -> block interiors (hex transfinite interpolation) -> connectivity.
Every node is created once, by topology (vesselhex.mesh.topology).
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from vesselhex.blocks.structure import FACE_INTERIOR, BlockStructure
from vesselhex.implicit.projection import directional_project, ray_to_surface
from vesselhex.errors import MeshingError, OptionError
from vesselhex.implicit.base import ImplicitSurface
from vesselhex.mesh.distribution import Distribution, EdgeDistributions, edge_parameters
from vesselhex.mesh.hexmesh import HexMesh
from vesselhex.mesh.tfi import edge_linear, edge_quadratic, hex_interior_kji, quad_coons, quad_parameters
from vesselhex.quality import jacobian_extremes
from vesselhex.mesh.topology import (
    FACE_AXIS,
    FACE_INWARD,
    FACE_SIDE,
    Topology,
    format_ids,
    block_node_ids,
    build_topology,
)

ProgressFn = Callable[[str, float], None]

# Blocks whose worst element has (min det J / max det J at its nodes) below RELAX_RATIO, and
# RELAX_LAYERS layers of blocks around them, get their interior nodes re-placed by the harmonic
# extension of the wall displacement (see _extend_wall_displacement).
RELAX_RATIO = 0.1
RELAX_LAYERS = 1
RELAX_RTOL, RELAX_MAXITER = 1e-3, 2000  # conjugate gradients on the extension (Jacobi preconditioned); node placement needs no more than 1e-3
RELAX_FINE_ITER = RELAX_MAXITER  # p > 1: CG iterations on the full lattice after the corner-lattice solve (0: its
# interpolation only: SynthAorta case 1, p=3 n_el=12 mesh stage 11 s -> 6 s, but p=3 n_el=6 folds 156 elements, not 142)
CHUNK_NODES = 2_000_000  # block nodes per chunk (bounds the float temporaries to ~100 MB)
PHASES = ("topology", "edges", "faces", "projection", "interiors", "connectivity")


def generate_mesh(
    blocks: BlockStructure,
    surface: ImplicitSurface | None,
    order: int = 1,
    n_el: int = 1,
    distribution: Distribution | EdgeDistributions | None = None,
    tol: float = 1e-9,
    progress: ProgressFn | None = None,
) -> HexMesh:
    """Fill every block with n_el^3 Lagrange hexahedra of order `order`.

    blocks:       the block structure (wall vertices on `surface`, within tolerance).
    surface:      implicit wall surface; may be None only when no block face is tagged wall.
    distribution: node distribution along block edges (default uniform), one for all edges or a
                  per-edge choice (EdgeDistributions).
    tol:          projection tolerance relative to the local radius (blocks.vertex_scale).
    progress:     optional callback progress(phase, fraction in [0, 1]); phases are PHASES.
    Returns a HexMesh (tensor-lexicographic nodes), boundary quads for every wall / cap block face,
    oriented outward. Raises MeshingError for a non-conforming structure or failed projections.
    """
    if int(order) != order or order < 1:
        raise OptionError(f"mesh order must be an integer >= 1, got {order}")
    if int(n_el) != n_el or n_el < 1:
        raise OptionError(f"elements per block edge must be an integer >= 1, got {n_el}")
    if not (np.isfinite(tol) and tol > 0):
        raise OptionError(f"projection tolerance must be positive, got {tol}")
    order, n_el = int(order), int(n_el)
    report = progress or (lambda phase, fraction: None)

    report("topology", 0.0)
    topo = build_topology(blocks)
    n = n_el * order + 1
    lay = topo.layout(n)
    verts = np.asarray(blocks.vertices, dtype=np.float64)
    vscale = np.asarray(blocks.vertex_scale, dtype=np.float64)
    if vscale.shape != (verts.shape[0],) or not np.all(np.isfinite(vscale[topo.vertex_ids])) or np.any(
        vscale[topo.vertex_ids] <= 0
    ):
        raise MeshingError("vertex_scale must give a positive, finite radius for every block vertex")
    cap_normal = np.asarray(blocks.cap_normal, dtype=np.float64).reshape(-1, 3)
    cap_normal = cap_normal / np.maximum(np.linalg.norm(cap_normal, axis=1, keepdims=True), 1e-300)
    if surface is None and np.any(topo.face_wall):
        raise OptionError("the block structure has wall faces but no surface was given")
    proj = _Projector(surface, tol, topo)
    report("topology", 1.0)

    points = np.empty((lay.n_nodes, 3), dtype=np.float64)

    # --- vertices and edges
    report("edges", 0.0)
    verts = verts.copy()
    wv = np.flatnonzero(topo.vertex_wall)
    if wv.size:
        verts[wv] = proj.project(verts[wv], vscale[wv], topo.vertex_cap[wv], cap_normal, "vertices",
                                 _vertex_blocks(topo, wv))
    points[: topo.n_used_vertices] = verts[topo.vertex_ids]

    tpar = edge_parameters(distribution, topo, blocks, n_el, order)  # (ne, n), canonical direction
    e0, e1 = topo.edges[:, 0], topo.edges[:, 1]
    x0, x1 = verts[e0], verts[e1]
    epts = edge_linear(x0, x1, tpar)
    escale = vscale[e0][:, None] * (1.0 - tpar) + vscale[e1][:, None] * tpar
    we = np.flatnonzero(topo.edge_wall)
    if we.size and n > 2:
        cap = topo.edge_cap[we]
        where = lambda bad: _edge_blocks(topo, we[bad])  # noqa: E731
        # project along the surface normal (averaged over the ends, made normal to the curve):
        # closest-point projection would slide nodes along long, strongly curved edges
        g0, g1 = _unit_normals(surface, x0[we]), _unit_normals(surface, x1[we])
        chord = x1[we] - x0[we]
        mid = proj.project(0.5 * (x0[we] + x1[we]), 0.5 * (vscale[e0[we]] + vscale[e1[we]]), cap,
                           cap_normal, "wall edge midpoints", where,
                           directions=_normal_to(g0 + g1, chord),
                           inside=lambda bad: _edge_block_centres(topo, verts, we[bad]))
        curve = edge_quadratic(x0[we], mid, x1[we], tpar[we])  # (nw, n, 3)
        inner = curve[:, 1:-1].reshape(-1, 3)
        m = n - 2
        rep = np.repeat(np.arange(we.size), m)
        tt = tpar[we, 1:-1][..., None]
        tangent = (4 * tt - 3) * x0[we][:, None] + (4 - 8 * tt) * mid[:, None] + (4 * tt - 1) * x1[we][:, None]
        nrm = (1 - tt) * g0[:, None] + tt * g1[:, None]
        inner = proj.project(inner, escale[we, 1:-1].ravel(), cap[rep], cap_normal, "wall edge nodes",
                             lambda bad: _edge_blocks(topo, we[rep[bad]]),
                             directions=_normal_to(nrm.reshape(-1, 3), tangent.reshape(-1, 3)))
        curve[:, 1:-1] = inner.reshape(we.size, m, 3)
        epts[we] = curve
    points[lay.edge_base: lay.face_base] = epts[:, 1:-1].reshape(-1, 3)
    report("edges", 1.0)

    # --- faces
    ids = block_node_ids(topo, n)  # (nb, n, n, n) [b, i, j, k]
    if n > 2:
        _faces(topo, lay, epts, tpar, points, report)
        _project_wall_faces(topo, lay, vscale, epts, tpar, points, proj, report)

    # --- block interiors and connectivity
    report("interiors", 0.0)
    _interiors(topo, ids, tpar, points, report)
    cells, cell_block, bfaces, bface_tag = _connectivity(topo, ids, blocks, order, n_el, report)
    if n > 2 and np.any(topo.face_wall):
        straight = lambda bsel: _straight_points(topo, lay, verts, tpar, ids, bsel)  # noqa: E731
        _extend_wall_displacement(topo, ids, cells, bfaces, points, straight, order, n_el)
    return HexMesh(
        points=points,
        cells=cells,
        order=order,
        cell_block=cell_block,
        bfaces=bfaces,
        bface_tag=bface_tag,
        tag_names=blocks.tag_names(),
    )


class _Projector:
    """Calls surface.project in groups (with / without a cap plane) and raises on failure."""

    def __init__(self, surface: ImplicitSurface | None, tol: float, topo: Topology) -> None:
        self.surface = surface
        self.tol = tol
        self.topo = topo
        self.seconds = 0.0

    def project(self, x, scale, cap, cap_normal, what, where, directions=None, inside=None) -> np.ndarray:
        """x (k, 3), scale (k,), cap (k,) cap index or -1 (rim: stay in that cap's plane).
        where: callable(bad mask) -> block ids, or an array of block ids per point.
        inside: optional callable(bad mask) -> (m, 3) points inside the vessel: a point that does not
        converge (e.g. outside a convolution surface's support, where the field has no gradient)
        is then placed where the ray from its inside point through it crosses the wall."""
        t0 = time.perf_counter()
        out = np.empty_like(x)
        ok = np.ones(x.shape[0], dtype=bool)
        res = np.zeros(x.shape[0])
        for in_plane in (False, True):
            sel = np.flatnonzero((cap >= 0) == in_plane)
            if sel.size == 0:
                continue
            normals = cap_normal[cap[sel]] if in_plane else None
            if directions is not None and not in_plane:
                p = directional_project(self.surface, x[sel], directions[sel], scale=scale[sel], tol=self.tol)
            else:
                p = self.surface.project(x[sel], scale=scale[sel], plane_normal=normals, tol=self.tol)
            pts = np.asarray(p.points, dtype=np.float64)
            out[sel] = pts
            good = p.placed(scale[sel])
            ok[sel] = good
            res[sel] = np.asarray(p.residual, dtype=np.float64) / scale[sel]
        if inside is not None and not ok.all() and self.surface is not None:
            bad = np.flatnonzero(~ok & (cap < 0))
            o = inside(~ok & (cap < 0))
            t, hit = ray_to_surface(self.surface, o, x[bad] - o, 3.0)
            out[bad[hit]] = o[hit] + t[hit, None] * (x[bad[hit]] - o[hit])
            ok[bad[hit]] = True
        self.seconds += time.perf_counter() - t0
        if not ok.all():
            bad = ~ok
            blocks = where(bad) if callable(where) else np.asarray(where)[bad]
            worst = np.nanmax(np.where(bad, res, -np.inf))
            raise MeshingError(
                f"projection onto the surface did not converge for {int(bad.sum())} of {bad.size} {what} "
                f"(worst residual {worst:.3g} x local radius) in blocks {format_ids(blocks)}"
            )
        return out


def _vertex_blocks(topo: Topology, verts: np.ndarray) -> Callable:
    def where(bad: np.ndarray) -> np.ndarray:
        return np.flatnonzero(np.isin(topo.block_corners, verts[bad]).any(axis=1))

    return where


def _edge_block_centres(topo: Topology, verts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(len(edges), 3) corner centroid of one block holding each edge."""
    b_idx, _, k_idx = np.nonzero(topo.block_edges[:, :, None] == edges[None, None, :])
    first = np.zeros(edges.size, dtype=np.int64)
    first[k_idx[::-1]] = b_idx[::-1]
    return verts[topo.block_corners[first]].mean(axis=1)


def _edge_blocks(topo: Topology, edges: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.isin(topo.block_edges, edges).any(axis=1))


def _face_edges(topo: Topology, epts: np.ndarray, tpar: np.ndarray, fs: np.ndarray):
    """Boundary curves (nfc, 4, n, 3) and parameters (nfc, 4, n) of faces fs in canonical frame."""
    ge = topo.face_edges[fs]
    flip = topo.face_edge_flip[fs]
    ex = epts[ge]
    et = tpar[ge]
    ex = np.where(flip[:, :, None, None], ex[:, :, ::-1], ex)
    et = np.where(flip[:, :, None], 1.0 - et[:, :, ::-1], et)
    return ex, et


def _faces(topo, lay, epts, tpar, points, report, fsel: np.ndarray | None = None) -> None:
    """Face interior nodes by the Coons patch (canonical frame, I fastest in the node range), for
    every face or only the faces fsel."""
    report("faces", 0.0)
    n = lay.n_edge
    m = n - 2
    nf = topo.n_faces if fsel is None else fsel.size
    chunk = max(1, CHUNK_NODES // (n * n))
    for f0 in range(0, nf, chunk):
        fs = np.arange(f0, min(nf, f0 + chunk)) if fsel is None else fsel[f0: f0 + chunk]
        ex, et = _face_edges(topo, epts, tpar, fs)
        r, s = quad_parameters(et[:, 0], et[:, 2], et[:, 3], et[:, 1])
        fx = quad_coons(ex, r, s)  # (nfc, n, n, 3) [f, I, J]
        fx = fx[:, 1:-1, 1:-1].transpose(0, 2, 1, 3).reshape(-1, 3)
        if fsel is None:
            start = lay.face_base + f0 * m * m
            points[start: start + fs.size * m * m] = fx
        else:
            points[(lay.face_base + fs[:, None] * m * m + np.arange(m * m)[None, :]).ravel()] = fx
        report("faces", min(1.0, (f0 + fs.size) / nf))
    report("faces", 1.0)


def _project_wall_faces(topo, lay, vscale, epts, tpar, points, proj, report) -> None:
    """Project the interior nodes of every wall face onto the surface (in place in points)."""
    report("projection", 0.0)
    n = lay.n_edge
    m = n - 2
    wall = np.flatnonzero(topo.face_wall)
    chunk = max(1, CHUNK_NODES // (n * n))
    for w0 in range(0, wall.size, chunk):
        fs = wall[w0: w0 + chunk]
        _, et = _face_edges(topo, epts, tpar, fs)
        r, s = quad_parameters(et[:, 0], et[:, 2], et[:, 3], et[:, 1])
        # node range order is [f, J, I]
        rr = r[:, 1:-1, 1:-1].transpose(0, 2, 1)
        ss = s[:, 1:-1, 1:-1].transpose(0, 2, 1)
        c = vscale[topo.faces[fs]][:, :, None, None]  # (nfc, 4, 1, 1) canonical corners
        sc = ((1 - rr) * (1 - ss) * c[:, 0] + rr * (1 - ss) * c[:, 1] + rr * ss * c[:, 2]
              + (1 - rr) * ss * c[:, 3])
        idx = (lay.face_base + fs[:, None] * m * m + np.arange(m * m)[None, :]).ravel()
        owner = np.repeat(topo.face_blocks[fs, 0], m * m)
        normals = _patch_normals(points, lay, fs)
        points[idx] = proj.project(points[idx], sc.ravel(), np.full(idx.size, -1), np.zeros((0, 3)),
                                   "wall face nodes", owner, directions=normals)
        report("projection", min(1.0, (w0 + fs.size) / wall.size))
    report("projection", 1.0)


def _unit_normals(surface, x: np.ndarray) -> np.ndarray:
    g = np.asarray(surface.gradient(x), dtype=np.float64)
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)


def _normal_to(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Component of v (k, 3) normal to t (k, 3)."""
    tu = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    return v - np.sum(v * tu, axis=1, keepdims=True) * tu


def _patch_normals(points, lay, fs) -> np.ndarray | None:
    """(len(fs) * m * m, 3) normals of the transfinite wall patches at their interior nodes (central
    differences on the interior node grid); None when a face has a single interior node."""
    m = lay.n_edge - 2
    if m < 2:
        return None
    inner = points[lay.face_base + fs[:, None] * m * m + np.arange(m * m)[None, :]].reshape(-1, m, m, 3)
    nrm = np.cross(np.gradient(inner, axis=2), np.gradient(inner, axis=1))
    return nrm.reshape(-1, 3)


def _block_axis_params(topo: Topology, tpar: np.ndarray, sel: np.ndarray) -> list[np.ndarray]:
    """[r, s, t], each (nbc, n): mean of the four parallel edges' parameters in local direction."""
    out = []
    for axis in range(3):
        acc = 0.0
        for e in range(4 * axis, 4 * axis + 4):
            t = tpar[topo.block_edges[sel, e]]
            acc = acc + np.where(topo.block_edge_flip[sel, e][:, None], 1.0 - t[:, ::-1], t)
        out.append(acc / 4.0)
    return out


def _interiors(topo, ids_all, tpar, points, report, bsel: np.ndarray | None = None) -> None:
    """Block interior nodes by hex transfinite interpolation, chunked over blocks (every block, or
    only the blocks bsel; ids_all holds every block's node ids)."""
    n = ids_all.shape[1]
    m = n - 2
    blocks = np.arange(topo.n_blocks) if bsel is None else np.asarray(bsel)
    nb = blocks.size
    lay = topo.layout(n)
    if m > 0:
        chunk = max(1, CHUNK_NODES // n**3)
        for b0 in range(0, nb, chunk):
            sel = blocks[b0: b0 + chunk]
            ids = ids_all[sel]
            faces = []
            for f in range(6):
                idx = [slice(None)] * 4
                idx[1 + FACE_AXIS[f]] = 0 if FACE_SIDE[f] == 0 else n - 1
                faces.append(points[ids[tuple(idx)]])
            r, s, t = _block_axis_params(topo, tpar, sel)
            x = hex_interior_kji(faces, r, s, t)  # (3, nbc, k, j, i)
            if bsel is None:
                start = lay.block_base + b0 * m**3
                points[start: start + sel.size * m**3].T[...] = x.reshape(3, -1)
            else:
                rows = (lay.block_base + sel[:, None] * m**3 + np.arange(m**3)[None, :]).ravel()
                points[rows] = x.reshape(3, -1).T
            report("interiors", min(1.0, (b0 + sel.size) / nb))
    report("interiors", 1.0)


def _straight_points(topo, lay, verts, tpar, ids, bsel: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) node positions of the uncurved mesh: straight edges, Coons faces, TFI interiors; with
    bsel, only the nodes of those blocks are filled (the rest of the array is left unset, and the
    pages never touched cost no memory)."""
    out = np.empty((lay.n_nodes, 3))
    out[: topo.n_used_vertices] = verts[topo.vertex_ids]
    epts = edge_linear(verts[topo.edges[:, 0]], verts[topo.edges[:, 1]], tpar)
    out[lay.edge_base: lay.face_base] = epts[:, 1:-1].reshape(-1, 3)
    quiet = lambda phase, fraction: None  # noqa: E731
    fsel = None if bsel is None else np.unique(topo.block_faces[bsel])
    _faces(topo, lay, epts, tpar, out, quiet, fsel)
    _interiors(topo, ids, tpar, out, quiet, bsel)
    return out


def _extend_wall_displacement(topo, ids, cells, bfaces, points, straight, p, n_el) -> int:
    """Re-place the interior nodes of badly shaped blocks next to the wall (in place in points).

    The hex TFI takes a wall face's displacement (curved wall minus its straight-sided version) to
    zero across one block. Where the wall is concave and the block thin (junction saddles), the
    displaced wall then comes as close to the opposite block face as the block is thick and the
    elements fold, at any order and refinement. Here the displacement d = x - x_straight is
    instead extended into the blocks around such places harmonically in physical space
    (graph Laplacian of the node lattice with weights 1 / |edge|^2 of the straight mesh), so it
    decays over the length of the wall's bump rather than over the block's thickness. Wall and cap
    nodes, and nodes shared with blocks outside the region, keep their positions; the mesh
    boundary, hence the volume, is unchanged.

    Cost: only the region's blocks are touched (straight positions, lattice, solve). The system is
    first solved on the lattice of element corners (p^3 times fewer nodes, p times fewer CG
    iterations), whose solution, interpolated, starts the conjugate gradients on the full lattice:
    they then only remove the error at the scale of one element. Returns the number of moved nodes.
    """
    nb = topo.n_blocks
    per = n_el**3
    _, dmin, dmax = jacobian_extremes((points, cells, p))
    ratio_el = _ratio(dmin, dmax)
    ratio = ratio_el.reshape(nb, per).min(axis=1)
    flagged = ratio < RELAX_RATIO
    if not flagged.any():
        return 0
    region = flagged.copy()
    for _ in range(RELAX_LAYERS):
        mark = np.zeros(topo.n_vertices_total, dtype=bool)
        mark[topo.block_corners[region]] = True
        region = mark[topo.block_corners].any(axis=1)
    rb = np.flatnonzero(region)
    n, N = ids.shape[1], points.shape[0]
    rids = ids[rb]  # (nbr, n, n, n)
    fixed = np.zeros(N, dtype=bool)
    fixed[bfaces.ravel()] = True
    mark = np.zeros(topo.n_vertices_total, dtype=bool)
    mark[topo.block_corners[rb]] = True
    ring = ids[np.flatnonzero(~region & mark[topo.block_corners].any(axis=1))]
    for f in range(6):  # nodes shared with the blocks around the region lie on their faces
        idx: list = [slice(None)] * 4
        idx[1 + FACE_AXIS[f]] = 0 if FACE_SIDE[f] == 0 else n - 1
        fixed[ring[tuple(idx)].ravel()] = True
    inr = np.zeros(N, dtype=bool)
    inr[rids.ravel()] = True
    del ring
    free, fix = np.flatnonzero(inr & ~fixed), np.flatnonzero(inr & fixed)
    del inr, fixed
    if free.size == 0:
        return 0
    nf = free.size
    loc = np.full(N, -1, dtype=np.int32 if N < 2**31 else np.int64)
    loc[free] = np.arange(nf)
    loc[fix] = nf + np.arange(fix.size)
    nodes = np.concatenate([free, fix])  # local numbering: free nodes first
    lin = straight(rb)
    X = lin[nodes]
    d = points[nodes] - X
    del lin
    lat = loc[rids]
    del rids, loc
    # corner lattice first; its solution (interpolated) starts the full one
    sol = d.copy()
    if p > 1:
        coarse = lat[:, ::p, ::p, ::p]
        _harmonic(coarse, X, nf, sol, RELAX_MAXITER)
        P = _prolongation(n_el, p)
        start = np.empty_like(sol)
        step = max(1, CHUNK_NODES // n**3)
        for b0 in range(0, lat.shape[0], step):
            c = sol[coarse[b0: b0 + step]]  # (nbc, c, c, c, 3)
            start[lat[b0: b0 + step]] = np.einsum("ia,jb,kc,mabcd->mijkd", P, P, P, c, optimize=True)
        sol[:nf] = start[:nf]
        del start
    if p == 1 or RELAX_FINE_ITER:
        _harmonic(lat, X, nf, sol, RELAX_MAXITER if p == 1 else RELAX_FINE_ITER)
    del lat
    moved = free
    old = points[moved].copy()
    points[moved] = X[:nf] + sol[:nf]
    rcells = cells.reshape(nb, per, -1)[rb].reshape(-1, cells.shape[1])
    _, dmin2, dmax2 = jacobian_extremes((points, rcells, p))
    before, after = ratio_el.reshape(nb, per)[rb].ravel(), _ratio(dmin2, dmax2)
    # kept if fewer elements fold (sampled at the nodes), or as many and the worst is better
    if (np.count_nonzero(after <= 0), -after.min()) >= (np.count_nonzero(before <= 0), -before.min()):
        points[moved] = old
        return 0
    return int(moved.size)


def _prolongation(n_el: int, p: int) -> np.ndarray:
    """(n_el p + 1, n_el + 1) linear interpolation from element corners to the node lattice of a
    block edge (equispaced within each element: only a starting guess)."""
    n = n_el * p + 1
    i = np.arange(n)
    a = np.minimum(i // p, n_el - 1)
    t = (i - a * p) / p
    P = np.zeros((n, n_el + 1))
    P[i, a] += 1.0 - t
    P[i, a + 1] += t
    return P


def _harmonic(lat: np.ndarray, X: np.ndarray, nf: int, d: np.ndarray, maxiter: int) -> int:
    """Solve the graph Laplace equation of the lattice `lat` (nb, c, c, c) (node indices into
    X (k, 3) and d (k, 3); indices < nf are free, the others fixed) with weights 1 / |edge|^2
    of X, for d (in place at the free nodes of the lattice; d's values there start the
    iteration). Jacobi-preconditioned conjugate gradients on the three components at once, to
    RELAX_RTOL or maxiter iterations. Returns the number of iterations."""
    k = X.shape[0]
    mask = np.zeros(k, dtype=bool)
    mask[lat.ravel()] = True
    used = np.flatnonzero(mask)  # sorted: free nodes (< nf) first
    del mask
    nfc = int(np.searchsorted(used, nf))
    if nfc == 0:
        return 0
    cl = np.full(k, -1, dtype=lat.dtype)
    cl[used] = np.arange(used.size)
    g = cl[lat]
    del cl
    lo, hi = [], []
    for ax in range(1, 4):
        s0 = [slice(None)] * 4
        s1 = [slice(None)] * 4
        s0[ax], s1[ax] = slice(0, -1), slice(1, None)
        u, v = g[tuple(s0)].ravel(), g[tuple(s1)].ravel()
        lo.append(np.minimum(u, v))
        hi.append(np.maximum(u, v))
    lo, hi = np.concatenate(lo), np.concatenate(hi)
    m = used.size
    # edges shared by neighbouring blocks appear once per block: the CSR structure dedups them
    U = sp.csr_matrix((np.ones(lo.size, dtype=np.float32), (lo, hi)), shape=(m, m))
    del lo, hi
    rows = np.repeat(np.arange(m, dtype=U.indices.dtype), np.diff(U.indptr))
    Xu = X[used]
    U.data = (1.0 / np.maximum(np.sum((Xu[rows] - Xu[U.indices]) ** 2, axis=1), 1e-300))
    del rows, Xu
    W = (U + U.T).tocsr()
    del U
    deg = np.asarray(W.sum(axis=1)).ravel()[:nfc]
    Wff = W[:nfc, :nfc]
    rhs = W[:nfc, nfc:] @ d[used[nfc:]]
    del W
    x = np.ascontiguousarray(d[used[:nfc]])
    tol2 = (RELAX_RTOL * np.linalg.norm(rhs, axis=0)) ** 2
    it = _pcg(Wff.indptr, Wff.indices, Wff.data, deg, np.ascontiguousarray(rhs), x, tol2, maxiter)
    d[used[:nfc]] = x
    return it


@njit(cache=True, inline="always")
def _row_times(indptr, indices, data, deg, v, i):  # pragma: no cover (compiled)
    """Row i of (diag(deg) - W) v for the three columns of v."""
    s0 = deg[i] * v[i, 0]
    s1 = deg[i] * v[i, 1]
    s2 = deg[i] * v[i, 2]
    for k in range(indptr[i], indptr[i + 1]):
        w = data[k]
        j = indices[k]
        s0 -= w * v[j, 0]
        s1 -= w * v[j, 1]
        s2 -= w * v[j, 2]
    return s0, s1, s2


@njit(parallel=True, cache=True)
def _pcg(indptr, indices, data, deg, b, x, tol2, maxiter):  # pragma: no cover (compiled)
    """Jacobi-preconditioned conjugate gradients for (diag(deg) - W) x = b on the three columns
    of b (k, 3) at once, in place in x (the start); W (CSR indptr, indices, data) holds the
    off-diagonal weights. Stops when every column's |r|^2 is below tol2 (3,); returns the
    number of iterations. Fused loops: one pass over the matrix and two over the vectors per
    iteration, no temporaries."""
    n = b.shape[0]
    r = np.empty_like(b)
    q = np.empty_like(b)
    Aq = np.empty_like(b)
    rz0 = rz1 = rz2 = 0.0
    rr0 = rr1 = rr2 = 0.0
    for i in prange(n):
        s0, s1, s2 = _row_times(indptr, indices, data, deg, x, i)
        e0 = b[i, 0] - s0
        e1 = b[i, 1] - s1
        e2 = b[i, 2] - s2
        r[i, 0] = e0
        r[i, 1] = e1
        r[i, 2] = e2
        q[i, 0] = e0 / deg[i]
        q[i, 1] = e1 / deg[i]
        q[i, 2] = e2 / deg[i]
        rz0 += e0 * e0 / deg[i]
        rz1 += e1 * e1 / deg[i]
        rz2 += e2 * e2 / deg[i]
        rr0 += e0 * e0
        rr1 += e1 * e1
        rr2 += e2 * e2
    it = 0
    while it < maxiter and not (rr0 <= tol2[0] and rr1 <= tol2[1] and rr2 <= tol2[2]):
        p0 = p1 = p2 = 0.0
        for i in prange(n):
            s0, s1, s2 = _row_times(indptr, indices, data, deg, q, i)
            Aq[i, 0] = s0
            Aq[i, 1] = s1
            Aq[i, 2] = s2
            p0 += q[i, 0] * s0
            p1 += q[i, 1] * s1
            p2 += q[i, 2] * s2
        a0 = rz0 / p0 if p0 > 0 else 0.0
        a1 = rz1 / p1 if p1 > 0 else 0.0
        a2 = rz2 / p2 if p2 > 0 else 0.0
        n0 = n1 = n2 = 0.0
        rr0 = rr1 = rr2 = 0.0
        for i in prange(n):
            x[i, 0] += a0 * q[i, 0]
            x[i, 1] += a1 * q[i, 1]
            x[i, 2] += a2 * q[i, 2]
            e0 = r[i, 0] - a0 * Aq[i, 0]
            e1 = r[i, 1] - a1 * Aq[i, 1]
            e2 = r[i, 2] - a2 * Aq[i, 2]
            r[i, 0] = e0
            r[i, 1] = e1
            r[i, 2] = e2
            n0 += e0 * e0 / deg[i]
            n1 += e1 * e1 / deg[i]
            n2 += e2 * e2 / deg[i]
            rr0 += e0 * e0
            rr1 += e1 * e1
            rr2 += e2 * e2
        b0 = n0 / rz0 if rz0 > 0 else 0.0
        b1 = n1 / rz1 if rz1 > 0 else 0.0
        b2 = n2 / rz2 if rz2 > 0 else 0.0
        for i in prange(n):
            q[i, 0] = r[i, 0] / deg[i] + b0 * q[i, 0]
            q[i, 1] = r[i, 1] / deg[i] + b1 * q[i, 1]
            q[i, 2] = r[i, 2] / deg[i] + b2 * q[i, 2]
        rz0, rz1, rz2 = n0, n1, n2
        it += 1
    return it


def _ratio(dmin: np.ndarray, dmax: np.ndarray) -> np.ndarray:
    """min det J / max det J per element (-1 where max det J <= 0)."""
    ok = dmax > 0
    return np.where(ok, dmin / np.where(ok, dmax, 1.0), -1.0)


def _connectivity(topo, ids, blocks, p, n_el, report):
    """Cells (nb*n_el^3, (p+1)^3) and outward boundary quads of every tagged block face.

    ids: (nb, n, n, n) block node ids [b, i, j, k]. Gathers use flat indices (np.take), which is
    several times faster than numpy's multi-array fancy indexing.
    """
    report("connectivity", 0.0)
    nb, n = ids.shape[0], ids.shape[1]
    tags = np.asarray(blocks.face_tags)
    q = np.arange(p + 1)
    e = np.arange(n_el) * p
    # cell dims (ek, ej, ei, c, b, a) -> node (i, j, k) = (ei*p + a, ej*p + b, ek*p + c)
    I = (e[None, None, :, None, None, None] + q[None, None, None, None, None, :])
    J = (e[None, :, None, None, None, None] + q[None, None, None, None, :, None])
    K = (e[:, None, None, None, None, None] + q[None, None, None, :, None, None])
    lin = ((I * n + J) * n + K).ravel()
    cells = np.take(ids.reshape(nb, n**3), lin, axis=1).reshape(nb * n_el**3, (p + 1) ** 3)
    # quad dims (eb, ea, qb, qa) -> face node (a, b)
    QA = e[None, :, None, None] + q[None, None, None, :]
    QB = e[:, None, None, None] + q[None, None, :, None]
    qlin = (QA * n + QB).ravel()
    qlin_t = (QB * n + QA).ravel()  # transposed: faces whose (a x b) points into the block
    bfaces, btags = [], []
    for f in range(6):
        bsel = np.flatnonzero(tags[:, f] != FACE_INTERIOR)
        if bsel.size == 0:
            continue
        idx: list = [bsel, slice(None), slice(None), slice(None)]
        idx[1 + FACE_AXIS[f]] = 0 if FACE_SIDE[f] == 0 else n - 1
        fa = ids[tuple(idx)].reshape(bsel.size, n * n)  # [a, b] (remaining axes in order)
        bfaces.append(np.take(fa, qlin_t if FACE_INWARD[f] else qlin, axis=1).reshape(-1, (p + 1) ** 2))
        btags.append(np.repeat(tags[bsel, f].astype(np.int32), n_el**2))
    cell_block = np.repeat(np.arange(nb, dtype=np.int32), n_el**3)
    bf = np.concatenate(bfaces) if bfaces else np.zeros((0, (p + 1) ** 2), dtype=ids.dtype)
    bt = np.concatenate(btags) if btags else np.zeros(0, dtype=np.int32)
    report("connectivity", 1.0)
    return cells, cell_block, bf, bt

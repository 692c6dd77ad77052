"""Mesh generation from block structures: numbering, conformity, geometry, convergence, errors."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from blockfactory import CylinderSurface, cube_blocks, cylinder_blocks, cylinder_surface, shuffle_blocks
from vesselhex.blocks.structure import FACE_CAP0, FACE_WALL, HEX_EDGES, HEX_FACES
from vesselhex.errors import MeshingError, OptionError
from vesselhex.implicit.base import Projection
from vesselhex.mesh.distribution import (
    Distribution,
    EdgeDistributions,
    UNIFORM,
    geometric_breakpoints,
    node_parameters,
)
from vesselhex.mesh.generate import generate_mesh
from vesselhex.mesh.tfi import edge_linear, hex_interior, quad_coons, quad_parameters
from vesselhex.mesh.topology import CORNER_COORDS, build_topology

R, L = 1.0, 1.5


# ---------------------------------------------------------------- helpers (independent of the code)
def lagrange_1d(p: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Equispaced Lagrange basis on [0,1] and its derivative at points x: (nx, p+1) each."""
    nodes = np.linspace(0, 1, p + 1)
    val = np.ones((x.size, p + 1))
    der = np.zeros((x.size, p + 1))
    for a in range(p + 1):
        others = [b for b in range(p + 1) if b != a]
        for b in others:
            val[:, a] *= (x - nodes[b]) / (nodes[a] - nodes[b])
        for c in others:
            term = np.full(x.size, 1.0 / (nodes[a] - nodes[c]))
            for b in others:
                if b != c:
                    term *= (x - nodes[b]) / (nodes[a] - nodes[b])
            der[:, a] += term
    return val, der


def jacobian_dets(mesh, x: np.ndarray) -> np.ndarray:
    """det J of every cell at the tensor points x^3: (ne, nx, nx, nx)."""
    p = mesh.order
    X = mesh.points[mesh.cells].reshape(-1, p + 1, p + 1, p + 1, 3)  # [e, c(k), b(j), a(i), d]
    v, d = lagrange_1d(p, x)
    gx = np.einsum("ia,jb,kc,ecbad->eijkd", d, v, v, X)
    gy = np.einsum("ia,jb,kc,ecbad->eijkd", v, d, v, X)
    gz = np.einsum("ia,jb,kc,ecbad->eijkd", v, v, d, X)
    return np.einsum("...d,...d->...", np.cross(gx, gy), gz)


def volume(mesh) -> float:
    g, w = np.polynomial.legendre.leggauss(mesh.order + 2)
    g, w = 0.5 * (g + 1), 0.5 * w
    det = jacobian_dets(mesh, g)
    return float(np.einsum("eijk,i,j,k->", det, w, w, w))


def cell_faces(mesh, full: bool) -> np.ndarray:
    """(ne*6, k) sorted node ids of every cell face (corners only, or all face nodes)."""
    p = mesh.order
    C = mesh.cells.reshape(-1, p + 1, p + 1, p + 1)  # [e, k, j, i]
    sl = [C[:, :, :, 0], C[:, :, :, p], C[:, :, 0, :], C[:, :, p, :], C[:, 0], C[:, p]]
    out = []
    for f in sl:
        if not full:
            f = f[:, [0, 0, p, p], [0, p, 0, p]]
        out.append(np.sort(f.reshape(f.shape[0], -1), axis=1))
    return np.concatenate(out)


def quad_nodes(mesh, full: bool) -> np.ndarray:
    p = mesh.order
    Q = mesh.bfaces.reshape(-1, p + 1, p + 1)
    if not full:
        Q = Q[:, [0, 0, p, p], [0, p, 0, p]]
    return np.sort(Q.reshape(Q.shape[0], -1), axis=1)


def analytic_cylinder_nodes(ns: int, n: int) -> int:
    """Node count of the O-grid cylinder from its entity counts (8 vertices, 12 planar edges and
    5 planar faces per section; 8 axial edges, 12 axial faces and 5 blocks per slab)."""
    m = n - 2
    nv = 8 * (ns + 1)
    ne = 12 * (ns + 1) + 8 * ns
    nf = 5 * (ns + 1) + 12 * ns
    return nv + ne * m + nf * m * m + 5 * ns * m**3


# ---------------------------------------------------------------- distribution and maps
def test_block_conventions_match_corner_coordinates():
    ab = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
    axes = [(1, 2), (1, 2), (0, 2), (0, 2), (0, 1), (0, 1)]
    for f in range(6):
        c = CORNER_COORDS[HEX_FACES[f]]
        assert np.array_equal(c[:, list(axes[f])], ab)
    d = CORNER_COORDS[HEX_EDGES[:, 1]] - CORNER_COORDS[HEX_EDGES[:, 0]]
    assert np.all(d.sum(axis=1) == 1) and np.all(d >= 0)


def test_node_parameters_uniform_and_graded():
    assert np.allclose(node_parameters(4, 3), np.linspace(0, 1, 13))
    t = Distribution(geometric_breakpoints(0.5))(3, 2)
    b = np.array([0, 4, 6, 7]) / 7.0  # element lengths 4:2:1
    assert np.allclose(t[::2], b)
    assert np.allclose(t[1::2], 0.5 * (b[:-1] + b[1:]))  # nodes equispaced inside each element
    with pytest.raises(OptionError):
        Distribution(lambda n: np.linspace(1, 0, n + 1))(3, 1)
    with pytest.raises(OptionError):
        node_parameters(0, 1)


def test_coons_and_hex_tfi_reproduce_affine_maps_with_graded_parameters():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    t = Distribution(geometric_breakpoints(0.6))(3, 2)  # 7 graded parameters
    n = t.size
    f = lambda u: u @ A.T + 0.3  # noqa: E731  affine map
    # quad in the plane z=0 of the reference cube, edges with the graded parameters
    z0 = np.zeros(n)
    edges = np.stack([
        f(np.column_stack([t, z0, z0])), f(np.column_stack([z0 + 1, t, z0])),
        f(np.column_stack([t, z0 + 1, z0])), f(np.column_stack([z0, t, z0])),
    ])[None]
    tt = np.broadcast_to(t, (1, n))
    r, s = quad_parameters(tt, tt, tt, tt)
    q = quad_coons(edges, r, s)[0]
    T1, T2 = np.meshgrid(t, t, indexing="ij")
    assert np.allclose(q, f(np.stack([T1, T2, 0 * T1], axis=-1)), atol=1e-13)
    # hex from its 6 faces
    G = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1)
    X = f(G)
    faces = [X[0], X[-1], X[:, 0], X[:, -1], X[:, :, 0], X[:, :, -1]]
    out = hex_interior([fc[None] for fc in faces], tt, tt, tt)[0]
    assert np.allclose(out, X[1:-1, 1:-1, 1:-1], atol=1e-13)
    assert np.allclose(edge_linear(X[None, 0, 0, 0], X[None, -1, 0, 0], t)[0], X[:, 0, 0], atol=1e-13)


# ---------------------------------------------------------------- numbering and conformity
@pytest.mark.parametrize("order,n_el", [(1, 1), (1, 2), (2, 2), (3, 1), (3, 2)])
@pytest.mark.parametrize("case", ["cube", "cylinder"])
def test_conformity_node_count_and_unique_nodes(case, order, n_el):
    if case == "cube":
        blocks = shuffle_blocks(cube_blocks(2, warp=0.1), seed=order + 10 * n_el)
        surface = None
        n_expected = (2 * n_el * order + 1) ** 3
    else:
        blocks = shuffle_blocks(cylinder_blocks(R, L, 2), seed=order + 10 * n_el)
        surface = cylinder_surface(R)
        n_expected = analytic_cylinder_nodes(2, n_el * order + 1)
    mesh = generate_mesh(blocks, surface, order=order, n_el=n_el)
    assert mesh.n_points == n_expected
    assert mesh.cells.dtype == np.int32 and mesh.bfaces.dtype == np.int32
    assert mesh.n_cells == blocks.n_blocks * n_el**3
    assert np.array_equal(np.unique(mesh.cell_block), np.arange(blocks.n_blocks))
    used = np.zeros(mesh.n_points, dtype=bool)
    used[mesh.cells.ravel()] = True
    assert used.all()
    # no two nodes at the same place: shared nodes were created once
    d, _ = cKDTree(mesh.points).query(mesh.points, k=2)
    assert d[:, 1].min() > 1e-6
    for full in (False, True):
        fa = cell_faces(mesh, full)
        u, cnt = np.unique(fa, axis=0, return_counts=True)
        assert cnt.max() == 2
        boundary = u[cnt == 1]
        q = quad_nodes(mesh, full)
        assert q.shape[0] == boundary.shape[0]
        assert np.array_equal(np.unique(q, axis=0), boundary)


def test_boundary_quads_point_outward_and_are_tagged():
    blocks = shuffle_blocks(cylinder_blocks(R, L, 2), seed=3)
    mesh = generate_mesh(blocks, cylinder_surface(R), order=2, n_el=2)
    p = mesh.order
    Q = mesh.points[mesh.bfaces].reshape(-1, p + 1, p + 1, 3)  # [f, b, a]
    da = Q[:, 0, -1] - Q[:, 0, 0]
    db = Q[:, -1, 0] - Q[:, 0, 0]
    nrm = np.cross(da, db)
    c = Q.reshape(-1, (p + 1) ** 2, 3).mean(axis=1)
    wall = mesh.bface_tag == FACE_WALL
    assert np.all(np.sum(nrm[wall, :2] * c[wall, :2], axis=1) > 0)
    assert np.all(nrm[mesh.bface_tag == FACE_CAP0, 2] < 0)
    assert np.all(nrm[mesh.bface_tag == FACE_CAP0 + 1, 2] > 0)
    assert set(np.unique(mesh.bface_tag)) == {FACE_WALL, FACE_CAP0, FACE_CAP0 + 1}
    assert mesh.tag_names == {1: "wall", 2: "inlet", 3: "outlet_1"}
    # cube: every side outward
    cm = generate_mesh(shuffle_blocks(cube_blocks(2), seed=5), None, order=3, n_el=1)
    Q = cm.points[cm.bfaces].reshape(-1, 4, 4, 3)
    nrm = np.cross(Q[:, 0, -1] - Q[:, 0, 0], Q[:, -1, 0] - Q[:, 0, 0])
    assert np.all(np.sum(nrm * (Q.mean(axis=(1, 2)) - 1.0), axis=1) > 0)


# ---------------------------------------------------------------- geometry
@pytest.mark.parametrize("order", [1, 2, 3])
def test_wall_on_surface_caps_planar_and_positive_jacobian(order):
    blocks = shuffle_blocks(cylinder_blocks(R, L, 2), seed=order)
    mesh = generate_mesh(blocks, cylinder_surface(R), order=order, n_el=3)
    w = np.unique(mesh.bfaces[mesh.bface_tag == FACE_WALL])
    assert np.abs(np.hypot(*mesh.points[w, :2].T) - R).max() <= 1e-9 * R
    c0 = np.unique(mesh.bfaces[mesh.bface_tag == FACE_CAP0])
    c1 = np.unique(mesh.bfaces[mesh.bface_tag == FACE_CAP0 + 1])
    assert np.abs(mesh.points[c0, 2]).max() <= 1e-12 * L
    assert np.abs(mesh.points[c1, 2] - L).max() <= 1e-12 * L
    nodes = np.linspace(0, 1, order + 1)
    assert jacobian_dets(mesh, nodes).min() > 0


def test_rim_nodes_stay_in_a_tilted_cap_plane():
    tilt = 0.4
    blocks = shuffle_blocks(cylinder_blocks(R, L, 2, tilt=tilt), seed=11)
    mesh = generate_mesh(blocks, cylinder_surface(R), order=3, n_el=2)
    c1 = np.unique(mesh.bfaces[mesh.bface_tag == FACE_CAP0 + 1])
    x = mesh.points[c1]
    assert np.abs(x[:, 2] - L - tilt * x[:, 0]).max() <= 1e-12 * L
    w = np.unique(mesh.bfaces[mesh.bface_tag == FACE_WALL])
    assert np.abs(np.hypot(*mesh.points[w, :2].T) - R).max() <= 1e-9 * R
    assert jacobian_dets(mesh, np.linspace(0, 1, 4)).min() > 0


def test_warped_cube_positive_jacobian_at_nodes():
    for order in (2, 3):
        mesh = generate_mesh(shuffle_blocks(cube_blocks(3, warp=0.25), seed=7), None, order=order, n_el=2)
        det = jacobian_dets(mesh, np.linspace(0, 1, order + 1))
        assert det.min() > 0
        assert volume(mesh) == pytest.approx(27.0, rel=1e-12)  # warp keeps the sides planar


@pytest.mark.parametrize("order", [1, 2, 3])
def test_cylinder_volume_converges_at_rate_p_plus_1(order):
    blocks = cylinder_blocks(R, L, 1)
    s = cylinder_surface(R)
    exact = np.pi * R * R * L
    levels = [1, 2, 4] if order > 1 else [2, 4, 8]
    err = [abs(volume(generate_mesh(blocks, s, order=order, n_el=k)) - exact) for k in levels]
    rates = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    assert rates[-1] >= order + 1 - 0.05, (err, rates)


def test_graded_radial_edges():
    """A per-edge distribution: radial edges (square corner -> wall) graded towards the wall."""
    blocks = cylinder_blocks(R, L, 1)
    graded = Distribution(geometric_breakpoints(0.5))

    def select(topo, b):
        e = topo.edges
        wall_end = topo.vertex_wall[e]
        radial = wall_end[:, 0] != wall_end[:, 1]
        # distribution refines towards t=1: reverse where the wall vertex is the smaller id
        return radial.astype(int), radial & wall_end[:, 0]

    spec = EdgeDistributions((UNIFORM, graded), select)
    mesh = generate_mesh(blocks, cylinder_surface(R), order=2, n_el=3, distribution=spec)
    assert jacobian_dets(mesh, np.linspace(0, 1, 3)).min() > 0
    # on the cap z=0 the radial line through the square corner (0.5, 0.5) holds the graded nodes
    pts = mesh.points[np.abs(mesh.points[:, 2]) < 1e-12]
    on = (np.abs(pts[:, 0] - pts[:, 1]) < 1e-12) & (pts[:, 0] > 0)
    rad = np.sort(np.hypot(*pts[on, :2].T))
    rad = rad[rad >= np.hypot(0.5, 0.5) - 1e-12]
    t = graded(3, 2)
    assert np.allclose(rad, np.hypot(0.5, 0.5) + t * (R - np.hypot(0.5, 0.5)), atol=1e-12)


# ---------------------------------------------------------------- errors
def _with(blocks, **kw):
    return dataclasses.replace(blocks, **kw)


def test_non_conforming_structures_raise():
    cube = cube_blocks(2)
    # a face shared by three blocks: duplicate a block
    dup = _with(cube, hexes=np.vstack([cube.hexes, cube.hexes[:1]]),
                face_tags=np.vstack([cube.face_tags, cube.face_tags[:1]]),
                block_branch=np.zeros(9, dtype=np.int32))
    with pytest.raises(MeshingError, match="more than two"):
        build_topology(dup)
    # a boundary face tagged interior
    tags = cube.face_tags.copy()
    tags[0, 0] = 0
    with pytest.raises(MeshingError, match="boundary block face"):
        generate_mesh(_with(cube, face_tags=tags), None)
    # an interior face tagged as boundary
    tags = cube.face_tags.copy()
    tags[0, 1] = FACE_WALL
    with pytest.raises(MeshingError, match="interior block face"):
        build_topology(_with(cube, face_tags=tags))
    # two blocks sharing four vertices in a twisted order
    hexes = cube.hexes.copy()
    top = hexes[0, [4, 5, 6, 7]].copy()
    blk = np.flatnonzero(np.all(np.isin(hexes[:, :4], top), axis=1))[0]
    hexes[blk, [0, 1]] = hexes[blk, [1, 0]]
    with pytest.raises(MeshingError):
        build_topology(_with(cube, hexes=hexes))
    # degenerate block
    hexes = cube.hexes.copy()
    hexes[3, 1] = hexes[3, 0]
    with pytest.raises(MeshingError, match="degenerate"):
        build_topology(_with(cube, hexes=hexes))


def test_bad_options_raise():
    cyl = cylinder_blocks(R, L, 1)
    with pytest.raises(OptionError):
        generate_mesh(cyl, cylinder_surface(R), order=0)
    with pytest.raises(OptionError):
        generate_mesh(cyl, None, order=1, n_el=2)  # wall faces but no surface


class _FailingCylinder(CylinderSurface):
    """Reports non-convergence, far from the surface, for points with x > 0.8 (beyond the
    wall's reach). (A projection within ON_SURFACE of the surface counts as placed anyway.)"""

    def project(self, x, scale=None, plane_normal=None, tol=1e-9) -> Projection:
        p = super().project(x, scale, plane_normal, tol)
        ok = p.converged & (p.points[:, 0] < 0.8)
        return Projection(p.points, ok, np.where(ok, p.residual, np.inf))


def test_failed_projection_raises_with_block_ids():
    blocks = cylinder_blocks(R, L, 2)
    s = _FailingCylinder(np.zeros(3), np.array([0, 0, 1.0]), R)
    with pytest.raises(MeshingError, match=r"did not converge for \d+ .* in blocks \d"):
        generate_mesh(blocks, s, order=2, n_el=2)


# ---------------------------------------------------------------- outside oracle: gmsh
def test_gmsh_agrees_valid_elements_and_volume():
    """gmsh (node order from its own getElementProperties) bounds det J from below by Bezier
    coefficients and integrates the volume; both must agree with this mesh and the helpers above."""
    gmsh = pytest.importorskip("gmsh")
    order = 3
    mesh = generate_mesh(shuffle_blocks(cylinder_blocks(R, L, 2), seed=2), cylinder_surface(R),
                         order=order, n_el=2)
    etype = 92
    gmsh.initialize(["-nopopup"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("check")
        props = gmsh.model.mesh.getElementProperties(etype)
        ref = np.asarray(props[4]).reshape(-1, 3)  # gmsh reference coords in [-1, 1]^3
        g = np.rint((ref + 1) / 2 * order).astype(int)
        perm = g[:, 0] + (order + 1) * g[:, 1] + (order + 1) ** 2 * g[:, 2]
        tag = gmsh.model.addDiscreteEntity(3)
        gmsh.model.mesh.addNodes(3, tag, np.arange(1, mesh.n_points + 1), mesh.points.ravel())
        etags = np.arange(1, mesh.n_cells + 1)
        gmsh.model.mesh.addElements(3, tag, [etype], [etags], [(mesh.cells[:, perm] + 1).ravel()])
        q = np.asarray(gmsh.model.mesh.getElementQualities(etags, "minDetJac"))
        assert q.min() > 0
        lc, w = gmsh.model.mesh.getIntegrationPoints(etype, "Gauss8")
        det = np.asarray(gmsh.model.mesh.getJacobians(etype, lc, tag=tag)[1])
        vol_gmsh = float(np.sum(det.reshape(mesh.n_cells, -1) * np.asarray(w)))
    finally:
        gmsh.finalize()
    assert vol_gmsh == pytest.approx(volume(mesh), rel=1e-10)
    assert vol_gmsh == pytest.approx(np.pi * R * R * L, rel=2e-3)


# ---------------------------------------------------------------- displacement extension solver
def test_harmonic_extension_matches_a_direct_solve(monkeypatch):
    """The lattice Laplace solve of the displacement extension (two blocks sharing a face, the
    shared face's nodes listed by both) equals scipy's direct solve of the same graph Laplacian
    with weights 1 / |edge|^2, each edge counted once."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    import vesselhex.mesh.generate as G

    monkeypatch.setattr(G, "RELAX_RTOL", 1e-12)
    rng = np.random.default_rng(3)
    n = 6
    grid = np.stack(np.meshgrid(np.arange(2 * n - 1), np.arange(n), np.arange(n), indexing="ij"), -1)
    X = (grid + 0.2 * rng.standard_normal(grid.shape)).reshape(-1, 3).astype(float)
    gid = np.arange(X.shape[0]).reshape(2 * n - 1, n, n)
    lat = np.stack([gid[: n], gid[n - 1:]])  # (2, n, n, n), the face i = n-1 in both
    boundary = np.zeros(gid.shape, dtype=bool)
    boundary[[0, -1]] = boundary[:, [0, -1]] = boundary[:, :, [0, -1]] = True
    free = np.flatnonzero(~boundary.ravel())
    fix = np.flatnonzero(boundary.ravel())
    order = np.concatenate([free, fix])  # free nodes first, as the solver expects
    loc = np.empty(X.shape[0], dtype=np.int64)
    loc[order] = np.arange(order.size)
    Xl = X[order]
    d = np.zeros_like(Xl)
    d[free.size:] = np.sin(Xl[free.size:]) + Xl[free.size:, ::-1] ** 2 * 0.01
    out = d.copy()
    G._harmonic(loc[lat], Xl, free.size, out, 5000)
    # reference: every grid edge once
    e = []
    for ax in range(3):
        a = np.moveaxis(gid, ax, 0)
        e.append(np.stack([a[:-1].ravel(), a[1:].ravel()], 1))
    e = loc[np.concatenate(e)]
    w = 1.0 / np.sum((Xl[e[:, 0]] - Xl[e[:, 1]]) ** 2, axis=1)
    k = Xl.shape[0]
    W = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(k, k)).tocsr()
    Lap = sp.diags(np.asarray(W.sum(1)).ravel()) - W
    nf = free.size
    ref = spsolve(Lap[:nf, :nf].tocsc(), -(Lap[:nf, nf:] @ d[nf:]))
    assert np.allclose(out[:nf], ref, atol=1e-9 * np.abs(ref).max())
    assert np.array_equal(out[nf:], d[nf:])  # fixed nodes untouched

"""The synthetic vessel tree (skeleton.synthetic.vessel_tree): a valid tree whose vessels keep
clear of each other, and a mesh of it that gmsh calls valid."""
from __future__ import annotations

import warnings

import numpy as np

from oracles import gmsh_min_det_jac
from vesselhex.blocks.build import branch_paths
from vesselhex.pipeline import mesh_skeleton
from vesselhex.skeleton.synthetic import vessel_tree
from vesselhex.skeleton.validate import validate


def test_tree_is_valid_reproducible_and_tapers():
    a, b, c = vessel_tree(7, seed=3), vessel_tree(7, seed=3), vessel_tree(7, seed=4)
    validate(a)  # one component, no cycle, degree <= 3, positive radii
    assert np.array_equal(a.points, b.points) and np.array_equal(a.edges, b.edges)
    assert a.points.shape != c.points.shape or not np.allclose(a.points, c.points)
    deg = a.degree()
    n_j = int(np.count_nonzero(deg == 3))
    assert 20 <= n_j <= 2 ** 6 - 1 and np.count_nonzero(deg == 1) == n_j + 2  # root + leaves
    for e in a.edges:  # radii never grow away from the root (point ids increase along each branch)
        assert a.radii[max(e)] <= a.radii[min(e)] + 1e-12


def test_vessels_keep_clear_of_each_other():
    # independent check on the skeleton: points of two different branches closer than
    # clearance x (sum of radii) only inside the ball around either branch's first point (its
    # junction) where the generator lets siblings and parent meet
    clearance = 1.5
    sk = vessel_tree(8, seed=1, clearance=clearance)
    P, R = sk.points, sk.radii
    paths = branch_paths(sk)
    t = np.linspace(0.0, 1.0, 6)[:-1]
    xs, rs, br = [], [], []
    for k, p in enumerate(paths):
        a, b = P[p[:-1]], P[p[1:]]
        xs.append((a[:, None] * (1 - t[:, None]) + b[:, None] * t[:, None]).reshape(-1, 3))
        rs.append((R[p[:-1], None] * (1 - t) + R[p[1:], None] * t).ravel())
        br.append(np.full(len(xs[-1]), k))
    X, Rx, B = np.concatenate(xs), np.concatenate(rs), np.concatenate(br)
    start = np.array([P[p[0]] for p in paths])
    r0 = np.array([R[p[0]] for p in paths])
    from scipy.spatial import cKDTree

    i, j = cKDTree(X).query_pairs(clearance * 2 * Rx.max(), output_type="ndarray").T
    other = B[i] != B[j]
    close = np.linalg.norm(X[i] - X[j], axis=1) < 0.95 * clearance * (Rx[i] + Rx[j])

    def in_ball(x, b):
        return np.linalg.norm(x - start[b], axis=1) < 2 * clearance * r0[b]

    exempt = in_ball(X[i], B[i]) | in_ball(X[j], B[i]) | in_ball(X[i], B[j]) | in_ball(X[j], B[j])
    bad = other & close & ~exempt
    assert not bad.any(), f"{bad.sum()} close point pairs, first at {X[i[bad][0]]}"


def test_tree_meshes_valid_in_gmsh(gmsh_api, tmp_path):
    sk = vessel_tree(5, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mesh_skeleton(sk, order=2, n_el=2)
    assert len(r.mesh.tag_names) == 1 + np.count_nonzero(sk.degree() == 1)  # wall + one cap per terminal
    q = gmsh_min_det_jac(gmsh_api, r.mesh, tmp_path / "tree.msh")
    print(f"vessel tree, 5 generations: {r.blocks.n_blocks} blocks, {q.size} elements, min minDetJac {q.min():.3g}")
    assert q.size == r.mesh.n_cells and np.all(q > 0), f"{np.count_nonzero(q <= 0)} invalid"


def test_four_layers_only_near_the_given_points():
    """BlockOptions.four_layers_near: the junction whose centre is within NEAR_RADII of its radius
    of a given point gets four block layers per half-tube (72 blocks at a bifurcation instead of
    36), every other junction keeps two; no point, no change. The structure stays valid."""
    from vesselhex.blocks.build import BlockOptions, build_blocks
    from vesselhex.implicit.convolution import ConvolutionSurface
    from blockfactory import assert_valid_conforming

    sk = vessel_tree(3, seed=0)
    surface = ConvolutionSurface(sk)
    J = sk.junctions()
    assert len(J) == 3
    plain = build_blocks(sk, surface, BlockOptions(attach=0.0))
    one = build_blocks(sk, surface, BlockOptions(attach=0.0, four_layers_near=(tuple(sk.points[J[1]] + 0.5 * sk.radii[J[1]]),)))
    count = lambda b: np.sort(np.unique(b.block_branch[b.block_branch < 0], return_counts=True)[1])  # noqa: E731
    assert count(plain).tolist() == [36, 36, 36]
    assert count(one).tolist() == [36, 36, 72]
    assert one.n_blocks == plain.n_blocks + 36
    assert_valid_conforming(one, n_caps=int(np.count_nonzero(sk.degree() == 1)))

"""Non-circular lumen block template: topology, 2-D layouts, circular equivalence, no twist."""
from __future__ import annotations

import numpy as np
import pytest

from vesselhex.blocks import lumen as L
from vesselhex.blocks import template as T
from vesselhex.blocks.build import BlockOptions, build_blocks
from vesselhex.blocks.checks import boundary_euler, corner_jacobians
from vesselhex.dissection import lumen_surface
from vesselhex.errors import InputError
from vesselhex.mesh.generate import generate_mesh
from vesselhex.quality import scaled_jacobian
from vesselhex.skeleton.graph import Skeleton


def _tube(R=5.0, bend=30.0, angle=np.pi / 2, M=20, N=96):
    """Watertight circular tube along a circular arc (x-z plane) with planar caps; skeleton, caps."""
    phi = np.linspace(0.0, angle, M)
    C = np.stack([bend * (1 - np.cos(phi)), np.zeros(M), bend * np.sin(phi)], axis=1)
    Tg = np.stack([np.sin(phi), np.zeros(M), np.cos(phi)], axis=1)
    e1 = np.stack([np.cos(phi), np.zeros(M), -np.sin(phi)], axis=1)
    e2 = np.cross(Tg, e1)
    th = np.linspace(0, 2 * np.pi, N, endpoint=False)
    V = (C[:, None] + R * (np.cos(th)[None, :, None] * e1[:, None] + np.sin(th)[None, :, None] * e2[:, None]))
    V = np.vstack([V.reshape(-1, 3), C[0], C[-1]])
    i = np.arange(M - 1)[:, None] * N
    j = np.arange(N)[None, :]
    jn = (j + 1) % N
    a, b, c, d = (i + j).ravel(), (i + jn).ravel(), (i + N + jn).ravel(), (i + N + j).ravel()
    F = [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    c0, c1 = M * N, M * N + 1
    F.append(np.stack([np.full(N, c0), jn.ravel(), j.ravel()], 1))
    F.append(np.stack([np.full(N, c1), (M - 1) * N + j.ravel(), (M - 1) * N + jn.ravel()], 1))
    F = np.concatenate(F)
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum()
    if vol < 0:
        F = F[:, ::-1]
    edges = np.stack([np.arange(M - 1), np.arange(1, M)], 1)
    sk = Skeleton(points=C, radii=np.full(M, R), edges=edges, names={0: "inlet", M - 1: "outlet"})
    caps = [{"name": "inlet", "centre": C[0], "normal": -Tg[0]}, {"name": "outlet", "centre": C[-1], "normal": Tg[-1]}]
    return V, F, sk, caps


def test_template_m1_is_the_circular_ogrid():
    inner, wall, quads = L.template_grid(1)
    assert np.array_equal(quads, T.SECTION_QUADS)
    assert np.array_equal(wall, T.WALL_GRID)
    assert L.n_section_nodes(1) == T.N_SECTION
    for m in (2, 3, 5):
        inner, wall, quads = L.template_grid(m)
        assert len(inner) == 3 * (2 * m + 1) and len(wall) == 4 * m + 4 and len(quads) == 8 * m + 4
        # every wall segment used by exactly one ring quad; inner edges shared by two quads
        e = np.sort(np.stack([quads, np.roll(quads, -1, axis=1)], -1).reshape(-1, 2), axis=1)
        _, cnt = np.unique(e, axis=0, return_counts=True)
        assert (cnt == 1).sum() == 4 * m + 4 and set(cnt.tolist()) <= {1, 2}


def test_circle_layout_reproduces_template():
    th = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    p2 = 3.0 * np.stack([np.cos(th), np.sin(th)], 1)
    loop = L._Loop(p2)
    s0, s1 = L._line_anchors(loop, np.zeros(2), np.array([1.0, 0.0]))
    X = L.layout_section(L.section_shape(p2, s0, s1, nu=4001), 1)
    ref = np.zeros((17, 2))
    ref[9:] = 3.0 * np.stack([np.cos(T.WALL_ANGLES), np.sin(T.WALL_ANGLES)], 1)
    for k in range(9):
        if k != T.inner_id(0, 0):
            w, f = int(T.INNER_RAY[k, 0]), T.INNER_RAY[k, 1]
            ref[k] = f * ref[w]
    assert np.abs(X - ref).max() < 2e-3 * 3.0


def _crescent(span_deg, a=12.0, b=4.0, g=1.0, t=4.0, n=240):
    """Band between offsets g and g + t of an ellipse over the given angular span (rounded tips)."""
    tau = np.linspace(0, 2 * np.pi, n, endpoint=False)
    h = np.radians(span_deg) / 2
    th = np.pi / 2 - h * np.cos(tau)
    nx, ny = b * np.cos(th), a * np.sin(th)
    nn = np.hypot(nx, ny)
    dd = g + t * 0.5 * (1 + np.sin(tau))
    p = np.stack([a * np.cos(th) + dd * nx / nn, b * np.sin(th) + dd * ny / nn], 1)
    tips = p[[0, n // 2]]  # tau = 0 and pi: the ends of the band
    if L._polygon_area(p) < 0:
        p = p[::-1]
    return p, tips


@pytest.mark.parametrize("span", [60, 120, 200, 270])
@pytest.mark.parametrize("extra", [1, 2])
def test_crescent_layouts_valid(span, extra):
    p2, tips = _crescent(span)
    loop = L._Loop(p2)
    s0, s1 = L._band_anchors(loop, None)
    found = np.array([loop.at(s0), loop.at(s1)])
    dist = np.min(np.linalg.norm(found[:, None] - tips[None], axis=2), axis=1)
    assert dist.max() < 1.0  # at the band's ends (thickness 4)
    sh = L.section_shape(p2, s0, s1)
    m = extra * max(1, int(round(sh.elongation)))  # the builder's choice (and twice that)
    X = L.repair_section(L.layout_section(sh, m), m, 0.3)
    J = L.quad_jacobians_2d(X, L.template_grid(m)[2])
    assert J.min() > 0.1, f"span {span} m {m}: min 2-D corner value {J.min():.3f}"


def test_ellipse_picks_m_from_aspect_and_does_not_twist():
    # an elliptic tube with aspect 1 -> 4 along a straight axis, major axis turning by 60 deg
    M, N = 30, 96
    z = np.linspace(0, 60, M)
    k = np.linspace(1.0, 4.0, M)
    rot = np.radians(np.linspace(0, 60, M))
    a, b = 5 * np.sqrt(k), 5 / np.sqrt(k)
    th = np.linspace(0, 2 * np.pi, N, endpoint=False)
    x = a[:, None] * np.cos(th)
    y = b[:, None] * np.sin(th)
    X = np.cos(rot)[:, None] * x - np.sin(rot)[:, None] * y
    Y = np.sin(rot)[:, None] * x + np.cos(rot)[:, None] * y
    V = np.stack([X, Y, np.broadcast_to(z[:, None], X.shape)], -1).reshape(-1, 3)
    V = np.vstack([V, [0, 0, 0], [0, 0, 60]])
    i = np.arange(M - 1)[:, None] * N
    j = np.arange(N)[None, :]
    jn = (j + 1) % N
    a_, b_, c_, d_ = (i + j).ravel(), (i + jn).ravel(), (i + N + jn).ravel(), (i + N + j).ravel()
    F = np.concatenate([np.stack([a_, b_, c_], 1), np.stack([a_, c_, d_], 1),
                        np.stack([np.full(N, M * N), jn.ravel(), j.ravel()], 1),
                        np.stack([np.full(N, M * N + 1), (M - 1) * N + j.ravel(), (M - 1) * N + jn.ravel()], 1)])
    sk = Skeleton(points=np.stack([np.zeros(M), np.zeros(M), z], 1), radii=np.full(M, 5.0),
                  edges=np.stack([np.arange(M - 1), np.arange(1, M)], 1), names={0: "inlet", M - 1: "outlet"})
    caps = [{"name": "inlet", "centre": [0, 0, 0], "normal": [0, 0, -1]},
            {"name": "outlet", "centre": [0, 0, 60], "normal": [0, 0, 1]}]
    blocks, sec = L.build_lumen_blocks(sk, V, F, None, caps=caps, return_sections=True)
    assert sec.m == 4
    assert np.all(corner_jacobians(blocks.vertices, blocks.hexes) > 0)
    assert boundary_euler(blocks.hexes, blocks.face_tags) == 2
    # the section's x axis (tip 0 -> tip 1) follows the ellipse's major axis without flipping
    ns = L.n_section_nodes(4)
    Xs = blocks.vertices.reshape(M, ns, 3)
    nin = 3 * 9
    ax = Xs[:, nin] - Xs[:, nin + 2 * 4 + 2]
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    assert np.all(np.sum(ax[1:] * ax[:-1], axis=1) > 0.9)
    major = np.stack([np.cos(rot), np.sin(rot), np.zeros(M)], 1)
    assert np.all(np.abs(np.sum(ax * major, axis=1))[k > 1.3] > 0.99)


def test_circular_tube_same_quality_as_circular_template():
    V, F, sk, caps = _tube()
    surface = lumen_surface(V, F, caps)
    mine, sec = L.build_lumen_blocks(sk, V, F, surface, caps=caps, return_sections=True)
    assert sec.m == 1 and sec.aspect.max() < 1.15
    ref = build_blocks(sk, surface, BlockOptions(), terminal_planes={0: (caps[0]["centre"], caps[0]["normal"]),
                                                                     len(sk.points) - 1: (caps[1]["centre"], caps[1]["normal"])})
    assert mine.n_blocks == ref.n_blocks
    for p, n_el in ((1, 2), (2, 1)):
        q_mine = scaled_jacobian(generate_mesh(mine, surface, order=p, n_el=n_el))
        q_ref = scaled_jacobian(generate_mesh(ref, surface, order=p, n_el=n_el))
        print(f"p={p} n_el={n_el}: lumen template min {q_mine.min():.4f} median {np.median(q_mine):.4f}; "
              f"circular template min {q_ref.min():.4f} median {np.median(q_ref):.4f}")
        assert abs(q_mine.min() - q_ref.min()) < 0.02
        assert abs(np.median(q_mine) - np.median(q_ref)) < 0.01


def test_branched_skeleton_rejected():
    sk = Skeleton(points=np.array([[0, 0, 0], [1, 0, 0], [2, 1, 0], [2, -1, 0.0]]), radii=np.ones(4),
                  edges=np.array([[0, 1], [1, 2], [1, 3]]))
    V, F, _, _ = _tube()
    with pytest.raises(InputError, match="unbranched"):
        L.build_lumen_blocks(sk, V, F, None)

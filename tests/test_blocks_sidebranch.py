"""Side branches attached to a through-going parent by a flaring layer (BlockOptions.attach).

Synthetic parents of radius 1 along z with one or two thin side branches; the surface is the
convolution surface. Oracles: the block structure's own topology (every interior face shared by
two blocks, closed wall + caps, corner Jacobians), gmsh's minDetJac of the p = 2 mesh, and the
volume of the convolution surface by Monte Carlo sampling of its field.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from blockfactory import assert_valid_conforming
from vesselhex.blocks import sidebranch as SB
from vesselhex.blocks.build import BlockOptions, build_blocks
from vesselhex.implicit.convolution import ConvolutionSurface
from vesselhex.io.msh import write_msh
from vesselhex.mesh.generate import generate_mesh
from vesselhex.skeleton.graph import Skeleton

gmsh = pytest.importorskip("gmsh")


def parent_with_sides(sides, half_length: float = 6.0) -> Skeleton:
    """Parent of radius 1 along z from -half_length to half_length (points 1 apart); each side
    (z, angle from +z in deg, radius, azimuth in deg) leaves the parent point nearest z, 4 long."""
    zs = np.arange(-half_length, half_length + 1e-9, 1.0)
    pts = [np.array([0.0, 0.0, z]) for z in zs]
    rad = [1.0] * len(zs)
    edges = [[i, i + 1] for i in range(len(zs) - 1)]
    for z, ang, r, az in sides:
        j = int(np.argmin(np.abs(zs - z)))
        a, b = np.radians(ang), np.radians(az)
        d = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])
        prev = j
        for k in range(1, 5):
            pts.append(pts[j] + k * d)
            rad.append(r)
            edges.append([prev, len(pts) - 1])
            prev = len(pts) - 1
    return Skeleton(np.array(pts), np.array(rad), np.array(edges))


CASES = {
    "T_90_r05": [(0.0, 90.0, 0.5, 0.0)],
    "inclined_60_r03": [(0.0, 60.0, 0.3, 0.0)],
    "two_close": [(-1.0, 90.0, 0.4, 0.0), (2.0, 75.0, 0.5, 0.0)],
}


def convolution_volume(surface, blocks, lo, hi, n: int = 400_000, seed: int = 0) -> float:
    """Monte Carlo volume of the convolution surface's inside, cut by the blocks' cap planes."""
    rng = np.random.default_rng(seed)
    x = lo + (hi - lo) * rng.random((n, 3))
    inside = surface.value(x) < 0
    for c, nrm in zip(blocks.cap_centre, blocks.cap_normal):
        inside &= (x - c) @ nrm <= 0
    return float(np.prod(hi - lo) * np.mean(inside))


def gmsh_quality_and_volume(path, p: int):
    """(minDetJac per element, volume by gmsh's Gauss rule) of a .msh file."""
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
        types, _, _ = gmsh.model.mesh.getElements(3)
        t = int(types[0])
        tags = gmsh.model.mesh.getElementsByType(t)[0]
        q = np.asarray(gmsh.model.mesh.getElementQualities(tags, "minDetJac"))
        lc, w = gmsh.model.mesh.getIntegrationPoints(t, f"Gauss{3 * p}")
        det = np.asarray(gmsh.model.mesh.getJacobians(t, lc)[1]).reshape(len(tags), -1)
        return q, float(np.sum(det @ np.asarray(w)))
    finally:
        gmsh.finalize()


@pytest.mark.parametrize("key", sorted(CASES))
def test_attached_side_branches_valid(tmp_path, key):
    sk = parent_with_sides(CASES[key])
    surface = ConvolutionSurface(sk, level=0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bs = build_blocks(sk, surface, BlockOptions(attach=0.75))
        plain = build_blocks(sk, surface, BlockOptions(attach=0.0))
    n_side = len(CASES[key])
    # each side branch: 4 ring blocks replaced by 16 pillow/shrunken blocks and a 3-layer flare,
    # instead of a 36-block junction; the parent's sections run straight through
    att_ids = np.unique(bs.block_branch[bs.block_branch < 0])
    assert len(att_ids) == n_side, f"{key}: {len(att_ids)} attachments built, expected {n_side}"
    assert all((bs.block_branch == i).sum() == 16 + 12 * SB.FLARE_LAYERS for i in att_ids)
    assert bs.n_blocks != plain.n_blocks

    V, H = bs.vertices, bs.hexes
    assert_valid_conforming(bs, n_caps=2 + n_side, label=key)
    used = np.zeros(len(V), bool)
    used[H.ravel()] = True
    assert used.all(), "unused block vertices"
    # wall vertices on the surface
    from vesselhex.blocks.structure import FACE_WALL, HEX_FACES
    wall_v = np.unique(H[:, HEX_FACES][bs.face_tags == FACE_WALL])
    assert np.abs(surface.value(V[wall_v])).max() < 1e-6

    mesh = generate_mesh(bs, surface, order=2, n_el=2)
    path = tmp_path / f"{key}.msh"
    write_msh(path, mesh, binary=True)
    q, vol = gmsh_quality_and_volume(path, 2)
    assert q.size == mesh.cells.shape[0]
    assert np.all(q > 0), f"{key}: {(q <= 0).sum()} of {q.size} elements minDetJac <= 0 (min {q.min():.3g})"
    # the curved mesh fills the convolution surface's inside (Monte Carlo, ~0.5 % noise)
    lo, hi = mesh.points.min(axis=0) - 0.3, mesh.points.max(axis=0) + 0.3
    v_ref = convolution_volume(surface, bs, lo, hi)
    print(f"{key}: {bs.n_blocks} blocks, gmsh minDetJac min {q.min():.3g}, volume mesh {vol:.4f} surface {v_ref:.4f}")
    assert vol == pytest.approx(v_ref, rel=0.02), f"{key}: mesh volume {vol:.4g}, convolution surface {v_ref:.4g}"


def test_attach_switch_and_fallback():
    """attach = 0 keeps the half-tube junction (36 blocks); the default attaches; a side branch
    nearly as thick as its parent is not attached."""
    sk = parent_with_sides([(0.0, 90.0, 0.5, 0.0)])
    surface = ConvolutionSurface(sk, level=0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = build_blocks(sk, surface, BlockOptions(attach=0.0))
        default = build_blocks(sk, surface)
        thick = parent_with_sides([(0.0, 90.0, 0.9, 0.0)])
        on_thick = build_blocks(thick, ConvolutionSurface(thick, level=0.25), BlockOptions(attach=0.75))
    assert (off.block_branch < 0).sum() == 36
    assert (default.block_branch < 0).sum() == 16 + 12 * SB.FLARE_LAYERS
    assert (on_thick.block_branch < 0).sum() == 36


@pytest.mark.parametrize("key", sorted(CASES))
def test_flare_scaled_jacobian_lower_bound(key):
    """The flare's worst linear element (p = 1, n_el = 4) stays well shaped on the synthetic parents
    (measured 0.30-0.34 with the rounded rim corners; 0.28-0.40 before): a fold or a squeezed wall
    block in the flare or under the opening drops it far below the bound."""
    from vesselhex.quality import scaled_jacobian

    sk = parent_with_sides(CASES[key])
    surface = ConvolutionSurface(sk, level=0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bs = build_blocks(sk, surface, BlockOptions(attach=0.75))
    mesh = generate_mesh(bs, surface, order=1, n_el=4)
    sj = scaled_jacobian(mesh)
    in_att = bs.block_branch[mesh.cell_block] < 0
    assert in_att.any()
    assert sj[in_att].min() >= 0.25, f"{key}: attachment min scaled Jacobian {sj[in_att].min():.3f}"
    assert sj.min() > 0


def _disk_at_lip(flare_deg: float):
    """A disk (17, 3) whose rim node 9 sits at R = (1, 0, 0) with the rim along z there; the
    section's inner node straight down (-y), the flare's first wall edge at flare_deg above +x
    (the parent's wall downstream is +x), the disk node at 214 deg (sunk below the wall, as
    DISK_SLOPE makes it). Every other rim node has its flare edge along its disk edge."""
    D = np.zeros((17, 3))
    ang = np.arange(8) * np.pi / 4
    D[9:] = np.c_[np.cos(ang), np.zeros(8), np.sin(ang)]          # rim on a circle in the x-z plane
    for m, (gx, gy) in enumerate(SB.T.WALL_GRID):
        D[SB.T.inner_id(int(gx), int(gy))] = 0.5 * D[9 + m]
    R = D[9].copy()
    q = np.radians(214.0)
    D[SB.T.inner_id(1, 0)] = R + 0.6 * np.array([np.cos(q), np.sin(q), 0.0])
    ring1 = D.copy()
    for m, (gx, gy) in enumerate(SB.T.WALL_GRID):
        ring1[9 + m] = D[SB.T.inner_id(int(gx), int(gy))]
    f = np.radians(flare_deg)
    ring1[9] = R + 0.5 * np.array([np.cos(f), np.sin(f), 0.0])
    inner = D[9:] + np.array([0.0, -1.0, 0.0])
    return D, ring1, inner, R


def test_lip_disk_node_to_the_bisector():
    """At a knife-edge lip (flare edge 27 deg above the parent's wall, section straight down,
    disk sunk to 214 deg: the flare's first block would span 187 deg) the disk node moves to the
    bisector of the section's face (270 deg) and the flare's (27 deg) on the disk's side,
    148.5 deg, at the same distance; nothing else moves. A flare of 110 deg is left alone."""
    D, ring1, inner, R = _disk_at_lip(27.0)
    out = SB._lip_disk(D, ring1, inner)
    k = SB.T.inner_id(1, 0)
    v = out[k] - R
    assert np.isclose(np.degrees(np.arctan2(v[1], v[0])), 148.5, atol=1e-9)
    assert np.isclose(np.linalg.norm(v), 0.6) and abs(v[2]) < 1e-12
    others = np.ones(17, dtype=bool)
    others[k] = False
    assert np.array_equal(out[others], D[others])
    D2, ring2, inner2, _ = _disk_at_lip(104.0)  # flare block 110 deg: a smooth fillet
    assert np.array_equal(SB._lip_disk(D2, ring2, inner2), D2)

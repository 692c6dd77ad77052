"""Merged hubs of side branches that leave a curved parent side by side (the SynthAorta arch:
BCA and LCCA closer than the aorta's diameter): the thin branch's stem is not pushed far out,
and the hub's linear elements are (nearly) all valid by VTK's scaled Jacobian."""
from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

from conftest import data_path
from oracles import vtk_scaled_jacobian
from vesselhex.blocks import build as B
from vesselhex.implicit.convolution import ConvolutionSurface
from vesselhex.mesh.generate import generate_mesh
from vesselhex.skeleton.readers import read_skeleton

VTK_CORNERS = [0, 1, 3, 2, 4, 5, 7, 6]  # tensor-lexicographic -> VTK hexahedron corners


def _hub_invalid(monkeypatch, min_share: float | None) -> int:
    sk = read_skeleton(data_path("synthaorta", "skeletons", "SkeletonNodes_2.bin"))
    surface = ConvolutionSurface(sk, level=0.25)
    if min_share is not None:
        monkeypatch.setattr(B, "_separate_footprints",
                            functools.partial(B._separate_footprints, min_share=min_share))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        blocks = B.build_blocks(sk, surface, B.BlockOptions(attach=0.0))  # the half-tube hub itself
    # the merged hub of BCA + LCCA is the junction of degree 4 (48 blocks)
    ids, counts = np.unique(blocks.block_branch[blocks.block_branch < 0], return_counts=True)
    assert 48 in counts.tolist(), f"no merged degree-4 hub: junction block counts {counts.tolist()}"
    hub = ids[counts.tolist().index(48)]
    mesh = generate_mesh(blocks, surface, order=1, n_el=4)
    sel = blocks.block_branch[mesh.cell_block] == hub
    sj = vtk_scaled_jacobian(mesh.points, mesh.cells[sel][:, VTK_CORNERS])
    return int((sj <= 0).sum())


def test_side_by_side_hub_mostly_valid(monkeypatch):
    # 250 invalid elements when the LCCA's first section was pushed out because of the aorta's
    # footprint (6fe7721); 19 now
    assert _hub_invalid(monkeypatch, None) <= 30


def test_pushing_thin_stems_out_folds(monkeypatch):
    # the oracle can fail: the old rule (min_share=0, push the thin branch regardless) folds more
    assert _hub_invalid(monkeypatch, 0.0) > 100


def _lsa_junction(monkeypatch, directed: bool):
    """SynthAorta case 6: at the LSA junction the half-tube between LSA and descending aorta is not
    convex on the LSA's side. Returns (longest junction block edge / largest junction radius,
    junction blocks whose centre is outside the surface, the blocks, the surface)."""
    from vesselhex.blocks.structure import HEX_EDGES

    sk = read_skeleton(data_path("synthaorta", "skeletons", "SkeletonNodes_6.bin"))
    surface = ConvolutionSurface(sk, level=0.25)
    monkeypatch.setattr(B, "_separate_footprints",
                        functools.partial(B._separate_footprints, directed=directed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        blocks = B.build_blocks(sk, surface, B.BlockOptions(attach=0.0))  # the half-tube hub itself
    H = blocks.hexes[blocks.block_branch < 0]
    V = blocks.vertices
    edge = np.linalg.norm(V[H[:, HEX_EDGES[:, 1]]] - V[H[:, HEX_EDGES[:, 0]]], axis=2).max()
    outside = int((surface.value(V[H].mean(axis=1)) > 0).sum())
    return edge / blocks.vertex_scale[H].max(), outside, blocks, surface


def test_non_convex_half_tube_pushes_its_own_branch(monkeypatch):
    # the old rule pushed the wider branch (descending aorta) 4 radii out: 57 mm junction edges
    # whose midpoints leave the vessel, 15 junction blocks centred outside, and p=2 meshing raised
    ratio, outside, blocks, surface = _lsa_junction(monkeypatch, True)
    assert ratio < 2.0 and outside <= 5
    generate_mesh(blocks, surface, order=2, n_el=1)  # wall edge midpoints project


def test_pushing_the_wider_branch_grows_long_half_tubes(monkeypatch):
    ratio, outside, _, _ = _lsa_junction(monkeypatch, False)
    assert ratio > 3.0 and outside > 10


def test_sections_that_would_cut_each_other_are_dropped():
    # a polyline bent by 90 deg: a section just past the bend, tilted by 45 deg against the one at
    # the bend, would cut it inside the vessel (radius 1); sections far enough apart stay
    from vesselhex.blocks.build import _untilted
    from vesselhex.blocks.geometry import Polyline

    pl = Polyline(np.array([[0.0, 0, 0], [0, 0, 4], [4, 0, 4]]), np.ones(3))
    n_bend = np.array([1.0, 0, 1]) / np.sqrt(2)
    x = np.array([1.0, 0, 0])
    s, n = _untilted(pl, [0.0, 4.0, 4.3, 8.0], [np.array([0, 0, 1.0]), n_bend, x, x], False, False)
    assert s == [0.0, 4.0, 8.0]
    s, n = _untilted(pl, [0.0, 2.0, 4.0, 6.0, 8.0], [np.array([0, 0, 1.0])] * 2 + [n_bend, x, x], False, False)
    assert s == [0.0, 2.0, 4.0, 6.0, 8.0]
    # a junction's first section (start) too close to the terminal section: the terminal one serves
    s, n = _untilted(pl, [4.0, 4.3], [n_bend, x], True, False)
    assert s == [4.3]

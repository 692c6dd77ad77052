"""Curved (p >= 2) elements at vessel junctions are valid: gmsh's Bezier bound of det J (minDetJac)
is positive in every element, and the junction repair moves no boundary node."""
from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

from oracles import gmsh_min_det_jac
from vesselhex.blocks.build import build_blocks
from vesselhex.implicit.convolution import ConvolutionSurface
from vesselhex.mesh import generate as G
from vesselhex.pipeline import DEFAULT_LEVEL
from vesselhex.skeleton import synthetic as S
from vesselhex.skeleton.validate import validate

gmsh = pytest.importorskip("gmsh")

CASES = {
    "20_60_r0.3": lambda: S.bifurcation(20, 60, r1=0.9, r2=0.3),
    "3_70_r0.5": lambda: S.bifurcation(3, 70, r1=0.9, r2=0.5),
    "30_30": lambda: S.bifurcation(30, 30),
    "0_90_r0.6": lambda: S.bifurcation(0, 90, r1=1.0, r2=0.6),
    # still folding in the junction saddle next to a thin daughter (block-structure resolution:
    # junction blocks much longer than the saddle's radius of curvature)
    "35_35_r0.3": lambda: S.bifurcation(35, 35, 1.0, 0.3, 0.3),
    "3_70_r0.8_0.6": lambda: S.bifurcation(3, 70, 1.0, 0.8, 0.6),
}
# generate_mesh alone, no untangling (the pipeline repairs these). (35_35_r0.3, 3, 1) and
# (3_70_r0.8_0.6, 2 or 3, 2) were here too; they are valid as built (they passed as xfail for
# two sessions) and now must stay so
KNOWN_BAD = {("35_35_r0.3", 2, 2), ("35_35_r0.3", 3, 2)}


@functools.lru_cache(maxsize=8)
def surface_and_blocks(key: str):
    sk = validate(CASES[key]())
    surface = ConvolutionSurface(sk, level=DEFAULT_LEVEL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return surface, build_blocks(sk, surface)


def describe(q, mesh, blocks) -> str:
    bad = np.flatnonzero(q <= 0)
    bb = np.unique(mesh.cell_block[bad])
    return (f"{bad.size} of {q.size} elements minDetJac <= 0 (min {q.min():.3g}) in blocks {bb[:8].tolist()}, "
            f"block_branch {np.unique(blocks.block_branch[bb]).tolist()}")


@pytest.mark.parametrize("n_el", (1, 2))
@pytest.mark.parametrize("p", (2, 3))
@pytest.mark.parametrize("key", list(CASES))
def test_junction_elements_valid(gmsh_api, tmp_path, request, key, p, n_el):
    if (key, p, n_el) in KNOWN_BAD:
        request.applymarker(pytest.mark.xfail(reason="folds in the junction saddle (block resolution)", strict=False))
    surface, blocks = surface_and_blocks(key)
    mesh = G.generate_mesh(blocks, surface, order=p, n_el=n_el)
    q = gmsh_min_det_jac(gmsh_api, mesh, tmp_path / "m.msh")
    assert np.all(q > 0), f"{key} p={p} n_el={n_el}: {describe(q, mesh, blocks)}"


def test_displacement_extension_repairs_and_keeps_boundary(gmsh_api, tmp_path, monkeypatch):
    """ratio 0.3 at p = 2, n_el = 1: folded with the block-local TFI, valid after the extension;
    wall and cap nodes bit-identical, so the Gauss volume is unchanged."""
    surface, blocks = surface_and_blocks("35_35_r0.3")
    fixed = G.generate_mesh(blocks, surface, order=2, n_el=1)
    monkeypatch.setattr(G, "RELAX_RATIO", -np.inf)
    plain = G.generate_mesh(blocks, surface, order=2, n_el=1)
    q_plain = gmsh_min_det_jac(gmsh_api, plain, tmp_path / "plain.msh")
    q_fixed = gmsh_min_det_jac(gmsh_api, fixed, tmp_path / "fixed.msh")
    assert q_plain.min() < 0, "the case no longer folds without the extension: pick another one"
    assert np.all(q_fixed > 0), describe(q_fixed, fixed, blocks)
    boundary = np.unique(fixed.bfaces)
    np.testing.assert_array_equal(fixed.points[boundary], plain.points[boundary])
    moved = np.flatnonzero(np.any(fixed.points != plain.points, axis=1))
    assert moved.size > 0 and not np.isin(moved, boundary).any()
    touched = np.unique(fixed.cell_block[np.isin(fixed.cells, moved).any(axis=1)])
    assert touched.size < blocks.n_blocks // 2, "the repair should stay local to the junction"

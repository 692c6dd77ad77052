"""Junction blocks that fold at a corner are rebuilt with that junction's first sections further
out (blocks.build._push_folded_junctions). The case: a Y bifurcation whose skeleton junction sits
0.4-0.6 radii downstream of where its branches part (as a junction extracted from a surface can:
vessel_tree(5, seed=41)), over the convolution surface of the true skeleton."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from oracles import vtk_scaled_jacobian
from vesselhex.blocks import build as B
from vesselhex.blocks.checks import corner_jacobians
from vesselhex.errors import OptionError
from vesselhex.implicit.convolution import ConvolutionSurface
from vesselhex.mesh.generate import generate_mesh
from vesselhex.skeleton import synthetic as S
from vesselhex.skeleton.graph import Skeleton

VTK_CORNERS = [0, 1, 3, 2, 4, 5, 7, 6]  # tensor-lexicographic -> VTK hexahedron corners


def _shifted(shift: float):
    sk = S.bifurcation(35, 35, 1.0, 0.9, 0.9)
    surface = ConvolutionSurface(sk, level=0.25)
    P = sk.points.copy()
    P[5, 2] += shift  # the junction point (the parent runs along +z and ends there)
    return Skeleton(points=P, radii=sk.radii.copy(), edges=sk.edges.copy()), surface


def _build(sk, surface, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return B.build_blocks(sk, surface, B.BlockOptions(**kw))


@pytest.mark.parametrize("shift", [0.4, 0.6])
def test_folded_junction_blocks_are_rebuilt_with_their_sections_further_out(shift, monkeypatch):
    sk, surface = _shifted(shift)
    monkeypatch.setattr(B, "PUSH_ROUNDS", 0)
    plain = _build(sk, surface)
    assert (corner_jacobians(plain.vertices, plain.hexes).min(axis=1) <= 0).sum() >= 1  # the case folds
    monkeypatch.undo()
    blocks = _build(sk, surface)
    assert (corner_jacobians(blocks.vertices, blocks.hexes).min(axis=1) > 0).all()
    assert len(blocks.push_out) == 1 and blocks.push_out[0][3] > 0
    np.testing.assert_allclose(blocks.push_out[0][:3], blocks.junction_centres[0])
    # the same structure from the options it reports (a later variant starts from them)
    again = _build(sk, surface, push_out=blocks.push_out)
    np.testing.assert_array_equal(again.hexes, blocks.hexes)
    np.testing.assert_allclose(again.vertices, blocks.vertices)
    # an outside oracle on the elements: VTK's scaled Jacobian of a linear mesh of the blocks
    mesh = generate_mesh(blocks, surface, order=1, n_el=2)
    assert vtk_scaled_jacobian(mesh.points, mesh.cells[:, VTK_CORNERS]).min() > 0


def test_a_structure_that_does_not_fold_is_not_rebuilt(monkeypatch):
    sk, surface = _shifted(1.0)
    calls = []
    orig = B._build_blocks
    monkeypatch.setattr(B, "_build_blocks", lambda *a, **k: calls.append(1) or orig(*a, **k))
    blocks = _build(sk, surface)
    assert len(calls) == 1 and blocks.push_out == ()


@pytest.mark.parametrize("bad", [((0.0, 0.0, 0.0),), ((0.0, 0.0, 0.0, -1.0),), ((0.0, np.nan, 0.0, 1.0),)])
def test_push_out_option_is_checked(bad):
    with pytest.raises(OptionError, match="push_out"):
        B.BlockOptions(push_out=bad).check()

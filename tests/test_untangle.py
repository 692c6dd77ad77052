"""Local untangling: folded elements become valid, the boundary does not move."""
import numpy as np

from meshfactory import structured_hex_mesh
from vesselhex.mesh.untangle import _corner_dets, sub_hexes, untangle


def test_untangle_repairs_a_fold_and_keeps_the_boundary():
    m = structured_hex_mesh(6, 1, warp=0.0)
    X0 = m.points.copy()
    boundary = np.unique(m.bfaces)
    interior = np.setdiff1d(np.arange(m.n_points), boundary)
    centre = interior[np.argmin(np.linalg.norm(m.points[interior] - 0.5, axis=1))]
    m.points[centre] += np.array([0.3, 0.25, 0.2])  # far past its neighbours: folds the cells around it
    det = _corner_dets(m.points, sub_hexes(m.cells, 1))
    n_bad = int(np.any(det <= 0, axis=1).sum())
    assert n_bad > 0
    rep = untangle(m)
    det = _corner_dets(m.points, sub_hexes(m.cells, 1))
    assert rep["before"] == n_bad and rep["after"] == 0
    assert np.all(det > 0)
    assert np.array_equal(m.points[boundary], X0[boundary])
    # nodes far from the fold stay where they were
    far = np.linalg.norm(X0 - X0[centre], axis=1) > 0.6
    assert np.array_equal(m.points[far], X0[far])


def test_untangle_leaves_a_valid_mesh_alone():
    m = structured_hex_mesh(4, 1, warp=0.2)
    X0 = m.points.copy()
    rep = untangle(m)
    assert rep == {"before": 0, "after": 0, "moved": 0}
    assert np.array_equal(m.points, X0)

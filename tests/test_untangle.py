"""Local untangling: folded elements become valid (gmsh's minDetJac for curved ones), the
boundary does not move."""
import numpy as np
import pytest

from meshfactory import structured_hex_mesh
from oracles import gmsh_min_det_jac
from vesselhex.mesh.untangle import (_corner_dets, _det_cof, _jacobian, curved_validity, det_bounds,
                                     element_nodes, lagrange_1d, sub_hexes, untangle)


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
    assert (rep["before"], rep["after"], rep["moved"], rep["cells"].size) == (0, 0, 0, 0)
    assert np.array_equal(m.points, X0)


# ---------------------------------------------------------------- curved elements (gmsh oracle)
def wall_node_pushed_in(p: int, depth: float) -> tuple:
    """5^3 cube of order p whose wall face z = 0 has a high-order node of the middle element's
    wall face (its centre for even p) pushed inwards by `depth` element sizes: the element folds
    unless its interior nodes follow. Returns (mesh, pushed node)."""
    n = 5
    m = structured_hex_mesh(n, p)
    k = n * p + 1
    mid = n * p // 2
    node = mid + k * mid
    m.points[node, 2] += depth / n
    return m, node


@pytest.mark.parametrize("p", [2, 3])
def test_curved_fold_untangled_valid_in_gmsh(gmsh_api, tmp_path, p):
    m, node = wall_node_pushed_in(p, 0.7)
    assert node in set(m.bfaces[m.bface_tag == 1].ravel().tolist())
    X0 = m.points.copy()
    before = gmsh_min_det_jac(gmsh_api, m, tmp_path / "before.msh")
    assert np.count_nonzero(before <= 0) >= 1
    # our Bezier certificate agrees with gmsh on which elements fold
    bound = curved_validity(m)
    assert np.array_equal(np.flatnonzero(bound <= 0), np.flatnonzero(before <= 0))
    rep = untangle(m)
    after = gmsh_min_det_jac(gmsh_api, m, tmp_path / "after.msh")
    assert rep["before"] == np.count_nonzero(before <= 0) and rep["after"] == 0
    assert np.all(after > 0), after.min()
    boundary = np.unique(m.bfaces)
    assert np.array_equal(m.points[boundary], X0[boundary])  # the wall is where it was
    far = X0[:, 2] > 0.6 + 1e-9  # beyond the fold's element layer grown by two: untouched
    assert np.array_equal(m.points[far], X0[far])
    assert 0 < rep["moved"] and rep["seconds"] < 20


def test_det_bounds_bracket_sampled_minimum():
    """The Bezier lower bound is below every sampled det J and, refined, close to the minimum."""
    m = structured_hex_mesh(2, 2, warp=0.5, bend=0.3)
    X = element_nodes(m.points, m.cells, 2)
    lo, sampled = det_bounds(X, 2, depth=0)
    lo3, sampled3 = det_bounds(X, 2, depth=3)
    assert np.all(lo <= sampled + 1e-15) and np.all(lo3 <= sampled3 + 1e-15)
    assert np.all(lo3 >= lo - 1e-15)
    # a fine sampling of det J never goes below the bound
    V, D = lagrange_1d(2, np.linspace(0, 1, 21))
    det = _det_cof(_jacobian(X, (V, V, V), (D, D, D)))[0].reshape(X.shape[0], -1).min(axis=1)
    assert np.all(det >= lo3 - 1e-12)


def test_quality_report_counts_what_gmsh_calls_folded(gmsh_api, tmp_path, capsys):
    # a fold between the sample points of a p=2 element: the report's Bezier count is gmsh's
    from vesselhex import cli
    from vesselhex.quality import quality_report

    m, _ = wall_node_pushed_in(2, 0.7)
    q = gmsh_min_det_jac(gmsh_api, m, tmp_path / "m.msh")
    rep = quality_report(m)
    assert rep["det_jacobian_bound"]["n_not_positive"] == np.count_nonzero(q <= 0) >= 1
    assert cli.main(["quality", str(tmp_path / "m.msh")]) == 0
    out = capsys.readouterr().out
    assert f"det J bound       {np.count_nonzero(q <= 0)} element(s) not proven valid" in out
    ok, _ = wall_node_pushed_in(2, 0.0)
    assert quality_report(ok)["det_jacobian_bound"]["n_not_positive"] == 0


def cylinder_mesh(p: int, n_el: int) -> tuple:
    """(convolution surface, mesh, wall nodes, cap nodes) of a straight tube, radius 1, length 6."""
    from vesselhex.implicit.convolution import ConvolutionSurface
    from vesselhex.pipeline import DEFAULT_LEVEL, mesh_skeleton
    from vesselhex.skeleton import synthetic as S

    sk = S.straight(radius=1.0, length=6.0)
    surf = ConvolutionSurface(sk, level=DEFAULT_LEVEL)
    m = mesh_skeleton(sk, order=p, n_el=n_el).mesh
    return surf, m, np.unique(m.bfaces[m.bface_tag == 1]), np.unique(m.bfaces[m.bface_tag >= 2])


def assert_untangled_sliding(api, path, m, surf, wall, caps, X0) -> None:
    """untangle with the wall sliding: gmsh-valid, wall nodes on the surface, caps unmoved."""
    rep = untangle(m, surface=surf)
    q = gmsh_min_det_jac(api, m, path)
    assert rep["after"] == 0 and np.all(q > 0), (rep, q.min())
    v = np.abs(surf.value(m.points[wall])) / np.linalg.norm(surf.gradient(m.points[wall]), axis=1)
    assert v.max() <= 1e-6
    assert np.array_equal(m.points[caps], X0[caps])


@pytest.mark.parametrize("p", [1, 2])
def test_untangle_slides_wall_nodes_along_the_surface(gmsh_api, tmp_path, p):
    # a wall node moved along the wall past its neighbour folds wall elements: with the wall fixed
    # nothing can repair them; sliding wall nodes (projected back) can, caps stay put
    from vesselhex.mesh.untangle import untangle_linear

    surf, m, wall, caps = cylinder_mesh(p, 3 if p == 1 else 2)
    side = np.setdiff1d(wall, caps)
    z = m.points[side, 2]
    k = side[np.argmin(np.abs(z - 3.0) + 10 * (np.linalg.norm(m.points[side, :2], axis=1) < 0.99))]
    x, y, zk = m.points[k]
    a = np.arctan2(y, x) + 0.45  # about 1.5 element widths round the wall
    r = np.hypot(x, y)
    m.points[k] = surf.project(np.array([[r * np.cos(a), r * np.sin(a), zk]]), scale=np.ones(1)).points[0]
    assert np.count_nonzero(gmsh_min_det_jac(gmsh_api, m, tmp_path / "before.msh") <= 0) >= 1
    X0 = m.points.copy()
    fixed = untangle_linear(m)
    assert fixed["after"] >= 1  # the wall alone is folded
    m.points[:] = X0
    assert_untangled_sliding(gmsh_api, tmp_path / "after.msh", m, surf, wall, caps, X0)


@pytest.mark.parametrize("p", [2, 3])
def test_curved_untangling_slides_the_wall_where_the_wall_face_itself_folds(gmsh_api, tmp_path, p):
    # the first inner node of a straight (axial) wall edge slid along it to 0.1 of the edge (from
    # 1/p): the node lattice stays valid, but the edge's Lagrange curve stops and runs backwards
    # near the corner, so det J = 0 on it whatever the interior nodes do; sliding wall nodes
    # (projected back) repairs it
    from vesselhex.mesh.untangle import untangle_linear

    surf, m, wall, caps = cylinder_mesh(p, 2)
    F = m.bfaces[m.bface_tag == 1].reshape(-1, p + 1, p + 1)
    f = int(np.argmin(np.abs(m.points[F[:, 0, 0], 2] - 3.0)))
    edge = F[f, 0, :] if abs(m.points[F[f, 0, p], 2] - m.points[F[f, 0, 0], 2]) > 1e-3 else F[f, :, 0]
    a, b = m.points[edge[0]], m.points[edge[-1]]
    assert np.linalg.norm(np.cross(b - a, [0.0, 0.0, 1.0])) < 1e-9  # axial, straight
    m.points[edge[1]] = a + 0.1 * (b - a)
    assert np.count_nonzero(gmsh_min_det_jac(gmsh_api, m, tmp_path / "before.msh") <= 0) >= 1
    X0 = m.points.copy()
    assert untangle_linear(m)["before"] == 0  # the lattice is not folded
    assert untangle(m)["after"] >= 1  # the wall fixed: nothing can repair it
    m.points[:] = X0
    assert_untangled_sliding(gmsh_api, tmp_path / "after.msh", m, surf, wall, caps, X0)


def test_linear_hex_positive_at_its_corners_can_fold_inside(gmsh_api, tmp_path):
    # a trilinear hex with 8 positive corner Jacobians and det J < 0 inside: the report's
    # Bezier count catches it, as gmsh's minDetJac does, where corner sampling does not
    from vesselhex.mesh.hexmesh import HexMesh
    from vesselhex.quality import quality_report, scaled_jacobian

    X = np.array([[-0.421, -0.031, -0.301], [0.91, -0.053, 0.27], [-0.286, 0.83, 0.458], [0.877, 0.858, 0.365],
                  [0.098, 0.017, 1.075], [0.418, 0.184, 1.573], [0.238, 0.277, 1.106], [0.571, 0.877, 1.038]])
    cells = np.arange(8)[None]  # tensor order: i fastest, then j, then k
    faces = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 4, 5], [2, 3, 6, 7], [0, 2, 4, 6], [1, 3, 5, 7]])
    m = HexMesh(points=X, cells=cells, order=1, cell_block=np.zeros(1, np.int32), bfaces=faces,
                bface_tag=np.ones(6, np.int32), tag_names={1: "wall"})
    assert scaled_jacobian(m).min() > 0  # the 8 corners say valid
    q = gmsh_min_det_jac(gmsh_api, m, tmp_path / "h.msh")
    assert q[0] <= 0  # gmsh says folded
    assert quality_report(m)["det_jacobian_bound"]["n_not_positive"] == 1


def test_untangle_works_on_the_fold_not_the_mesh(gmsh_api, tmp_path):
    # a p=2 fold in one corner of a 14^3 mesh: untangle looks only at a sub-mesh around it (the
    # cells it reports), nodes elsewhere keep their exact bits, the result is valid in gmsh, and
    # a given seed gives the same as the computed one
    p, n = 2, 14
    m = structured_hex_mesh(n, p)
    k = n * p + 1
    node = 3 + k * 3  # a high-order wall node (z = 0) near the corner x = y = 0
    m.points[node, 2] += 0.7 / n
    seed = curved_validity(m) <= 0
    assert 1 <= seed.sum() <= 4
    X0 = m.points.copy()
    rep = untangle(m)
    assert rep["after"] == 0 and rep["before"] == seed.sum()
    assert rep["cells"].size < 0.1 * m.n_cells  # layers + 2 rings of cells around the fold
    touched = np.unique(m.cells[rep["cells"]])
    rest = np.setdiff1d(np.arange(m.n_points), touched)
    assert np.array_equal(m.points[rest], X0[rest])
    moved = np.flatnonzero(np.any(m.points != X0, axis=1))
    # nodes shared with cells outside the sub-mesh stay too
    outside = np.setdiff1d(np.arange(m.n_cells), rep["cells"])
    assert not np.isin(moved, m.cells[outside]).any()
    assert np.all(gmsh_min_det_jac(gmsh_api, m, tmp_path / "m.msh") > 0)
    Y = m.points.copy()
    m.points[:] = X0
    rep2 = untangle(m, seed=seed)
    assert np.array_equal(m.points, Y) and np.array_equal(rep2["cells"], rep["cells"])


def test_untangle_time_bound_covers_the_whole_stage():
    # many folds and a budget of 1 s: setup, optimisation and certification all fit in it
    m = structured_hex_mesh(10, 2)
    rng = np.random.default_rng(0)
    inner = np.flatnonzero(np.all((m.points > 0.05) & (m.points < 0.95), axis=1))
    pick = rng.choice(inner, 200, replace=False)
    m.points[pick] += rng.normal(0, 0.06, (200, 3))
    t = __import__("time").perf_counter()
    rep = untangle(m, time_limit=1.0)
    dt = __import__("time").perf_counter() - t
    assert rep["before"] > 10
    assert dt < 2.0 and rep["seconds"] < 2.0, dt


def test_one_blas_thread_sets_and_restores_openblas_threads():
    import scipy.optimize  # noqa: F401 (loads scipy's OpenBLAS)
    from threadpoolctl import threadpool_info

    from vesselhex.mesh.untangle import one_blas_thread

    def blas():
        return [d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"]

    before = blas()
    if not before:
        pytest.skip("no BLAS library loaded")
    with one_blas_thread():
        assert blas() == [1] * len(before)
    assert blas() == before


class _Pinning:
    """A 'surface' made of the given points only: projection takes a point to the nearest of them.
    Wall nodes sliding on it come back where they were, so the folds it holds cannot be repaired
    on it: what the edge of a sheet finer than the elements does to a real wall."""

    def __init__(self, points):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, dtype=float)
        self.tree = cKDTree(self.points)

    def project(self, x, scale=None, **_):
        from vesselhex.implicit.base import Projection

        d, i = self.tree.query(np.asarray(x, dtype=float).reshape(-1, 3))
        return Projection(points=self.points[i], converged=np.ones(len(i), dtype=bool), residual=np.zeros(len(i)))

    def gradient(self, x):
        x = np.asarray(x, dtype=float).reshape(-1, 3)
        g = np.zeros_like(x)
        g[:, :2] = x[:, :2]
        return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)


def test_release_frees_the_wall_nodes_of_folds_the_surface_holds(gmsh_api, tmp_path):
    """untangle's last resort: the wall nodes of the elements still folded leave the surface, by at
    most RELEASE_STEP element sizes per pass; caps, rims and every other wall node stay."""
    from vesselhex.mesh.untangle import RELEASE_STEP

    p = 2
    _, m, wall, caps = cylinder_mesh(p, 2)
    F = m.bfaces[m.bface_tag == 1].reshape(-1, p + 1, p + 1)
    f = int(np.argmin(np.abs(m.points[F[:, 0, 0], 2] - 3.0)))
    edge = F[f, 0, :] if abs(m.points[F[f, 0, p], 2] - m.points[F[f, 0, 0], 2]) > 1e-3 else F[f, :, 0]
    a, b = m.points[edge[0]], m.points[edge[-1]]
    m.points[edge[1]] = a + 0.1 * (b - a)  # the edge's curve runs backwards near a (see above)
    pin = _Pinning(m.points[wall])
    X0 = m.points.copy()
    with np.errstate(divide="ignore", invalid="ignore"):  # slid nodes can land on a neighbour's point
        slid = untangle(m, surface=pin)
    assert slid["after"] >= 1  # sliding on a surface that holds the fold: nothing to gain
    m.points[:] = X0
    size = float(np.linalg.norm(b - a))
    seed = curved_validity(m) <= 0
    folded_nodes = np.unique(m.cells[seed])
    for k in range(6):
        before = m.points.copy()
        rep = untangle(m, surface=pin, seed=seed, release=True)
        step = np.linalg.norm(m.points - before, axis=1)
        moved_wall = np.setdiff1d(wall[step[wall] > 0], caps)
        assert np.all(np.isin(moved_wall, folded_nodes))  # only the folded cells' wall nodes
        assert step[moved_wall].max() <= RELEASE_STEP * np.sqrt(3) * size * 1.01
        seed = curved_validity(m) <= 0
        if rep["after"] == 0:
            break
    assert rep["after"] == 0, (k, rep)
    q = gmsh_min_det_jac(gmsh_api, m, tmp_path / "released.msh")
    assert np.all(q > 0), q.min()
    assert np.array_equal(m.points[caps], X0[caps])
    off = np.linalg.norm(m.points[wall] - X0[wall], axis=1) > 0
    assert 1 <= off.sum() <= folded_nodes.size

"""End to end: skeleton -> convolution surface -> blocks -> mesh -> files, checked by outside oracles.

gmsh (Bezier bounds of det J, its own Lagrange Jacobians and Gauss rules), VTK (Verdict scaled
Jacobian, Lagrange hexahedron shape functions) and analytic values (cylinder volume, the
convolution field on the wall).
"""
from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

from conftest import data_path
from vesselhex import quality as Q
from vesselhex.blocks import checks
from vesselhex.blocks.build import build_blocks
from vesselhex.blocks.structure import FACE_WALL
from vesselhex.errors import MeshingError
from vesselhex.implicit.convolution import ConvolutionSurface
from vesselhex.io.msh import write_msh
from vesselhex.io.ordering import GMSH_HEX_TYPES, tensor_to_vtk_hex
from vesselhex.io.vtu import write_vtu
from vesselhex.mesh.generate import generate_mesh
from vesselhex import pipeline
from vesselhex.pipeline import build_and_mesh, DEFAULT_LEVEL, mesh_skeleton
from vesselhex.skeleton import synthetic as S
from vesselhex.skeleton.readers import read_skeleton
from blockfactory import assert_valid_conforming
from oracles import vtk_scaled_jacobian

gmsh = pytest.importorskip("gmsh")

SYNTH_CASES = range(1, 11)
ORDERS = (1, 2, 3)
N_ELS = (1, 2, 4)


# ---------------------------------------------------------------- helpers


def synth_skeleton(case: int):
    return read_skeleton(data_path("synthaorta", "skeletons", f"SkeletonNodes_{case}.bin"))


@functools.lru_cache(maxsize=4)
def surface_and_blocks(key: str):
    """(skeleton, surface, blocks) for a named skeleton; cached: blocks do not depend on p or n_el."""
    sk = synth_skeleton(int(key[6:])) if key.startswith("synth_") else SKELETONS[key]()
    surface = ConvolutionSurface(sk, level=DEFAULT_LEVEL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            blocks = build_blocks(sk, surface)
        except MeshingError:  # the automatic path may still find a variant that builds
            blocks = None
    return sk, surface, blocks


def gmsh_open_volume(api, path):
    """Open a .msh in gmsh; return (hex type, element tags sorted, gmsh's element count)."""
    api.clear()
    api.open(str(path))
    types, tags, _ = api.model.mesh.getElements(3)
    assert len(types) == 1, f"expected one hexahedron type, gmsh found {list(types)}"
    t = int(types[0])
    etags = np.sort(np.asarray(api.model.mesh.getElementsByType(t)[0], dtype=np.int64))
    return t, etags


def gmsh_min_det_jac(api, path) -> np.ndarray:
    _, etags = gmsh_open_volume(api, path)
    return np.asarray(api.model.mesh.getElementQualities(etags, "minDetJac"))


def gmsh_volume(api, path, p: int) -> float:
    """Volume of the opened .msh by gmsh's Gauss rule (exact for det J of degree 3p - 1 per axis)."""
    t, etags = gmsh_open_volume(api, path)
    lc, w = api.model.mesh.getIntegrationPoints(t, f"Gauss{3 * p}")
    det = np.asarray(api.model.mesh.getJacobians(t, lc)[1]).reshape(etags.size, -1)
    return float(np.sum(det @ np.asarray(w)))


def describe_bad(q: np.ndarray, mesh=None, blocks=None) -> str:
    bad = np.flatnonzero(q <= 0)
    msg = f"{bad.size} of {q.size} elements minDetJac <= 0 (min {q.min():.3g}"
    if mesh is not None:
        bb = np.unique(mesh.cell_block[bad])
        msg += f", in blocks {bb[:8].tolist()}"
        if blocks is not None:
            msg += f", block_branch {np.unique(blocks.block_branch[bb]).tolist()}"
    return msg + ")"


def polygon_factor(blocks) -> float:
    """Area ratio of the inscribed n-gon to its circle, n = wall vertices around the inlet cap: the
    trilinear blocks cut the round wall by straight chords, so their volume is about this factor
    times the curved mesh's."""
    from vesselhex.blocks.structure import FACE_CAP0, HEX_FACES

    quads = blocks.hexes[:, HEX_FACES]  # (nb, 6, 4)
    cap = np.unique(quads[blocks.face_tags == FACE_CAP0])
    wall = np.unique(quads[blocks.face_tags == FACE_WALL])
    n = np.intersect1d(cap, wall).size
    return n * np.sin(2 * np.pi / n) / (2 * np.pi)


SKELETONS = {
    "aortic_arch": lambda: S.aortic_arch(),
    "straight": lambda: S.straight(radius=1.0, length=5.0),
    "bifurcation": lambda: S.bifurcation(),
    "T_90": lambda: S.bifurcation(90, 90),
    "sharp_Y_20": lambda: S.bifurcation(10, 10),
    "ratio_0.3": lambda: S.bifurcation(35, 35, 1.0, 0.3, 0.3),
    "ratio_1": lambda: S.bifurcation(35, 35, 1.0, 1.0, 1.0),
    "straight_ahead_3_70": lambda: S.bifurcation(3, 70, 1.0, 0.8, 0.6),
    "out_of_plane": lambda: S.bifurcation(40, 40, 1.0, 0.8, 0.7, out_of_plane=45.0),
}



# Cases 1, 4, 5, 6, 8 and 10 are valid at every (p, n_el) as built; the others have 1-10 curved
# elements folded at the wall of the flares between close side branches, which the untangling
# (wall nodes sliding along the surface) repairs in at most 4 s of its 10 s here (SynthAorta
# 2, 3, 7, 9 at p = 2, 3), so the result does not depend on the machine's speed.


# ---------------------------------------------------------------- 1. SynthAorta, every (p, n_el)
@pytest.mark.shared_data
@pytest.mark.slow
@pytest.mark.parametrize("p", ORDERS)
@pytest.mark.parametrize("case", SYNTH_CASES)
def test_synthaorta_valid_in_gmsh(gmsh_api, tmp_path, monkeypatch, case, p):
    # the product's automatic path (block variants, then untangling), with the untangling bounded
    # to 10 s a mesh (default 60 s) so that the 90 meshes of the matrix fit in CI time
    monkeypatch.setattr(pipeline, "UNTANGLE_SECONDS", 10.0)
    sk, surface, _ = surface_and_blocks(f"synth_{case}")
    failures = []
    for n_el in N_ELS:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                blocks, mesh, info = build_and_mesh(sk, surface, p, n_el)
        except MeshingError as exc:  # keep going: the other n_el tell more
            failures.append(f"n_el={n_el}: MeshingError: {exc}")
            continue
        assert mesh.n_cells == blocks.n_blocks * n_el**3
        path = tmp_path / f"case{case}_p{p}_n{n_el}.msh"
        write_msh(path, mesh, binary=True)
        q = gmsh_min_det_jac(gmsh_api, path)
        assert q.size == mesh.n_cells
        if not np.all(q > 0):
            failures.append(f"n_el={n_el} (block variant {info['variant']}): {describe_bad(q, mesh, blocks)}")
        path.unlink()
    assert not failures, f"SynthAorta case {case}, p={p}: " + "; ".join(failures)


# ---------------------------------------------------------------- 2. SynthAorta case 1 quality
@pytest.mark.shared_data
@pytest.mark.slow
def test_synthaorta_case1_quality_p1_n8(monkeypatch):
    monkeypatch.setattr(pipeline, "UNTANGLE_SECONDS", 10.0)
    sk, surface, _ = surface_and_blocks("synth_1")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, mesh, _ = build_and_mesh(sk, surface, 1, 8)
    s = Q.summarize(Q.scaled_jacobian(mesh))
    figures = f"scaled Jacobian min {s['min']:.4f} median {s['median']:.4f} ({s['n']} elements; authors 0.11 / 0.96)"
    print(figures)
    assert s["median"] >= 0.95 and s["min"] >= 0.2, figures


# ---------------------------------------------------------------- 3. quality vs VTK and gmsh


def test_linear_scaled_jacobian_equals_vtk_on_pipeline_mesh():
    res = mesh_skeleton(S.bifurcation(), order=1, n_el=2)
    ours = Q.scaled_jacobian(res.mesh)
    ref = vtk_scaled_jacobian(res.mesh.points, res.mesh.cells[:, tensor_to_vtk_hex(1)])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    assert res.report["scaled_jacobian"]["min"] == pytest.approx(ref.min(), abs=1e-9)
    assert res.report["scaled_jacobian"]["median"] == pytest.approx(np.median(ref), abs=1e-9)


def test_high_order_scaled_jacobian_equals_gmsh_on_pipeline_mesh(gmsh_api, tmp_path):
    p = 2
    res = mesh_skeleton(S.bifurcation(), order=p, n_el=2)
    path = tmp_path / "bif_p2.msh"
    write_msh(path, res.mesh, binary=True)
    t, etags = gmsh_open_volume(gmsh_api, path)
    assert t == GMSH_HEX_TYPES[p] and etags.size == res.mesh.n_cells
    local = gmsh_api.model.mesh.getElementProperties(t)[4]  # the element's own nodes
    jac, det, _ = gmsh_api.model.mesh.getJacobians(t, local)
    J = np.asarray(jac).reshape(etags.size, -1, 3, 3)
    sj_gmsh = (np.linalg.det(J) / np.prod(np.linalg.norm(J, axis=3), axis=2)).min(axis=1)
    sj = Q.scaled_jacobian(res.mesh)
    np.testing.assert_allclose(sj, sj_gmsh, rtol=0, atol=1e-9)
    assert res.report["scaled_jacobian"]["min"] == pytest.approx(sj_gmsh.min(), abs=1e-9)
    det = np.asarray(det).reshape(etags.size, -1)
    np.testing.assert_allclose(Q.min_det_jacobian(res.mesh), det.min(axis=1), rtol=0,
                               atol=1e-9 * np.abs(det).max())


# ---------------------------------------------------------------- 4. wall nodes on the surface
def wall_residuals(mesh, surface) -> np.ndarray:
    nodes = np.unique(mesh.bfaces[mesh.bface_tag == FACE_WALL])
    x = mesh.points[nodes]
    v, g = surface.value_and_gradient(x)
    return np.abs(v) / np.linalg.norm(g, axis=1) / surface.local_radius(x)


@pytest.mark.parametrize("key", ["bifurcation", "aortic_arch",
                                 pytest.param("synth_1", marks=pytest.mark.shared_data)])
def test_wall_nodes_on_convolution_surface(key):
    sk, surface, _ = surface_and_blocks(key)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, mesh, _ = build_and_mesh(sk, surface, 2, 2)
    r = wall_residuals(mesh, surface)
    assert r.size > 0 and np.all(np.isfinite(r))
    print(f"{key}: {r.size} wall nodes, max |F - c| / |grad F| = {r.max():.2e} local radii")
    assert r.max() <= 1e-6, f"{np.count_nonzero(r > 1e-6)} of {r.size} wall nodes off the surface (max {r.max():.3g} radii)"


# ---------------------------------------------------------------- 5. cylinder volume convergence
def test_straight_skeleton_surface_is_exact_cylinder():
    R, L = 1.0, 5.0
    surface = ConvolutionSurface(S.straight(R, L), level=DEFAULT_LEVEL)
    th = np.linspace(0, 2 * np.pi, 17)
    z = np.linspace(0, L, 11)
    T, Z = np.meshgrid(th, z)
    x = np.stack([R * np.cos(T).ravel(), R * np.sin(T).ravel(), Z.ravel()], axis=1)
    v, g = surface.value_and_gradient(x)
    assert np.abs(v / np.linalg.norm(g, axis=1)).max() <= 1e-12


@pytest.mark.parametrize("p", ORDERS)
def test_cylinder_volume_converges(gmsh_api, tmp_path, p):
    R, L = 1.0, 5.0
    exact = np.pi * R * R * L
    n_els = (1, 2, 4) if p > 1 else (2, 4, 8)
    _, surface, blocks = surface_and_blocks("straight")
    err = []
    for n_el in n_els:
        mesh = generate_mesh(blocks, surface, order=p, n_el=n_el)
        path = tmp_path / f"cyl_{p}_{n_el}.msh"
        write_msh(path, mesh, binary=True)
        err.append(abs(gmsh_volume(gmsh_api, path, p) - exact) / exact)
    rates = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    msg = f"p={p}: relative volume errors {['%.3e' % e for e in err]} at n_el {n_els}, rates {np.round(rates, 2).tolist()}"
    print(msg)
    assert err[-1] < err[0] and np.all(rates >= p + 1 - 0.1), msg


# ---------------------------------------------------------------- 6. .vtu (VTK) vs .msh (gmsh) volume
def vtk_lagrange_volume(path) -> float:
    """Volume of a .vtu of Lagrange hexahedra with VTK's own shape functions and node order."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    rd = vtk.vtkXMLUnstructuredGridReader()
    rd.SetFileName(str(path))
    rd.Update()
    ug = rd.GetOutput()
    types = np.unique(vtk_to_numpy(ug.GetCellTypes()))
    assert types.tolist() == [vtk.VTK_LAGRANGE_HEXAHEDRON], types
    cells = ug.GetCells()
    off = vtk_to_numpy(cells.GetOffsetsArray())
    npc = int(off[1] - off[0])
    conn = vtk_to_numpy(cells.GetConnectivityArray()).reshape(-1, npc)
    X = vtk_to_numpy(ug.GetPoints().GetData())[conn]  # (ne, npc, 3)
    cell = ug.GetCell(0)
    order = round(npc ** (1 / 3)) - 1
    g, w = np.polynomial.legendre.leggauss(2 * order)
    g, w = 0.5 * (g + 1), 0.5 * w  # on [0, 1]
    vol = 0.0
    for a, wa in zip(g, w):
        for b, wb in zip(g, w):
            for c, wc in zip(g, w):
                d = [0.0] * (3 * npc)
                cell.InterpolateDerivs([a, b, c], d)
                D = np.asarray(d).reshape(npc, 3)  # VTK interleaves: d N_k / d (r, s, t)
                J = np.einsum("kd,ekx->exd", D, X)
                vol += wa * wb * wc * np.linalg.det(J).sum()
    return float(vol)


def test_vtu_and_msh_same_volume(gmsh_api, tmp_path):
    p = 2
    res = mesh_skeleton(S.bifurcation(), order=p, n_el=2)
    write_msh(tmp_path / "b.msh", res.mesh, binary=False)
    write_vtu(tmp_path / "b.vtu", res.mesh, {"scaled_jacobian": Q.scaled_jacobian(res.mesh)})
    v_msh = gmsh_volume(gmsh_api, tmp_path / "b.msh", p)
    v_vtu = vtk_lagrange_volume(tmp_path / "b.vtu")
    assert v_vtu == pytest.approx(v_msh, rel=1e-9)
    # the block structure is a coarse trilinear version of the same vessel (chords instead of arcs)
    v_blocks = checks.block_volume(res.blocks.vertices, res.blocks.hexes)
    assert v_blocks == pytest.approx(polygon_factor(res.blocks) * v_msh, rel=0.05)


# ---------------------------------------------------------------- 8. bifurcation family
FAMILY = ["T_90", "sharp_Y_20", "ratio_0.3", "ratio_1", "straight_ahead_3_70", "out_of_plane"]


@pytest.mark.parametrize("p,n_el", [(2, 2), (3, 1), (3, 4)])
@pytest.mark.parametrize("key", FAMILY)
def test_bifurcation_family(gmsh_api, tmp_path, monkeypatch, key, p, n_el):
    # the product's automatic path: block variants are tried until the mesh is valid (untangling
    # bounded to 10 s as in the SynthAorta matrix)
    monkeypatch.setattr(pipeline, "UNTANGLE_SECONDS", 10.0)
    sk, surface, _ = surface_and_blocks(key)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        blocks, mesh, info = build_and_mesh(sk, surface, p, n_el)
    assert_valid_conforming(blocks, n_caps=3, label=key)

    path = tmp_path / f"{key}.msh"
    write_msh(path, mesh, binary=True)
    q = gmsh_min_det_jac(gmsh_api, path)
    print(f"{key} p={p} n_el={n_el}: block variant {info['variant']} of those tried {info['tried']}")
    v_mesh = gmsh_volume(gmsh_api, path, p)
    v_blocks = checks.block_volume(blocks.vertices, blocks.hexes)
    f = polygon_factor(blocks)
    print(f"{key}: {blocks.n_blocks} blocks, volume blocks {v_blocks:.5g}, mesh {v_mesh:.5g}, "
          f"ratio {v_blocks / v_mesh:.4f} (inscribed polygon {f:.4f}); gmsh minDetJac min {q.min():.4g}")
    assert np.all(q > 0), f"{key}: {describe_bad(q, mesh, blocks)}"
    assert v_blocks == pytest.approx(f * v_mesh, rel=0.05), f"{key}: blocks {v_blocks:.4g} vs mesh {v_mesh:.4g} x {f:.4f}"
    # linear single-element mesh = the blocks with their (already projected) wall vertices
    m1 = generate_mesh(blocks, surface, order=1, n_el=1)
    assert Q.min_det_jacobian(m1).min() > 0


def test_variant_valid_on_the_proxy_but_folded_at_full_resolution_gets_a_second_try(gmsh_api, tmp_path, monkeypatch):
    # ratio 0.3 symmetric bifurcation at p=3, n_el=4: the two-layer junction is valid on the
    # linear proxy but folds (16 elements) at full resolution; the four-layer one is valid. The
    # other variants do not apply here (no side branch) and build the same blocks: not meshed again
    monkeypatch.setattr(pipeline, "UNTANGLE_SECONDS", 0.0)  # no repair: the blocks must do it
    sk = S.bifurcation(35, 35, 1.0, 0.3, 0.3)
    surface = ConvolutionSurface(sk, level=pipeline.DEFAULT_LEVEL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        blocks, mesh, info = build_and_mesh(sk, surface, 3, 4)
    assert info["tried"][0][0] > 0 and len(info["tried"]) == 2, info["tried"]
    assert [v for _, _, v in info["proxy"]] == [0, 2], info["proxy"]
    path = tmp_path / "r03_p3n4.msh"
    write_msh(path, mesh, binary=True)
    q = gmsh_min_det_jac(gmsh_api, path)
    assert info["variant"] == 2 and np.all(q > 0), describe_bad(q, mesh, blocks)


def test_large_block_structures_are_meshed_as_built(monkeypatch):
    # above SINGLE_VARIANT_BLOCKS blocks no other variant is built or ranked: folds go to the
    # untangling (here the ratio-0.3 bifurcation, whose first variant folds at p=3 n_el=4)
    monkeypatch.setattr(pipeline, "SINGLE_VARIANT_BLOCKS", 100)
    monkeypatch.setattr(pipeline, "UNTANGLE_SECONDS", 0.0)
    calls = []
    real = pipeline.build_blocks
    monkeypatch.setattr(pipeline, "build_blocks", lambda *a, **k: calls.append(1) or real(*a, **k))
    sk = S.bifurcation(35, 35, 1.0, 0.3, 0.3)
    surface = ConvolutionSurface(sk, level=pipeline.DEFAULT_LEVEL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        blocks, _, info = build_and_mesh(sk, surface, 3, 4)
    assert blocks.n_blocks > 100
    assert len(calls) == 1 and info["variant"] == 0 and info["proxy"] == [] and len(info["tried"]) == 1, info


def _skeleton_from_directions(dirs, lengths, radius: float, n: int = 6):
    """A bifurcation at the origin: three straight branches along unit dirs (3, 3)."""
    from vesselhex.skeleton.graph import Skeleton

    pts, edges = [np.zeros(3)], []
    for d, L in zip(dirs, lengths):
        prev = 0
        for t in np.linspace(0, 1, n)[1:]:
            pts.append(t * L * np.asarray(d))
            edges.append((prev, len(pts) - 1))
            prev = len(pts) - 1
    return Skeleton(points=np.array(pts), radii=np.full(len(pts), radius), edges=np.array(edges))


def test_block_structure_does_not_depend_on_orientation():
    # a mildly out-of-plane Y (daughters 55 deg apart, 145 deg from the parent) taken from a
    # vessel_tree junction: when the clean-section rays stood in an arbitrary frame
    # (any_perpendicular), one of its first sections stood 0.3 r off where it stands in rotated
    # coordinates (min scaled Jacobian 0.03 at p=1 n_el=2, against 0.24); the rays now start
    # from the junction's line d, and the structure is the same in every orientation
    from scipy.spatial.transform import Rotation

    dirs = np.array([[-0.807, -0.588, 0.053], [0.346, 0.893, -0.29], [0.872, 0.155, -0.465]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    sk = _skeleton_from_directions(dirs, (12.8, 10.9, 10.9), 0.5)
    surface = ConvolutionSurface(sk, level=DEFAULT_LEVEL)
    blocks = build_blocks(sk, surface)
    q = Q.scaled_jacobian(generate_mesh(blocks, surface, order=1, n_el=2))
    for seed in range(3):
        R = Rotation.random(random_state=seed).as_matrix()
        skr = _skeleton_from_directions(dirs @ R.T, (12.8, 10.9, 10.9), 0.5)
        br = build_blocks(skr, ConvolutionSurface(skr, level=DEFAULT_LEVEL))
        assert np.array_equal(br.hexes, blocks.hexes)
        np.testing.assert_allclose(br.vertices @ R, blocks.vertices, atol=1e-9)
    assert q.min() >= 0.2, q.min()

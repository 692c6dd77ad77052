"""The surface path on synthetic vessels (synth.surfaces.tube_surface: marching cubes of a
convolution surface, ends cut open by planes), against outside oracles: gmsh's minDetJac of every
element, the skeleton's own terminal and junction counts, and the fidelity of the mesh to the
triangles it was given (igl distances)."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from oracles import gmsh_min_det_jac
from vesselhex.fidelity import local_radius, wall_triangles
from vesselhex.skeleton import synthetic as S
from vesselhex.surface_pipeline import mesh_surface_file
from vesselhex.synth.dissection import write_stl
from vesselhex.synth.surfaces import tube_surface

CASES = {
    # the cut leaves sliver triangles at a rim, where projecting into the cap plane crawls: its
    # wall points were lost ("could not be placed on the surface") before they counted as placed
    # within 1e-6 r (implicit.base.ON_SURFACE)
    "y30": lambda: S.bifurcation(30, 30),
    "t90": lambda: S.bifurcation(90, 0, 1.0, 0.5, 1.0),
    # the cut of the thin daughter leaves a spike on its rim (a wall triangle with two rim edges,
    # flat in the cap plane): its cap was non-manifold before the spike was trimmed
    "y70_10": lambda: S.bifurcation(70, 10, 1.0, 0.4, 0.9),
    "out_of_plane": lambda: S.bifurcation(40, 40, 1.0, 0.8, 0.7, out_of_plane=45),
    # at p = 1 untangling left 2 junction elements positive at their corners but folded inside
    # (gmsh's minDetJac < 0); the linear stage is now followed by the true-Jacobian one there
    "y45": lambda: S.bifurcation(45, 45, 1.0, 0.9, 0.9),
    # a wall triangle at a rim lies all but in the cap plane (tilted by ~1e-7 rad): projecting
    # into that plane stood still on it, and a cross-section wall point was lost; the projection
    # now has a last resort there (onto the rim, or where that face crosses the plane)
    "tree4s23": lambda: S.vessel_tree(4, seed=23),
}


# closed, rounded ends (no rims): each is found and cut flat (surface.caps.cut_dome_ends)
CLOSED = {
    # the parent's blunt end: its geodesic extreme is on the end's rim, where the faces' normals
    # point sideways; the end is found from its apex along the neighbourhood's axis (caps._apex)
    "closed_y45": lambda: S.bifurcation(45, 45, 1.0, 0.9, 0.9),
    # the thin side branch's blunt end: normals around its rim are too few and lopsided; found
    # from the shape of the tube behind it (caps._apex_by_shape), measured on the surface as it
    # was before the other ends were cut
    "closed_t90": lambda: S.bifurcation(90, 0, 1.0, 0.5, 1.0),
}


@pytest.mark.parametrize("name", sorted(CASES) + sorted(CLOSED))
def test_synthetic_surface_meshes_valid_and_faithful(name, tmp_path, gmsh_api):
    import igl

    sk = (CASES | CLOSED)[name]()
    V, F = tube_surface(sk, cut=None if name in CLOSED else 1.0)
    path = tmp_path / f"{name}.stl"
    write_stl(path, V, F)
    V = V.astype(np.float32).astype(np.float64)  # as the file holds it (binary STL: float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mesh_surface_file(path, order=1, n_el=2)
    assert len(r.caps) == len(sk.terminals())
    assert len(r.skeleton.junctions()) == len(sk.junctions())
    q = gmsh_min_det_jac(gmsh_api, r.mesh, tmp_path / f"{name}.msh")
    assert np.all(q > 0), f"{name}: {int((q <= 0).sum())} elements with minDetJac <= 0"
    if name in CLOSED:  # the rounded ends are cut off: the report measures against what is left
        assert r.report["fidelity"]["surface_to_wall"]["n_over"] == 0
        return
    # every input vertex within 0.1 local radii of the mesh wall (caps excluded: their vertices
    # lie in the mesh's cap planes), every wall node on the input
    wall = np.unique(r.mesh.bfaces[r.mesh.bface_tag == 1])
    x = r.mesh.points[wall]
    lr = local_radius(r.skeleton, x)
    # on the surface they were projected on (the prepared one: rims flattened into their cap
    # planes) to 1e-6 r; on the file's own triangles to 1e-5 r, the flattening of a rim that
    # float32 rounding left 1e-6 off its plane (coordinates ~100 x r in a 4-generation tree)
    assert (np.linalg.norm(r.surface.closest(x)[0] - x, axis=1) / lr).max() <= 1e-6
    d_nodes = np.sqrt(igl.point_mesh_squared_distance(x, V, F)[0]) / lr
    assert d_nodes.max() <= 1e-5
    d = np.sqrt(igl.point_mesh_squared_distance(V, r.mesh.points, wall_triangles(r.mesh))[0])
    assert (d / local_radius(r.skeleton, V)).max() <= 0.1
    assert r.report["fidelity"]["surface_to_wall"]["n_over"] == 0


@pytest.mark.parametrize("case", [(90.0, 0.0, 0.5, 1.0), (70.0, 10.0, 0.4, 0.9)], ids=["t90", "y70_10"])
def test_side_branch_junction_where_its_axis_meets_the_parent(case):
    """A side branch on a through-going parent: the extracted junction lies where the side
    branch's axis meets the parent's (the skeleton's own junction point) within 0.15 parent
    radii (measured: at most 0.045 on t90, 0.092 on y70_10), whatever 1e-6 relative noise on the vertices does to the decimated copy that is
    contracted (8,000 triangles here; before the junction was placed by the side branch's axis,
    errors of 0.18-0.37 r at these 4 seeds). Junctions found as deep points of the lumen slide
    along the parent: on a tube every point of its axis is equally deep."""
    from vesselhex.skeleton.extract import extract_skeleton
    from vesselhex.surface import prepare_surface

    a1, a2, r1, r2 = case
    sk = S.bifurcation(a1, a2, 1.0, r1, r2)
    true = sk.points[sk.degree() == 3][0]
    V, F = tube_surface(sk, cut=1.0)
    errs = []
    for seed in range(4):
        Vj = V + np.random.default_rng(seed).normal(scale=1e-6 * np.ptp(V), size=V.shape)
        ps = prepare_surface((Vj, F))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = extract_skeleton(ps.V, ps.F, caps=ps.caps, max_triangles=8000)
        J = s.points[s.degree() == 3]
        assert len(J) == 1
        errs.append(float(np.linalg.norm(J[0] - true)) / 1.0)  # parent radius 1
    print(f"junction error / parent radius: {np.round(errs, 3).tolist()}")
    assert max(errs) <= 0.15, f"junction {max(errs):.3g} parent radii from where the axes meet"


def test_junctions_remeshed_with_four_layers_where_two_miss_the_input(tmp_path, gmsh_api):
    """The aortic arch's supra-aortic openings (side branches of radius 4-6 on a 12 mm aorta):
    with two block layers per junction half-tube the mesh wall cuts the flanks of the openings
    (0.22 r, 151 of 20,000 samples over 0.1 r when this was written); the run sees it, meshes
    again with four and keeps that mesh, which follows the input within 0.1 r. Checked against
    the input itself (libigl distances) and gmsh's minDetJac, not only the run's own report."""
    import igl

    V, F = tube_surface(S.aortic_arch(), spacing=0.3, cut=1.0)
    path = tmp_path / "arch.stl"
    write_stl(path, V, F)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mesh_surface_file(path, order=1, n_el=2)
        plain = mesh_surface_file(path, order=1, n_el=2, retry=False)
    rt = r.report["fidelity_retry"]
    print(rt)
    assert rt["kept"] and rt["before"]["samples_over"] > 0
    assert r.summary()["fidelity_retry"] == rt  # in `vesselhex mesh --json` too
    assert rt["after"]["max"] < rt["before"]["max"]
    # the plain run is the mesh the retry started from
    assert plain.report["fidelity"]["surface_to_wall"]["max"] == pytest.approx(rt["before"]["max"], rel=1e-9)
    assert "fidelity_retry" not in plain.report
    assert r.blocks.n_blocks > plain.blocks.n_blocks  # four layers: 24 blocks per branch end instead of 12
    q = gmsh_min_det_jac(gmsh_api, r.mesh, tmp_path / "arch.msh")
    assert np.all(q > 0), f"{int((q <= 0).sum())} elements with minDetJac <= 0"
    wall = np.unique(r.mesh.bfaces[r.mesh.bface_tag == 1])
    x = r.mesh.points[wall]
    assert (np.sqrt(igl.point_mesh_squared_distance(x, V, F)[0]) / local_radius(r.skeleton, x)).max() <= 1e-6
    # the input wall sampled afresh (another seed than the run's), each sample to the mesh wall
    from vesselhex.fidelity import sample_surface

    smp, _ = sample_surface(V, F, 20000, seed=1)
    d = np.sqrt(igl.point_mesh_squared_distance(smp, r.mesh.points, wall_triangles(r.mesh))[0])
    assert (d / local_radius(r.skeleton, smp)).max() <= 0.1

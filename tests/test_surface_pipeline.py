"""Surface input end to end on real vessels (../shared/data/surfaces), against outside oracles:
gmsh (minDetJac, Gauss volume), libigl point/mesh distances, the capped input surface.

Each surface is meshed once at p=1 with its skeleton extracted (the full pipeline); the skeleton
is written to JSON and the p=2 mesh reuses it through skeleton_path (same blocks, less time).
"""
from __future__ import annotations

import functools
import warnings

import igl
import meshio
import numpy as np
import pytest

from conftest import data_path
from meshfactory import tube
from vesselhex import cli
from vesselhex.fidelity import local_radius, wall_fidelity, wall_samples, wall_triangles
from vesselhex.io.msh import write_msh
from vesselhex.skeleton.readers import read_skeleton, write_skeleton_json
from vesselhex.surface import prepare_surface
from vesselhex.surface_pipeline import mesh_surface_file

gmsh = pytest.importorskip("gmsh")

SURFACES = ["abdominal-aorta-open", "abdominal-aorta-capped", "aorta-segment-closed",
            "carotid-bifurcation-metres", "coronary-phantom"]
# open ends (caps) and bifurcations. Coronary phantom: 7 open ends (inlet r 3.1 mm, six outlets
# r 2.0 mm); pictures of the surface (pyvista, three axis views) show a tree with 5 bifurcations,
# the number a binary tree with 7 ends has.
EXPECTED = {"abdominal-aorta-open": (3, 1), "abdominal-aorta-capped": (3, 1), "aorta-segment-closed": (2, 0),
            "carotid-bifurcation-metres": (3, 1), "coronary-phantom": (7, 5)}


def surface_file(name: str):
    return data_path("surfaces", f"{name}.stl")


@functools.lru_cache(maxsize=None)
def run_uncaptured(name: str, tmp: str):
    """(Result, warnings) at p = 2 as run, with capture=False: the wall nodes where the
    projection put them."""
    run(name, 1, tmp)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        r = mesh_surface_file(surface_file(name), order=2, n_el=2, skeleton_path=f"{tmp}/{name}.json",
                              capture=False)
    return r, [str(x.message) for x in w]


@functools.lru_cache(maxsize=None)
def run(name: str, p: int, tmp: str):
    """(Result, warnings) for one surface at order p, n_el=2; p=2 reuses the p=1 skeleton."""
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        if p == 1:
            r = mesh_surface_file(surface_file(name), order=1, n_el=2)
            write_skeleton_json(f"{tmp}/{name}.json", r.skeleton)
        else:
            run(name, 1, tmp)
            r = mesh_surface_file(surface_file(name), order=p, n_el=2, skeleton_path=f"{tmp}/{name}.json")
    return r, [str(x.message) for x in w]


@pytest.fixture(scope="module")
def tmpdir_str(tmp_path_factory):
    return str(tmp_path_factory.mktemp("surface_pipeline"))




def gmsh_quality_and_volume(api, path, p: int) -> tuple[np.ndarray, float]:
    api.clear()
    api.open(str(path))
    types, _, _ = api.model.mesh.getElements(3)
    assert len(types) == 1
    t = int(types[0])
    etags = np.sort(np.asarray(api.model.mesh.getElementsByType(t)[0], dtype=np.int64))
    q = np.asarray(api.model.mesh.getElementQualities(etags, "minDetJac"))
    lc, wts = api.model.mesh.getIntegrationPoints(t, f"Gauss{3 * p}")
    det = np.asarray(api.model.mesh.getJacobians(t, lc)[1]).reshape(etags.size, -1)
    return q, float(np.sum(det @ np.asarray(wts)))


def closed_volume(V: np.ndarray, F: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


# Known gaps of the shared surfaces: none at present (the coronary phantom's sharp carinas, cut
# by up to 0.20 r before wall nodes were moved onto them, are followed: test_wall_fidelity here,
# and capture itself against a known ridge in test_capture.py)
KNOWN_GAPS: dict = {}


def _known_gap(request, *key):
    if key in KNOWN_GAPS:
        request.applymarker(pytest.mark.xfail(reason=KNOWN_GAPS[key], strict=False))


# ------------------------------------------------------------------------------ validity
@pytest.mark.parametrize("p", [1, 2])
@pytest.mark.parametrize("name", SURFACES)
def test_surface_meshes_valid_in_gmsh(gmsh_api, tmpdir_str, tmp_path, name, p, request):
    _known_gap(request, name, "valid", p)
    r, w = run(name, p, tmpdir_str)
    out = tmp_path / f"{name}_p{p}.msh"
    write_msh(out, r.mesh)
    q, vol = gmsh_quality_and_volume(gmsh_api, out, p)
    ps = prepare_surface(surface_file(name))
    v_ref = closed_volume(ps.V, ps.F)
    bad = np.flatnonzero(q <= 0)
    bb = np.unique(r.mesh.cell_block[bad])
    print(f"{name} p={p}: {r.blocks.n_blocks} blocks, {q.size} elements, gmsh minDetJac min {q.min():.4g}, "
          f"{bad.size} <= 0 in blocks {bb[:10].tolist()} (branches {np.unique(r.blocks.block_branch[bb]).tolist()}, "
          f"-1 = junction); volume / capped surface volume {vol / v_ref:.4f}; timings "
          f"{ {k: round(v, 2) for k, v in r.timings.items()} }; warnings {w}")
    assert np.all(q > 0), f"{name} p={p}: {bad.size} of {q.size} elements with minDetJac <= 0 (min {q.min():.3g})"
    # the issue's 3 % is a bound on the geometry. A linear mesh adds its chords' deficit: with 16
    # wall edges around a round tube (8 wall nodes x n_el = 2) the inscribed polygon has
    # 16 sin(2 pi / 16) / (2 pi) = 0.9745 of the circle's area, 2.55 % less, whether the input's
    # own facets happen to lie under the mesh's chords (0 % more) or between them (2.55 % more)
    chord = 1.0 - 16 * np.sin(2 * np.pi / 16) / (2 * np.pi) if p == 1 else 0.0
    assert -0.03 - chord <= vol / v_ref - 1 <= 0.03, f"{name} p={p}: mesh volume / capped surface volume {vol / v_ref:.4f}"


def test_capped_surface_meshes_at_finer_resolution(gmsh_api, tmp_path):
    """The capped abdominal aorta at p=2 n_el=4: more rim nodes, some starting beyond a bend of a
    rim, where projecting into the cap plane used to stall ('did not converge'). Valid in gmsh,
    every wall node on the input surface, every rim node in its cap's plane."""
    name = "abdominal-aorta-capped"
    r = mesh_surface_file(surface_file(name), order=2, n_el=4)
    out = tmp_path / "capped_p2n4.msh"
    write_msh(out, r.mesh)
    q, _ = gmsh_quality_and_volume(gmsh_api, out, 2)
    assert np.all(q > 0), q.min()
    assert r.report["fidelity"]["nodes_to_surface_max"] <= 1e-6
    m = r.mesh
    for k, (c, n) in enumerate(zip(r.blocks.cap_centre, r.blocks.cap_normal)):
        nodes = np.unique(m.bfaces[m.bface_tag == 2 + k])
        assert nodes.size and np.abs((m.points[nodes] - c) @ n).max() <= 1e-9 * r.blocks.cap_radius[k]


# ------------------------------------------------------------------------------ terminals / topology
@pytest.mark.parametrize("name", SURFACES)
def test_terminals_and_junctions(tmpdir_str, name):
    n_caps, n_junctions = EXPECTED[name]
    r, _ = run(name, 1, tmpdir_str)
    sk = r.skeleton
    assert len(r.caps) == n_caps
    assert len(sk.terminals()) == n_caps
    assert len(sk.junctions()) == n_junctions, f"{name}: {len(sk.junctions())} junctions, expected {n_junctions}"
    assert np.all(sk.degree() <= 3)
    # one cap group per open end in the mesh, the inlet at the largest cap
    cap_tags = sorted(k for k in r.mesh.tag_names if k >= 2)
    assert len(cap_tags) == n_caps
    assert set(np.unique(r.mesh.bface_tag)) == {1, *cap_tags}
    names = [r.mesh.tag_names[k] for k in cap_tags]
    assert names.count("inlet") == 1
    k_in = cap_tags[names.index("inlet")] - 2
    assert np.isclose(r.blocks.cap_radius[k_in], r.blocks.cap_radius.max(), rtol=0.05)
    # every cap's nodes lie in that cap's plane
    for k, tag in enumerate(cap_tags):
        c = r.caps[int(np.argmin(np.linalg.norm([cp.centre - r.blocks.cap_centre[k] for cp in r.caps], axis=1)))]
        nodes = np.unique(r.mesh.bfaces[r.mesh.bface_tag == tag])
        off = np.abs((r.mesh.points[nodes] - c.centre) @ c.normal)
        assert off.max() <= 1e-9 * c.radius, f"{name}: cap {k} nodes {off.max() / c.radius:.2e} radii off its plane"


# ------------------------------------------------------------------------------ fidelity
@pytest.mark.parametrize("name", SURFACES)
def test_wall_fidelity(tmpdir_str, name, request):
    _known_gap(request, name, "fidelity")
    r, _ = run(name, 2, tmpdir_str)
    ps = prepare_surface(surface_file(name))
    Vw, Fw = ps.V, ps.F[ps.wall_faces]
    mesh, sk = r.mesh, r.skeleton
    # wall nodes on the (capped, rim-flattened) input wall
    wn = np.unique(mesh.bfaces[mesh.bface_tag == 1])
    x = mesh.points[wn]
    d = np.sqrt(igl.point_mesh_squared_distance(x, Vw, Fw)[0]) / local_radius(sk, x)
    # input wall sampled (area-weighted, random barycentric points, every vertex: a sharp
    # crest's tip is one, and a lattice 0.05 r fine on the triangles beside a crest) -> distance
    # to the mesh wall
    s = wall_samples(Vw, Fw, 20000, seed=0, skeleton=sk)[0]
    back = np.sqrt(igl.point_mesh_squared_distance(s, mesh.points, wall_triangles(mesh))[0]) / local_radius(sk, s)
    # and 200,000 random points of another seed, which the mesh (captured at the first set) never saw
    s2 = wall_samples(Vw, Fw, 200000, seed=1)[0]
    back2 = np.sqrt(igl.point_mesh_squared_distance(s2, mesh.points, wall_triangles(mesh))[0]) / local_radius(sk, s2)
    print(f"{name}: wall nodes -> input wall max {d.max():.3g} x r; input wall -> mesh wall max {back.max():.3g}, "
          f"99.9% {np.quantile(back, 0.999):.3g}, median {np.median(back):.3g} x r ({len(s)} points); "
          f"{back2.max():.3g} x r at {len(s2)} others")
    # the run's own report (same samples) says the same
    fid = wall_fidelity(mesh, ps.V, ps.F, ps.wall_faces, sk, samples=s)
    assert np.isclose(fid["surface_to_wall"]["max"], back.max(), rtol=1e-9, atol=1e-12)
    assert fid["surface_to_wall"]["n_over"] == int(np.count_nonzero(back > 0.10))
    assert np.isclose(fid["nodes_to_surface_max"], d.max(), rtol=1e-6, atol=1e-12)
    assert d.max() <= 1e-6, f"{name}: a wall node is {d.max():.3g} local radii off the input surface"
    assert back.max() <= 0.10, f"{name}: input wall {back.max():.3g} local radii from the mesh wall"
    assert back2.max() <= 0.10, f"{name}: input wall {back2.max():.3g} local radii from the mesh wall (seed 1)"


@pytest.mark.parametrize("name", SURFACES)
def test_fidelity_retry_only_where_the_input_is_missed(tmpdir_str, name):
    """A mesh that misses the input by more than 0.1 r is made once more with four block layers
    per half-tube at the junctions near the places missed, and that one is kept only if it is as
    valid, keeps its wall nodes on the surface as well, and misses less by both counts (samples
    over 0.1 r, a largest miss smaller by more than 1%). On the shared surfaces only the coronary
    misses, and only with capture=False (wall nodes not moved onto the places missed), at two
    carinas of one junction; with four layers there those are followed better, but the wall
    next to its lip is missed as much (0.2017 r, when this was written)."""
    r, _ = run_uncaptured(name, tmpdir_str) if name == "coronary-phantom" else run(name, 2, tmpdir_str)
    fid = r.report["fidelity"]["surface_to_wall"]
    rt = r.report.get("fidelity_retry")
    if fid["n_over"] == 0 and rt is None:
        return
    assert rt is not None and "failed" not in rt, f"{name}: missed at {fid['n_over']} samples but not retried"
    kept = rt["after"] if rt["kept"] else rt["before"]
    assert kept["max"] == pytest.approx(fid["max"], rel=1e-12) and kept["samples_over"] == fid["n_over"]
    b, a = rt["before"], rt["after"]
    better = ((a["valid"] or not b["valid"]) and (b["wall_nodes_released"] or not a["wall_nodes_released"])
              and a["samples_over"] <= b["samples_over"] and a["max"] < 0.99 * b["max"])
    assert rt["kept"] == better
    if name == "coronary-phantom":
        assert rt["tried"].startswith("junction_layers=4 near ")  # its misses are at junctions


# ------------------------------------------------------------------------------ units
def test_metres_and_millimetres_give_the_same_mesh(tmpdir_str):
    r_m, _ = run("carotid-bifurcation-metres", 1, tmpdir_str)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r_mm = mesh_surface_file(surface_file("carotid-bifurcation-metres"), order=1, n_el=2, scale=1000.0)
    a, b = r_mm.mesh.points, 1000.0 * r_m.mesh.points
    assert a.shape == b.shape
    np.testing.assert_array_equal(r_mm.mesh.cells, r_m.mesh.cells)
    rel = np.abs(a - b).max() / np.ptp(a, axis=0).max()
    print(f"carotid: metres x 1000 vs millimetres: max node difference {rel:.3g} x extent")
    assert rel <= 1e-6


# ------------------------------------------------------------------------------ bad surfaces
def _tube(n_around=24, n_along=12, r=1.0, length=6.0, offset=(0.0, 0.0, 0.0)):
    return tube(r, length, n_around, n_along, shift=offset)


def _sphere():
    V, F = igl.icosahedron()
    V, F = igl.upsample(V, F, 2)
    return V / np.linalg.norm(V, axis=1)[:, None], F


def _bad_surfaces(tmp):
    out = {}
    (tmp / "empty.stl").write_bytes(b"")
    out["empty"] = tmp / "empty.stl"
    (tmp / "garbage.stl").write_bytes(np.random.default_rng(1).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    out["garbage"] = tmp / "garbage.stl"
    V1, F1 = _tube()
    V2, F2 = _tube(offset=(5.0, 0, 0))
    out["two tubes"] = (np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)]))
    V, F = _tube()
    side = np.flatnonzero((V[F].mean(1)[:, 2] > 2.5) & (V[F].mean(1)[:, 2] < 3.5) & (V[F].mean(1)[:, 0] > 0.7))
    out["hole in the wall"] = (V, np.delete(F, side, axis=0))
    V, F = _sphere()
    e = F[0, :2]
    out["non-manifold edge"] = (np.vstack([V, [[0.0, 0.0, 3.0]]]), np.vstack([F, [[e[0], e[1], len(V)]]]))
    for k, v in list(out.items()):
        if isinstance(v, tuple):
            path = tmp / (k.replace(" ", "_") + ".stl")
            meshio.write(path, meshio.Mesh(v[0], [("triangle", v[1])]), binary=True)
            out[k] = path
    return out


def test_bad_surfaces_give_one_line_errors(tmp_path, capsys):
    seen = []
    for what, path in _bad_surfaces(tmp_path).items():
        out = tmp_path / f"{path.stem}.msh"
        code = cli.main(["mesh", str(path), "-o", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        seen.append(f"{what} -> {err}")
        assert code == 2, f"{what}: exit code {code}"
        errs = [e for e in err if e.startswith("vesselhex: error:")]
        assert len(errs) == 1 and len([e for e in err if not e.startswith("vesselhex: warning:")]) == 1, \
            f"{what}: {err}"
        assert not out.exists() and not list(tmp_path.glob(f".{out.name}*")), f"{what}: output left behind"
    with capsys.disabled():
        print("\n" + "\n".join(seen))


# ------------------------------------------------------------------------------ skeleton command
def test_skeleton_command_writes_json_and_vtp(tmp_path, capsys):
    out = tmp_path / "sk.json"
    code = cli.main(["skeleton", str(surface_file("carotid-bifurcation-metres")), "-o", str(out), "--scale", "1000"])
    assert code == 0, capsys.readouterr().err
    a = read_skeleton(out)
    # the .vtp polyline, read by VTK itself (VMTK-style radius array)
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    rd = vtk.vtkXMLPolyDataReader()
    rd.SetFileName(str(out.with_suffix(".vtp")))
    rd.Update()
    pd = rd.GetOutput()
    assert pd.GetNumberOfLines() == len(a.edges)
    np.testing.assert_allclose(vtk_to_numpy(pd.GetPoints().GetData()), a.points, rtol=1e-12)
    np.testing.assert_allclose(vtk_to_numpy(pd.GetPointData().GetArray("MaximumInscribedSphereRadius")), a.radii,
                               rtol=1e-12)
    assert len(a.terminals()) == 3 and len(a.junctions()) == 1
    assert 0.5 < a.radii.max() < 4.0  # millimetres
    assert "inlet" in a.names.values()


def _thin_samples(V: np.ndarray, F: np.ndarray, s: np.ndarray, tri: np.ndarray, r: np.ndarray,
                  below: float = 0.15) -> np.ndarray:
    """Whether each wall sample s (on triangle tri of the outward-oriented (V, F)) lies on a sheet
    of solid thinner than below x r: igl's signed distance along the triangle's outward normal
    turns positive (the solid) and negative again (the lumen beyond) within that depth."""
    a, b, c = V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    depth = np.linspace(0.01, below, 15)
    x = s[:, None, :] + (depth[None, :, None] * r[:, None, None]) * n[:, None, :]
    sd = igl.signed_distance(x.reshape(-1, 3), V, F)[0].reshape(len(s), -1)
    inside = sd < 0
    return np.any(~inside, axis=1) & np.any(inside & np.cumsum(~inside, axis=1).astype(bool), axis=1)


def test_coronary_knife_edge_lip_followed(tmpdir_str):
    """The coronary phantom's thin wall between a side branch leaving at ~50 deg and its parent
    downstream ends in a knife-edge lip (0.085 r thick): every input sample on a sheet thinner
    than 0.15 r is within 0.1 r of the p = 2 mesh wall (the flared attachment with the disk raised
    at the lip; the half-tube junction misses it by 0.72-0.83 r, test_fidelity)."""
    name = "coronary-phantom"
    r, _ = run(name, 2, tmpdir_str)
    ps = prepare_surface(surface_file(name))
    Fw = ps.F[ps.wall_faces]
    s, tri, _ = wall_samples(ps.V, Fw, 20000, seed=0)  # random points and the input's vertices
    rr = local_radius(r.skeleton, s)
    thin = _thin_samples(ps.V, ps.F, s, ps.wall_faces[tri], rr)
    assert 3 <= thin.sum() <= 400, f"{thin.sum()} samples on the lip"
    back = np.sqrt(igl.point_mesh_squared_distance(s[thin], r.mesh.points, wall_triangles(r.mesh))[0]) / rr[thin]
    print(f"{thin.sum()} samples on sheets < 0.15 r thick: mesh wall max {back.max():.3g} r")
    assert back.max() <= 0.10


def test_coronary_worst_miss_is_named_a_sharp_crest(tmpdir_str):
    """The coronary phantom's largest miss at p = 2 with capture=False is at the tip of a spike
    of its coarse triangulation: the report gives the angle between the normals of the input
    triangles meeting there, and the warning names it. Checked against the input's triangles
    directly (pairs sharing an edge near the place, found with a dict), not the report's edge
    table."""
    name = "coronary-phantom"
    r, said = run_uncaptured(name, tmpdir_str)
    worst = r.report["fidelity"]["far"][0]
    ps = prepare_surface(surface_file(name))
    V, Fw = ps.V, ps.F[ps.wall_faces]
    x = np.array(worst["centre"])
    reach = 0.25 * float(local_radius(r.skeleton, x[None])[0])
    near = np.flatnonzero(np.linalg.norm(V[Fw] - x, axis=2).min(axis=1) <= 4 * reach)
    faces_of: dict = {}
    for f in near:
        for a, b in ((0, 1), (1, 2), (2, 0)):
            faces_of.setdefault(tuple(sorted((int(Fw[f, a]), int(Fw[f, b])))), []).append(f)
    n = np.cross(V[Fw[:, 1]] - V[Fw[:, 0]], V[Fw[:, 2]] - V[Fw[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    best = 0.0
    for (a, b), fs in faces_of.items():
        if len(fs) != 2:
            continue
        t = np.clip(np.dot(x - V[a], V[b] - V[a]) / np.dot(V[b] - V[a], V[b] - V[a]), 0, 1)
        if np.linalg.norm(V[a] + t * (V[b] - V[a]) - x) <= reach:
            best = max(best, float(np.degrees(np.arccos(np.clip(n[fs[0]] @ n[fs[1]], -1, 1)))))
    print(f"worst miss {worst['max']:.3f} r; crest angle {worst['crest_angle']:.1f} deg (direct {best:.1f})")
    assert worst["crest_angle"] == pytest.approx(best, abs=1e-6)
    assert worst["crest_angle"] > 150  # a spike: three crest edges meeting at up to 171 deg
    assert any("sharp crest" in m for m in said)

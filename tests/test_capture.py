"""mesh.capture against known geometry: a tube with a sharp ridge 0.4 R high along its middle
(a crest line, as a coarse segmentation leaves at a carina, but outwards: the lumen's own sharp
corner). The mesh wall cuts across the crest by more than 0.1 R; with capture the whole crest
line is within 0.1 R of the wall, every element is valid in gmsh, every wall node is on the
input surface (igl) and no cap node moved."""
from __future__ import annotations

import warnings

import igl
import meshio
import numpy as np
import pytest

from meshfactory import tube as cylinder
from vesselhex.fidelity import wall_triangles
from vesselhex.io.msh import write_msh
from vesselhex.mesh.capture import TOL, capture
from vesselhex.surface import prepare_surface
from vesselhex.surface_pipeline import mesh_surface_file

R, L = 1.0, 8.0


def ridged_tube(tmp_path, height: float, half_width: float = 0.6):
    """Closed tube (128 around, 65 rings) with a sharp ridge along its middle: the wall moved
    radially by height x (1 - |angle| / half_width) x w(z) (+ outwards; w = 1 for |z - L/2| <=
    L/4, tapering linearly to 0 at 3L/8), a crest line of tent-shaped cross-section along x.
    Returns (path, points on the crest line (k, 3))."""
    V, F = cylinder(R, L, 128, 65, capped=True)
    wall = np.unique(F[np.all(F < 128 * 65, axis=1)])
    th = np.arctan2(V[wall, 1], V[wall, 0])
    w = np.clip((3 * L / 8 - np.abs(V[wall, 2] - L / 2)) / (L / 8), 0.0, 1.0)
    h = height * np.clip(1.0 - np.abs(th) / half_width, 0.0, None) * w
    V[wall, :2] *= ((R + h) / R)[:, None]
    path = tmp_path / f"ridge{height:+.2f}_{half_width:.2f}.stl"
    meshio.write_points_cells(str(path), V, [("triangle", F)])
    z = np.linspace(L / 4, 3 * L / 4, 201)
    return path, np.stack([np.full_like(z, R + height), np.zeros_like(z), z], axis=1)


def miss(mesh, x: np.ndarray) -> float:
    """Largest distance of the points x (k, 3) to the mesh wall."""
    x = np.asarray(x, dtype=float).reshape(-1, 3)
    return float(np.sqrt(igl.point_mesh_squared_distance(x, mesh.points, wall_triangles(mesh))[0]).max())


@pytest.mark.parametrize("half_width", [0.2, 0.4])
def test_a_ridge_the_wall_cuts_is_captured(tmp_path, gmsh_api, half_width):
    path, crest = ridged_tube(tmp_path, 0.4, half_width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = mesh_surface_file(path, order=2, n_el=2, retry=False, capture=False)
        r = mesh_surface_file(path, order=2, n_el=2, retry=False)
    cp = r.report["capture"]
    print(f"ridge 0.4 R high, half-width {half_width} rad: crest line {miss(plain.mesh, crest):.3f} R from the "
          f"wall without capture, {miss(r.mesh, crest):.3f} R with; {cp}; min SJ "
          f"{plain.report['scaled_jacobian']['min']:.3f} -> {r.report['scaled_jacobian']['min']:.3f}")
    # without capture the wall cuts across the crest (measured on the line itself, not sampled)
    assert miss(plain.mesh, crest) > TOL * R
    assert cp["captured"] >= 1 and cp["still_over"] == 0
    assert miss(r.mesh, crest) <= TOL * R + 1e-9
    assert r.report["fidelity"]["surface_to_wall"]["n_over"] == 0
    # the same blocks and nodes, only some moved: caps untouched, the wall on the input
    assert r.mesh.n_points == plain.mesh.n_points and np.array_equal(r.mesh.cells, plain.mesh.cells)
    moved = np.flatnonzero(np.any(r.mesh.points != plain.mesh.points, axis=1))
    assert moved.size == cp["nodes_moved"] > 0
    caps = np.unique(r.mesh.bfaces[r.mesh.bface_tag >= 2])
    assert not np.isin(caps, moved).any()
    ps = prepare_surface(path)
    wall = np.unique(r.mesh.bfaces[r.mesh.bface_tag == 1])
    d = np.sqrt(igl.point_mesh_squared_distance(r.mesh.points[wall], ps.V, ps.F[ps.wall_faces])[0])
    assert d.max() <= 1e-6 * R
    # valid by gmsh's own Jacobians
    out = tmp_path / "ridge.msh"
    write_msh(out, r.mesh)
    gmsh_api.clear()
    gmsh_api.open(str(out))
    (t,), _, _ = gmsh_api.model.mesh.getElements(3)
    tags = gmsh_api.model.mesh.getElementsByType(int(t))[0]
    assert np.min(gmsh_api.model.mesh.getElementQualities(tags, "minDetJac")) > 0


def test_capture_leaves_a_mesh_that_misses_nothing_alone(tmp_path):
    """Points all within tol of the wall: nothing moves, and the points come back unchanged."""
    path, _ = ridged_tube(tmp_path, 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mesh_surface_file(path, order=2, n_el=2, retry=False, capture=False)
    ps = prepare_surface(path)
    s = ps.V[np.unique(ps.F[ps.wall_faces])]
    X, info = capture(r.mesh, r.surface, s, np.full(len(s), R))
    assert info["points_over"] == info["captured"] == info["nodes_moved"] == 0
    assert np.array_equal(X, r.mesh.points)


def test_cli_reports_the_capture_and_can_turn_it_off(tmp_path, capsys):
    """`vesselhex mesh` on the ridged tube: a capture line in the summary and "capture" in
    --json; with --no-capture neither, and the mesh misses the crest as without capture."""
    import json

    from vesselhex.cli import main

    path, crest = ridged_tube(tmp_path, 0.4, 0.2)
    out = tmp_path / "ridge.msh"
    assert main(["mesh", str(path), "-p", "2", "-n", "2", "-o", str(out), "--no-retry"]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.startswith("capture"))
    assert "taken by moving" in line and "; 0 left," in line
    assert main(["mesh", str(path), "-p", "2", "-n", "2", "-o", str(out), "--no-retry", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["capture"]["captured"] >= 1 and summary["capture"]["tol"] == pytest.approx(0.09)
    assert "capture" in summary["timings_s"]
    assert main(["mesh", str(path), "-p", "2", "-n", "2", "-o", str(out), "--no-retry", "--no-capture",
                 "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert "capture" not in plain and "capture" not in plain["timings_s"]
    m = meshio.read(out)
    assert m.points.shape[0] > 0
    assert plain["fidelity"]["surface_to_wall"]["n_over"] > 0

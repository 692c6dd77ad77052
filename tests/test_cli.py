"""The command line: one-line errors for bad input, summaries, --json/--quiet, --help, demo files."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vesselhex.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def write_json(path: Path, points, radii, edges) -> Path:
    path.write_text(json.dumps({"points": points, "radii": radii, "edges": edges}))
    return path


def chain(n: int = 5, step: float = 2.0):
    pts = [[0.0, 0.0, step * i] for i in range(n)]
    return pts, [1.0] * n, [[i, i + 1] for i in range(n - 1)]


def y_shape():
    """A small valid Y: parent 0-1-2, daughters 2-3-4 and 2-5-6."""
    pts = [[0, 0, -6], [0, 0, -3], [0, 0, 0], [1.5, 0, 2.6], [3, 0, 5.2], [-1.5, 0, 2.6], [-3, 0, 5.2]]
    return [list(map(float, p)) for p in pts], [1.0, 1.0, 1.0, 0.8, 0.8, 0.8, 0.8], \
        [[0, 1], [1, 2], [2, 3], [3, 4], [2, 5], [5, 6]]


def bad_inputs(tmp: Path) -> dict[str, tuple[Path, list[str]]]:
    """name -> (input path, extra CLI args)."""
    pts, rad, edges = chain()
    cases: dict[str, tuple[Path, list[str]]] = {}

    def add(name, points=pts, radii=rad, e=edges, args=()):
        cases[name] = (write_json(tmp / f"{name}.json", points, radii, e), list(args))

    add("unknown_point_id", e=edges + [[4, 9]])
    add("radius_zero", radii=[1.0, 1.0, 0.0, 1.0, 1.0])
    add("radius_negative", radii=[1.0, -1.0, 1.0, 1.0, 1.0])
    cases["radius_nan"] = (tmp / "radius_nan.json", [])
    (tmp / "radius_nan.json").write_text(
        '{"points": %s, "radii": [1.0, NaN, 1.0, 1.0, 1.0], "edges": %s}' % (json.dumps(pts), json.dumps(edges)))
    cases["radius_inf"] = (tmp / "radius_inf.json", [])
    (tmp / "radius_inf.json").write_text(
        '{"points": %s, "radii": [1.0, 1.0, Infinity, 1.0, 1.0], "edges": %s}' % (json.dumps(pts), json.dumps(edges)))
    add("zero_length_segment", points=pts[:3] + [pts[2]] + [pts[4]])
    add("cycle", points=pts[:4] + [[2.0, 0.0, 3.0]], e=edges + [[4, 0]])
    add("two_components", e=[[0, 1], [1, 2], [3, 4]])
    star = [[0.0, 0.0, 0.0], [0, 0, 3.0], [0, 0, -3.0], [3.0, 0, 0], [-3.0, 0, 0]]
    add("degree_4", points=star, e=[[0, 1], [0, 2], [0, 3], [0, 4]])
    cases["missing_file"] = (tmp / "does_not_exist.json", [])
    (tmp / "garbled.json").write_text('{"points": [[0, 0, 0], [0, 0, 1]], "radii": [1, 1], "edges": [[0, 1]')
    cases["garbled_json"] = (tmp / "garbled.json", [])
    good = write_json(tmp / "good.json", *chain())
    cases["order_0"] = (good, ["--order", "0"])
    cases["order_10"] = (good, ["--order", "10"])
    cases["n_el_0"] = (good, ["--n-el", "0"])
    return cases


BAD = ["unknown_point_id", "radius_zero", "radius_negative", "radius_nan", "radius_inf", "zero_length_segment",
       "cycle", "two_components", "degree_4", "missing_file", "garbled_json", "order_0", "order_10", "n_el_0"]


def outputs_in(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if not p.name.endswith(".json"))


@pytest.mark.parametrize("name", BAD)
def test_bad_input_one_line_error(tmp_path, capsys, name):
    src, extra = bad_inputs(tmp_path)[name]
    out = tmp_path / "out.msh"
    code = main(["mesh", str(src), "-o", str(out), "--vtu", str(tmp_path / "out.vtu")] + extra)
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert code != 0
    assert len(lines) == 1, f"{name}: stderr should be one line, got {lines}"
    assert lines[0].startswith("vesselhex: error:"), lines[0]
    assert "Traceback" not in cap.err and cap.out == ""
    assert outputs_in(tmp_path) == [], f"{name}: left files {outputs_in(tmp_path)}"


def test_error_messages_name_the_problem(tmp_path, capsys):
    expect = {"unknown_point_id": r"unknown point id 9", "radius_zero": r"radius of point 2",
              "radius_nan": r"radius of point 1", "zero_length_segment": r"zero length", "cycle": r"cycle",
              "two_components": r"2 disconnected components", "degree_4": r"point 0 joins 4 segments",
              "missing_file": r"no such file", "garbled_json": r"not valid JSON", "order_10": r"order",
              "n_el_0": r"n_el"}
    cases = bad_inputs(tmp_path)
    for name, pattern in expect.items():
        src, extra = cases[name]
        main(["mesh", str(src), "-o", str(tmp_path / "o.msh")] + extra)
        err = capsys.readouterr().err
        assert re.search(pattern, err), f"{name}: {err!r} does not match {pattern!r}"


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    return subprocess.run([sys.executable, "-m", "vesselhex", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120, env=env)


def test_bad_input_subprocess_exit_code(tmp_path):
    pts, rad, edges = chain()
    src = write_json(tmp_path / "cycle.json", pts[:4] + [[2.0, 0.0, 3.0]], rad, edges + [[4, 0]])
    r = run_cli("mesh", str(src), "-o", str(tmp_path / "out.msh"), cwd=tmp_path)
    assert r.returncode == 2
    assert r.stdout == ""
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("vesselhex: error:"), r.stderr
    assert not (tmp_path / "out.msh").exists()


# ---------------------------------------------------------------- summaries
SUMMARY_KEYS = ("blocks", "elements", "nodes", "scaled Jacobian", "time")


def parse_summary(text: str) -> dict:
    lines = {ln.split()[0] if not ln.startswith("scaled") else "scaled": ln for ln in text.splitlines() if ln.strip()}
    num = lambda s: int(s.replace(",", ""))  # noqa: E731
    sj = re.search(r"min (\S+)\s+5% (\S+)\s+median (\S+)\s+invalid \(<= 0\) (\d+)", lines["scaled"])
    return {"blocks": num(lines["blocks"].split()[1]), "elements": num(lines["elements"].split()[1]),
            "nodes": num(lines["nodes"].split()[1]), "sj_min": float(sj[1]), "sj_p5": float(sj[2]),
            "sj_median": float(sj[3]), "n_invalid": int(sj[4]),
            "order": int(re.search(r"order (\d+)", lines["elements"])[1])}


def test_mesh_summary_json_quiet(tmp_path, capsys):
    src = write_json(tmp_path / "y.json", *y_shape())
    out = tmp_path / "y.msh"
    assert main(["mesh", str(src), "-p", "2", "-n", "1", "-o", str(out), "--vtu", str(tmp_path / "y.vtu")]) == 0
    text = capsys.readouterr().out
    for key in SUMMARY_KEYS:
        assert any(ln.startswith(key) for ln in text.splitlines()), f"summary line {key!r} missing:\n{text}"
    assert re.search(r"total [0-9.]+s, peak memory \d+ MB", text)
    printed = parse_summary(text)
    assert out.exists() and (tmp_path / "y.vtu").exists()

    assert main(["mesh", str(src), "-p", "2", "-n", "1", "-o", str(out), "--json"]) == 0
    cap = capsys.readouterr()
    data = json.loads(cap.out)
    sj = data["scaled_jacobian"]
    assert (data["blocks"], data["elements"], data["nodes"], data["order"]) == \
        (printed["blocks"], printed["elements"], printed["nodes"], printed["order"])
    assert data["elements"] == data["blocks"] and data["order"] == 2
    assert (round(sj["min"], 3), round(sj["p5"], 3), round(sj["median"], 3), sj["n_invalid"]) == \
        (printed["sj_min"], printed["sj_p5"], printed["sj_median"], printed["n_invalid"])
    assert set(data["timings_s"]) >= {"read", "surface", "blocks", "mesh"}
    assert data["outputs"] == [str(out)]

    out.unlink()
    assert main(["mesh", str(src), "-p", "1", "-n", "1", "-o", str(out), "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    assert out.exists()


def subcommands() -> list[str]:
    import argparse

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(sub.choices)


def test_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    top = capsys.readouterr().out
    assert top.startswith("usage: vesselhex")
    names = subcommands()
    assert {"mesh", "demo", "quality"} <= set(names)
    for name in names:
        assert name in top
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: vesselhex {name}")


def test_help_subprocess(tmp_path):
    r = run_cli("mesh", "--help", cwd=tmp_path)
    assert r.returncode == 0 and "--n-el" in r.stdout and r.stderr == ""


# ---------------------------------------------------------------- demo
@pytest.mark.slow
def test_demo_files_read_by_gmsh_and_vtk(tmp_path, capsys):
    gmsh = pytest.importorskip("gmsh")
    vtk = pytest.importorskip("vtk")
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--no-pictures"]) == 0  # defaults: order 3, n_el 2
    text = capsys.readouterr().out
    assert "aortic_arch.msh" in text
    msh, vtu = out / "aortic_arch.msh", out / "aortic_arch.vtu"
    assert msh.exists() and vtu.exists() and not list(out.glob("*.png"))
    started = not gmsh.isInitialized()
    if started:
        gmsh.initialize(["-nopopup"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.clear()
        gmsh.open(str(msh))
        groups = {(d, gmsh.model.getPhysicalName(d, t)) for d, t in gmsh.model.getPhysicalGroups()}
        _, tags, _ = gmsh.model.mesh.getElements(3)
        n_cells = sum(len(t) for t in tags)
        q = np.asarray(gmsh.model.mesh.getElementQualities(np.concatenate(tags), "minDetJac"))
    finally:
        if started:
            gmsh.finalize()
    want = {(3, "volume"), (2, "wall"), (2, "inlet")} | {(2, f"outlet_{k}") for k in range(1, 5)}
    assert groups == want
    rd = vtk.vtkXMLUnstructuredGridReader()
    rd.SetFileName(str(vtu))
    rd.Update()
    ug = rd.GetOutput()
    assert ug.GetNumberOfCells() == n_cells
    assert ug.GetCellData().GetArray("scaled_jacobian") is not None
    print(f"demo p=3 n_el=2: {n_cells} elements, gmsh minDetJac min {q.min():.4g}, {(q <= 0).sum()} invalid")
    assert np.all(q > 0), f"demo mesh: {(q <= 0).sum()} of {q.size} elements with minDetJac <= 0"


def test_summary_of_a_tree_names_its_groups_briefly(tmp_path, capsys):
    # a tree's dozens of outlets: the summary line says how many groups and the last name; the
    # .msh and --json keep every one
    from vesselhex.skeleton.readers import write_skeleton_json
    from vesselhex.skeleton.synthetic import vessel_tree

    sk = vessel_tree(5, seed=0)
    n_caps = int(np.count_nonzero(sk.degree() == 1))
    src = tmp_path / "tree.json"
    write_skeleton_json(src, sk)
    assert main(["mesh", str(src), "-p", "1", "-n", "1", "-o", str(tmp_path / "t.msh")]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("groups"))
    assert line.endswith(f"outlet_{n_caps - 1} ({n_caps + 1} groups)") and len(line) < 160, line
    assert main(["mesh", str(src), "-p", "1", "-n", "1", "-o", str(tmp_path / "t.msh"), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["groups"]["boundary"]) == n_caps + 1

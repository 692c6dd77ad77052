"""`vesselhex quality`: figures against VTK's vtkMeshQuality, .msh vs .vtu vs the mesh command,
--json vs the printed summary, --histogram pictures (size, content, bar heights), --compare, --quiet."""
from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import data_path
from meshfactory import structured_hex_mesh
from vesselhex.cli import main
from vesselhex.io.msh import write_msh
from vesselhex.io.vtu import write_vtu
from oracles import vtk_scaled_jacobian

QUALITY_LINE = re.compile(r"(scaled Jacobian|minJ/maxJ)\s+min (\S+)\s+5% (\S+)\s+median (\S+)\s+"
                          r"invalid \(<= 0\) (\d+)")
HIST_SIZE = (1600, 1000)  # default size of vesselhex.plots.quality_histogram
BAR_RGB = np.array([0x3B, 0x6F, 0xB6])  # first series colour in the histogram
CMP_RGB = np.array([0xE0, 0x87, 0x3A])  # second series colour


# ---------------------------------------------------------------- helpers
def run(argv: list[str]) -> tuple[int, str, str]:
    """main(argv) in-process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def parse_quality(text: str) -> list[dict]:
    """Printed `vesselhex quality` report -> one dict per mesh: n_cells, order, and per measure
    (sj, ratio) the printed min, p5, median, n_invalid."""
    reps = []
    for ln in text.splitlines():
        m = re.match(r"(.+): ([\d,]+) hexahedra of order (\d+)$", ln)
        if m:
            reps.append({"file": m[1], "n_cells": int(m[2].replace(",", "")), "order": int(m[3])})
            continue
        m = QUALITY_LINE.search(ln)
        if m and reps:
            key = "sj" if m[1] == "scaled Jacobian" else "ratio"
            reps[-1][key] = {"min": float(m[2]), "p5": float(m[3]), "median": float(m[4]),
                             "n_invalid": int(m[5])}
    return reps


def rounded(summary: dict) -> dict:
    return {"min": round(summary["min"], 3), "p5": round(summary["p5"], 3),
            "median": round(summary["median"], 3), "n_invalid": summary["n_invalid"]}




def png_stats(path: Path) -> tuple[tuple[int, int], float, int, np.ndarray]:
    """(size, pixel variance, number of distinct colours, RGB array (h, w, 3))."""
    from PIL import Image

    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
        size = im.size
    flat = rgb.reshape(-1, 3)
    colours = np.unique(flat[:: max(1, len(flat) // 400_000)], axis=0).shape[0]
    return size, float(rgb.astype(np.float64).var()), colours, rgb


def bar_heights(rgb: np.ndarray, colour: np.ndarray, nbins: int, tol: int = 40) -> np.ndarray:
    """(nbins,) heights in pixels of the bars drawn in `colour`, one per bin, read at the bin
    centres (bins of equal width along the x axis, found as the long dark bottom spine)."""
    dark = np.all(rgb < 100, axis=2)
    rows = np.flatnonzero(dark.sum(axis=1) > 0.5 * rgb.shape[1])
    assert rows.size, "no x axis found in the histogram"
    x = np.flatnonzero(dark[rows[-1]])
    x0, x1 = x.min(), x.max()
    mask = np.all(np.abs(rgb.astype(np.int64) - colour) <= tol, axis=2)[: rows[0]][::-1]  # upwards
    # A bar stands on the axis: the run of bar-coloured pixels starting within 4 px above it
    # (this leaves out the legend's colour patches).
    start = np.argmax(mask[:5], axis=0)
    standing = mask[:5].any(axis=0)
    runs = np.array([np.argmin(np.r_[mask[s0:, c], False]) for c, s0 in enumerate(start)])
    cols = np.where(standing, runs, 0)
    width = (x1 - x0) / nbins
    out = np.zeros(nbins)
    for i in range(nbins):
        lo, hi = int(x0 + (i + 0.1) * width), int(x0 + (i + 0.9) * width)
        c = cols[lo:hi]
        # Median over the bar's columns: a median line crossing the bar (black, or in the bar's
        # own colour and running above it) covers only a few of them.
        out[i] = np.median(c[c > 0]) if np.count_nonzero(c) > 3 else 0.0
    return out


def right_closed_counts(v: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Reference bin counts, one bin at a time: (a, b], the first bin takes all <= edges[1]."""
    out = np.zeros(len(edges) - 1, dtype=np.int64)
    for i in range(len(edges) - 1):
        lo_ok = np.ones(v.shape, bool) if i == 0 else v > edges[i]
        hi_ok = np.ones(v.shape, bool) if i == len(edges) - 2 else v <= edges[i + 1]
        out[i] = np.count_nonzero(lo_ok & hi_ok)
    return out


# ---------------------------------------------------------------- SynthAorta against VTK
def test_synthaorta_ref8_quality_equals_vtk():
    """The authors' case-1 Ref-8 mesh: 0.11 / 0.96 (the data README), and the same figures as
    vtkMeshQuality on cells read straight from the raw files (not through our reader)."""
    folder = data_path("synthaorta", "reference_meshes")
    nodes_file = folder / "MeshNodes_1.bin"
    rc, out, err = run(["quality", nodes_file, "--ref", "8"])
    assert rc == 0, err
    (rep,) = parse_quality(out)
    nodes = np.fromfile(nodes_file, dtype="<f4").reshape(-1, 3).astype(np.float64)
    conn = np.fromfile(folder / "ConnMat_Ord_1_Ref_8.bin", dtype="<u4").reshape(-1, 8).astype(np.int64) - 1
    ref = vtk_scaled_jacobian(nodes, conn)
    assert rep["n_cells"] == len(conn) == 114_688 and rep["order"] == 1
    assert round(rep["sj"]["min"], 2) == 0.11 and round(rep["sj"]["median"], 2) == 0.96
    assert round(float(ref.min()), 2) == 0.11 and round(float(np.median(ref)), 2) == 0.96
    assert rep["sj"]["min"] == round(float(ref.min()), 3)
    assert rep["sj"]["median"] == round(float(np.median(ref)), 3)
    assert rep["sj"]["p5"] == round(float(np.percentile(ref, 5)), 3)
    assert rep["sj"]["n_invalid"] == int((ref <= 0).sum()) == 0

    rc, out, _ = run(["quality", nodes_file, "--ref", "8", "--json"])
    assert rc == 0
    data = json.loads(out)
    sj = data["scaled_jacobian"]
    assert sj["min"] == pytest.approx(ref.min(), abs=1e-9)
    assert sj["median"] == pytest.approx(np.median(ref), abs=1e-9)
    assert sj["max"] == pytest.approx(ref.max(), abs=1e-9)
    assert sum(data["histogram"]["counts"]) == data["n_cells"] == len(conn)
    assert rounded(sj) == rep["sj"] and rounded(data["jacobian_ratio"]) == rep["ratio"]


# ---------------------------------------------------------------- our own mesh: .msh / .vtu / mesh command
@pytest.fixture(scope="module")
def arch(tmp_path_factory):
    """The demo arch meshed at p=2, n_el=1 by the pipeline, written as .msh and .vtu; and the
    same skeleton through `vesselhex mesh` (printed and --json summaries)."""
    from vesselhex.pipeline import mesh_skeleton
    from vesselhex.quality import scaled_jacobian
    from vesselhex.skeleton.readers import write_skeleton_json
    from vesselhex.skeleton.synthetic import aortic_arch

    tmp = tmp_path_factory.mktemp("arch")
    sk = aortic_arch()
    result = mesh_skeleton(sk, order=2, n_el=1)
    msh, vtu = tmp / "arch.msh", tmp / "arch.vtu"
    write_msh(msh, result.mesh)
    write_vtu(vtu, result.mesh, {"scaled_jacobian": scaled_jacobian(result.mesh)})
    skj = tmp / "arch.json"
    write_skeleton_json(skj, sk, units="mm")
    rc, printed, err = run(["mesh", skj, "-p", "2", "-n", "1"])
    assert rc == 0, err
    rc, js, err = run(["mesh", skj, "-p", "2", "-n", "1", "--json"])
    assert rc == 0, err
    return {"tmp": tmp, "result": result, "msh": msh, "vtu": vtu, "skeleton": skj,
            "mesh_printed": printed, "mesh_json": json.loads(js)}


def _mesh_summary_sj(text: str) -> dict:
    m = QUALITY_LINE.search(next(ln for ln in text.splitlines() if ln.startswith("scaled Jacobian")))
    return {"min": float(m[2]), "p5": float(m[3]), "median": float(m[4]), "n_invalid": int(m[5])}


def test_msh_vtu_and_mesh_command_agree(arch):
    reports = {}
    for key in ("msh", "vtu"):
        rc, out, err = run(["quality", arch[key], "--json"])
        assert rc == 0, err
        reports[key] = json.loads(out)
    a, b = reports["msh"], reports["vtu"]
    mesh = arch["result"].mesh
    assert a["n_cells"] == b["n_cells"] == mesh.n_cells == arch["mesh_json"]["elements"]
    assert a["order"] == b["order"] == 2
    for measure in ("scaled_jacobian", "jacobian_ratio"):
        for k in ("min", "p5", "median", "max"):
            assert a[measure][k] == pytest.approx(b[measure][k], abs=1e-9), (measure, k)
            assert a[measure][k] == pytest.approx(arch["result"].report[measure][k], abs=1e-9)
            assert a[measure][k] == pytest.approx(arch["mesh_json"][measure][k], abs=1e-9), (measure, k)
        assert a[measure]["n_invalid"] == b[measure]["n_invalid"] == arch["mesh_json"][measure]["n_invalid"]
    assert a["min_det_jacobian"] == pytest.approx(b["min_det_jacobian"], rel=1e-9)
    assert a["histogram"] == b["histogram"]
    # ... and the figures `vesselhex mesh` printed.
    assert rounded(a["scaled_jacobian"]) == _mesh_summary_sj(arch["mesh_printed"])
    assert a["scaled_jacobian"]["n_invalid"] == 0 and a["scaled_jacobian"]["min"] > 0


def test_quality_json_matches_printed(arch):
    for key in ("msh", "vtu"):
        rc, out, _ = run(["quality", arch[key]])
        assert rc == 0
        (rep,) = parse_quality(out)
        rc, js, _ = run(["quality", arch[key], "--json"])
        assert rc == 0
        data = json.loads(js)
        assert (rep["n_cells"], rep["order"]) == (data["n_cells"], data["order"])
        assert rep["sj"] == rounded(data["scaled_jacobian"])
        assert rep["ratio"] == rounded(data["jacobian_ratio"])
        assert data["file"] == str(arch[key])


def test_mesh_json_matches_printed(arch):
    text, data = arch["mesh_printed"], arch["mesh_json"]
    num = {ln.split()[0]: int(ln.split()[1].replace(",", "")) for ln in text.splitlines()
           if ln.split() and ln.split()[0] in ("blocks", "elements", "nodes")}
    assert num == {"blocks": data["blocks"], "elements": data["elements"], "nodes": data["nodes"]}
    assert re.search(r"\(order (\d+)\)", text)[1] == str(data["order"]) == "2"
    assert _mesh_summary_sj(text) == rounded(data["scaled_jacobian"])
    ratio_line = next(ln for ln in text.splitlines() if ln.startswith("minJ/maxJ"))
    m = QUALITY_LINE.search(ratio_line)
    assert (float(m[2]), float(m[3]), float(m[4]), int(m[5])) == tuple(rounded(data["jacobian_ratio"]).values())
    assert data["elements"] == data["blocks"]  # n_el = 1: one element per block


# ---------------------------------------------------------------- histogram pictures
def test_histogram_png(arch):
    png = arch["tmp"] / "hist.png"
    rc, out, err = run(["quality", arch["msh"], "--histogram", png])
    assert rc == 0, err
    assert f"wrote {png}" in out
    size, var, colours, rgb = png_stats(png)
    assert size == HIST_SIZE
    assert var > 200 and colours > 20, f"histogram looks blank: variance {var:.0f}, {colours} colours"

    # The counts drawn: every element in exactly one bin, bin by bin as a reference would count.
    from vesselhex.plots import BIN_EDGES, quality_histogram
    from vesselhex.quality import scaled_jacobian

    sj = scaled_jacobian(arch["result"].mesh)
    h = quality_histogram(sj, arch["tmp"] / "hist_api.png")
    assert int(np.sum(h["counts"])) == h["n"] == arch["result"].mesh.n_cells
    np.testing.assert_array_equal(h["counts"], right_closed_counts(sj, BIN_EDGES))
    assert h["median"] == pytest.approx(np.median(sj), abs=1e-12)

    # The bars in the picture have the heights of the counts (tallest bar = largest count).
    counts = np.asarray(h["counts"], dtype=np.float64)
    heights = bar_heights(rgb, BAR_RGB, len(counts))
    assert heights.max() > 0.3 * HIST_SIZE[1]
    expect = counts / counts.max() * heights.max()
    np.testing.assert_allclose(heights, expect, atol=6, err_msg=f"bar heights {heights} for counts {counts}")


def test_histogram_compare_two_meshes(arch):
    other = arch["tmp"] / "cube.msh"
    cube = structured_hex_mesh(4, 2, warp=0.5)
    write_msh(other, cube)
    png = arch["tmp"] / "cmp.png"
    rc, out, err = run(["quality", arch["msh"], "--compare", other, "--histogram", png, "--json"])
    assert rc == 0, err
    data = json.loads(out)
    assert data["n_cells"] == arch["result"].mesh.n_cells
    assert data["compare"]["n_cells"] == cube.n_cells == 64 and data["compare"]["file"] == str(other)
    assert data["histogram_png"] == str(png)
    rc, js, _ = run(["quality", other, "--json"])
    assert json.loads(js)["scaled_jacobian"] == data["compare"]["scaled_jacobian"]
    size, var, colours, rgb = png_stats(png)
    assert size == HIST_SIZE and var > 200 and colours > 20
    # both series drawn side by side, as percentages of their own element counts
    from vesselhex.plots import BIN_EDGES, bin_counts
    from vesselhex.quality import scaled_jacobian

    nb = len(BIN_EDGES) - 1
    pct = [100.0 * bin_counts(scaled_jacobian(m)) / m.n_cells for m in (arch["result"].mesh, cube)]
    hb, hc = bar_heights(rgb, BAR_RGB, nb), bar_heights(rgb, CMP_RGB, nb)
    scale = max(hb.max(), hc.max()) / max(pct[0].max(), pct[1].max())
    np.testing.assert_allclose(hb, pct[0] * scale, atol=6)
    np.testing.assert_allclose(hc, pct[1] * scale, atol=6)

    rc, out, _ = run(["quality", arch["msh"], "--compare", other])
    assert rc == 0
    reps = parse_quality(out)
    assert [r["n_cells"] for r in reps] == [arch["result"].mesh.n_cells, 64]


# ---------------------------------------------------------------- quiet and errors
def test_quiet_prints_nothing(arch):
    png = arch["tmp"] / "quiet.png"
    rc, out, err = run(["quality", arch["vtu"], "--quiet", "--histogram", png])
    assert rc == 0 and out == "" and err == "" and png.exists()
    rc, out, err = run(["mesh", arch["skeleton"], "-p", "1", "-n", "1", "-o", arch["tmp"] / "q.msh", "-q"])
    assert rc == 0 and out == "" and err == "" and (arch["tmp"] / "q.msh").exists()


def test_errors_one_line_even_when_quiet(tmp_path):
    garbled = tmp_path / "garbled.msh"
    garbled.write_text("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 2\n")
    short = tmp_path / "MeshNodes_1.bin"
    short.write_bytes(b"\0" * 10)
    cases = {
        "missing": ["quality", tmp_path / "nope.msh"],
        "garbled": ["quality", garbled],
        "unknown format": ["quality", tmp_path / "x.txt"],
        "ref on msh": ["quality", garbled, "--ref", "8"],
        "truncated raw": ["quality", short, "--ref", "8"],
    }
    (tmp_path / "x.txt").write_text("hello")
    for name, argv in cases.items():
        for quiet in ([], ["--quiet"]):
            rc, out, err = run(argv + quiet)
            assert rc == 2, (name, rc, err)
            assert out == "", (name, out)
            assert err.startswith("vesselhex: error: ") and err.count("\n") == 1, (name, err)
    assert "nope.msh" in run(cases["missing"])[2]


def test_error_subprocess_quiet(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vesselhex", "quality", str(tmp_path / "nope.vtu"), "-q"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("vesselhex: error: ") and r.stderr.count("\n") == 1, r.stderr

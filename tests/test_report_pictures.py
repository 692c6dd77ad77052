"""`vesselhex mesh ... --pictures DIR` and `vesselhex render`: every picture is written, has the
requested size, shows something (not blank), is not cut off at the sides, and is listed in the
printed summary and the --json outputs."""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from vesselhex.cli import main

RENDER_SIZE = (1600, 1200)  # default of vesselhex.render.render_all
HIST_SIZE = (1600, 1000)  # default of vesselhex.plots.quality_histogram
PICTURES = {"skeleton.png": RENDER_SIZE, "blocks.png": RENDER_SIZE, "mesh.png": RENDER_SIZE,
            "cut.png": RENDER_SIZE, "quality_histogram.png": HIST_SIZE}


def run(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def load_rgb(path: Path) -> tuple[tuple[int, int], np.ndarray]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size, np.asarray(im.convert("RGB"))


def check_picture(path: Path, size: tuple[int, int]) -> dict:
    """Assert the PNG exists, has `size`, is not blank; returns its measures."""
    assert path.is_file(), f"{path.name} missing"
    got, rgb = load_rgb(path)
    assert got == size, f"{path.name}: {got}, expected {size}"
    var = float(rgb.astype(np.float64).var())
    code = rgb.reshape(-1, 3).astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.uint32)
    colours = np.unique(code).size
    assert var > 200, f"{path.name} looks blank (pixel variance {var:.0f})"
    assert colours > 20, f"{path.name} has only {colours} colours"
    ink = np.any(rgb < 235, axis=2)  # not (near) white
    rows, cols = np.flatnonzero(ink.any(axis=1)), np.flatnonzero(ink.any(axis=0))
    return {"var": var, "colours": colours, "ink": float(ink.mean()), "rgb": rgb,
            "x_extent": (cols.max() - cols.min() + 1) / size[0], "rows": rows, "cols": cols,
            "right_edge_clear": not ink[:, -3:].any()}


@pytest.fixture(scope="module")
def pictures(tmp_path_factory):
    pytest.importorskip("pyvista")
    from vesselhex.skeleton.readers import write_skeleton_json
    from vesselhex.skeleton.synthetic import aortic_arch

    tmp = tmp_path_factory.mktemp("pictures")
    skj = tmp / "arch.json"
    write_skeleton_json(skj, aortic_arch(), units="mm")
    out_dir = tmp / "pics"
    rc, text, err = run(["mesh", skj, "--order", "2", "--n-el", "1", "-o", tmp / "out.msh",
                         "--pictures", out_dir])
    assert rc == 0, err
    # A small Y (quick to mesh) for the other commands.
    y = tmp / "y.json"
    y.write_text(json.dumps({"points": [[0, 0, -6], [0, 0, -3], [0, 0, 0], [1.5, 0, 2.6], [3, 0, 5.2],
                                        [-1.5, 0, 2.6], [-3, 0, 5.2]],
                             "radii": [1.0, 1.0, 1.0, 0.8, 0.8, 0.8, 0.8],
                             "edges": [[0, 1], [1, 2], [2, 3], [3, 4], [2, 5], [5, 6]]}))
    return {"tmp": tmp, "skeleton": skj, "y": y, "dir": out_dir, "text": text, "msh": tmp / "out.msh"}


@pytest.mark.parametrize("name", sorted(PICTURES))
def test_picture_written_sized_not_blank(pictures, name):
    m = check_picture(pictures["dir"] / name, PICTURES[name])
    assert f"wrote     {pictures['dir'] / name}" in pictures["text"]
    if name != "quality_histogram.png":
        # The vessel fills the frame but is not cut off at the sides.
        assert m["right_edge_clear"], f"{name}: something touches the right edge (cut off?)"
        assert m["x_extent"] > 0.4, f"{name}: drawing spans only {m['x_extent']:.0%} of the width"
        assert 0.03 < m["ink"] < 0.8, f"{name}: {m['ink']:.0%} of the pixels are drawn"


def test_mesh_picture_coloured_by_quality(pictures):
    """mesh.png and cut.png use the quality colour map: strongly blue (good) pixels, and the
    colour bar; blocks.png is coloured by branch (several saturated hues)."""
    for name in ("mesh.png", "cut.png"):
        _, rgb = load_rgb(pictures["dir"] / name)
        px = rgb.reshape(-1, 3).astype(int)
        blue = (px[:, 2] - px[:, 0] > 60).mean()
        assert blue > 0.02, f"{name}: only {blue:.1%} blue pixels (scaled Jacobian near 1)"
    _, rgb = load_rgb(pictures["dir"] / "blocks.png")
    px = rgb.reshape(-1, 3).astype(int)
    sat = px[(px.max(axis=1) - px.min(axis=1)) > 80]
    hues = {tuple(c) for c in (sat // 64)}
    assert len(hues) >= 4, f"blocks.png: {len(hues)} colour families, expected one per branch"


def test_pictures_listed_in_json(pictures):
    out_dir = pictures["tmp"] / "pics_json"
    rc, out, err = run(["mesh", pictures["y"], "-p", "2", "-n", "1", "--pictures", out_dir, "--json"])
    assert rc == 0, err
    data = json.loads(out)
    listed = sorted(Path(p).name for p in data["outputs"])
    assert listed == sorted(PICTURES)
    assert "pictures" in data["timings_s"]
    for name, size in PICTURES.items():
        check_picture(out_dir / name, size)


def test_render_command_quiet(pictures):
    out_dir = pictures["tmp"] / "render"
    rc, out, err = run(["render", pictures["y"], "-p", "1", "-n", "1", "-o", out_dir, "--quiet"])
    assert rc == 0 and out == "", err
    for name, size in PICTURES.items():
        check_picture(out_dir / name, size)
    rc, out, err = run(["render", pictures["tmp"] / "missing.json", "-o", out_dir, "-q"])
    assert rc == 2 and out == "" and err.startswith("vesselhex: error: ") and err.count("\n") == 1

"""Pictures: quality histogram (matplotlib) and off-screen renders (pyvista/VTK).

Inputs are built here: a bent, tapering tube meshed with a square-to-disc map (a vessel-like
HexMesh of any order), a coarse block structure of the same tube, and a 3-branch skeleton.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from vesselhex.blocks.structure import FACE_CAP0, FACE_INTERIOR, FACE_WALL, BlockStructure
from vesselhex.errors import InputError, OptionError
from vesselhex.io.ordering import hex_face_nodes
from vesselhex.mesh.hexmesh import HexMesh
from vesselhex.skeleton.graph import Skeleton


# ---------------------------------------------------------------- inputs

def _tube_points(s: np.ndarray, t: np.ndarray, q: np.ndarray, bend=np.radians(110), R=3.0):
    """Map (s, t) in [-1, 1]^2 (cross-section square) and q in [0, 1] (along) to a bent, tapering
    tube of radius 1 -> 0.7 around an arc of radius R in the x-z plane."""
    u = s * np.sqrt(1 - t**2 / 2)  # square -> disc
    v = t * np.sqrt(1 - s**2 / 2)
    th = bend * q
    r = 1.0 - 0.3 * q
    c = np.stack([R * np.sin(th), np.zeros_like(th), R * (1 - np.cos(th))], axis=-1)
    nrm = np.stack([-np.sin(th), np.zeros_like(th), np.cos(th)], axis=-1)
    bin_ = np.array([0.0, 1.0, 0.0])
    return c + r[..., None] * (u[..., None] * nrm + v[..., None] * bin_)


def tube_mesh(nc: int = 4, nl: int = 10, order: int = 2) -> HexMesh:
    """nc x nc x nl cells of order `order` filling the bent tube (tensor-lexicographic)."""
    p = order
    m, ml = nc * p + 1, nl * p + 1
    g = np.linspace(-1, 1, m)
    K, J, I = np.meshgrid(np.arange(ml), np.arange(m), np.arange(m), indexing="ij")
    pts = _tube_points(g[J.ravel()], g[I.ravel()], K.ravel() / (ml - 1))  # right-handed
    ek, ej, ei = (a.ravel() for a in np.meshgrid(np.arange(nl), np.arange(nc), np.arange(nc), indexing="ij"))
    loc = np.arange(p + 1)
    lk, lj, li = (a.ravel() for a in np.meshgrid(loc, loc, loc, indexing="ij"))
    cells = ((ei[:, None] * p + li) + m * (ej[:, None] * p + lj) + m * m * (ek[:, None] * p + lk))
    cells = cells.astype(np.int32)
    fn = hex_face_nodes(p)
    bf, tags = [], []
    for f, (idx, last, tag) in enumerate([(ei, 0, 1), (ei, nc - 1, 1), (ej, 0, 1), (ej, nc - 1, 1),
                                         (ek, 0, 2), (ek, nl - 1, 3)]):
        sel = idx == last
        bf.append(cells[sel][:, fn[f]])
        tags.append(np.full(int(sel.sum()), tag, dtype=np.int32))
    return HexMesh(points=pts, cells=cells, order=p, cell_block=(ek // 3).astype(np.int32),
                   bfaces=np.concatenate(bf), bface_tag=np.concatenate(tags),
                   tag_names={1: "wall", 2: "inlet", 3: "outlet_1"})


def tube_blocks(nl: int = 6) -> BlockStructure:
    """3 x 3 x nl linear blocks of the tube (an O-grid-like core plus ring); branch = third of
    the length, the middle third marked as junction (-1)."""
    mesh = tube_mesh(3, nl, 1)
    b = np.arange(mesh.n_cells) // 9
    branch = np.where(b < nl // 3, 0, np.where(b < 2 * nl // 3, -1, 1)).astype(np.int32)
    tags = np.full((mesh.n_cells, 6), FACE_INTERIOR, dtype=np.int32)
    tags[:, :4] = FACE_WALL  # (not exact: enough for drawing)
    tags[:9, 4] = FACE_CAP0
    return BlockStructure(vertices=mesh.points, hexes=mesh.cells.astype(np.int64), face_tags=tags,
                          vertex_scale=np.ones(mesh.n_points), block_branch=branch,
                          cap_names=["inlet", "outlet_1"])


def y_skeleton() -> Skeleton:
    """A Y: a trunk of 6 points and two branches of 5, radii tapering."""
    trunk = np.stack([np.zeros(6), np.zeros(6), np.linspace(0, 5, 6)], axis=1)
    a = np.linspace(1, 5, 5)[:, None]
    left = trunk[-1] + a * np.array([-0.6, 0.1, 0.8])
    right = trunk[-1] + a * np.array([0.7, -0.1, 0.7])
    pts = np.vstack([trunk, left, right])
    radii = np.concatenate([np.linspace(1.0, 0.9, 6), np.linspace(0.7, 0.5, 5), np.linspace(0.6, 0.4, 5)])
    edges = np.array([[i, i + 1] for i in range(5)] + [[5, 6]] + [[i, i + 1] for i in range(6, 10)]
                     + [[5, 11]] + [[i, i + 1] for i in range(11, 15)])
    return Skeleton(points=pts, radii=radii, edges=edges,
                    names={0: "inlet", 10: "outlet_1", 15: "outlet_2"})


def linear_scaled_jacobian(mesh: HexMesh) -> np.ndarray:
    """Outside oracle: VTK's Verdict scaled Jacobian of the corner hexahedra."""
    import pyvista as pv

    from vesselhex.render import linear_cells

    h = linear_cells(mesh.cells, mesh.order).astype(np.int64)
    grid = pv.UnstructuredGrid(np.hstack([np.full((len(h), 1), 8), h]).ravel(),
                               np.full(len(h), 12, np.uint8), mesh.points)
    q = grid.cell_quality("scaled_jacobian") if hasattr(grid, "cell_quality") else \
        grid.compute_cell_quality("scaled_jacobian")
    return np.asarray(q.cell_data[q.cell_data.keys()[-1]])


# ---------------------------------------------------------------- image checks

def _image(path):
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def assert_picture(path, size):
    img = _image(path)
    assert img.shape[:2] == (size[1], size[0]), f"{path}: {img.shape} not {size}"
    assert img.astype(float).std() > 8.0, f"{path}: nearly blank"
    colours = np.unique(img.reshape(-1, 3)[::7], axis=0)
    assert len(colours) > 20, f"{path}: only {len(colours)} colours"
    nonwhite = np.any(img < 245, axis=2).mean()
    assert 0.05 < nonwhite < 0.97, f"{path}: object covers {nonwhite:.0%} of the picture"
    return img


# ---------------------------------------------------------------- histogram

def test_histogram_counts_median_and_size(tmp_path):
    from vesselhex.plots import BIN_EDGES, axis_position, quality_histogram

    rng = np.random.default_rng(3)
    v = np.clip(1 - rng.gamma(2.0, 0.08, 3001), -1.5, 1)
    v[:4] = [-0.3, 0.0, np.nan, -2.0]  # 4 invalid (<= 0 or degenerate)
    out = quality_histogram(v, tmp_path / "h.png", title="test")
    assert_picture(tmp_path / "h.png", (1600, 1000))
    assert out["counts"].sum() == v.size
    assert np.array_equal(out["edges"], BIN_EDGES)
    assert out["invalid"] == 4 and out["counts"][0] == 4  # the first bin [-1, 0] = invalid
    # Bin oracle: numpy's histogram on right-closed bins (negate: (a, b] -> [-b, -a)).
    fin = v[np.isfinite(v)]
    ref, _ = np.histogram(-np.clip(fin, -1, 1), bins=-BIN_EDGES[::-1])
    ref = ref[::-1].copy()
    ref[0] += 1  # the NaN
    assert np.array_equal(out["counts"], ref)
    med = np.median(np.where(np.isnan(v), -np.inf, v))
    assert out["median"] == pytest.approx(med)
    assert out["median_x"] == pytest.approx(float(axis_position(med)))
    # The line sits inside the bar of the median's bin, at its fraction of the bin.
    b = np.searchsorted(BIN_EDGES, med) - 1
    frac = (med - BIN_EDGES[b]) / (BIN_EDGES[b + 1] - BIN_EDGES[b])
    assert out["median_x"] == pytest.approx(b + frac)


def test_histogram_compare_and_odd_size(tmp_path):
    from vesselhex.plots import quality_histogram

    rng = np.random.default_rng(4)
    a = 1 - rng.gamma(2.0, 0.05, 800)
    b = 1 - rng.gamma(2.0, 0.15, 120)
    out = quality_histogram(a, tmp_path / "c.png", compare=b, labels=("vesselhex", "other"),
                            size=(1237, 771), dpi=150)
    assert_picture(tmp_path / "c.png", (1237, 771))
    assert out["counts"].sum() == 800 and out["compare_counts"].sum() == 120
    assert out["compare_median"] == pytest.approx(np.median(b))


def test_histogram_errors(tmp_path):
    from vesselhex.plots import quality_histogram

    with pytest.raises(InputError):
        quality_histogram(np.array([]), tmp_path / "e.png")
    with pytest.raises(OptionError):
        quality_histogram(np.ones(3), tmp_path / "e.png", edges=[0, 1, 0.5])
    assert not list(tmp_path.iterdir())  # nothing half-written


# ---------------------------------------------------------------- topology helpers

@pytest.mark.parametrize("p", [1, 2, 3])
def test_face_columns_match_ordering(p):
    from vesselhex.render import _face_columns, hex_corner_columns

    assert np.array_equal(_face_columns(p), hex_face_nodes(p))
    n = p + 1
    ijk = np.stack(np.unravel_index(hex_corner_columns(p), (n, n, n))[::-1], axis=1)
    assert np.array_equal(ijk // p, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                                     [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])


def test_boundary_faces_and_tags():
    pv = pytest.importorskip("pyvista")
    from vesselhex.render import boundary_faces, mesh_surface

    m = tube_mesh(3, 4, 2)
    faces, fc = boundary_faces(m.cells, 2)
    assert len(faces) == len(m.bfaces) == 4 * 3 * 4 + 2 * 9
    # Same node sets as the mesh's own boundary quads.
    assert {tuple(sorted(f)) for f in faces} == {tuple(sorted(f)) for f in m.bfaces}
    surf, edges = mesh_surface(pv, m)
    assert surf.n_cells == 4 * len(faces)
    assert set(np.unique(surf.cell_data["tag"])) == {1, 2, 3}
    # Outlines: every element edge on the boundary exactly once.
    assert edges.n_lines == 2 * len(faces)  # closed quad surface: E = 4F/2
    # Outward orientation: the signed volume enclosed by the sub-quads (divergence theorem) is
    # positive and close to the tube's analytic volume, pi L int_0^1 (1 - 0.3 q)^2 dq.
    from vesselhex.render import _sub_quads

    q = faces[:, _sub_quads(2)].reshape(-1, 4)
    x = m.points
    tri = np.vstack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    signed = np.einsum("ij,ij->i", x[tri[:, 0]], np.cross(x[tri[:, 1]], x[tri[:, 2]])).sum() / 6
    exact = np.pi * 3.0 * np.radians(110) * (1 - 0.3 + 0.03)
    assert signed == pytest.approx(exact, rel=0.05)


def _linear_grid_arrays(m):
    from vesselhex.render import linear_cells

    h = linear_cells(m.cells, m.order).astype(np.int64)
    return np.hstack([np.full((len(h), 1), 8), h]).ravel(), np.full(len(h), 12, np.uint8)


# ---------------------------------------------------------------- renders

SIZE = (640, 480)


@pytest.mark.parametrize("order", [1, 3])
def test_render_mesh_and_cut(tmp_path, order):
    pytest.importorskip("pyvista")
    from vesselhex.render import render_cut, render_mesh

    m = tube_mesh(4, 8, order)
    q = linear_scaled_jacobian(m)
    assert q.min() > 0
    render_mesh(m, tmp_path / "mesh.png", q, size=SIZE)
    render_mesh(m, tmp_path / "tags.png", size=SIZE)
    render_cut(m, tmp_path / "cut.png", q, size=SIZE)
    for name in ("mesh", "tags", "cut"):
        assert_picture(tmp_path / f"{name}.png", SIZE)


def test_render_blocks_and_skeleton(tmp_path):
    pytest.importorskip("pyvista")
    from vesselhex.render import render_blocks, render_skeleton

    render_blocks(tube_blocks(), tmp_path / "blocks.png", size=SIZE)
    img = assert_picture(tmp_path / "blocks.png", SIZE)
    render_skeleton(y_skeleton(), tmp_path / "skel.png", size=SIZE)
    assert_picture(tmp_path / "skel.png", SIZE)
    m = tube_mesh(3, 6, 1)
    faces = m.bfaces[:, [0, 1, 3, 2]]  # tensor quad -> cyclic corners
    tris = np.vstack([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])
    sk = Skeleton(points=_tube_points(np.zeros(7), np.zeros(7), np.linspace(0, 1, 7)),
                  radii=np.linspace(1, 0.7, 7), edges=np.array([[i, i + 1] for i in range(6)]))
    render_skeleton(sk, tmp_path / "skel_surf.png", surface=(m.points, tris), size=SIZE)
    assert_picture(tmp_path / "skel_surf.png", SIZE)
    # Blocks of the three branches come out in distinct colours (plus dark grey junction).
    hues = np.unique((img.reshape(-1, 3)[::5] // 32), axis=0)
    assert len(hues) >= 6


def test_render_all_shares_camera(tmp_path):
    pytest.importorskip("pyvista")
    from vesselhex.render import render_all, view_for

    m = tube_mesh(3, 6, 2)
    b = tube_blocks()
    out = render_all(tmp_path / "pics", blocks=b, mesh=m, values=linear_scaled_jacobian(m), size=SIZE)
    assert set(out) == {"blocks", "mesh", "cut"}
    for p in out.values():
        assert_picture(p, SIZE)
    # The mesh and the blocks fill the same tube: in one camera their silhouettes overlap.
    sil = {k: np.any(_image(out[k]) < 245, axis=2) for k in ("mesh", "blocks")}
    inter = (sil["mesh"] & sil["blocks"]).sum() / sil["mesh"].sum()
    assert inter > 0.6
    cam = view_for(m.points, SIZE)
    d = np.subtract(cam[0], cam[1])
    assert abs(np.dot(d, cam[2])) < 1e-9 * np.linalg.norm(d)  # up is orthogonal to the view


def test_view_is_broadside():
    from vesselhex.render import view_for

    # A long thin rod along y: the camera must not look along it, and it must run left-right.
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.5, -10, -0.2], [0.5, 10, 0.2], (500, 3))
    pos, foc, up = (np.asarray(a) for a in view_for(pts))
    d = (pos - foc) / np.linalg.norm(pos - foc)
    assert abs(d[1]) < 0.4
    right = np.cross(-d, up)
    assert abs(right[1]) > 0.9


def test_bad_inputs(tmp_path):
    pytest.importorskip("pyvista")
    from vesselhex.render import render_cut, render_mesh

    m = tube_mesh(2, 3, 1)
    with pytest.raises(InputError):
        render_mesh(m, tmp_path / "x.png", values=np.ones(5))
    with pytest.raises(OptionError):
        render_cut(m, tmp_path / "x.png", origin=[100.0, 0, 0], normal=[1.0, 0, 0])
    assert not (tmp_path / "x.png").exists()


def test_missing_extra(monkeypatch, tmp_path):
    import vesselhex.render as render

    monkeypatch.setitem(sys.modules, "pyvista", None)  # makes `import pyvista` raise ImportError
    with pytest.raises(OptionError, match=r"pip install vesselhex\[viz\]"):
        render.render_mesh(tube_mesh(2, 2, 1), tmp_path / "m.png")
    with pytest.raises(OptionError, match="optional extra"):
        render.render_all(tmp_path, mesh=tube_mesh(2, 2, 1))

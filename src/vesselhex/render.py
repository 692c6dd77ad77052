"""Off-screen pictures of a run: skeleton, block structure, mesh surface and a cut (pyvista / VTK).

pyvista is an optional extra (`pip install vesselhex[viz]`); it is imported inside the functions
so that the rest of vesselhex works without it. Rendering is off-screen (EGL or OSMesa VTK builds
need no display); images are written atomically as PNG of exactly the requested pixel size.

All pictures of one run share one camera (`view_for`): the vessel is seen broadside, its longest
principal axis horizontal, from slightly above and to the side. The cut picture keeps the same
up direction but turns towards the cut plane so the cross-section faces the viewer.

High-order meshes are drawn with their curved geometry: each boundary face of a cell of order p
is split into its p x p sub-quads of tensor nodes, and only the element outlines (polylines of p+1
nodes along the face sides) are drawn as edges.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from vesselhex.errors import InputError, OptionError
from vesselhex.io.atomic import atomic_path

VIEW_ANGLE = 30.0  # degrees, vertical field of view (VTK default)
BAR_ROOM = 0.1  # fraction of the picture height kept free at the bottom
EDGE_COLOUR = "#2b2b2b"
WALL_COLOUR = "#e8b4a8"
QUALITY_CMAP = "RdYlBu"
VTK_HEXAHEDRON = 12


def _pv():
    """Import pyvista for off-screen use, or explain which extra is missing."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # Headless: ask VTK for its EGL window first (it falls back to OSMesa when EGL is
        # missing) instead of trying X and printing "bad X server connection".
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    try:
        import pyvista as pv
    except ImportError as exc:  # also raised when sys.modules["pyvista"] is None
        raise OptionError("pictures need the optional extra: pip install vesselhex[viz]") from exc
    pv.OFF_SCREEN = True
    return pv


# ---------------------------------------------------------------- tensor-cell topology (numpy only)

def hex_corner_columns(p: int) -> np.ndarray:
    """(8,) columns of a tensor-lexicographic cell of order p holding the VTK-ordered corners."""
    n = p + 1
    ijk = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                    [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]) * p
    return ijk[:, 0] + n * ijk[:, 1] + n * n * ijk[:, 2]


def _face_columns(p: int) -> np.ndarray:
    """(6, (p+1)^2) cell columns of the six faces (xi=0, xi=1, eta=0, eta=1, zeta=0, zeta=1),
    each in 2-D tensor order (a fastest) oriented so that da x db points out of the cell."""
    n = p + 1
    b, a = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a, b = a.ravel(), b.ravel()
    z = np.zeros_like(a)
    e = np.full_like(a, p)

    def col(i, j, k):
        return i + n * j + n * n * k

    # (i, j, k) of each face with the flip (swap a, b) that makes the normal point outwards.
    return np.stack([col(z, b, a), col(e, a, b), col(a, z, b),
                     col(b, e, a), col(b, a, z), col(a, b, e)])


def linear_cells(cells: np.ndarray, order: int) -> np.ndarray:
    """(ne, 8) corner node ids of tensor cells (ne, (p+1)^3), in VTK_HEXAHEDRON order."""
    return np.ascontiguousarray(cells[:, hex_corner_columns(order)])


def boundary_faces(cells: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces belonging to exactly one of `cells` (ne, (p+1)^3).

    Returns faces (nf, (p+1)^2) tensor-ordered node ids oriented out of their cell, and
    face_cell (nf,) the row of `cells` each face belongs to."""
    n = order + 1
    fcols = _face_columns(order)
    corner = np.array([0, order, n * n - 1, n * order])
    keys = np.sort(cells[:, fcols[:, corner]].reshape(-1, 4), axis=1)  # (6 ne, 4)
    _, first, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    once = np.sort(first[counts == 1])
    face_cell, local = np.divmod(once, 6)
    faces = cells[face_cell[:, None], fcols[local]]
    return faces, face_cell


def _match_tags(faces: np.ndarray, order: int, bfaces: np.ndarray, bface_tag: np.ndarray) -> np.ndarray:
    """(nf,) boundary tag of each face found among `bfaces` by its 4 corners, 0 where absent."""
    n = order + 1
    corner = np.array([0, order, n * n - 1, n * order])
    tags = np.zeros(len(faces), dtype=np.int64)
    if bfaces is None or len(bfaces) == 0:
        return tags
    a = np.sort(faces[:, corner], axis=1)
    b = np.sort(np.asarray(bfaces)[:, corner], axis=1)
    both = np.concatenate([a, b])
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.ravel()
    lut = np.zeros(inv.max() + 1, dtype=np.int64)
    lut[inv[len(a):]] = np.asarray(bface_tag, dtype=np.int64)
    return lut[inv[: len(a)]]


def _sub_quads(order: int) -> np.ndarray:
    """(p*p, 4) face columns of the sub-quads of a tensor face, counter-clockwise in (a, b)."""
    n = order + 1
    b, a = np.meshgrid(np.arange(order), np.arange(order), indexing="ij")
    base = (a + n * b).ravel()
    return np.stack([base, base + 1, base + 1 + n, base + n], axis=1)


def _face_sides(order: int) -> np.ndarray:
    """(4, p+1) face columns of the four sides of a tensor face (polylines)."""
    n = order + 1
    t = np.arange(n)
    return np.stack([t, order + n * t, t + n * order, n * t])


def _sub_hexes(order: int) -> np.ndarray:
    """(p^3, 8) cell columns of the tensor sub-cells of a cell of order p, VTK corner order."""
    n = order + 1
    k, j, i = (a.ravel() for a in np.meshgrid(*(np.arange(order),) * 3, indexing="ij"))
    base = i + n * j + n * n * k
    return base[:, None] + _unit_offsets(n)[None, :]


def _unit_offsets(n: int) -> np.ndarray:
    """(8,) column offsets of the VTK-ordered corners of a unit sub-cell in a cell with n nodes
    per direction."""
    ijk = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                    [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
    return ijk[:, 0] + n * ijk[:, 1] + n * n * ijk[:, 2]


# ---------------------------------------------------------------- pyvista objects

def _compact(points: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep only the points used by `ids`; return (points used, ids renumbered)."""
    used, inv = np.unique(ids.ravel(), return_inverse=True)
    return points[used], inv.reshape(ids.shape)


def _polydata_quads(pv, points: np.ndarray, quads: np.ndarray):
    pts, q = _compact(points, quads)
    faces = np.hstack([np.full((len(q), 1), 4, dtype=np.int64), q]).ravel()
    return pv.PolyData(np.asarray(pts, dtype=np.float64), faces=faces)


def _polydata_lines(pv, points: np.ndarray, lines: np.ndarray):
    pts, ln = _compact(points, lines)
    conn = np.hstack([np.full((len(ln), 1), ln.shape[1], dtype=np.int64), ln]).ravel()
    return pv.PolyData(np.asarray(pts, dtype=np.float64), lines=conn)


def _hex_grid(pv, points: np.ndarray, hexes: np.ndarray):
    pts, h = _compact(points, hexes)
    conn = np.hstack([np.full((len(h), 1), 8, dtype=np.int64), h]).ravel()
    types = np.full(len(h), VTK_HEXAHEDRON, dtype=np.uint8)
    return pv.UnstructuredGrid(conn, types, np.asarray(pts, dtype=np.float64))


def mesh_surface(pv, mesh, cell_ids: np.ndarray | None = None):
    """Boundary of `mesh` (or of its cells `cell_ids`) as (surface, edges) PolyData.

    surface: p*p sub-quads per boundary face, cell_data "cell" (mesh cell id) and "tag"
    (boundary tag, 0 for faces not among mesh.bfaces); edges: element outlines (polylines)."""
    p = int(mesh.order)
    cells = mesh.cells if cell_ids is None else mesh.cells[cell_ids]
    faces, face_cell = boundary_faces(cells, p)
    if cell_ids is not None:
        face_cell = np.asarray(cell_ids)[face_cell]
    tags = _match_tags(faces, p, mesh.bfaces, mesh.bface_tag)
    sq = _sub_quads(p)
    quads = faces[:, sq].reshape(-1, 4)
    surf = _polydata_quads(pv, mesh.points, quads)
    surf.cell_data["cell"] = np.repeat(face_cell, len(sq))
    surf.cell_data["tag"] = np.repeat(tags, len(sq))
    sides = faces[:, _face_sides(p)].reshape(-1, p + 1)
    ends = np.sort(sides[:, [0, p]], axis=1)
    _, first = np.unique(ends, axis=0, return_index=True)
    edges = _polydata_lines(pv, mesh.points, sides[np.sort(first)])
    return surf, edges


# ---------------------------------------------------------------- camera

def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and rows a1, a2, a3 (3, 3) of decreasing spread; a2 leans to +z (then +y),
    a3 = a1 x a2, so the frame is deterministic and right-handed."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(x) > 200_000:
        x = x[:: len(x) // 200_000 + 1]
    c = 0.5 * (x.min(axis=0) + x.max(axis=0))
    d = x - c
    _, vec = np.linalg.eigh(d.T @ d)
    a1, a2 = vec[:, 2], vec[:, 1]
    k = np.argmax(np.abs(a1))
    a1 = a1 * np.sign(a1[k])
    pref = np.array([0.0, 0.0, 1.0]) if abs(a2[2]) > 1e-3 else np.array([0.0, 1.0, 0.0])
    if a2 @ pref < 0 or (abs(a2 @ pref) <= 1e-3 and a2[np.argmax(np.abs(a2))] < 0):
        a2 = -a2
    a3 = np.cross(a1, a2)
    return c, np.stack([a1, a2, a3 / np.linalg.norm(a3)])


def _fit(points: np.ndarray, focal: np.ndarray, d: np.ndarray, up: np.ndarray,
         size: tuple[int, int], margin: float) -> list:
    """Camera looking along -d at the points, distance such that they fill the frame."""
    d = d / np.linalg.norm(d)
    up = up - (up @ d) * d
    up = up / np.linalg.norm(up)
    right = np.cross(-d, up)
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(x) > 200_000:
        x = x[:: len(x) // 200_000 + 1]
    rel = x - focal
    xr, yu = rel @ right, rel @ up
    # Centre the picture on the projected extents.
    focal = focal + right * 0.5 * (xr.max() + xr.min()) + up * 0.5 * (yu.max() + yu.min())
    rel = x - focal
    xr, yu, zd = rel @ right, rel @ up, rel @ d
    # Perspective: a point at depth z (towards the camera) and offset x is in frame when
    # |x| / (dist - z) <= tan(angle / 2) (times the aspect ratio horizontally).
    # The bottom BAR_ROOM of the picture is left for the colour bar / notes: fit the object in
    # the rest, then move the camera down so it sits there.
    t0 = np.tan(np.radians(VIEW_ANGLE / 2))
    t = t0 * (1 - BAR_ROOM) / margin
    aspect = size[0] / size[1]
    dist = max(float(np.max(zd + np.maximum(np.abs(yu) / t, np.abs(xr) / (t0 * aspect / margin)))), 1e-9)
    focal = focal - up * BAR_ROOM * t0 * dist
    return [tuple(focal + dist * d), tuple(focal), tuple(up)]


def view_for(points: np.ndarray, size: tuple[int, int] = (1600, 1200), margin: float = 1.08) -> list:
    """The run's camera for `points` (n, 3): [position, focal point, view up] (pyvista form).

    Seen broadside: looking along the thinnest principal axis a3, tilted by a little of a2 (from
    above) and a1 (from the side); a1, the longest axis, runs left to right."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise InputError("cannot place the camera: no points or non-finite coordinates")
    c, (a1, a2, a3) = _principal_axes(pts)
    d = a3 + 0.45 * a2 + 0.3 * a1
    return _fit(pts, c, d, a2, size, margin)


# ---------------------------------------------------------------- plotting helpers

def _plotter(pv, size: tuple[int, int]):
    w, h = int(size[0]), int(size[1])
    if w < 64 or h < 64:
        raise OptionError(f"picture size {w}x{h} is too small (need at least 64x64 pixels)")
    pl = pv.Plotter(off_screen=True, window_size=[w, h], lighting="light kit")
    pl.set_background("white")
    pl.enable_anti_aliasing("msaa", multi_samples=8)
    pl._vh_scale = h / 1200.0  # text scale relative to the default 1600 x 1200 picture
    return pl


def _font(pl, points: float) -> int:
    return max(6, int(round(points * getattr(pl, "_vh_scale", 1.0))))


def _finish(pl, path: str | os.PathLike, camera: list, title: str | None) -> Path:
    if title:
        pl.add_text(title, position="upper_left", font_size=_font(pl, 14), color="black")
    pl.camera_position = camera
    pl.camera.view_angle = VIEW_ANGLE
    pl.renderer.reset_camera_clipping_range()
    img = pl.screenshot(return_img=True)
    pl.close()
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(img)).save(tmp, format="PNG")
    return path


def _scalar_bar_args(pl, title: str) -> dict:
    return dict(title=title, color="black", vertical=False, position_x=0.3, position_y=0.03,
                width=0.4, height=0.07, n_labels=5, fmt="%.2f", title_font_size=_font(pl, 20),
                label_font_size=_font(pl, 17), unconstrained_font_size=True)


def _line_width(pl) -> float:
    return max(1.0, 1.6 * getattr(pl, "_vh_scale", 1.0))


def _quality_clim(values: np.ndarray) -> list:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return [0.0, 1.0]
    lo = np.floor(min(v.min(), 0.9) * 10) / 10
    return [max(lo, -1.0), max(1.0, float(v.max()))]


def _check_values(mesh, values) -> np.ndarray | None:
    if values is None:
        return None
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.shape[0] != mesh.n_cells:
        raise InputError(f"picture colours: {v.shape[0]} values given for {mesh.n_cells} cells")
    return v


def _category_colours(ids: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 colours: a qualitative palette by id, dark grey for -1 (junction blocks)."""
    import matplotlib

    uniq, inv = np.unique(ids, return_inverse=True)
    cmap = matplotlib.colormaps["tab10" if (uniq >= 0).sum() <= 10 else "tab20"]
    pal = np.array([cmap(i % cmap.N)[:3] for i in range(len(uniq))])
    pal[uniq < 0] = (0.55, 0.55, 0.55)
    # Colours follow the order of non-negative ids, so a junction does not shift them.
    rank = np.cumsum(uniq >= 0) - 1
    pal[uniq >= 0] = np.array([cmap(r % cmap.N)[:3] for r in rank[uniq >= 0]]).reshape(-1, 3)
    return (pal[inv.ravel()] * 255).astype(np.uint8)


def _add_surface(pl, surf, edges, values: np.ndarray | None, tag_names: dict, *,
                 smooth: bool = True, legend: bool = True, scalar_bar: bool = True,
                 cut_colour: str = "#cfcfcf") -> None:
    """Add a surface with cell data "cell" (mesh cell id) and "tag" (boundary tag, 0 = none),
    coloured by values[cell] or else by tag, and its element outlines `edges` (or None)."""
    kw = dict(smooth_shading=smooth, split_sharp_edges=smooth, show_edges=False, ambient=0.15,
              diffuse=0.8, specular=0.15)
    if values is not None:
        surf.cell_data["scaled Jacobian"] = values[np.asarray(surf.cell_data["cell"])]
        pl.add_mesh(surf, scalars="scaled Jacobian", cmap=QUALITY_CMAP, clim=_quality_clim(values),
                    show_scalar_bar=scalar_bar,
                    scalar_bar_args=_scalar_bar_args(pl, "scaled Jacobian"), **kw)
    else:
        tags = np.asarray(surf.cell_data["tag"])
        rgb = np.empty((len(tags), 3), dtype=np.uint8)
        rgb[:] = np.round(np.array(_hex_rgb(WALL_COLOUR)) * 255)
        rgb[tags == 0] = np.round(np.array(_hex_rgb(cut_colour)) * 255)
        caps = tags >= 2
        if caps.any():
            rgb[caps] = _category_colours(tags[caps])
        surf.cell_data["colour"] = rgb
        pl.add_mesh(surf, scalars="colour", rgb=True, **kw)
        # VTK's legend writes each label in its entry's colour: darken pale colours to read.
        entries = [[str(tag_names.get(int(t), f"tag {t}")),
                    tuple(0.8 * rgb[np.flatnonzero(tags == t)[0]] / 255.0)]
                   for t in np.unique(tags) if t != 0]
        if legend and 0 < len(entries) <= 12:
            pl.add_legend(entries, bcolor="white", border=False, loc="lower right",
                          size=(0.12, 0.03 * len(entries) + 0.01), face="rectangle")
    if edges is not None and edges.n_points:
        _lines_in_front(pl.add_mesh(edges, color=EDGE_COLOUR, line_width=_line_width(pl),
                                    lighting=False))


def _lines_in_front(actor) -> None:
    """Draw lines slightly in front of coincident polygons (avoids z-fighting)."""
    m = actor.mapper
    m.SetResolveCoincidentTopologyToPolygonOffset()
    if hasattr(m, "SetRelativeCoincidentTopologyLineOffsetParameters"):
        m.SetRelativeCoincidentTopologyLineOffsetParameters(-2.0, -4.0)


def _hex_rgb(colour: str) -> tuple[float, float, float]:
    import matplotlib.colors as mc

    return mc.to_rgb(colour)


# ---------------------------------------------------------------- public pictures

def render_skeleton(skeleton, path: str | os.PathLike, surface: tuple | None = None, *,
                    size: tuple[int, int] = (1600, 1200), camera: list | None = None,
                    title: str | None = "skeleton") -> Path:
    """Picture of a Skeleton: the centreline as a thin tube coloured by radius, junctions and
    terminals as spheres (terminal names written beside them), inside either the given surface
    (V (nv, 3), F (nf, 3) triangles) or, without one, the tube of the skeleton's own radii,
    translucent."""
    pv = _pv()
    pts = np.asarray(skeleton.points, dtype=np.float64)
    r = np.asarray(skeleton.radii, dtype=np.float64)
    e = np.asarray(skeleton.edges, dtype=np.int64).reshape(-1, 2)
    if len(pts) == 0 or len(e) == 0:
        raise InputError("cannot draw an empty skeleton (no points or no segments)")
    pl = _plotter(pv, size)
    line = pv.PolyData(pts, lines=np.hstack([np.full((len(e), 1), 2), e]).ravel())
    line.point_data["radius"] = r
    # Tubes around separate 2-point segments overlap at every bend (rings in the translucent
    # wall, notches in the centreline): join the segments into polylines first.
    line = line.strip(join=True)
    rmed = float(np.median(r))
    if surface is not None:
        V, F = (np.asarray(a) for a in surface)
        F = F.astype(np.int64).reshape(-1, 3)
        s = pv.PolyData(V.astype(np.float64), faces=np.hstack([np.full((len(F), 1), 3), F]).ravel())
        pl.add_mesh(s, color="#c9c9c9", opacity=0.22, smooth_shading=True, specular=0.2)
        view_pts = np.vstack([pts, V])
    else:
        wall = line.tube(scalars="radius", absolute=True, n_sides=32, capping=False)
        pl.add_mesh(wall, color="#c9c9c9", opacity=0.22, smooth_shading=True, specular=0.2)
        view_pts = np.vstack([pts + rmed, pts - rmed])
    thin = line.copy()
    thin.point_data["radius_thin"] = np.full(thin.n_points, 0.12 * rmed)
    centre = thin.tube(scalars="radius_thin", absolute=True, n_sides=16, capping=True)
    pl.add_mesh(centre, scalars="radius", cmap="viridis", smooth_shading=True,
                scalar_bar_args=_scalar_bar_args(pl, "radius"))
    deg = skeleton.degree()
    for mask, colour in ((deg >= 3, "#d62728"), (deg == 1, "#1f77b4")):
        if mask.any():
            sp = pv.PolyData(pts[mask])
            sp.point_data["s"] = 0.3 * r[mask]
            glyphs = sp.glyph(scale="s", geom=pv.Sphere(radius=1.0, theta_resolution=24,
                                                          phi_resolution=24), orient=False)
            pl.add_mesh(glyphs, color=colour, smooth_shading=True, specular=0.3)
    names = getattr(skeleton, "names", None) or {}
    if names:
        ids = np.array(sorted(names), dtype=np.int64)
        pl.add_point_labels(pts[ids], [str(names[i]) for i in ids], font_size=_font(pl, 18), text_color="black",
                            shape_color="white", shape_opacity=0.7, point_size=1,
                            show_points=False, always_visible=True)
    camera = camera if camera is not None else view_for(view_pts, size)
    return _finish(pl, path, camera, title)


def render_blocks(blocks, path: str | os.PathLike, shrink: float = 0.8, *,
                  size: tuple[int, int] = (1600, 1200), camera: list | None = None,
                  title: str | None = "block structure") -> Path:
    """Picture of a BlockStructure: every block shrunk towards its centre by `shrink`, coloured by
    block_branch (qualitative palette; junction blocks, -1, dark grey), edges drawn."""
    pv = _pv()
    if not 0.0 < shrink <= 1.0:
        raise OptionError(f"shrink must be in (0, 1], got {shrink}")
    hexes = np.asarray(blocks.hexes, dtype=np.int64).reshape(-1, 8)
    if len(hexes) == 0:
        raise InputError("cannot draw an empty block structure (no blocks)")
    grid = _hex_grid(pv, np.asarray(blocks.vertices, dtype=np.float64), hexes)
    grid.cell_data["colour"] = _category_colours(np.asarray(blocks.block_branch))
    small = grid.shrink(shrink_factor=shrink)
    pl = _plotter(pv, size)
    pl.add_mesh(small, scalars="colour", rgb=True, show_edges=True, edge_color=EDGE_COLOUR,
                line_width=_line_width(pl), ambient=0.2, diffuse=0.8, specular=0.1)
    nbr = len(np.unique(blocks.block_branch[blocks.block_branch >= 0]))
    pl.add_text(f"{len(hexes)} blocks, {nbr} branches", position="lower_left", font_size=_font(pl, 11),
                color="#444444")
    camera = camera if camera is not None else view_for(blocks.vertices, size)
    return _finish(pl, path, camera, title)


def render_mesh(mesh, path: str | os.PathLike, values: np.ndarray | None = None, *,
                size: tuple[int, int] = (1600, 1200), camera: list | None = None,
                title: str | None = "mesh") -> Path:
    """Picture of a HexMesh boundary with element edges, coloured by per-cell `values` (ne,)
    (e.g. scaled Jacobian, with a colour bar) or, without values, by boundary tag."""
    pv = _pv()
    v = _check_values(mesh, values)
    if mesh.n_cells == 0:
        raise InputError("cannot draw an empty mesh (no cells)")
    surf, edges = mesh_surface(pv, mesh)
    pl = _plotter(pv, size)
    _add_surface(pl, surf, edges, v, dict(mesh.tag_names), smooth=mesh.order > 1)
    pl.add_text(f"{mesh.n_cells:,} cells, order {mesh.order}, {mesh.n_points:,} nodes",
                position="lower_left", font_size=_font(pl, 11), color="#444444")
    camera = camera if camera is not None else view_for(mesh.points, size)
    return _finish(pl, path, camera, title)


def cut_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Default cut: through the bounding-box centre, normal along the longest bounding-box axis."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    normal = np.zeros(3)
    normal[np.argmax(hi - lo)] = 1.0
    return 0.5 * (lo + hi), normal


def render_cut(mesh, path: str | os.PathLike, values: np.ndarray | None = None,
               origin: np.ndarray | None = None, normal: np.ndarray | None = None, *,
               size: tuple[int, int] = (1600, 1200), camera: list | None = None,
               title: str | None = "cut") -> Path:
    """Picture of a cross-section: the mesh behind a plane, cut exactly on the plane, element
    edges drawn (on the boundary, and the traces of element faces on the plane), coloured by
    per-cell `values` (ne,) or, without values, by boundary tag (the section light grey).

    The plane defaults to `cut_plane(mesh.points)`. Cells crossing it are split into their p^3
    tensor sub-cells before cutting, so curved cells cut curved. The camera (`camera`, pyvista
    form, default the run's `view_for`) gives the up direction and the side: the part kept is
    the one away from it, looked at from 40 degrees off the plane's normal."""
    pv = _pv()
    v = _check_values(mesh, values)
    if mesh.n_cells == 0:
        raise InputError("cannot draw an empty mesh (no cells)")
    o0, n0 = cut_plane(mesh.points)
    origin = o0 if origin is None else np.asarray(origin, dtype=np.float64).ravel()
    normal = n0 if normal is None else np.asarray(normal, dtype=np.float64).ravel()
    if origin.shape != (3,) or normal.shape != (3,) or not np.linalg.norm(normal) > 0:
        raise OptionError("cut plane needs a 3-D origin and a non-zero 3-D normal")
    normal = normal / np.linalg.norm(normal)
    base = camera if camera is not None else view_for(mesh.points, size)
    d = np.asarray(base[0], dtype=np.float64) - np.asarray(base[1], dtype=np.float64)
    d /= np.linalg.norm(d)
    if d @ normal < 0:  # the cut face looks towards the camera's side
        normal = -normal

    p = int(mesh.order)
    corners = mesh.points[linear_cells(mesh.cells, p)]  # (ne, 8, 3)
    sd = (corners - origin) @ normal  # (ne, 8) signed distances of the corners
    lo, hi = sd.min(axis=1), sd.max(axis=1)
    keep = np.flatnonzero(lo < 0)  # cells at least partly behind the plane
    crossing = np.flatnonzero((lo < 0) & (hi > 0))
    if crossing.size == 0:
        raise OptionError("the cut plane does not pass through the mesh")

    pl = _plotter(pv, size)
    tags = dict(mesh.tag_names)
    # The kept cells' boundary, with element outlines, trimmed exactly at the plane.
    surf, edges = mesh_surface(pv, mesh, keep)
    surf = surf.clip(normal=normal, origin=origin, invert=True)
    edges = edges.clip(normal=normal, origin=origin, invert=True)
    _add_surface(pl, surf, edges, v, tags, smooth=p > 1)
    # The section: the plane through the crossing cells' sub-cells, and the element faces' traces.
    sub = mesh.cells[crossing][:, _sub_hexes(p)].reshape(-1, 8)
    grid = _hex_grid(pv, mesh.points, sub)
    grid.cell_data["cell"] = np.repeat(crossing, p**3)
    cap = grid.slice(normal=normal, origin=origin)
    cap.cell_data["tag"] = np.zeros(cap.n_cells, dtype=np.int64)
    _add_surface(pl, cap, None, v, tags, smooth=False, legend=False, scalar_bar=False)
    fq = mesh.cells[crossing][:, _face_columns(p)][:, :, _sub_quads(p)].reshape(-1, 4)
    traces = _polydata_quads(pv, mesh.points, fq).slice(normal=normal, origin=origin)
    if traces.n_points:
        _lines_in_front(pl.add_mesh(traces, color=EDGE_COLOUR, line_width=_line_width(pl),
                                    lighting=False))
    pl.add_text(f"section through {crossing.size:,} cells", position="lower_left",
                font_size=_font(pl, 11), color="#444444")

    # Frame the cross-section and a short piece of the kept side behind it.
    section = corners[crossing].reshape(-1, 3)
    span = float(np.ptp(section - (section @ normal)[:, None] * normal, axis=0).max())
    near = keep[lo[keep] > -0.6 * span]
    frame = np.vstack([section[(section - origin) @ normal <= 0], corners[near].reshape(-1, 3)])
    up = np.asarray(base[2], dtype=np.float64)
    side = d - (d @ normal) * normal
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(normal, up)
    side /= np.linalg.norm(side)
    view_d = np.cos(np.radians(40)) * normal + np.sin(np.radians(40)) * side
    if abs(view_d @ up) > 0.95 * np.linalg.norm(up):
        up = np.cross(side, view_d)
    cam = _fit(frame, section.mean(axis=0), view_d, up, size, margin=1.1)
    return _finish(pl, path, cam, title)


def render_all(out_dir: str | os.PathLike, *, skeleton=None, surface: tuple | None = None,
               blocks=None, mesh=None, values: np.ndarray | None = None,
               size: tuple[int, int] = (1600, 1200)) -> dict[str, Path]:
    """Write skeleton.png, blocks.png, mesh.png, cut.png into out_dir (whichever inputs are given),
    all with one camera. Returns {name: path}."""
    _pv()
    out = Path(out_dir)
    groups = []
    if mesh is not None:
        groups.append(np.asarray(mesh.points))
    if surface is not None:
        groups.append(np.asarray(surface[0]))
    if blocks is not None:
        groups.append(np.asarray(blocks.vertices))
    if skeleton is not None:
        rmed = float(np.median(skeleton.radii))
        groups += [np.asarray(skeleton.points) + rmed, np.asarray(skeleton.points) - rmed]
    if not groups:
        return {}
    cam = view_for(np.vstack([g.reshape(-1, 3) for g in groups]), size)
    written: dict[str, Path] = {}
    if skeleton is not None:
        written["skeleton"] = render_skeleton(skeleton, out / "skeleton.png", surface, size=size, camera=cam)
    if blocks is not None:
        written["blocks"] = render_blocks(blocks, out / "blocks.png", size=size, camera=cam)
    if mesh is not None:
        written["mesh"] = render_mesh(mesh, out / "mesh.png", values, size=size, camera=cam)
        written["cut"] = render_cut(mesh, out / "cut.png", values, size=size, camera=cam)
    return written

"""Hand-built block structures (and a tiny cylinder surface) for mesh-generation tests and benchmarks."""
from __future__ import annotations

import itertools

import numpy as np

from vesselhex.blocks.structure import FACE_CAP0, FACE_INTERIOR, FACE_WALL, BlockStructure
from vesselhex.implicit.base import Projection

_CORNERS = np.array(
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]
)
_FACE_AXIS_SIDE = [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]


def cube_blocks(n: int, warp: float = 0.0) -> BlockStructure:
    """n x n x n unit blocks filling [0, n]^3, no wall: the six sides are caps 'xmin', 'xmax', ...

    warp > 0 moves the vertices by a smooth map that keeps the six sides planar.
    """
    g = np.arange(n + 1, dtype=float)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    if warp:
        u = v / n
        d = np.stack([
            np.sin(np.pi * u[:, 0]) * np.cos(np.pi * u[:, 1]) * np.cos(np.pi * u[:, 2]),
            np.sin(np.pi * u[:, 1]) * np.cos(np.pi * u[:, 2]) * np.cos(np.pi * u[:, 0] * 2),
            np.sin(np.pi * u[:, 2]) * np.cos(np.pi * u[:, 0]) * np.sin(np.pi * u[:, 1] * 2),
        ], axis=1)
        v = v + warp * d
    vid = lambda i, j, k: (i * (n + 1) + j) * (n + 1) + k  # noqa: E731
    I, J, K = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"))
    hexes = np.stack([vid(I + c[0], J + c[1], K + c[2]) for c in _CORNERS], axis=1)
    tags = np.zeros((hexes.shape[0], 6), dtype=np.int32)
    pos = np.stack([I, J, K], axis=1)
    for f, (ax, side) in enumerate(_FACE_AXIS_SIDE):
        on = pos[:, ax] == (0 if side == 0 else n - 1)
        tags[on, f] = FACE_CAP0 + 2 * ax + side
    normals = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], float)
    centres = (normals > 0) * n + 0.5 * n * (normals == 0)
    return BlockStructure(
        vertices=v,
        hexes=hexes.astype(np.int64),
        face_tags=tags,
        vertex_scale=np.ones(v.shape[0]),
        block_branch=np.zeros(hexes.shape[0], dtype=np.int32),
        cap_centre=centres.astype(float),
        cap_normal=normals,
        cap_radius=np.full(6, n / 2.0),
        cap_names=["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"],
    )


def cylinder_blocks(
    radius: float, length: float, n_sections: int, inner: float = 0.5, tilt: float = 0.0
) -> BlockStructure:
    """O-grid cylinder along z: per slab an inner square (half-width inner*radius) and 4 ring blocks.

    Wall vertices on the circle; caps z=0 ('inlet', tag FACE_CAP0, normal -z) and z=length
    ('outlet_1', tag FACE_CAP0+1, normal +z). 5 * n_sections blocks, 8 * (n_sections + 1) vertices.
    tilt != 0 puts the outlet cap in the plane z = length + tilt * x (sections scaled along z).
    """
    ang = np.pi / 4 + np.pi / 2 * np.arange(4)
    h = inner * radius
    sq = np.stack([h * np.sign(np.cos(ang)), h * np.sign(np.sin(ang))], axis=1)
    wall = radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    sec = np.concatenate([sq, wall])  # (8, 2): 0-3 square, 4-7 wall, counter-clockwise
    z = np.linspace(0.0, length, n_sections + 1)
    v = np.concatenate([np.column_stack([sec, np.full(8, zk)]) for zk in z])
    v[:, 2] += tilt * v[:, 0] * v[:, 2] / length
    hexes, tags = [], []
    for k in range(n_sections):
        b, t = 8 * k, 8 * (k + 1)
        bot_tag = FACE_CAP0 if k == 0 else FACE_INTERIOR
        top_tag = FACE_CAP0 + 1 if k == n_sections - 1 else FACE_INTERIOR
        hexes.append([b + 0, b + 1, b + 2, b + 3, t + 0, t + 1, t + 2, t + 3])
        tags.append([0, 0, 0, 0, bot_tag, top_tag])
        for i in range(4):
            j = (i + 1) % 4
            hexes.append([b + i, b + 4 + i, b + 4 + j, b + j, t + i, t + 4 + i, t + 4 + j, t + j])
            tags.append([FACE_INTERIOR, FACE_WALL, 0, 0, bot_tag, top_tag])
    nb = len(hexes)
    return BlockStructure(
        vertices=v,
        hexes=np.array(hexes, dtype=np.int64),
        face_tags=np.array(tags, dtype=np.int32),
        vertex_scale=np.full(v.shape[0], float(radius)),
        block_branch=np.zeros(nb, dtype=np.int32),
        cap_centre=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, length]]),
        cap_normal=np.array([[0.0, 0.0, -1.0], [-tilt, 0.0, 1.0]]) / np.array([[1.0], [np.hypot(1, tilt)]]),
        cap_radius=np.array([radius, radius], dtype=float),
        cap_names=["inlet", "outlet_1"],
    )


def _rotations() -> list[np.ndarray]:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            r = np.zeros((3, 3), dtype=int)
            r[np.arange(3), perm] = signs
            if round(np.linalg.det(r)) == 1:
                out.append(r)
    return out


def shuffle_blocks(blocks: BlockStructure, seed: int = 0) -> BlockStructure:
    """Same geometry, scrambled numbering: random vertex ids, block order and a random
    orientation-preserving rotation of every block's local frame (exercises all face transforms)."""
    rng = np.random.default_rng(seed)
    nv = blocks.vertices.shape[0]
    nb = blocks.n_blocks
    perm = rng.permutation(nv)  # new id of old vertex
    verts = np.empty_like(blocks.vertices)
    verts[perm] = blocks.vertices
    scale = np.empty_like(blocks.vertex_scale)
    scale[perm] = blocks.vertex_scale
    hexes = perm[blocks.hexes]
    tags = np.asarray(blocks.face_tags).copy()
    rots = _rotations()
    code = {tuple(c): i for i, c in enumerate(_CORNERS)}
    face_code = {fs: f for f, fs in enumerate(_FACE_AXIS_SIDE)}
    new_hexes = np.empty_like(hexes)
    new_tags = np.empty_like(tags)
    for b in range(nb):  # test helper: a Python loop is fine here
        r = rots[rng.integers(len(rots))]
        for c in range(8):
            nc = np.rint(r @ (_CORNERS[c] - 0.5) + 0.5).astype(int)
            new_hexes[b, code[tuple(nc)]] = hexes[b, c]
        for f, (ax, side) in enumerate(_FACE_AXIS_SIDE):
            centre = np.full(3, 0.5)
            centre[ax] = side
            nc = r @ (centre - 0.5) + 0.5
            nax = int(np.argmax(np.abs(nc - 0.5)))
            new_tags[b, face_code[(nax, int(round(nc[nax])))]] = tags[b, f]
    order = rng.permutation(nb)
    return BlockStructure(
        vertices=verts,
        hexes=new_hexes[order],
        face_tags=new_tags[order],
        vertex_scale=scale,
        block_branch=np.asarray(blocks.block_branch)[order],
        cap_centre=blocks.cap_centre,
        cap_normal=blocks.cap_normal,
        cap_radius=blocks.cap_radius,
        cap_names=list(blocks.cap_names),
    )


class CylinderSurface:
    """Minimal infinite cylinder (value = distance to the axis - radius), for tests only."""

    def __init__(self, axis_point, axis_dir, radius: float) -> None:
        self.c = np.asarray(axis_point, dtype=float)
        d = np.asarray(axis_dir, dtype=float)
        self.d = d / np.linalg.norm(d)
        self.radius = float(radius)

    def _radial(self, x: np.ndarray) -> np.ndarray:
        y = x - self.c
        return y - (y @ self.d)[:, None] * self.d

    def value(self, x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self._radial(x), axis=1) - self.radius

    def gradient(self, x: np.ndarray) -> np.ndarray:
        r = self._radial(x)
        return r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-300)

    def project(self, x, scale=None, plane_normal=None, tol=1e-9) -> Projection:
        x = np.array(x, dtype=float)
        scale = np.ones(x.shape[0]) if scale is None else np.asarray(scale, dtype=float)
        for _ in range(50):
            f = self.value(x)
            if np.all(np.abs(f) <= tol * scale):
                break
            g = self.gradient(x)
            if plane_normal is not None:
                g = g - np.sum(g * plane_normal, axis=1, keepdims=True) * plane_normal
            x = x - (f / np.maximum(np.sum(g * g, axis=1), 1e-300))[:, None] * g
        res = np.abs(self.value(x))
        return Projection(points=x, converged=res <= tol * scale, residual=res)


def cylinder_surface(radius: float):
    """vesselhex.implicit.analytic.Cylinder along z if that module exists, else CylinderSurface."""
    try:
        from vesselhex.implicit.analytic import Cylinder  # type: ignore[import-not-found]

        return Cylinder(np.zeros(3), np.array([0.0, 0.0, 1.0]), radius)
    except ImportError:
        return CylinderSurface(np.zeros(3), np.array([0.0, 0.0, 1.0]), radius)


def assert_valid_conforming(blocks: BlockStructure, n_caps: int, label: str = "") -> None:
    """The block-structure checks of ../shared/BLOCKS.md: positive corner Jacobians, every interior
    face shared by exactly two blocks and every tagged face by one, wall + caps a closed surface
    (Euler characteristic 2), and n_caps caps."""
    from vesselhex.blocks import checks

    V, H = blocks.vertices, blocks.hexes
    cj = checks.corner_jacobians(V, H)
    assert cj.min() > 0, f"{label}: {int((cj <= 0).any(axis=1).sum())} blocks with corner Jacobian <= 0 (min {cj.min():.3g})"
    _, inv, counts = np.unique(checks.face_keys(H), axis=0, return_inverse=True, return_counts=True)
    per_face = counts[inv.reshape(-1)].reshape(-1, 6)
    assert counts.max() <= 2, f"{label}: a block face is shared by {counts.max()} blocks"
    interior = blocks.face_tags == FACE_INTERIOR
    assert np.all(per_face[interior] == 2), f"{label}: {int((per_face[interior] != 2).sum())} interior faces not shared by two blocks"
    assert np.all(per_face[~interior] == 1), f"{label}: tagged boundary faces used twice"
    assert checks.boundary_euler(H, blocks.face_tags) == 2, f"{label}: wall + caps not a closed surface"
    assert len(blocks.cap_names) == n_caps, f"{label}: {len(blocks.cap_names)} caps, expected {n_caps}"

"""The O-grid cross-section template (k = 2) and its half-section.

Full section: 17 nodes, 12 quads. Nodes 0..8 are the inner 3x3 grid, node id
3*(gy+1) + (gx+1) for grid coordinates gx, gy in {-1, 0, 1} along the section frame (e1, e2);
nodes 9..16 are on the wall at angles m*45 deg (m = 0..7) from e1 towards e2. An inner node with
grid coordinates g != (0, 0) sits on the ray of the wall node with the same direction, at the
fraction F_MID (mid-edge nodes) or F_CORNER (corner nodes) of the way from the centre to the wall.
The two "diameters" are the lines gy = 0 and gx = 0; each splits the section into halves of 6 quads.

Half section: 11 nodes D0..D4 (the diameter, x = -1..1), T0..T2 (inner row y = 1) and W1..W3 (wall
at 45, 90, 135 deg), in half-grid coordinates (x along the diameter, y >= 0 into the half).
"""
from __future__ import annotations

import numpy as np

# Radial fractions of the inner nodes (optimised for the 2-D scaled Jacobian of the refined
# O-grid in a circle: min 0.86, median 0.99 at 8 elements per block edge).
F_MID = 0.58
F_CORNER = 0.65

N_SECTION = 17
N_WALL = 8


def inner_id(gx: int, gy: int) -> int:
    return 3 * (gy + 1) + (gx + 1)


def wall_id(gx: int, gy: int) -> int:
    m = int(round(np.degrees(np.arctan2(gy, gx)) / 45.0)) % 8
    return 9 + m


WALL_ANGLES = np.arange(8) * (np.pi / 4)
WALL_GRID = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]])

# For each inner node != centre: (wall node it follows, radial fraction).
INNER_RAY = np.zeros((9, 2))
for _m, (_gx, _gy) in enumerate(WALL_GRID):
    INNER_RAY[inner_id(_gx, _gy)] = (9 + _m, F_CORNER if (_gx and _gy) else F_MID)


def _section_quads() -> np.ndarray:
    quads = []
    for gy in (-1, 0):
        for gx in (-1, 0):
            quads.append([inner_id(gx, gy), inner_id(gx + 1, gy), inner_id(gx + 1, gy + 1), inner_id(gx, gy + 1)])
    for m in range(8):
        a, b = WALL_GRID[m], WALL_GRID[(m + 1) % 8]
        quads.append([inner_id(*a), 9 + m, 9 + (m + 1) % 8, inner_id(*b)])
    return np.array(quads, dtype=np.int64)


SECTION_QUADS = _section_quads()  # (12, 4), counter-clockwise seen along +e1 x e2

# Half section node kinds: (is_wall, x, y)
HALF_NODES = [
    (True, -1, 0), (False, -1, 0), (False, 0, 0), (False, 1, 0), (True, 1, 0),   # D0..D4
    (False, -1, 1), (False, 0, 1), (False, 1, 1),                                 # T0..T2
    (True, 1, 1), (True, 0, 1), (True, -1, 1),                                    # W1..W3
]
D0, D1, D2, D3, D4, T0, T1, T2, W1, W2, W3 = range(11)
HALF_QUADS = np.array(
    [[D1, D2, T1, T0], [D2, D3, T2, T1], [D3, D4, W1, T2], [T2, W1, W2, T1], [T1, W2, W3, T0], [T0, W3, D0, D1]],
    dtype=np.int64,
)
HALF_DIAMETER = np.array([D0, D1, D2, D3, D4])


def half_ids(gx_axis: np.ndarray, gy_axis: np.ndarray) -> np.ndarray:
    """Section node ids (11,) of the half whose x axis is the grid vector gx_axis and whose
    y axis (into the half) is gy_axis (both unit grid vectors, perpendicular)."""
    out = np.empty(11, dtype=np.int64)
    for k, (is_wall, x, y) in enumerate(HALF_NODES):
        g = x * np.asarray(gx_axis) + y * np.asarray(gy_axis)
        out[k] = wall_id(int(g[0]), int(g[1])) if is_wall else inner_id(int(g[0]), int(g[1]))
    return out

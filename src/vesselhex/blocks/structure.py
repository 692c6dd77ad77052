"""The block structure: the coarse hexahedral decomposition that mesh generation fills.

Corner order of a block (the usual linear-hex convention of VTK and gmsh), in block-local
coordinates (xi, eta, zeta) in [0, 1]^3:
    0 (0,0,0)  1 (1,0,0)  2 (1,1,0)  3 (0,1,0)  4 (0,0,1)  5 (1,0,1)  6 (1,1,1)  7 (0,1,1)
Local faces, in this order: xi=0, xi=1, eta=0, eta=1, zeta=0, zeta=1 (HEX_FACES gives their
corners, listed so that consecutive corners follow the face's (a, b) tensor axes:
corner (a,b) = (0,0), (1,0), (1,1), (0,1)).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FACE_INTERIOR = 0
FACE_WALL = 1
FACE_CAP0 = 2  # cap of terminal k has tag FACE_CAP0 + k

# Corners of each local face, ordered (a,b) = (0,0), (1,0), (1,1), (0,1) where a, b are the two
# block axes spanning the face in increasing axis order (xi before eta before zeta).
HEX_FACES = np.array(
    [
        [0, 3, 7, 4],  # xi = 0   : axes (eta, zeta)
        [1, 2, 6, 5],  # xi = 1   : axes (eta, zeta)
        [0, 1, 5, 4],  # eta = 0  : axes (xi, zeta)
        [3, 2, 6, 7],  # eta = 1  : axes (xi, zeta)
        [0, 1, 2, 3],  # zeta = 0 : axes (xi, eta)
        [4, 5, 6, 7],  # zeta = 1 : axes (xi, eta)
    ],
    dtype=np.int64,
)

# The 12 block edges as corner pairs, each running in the + direction of its axis.
HEX_EDGES = np.array(
    [[0, 1], [3, 2], [4, 5], [7, 6],  # along xi
     [0, 3], [1, 2], [4, 7], [5, 6],  # along eta
     [0, 4], [1, 5], [3, 7], [2, 6]],  # along zeta
    dtype=np.int64,
)


@dataclass
class BlockStructure:
    """Coarse hexahedral blocks.

    vertices:     (nv, 3) float64 block corners; wall vertices lie on the implicit surface.
    hexes:        (nb, 8) int64 corner vertex ids (order above), positive Jacobian at every corner.
    face_tags:    (nb, 6) int32 per local face: FACE_INTERIOR, FACE_WALL or FACE_CAP0 + k.
    vertex_scale: (nv,) float64 local vessel radius at each vertex (for relative tolerances).
    block_branch: (nb,) int32 branch id of each block (for colouring / reporting); -1 junction.
    cap_centre, cap_normal: (nc, 3) terminal cap planes (normal pointing out of the vessel).
    cap_radius:   (nc,)
    cap_names:    nc names ("inlet", "outlet_1", ...).
    junction_centres: (nj, 3) centre of each junction j, whose blocks have block_branch -(j + 1).
    push_out:     the BlockOptions.push_out it was built with (with build_blocks' own, for folds).
    """

    vertices: np.ndarray
    hexes: np.ndarray
    face_tags: np.ndarray
    vertex_scale: np.ndarray
    block_branch: np.ndarray
    cap_centre: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cap_normal: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cap_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cap_names: list = field(default_factory=list)
    junction_centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    push_out: tuple = ()

    @property
    def n_blocks(self) -> int:
        return int(self.hexes.shape[0])

    def tag_names(self) -> dict[int, str]:
        names = {FACE_WALL: "wall"}
        for k, name in enumerate(self.cap_names):
            names[FACE_CAP0 + k] = name
        return names

"""The central mesh type: a Lagrange hexahedral mesh of order p with tagged boundary quads.

Node order inside a cell is *tensor-lexicographic*: local node (i, j, k), 0 <= i, j, k <= p,
is column i + (p+1) j + (p+1)^2 k, with i along xi, j along eta, k along zeta and equispaced
reference positions (i/p, j/p, k/p) in [0, 1]^3. Writers permute to gmsh / VTK orders.
Boundary quads use the same convention in 2-D (a fastest), oriented so that da x db points
out of the volume.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class HexMesh:
    """points: (N, 3) float64; cells: (ne, (p+1)^3) int32/int64 tensor-ordered;
    cell_block: (ne,) int32 block id; bfaces: (nf, (p+1)^2) tensor-ordered boundary quads;
    bface_tag: (nf,) int32 (1 = wall, 2 + k = cap k); tag_names: {tag: name} for boundary tags;
    cell_region: (ne,) int32 volume region of each cell (0 unless several lumina share a file);
    region_names: {region: physical name of that volume}."""

    points: np.ndarray
    cells: np.ndarray
    order: int
    cell_block: np.ndarray
    bfaces: np.ndarray
    bface_tag: np.ndarray
    tag_names: dict = field(default_factory=dict)
    cell_region: np.ndarray | None = None
    region_names: dict = field(default_factory=lambda: {0: "volume"})

    def regions(self) -> np.ndarray:
        """(ne,) int32 region of each cell (zeros when cell_region is None)."""
        if self.cell_region is None:
            return np.zeros(self.n_cells, dtype=np.int32)
        return self.cell_region

    @property
    def n_cells(self) -> int:
        return int(self.cells.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

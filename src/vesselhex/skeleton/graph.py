"""The skeleton graph: points (n, 3), radii (n,), edges (m, 2) — plain arrays."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Skeleton:
    """A vessel centreline graph.

    points: (n, 3) float64 coordinates (input units, e.g. mm).
    radii:  (n,)   float64 vessel radius at each point (same units), > 0.
    edges:  (m, 2) int64 point indices (0-based) of each segment.
    names:  optional per-terminal names {point index: "inlet" | "outlet_1" | ...}.
    """

    points: np.ndarray
    radii: np.ndarray
    edges: np.ndarray
    names: dict = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    def degree(self) -> np.ndarray:
        """(n,) number of segments at each point."""
        return np.bincount(self.edges.ravel(), minlength=self.n_points)

    def neighbours(self) -> list[np.ndarray]:
        """Adjacency lists: neighbours()[i] = array of point indices joined to i."""
        order = np.argsort(np.concatenate([self.edges[:, 0], self.edges[:, 1]]), kind="stable")
        other = np.concatenate([self.edges[:, 1], self.edges[:, 0]])[order]
        counts = self.degree()
        return np.split(other, np.cumsum(counts)[:-1])

    def terminals(self) -> np.ndarray:
        return np.flatnonzero(self.degree() == 1)

    def junctions(self) -> np.ndarray:
        return np.flatnonzero(self.degree() >= 3)

"""The implicit-surface protocol every surface representation implements.

Convention: value(x) < 0 inside the vessel, 0 on the wall, > 0 outside.
|value| / |gradient| estimates the distance to the wall near it (exact for an SDF).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


ON_SURFACE = 1e-6  # local radii: a projected point this close to the surface is on it, whether or
# not its iteration met the (much smaller) tolerance: alternating projections into a plane crawl
# where the wall runs nearly in that plane (a sliver at a cap's rim)


@dataclass
class Projection:
    """Result of projecting points onto the surface.

    points:    (n, 3) projected points.
    converged: (n,) bool, False where the iteration did not reach the tolerance.
    residual:  (n,) estimated distance to the surface after projection (length units).
    """

    points: np.ndarray
    converged: np.ndarray
    residual: np.ndarray

    def placed(self, scale: np.ndarray) -> np.ndarray:
        """(n,) converged, or within ON_SURFACE x scale (n,) of the surface, and finite."""
        ok = np.asarray(self.converged, dtype=bool) | (np.asarray(self.residual) <= ON_SURFACE * np.asarray(scale))
        return ok & np.all(np.isfinite(np.asarray(self.points)), axis=1)


@runtime_checkable
class ImplicitSurface(Protocol):
    def value(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed value, negative inside."""
        ...

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3) gradient of value."""
        ...

    def project(
        self,
        x: np.ndarray,
        scale: np.ndarray | None = None,
        plane_normal: np.ndarray | None = None,
        tol: float = 1e-9,
    ) -> Projection:
        """Project points (n, 3) onto the surface.

        scale: (n,) local length scale (vessel radius) for relative tolerances and step limits.
        plane_normal: optional (n, 3) unit normals; if given, each point moves only within the plane
            through its start point with that normal (for nodes on planar caps' rims).
        tol: converge when the distance estimate <= tol * scale.
        """
        ...

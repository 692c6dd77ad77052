"""Synthetic triangulated vessel surfaces, as a segmentation would give them: the convolution
surface of a skeleton extracted by marching cubes (libigl), each terminal end cut open by a plane
(or left closed and rounded). For testing the surface path on many more vessels than the shared
data: any skeleton (skeleton.synthetic's bifurcations and random trees) becomes an STL.
"""
from __future__ import annotations

import numpy as np

from vesselhex.skeleton.graph import Skeleton
from vesselhex.surface import clean

MAX_GRID = 40_000_000  # grid points; the spacing grows beyond it


def tube_surface(skeleton: Skeleton, spacing: float = 0.15, cut: float | None = 1.0,
                 level: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(V (n, 3), F (m, 3)) of the skeleton's convolution surface by marching cubes on a grid of
    spacing x (smallest skeleton radius); with `cut`, each terminal end is cut open by the plane
    normal to its last segment, cut x its radius inside the terminal point (an open rim, exactly
    planar); cut=None keeps the closed, rounded ends. Triangles are outward oriented."""
    import igl

    from vesselhex.implicit.convolution import ConvolutionSurface
    from vesselhex.pipeline import DEFAULT_LEVEL
    from vesselhex.surface.caps import _plane_split

    cs = ConvolutionSurface(skeleton, level=DEFAULT_LEVEL if level is None else level)
    pad = 2.0 * float(skeleton.radii.max())
    lo, hi = skeleton.points.min(0) - pad, skeleton.points.max(0) + pad
    h = spacing * float(skeleton.radii.min())
    n = np.ceil((hi - lo) / h).astype(int) + 1
    if np.prod(n.astype(float)) > MAX_GRID:
        h *= (np.prod(n.astype(float)) / MAX_GRID) ** (1 / 3)
        n = np.ceil((hi - lo) / h).astype(int) + 1
    z, y, x = np.meshgrid(*(lo[i] + h * np.arange(n[i]) for i in (2, 1, 0)), indexing="ij")
    GV = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    V, F, _ = igl.marching_cubes(cs.value(GV), GV, int(n[0]), int(n[1]), int(n[2]), 0.0)
    if cut is not None:
        nbrs = skeleton.neighbours()
        for t in skeleton.terminals():
            u = skeleton.points[t] - skeleton.points[nbrs[t][0]]
            u /= np.linalg.norm(u)
            r = float(skeleton.radii[t])
            p0 = skeleton.points[t] - cut * r * u
            near = np.linalg.norm(V - skeleton.points[t], axis=1) < 3 * r + 4 * h
            region = np.zeros(len(V), dtype=bool)
            region[np.unique(F[(near & ((V - p0) @ u > 0))[F].any(axis=1)])] = True
            V, F = _plane_split(V, F, region, p0, -u, h)
    V, F = clean.remove_unreferenced(V, F)
    return V, clean.orient_outward(V, F)

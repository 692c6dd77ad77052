"""Vessel skeletons: a graph of centreline points with radii."""
from vesselhex.skeleton.graph import Skeleton

__all__ = ["Skeleton"]

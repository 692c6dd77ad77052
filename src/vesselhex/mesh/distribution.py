"""1-D node distributions along block edges.

A block edge carries n_edge = n_el * p + 1 nodes at parameters 0 = t_0 < ... < t_{n_edge-1} = 1.
Element boundaries come from a *breakpoint function* (n_el -> (n_el + 1,) increasing values from 0
to 1); the p + 1 nodes of each element are equispaced between its two breakpoints, so every element
is a proper equispaced Lagrange element whatever the grading.

Which distribution an edge gets is a per-edge choice (`EdgeDistributions`): grading towards the wall
makes sense on radial edges only. Parameters of an edge are always stored in its canonical direction
(from the smaller to the larger vertex id), see `vesselhex.mesh.topology`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from vesselhex.errors import OptionError

BreakpointFn = Callable[[int], np.ndarray]


def uniform_breakpoints(n_el: int) -> np.ndarray:
    """(n_el + 1,) equispaced element boundaries in [0, 1]."""
    return np.linspace(0.0, 1.0, n_el + 1)


def geometric_breakpoints(ratio: float) -> BreakpointFn:
    """Breakpoint function whose element lengths grow by `ratio` from t = 0 to t = 1.

    ratio < 1 refines towards t = 1 (e.g. an edge that runs from the centre to the wall).
    """
    if not np.isfinite(ratio) or ratio <= 0.0:
        raise OptionError(f"grading ratio must be a positive number, got {ratio}")

    def breakpoints(n_el: int) -> np.ndarray:
        h = ratio ** np.arange(n_el, dtype=float)
        c = np.concatenate([[0.0], np.cumsum(h)])
        return c / c[-1]

    return breakpoints


def check_breakpoints(b: np.ndarray, n_el: int) -> np.ndarray:
    """Validate a breakpoint vector: shape (n_el+1,), b[0] = 0, b[-1] = 1, strictly increasing."""
    b = np.asarray(b, dtype=float)
    if b.shape != (n_el + 1,):
        raise OptionError(f"breakpoint function returned shape {b.shape}, expected ({n_el + 1},)")
    if abs(b[0]) > 1e-14 or abs(b[-1] - 1.0) > 1e-14 or np.any(np.diff(b) <= 0.0):
        raise OptionError("breakpoints must increase strictly from 0 to 1")
    b = b.copy()
    b[0], b[-1] = 0.0, 1.0
    return b


def node_parameters(n_el: int, order: int, breakpoints: BreakpointFn = uniform_breakpoints) -> np.ndarray:
    """(n_el * order + 1,) node parameters in [0, 1]: `order` equispaced sub-steps per element."""
    if n_el < 1 or order < 1:
        raise OptionError(f"n_el and order must be >= 1, got n_el={n_el}, order={order}")
    b = check_breakpoints(breakpoints(n_el), n_el)
    frac = np.arange(order, dtype=float) / order  # (p,)
    t = (b[:-1, None] + (b[1:] - b[:-1])[:, None] * frac[None, :]).ravel()
    return np.concatenate([t, [1.0]])


@dataclass(frozen=True)
class Distribution:
    """A node distribution: callable (n_el, order) -> (n_el*order + 1,) parameters in [0, 1]."""

    breakpoints: BreakpointFn = uniform_breakpoints

    def __call__(self, n_el: int, order: int) -> np.ndarray:
        return node_parameters(n_el, order, self.breakpoints)


UNIFORM = Distribution()

# select(topology, blocks) -> (ids (ne,) int index into `distributions`, reverse (ne,) bool).
# reverse[e] means: the distribution runs from the edge's larger vertex id to its smaller one.
EdgeSelector = Callable[[Any, Any], "tuple[np.ndarray, np.ndarray]"]


def _all_uniform(topology: Any, blocks: Any) -> tuple[np.ndarray, np.ndarray]:
    ne = topology.n_edges
    return np.zeros(ne, dtype=np.int64), np.zeros(ne, dtype=bool)


@dataclass(frozen=True)
class EdgeDistributions:
    """Per-edge distribution choice: edge e uses distributions[ids[e]], possibly reversed."""

    distributions: Sequence[Distribution] = field(default_factory=lambda: (UNIFORM,))
    select: EdgeSelector = _all_uniform


def edge_parameters(
    spec: Distribution | EdgeDistributions | None,
    topology: Any,
    blocks: Any,
    n_el: int,
    order: int,
) -> np.ndarray:
    """(ne, n_edge) node parameters of every global edge, in its canonical direction.

    spec: None (uniform everywhere), one Distribution for every edge, or an EdgeDistributions.
    """
    ne = topology.n_edges
    n_edge = n_el * order + 1
    if spec is None:
        spec = UNIFORM
    if isinstance(spec, Distribution) or (callable(spec) and not isinstance(spec, EdgeDistributions)):
        t = np.asarray(spec(n_el, order), dtype=float)
        _check_params(t, n_edge)
        return np.broadcast_to(t, (ne, n_edge)).copy()
    if not isinstance(spec, EdgeDistributions):
        raise OptionError(f"unsupported distribution {spec!r}")
    table = np.stack([np.asarray(d(n_el, order), dtype=float) for d in spec.distributions])
    for t in table:
        _check_params(t, n_edge)
    ids, reverse = spec.select(topology, blocks)
    ids = np.asarray(ids, dtype=np.int64)
    reverse = np.asarray(reverse, dtype=bool)
    if ids.shape != (ne,) or reverse.shape != (ne,):
        raise OptionError("edge distribution selector must return (n_edges,) ids and reverse flags")
    if ne and (ids.min() < 0 or ids.max() >= len(table)):
        raise OptionError("edge distribution selector returned an unknown distribution id")
    params = table[ids]
    params[reverse] = 1.0 - params[reverse, ::-1]
    return params


def _check_params(t: np.ndarray, n_edge: int) -> None:
    if t.shape != (n_edge,) or t[0] != 0.0 or t[-1] != 1.0 or np.any(np.diff(t) <= 0.0):
        raise OptionError(f"a distribution must give {n_edge} increasing parameters from 0 to 1")

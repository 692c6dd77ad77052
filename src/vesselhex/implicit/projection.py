"""Surface-agnostic projection onto an implicit surface and ray/surface intersection.

Works with any object that has ``value(x)`` and ``gradient(x)`` ((n, 3) -> (n,) and (n, 3));
an optional ``value_and_gradient(x)`` is used when present (one pass instead of two), and an
optional ``local_radius(x)`` supplies the default length scale.
"""
from __future__ import annotations

import numpy as np

from vesselhex.errors import OptionError
from vesselhex.implicit.base import Projection

_CHUNK = 1 << 16  # rays per chunk in ray_to_surface (bounds the sample array to ~ n_samples * 1.5 MB)


def _value_and_gradient(surface, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vg = getattr(surface, "value_and_gradient", None)
    if vg is not None:
        return vg(x)
    return surface.value(x), surface.gradient(x)


def _as_points(x: np.ndarray, name: str = "x") -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise OptionError(f"{name} must have shape (n, 3), got {x.shape}")
    return x


def default_scale(surface, x: np.ndarray, scale) -> np.ndarray:
    """(n,) length scale: the given one (scalar or (n,)), else surface.local_radius(x), else 1."""
    n = x.shape[0]
    if scale is None:
        lr = getattr(surface, "local_radius", None)
        scale = lr(x) if callable(lr) else 1.0
    scale = np.broadcast_to(np.asarray(scale, dtype=np.float64), (n,)).copy()
    if np.any(~(scale > 0)):
        raise OptionError("projection scale must be positive")
    return scale


def newton_project(
    surface,
    x: np.ndarray,
    scale: np.ndarray | float | None = None,
    plane_normal: np.ndarray | None = None,
    tol: float = 1e-9,
    max_iter: int = 50,
    max_step: float = 0.5,
) -> Projection:
    """Project points onto {value = 0} by damped Newton steps x <- x - v g / |g|^2.

    x: (n, 3) start points. scale: (n,) or scalar length scale (default: surface.local_radius(x)
    if the surface has it, else 1); steps are limited to max_step * scale and a point converges
    when |v| / |g| <= tol * scale. plane_normal: (n, 3) or (3,) normals; the point then moves only
    in the plane through its start point with that normal (the gradient's in-plane component is
    used). Each step is halved (up to 6 times) while it does not decrease |v|.
    Points whose (in-plane) gradient vanishes or is not finite — e.g. far outside a compactly
    supported field — stop at once with converged=False; so do points still off after max_iter.
    Returns Projection(points (n, 3), converged (n,), residual (n,) = |v|/|g| at the last iterate,
    inf where the gradient vanished). Only still-active points are evaluated at each iteration.
    """
    x = _as_points(x).copy()
    n = x.shape[0]
    sc = default_scale(surface, x, scale)
    nrm = None
    if plane_normal is not None:
        nrm = np.broadcast_to(np.asarray(plane_normal, dtype=np.float64), (n, 3))
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        if np.any(~(ln > 0)):
            raise OptionError("plane_normal must be non-zero")
        nrm = nrm / ln
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.inf)
    if n == 0:
        return Projection(x, converged, residual)

    idx = np.arange(n)
    v, g = _value_and_gradient(surface, x)
    for it in range(max_iter + 1):
        if nrm is not None:
            nn = nrm[idx]
            g = g - np.einsum("ij,ij->i", g, nn)[:, None] * nn
        gn = np.linalg.norm(g, axis=1)
        bad = ~(gn > 0) | ~np.isfinite(gn) | ~np.isfinite(v)
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = np.where(bad, np.inf, np.abs(v) / np.where(bad, 1.0, gn))
        residual[idx] = dist
        ok = dist <= tol * sc[idx]
        converged[idx[ok]] = True
        keep = ~ok & ~bad
        if it == max_iter or not keep.any():
            break
        idx, v, g, gn = idx[keep], v[keep], g[keep], gn[keep]
        step = (-v / gn**2)[:, None] * g
        slen = np.linalg.norm(step, axis=1)
        lim = max_step * sc[idx]
        step *= np.minimum(1.0, lim / np.maximum(slen, 1e-300))[:, None]

        # backtracking on |v|: accept the trial where |v| decreased; halve the rest
        x0 = x[idx]
        xt = x0 + step
        vt, gt = _value_and_gradient(surface, xt)
        pending = np.flatnonzero(~(np.abs(vt) < np.abs(v)))
        alpha = 1.0
        for _ in range(6):
            if pending.size == 0:
                break
            alpha *= 0.5
            xp = x0[pending] + alpha * step[pending]
            vp, gp = _value_and_gradient(surface, xp)
            better = np.abs(vp) < np.abs(v[pending])
            sel = pending[better]
            xt[sel], vt[sel], gt[sel] = xp[better], vp[better], gp[better]
            pending = pending[~better]
        # after the last halving the (possibly worse) full step stands: max_iter bounds the cost
        x[idx] = xt
        v, g = vt, gt
    return Projection(x, converged, residual)


def ray_to_surface(
    surface,
    origins: np.ndarray,
    dirs: np.ndarray,
    t_max: np.ndarray | float,
    n_samples: int = 32,
    rtol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """First crossing of value from < 0 to >= 0 along rays x(t) = origin + t * dir, t in [0, t_max].

    origins, dirs: (n, 3) (dirs need not be unit; t is in units of |dir|). t_max: (n,) or scalar.
    The value is sampled at n_samples + 1 equally spaced t, and the first sign change is refined
    by the Illinois (modified regula falsi) method to a bracket width <= rtol * t_max.
    Crossings narrower than the sample spacing can be missed.
    Returns t (n,) (nan where no crossing) and hit (n,) bool.
    """
    o = _as_points(origins, "origins")
    d = _as_points(dirs, "dirs")
    n = o.shape[0]
    if d.shape[0] != n:
        raise OptionError("origins and dirs must have the same length")
    if n_samples < 1:
        raise OptionError("n_samples must be >= 1")
    tm = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n,)).copy()
    t_out = np.full(n, np.nan)
    hit = np.zeros(n, dtype=bool)
    s = np.linspace(0.0, 1.0, n_samples + 1)
    for c0 in range(0, n, _CHUNK):
        c1 = min(n, c0 + _CHUNK)
        oc, dc, tc = o[c0:c1], d[c0:c1], tm[c0:c1]
        ts = tc[:, None] * s[None, :]  # (m, ns+1)
        pts = oc[:, None, :] + ts[..., None] * dc[:, None, :]
        vals = surface.value(pts.reshape(-1, 3)).reshape(ts.shape)
        cross = (vals[:, :-1] < 0) & (vals[:, 1:] >= 0)
        has = cross.any(axis=1)
        if not has.any():
            continue
        rows = np.flatnonzero(has)
        k = np.argmax(cross[rows], axis=1)
        lo, hi = ts[rows, k], ts[rows, k + 1]
        flo, fhi = vals[rows, k], vals[rows, k + 1]
        t = _illinois(surface, oc[rows], dc[rows], lo, hi, flo, fhi, rtol * tc[rows])
        t_out[c0 + rows] = t
        hit[c0 + rows] = True
    return t_out, hit


def _illinois(surface, o, d, lo, hi, flo, fhi, width_tol, max_iter: int = 100) -> np.ndarray:
    """Vectorised Illinois refinement of brackets flo < 0 <= fhi; returns the root estimate
    (linear interpolation of the true values on the final bracket)."""
    lo, hi, flo, fhi = lo.copy(), hi.copy(), flo.copy(), fhi.copy()
    vlo, vhi = flo.copy(), fhi.copy()  # true values (flo/fhi get halved by the Illinois rule)
    side = np.zeros(lo.shape, dtype=np.int8)  # which end moved last (-1 lo, +1 hi)
    result = np.where(fhi == 0, hi, np.nan)
    act = np.flatnonzero(fhi != 0)
    for _ in range(max_iter):
        if act.size == 0:
            break
        a, b, fa, fb = lo[act], hi[act], flo[act], fhi[act]
        t = b - fb * (b - a) / (fb - fa)
        t = np.where((t > a) & (t < b), t, 0.5 * (a + b))  # guard against rounding
        ft = surface.value(o[act] + t[:, None] * d[act])
        neg = ft < 0
        sd = side[act]
        # Illinois: halve the stale end's value when the same end moves twice in a row
        fhi[act] = np.where(neg & (sd == -1), fb * 0.5, fb)
        flo[act] = np.where(~neg & (sd == 1), fa * 0.5, fa)
        lo[act] = np.where(neg, t, a)
        hi[act] = np.where(neg, b, t)
        flo[act] = np.where(neg, ft, flo[act])
        fhi[act] = np.where(neg, fhi[act], ft)
        vlo[act] = np.where(neg, ft, vlo[act])
        vhi[act] = np.where(neg, vhi[act], ft)
        side[act] = np.where(neg, -1, 1)
        exact = ft == 0
        result[act[exact]] = t[exact]
        done = exact | (hi[act] - lo[act] <= width_tol[act])
        act = act[~done]
    rest = np.isnan(result)
    a, b, fa, fb = lo[rest], hi[rest], vlo[rest], vhi[rest]
    result[rest] = np.clip(b - fb * (b - a) / (fb - fa), a, b)
    return result


def directional_project(
    surface,
    x: np.ndarray,
    directions: np.ndarray,
    scale: np.ndarray | float | None = None,
    tol: float = 1e-9,
    max_iter: int = 30,
    max_step: float = 0.5,
) -> Projection:
    """Move each point along its own line x + t * direction onto {value = 0} (1-D Newton on t).

    Keeps the spacing of points laid out on a patch (projecting along the patch normal), where
    closest-point projection bunches them in concave or strongly curved regions.
    directions: (n, 3), need not be unit. Points whose line meets the surface at a grazing angle
    (|grad . dir| < 0.2 |grad|) or that do not converge fall back to newton_project.
    """
    x = _as_points(x).copy()
    n = x.shape[0]
    sc = default_scale(surface, x, scale)
    dirs = _as_points(directions, "directions")
    dirs = dirs / np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-300)
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.inf)
    active = np.arange(n)
    start = x.copy()
    for _ in range(max_iter):
        if active.size == 0:
            break
        v, g = _value_and_gradient(surface, x[active])
        gn = np.linalg.norm(g, axis=1)
        gd = np.einsum("ij,ij->i", g, dirs[active])
        dist = np.abs(v) / np.maximum(gn, 1e-300)
        done = np.isfinite(dist) & (dist <= tol * sc[active])
        converged[active[done]] = True
        residual[active[done]] = dist[done]
        grazing = ~(np.abs(gd) >= 0.2 * gn) | ~np.isfinite(gd)
        keep = ~done & ~grazing
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(keep, -v / np.where(keep, gd, 1.0), 0.0)
        lim = max_step * sc[active]
        step = np.clip(step, -lim, lim)
        x[active] += step[:, None] * dirs[active]
        active = active[keep]
    rest = np.flatnonzero(~converged)
    if rest.size:
        p = newton_project(surface, start[rest], sc[rest], tol=tol)
        x[rest] = p.points
        converged[rest] = p.converged
        residual[rest] = p.residual
    rest = np.flatnonzero(~converged)
    if rest.size:
        # last resort for points where the field gives no usable gradient (e.g. outside the
        # support of a convolution surface): the wall crossing on the line within 2 scales
        reach = 2.0 * sc[rest]
        t, hit = ray_to_surface(surface, start[rest] - reach[:, None] * dirs[rest], dirs[rest], 2.0 * reach)
        hit &= np.abs(t - reach) <= reach
        idx = rest[hit]
        x[idx] = start[idx] + (t[hit] - reach[hit])[:, None] * dirs[idx]
        converged[idx] = True
        residual[idx] = 0.0
    return Projection(x, converged, residual)

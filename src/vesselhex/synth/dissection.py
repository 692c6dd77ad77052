"""Deterministic synthetic dissected aortas: a true and a false lumen as two closed surfaces.

Geometry (all lengths in mm):
- Centreline: an ascending straight part (+z), a 180 degree arch of radius `arch_radius` in the
  x-z plane, a descending straight part (-z); plus an out-of-plane bump y = h sin^2(pi s / L).
  Cross-sections are placed in a rotation-minimising frame (r, b, T) (double reflection).
- True lumen: an ellipse centred on the centreline with semi-axes R sqrt(k), R / sqrt(k)
  (area pi R^2, aspect ratio k), its major axis rotated by alpha(s) in the (r, b) plane.
- False lumen: a crescent wrapped around the true lumen beyond a flap gap g: with E(theta) the
  ellipse and n(theta) its outward unit normal,
      q(tau) = E(theta(tau)) + (g + t (1 + sin tau) / 2) n(theta(tau)),
      theta(tau) = psi - h cos tau,   tau in [0, 2 pi)
  i.e. a band between the offset curves at distances g and g + t over theta in [psi - h, psi + h],
  with rounded tips. h is solved per station so that the crescent's polar angular span seen from
  the centreline point equals the requested span. The band is non-convex (it wraps the ellipse).
- k, span, t, alpha and psi vary smoothly along the centreline: random low-frequency cosine
  series (from `seed`) rescaled to exactly fill the requested ranges.
Both surfaces are swept tubes (n_stations rings of n_around points) closed by planar end caps,
watertight and outward oriented.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vesselhex.errors import OptionError
from vesselhex.io.atomic import atomic_open
from vesselhex.skeleton.graph import Skeleton


@dataclass(frozen=True)
class DissectionParams:
    """Parameters of a synthetic dissected aorta (lengths in mm, angles in degrees)."""

    ascending_length: float = 60.0
    arch_radius: float = 40.0
    descending_length: float = 150.0
    out_of_plane: float = 10.0  # height of the out-of-plane (y) bump of the centreline
    true_radius: float = 10.0  # equivalent radius of the true lumen (area = pi R^2)
    aspect_range: tuple[float, float] = (1.05, 4.0)  # true-lumen semi-axis ratio, min/max along the length
    span_range: tuple[float, float] = (120.0, 270.0)  # false-lumen angular span around the true lumen
    thickness_range: tuple[float, float] = (3.0, 10.0)  # false-lumen radial thickness
    flap_thickness: float = 1.0  # gap between the two lumina (the intimal flap)
    twist: float = 90.0  # range of the flap's rotation about the centreline along the length
    n_stations: int = 200
    n_around: int = 120  # points per cross-section (even)
    seed: int = 0

    def validate(self) -> None:
        def rng_ok(name: str, lo: float, hi: float, vmin: float, vmax: float) -> None:
            r = getattr(self, name)
            if len(r) != 2 or not (vmin <= r[0] <= r[1] <= vmax):
                raise OptionError(f"DissectionParams.{name} must be (lo, hi) with {lo} <= lo <= hi <= {hi}, got {r}")

        for name in ("ascending_length", "arch_radius", "descending_length", "true_radius", "flap_thickness"):
            if not getattr(self, name) > 0:
                raise OptionError(f"DissectionParams.{name} must be > 0, got {getattr(self, name)}")
        rng_ok("aspect_range", 1, "20", 1.0, 20.0)
        rng_ok("span_range", 10, 300, 10.0, 300.0)
        rng_ok("thickness_range", ">0", "inf", 1e-9, np.inf)
        if self.n_stations < 3:
            raise OptionError(f"DissectionParams.n_stations must be >= 3, got {self.n_stations}")
        if self.n_around < 8 or self.n_around % 2:
            raise OptionError(f"DissectionParams.n_around must be even and >= 8, got {self.n_around}")


@dataclass(frozen=True)
class Dissection:
    """A generated dissection.

    true_lumen, false_lumen: (V (nv, 3) float64, F (nf, 3) int32) closed outward-oriented surfaces.
    true_skeleton, false_skeleton: chains of n_stations points inside each lumen; radii are the
    equivalent radii sqrt(section area / pi); names {0: "inlet", n-1: "outlet"}.
    caps: {"true_lumen": [...], "false_lumen": [...]}, each a list of
    {"name", "centre" (3,), "normal" (3,) outward} for the planar end caps.
    stations: per-station arrays: centre (M, 3), tangent (M, 3), frame_r/frame_b (M, 3) (the
    section plane's directions), aspect (M,), span_deg (M,), thickness (M,), alpha (M,) rad
    (major-axis angle from frame_r), semi_axes (M, 2), true_area (M,), false_area (M,).
    """

    params: DissectionParams
    true_lumen: tuple[np.ndarray, np.ndarray]
    false_lumen: tuple[np.ndarray, np.ndarray]
    true_skeleton: Skeleton
    false_skeleton: Skeleton
    caps: dict
    stations: dict = field(default_factory=dict)


def _centreline(p: DissectionParams, M: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) points and (M, 3) unit tangents of the arch centreline."""
    La, Ra, Ld = p.ascending_length, p.arch_radius, p.descending_length
    Lp = La + np.pi * Ra + Ld
    s = np.linspace(0.0, Lp, M)
    phi = np.clip((s - La) / Ra, 0.0, np.pi)
    asc, desc = s <= La, s >= La + np.pi * Ra
    x = np.where(asc, -Ra, np.where(desc, Ra, -Ra * np.cos(phi)))
    z = np.where(asc, s, np.where(desc, La - (s - La - np.pi * Ra), La + Ra * np.sin(phi)))
    dx = np.where(asc | desc, 0.0, np.sin(phi))
    dz = np.where(asc, 1.0, np.where(desc, -1.0, np.cos(phi)))
    y = p.out_of_plane * np.sin(np.pi * s / Lp) ** 2
    dy = p.out_of_plane * np.pi / Lp * np.sin(2.0 * np.pi * s / Lp)
    P = np.stack([x, y, z], axis=1)
    T = np.stack([dx, dy, dz], axis=1)
    return P, T / np.linalg.norm(T, axis=1, keepdims=True)


def _rmf(P: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(M, 3) rotation-minimising normals r along the curve (double reflection, Wang et al. 2008)."""
    r = np.empty_like(P)
    r0 = np.array([1.0, 0.0, 0.0]) - T[0, 0] * T[0]
    r[0] = r0 / np.linalg.norm(r0)
    for i in range(P.shape[0] - 1):  # M stations: a short sequential recurrence
        v1 = P[i + 1] - P[i]
        c1 = v1 @ v1
        rl = r[i] - (2.0 / c1) * (v1 @ r[i]) * v1
        tl = T[i] - (2.0 / c1) * (v1 @ T[i]) * v1
        v2 = T[i + 1] - tl
        c2 = v2 @ v2
        ri = rl - (2.0 / c2) * (v2 @ rl) * v2 if c2 > 1e-30 else rl
        ri -= (ri @ T[i + 1]) * T[i + 1]
        r[i + 1] = ri / np.linalg.norm(ri)
    return r


def _profile(rng: np.random.Generator, u: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Smooth random function of u in [0, 1] rescaled to span exactly [lo, hi]."""
    f = np.zeros_like(u)
    for _ in range(3):
        f += rng.uniform(0.3, 1.0) * np.cos(2.0 * np.pi * rng.uniform(0.4, 1.6) * u + rng.uniform(0, 2 * np.pi))
    f = (f - f.min()) / max(f.max() - f.min(), 1e-12)
    return lo + (hi - lo) * f


def _crescent(a, b, psi, h, g, t, tau):
    """Crescent points (M, N, 2) in the ellipse's own axes; a, b, psi, h, t: (M, 1)."""
    th = psi - h * np.cos(tau)
    ex, ey = a * np.cos(th), b * np.sin(th)
    nx, ny = b * np.cos(th), a * np.sin(th)
    nn = np.hypot(nx, ny)
    d = g + t * 0.5 * (1.0 + np.sin(tau))
    return np.stack([ex + d * nx / nn, ey + d * ny / nn], axis=-1)


def _polar_span(q: np.ndarray) -> np.ndarray:
    """(M,) angular extent (rad) of point rings q (M, N, 2) seen from the origin."""
    ang = np.sort(np.arctan2(q[..., 1], q[..., 0]), axis=1)
    gaps = np.diff(ang, axis=1)
    wrap = ang[:, 0] + 2.0 * np.pi - ang[:, -1]
    return 2.0 * np.pi - np.maximum(gaps.max(axis=1), wrap)


def _tube_faces(M: int, N: int) -> np.ndarray:
    """Faces of a swept tube of M rings x N points plus planar strip-triangulated end caps."""
    i = np.arange(M - 1)[:, None] * N
    j = np.arange(N)[None, :]
    jn = (j + 1) % N
    a, b, c, d = (i + j).ravel(), (i + jn).ravel(), (i + N + jn).ravel(), (i + N + j).ravel()
    side = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    k = np.arange(N // 2)
    t1 = np.stack([k, k + 1, N - k - 1], 1)[:-1]  # the last one is degenerate
    t2 = np.stack([k, N - k - 1, (N - k) % N], 1)[1:]  # the first one is degenerate
    cap = np.concatenate([t1, t2])  # counter-clockwise about +T: the outlet's orientation
    inlet = cap[:, ::-1]
    outlet = cap + (M - 1) * N
    return np.concatenate([side, inlet, outlet]).astype(np.int32)


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def _area_centroid(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shoelace area (M,) and centroid (M, 2) of closed rings q (M, N, 2)."""
    x, y = q[..., 0], q[..., 1]
    xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cr = x * yn - xn * y
    A = 0.5 * cr.sum(axis=1)
    cx = ((x + xn) * cr).sum(axis=1) / (6.0 * A)
    cy = ((y + yn) * cr).sum(axis=1) / (6.0 * A)
    return A, np.stack([cx, cy], axis=1)


def generate_dissection(params: DissectionParams | None = None) -> Dissection:
    """Build the true and false lumen surfaces, their skeletons and caps (deterministic in params)."""
    p = params or DissectionParams()
    p.validate()
    M, N = p.n_stations, p.n_around
    rng = np.random.default_rng(p.seed)
    P, T = _centreline(p, M)
    r = _rmf(P, T)
    bvec = np.cross(T, r)
    u = np.linspace(0.0, 1.0, M)
    aspect = _profile(rng, u, *p.aspect_range)
    span = np.radians(_profile(rng, u, *p.span_range))
    thick = _profile(rng, u, *p.thickness_range)
    alpha0 = rng.uniform(0.0, np.pi)
    alpha = alpha0 + np.radians(p.twist) * (_profile(rng, u, 0.0, 1.0) - 0.5)
    psi = 0.5 * np.pi + _profile(rng, u, -0.3, 0.3)  # false lumen centred on the minor-axis side
    a = p.true_radius * np.sqrt(aspect)
    b = p.true_radius / np.sqrt(aspect)
    g = p.flap_thickness

    theta = np.linspace(0.0, 2.0 * np.pi, N, endpoint=False)[None, :]
    ell = np.stack([a[:, None] * np.cos(theta), b[:, None] * np.sin(theta)], axis=-1)
    # half-span h in the ellipse's parameter: bisection so that the polar span matches
    lo, hi = np.full(M, 1e-3), np.full(M, np.pi - 1e-3)
    col = lambda v: v[:, None]  # noqa: E731
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        q = _crescent(col(a), col(b), col(psi), col(mid), g, col(thick), theta)
        big = _polar_span(q) > span
        hi = np.where(big, mid, hi)
        lo = np.where(big, lo, mid)
    h = 0.5 * (lo + hi)
    cres = _crescent(col(a), col(b), col(psi), col(h), g, col(thick), theta)
    mid_pt = _crescent(col(a), col(b), col(psi), col(h), g, col(thick), np.array([[0.5 * np.pi]]))[:, 0]
    mid_pt = 0.5 * (mid_pt + _crescent(col(a), col(b), col(psi), col(h), g, col(thick), np.array([[1.5 * np.pi]]))[:, 0])

    ca, sa = np.cos(alpha), np.sin(alpha)
    ax1 = ca[:, None] * r + sa[:, None] * bvec  # major axis in 3-D
    ax2 = -sa[:, None] * r + ca[:, None] * bvec

    def to3d(q2: np.ndarray) -> np.ndarray:
        return P[:, None, :] + q2[..., :1] * ax1[:, None, :] + q2[..., 1:] * ax2[:, None, :]

    Vt = to3d(ell)
    Vf = to3d(cres)
    for name, ring in (("true", Vt), ("false", Vf)):
        ahead = np.einsum("mnk,mk->mn", ring[1:] - P[:-1, None, :], T[:-1]).min()
        behind = np.einsum("mnk,mk->mn", ring[:-1] - P[1:, None, :], T[1:]).max()
        if ahead <= 0.0 or behind >= 0.0:
            raise OptionError(
                f"synthetic dissection: consecutive {name}-lumen sections overlap (the arch is too tight for the "
                "lumen size): increase arch_radius or n_stations, or reduce true_radius/aspect/thickness"
            )
    F = _tube_faces(M, N)
    Vt, Vf = Vt.reshape(-1, 3), Vf.reshape(-1, 3)
    Ft, Ff = F.copy(), F.copy()
    if _signed_volume(Vt, Ft) < 0:  # not expected (sections run counter-clockwise about T)
        Ft = Ft[:, ::-1].copy()
    if _signed_volume(Vf, Ff) < 0:
        Ff = Ff[:, ::-1].copy()

    area_t, cen_t = _area_centroid(ell)
    area_f, cen_f = _area_centroid(cres)
    edges = np.stack([np.arange(M - 1), np.arange(1, M)], axis=1).astype(np.int64)
    names = {0: "inlet", M - 1: "outlet"}
    true_skel = Skeleton(points=P.copy(), radii=np.sqrt(area_t / np.pi), edges=edges, names=dict(names))
    false_pts = P + mid_pt[:, :1] * ax1 + mid_pt[:, 1:] * ax2
    false_skel = Skeleton(points=false_pts, radii=np.sqrt(area_f / np.pi), edges=edges.copy(), names=dict(names))

    def caps(cen2: np.ndarray) -> list[dict]:
        c3 = P + cen2[:, :1] * ax1 + cen2[:, 1:] * ax2
        return [
            {"name": "inlet", "centre": c3[0], "normal": -T[0]},
            {"name": "outlet", "centre": c3[-1], "normal": T[-1].copy()},
        ]

    stations = {
        "centre": P,
        "tangent": T,
        "frame_r": r,
        "frame_b": bvec,
        "aspect": aspect,
        "span_deg": np.degrees(span),
        "thickness": thick,
        "alpha": alpha,
        "semi_axes": np.stack([a, b], axis=1),
        "major_axis": ax1,
        "true_area": area_t,
        "false_area": area_f,
    }
    return Dissection(
        params=p,
        true_lumen=(Vt, Ft),
        false_lumen=(Vf, Ff),
        true_skeleton=true_skel,
        false_skeleton=false_skel,
        caps={"true_lumen": caps(cen_t), "false_lumen": caps(cen_f)},
        stations=stations,
    )


def write_stl(path: str | Path, V: np.ndarray, F: np.ndarray, header: str = "vesselhex") -> None:
    """Write a binary STL (float32 normals and corners), atomically."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    tri = V[F]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0)
    rec = np.zeros(F.shape[0], dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]))
    rec["n"] = nrm
    rec["v"] = tri
    with atomic_open(path, "wb") as fh:
        fh.write(header.encode("ascii", "replace")[:80].ljust(80, b" "))
        fh.write(np.uint32(F.shape[0]).tobytes())
        fh.write(rec.tobytes())


def _skeleton_json(s: Skeleton) -> dict:
    return {
        "points": s.points.tolist(),
        "radii": s.radii.tolist(),
        "edges": s.edges.tolist(),
        "names": {str(k): v for k, v in s.names.items()},
    }


def _write_json(path: Path, obj: dict) -> None:
    with atomic_open(path, "w") as fh:
        json.dump(obj, fh, indent=1)
        fh.write("\n")


def write_dissection(out_dir: str | Path, params: DissectionParams | None = None) -> dict[str, Path]:
    """Generate a dissection and write it to out_dir.

    Files: true_lumen.stl, false_lumen.stl (binary STL, mm), true_skeleton.json,
    false_skeleton.json ({"points", "radii", "edges", "names"}), caps.json (cap planes per lumen)
    and params.json. Returns {name: path}.
    """
    p = params or DissectionParams()
    d = generate_dissection(p)
    out = Path(out_dir)
    paths = {
        "true_lumen": out / "true_lumen.stl",
        "false_lumen": out / "false_lumen.stl",
        "true_skeleton": out / "true_skeleton.json",
        "false_skeleton": out / "false_skeleton.json",
        "caps": out / "caps.json",
        "params": out / "params.json",
    }
    write_stl(paths["true_lumen"], *d.true_lumen, header=f"vesselhex synthetic dissection true lumen seed {p.seed}")
    write_stl(paths["false_lumen"], *d.false_lumen, header=f"vesselhex synthetic dissection false lumen seed {p.seed}")
    _write_json(paths["true_skeleton"], _skeleton_json(d.true_skeleton))
    _write_json(paths["false_skeleton"], _skeleton_json(d.false_skeleton))
    caps = {
        lumen: [{"name": c["name"], "centre": np.asarray(c["centre"]).tolist(), "normal": np.asarray(c["normal"]).tolist()} for c in cl]
        for lumen, cl in d.caps.items()
    }
    _write_json(paths["caps"], caps)
    _write_json(paths["params"], asdict(p))
    return paths

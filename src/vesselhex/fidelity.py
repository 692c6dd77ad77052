"""How closely a mesh follows the triangulated surface it was made from (surface input).

Distances are in local vessel radii: the radius of the nearest skeleton point, the skeleton
densified along its segments. Two directions are measured:
- wall nodes -> input wall: how well the nodes were projected (should be ~1e-9);
- input wall -> mesh wall: area-weighted random samples of the input wall (caps excluded), its
  vertices, and a lattice 0.05 r fine on the triangles beside its crests (crest_samples), to
  the mesh's wall, each wall quad split into the 2 p^2 triangles of its node lattice. This
  catches what the blocks do not follow: a branch cut short, a fin or blade of
  the input finer than the blocks, the tip of a sharp crest. Samples further than `tol` are
  grouped into clusters (one per place), each with the input's thickness there (the solid
  across it, outwards) and how sharply its triangles meet there, so a report can say what was
  missed.
Also the mesh volume (Gauss quadrature of det J) against the capped surface's enclosed volume.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from vesselhex.mesh.hexmesh import HexMesh
from vesselhex.quality import det_components, element_lattice
from vesselhex.skeleton.graph import Skeleton
from vesselhex.surface.clean import signed_volume

TOL = 0.1              # local radii: input wall samples further from the mesh wall are reported
N_SAMPLES = 20_000     # input wall samples
MAX_CLUSTERS = 5       # far places reported
CLUSTER_RADII = 2.0    # far samples within this many local radii of a cluster's worst belong to it
THIN = 0.25            # local radii: a missed place this thin (the solid across it) is named a sheet finer than the blocks
SHARP = 60.0           # deg: a missed place whose triangles' normals turn by more (edge to edge) is named a sharp crest
CREST_REACH = 0.25     # local radii: the input edges within this of a missed place's worst sample are looked at


def wall_triangles(mesh: HexMesh, tag: int = 1) -> np.ndarray:
    """(2 p^2 nf, 3) node triangles of the boundary quads with `tag` (1 = wall), each quad's
    (p+1) x (p+1) node lattice split into p^2 sub-quads and those into two triangles."""
    p = mesh.order
    Q = mesh.bfaces[mesh.bface_tag == tag]
    a, b = np.meshgrid(np.arange(p), np.arange(p), indexing="ij")
    c00 = (a + (p + 1) * b).ravel()
    c10, c01, c11 = c00 + 1, c00 + p + 1, c00 + p + 2
    T = np.concatenate([Q[:, np.stack([c00, c10, c11], 1)], Q[:, np.stack([c00, c11, c01], 1)]], axis=1)
    return T.reshape(-1, 3).astype(np.int64)


def local_radius(skeleton: Skeleton, x: np.ndarray, per_segment: int = 8) -> np.ndarray:
    """(n,) radius of the skeleton point nearest each x (n, 3), the skeleton densified to
    per_segment pieces per segment (radii interpolated linearly)."""
    e = skeleton.edges
    t = np.linspace(0.0, 1.0, per_segment + 1)[:, None, None]
    P = ((1 - t) * skeleton.points[e[:, 0]] + t * skeleton.points[e[:, 1]]).reshape(-1, 3)
    R = ((1 - t[..., 0]) * skeleton.radii[e[:, 0]] + t[..., 0] * skeleton.radii[e[:, 1]]).reshape(-1)
    return R[cKDTree(P).query(x)[1]]


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n area-weighted uniform random points on the triangles F of V: (points (n, 3), face ids (n,))."""
    rng = np.random.default_rng(seed)
    A = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    f = rng.choice(len(F), size=n, p=A / A.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a = V[F[f, 0]]
    return a + u[:, None] * (V[F[f, 1]] - a) + v[:, None] * (V[F[f, 2]] - a), f


def wall_samples(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0,
                 skeleton: Skeleton | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points wall_fidelity measures by default: n random ones (sample_surface), then every
    vertex of the triangles F (a sharp crest's tip is a vertex, and random points come near one
    rarely), then, with the skeleton given (for the local radius), crest_samples. Returns
    (points (k, 3), a triangle of each (k,), (k,) bool: a random point, inside its triangle;
    the lattice's points lie on crest edges too)."""
    import igl

    s, f = sample_surface(V, F, n, seed)
    vs = np.unique(F)
    fv = igl.point_mesh_squared_distance(V[vs], V, F)[1]
    c = crest_samples(V, F, skeleton) if skeleton is not None else np.zeros((0, 3))
    fc = igl.point_mesh_squared_distance(c, V, F)[1] if len(c) else np.zeros(0, dtype=np.int64)
    on_face = np.concatenate([np.ones(len(s), bool), np.zeros(len(vs), bool), np.zeros(len(c), bool)])
    return np.concatenate([s, V[vs], c]), np.concatenate([f, fv, fc]).astype(np.int64), on_face


def crest_samples(V: np.ndarray, F: np.ndarray, skeleton: Skeleton, angle: float = 30.0,
                  spacing: float = 0.05) -> np.ndarray:
    """(k, 3) points on a lattice over every triangle of F touching an edge whose two triangles'
    normals turn by more than `angle` degrees (edge_angles): a crest, where the mesh wall can cut
    across the input between random samples. The lattice's spacing is at most `spacing` local
    radii (local_radius at the triangle's centroid)."""
    F = np.asarray(F, dtype=np.int64)
    E, ang = edge_angles(V, F)
    sharp = E[ang > angle]
    if not len(sharp):
        return np.zeros((0, 3))
    key = lambda a, b: np.minimum(a, b) * (len(V) + 1) + np.maximum(a, b)  # noqa: E731
    fe = np.stack([key(F[:, 0], F[:, 1]), key(F[:, 1], F[:, 2]), key(F[:, 2], F[:, 0])], 1)
    tri = np.flatnonzero(np.isin(fe, key(sharp[:, 0], sharp[:, 1])).any(axis=1))
    P = V[F[tri]]
    r = local_radius(skeleton, P.mean(axis=1))
    L = np.linalg.norm(P - np.roll(P, 1, axis=1), axis=2).max(axis=1)
    n = np.clip(np.ceil(L / (spacing * r)), 1, 200).astype(np.int64)
    out = []
    for m in np.unique(n):
        i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
        keep = i + j <= m
        u, v = i[keep] / m, j[keep] / m
        Pm = P[n == m]
        out.append((Pm[:, None, 0] + u[None, :, None] * (Pm[:, None, 1] - Pm[:, None, 0])
                    + v[None, :, None] * (Pm[:, None, 2] - Pm[:, None, 0])).reshape(-1, 3))
    return np.concatenate(out)


@njit(parallel=True, cache=True)
def _volume_kernel(points, cells, Vm, D, w, out):  # pragma: no cover (compiled)
    """Per element: Gauss quadrature of det J by sum factorisation (i, then j, then k)."""
    q, n = Vm.shape
    for e in prange(cells.shape[0]):
        X = element_lattice(points, cells, e, n)
        A0 = np.zeros((n, n, q, 3))  # value along i
        A1 = np.zeros((n, n, q, 3))  # derivative along i
        for k in range(n):
            for j in range(n):
                for a in range(q):
                    for i in range(n):
                        for d in range(3):
                            A0[k, j, a, d] += Vm[a, i] * X[k, j, i, d]
                            A1[k, j, a, d] += D[a, i] * X[k, j, i, d]
        B00 = np.zeros((n, q, q, 3))
        B01 = np.zeros((n, q, q, 3))  # derivative along j
        B10 = np.zeros((n, q, q, 3))  # derivative along i
        for k in range(n):
            for b in range(q):
                for a in range(q):
                    for j in range(n):
                        for d in range(3):
                            B00[k, b, a, d] += Vm[b, j] * A0[k, j, a, d]
                            B01[k, b, a, d] += D[b, j] * A0[k, j, a, d]
                            B10[k, b, a, d] += Vm[b, j] * A1[k, j, a, d]
        total = 0.0
        xi, xj, xk = np.empty(3), np.empty(3), np.empty(3)
        for c in range(q):
            for b in range(q):
                for a in range(q):
                    xi[:] = 0.0
                    xj[:] = 0.0
                    xk[:] = 0.0
                    for k in range(n):
                        for d in range(3):
                            xi[d] += Vm[c, k] * B10[k, b, a, d]
                            xj[d] += Vm[c, k] * B01[k, b, a, d]
                            xk[d] += D[c, k] * B00[k, b, a, d]
                    det = det_components(xi[0], xi[1], xi[2], xj[0], xj[1], xj[2], xk[0], xk[1], xk[2])
                    total += w[a] * w[b] * w[c] * det
        out[e] = total


def mesh_volume(mesh: HexMesh) -> float:
    """Volume of a Lagrange hex mesh: Gauss-Legendre quadrature of det J, exact for its degree
    (3p - 1 per direction: ceil(3p / 2) points); det J w.r.t. the reference cube [-1, 1]^3."""
    from vesselhex.quality import lagrange_matrices

    x, w = np.polynomial.legendre.leggauss((3 * mesh.order + 1) // 2)
    Vm, D = lagrange_matrices(mesh.order, x)
    out = np.empty(mesh.n_cells)
    _volume_kernel(np.ascontiguousarray(mesh.points, dtype=np.float64), np.ascontiguousarray(mesh.cells),
                   np.ascontiguousarray(Vm), np.ascontiguousarray(D), w, out)
    return float(out.sum())


class _Inverted:
    """The implicit surface with its sign flipped: rays then run from the solid into the lumen."""

    def __init__(self, surface):
        self.surface = surface

    def value(self, x):
        return -np.asarray(self.surface.value(x))


def _thickness(surface, x: np.ndarray, normal: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(k,) solid thickness (local radii) outwards from wall points x along their outward normals,
    up to 2 r (inf: thicker, or the outside)."""
    from vesselhex.implicit.projection import ray_to_surface

    start = x + 1e-4 * r[:, None] * normal
    t, hit = ray_to_surface(_Inverted(surface), start, normal, 2.0 * r, n_samples=400)
    return np.where(hit, (t + 1e-4 * r) / r, np.inf)


def _clusters(x: np.ndarray, d: np.ndarray, r: np.ndarray) -> list[np.ndarray]:
    """Indices of the far samples x grouped greedily: the worst, and all within CLUSTER_RADII of it."""
    left = np.argsort(-d)
    out = []
    while len(left) and len(out) < MAX_CLUSTERS:
        k = left[0]
        near = np.linalg.norm(x[left] - x[k], axis=1) <= CLUSTER_RADII * r[k]
        out.append(left[near])
        left = left[~near]
    return out


def edge_angles(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interior edges (k, 2) of the triangles (V, F) and the angle (k,) in degrees between the
    normals of each edge's two triangles (0: flat; near 180: a knife edge or a spike)."""
    from vesselhex.surface.caps import face_normals
    from vesselhex.surface.clean import edge_faces, edge_table

    F = np.asarray(F, dtype=np.int64)
    E, he2e, count = edge_table(F)
    n = face_normals(V, F)[0]
    pairs = edge_faces(he2e, count)
    cos = np.clip(np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]]), -1.0, 1.0)
    return E[count == 2], np.degrees(np.arccos(cos))


def _crest_angle(V, E, ang, x: np.ndarray, reach: float) -> float:
    """Largest edge angle (edge_angles) of the edges with a point within reach of x (3,)."""
    a, b = V[E[:, 0]], V[E[:, 1]]
    ab = b - a
    t = np.clip(((x - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - x, axis=1)
    near = d <= reach
    return float(ang[near].max()) if near.any() else 0.0


def wall_fidelity(mesh: HexMesh, V: np.ndarray, F: np.ndarray, wall_faces: np.ndarray, skeleton: Skeleton,
                  surface=None, n_samples: int = N_SAMPLES, seed: int = 0, tol: float = TOL,
                  samples: np.ndarray | None = None, crests: bool = True) -> dict:
    """Fidelity of mesh to the capped input surface (V, F); wall_faces: (m,) face ids of the wall
    (not the caps). surface: the implicit surface the mesh was projected on (for the thickness of
    the input where it is missed; optional). The input wall is sampled at n_samples random
    points (seed), at its vertices and, with `crests`, on its crests (wall_samples); samples: (n, 3)
    points of the input wall to use instead, or what wall_samples(V, F[wall_faces], ...) returned.
    Returns a JSON-ready dict (distances in local radii):
    nodes_to_surface_max, surface_to_wall {max, p999, median, n_over, n}, tol, far [{centre,
    samples, max, thickness, thickness_at, crest_angle}] (worst first; the solid's thickness
    outwards from the point thickness_at, the worst sample of the place inside a triangle;
    crest_angle: the largest angle, in degrees, between the normals of two input triangles
    sharing an edge within CREST_REACH r of the worst sample), volume_ratio (mesh / enclosed by (V, F))."""
    import igl

    V = np.asarray(V, dtype=np.float64)
    Fw = np.asarray(F)[np.asarray(wall_faces)]
    wn = np.unique(mesh.bfaces[mesh.bface_tag == 1])
    xn = mesh.points[wn]
    d_nodes = np.sqrt(igl.point_mesh_squared_distance(xn, V, Fw)[0]) / local_radius(skeleton, xn)
    if samples is None:
        s, f, on_face = wall_samples(V, Fw, n_samples, seed, skeleton if crests else None)
    elif isinstance(samples, tuple):
        s, f, on_face = samples
    else:
        s = np.asarray(samples, dtype=np.float64)
        f = igl.point_mesh_squared_distance(s, V, Fw)[1]
        on_face = np.ones(len(s), dtype=bool)
    nrm = np.cross(V[Fw[f, 1]] - V[Fw[f, 0]], V[Fw[f, 2]] - V[Fw[f, 0]])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    r = local_radius(skeleton, s)
    d = np.sqrt(igl.point_mesh_squared_distance(s, mesh.points, wall_triangles(mesh))[0]) / r
    over = np.flatnonzero(d > tol)
    far = []
    E, ang = edge_angles(V, Fw) if len(over) else (None, None)
    for c in _clusters(s[over], d[over], r[over]):
        idx = over[c]
        k = idx[0]
        # the thickness along a triangle's normal: from the worst sample inside a triangle (a
        # vertex on a knife edge has no normal of its own)
        kt = idx[on_face[idx]][0] if on_face[idx].any() else k
        th = float(_thickness(surface, s[kt:kt + 1], nrm[kt:kt + 1], r[kt:kt + 1])[0]) if surface is not None else None
        far.append({"centre": s[k].tolist(), "samples": int(len(idx)), "max": float(d[k]),
                    "thickness": th if th is None or np.isfinite(th) else None, "thickness_at": s[kt].tolist(),
                    "crest_angle": _crest_angle(V, E, ang, s[k], CREST_REACH * r[k])})
    return {
        "nodes_to_surface_max": float(d_nodes.max()) if len(d_nodes) else 0.0,
        "surface_to_wall": {"max": float(d.max()), "p999": float(np.quantile(d, 0.999)),
                            "median": float(np.median(d)), "n_over": int(len(over)), "n": int(len(d))},
        "tol": float(tol),
        "far": far,
        "volume_ratio": mesh_volume(mesh) / signed_volume(V, np.asarray(F)),
    }


def describe(fid: dict) -> str:
    """One line for a summary: the input-to-mesh distances and the volume ratio."""
    s = fid["surface_to_wall"]
    line = f"input wall to mesh wall max {s['max']:.3f} r, 99.9% {s['p999']:.3f} r, median {s['median']:.4f} r"
    if fid.get("volume_ratio") is not None:
        line += f"; volume {fid['volume_ratio']:.4f} x the surface's"
    if s["n_over"]:
        line += f"; {s['n_over']} of {s['n']:,d} samples > {fid['tol']:g} r"
    if fid.get("nodes_to_surface_max", 0.0) > 1e-6:  # wall nodes released by the untangling
        line += f"; wall nodes up to {fid['nodes_to_surface_max']:.3f} r off the surface"
    return line


def far_message(fid: dict) -> str | None:
    """A warning naming where the mesh misses the input by more than tol, or None."""
    s = fid["surface_to_wall"]
    if not s["n_over"]:
        return None
    parts = []
    for c in fid["far"]:
        where = f"{c['max']:.2f} r near {np.round(c['centre'], 4).tolist()} ({c['samples']} samples"
        if c.get("thickness") is not None and c["thickness"] < THIN:
            where += f"; the input is a sheet {c['thickness']:.2f} r thick there, finer than the blocks"
        elif c.get("crest_angle", 0.0) > SHARP:
            where += (f"; the input has a sharp crest there, its triangles turning by "
                      f"{c['crest_angle']:.0f} deg, sharper than the elements follow")
        parts.append(where + ")")
    return (f"the mesh wall misses the input surface by more than {fid['tol']:g} local radii at "
            f"{len(fid['far'])} place(s): " + "; ".join(parts))

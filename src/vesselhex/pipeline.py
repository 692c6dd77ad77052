"""The whole job as one function per input kind: skeleton or surface in, mesh + report out.

    from vesselhex.pipeline import mesh_skeleton
    result = mesh_skeleton(skeleton, order=3, n_el=4)
    result.mesh, result.blocks, result.report, result.timings
"""
from __future__ import annotations

import dataclasses
import resource
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from vesselhex.blocks.build import BlockOptions, build_blocks
from vesselhex.blocks.structure import BlockStructure
from vesselhex.errors import InputError, OptionError
from vesselhex.mesh.generate import generate_mesh
from vesselhex.mesh.hexmesh import HexMesh
from vesselhex.quality import quality_report
from vesselhex.skeleton.graph import Skeleton

MAX_ORDER = 9  # gmsh's Lagrange hexahedra stop at order 9
SURFACE_SUFFIXES = (".stl", ".obj", ".ply", ".vtp", ".vtk")
UNTANGLE_SECONDS = 60.0  # time bound of the local untangling (large meshes, many folds)
RELEASE_SECONDS = 30.0  # ... and of its last resort, wall nodes of elements still folded off the surface
PROXY_N_EL = 2  # block variants are ranked on a linear mesh with this many elements per block edge
FULL_TRIES = 2  # ... and at most this many are meshed at the requested order and resolution,
# the second only when the first folds, is small and the proxy ranking is not decisive (a first
# variant valid on the proxy is ranked alone; when it folds at full resolution the others are
# ranked then, and the next best is meshed: a symmetric bifurcation of radius ratio 0.3 at p=3
# n_el=4 folds in 16 elements with two-layer junctions and none with four). Over
# SynthAorta cases 1-10 at p=2 n_el=2 and cases 1, 2, 7 at p=3 n_el=4 the second full mesh had
# fewer sampled folds once in 13 (case 3 p2n2: 13 vs 15, the same 15 not proven valid) and more
# in 10, while at p=3 n_el=12 it costs as much again as the first (~10 s)
SECOND_TRY_NODES = 2_000_000  # a second full mesh only below this many nodes of the first
SINGLE_VARIANT_BLOCKS = 20_000  # larger block structures are meshed as built (no other variant):
# variants are global switches, each costing a rebuild, while folds there are few and local
# (vessel_tree(11), 1,817 branches, 339k blocks, p=2 n_el=2: ranking the variants took 100 s of
# a 205 s run and kept the first; untangling its 10 folds took 2.6 s)
PROXY_DECISIVE = (2.0, 2)  # (factor, margin): second proxy folds > factor * first + margin is decisive
DEFAULT_LEVEL = 0.25  # convolution iso-value: kernel support 1.5 radii, little blending between branches

ProgressFn = Callable[[str, float], None]


@dataclass
class Result:
    """Everything a run produced. timings: {stage: seconds}; report: quality figures (JSON-ready)."""

    skeleton: Skeleton
    surface: object
    blocks: BlockStructure
    mesh: HexMesh
    report: dict
    timings: dict = field(default_factory=dict)
    caps: list = field(default_factory=list)
    triangles: tuple | None = None  # (V, F) of the input surface, when there was one

    def summary(self) -> dict:
        sj = self.report["scaled_jacobian"]
        return {
            "blocks": int(self.blocks.n_blocks),
            "elements": int(self.mesh.n_cells),
            "nodes": int(self.mesh.n_points),
            "order": int(self.mesh.order),
            "scaled_jacobian": sj,
            "jacobian_ratio": self.report["jacobian_ratio"],
            "n_not_proven_valid": int(self.report.get("det_jacobian_bound", {}).get("n_not_positive", 0)),
            "groups": {"volume": list(self.mesh.region_names.values()),
                       "boundary": [self.mesh.tag_names[k] for k in sorted(self.mesh.tag_names)]},
            **({"fidelity": self.report["fidelity"]} if "fidelity" in self.report else {}),
            **({"fidelity_retry": self.report["fidelity_retry"]} if "fidelity_retry" in self.report else {}),
            **({"capture": self.report["capture"]} if "capture" in self.report else {}),
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "peak_memory_mb": round(peak_memory_mb(), 1),
        }


def peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Timer:
    def __init__(self):
        self.t: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        yield
        self.t[stage] = self.t.get(stage, 0.0) + time.perf_counter() - t0


def check_order(order: int, n_el: int) -> None:
    if int(order) != order or not 1 <= order <= MAX_ORDER:
        raise OptionError(f"order must be an integer from 1 to {MAX_ORDER} (gmsh's hexahedra stop at 9), got {order}")
    if int(n_el) != n_el or n_el < 1:
        raise OptionError(f"n_el (elements per block edge) must be an integer >= 1, got {n_el}")


def mesh_skeleton(skeleton: Skeleton, order: int = 2, n_el: int = 2, level: float = DEFAULT_LEVEL,
                  block_options: BlockOptions | None = None, progress: ProgressFn | None = None) -> Result:
    """Mesh the convolution surface of a (validated) skeleton tree."""
    from vesselhex.implicit.convolution import ConvolutionSurface

    check_order(order, n_el)
    timer = Timer()
    with timer("surface"):
        surface = ConvolutionSurface(skeleton, level=level)
    return _mesh_implicit(skeleton, surface, order, n_el, block_options, progress, timer)


def block_variants(options: BlockOptions | None, n_junctions: int = 2) -> list[BlockOptions]:
    """The block-structure variants tried in turn until the mesh is valid: the given options,
    then side-branch junctions centred the other way (off / on the parent's axis), then
    four-layer junction half-tubes, then (with two or more bifurcations) the other way of
    handling close bifurcations, and last the other junction type for side branches (half-tubes
    instead of flared attachments, or the reverse)."""
    base = options or BlockOptions()
    out = [base,
           dataclasses.replace(base, side=0.0 if base.side > 0 else 0.6),
           dataclasses.replace(base, junction_layers=4 if base.junction_layers == 2 else 2)]
    if n_junctions >= 2:
        out.append(dataclasses.replace(base, merge=0.0 if base.merge > 0 else BlockOptions.merge))
    out.append(dataclasses.replace(base, attach=0.0 if base.attach > 0 else BlockOptions.attach))
    return out


def mesh_validity(mesh: HexMesh) -> tuple[int, float]:
    """(number of elements with a non-positive Jacobian, min scaled Jacobian), sampled at the
    element nodes; curved elements of small meshes (< 2M cell-node entries) are also sampled at
    Gauss points (mesh.untangle.sampled_validity)."""
    from vesselhex.mesh.untangle import sampled_validity

    return _folds(sampled_validity(mesh)[0])


def _decisive(top: list) -> bool:
    """Whether the proxy ranking `top` puts its first far enough ahead to mesh no second one."""
    return len(top) >= 2 and top[1][0] > PROXY_DECISIVE[0] * top[0][0] + PROXY_DECISIVE[1]


def _proxy_folds(top: list) -> bool:
    """Whether the best proxy score of `top` (rank's output) has folds (or there is none)."""
    return not top or top[0][0] > 0


def _structure_key(blocks: BlockStructure) -> bytes:
    """Identity of a block structure (variants whose options do not apply build the same one)."""
    import hashlib

    h = hashlib.sha1(np.ascontiguousarray(blocks.vertices).tobytes())
    h.update(np.ascontiguousarray(blocks.hexes).tobytes())
    return h.digest()


def _folds(sj: np.ndarray) -> tuple[int, float]:
    """(sampled folds: scaled Jacobian <= 0 or NaN, min scaled Jacobian) of per-element values."""
    return int(np.count_nonzero(~(sj > 0))), float(sj.min()) if sj.size else 1.0


def build_and_mesh(skeleton, surface, order, n_el, block_options=None, progress=None, timer=None,
                   terminal_planes=None, auto: bool = True):
    """Block structure + mesh; with `auto`, further block variants (block_variants) are tried while
    the mesh has invalid elements, and the best one is kept; folds left (sampled, or for curved
    meshes not certified by Bezier bounds of det J) are then untangled locally (mesh.untangle, any
    order), kept only if the mesh gets better.
    Returns (blocks, mesh, info) with info {"variant": index, "tried": [(invalid, min SJ), ...] at
    full resolution, "proxy": [(invalid, min SJ, variant), ...] ranked, "untangled": report or None,
    "uncertified": elements not proven valid}."""
    from vesselhex.errors import MeshingError

    timer = timer or Timer()
    variants = (block_variants(block_options, len(skeleton.junctions())) if auto
                else [block_options or BlockOptions()])
    best, tried, last_error = None, [], None
    built, seen, score = {}, {}, {}  # variant -> blocks; structure hash -> first variant; proxy scores
    use_proxy = len(variants) > 1 and order * n_el > PROXY_N_EL

    def build(k):
        """The blocks of variant k, or None when they fail or repeat an earlier variant's."""
        nonlocal last_error
        if k not in built:
            try:
                o = variants[k]
                if k and built.get(0) is not None and built[0].push_out:
                    # the first variant's sections moved out where its junctions folded: start there
                    # (most variants build the same junctions, and would find the same again)
                    o = dataclasses.replace(o, push_out=built[0].push_out)
                with timer("blocks"):
                    blocks = build_blocks(skeleton, surface, o, terminal_planes=terminal_planes)
            except MeshingError as exc:
                last_error = last_error or exc  # report the failure of the requested options
                built[k] = None
                return None
            key = _structure_key(blocks)
            built[k] = blocks if seen.setdefault(key, k) == k else None
        return built[k]

    def rank(upto):
        """Proxy-score variants up to index `upto` (exclusive); (invalid, -min SJ, k) ascending."""
        nonlocal last_error
        for k in range(upto):
            if k in score or build(k) is None:
                continue
            try:
                with timer("mesh"):
                    proxy = generate_mesh(built[k], surface, order=1, n_el=PROXY_N_EL)
            except MeshingError as exc:
                last_error = last_error or exc
                built[k] = None
                continue
            with timer("quality"):
                bad, qmin = mesh_validity(proxy)
            score[k] = (bad, -qmin, k)
        return sorted(score.values())

    # rank the variants on a cheap mesh (linear, PROXY_N_EL elements per block edge), the first
    # alone when it is valid there; mesh at the requested resolution the most promising ones. When
    # that folds, the others are ranked too and the next best is meshed (while the mesh is small)
    if len(variants) > 1 and build(0) is not None and built[0].n_blocks > SINGLE_VARIANT_BLOCKS:
        variants, use_proxy = variants[:1], False  # large: a fold is local, the untangling's job
    top = []
    if use_proxy:
        top = rank(1)
        if _proxy_folds(top):
            top = rank(len(variants))
    queue = [k for _, _, k in top] if use_proxy else list(range(len(variants)))
    decisive = _decisive(top)
    meshed: set = set()
    from vesselhex.mesh.untangle import curved_validity, sampled_validity, untangle

    while queue and len(tried) < (FULL_TRIES if use_proxy else len(variants)):
        k = queue.pop(0)
        blocks = build(k)
        if blocks is None:
            continue
        meshed.add(k)
        try:
            with timer("mesh"):
                mesh = generate_mesh(blocks, surface, order=order, n_el=n_el, progress=progress)
        except MeshingError as exc:
            tried.append((None, None))
            last_error = last_error or exc
            continue
        with timer("quality"):
            sj, ratio = sampled_validity(mesh)  # as mesh_validity, per element, with the ratio
            bad, qmin = _folds(sj)
        tried.append((bad, qmin))
        if best is None or (bad, -qmin) < (best[0], -best[1]):
            best = (bad, qmin, k, blocks, mesh, sj, ratio)
        if bad == 0:
            break
        if decisive or mesh.n_points >= SECOND_TRY_NODES:
            break  # the proxy ranked this one far ahead, or a second full mesh costs too much
        if use_proxy and len(score) < len(variants):  # ranked the first alone: now the others
            top = rank(len(variants))
            decisive = False  # the proxy did not see this fold coming: its ranking of the rest is no verdict
            queue = [kk for _, _, kk in top if kk not in meshed]
    if best is None:
        raise last_error
    bad, qmin, k, blocks, mesh, sj, ratio = best
    untangled = None
    # curved elements: sampling misses folds between the samples; the Bezier certificate (the
    # criterion of gmsh's minDetJac) does not
    with timer("quality"):
        bound = curved_validity(mesh, ratio=ratio)
        unc = int(np.count_nonzero(bound <= 0))
    if bad or unc:
        # the whole stage is bounded and costs in proportion to the folded region: untangle
        # works on a sub-mesh around the seed and reports the cells it may have changed, whose
        # checks alone are redone here
        t0 = time.perf_counter()
        with timer("untangle"):
            untangled = untangle(mesh, time_limit=UNTANGLE_SECONDS, surface=surface, seed=~(sj > 0) | (bound <= 0))
            cid = untangled["cells"]
            sj2 = sj.copy()
            sj2[cid], r2 = sampled_validity(mesh, cid)
            if mesh.order > 1:
                unc2 = untangled["after"]
            else:
                b2 = bound.copy()
                b2[cid] = curved_validity(mesh, ratio=r2, cells=cid)
                unc2 = int(np.count_nonzero(b2 <= 0))
            bad2, q2 = _folds(sj2)
            if (bad2, unc2, -q2) < (bad, unc, -qmin):
                bad, unc, qmin = bad2, unc2, q2
            else:
                nodes, old = untangled["undo"]
                mesh.points[nodes] = old
            if (bad or unc) and surface is not None:
                released = _release(mesh, surface, sj2, cid, bad, unc, qmin)
                if released is not None:
                    bad, unc, qmin, untangled["released"] = released
        untangled = {key: v for key, v in untangled.items() if key not in ("cells", "undo")}
        untangled["stage_seconds"] = time.perf_counter() - t0
    if bad or unc:
        import warnings

        warnings.warn(f"{bad} element(s) with a non-positive sampled Jacobian and {unc} element(s) not "
                      f"proven valid remain (min scaled Jacobian {qmin:.3g}) after {len(variants)} block "
                      f"structure(s), {len(tried)} meshed at full resolution, and untangling", stacklevel=2)
    return blocks, mesh, {"variant": k, "tried": tried, "untangled": untangled, "uncertified": int(unc),
                          "proxy": [(int(b), -float(q), int(v)) for b, q, v in top]}


def _release(mesh, surface, sj, cid, bad, unc, qmin):
    """Last resort after untangling: the wall nodes of the elements still folded or not proven
    valid move off the surface (untangle's `release`: at most RELEASE_STEP element sizes per
    pass), pass after pass while that leaves fewer such elements, up to RELEASE_SECONDS. When
    it helped, returns (folded, unproven, min scaled Jacobian, {"nodes": wall nodes off the
    surface, "cells": elements holding them, "max_offset": their largest distance from it, in
    lengths, "relative": ... over the median element size there, "passes", "seconds"}); else
    everything is undone and it returns None."""
    from vesselhex.mesh.untangle import RELEASE_STEP, curved_validity, sampled_validity, untangle

    t0 = time.perf_counter()
    state = (bad, unc, qmin)
    undos, touched = [], []  # of the passes kept: (nodes, their positions before), sub-mesh cells
    seed = ~(sj > 0)
    if mesh.order > 1:
        seed[cid[curved_validity(mesh, cells=cid) <= 0]] = True
    passes = 0
    while seed.any() and time.perf_counter() - t0 < RELEASE_SECONDS:
        rep = untangle(mesh, time_limit=RELEASE_SECONDS - (time.perf_counter() - t0), surface=surface,
                       seed=seed, release=True)
        c2 = rep["cells"]
        sj2 = sj.copy()
        sj2[c2], _ = sampled_validity(mesh, c2)
        b2 = curved_validity(mesh, cells=c2) <= 0
        unc2 = int(np.count_nonzero(b2))
        bad2, q2 = _folds(sj2)
        if (bad2, unc2, -q2) >= (state[0], state[1], -state[2]):
            nodes, old = rep["undo"]
            mesh.points[nodes] = old
            break
        passes += 1
        undos.append(rep["undo"])
        touched.append(c2)
        state, sj = (bad2, unc2, q2), sj2
        seed = ~(sj > 0)
        seed[c2[b2]] = True
    if passes == 0:
        return None
    # where each node was before the first pass that could move it (its earliest undo entry)
    nodes, first = np.unique(np.concatenate([u[0] for u in undos]), return_index=True)
    start = np.concatenate([u[1] for u in undos])[first]
    wall = np.zeros(mesh.n_points, dtype=bool)
    wall[mesh.bfaces[mesh.bface_tag == 1].ravel()] = True
    moved = nodes[wall[nodes] & np.any(mesh.points[nodes] != start, axis=1)]
    off = np.zeros(0)
    if moved.size:  # the sliding ones are back on the surface: count those that left it
        pr = surface.project(mesh.points[moved])
        off = np.linalg.norm(mesh.points[moved] - np.asarray(pr.points), axis=1)
        size = np.linalg.norm(mesh.points[mesh.cells[:, 1]] - mesh.points[mesh.cells[:, 0]], axis=1) * mesh.order
        keep = off > 1e-6 * float(np.median(size))
        moved, off = moved[keep], off[keep]
    touched = np.unique(np.concatenate(touched))  # nodes outside the sub-meshes never move
    owners = touched[np.isin(mesh.cells[touched], moved).any(axis=1)] if moved.size else np.zeros(0, dtype=np.int64)
    edge = (float(np.median(np.linalg.norm(mesh.points[mesh.cells[owners, 1]] - mesh.points[mesh.cells[owners, 0]],
                                           axis=1))) * mesh.order if owners.size else 1.0)
    mx = float(off.max()) if off.size else 0.0
    import warnings

    warnings.warn(f"{moved.size} wall node(s) of {owners.size} element(s) left the surface to untangle them, "
                  f"by up to {mx:.3g} ({mx / edge:.2g} of their element size; {passes} pass(es) of at most "
                  f"{RELEASE_STEP} each)", stacklevel=3)
    return (*state, {"nodes": int(moved.size), "cells": int(owners.size), "max_offset": mx, "relative": mx / edge,
                     "passes": passes, "seconds": time.perf_counter() - t0})


def _mesh_implicit(skeleton, surface, order, n_el, block_options, progress, timer, caps=None,
                   triangles=None) -> Result:
    blocks, mesh, info = build_and_mesh(skeleton, surface, order, n_el, block_options, progress, timer)
    with timer("quality"):
        report = quality_report(mesh, n_not_proven=info["uncertified"])
    report["block_variant"] = info
    return Result(skeleton=skeleton, surface=surface, blocks=blocks, mesh=mesh, report=report,
                  timings=timer.t, caps=caps or [], triangles=triangles)


def is_surface_path(path: str | Path) -> bool:
    return Path(path).suffix.lower() in SURFACE_SUFFIXES and not _is_vmtk_centreline(Path(path))


def _is_vmtk_centreline(path: Path) -> bool:
    if path.suffix.lower() != ".vtp" or not path.exists():
        return False
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
    except OSError:
        return False
    return b"MaximumInscribedSphereRadius" in head and b"<Lines" in head


def mesh_file(path: str | Path, order: int = 2, n_el: int = 2, level: float = DEFAULT_LEVEL,
              block_options: BlockOptions | None = None, scale: float = 1.0, skeleton_path: str | Path | None = None,
              progress: ProgressFn | None = None, retry: bool = True, capture: bool = True) -> Result:
    """Mesh a skeleton file (.json, .swc, SynthAorta .bin, VMTK .vtp) or a surface file
    (.stl, .obj, .ply, .vtp, .vtk), telling them apart by themselves. retry, capture: surface
    input only (surface_pipeline.mesh_surface_file)."""
    from vesselhex.skeleton.readers import read_skeleton

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    check_order(order, n_el)
    if not (np.isfinite(scale) and scale > 0):
        raise OptionError(f"--scale must be a positive number, got {scale}")
    if is_surface_path(path):
        from vesselhex.surface_pipeline import mesh_surface_file

        return mesh_surface_file(path, order=order, n_el=n_el, block_options=block_options, scale=scale,
                                 skeleton_path=skeleton_path, progress=progress, retry=retry, capture=capture)
    timer = Timer()
    with timer("read"):
        sk = read_skeleton(path)
        if scale != 1.0:
            sk = Skeleton(points=sk.points * scale, radii=sk.radii * scale, edges=sk.edges, names=sk.names)
    result = mesh_skeleton(sk, order=order, n_el=n_el, level=level, block_options=block_options, progress=progress)
    result.timings = {**timer.t, **result.timings}
    return result

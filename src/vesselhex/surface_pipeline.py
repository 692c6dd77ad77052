"""Surface input path: triangulated vessel surface in, hexahedral mesh out.

    read + repair + cap (surface.prepare_surface) -> skeleton (mesh contraction, or a given file)
    -> caps matched to skeleton terminals -> signed distance to the wall -> block structure with
    every terminal section in its cap plane -> high-order mesh -> quality report.

Every tolerance downstream is relative to the local vessel radius (skeleton radii, cap radii),
so the same surface in metres or millimetres gives the same mesh up to that scale.
"""
from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from vesselhex.blocks.build import BlockOptions
from vesselhex.errors import InputError, MeshingError, OptionError
from vesselhex.skeleton.graph import Skeleton

# a cap and its terminal must be this close (in cap radii) to be matched
MAX_CAP_TERMINAL_DISTANCE = 2.0
# a retried mesh must miss the input by this fraction less (its largest miss) to be kept: two
# meshes that miss different places by the same amount are a tie, and the first has the better
# quality (coronary phantom: both 0.2017 r, min scaled Jacobian 0.129 against 0.082)
RETRY_GAIN = 0.01
CAPTURE_MARGIN = 0.9  # x fidelity.TOL: where capture_missed starts


def prepare(path: str | Path, scale: float = 1.0):
    """prepare_surface with a clear InputError for a surface that is not one vessel tree end-capped."""
    from vesselhex.surface import prepare_surface

    return prepare_surface(Path(path), scale=scale)


def extract(ps, spacing: float = 1.0) -> Skeleton:
    """Skeleton by mesh contraction of a PreparedSurface; terminals at its caps (names cap_<i>)."""
    from vesselhex.skeleton.extract import extract_skeleton

    return extract_skeleton(ps.V, ps.F, caps=ps.caps or None, spacing=spacing)


def match_caps(skeleton: Skeleton, caps: list) -> dict[int, int]:
    """{cap index: terminal point id}: one terminal per cap, by least total distance / cap radius.

    Raises InputError when the numbers differ or a cap has no terminal near it.
    """
    terms = skeleton.terminals()
    if len(terms) != len(caps):
        raise InputError(f"the surface has {len(caps)} open end(s) but the skeleton has {len(terms)} "
                         "terminal(s); they must correspond one to one")
    if not caps:
        return {}
    C = np.array([c.centre for c in caps], dtype=float)
    r = np.array([float(c.radius) for c in caps])
    cost = np.linalg.norm(C[:, None, :] - skeleton.points[terms][None, :, :], axis=2) / r[:, None]
    rows, cols = linear_sum_assignment(cost)
    far = cost[rows, cols] > MAX_CAP_TERMINAL_DISTANCE
    if far.any():
        i = int(rows[np.argmax(far)])
        raise InputError(f"open end {i} (centre {np.round(C[i], 4).tolist()}, radius {r[i]:.4g}) has no "
                         f"skeleton terminal within {MAX_CAP_TERMINAL_DISTANCE:g} of its radii")
    return {int(i): int(terms[j]) for i, j in zip(rows, cols)}


def _with_inlet(skeleton: Skeleton, caps: list, cap_term: dict[int, int], options: BlockOptions) -> Skeleton:
    """Name the largest cap's terminal 'inlet' unless the skeleton or the options name one."""
    named_inlet = any(v == "inlet" for v in skeleton.names.values())
    names = {k: v for k, v in skeleton.names.items() if not str(v).startswith("cap_")}
    if options.inlet is None and not named_inlet and caps:
        big = max(range(len(caps)), key=lambda i: (caps[i].radius, -i))
        names[cap_term[big]] = "inlet"
    return Skeleton(points=skeleton.points, radii=skeleton.radii, edges=skeleton.edges, names=names)


def _near_junctions(sk: Skeleton, places: list) -> tuple:
    """The places (k, 3) near a junction point (blocks.build.within_reach), as (x, y, z) tuples
    (BlockOptions.four_layers_near)."""
    from vesselhex.blocks.build import within_reach

    J = sk.junctions()
    x = np.asarray(places, dtype=float).reshape(-1, 3)
    near = within_reach(x, sk.points[J], sk.radii[J]).any(axis=1)
    return tuple(tuple(float(c) for c in p) for p in x[near])


def _fidelity_score(report: dict) -> dict:
    """What decides between two meshes of one surface (report["fidelity_retry"] shows it)."""
    sj, fid = report["scaled_jacobian"], report["fidelity"]
    invalid = sj["n_invalid"] + report["det_jacobian_bound"]["n_not_positive"]
    return {"valid": invalid == 0, "wall_nodes_released": bool(fid["nodes_to_surface_max"] > 1e-6),
            "samples_over": int(fid["surface_to_wall"]["n_over"]), "max": float(fid["surface_to_wall"]["max"])}


def _better(new: dict, old: dict) -> bool:
    """Whether a retried mesh (see _fidelity_score) replaces the first: valid where the first is
    not, or as valid with no more wall nodes off the surface; and missing the input less by both
    counts (no more samples over 0.1 r, a largest miss smaller by more than RETRY_GAIN of it):
    it costs quality where two layers were enough."""
    first = lambda d: (not d["valid"], d["wall_nodes_released"])  # noqa: E731
    return (first(new) <= first(old) and new["samples_over"] <= old["samples_over"]
            and new["max"] < (1.0 - RETRY_GAIN) * old["max"])


def capture_missed(mesh, sdf, samples: np.ndarray, sk: Skeleton):
    """mesh.capture of the input wall's points `samples` (k, 3) (fidelity.wall_samples, with its
    crests) that the mesh wall misses by more than CAPTURE_MARGIN x fidelity.TOL (between the
    points, the wall can be a little further): (the mesh, its wall nodes moved onto them where
    that is valid, capture's info)."""
    from vesselhex.fidelity import TOL, local_radius
    from vesselhex.mesh.capture import capture

    X, info = capture(mesh, sdf, samples, local_radius(sk, samples), tol=CAPTURE_MARGIN * TOL)
    return (dataclasses.replace(mesh, points=X) if info["captured"] else mesh), info


def mesh_surface_file(path: str | Path, order: int = 2, n_el: int = 2, block_options: BlockOptions | None = None,
                      scale: float = 1.0, skeleton_path: str | Path | None = None, progress=None,
                      retry: bool = True, capture: bool = True):
    """Mesh a triangulated vessel surface file (.stl, .obj, .ply, .vtp, .vtk).

    scale multiplies the surface (and a given skeleton) coordinates. skeleton_path: use this
    skeleton (same units as the surface file) instead of extracting one. Returns a
    pipeline.Result with triangles = (V, F) of the capped surface, caps, and timings for the
    stages read, skeleton, sdf, blocks, mesh, quality, fidelity (seconds); report["fidelity"]:
    fidelity.wall_fidelity of the mesh to the capped surface (a warning names where it misses by > 0.1 r).
    retry: where the mesh misses the input by more than 0.1 r and its junctions have two block
    layers per half-tube, mesh once more with four at the junctions near the places missed (at
    every junction when none is near) and keep the better (report["fidelity_retry"]).
    capture: move wall nodes onto the input's points the mesh wall misses by more than 0.09 r
    (capture_missed; report["capture"]), before the fidelity is measured and before any retry.
    """
    from vesselhex.fidelity import N_SAMPLES, far_message, wall_fidelity, wall_samples
    from vesselhex.implicit.sdf import SignedDistanceSurface
    from vesselhex.pipeline import Result, Timer, block_variants, build_and_mesh, check_order
    from vesselhex.quality import quality_report

    check_order(order, n_el)
    if not (np.isfinite(scale) and scale > 0):
        raise OptionError(f"--scale must be a positive number, got {scale}")
    opt = dataclasses.replace(block_options) if block_options is not None else BlockOptions()
    timer = Timer()
    with timer("read"):
        ps = prepare(path, scale)
    with timer("skeleton"):
        if skeleton_path is not None:
            from vesselhex.skeleton.readers import read_skeleton

            sk = read_skeleton(skeleton_path)
            if scale != 1.0:
                sk = Skeleton(points=sk.points * scale, radii=sk.radii * scale, edges=sk.edges, names=sk.names)
        else:
            sk = extract(ps)
        cap_term = match_caps(sk, ps.caps)
        sk = _with_inlet(sk, ps.caps, cap_term, opt)
    with timer("sdf"):
        sdf = SignedDistanceSurface.from_prepared(ps)
    planes = {t: (np.asarray(ps.caps[c].centre, float), np.asarray(ps.caps[c].normal, float))
              for c, t in cap_term.items()}

    # the points the fidelity is measured at, which capture takes too (the same for a retry)
    samples = wall_samples(ps.V, ps.F[ps.wall_faces], N_SAMPLES, 0, sk)

    def attempt(options, auto):
        blocks, mesh, info = build_and_mesh(sk, sdf, order, n_el, options, progress, timer,
                                            terminal_planes=planes or None, auto=auto)
        captured = None
        if capture:
            with timer("capture"):
                mesh, captured = capture_missed(mesh, sdf, samples[0], sk)
        with timer("quality"):
            report = quality_report(mesh, n_not_proven=None if captured and captured["captured"] else info["uncertified"])
        report["block_variant"] = info
        if captured is not None:
            report["capture"] = captured
        with timer("fidelity"):
            report["fidelity"] = wall_fidelity(mesh, ps.V, ps.F, ps.wall_faces, sk, surface=sdf, samples=samples)
        return blocks, mesh, report

    def recorded(options, auto):
        """attempt, with the warnings it gave (re-issued only for the mesh that is kept)."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = attempt(options, auto)
        return out, caught

    (blocks, mesh, report), said = recorded(opt, True)
    chosen = block_variants(opt, len(sk.junctions()))[report["block_variant"]["variant"]]
    if retry and report["fidelity"]["surface_to_wall"]["n_over"] and chosen.junction_layers == 2 \
            and len(sk.junctions()):
        # the input is missed by more than 0.1 r: junction half-tubes of four block layers (an
        # extra half-section on each side) follow the wall around an opening more closely, at
        # some cost in quality where two layers were enough. So only the junctions near the
        # places missed get them (all junctions when no miss is near one); kept only if they
        # miss less
        near = _near_junctions(sk, [f["centre"] for f in report["fidelity"]["far"]])
        if near:
            alt_opt, tried = dataclasses.replace(chosen, four_layers_near=near), \
                f"junction_layers=4 near {len(near)} place(s) missed"
        else:
            alt_opt, tried = dataclasses.replace(chosen, junction_layers=4), "junction_layers=4"
        try:
            alt, alt_said = recorded(alt_opt, False)
        except MeshingError as exc:
            report["fidelity_retry"] = {"tried": tried, "kept": False, "failed": str(exc)}
        else:
            before, after = _fidelity_score(report), _fidelity_score(alt[2])
            kept = _better(after, before)
            if kept:
                (blocks, mesh, report), said = alt, alt_said
            report["fidelity_retry"] = {"tried": tried, "kept": kept, "before": before, "after": after}
    for w in said:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    msg = far_message(report["fidelity"])
    if msg:
        warnings.warn(msg, stacklevel=2)
    return Result(skeleton=sk, surface=sdf, blocks=blocks, mesh=mesh, report=report, timings=timer.t,
                  caps=ps.caps, triangles=(ps.V, ps.F))


# ----------------------------------------------------------------------------- skeleton command
def write_skeleton_vtp(path: str | Path, sk: Skeleton) -> None:
    """Skeleton as VTK polydata lines (one line per segment) with a MaximumInscribedSphereRadius
    point array (as VMTK centrelines, so `read_skeleton` reads it back), written atomically."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

    from vesselhex.io.atomic import atomic_path

    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(sk.points, dtype=np.float64), deep=True))
    e = np.asarray(sk.edges, dtype=np.int64)
    lines = vtk.vtkCellArray()
    lines.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 2 * len(e) + 1, 2, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(e.ravel()), deep=True))
    pd = vtk.vtkPolyData()
    pd.SetPoints(pts)
    pd.SetLines(lines)
    rad = numpy_to_vtk(np.ascontiguousarray(sk.radii, dtype=np.float64), deep=True)
    rad.SetName("MaximumInscribedSphereRadius")
    pd.GetPointData().AddArray(rad)
    with atomic_path(path) as tmp:
        w = vtk.vtkXMLPolyDataWriter()
        w.SetFileName(str(tmp))
        w.SetInputData(pd)
        w.SetDataModeToAscii()
        if not w.Write():
            raise OSError(f"{path}: VTK could not write the file")


def skeleton_command(args, con) -> int:
    """`vesselhex skeleton SURFACE -o SKELETON.json [--spacing S] [--scale S]`: writes the
    skeleton JSON and a .vtp polyline beside it (same name, .vtp)."""
    from vesselhex.pipeline import Timer
    from vesselhex.skeleton.readers import write_skeleton_json

    out = Path(args.output)
    if out.suffix.lower() != ".json":
        raise OptionError(f"{out}: the skeleton output must end in .json (a .vtp is written beside it)")
    if not (np.isfinite(args.scale) and args.scale > 0):
        raise OptionError(f"--scale must be a positive number, got {args.scale}")
    if not args.spacing > 0:
        raise OptionError(f"--spacing must be > 0, got {args.spacing}")
    src = Path(args.input)
    if not src.exists():
        raise InputError(f"{src}: no such file")
    timer = Timer()
    with timer("read"):
        ps = prepare(src, args.scale)
    with timer("skeleton"):
        sk = extract(ps, spacing=args.spacing)
        cap_term = match_caps(sk, ps.caps)
        sk = _with_inlet(sk, ps.caps, cap_term, BlockOptions())
    vtp = out.with_suffix(".vtp")
    write_skeleton_vtp(vtp, sk)
    write_skeleton_json(out, sk)
    con.say(f"skeleton  {sk.n_points} points, {len(sk.edges)} segments, {len(sk.terminals())} terminals, "
            f"{len(sk.junctions())} junctions; radius {sk.radii.min():.4g} to {sk.radii.max():.4g}")
    con.say("time      " + "  ".join(f"{k} {v:.2f}s" for k, v in timer.t.items()))
    con.say(f"wrote     {out}")
    con.say(f"wrote     {vtp}")
    return 0

"""Command-line interface: vesselhex mesh | skeleton | quality | render | demo | synth.

User mistakes (missing or garbled files, invalid skeletons, unsupported options) print one line
`vesselhex: error: ...` and exit with status 2; no traceback, no half-written output.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path


from vesselhex import __version__
from vesselhex.errors import VesselhexError

EXIT_USER = 2
EXIT_INVALID_MESH = 3  # the mesh was written, but some elements have (or are not proven free of) a non-positive Jacobian


# ----------------------------------------------------------------------------- output helpers
class Console:
    def __init__(self, quiet: bool = False, verbose: bool = False, json_mode: bool = False):
        self.quiet = quiet or json_mode
        self.verbose = verbose and not self.quiet
        self.json_mode = json_mode

    def say(self, *msg) -> None:
        if not self.quiet:
            print(*msg, file=sys.stderr if self.json_mode else sys.stdout, flush=True)

    def detail(self, *msg) -> None:
        if self.verbose:
            print(*msg, flush=True)

    def progress(self):
        """A generate_mesh progress callback drawing a tqdm bar on stderr (not when quiet)."""
        if self.quiet or not sys.stderr.isatty():
            return None
        from tqdm import tqdm

        state = {"bar": None, "phase": None, "t0": time.perf_counter()}

        def cb(phase: str, fraction: float) -> None:
            if state["bar"] is None and time.perf_counter() - state["t0"] < 0.5:
                return  # short runs: no bar
            if state["bar"] is None:
                state["bar"] = tqdm(total=1000, desc="mesh", unit="‰", leave=False, file=sys.stderr,
                                    bar_format="{desc}: {bar} {percentage:3.0f}% [{elapsed}]")
            from vesselhex.mesh.generate import PHASES
            k = PHASES.index(phase) if phase in PHASES else 0
            done = int(1000 * (k + fraction) / len(PHASES))
            bar = state["bar"]
            bar.set_description(f"mesh ({phase})")
            bar.update(max(0, done - bar.n))
            if phase == PHASES[-1] and fraction >= 1.0:
                bar.close()

        return cb


def _warning_line(message, category, filename, lineno, file=None, line=None):
    print(f"vesselhex: warning: {message}", file=sys.stderr)


def _fmt_quality(s: dict) -> str:
    return (f"min {s['min']:.3f}  5% {s['p5']:.3f}  median {s['median']:.3f}  "
            f"invalid (<= 0) {s['n_invalid']}")


def _names(names: list[str], most: int = 8) -> str:
    """Group names joined by commas; a long list (a tree's outlets) shortened in its middle."""
    if len(names) <= most:
        return ", ".join(names)
    return ", ".join(names[:most - 2]) + f", ... {names[-1]} ({len(names)} groups)"


def _capture_line(cp: dict) -> str:
    return (f"capture   {cp['captured']} of the {cp['points_over']:,d} input points the wall missed by > "
            f"{cp['tol']:g} r taken by moving {cp['nodes_moved']:,d} nodes (up to {cp['max_move']:.3g} r); "
            f"{cp['still_over']:,d} left, max {cp['max_after']:.3g} r")


def print_summary(con: Console, summary: dict, outputs: list[str]) -> None:
    from vesselhex.fidelity import describe

    sj = summary["scaled_jacobian"]
    lines = [
        f"blocks    {summary['blocks']:>12,d}",
        f"elements  {summary['elements']:>12,d}   (order {summary['order']})",
        f"nodes     {summary['nodes']:>12,d}",
        f"scaled Jacobian   {_fmt_quality(sj)}",
        f"minJ/maxJ         {_fmt_quality(summary['jacobian_ratio'])}",
        *([f"det J bound       {summary['n_not_proven_valid']} element(s) not proven valid "
           "(Bezier lower bound of det J <= 0, gmsh's minDetJac criterion)"]
          if summary.get("n_not_proven_valid") else []),
        *([f"fidelity  {describe(summary['fidelity'])}"] if "fidelity" in summary else []),
        *([_capture_line(summary["capture"])] if summary.get("capture", {}).get("points_over") else []),
        "groups    volume: " + _names(summary["groups"]["volume"])
        + "; boundary: " + _names(summary["groups"]["boundary"]),
        "time      " + "  ".join(f"{k} {v:.2f}s" for k, v in summary["timings_s"].items())
        + f"  (total {sum(summary['timings_s'].values()):.2f}s, peak memory {summary['peak_memory_mb']:.0f} MB)",
    ]
    for o in outputs:
        lines.append(f"wrote     {o}")
    con.say("\n".join(lines))


def write_outputs(result, out: Path | None, vtu: Path | None, msh_version: str, binary: bool) -> list[str]:
    from vesselhex.io.msh import write_msh
    from vesselhex.io.vtu import write_vtu
    from vesselhex.quality import scaled_jacobian

    written = []
    t0 = time.perf_counter()
    if out is not None:
        if out.suffix.lower() == ".vtu":
            vtu, out = out, None
        elif out.suffix.lower() != ".msh":
            raise VesselhexError(f"{out}: output must end in .msh or .vtu")
    if out is not None:
        write_msh(out, result.mesh, version=msh_version, binary=binary)
        written.append(str(out))
    if vtu is not None:
        sj = scaled_jacobian(result.mesh)
        write_vtu(vtu, result.mesh, {"scaled_jacobian": sj, "block_id": result.mesh.cell_block,
                                     "region": result.mesh.regions()})
        written.append(str(vtu))
    result.timings["write"] = time.perf_counter() - t0
    return written


# ----------------------------------------------------------------------------- commands
def _block_options(args):
    from vesselhex.blocks.build import BlockOptions

    return BlockOptions(spacing=args.spacing, inlet=args.inlet)


def cmd_mesh(args, con: Console) -> int:
    from vesselhex.pipeline import mesh_file

    result = mesh_file(args.input, order=args.order, n_el=args.n_el, level=args.level,
                       block_options=_block_options(args), scale=args.scale, skeleton_path=args.skeleton,
                       retry=args.retry, capture=args.capture,
                       progress=con.progress())
    outputs = write_outputs(result, Path(args.output) if args.output else None,
                            Path(args.vtu) if args.vtu else None, args.msh_version, args.binary)
    if args.pictures:
        outputs += _pictures(result, Path(args.pictures), con)
    summary = report_run(con, args, result, outputs)
    if not args.json:
        _details(con, result)
    return EXIT_INVALID_MESH if summary["scaled_jacobian"]["n_invalid"] or summary.get("n_not_proven_valid") else 0


def report_run(con: Console, args, result, outputs: list[str]) -> dict:
    """The run's summary: JSON on stdout with --json, else the one-screen text summary."""
    summary = result.summary()
    summary["outputs"] = outputs
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print_summary(con, summary, outputs)
    return summary


def _details(con: Console, result) -> None:
    """--verbose: how the block structure was chosen and the skeleton it came from."""
    sk = result.skeleton
    con.detail(f"skeleton  {sk.n_points} points, {len(sk.edges)} segments, {len(sk.junctions())} junctions, "
               f"{len(sk.terminals())} terminals; radii {sk.radii.min():.4g} .. {sk.radii.max():.4g}")
    info = result.report.get("block_variant")
    if info:
        tried = ", ".join("failed" if bad is None else f"{bad} invalid (min SJ {q:.3f})" for bad, q in info["tried"])
        con.detail(f"blocks    variant {info['variant']} kept; tried: {tried}")
        if info.get("untangled"):
            u = info["untangled"]
            con.detail(f"untangle  {u['before']} folded element(s) -> {u['after']}, {u['moved']} nodes moved")
    rt = result.report.get("fidelity_retry")
    if rt:
        if "failed" in rt:
            con.detail(f"retry     {rt['tried']} (the input was missed by > 0.1 r): failed, {rt['failed']}")
        else:
            b, a = rt["before"], rt["after"]
            con.detail(f"retry     {rt['tried']} (the input was missed by > 0.1 r): {b['samples_over']} samples "
                       f"over, max {b['max']:.3g} r -> {a['samples_over']}, {a['max']:.3g} r; "
                       f"{'kept' if rt['kept'] else 'not kept'}")
    caps = result.blocks.cap_names
    con.detail("caps      " + ", ".join(f"{n} r={r:.4g}" for n, r in zip(caps, result.blocks.cap_radius)))


def _pictures(result, out_dir: Path, con: Console) -> list[str]:
    from vesselhex.plots import quality_histogram
    from vesselhex.quality import scaled_jacobian
    from vesselhex.render import render_all

    t0 = time.perf_counter()
    sj = scaled_jacobian(result.mesh)
    paths = render_all(out_dir, skeleton=result.skeleton, surface=result.triangles, blocks=result.blocks,
                       mesh=result.mesh, values=sj)
    hist = out_dir / "quality_histogram.png"
    quality_histogram(sj, hist, title="scaled Jacobian")
    result.timings["pictures"] = time.perf_counter() - t0
    return [str(p) for p in paths.values()] + [str(hist)]


def cmd_demo(args, con: Console) -> int:
    from vesselhex.pipeline import mesh_skeleton
    from vesselhex.skeleton.readers import write_skeleton_json
    from vesselhex.skeleton.synthetic import aortic_arch

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    sk = aortic_arch()
    con.say(f"vesselhex demo: aortic arch with three supra-aortic branches "
            f"({sk.n_points} skeleton points), order {args.order}, {args.n_el} elements per block edge")
    result = mesh_skeleton(sk, order=args.order, n_el=args.n_el, progress=con.progress())
    outputs = []
    write_skeleton_json(out / "skeleton.json", sk, units="mm")
    outputs.append(str(out / "skeleton.json"))
    if not args.pictures_only:
        outputs += write_outputs(result, out / "aortic_arch.msh", out / "aortic_arch.vtu", "4.1", False)
    if not args.no_pictures:
        try:
            outputs += _pictures(result, out, con)
        except VesselhexError as exc:
            con.say(f"vesselhex: note: pictures skipped ({exc})")
    report_run(con, args, result, outputs)
    if not args.json:
        if args.pictures_only:
            con.say(f"\nThe pictures are in {out.resolve()}/")
        else:
            con.say(f"\nEverything is in {out.resolve()}/ — open aortic_arch.msh in gmsh or aortic_arch.vtu in ParaView.")
    return 0


def cmd_quality(args, con: Console) -> int:
    from vesselhex.io.readers import read_hex_mesh
    from vesselhex.quality import quality_report

    kw = {"ref": args.ref} if args.ref is not None else {}
    mesh = read_hex_mesh(args.mesh, **kw)
    report = quality_report(mesh)
    report["file"] = str(args.mesh)
    other = None
    if args.compare:
        other = read_hex_mesh(args.compare, **kw)
        report["compare"] = quality_report(other)
        report["compare"]["file"] = str(args.compare)
    if args.histogram:
        from vesselhex.plots import quality_histogram
        from vesselhex.quality import scaled_jacobian

        sj = scaled_jacobian(mesh)
        cmp = scaled_jacobian(other) if other is not None else None
        drawn = quality_histogram(sj, args.histogram, compare=cmp,
                                  labels=(Path(args.mesh).name, Path(args.compare).name if args.compare else "other"))
        report["histogram_png"] = str(args.histogram)
        report["histogram_png_bins"] = {"edges": [float(e) for e in drawn["edges"]],
                                        "counts": [int(c) for c in drawn["counts"]]}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for rep in [report] + ([report["compare"]] if "compare" in report else []):
        con.say(f"{rep['file']}: {rep['n_cells']:,d} hexahedra of order {rep['order']}")
        con.say(f"  scaled Jacobian   {_fmt_quality(rep['scaled_jacobian'])}")
        con.say(f"  minJ/maxJ         {_fmt_quality(rep['jacobian_ratio'])}")
        if "det_jacobian_bound" in rep:
            con.say(f"  det J bound       {rep['det_jacobian_bound']['n_not_positive']} element(s) not proven valid "
                    "(Bezier lower bound of det J <= 0, gmsh's minDetJac criterion)")
    if args.histogram:
        con.say(f"wrote {args.histogram}")
    return 0


def cmd_skeleton(args, con: Console) -> int:
    from vesselhex.surface_pipeline import skeleton_command

    return skeleton_command(args, con)


def cmd_render(args, con: Console) -> int:
    from vesselhex.pipeline import mesh_file

    result = mesh_file(args.input, order=args.order, n_el=args.n_el, level=args.level,
                       block_options=_block_options(args), scale=args.scale, progress=con.progress())
    paths = _pictures(result, Path(args.output), con)
    if args.json:
        summary = result.summary()
        summary["outputs"] = paths
        print(json.dumps(summary, indent=2))
        return 0
    for p in paths:
        con.say(f"wrote {p}")
    return 0


def cmd_synth(args, con: Console) -> int:
    if args.kind != "dissection":
        raise VesselhexError(f"unknown synthetic case {args.kind!r} (available: dissection)")
    from vesselhex.synth.dissection import DissectionParams, generate_dissection, write_dissection

    params = DissectionParams(seed=args.seed)
    if args.aspect is not None:
        if not args.aspect >= 1.0:
            raise VesselhexError(f"--aspect must be >= 1, got {args.aspect}")
        params = _replace(params, aspect_range=(min(1.05, args.aspect), args.aspect))
    if args.span is not None:
        params = _replace(params, span_range=(min(params.span_range[0], args.span), args.span))
    paths = write_dissection(args.output, params)
    outputs = [str(p) for p in paths.values()]
    if args.mesh:
        from vesselhex.dissection import mesh_dissection
        from vesselhex.io.msh import write_msh
        from vesselhex.quality import quality_report

        t0 = time.perf_counter()
        mesh = mesh_dissection(generate_dissection(params), order=args.order, n_el=args.n_el)
        out = Path(args.output) / "dissection.msh"
        write_msh(out, mesh, version="4.1", binary=True)
        outputs.append(str(out))
        rep = quality_report(mesh)
        con.say(f"dissection mesh: {mesh.n_cells:,d} hexahedra of order {mesh.order}, {mesh.n_points:,d} nodes, "
                f"groups {', '.join(mesh.region_names.values())} + {', '.join(mesh.tag_names.values())} "
                f"({time.perf_counter() - t0:.1f}s)")
        con.say(f"  scaled Jacobian   {_fmt_quality(rep['scaled_jacobian'])}")
    for p in outputs:
        con.say(f"wrote {p}")
    return 0


def _replace(params, **kw):
    import dataclasses

    fields = {f.name for f in dataclasses.fields(params)}
    for k in kw:
        if k not in fields:
            raise VesselhexError(f"option {k} is not supported by this generator")
    return dataclasses.replace(params, **kw)


# ----------------------------------------------------------------------------- parser
def _add_mesh_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--order", "-p", type=int, default=2,
                   help="polynomial order of the hexahedra, 1 (linear) to 9 (default 2)")
    p.add_argument("--n-el", "-n", type=int, default=2, dest="n_el",
                   help="elements per block edge: each block becomes n_el^3 elements (default 2)")
    p.add_argument("--level", type=float, default=0.25,
                   help="skeleton input: iso-value c of the convolution field, 0 < c < 2; smaller follows "
                        "the radii more tightly (default 0.25)")
    p.add_argument("--spacing", type=float, default=2.0,
                   help="largest distance between cross-sections along a vessel, in local radii (default 2)")
    p.add_argument("--inlet", type=int, default=None,
                   help="skeleton point id of the inlet (default: the terminal of largest radius)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply input coordinates by this factor (unit conversion, e.g. 1000 for m -> mm)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="vesselhex",
        description="Fully hexahedral, block-structured, higher-order meshes of blood vessels.")
    ap.add_argument("--version", action="version", version=f"vesselhex {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", "-q", action="store_true",
                        help="print nothing on stdout, no progress bar; errors still go to stderr")
    common.add_argument("--verbose", "-v", action="store_true", help="print more detail")
    common.add_argument("--json", action="store_true", help="print a machine-readable JSON summary on stdout")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    m = sub.add_parser("mesh", parents=[common], help="mesh a skeleton or a vessel surface",
                       description="Mesh a vessel skeleton (.json, .swc, SynthAorta SkeletonNodes_<i>.bin, VMTK "
                                   "centreline .vtp) or a triangulated surface (.stl, .obj, .ply, .vtp, .vtk); "
                                   "the kind of input is told by itself.")
    m.add_argument("input", help="skeleton or surface file")
    m.add_argument("-o", "--output", default=None, help="output mesh: .msh (gmsh) or .vtu (VTK)")
    m.add_argument("--vtu", default=None, help="also write a VTK .vtu (Lagrange hexahedra, cell data)")
    m.add_argument("--msh-version", default="4.1", choices=["4.1", "2.2"], help="gmsh file version (default 4.1)")
    m.add_argument("--binary", action="store_true", help="write binary .msh instead of ASCII")
    m.add_argument("--skeleton", default=None, help="surface input: use this skeleton instead of extracting one")
    m.add_argument("--no-retry", action="store_false", dest="retry",
                   help="surface input: where the mesh misses the surface by more than 0.1 local radii, do "
                        "not mesh once more with four block layers per junction half-tube (by default that "
                        "mesh is kept when it misses less and is as valid)")
    m.add_argument("--no-capture", action="store_false", dest="capture",
                   help="surface input: do not move wall nodes onto the points of the surface (sharp crests, "
                        "spike vertices) that the mesh wall misses by more than 0.09 local radii (by default "
                        "a node near each is moved onto it, along the surface, wherever every element "
                        "touched stays valid)")
    m.add_argument("--pictures", default=None, metavar="DIR",
                   help="also write skeleton.png, blocks.png, mesh.png, cut.png (1600x1200) and "
                        "quality_histogram.png (1600x1000) into DIR (needs the viz extra)")
    _add_mesh_options(m)
    m.set_defaults(func=cmd_mesh)

    s = sub.add_parser("skeleton", parents=[common], help="extract a skeleton from a vessel surface",
                       description="Extract the centreline skeleton of a triangulated vessel surface by mesh "
                                   "contraction, with radii, terminals at the open ends and degree-3 junctions.")
    s.add_argument("input", help="surface file (.stl, .obj, .ply, .vtp, .vtk)")
    s.add_argument("-o", "--output", required=True, help="skeleton .json (a .vtp polyline is written beside it)")
    s.add_argument("--spacing", type=float, default=1.0, help="distance between skeleton points, in local radii")
    s.add_argument("--scale", type=float, default=1.0, help="multiply coordinates by this factor")
    s.set_defaults(func=cmd_skeleton)

    q = sub.add_parser("quality", parents=[common], help="quality of any hexahedral mesh",
                       description="Scaled Jacobian and minJ/maxJ of a hexahedral mesh: .msh (2.2/4.1, any order), "
                                   ".vtu, or SynthAorta raw MeshNodes_<i>.bin (with --ref).")
    q.add_argument("mesh", help="mesh file")
    q.add_argument("--ref", type=int, default=None, metavar="R",
                   help="SynthAorta raw meshes: elements per block edge, 1, 2, 4 or 8 (default 8)")
    q.add_argument("--histogram", default=None, metavar="PNG",
                   help="draw the scaled-Jacobian histogram (1600x1000 PNG, the median marked, invalid "
                        "elements in red)")
    q.add_argument("--compare", default=None, metavar="MESH",
                   help="also report a second mesh, and draw it beside the first in the histogram (in %%)")
    q.set_defaults(func=cmd_quality)

    r = sub.add_parser("render", parents=[common], help="pictures of skeleton, blocks, mesh and a cut",
                       description="Mesh the input (no mesh file is written) and write skeleton.png, blocks.png, mesh.png, "
                                   "cut.png and quality_histogram.png into DIR (needs the viz extra).")
    r.add_argument("input", help="skeleton or surface file")
    r.add_argument("-o", "--output", required=True, metavar="DIR", help="folder for the pictures")
    _add_mesh_options(r)
    r.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", parents=[common], help="mesh the built-in aortic arch",
                       description="Mesh the built-in synthetic aortic arch with three supra-aortic branches and "
                                   "write mesh files, pictures and a quality histogram into one folder.")
    d.add_argument("-o", "--output", default="vesselhex-demo", metavar="DIR", help="output folder")
    d.add_argument("--order", "-p", type=int, default=3, help="polynomial order (default 3)")
    d.add_argument("--n-el", "-n", type=int, default=2, dest="n_el", help="elements per block edge (default 2)")
    d.add_argument("--no-pictures", action="store_true", help="skip the pictures")
    d.add_argument("--pictures-only", action="store_true",
                   help="write the pictures and skeleton.json but no mesh files (docs/make_docs.py uses this)")
    d.set_defaults(func=cmd_demo)

    y = sub.add_parser("synth", parents=[common], help="write synthetic test geometries",
                       description="Write synthetic vessels, e.g. a dissected aorta (true and false lumen).")
    y.add_argument("kind", help="what to generate: dissection")
    y.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    y.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    y.add_argument("--aspect", type=float, default=None, help="largest true-lumen aspect ratio (default 4)")
    y.add_argument("--span", type=float, default=None, help="largest false-lumen angular span in degrees (default 270)")
    y.add_argument("--mesh", action="store_true", help="also mesh both lumina into DIR/dissection.msh "
                   "(groups true_lumen, false_lumen, their walls and caps)")
    y.add_argument("--order", "-p", type=int, default=2, help="with --mesh: polynomial order (default 2)")
    y.add_argument("--n-el", "-n", type=int, default=1, dest="n_el", help="with --mesh: elements per block edge")
    y.set_defaults(func=cmd_synth)
    return ap


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_USER
    con = Console(quiet=args.quiet, verbose=args.verbose, json_mode=args.json)
    warnings.showwarning = _warning_line
    if con.quiet:
        warnings.simplefilter("ignore")
    try:
        return int(args.func(args, con) or 0)
    except VesselhexError as exc:
        print(f"vesselhex: error: {exc}", file=sys.stderr)
        return EXIT_USER
    except KeyboardInterrupt:
        print("vesselhex: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `vesselhex quality m.msh --json | head`
        sys.stdout = None
        return 0


if __name__ == "__main__":
    sys.exit(main())

"""Regenerate the README pictures in docs/ by running the demo (`make docs`).

    .venv/bin/python docs/make_docs.py [--out docs] [--width 1200]

Runs `vesselhex demo --pictures-only` (the built-in aortic arch, order 3, 2 elements per block
edge) into a temporary folder, then copies its five pictures here, scaled down to `--width`
pixels (Lanczos; the demo renders at 1600 px wide, so lines and text come out smooth) and saved
as optimised PNG. Prints the demo's own summary, its wall time and each picture's size.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

PICTURES = ("skeleton.png", "blocks.png", "mesh.png", "cut.png", "quality_histogram.png")
HERE = Path(__file__).resolve().parent


def shrink_png(src: Path, dst: Path, width: int) -> tuple[int, int]:
    """Copy the PNG `src` to `dst`, scaled to `width` pixels wide (aspect kept, never enlarged).
    Returns the new (width, height)."""
    from PIL import Image

    from vesselhex.io.atomic import atomic_path

    with Image.open(src) as im:
        im = im.convert("RGB")
        if im.width > width:
            im = im.resize((width, round(im.height * width / im.width)), Image.Resampling.LANCZOS)
        with atomic_path(dst) as tmp:
            im.save(tmp, format="PNG", optimize=True)
        return im.size


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE, help="folder for the pictures (default: docs/)")
    ap.add_argument("--width", type=int, default=1200, help="picture width in pixels (default 1200)")
    args = ap.parse_args(argv)
    if args.width < 200:
        ap.error("--width must be at least 200 pixels")

    from vesselhex.cli import main as vesselhex

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="vesselhex-docs-") as tmp:
        t0 = time.perf_counter()
        rc = vesselhex(["demo", "-o", tmp, "--pictures-only"])
        wall = time.perf_counter() - t0
        if rc != 0:
            print(f"make_docs: the demo failed (exit code {rc})", file=sys.stderr)
            return rc
        missing = [p for p in PICTURES if not (Path(tmp) / p).is_file()]
        if missing:
            print(f"make_docs: the demo wrote no {', '.join(missing)}", file=sys.stderr)
            return 1
        print(f"\ndemo wall time {wall:.1f} s")
        for name in PICTURES:
            w, h = shrink_png(Path(tmp) / name, args.out / name, args.width)
            kb = (args.out / name).stat().st_size / 1024
            print(f"docs picture {args.out / name}: {w}x{h}, {kb:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

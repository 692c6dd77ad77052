"""Run every bench/*.py script in turn (default options) and print its output.

Run: .venv/bin/python bench/run_all.py [NAME ...]   (names without .py restrict the set)
Exit status: the number of scripts that failed.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str]) -> int:
    scripts = sorted(p for p in HERE.glob("*.py") if p.name != Path(__file__).name)
    if argv:
        scripts = [p for p in scripts if p.stem in argv or p.name in argv]
    failed = []
    for p in scripts:
        print(f"==== {p.name}", flush=True)
        t0 = time.perf_counter()
        code = subprocess.call([sys.executable, str(p)], cwd=HERE.parent)
        print(f"==== {p.name}: {'ok' if code == 0 else f'FAILED (exit {code})'} in {time.perf_counter() - t0:.1f} s\n",
              flush=True)
        if code:
            failed.append(p.name)
    print(f"{len(scripts) - len(failed)} of {len(scripts)} benchmarks ran" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return len(failed)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

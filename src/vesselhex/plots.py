"""Quality histograms (matplotlib, Agg backend: no display needed).

The histogram follows the style of the method paper's Figure 7: scaled-Jacobian values binned over
[-1, 1] with coarse bins below 0.5 and finer bins above, each bar labelled with its count and
percentage, the median marked by a vertical line, and the number of invalid elements stated.

Bins are right-closed, (a, b], so that the first bin [-1, 0] holds exactly the invalid (<= 0)
elements; values below -1 count in the first bin, values above 1 (round-off) in the last, and
non-finite values (degenerate elements) count as invalid, in the first bin.
The bars sit at equal widths side by side; the x axis is piecewise linear between the bin edges,
so the median line is drawn at its true value on that axis.
"""
from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from vesselhex.errors import InputError, OptionError
from vesselhex.io.atomic import atomic_path

#: Default bin edges: coarse below 0.5, finer over [0.5, 1].
BIN_EDGES = np.array([-1.0, 0.0, 0.25, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0])

_COLOURS = ("#3b6fb6", "#e0873a")  # this mesh, other mesh
_INVALID_COLOUR = "#c0392b"


def bin_counts(values: np.ndarray, edges: np.ndarray = BIN_EDGES) -> np.ndarray:
    """(len(edges)-1,) int64 counts of `values` in right-closed bins (a, b]; the first bin also
    takes everything <= edges[1] (including values < edges[0] and NaN), the last everything above."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = np.where(np.isfinite(v), v, -np.inf)
    idx = np.searchsorted(edges, v, side="left") - 1
    idx = np.clip(idx, 0, len(edges) - 2)
    return np.bincount(idx, minlength=len(edges) - 1).astype(np.int64)


def axis_position(value: float | np.ndarray, edges: np.ndarray = BIN_EDGES) -> np.ndarray:
    """Position on the histogram's x axis (bin i spans [i, i+1]) of a quality value: piecewise
    linear between bin edges, clamped to the axis."""
    return np.interp(value, edges, np.arange(len(edges), dtype=np.float64))


def _finite_median(v: np.ndarray) -> float:
    # Degenerate (non-finite) elements rank as the worst, like in the bins.
    return float(np.median(np.where(np.isfinite(v), v, -np.inf))) if v.size else float("nan")


def _fmt_edge(e: float) -> str:
    return f"{e:g}"


def quality_histogram(
    values: np.ndarray,
    path: str | os.PathLike,
    *,
    compare: np.ndarray | None = None,
    labels: Sequence[str] = ("this mesh", "other"),
    title: str | None = None,
    size: tuple[int, int] = (1600, 1000),
    dpi: int = 200,
    edges: np.ndarray | None = None,
    metric: str = "scaled Jacobian",
) -> dict:
    """Draw a histogram of per-element quality `values` (ne,) to the PNG `path`.

    compare: optional second mesh's values; both are then drawn as percentages, side by side.
    size: image size in pixels (width, height), exactly; dpi sets the text scale.
    Returns {"edges": (nbins+1,), "counts": (nbins,) int, "median": float, "median_x": axis
    position of the median line, "invalid": int, "n": int, and "compare_*" for the second mesh}.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    edges = BIN_EDGES if edges is None else np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise OptionError("histogram bin edges must be an increasing sequence of at least 2 values")
    w, h = (int(size[0]), int(size[1]))
    if w < 200 or h < 150:
        raise OptionError(f"histogram size {w}x{h} is too small (need at least 200x150 pixels)")

    series = [np.asarray(values, dtype=np.float64).ravel()]
    if compare is not None:
        series.append(np.asarray(compare, dtype=np.float64).ravel())
    if any(s.size == 0 for s in series):
        raise InputError("quality histogram: no element values to plot")

    nb = edges.size - 1
    counts = [bin_counts(s, edges) for s in series]
    medians = [_finite_median(s) for s in series]
    invalid = [int(np.count_nonzero(~(s > 0))) for s in series]  # NaN counts as invalid
    as_percent = compare is not None

    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    k = len(series)
    bar_w = 0.8 / k
    ymax = 0.0
    text_small = 5.5 if k == 1 else 4.5
    for s_i, (c, s) in enumerate(zip(counts, series)):
        pct = 100.0 * c / s.size
        y = pct if as_percent else c.astype(np.float64)
        x = np.arange(nb) + 0.5 + (s_i - (k - 1) / 2) * bar_w
        colours = [_COLOURS[s_i % 2]] * nb
        bars = ax.bar(x, y, width=bar_w * 0.95, color=colours, edgecolor="white", linewidth=0.5,
                      label=f"{labels[s_i]} ({s.size:,} elements)" if k > 1 else None, zorder=2)
        if edges[0] < 0 < edges[-1]:
            # Invalid bins (entirely <= 0) in red, whichever mesh they belong to.
            for b, hi in zip(bars, edges[1:]):
                if hi <= 0:
                    b.set_color(_INVALID_COLOUR if c[0] else colours[0])
        for xi, yi, ci, pi in zip(x, y, c, pct):
            if ci == 0:
                continue
            ptxt = f"{pi:.1f}%" if pi >= 0.05 else "<0.1%"
            txt = ptxt if as_percent else f"{ci:,}\n{ptxt}"
            ax.annotate(txt, (xi, yi), xytext=(0, 2), textcoords="offset points", ha="center",
                        va="bottom", fontsize=text_small, zorder=4)
        ymax = max(ymax, float(y.max()))

    ax.set_ylim(0, ymax * 1.25 if ymax > 0 else 1)
    ax.set_xlim(0, nb)
    ax.set_xticks(np.arange(nb + 1), [_fmt_edge(e) for e in edges], fontsize=6)
    ax.tick_params(axis="y", labelsize=6)
    ax.set_xlabel(f"{metric} (bins (a, b]; 1 = ideal, <= 0 = invalid)", fontsize=7)
    ax.set_ylabel("elements [%]" if as_percent else "elements", fontsize=7)
    ax.grid(axis="y", color="#dddddd", linewidth=0.5, zorder=0)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)

    median_x = [float(axis_position(m, edges)) for m in medians]
    line_styles = ("-", "--")
    for s_i, (mx, m) in enumerate(zip(median_x, medians)):
        colour = "#222222" if k == 1 else _COLOURS[s_i % 2]
        ax.axvline(mx, color=colour, linestyle=line_styles[s_i % 2], linewidth=1.0, zorder=3)
        ax.annotate(f"median {m:.3f}", (mx, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(-3, -4 - 9 * s_i), textcoords="offset points", ha="right", va="top",
                    fontsize=6, color=colour, zorder=5,
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.8))

    lines = []
    for s_i, s in enumerate(series):
        name = f"{labels[s_i]}: " if k > 1 else ""
        fin = s[np.isfinite(s)]
        vmin = f"{fin.min():.3f}" if fin.size else "n/a"
        state = "all valid" if invalid[s_i] == 0 else f"{invalid[s_i]:,} INVALID (\u2264 0)"
        lines.append(f"{name}{s.size:,} elements, {state}, min {vmin}, median {medians[s_i]:.3f}")
    head = title if title is not None else f"{metric} histogram"
    ax.set_title(head, fontsize=8, pad=4 + 8 * k)
    ax.text(0.5, 1.0, "\n".join(lines), transform=ax.transAxes, ha="center", va="bottom",
            fontsize=5.5, color=_INVALID_COLOUR if any(invalid) else "#444444")
    if k > 1:
        from matplotlib.patches import Patch

        handles = [Patch(color=_COLOURS[i % 2], label=f"{labels[i]} ({series[i].size:,} elements)")
                   for i in range(k)]
        ax.legend(handles=handles, loc="upper left", fontsize=6, frameon=False)
    fig.tight_layout(pad=0.6)

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    _check_png_size(path, (w, h))

    out = {"edges": edges.copy(), "counts": counts[0], "median": medians[0],
           "median_x": median_x[0], "invalid": invalid[0], "n": int(series[0].size),
           "path": str(path)}
    if k > 1:
        out.update(compare_counts=counts[1], compare_median=medians[1],
                   compare_median_x=median_x[1], compare_invalid=invalid[1],
                   compare_n=int(series[1].size))
    return out


def _check_png_size(path: str | os.PathLike, size: tuple[int, int]) -> None:
    """Matplotlib rounds figsize*dpi; fix a 1-pixel mismatch by padding/cropping with white."""
    from PIL import Image

    with Image.open(path) as im:
        if im.size == tuple(size):
            return
        canvas = Image.new(im.mode, size, "white")
        canvas.paste(im.crop((0, 0, min(im.size[0], size[0]), min(im.size[1], size[1]))))
    with atomic_path(path) as tmp:
        canvas.save(tmp, format="PNG")

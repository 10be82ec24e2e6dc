"""The speed–accuracy trade-off plot: reconstruction time (log scale) against an accuracy figure.

One series per curve (a scan of a sweep, a swept setting of the benchmark), each point labelled with its
setting. Drawn on matplotlib's Agg canvas (no pyplot state, no window, no Qt) and written under a
temporary name, then moved into place. ``nlos-lab sweep`` draws its ``tradeoff.png`` with it
(:func:`nlos_lab.reconstruct.sweep.plot_tradeoff`), and ``bench/tradeoff.py`` draws ``docs/tradeoff.png``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

#: one point of a series: (reconstruction time in s, the plotted figure, its label)
Point = tuple[float, float, str]


def draw_tradeoff(series: dict[str, list[Point]], path, *, y_label: str, title: str,
                  x_label: str = "reconstruction time, s (log scale)", lines: bool = False) -> Path | None:
    """Draw ``series`` (name → points) into the PNG ``path``; ``lines`` joins each series' points in their
    order (a swept setting). Points without a positive time or a finite value are left out; None when no
    point is left (nothing is written)."""
    kept = {name: [(t, y, label) for t, y, label in points if _finite(t) and t > 0 and _finite(y)]
            for name, points in series.items()}
    kept = {name: points for name, points in kept.items() if points}
    if not kept:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(8, 5), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for name, points in kept.items():
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        ax.plot(xs, ys, "o-" if lines else "o", label=name)
        for x, y, label in points:
            ax.annotate(label, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(FuncFormatter(_one_two_five))      # 0.2, 0.5, 2, 5 …: readable, not crowded
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _one_two_five(value, _position) -> str:
    if value <= 0:
        return ""
    mantissa = round(value / 10 ** math.floor(math.log10(value)), 6)
    return f"{value:g}" if mantissa in (1, 2, 5) else ""


def _finite(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)

"""Pareto fronts of two costs to minimise (settling time against control effort), per family.

A point is on the front of a set when no other point of the set is at least as good in both costs
and better in one. The studies of ``configs/studies/`` draw, per controller family, the points
of a sweep and their front, and ask whose front is the overall one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["pareto_front", "front_table", "plot_fronts"]


def pareto_front(x: Sequence[float], y: Sequence[float]) -> list[int]:
    """Indices of the non-dominated points of ``(x[i], y[i])`` (both minimised), in increasing ``x``.

    Points with a missing or non-finite cost (``None``, NaN: e.g. "not settled") are never on the
    front. Ties (the same ``(x, y)`` twice) keep the first.
    """
    pts = [(float(a), float(b), i) for i, (a, b) in enumerate(zip(x, y)) if _finite(a) and _finite(b)]
    pts.sort(key=lambda p: (p[0], p[1], p[2]))
    front, best_y = [], math.inf
    for _, b, i in pts:
        if b < best_y:
            front.append(i)
            best_y = b
    return front


def _finite(v) -> bool:
    return v is not None and math.isfinite(float(v))


def front_table(rows: Sequence[Mapping], family: str, x: str, y: str, keys: Sequence[str]) -> list[dict]:
    """For each family, its front (rows on it, with ``keys``); ``overall``: whether the row is also on the
    front of all families together."""
    all_front = set(pareto_front([r.get(x) for r in rows], [r.get(y) for r in rows]))
    out = []
    for fam in dict.fromkeys(r[family] for r in rows):
        idx = [i for i, r in enumerate(rows) if r[family] == fam]
        for j in pareto_front([rows[i].get(x) for i in idx], [rows[i].get(y) for i in idx]):
            r = rows[idx[j]]
            out.append(
                {family: fam, x: r[x], y: r[y], **{k: r.get(k) for k in keys}, "overall": idx[j] in all_front}
            )
    return out


def plot_fronts(
    rows: Sequence[Mapping],
    family: str,
    x: str,
    y: str,
    path: Path,
    *,
    title: str = "",
    xlabel: str | None = None,
    ylabel: str | None = None,
) -> None:
    """Scatter every row's ``(x, y)`` by family, each family's front as a line; saved to ``path``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.add_subplot()
    for fam in dict.fromkeys(r[family] for r in rows):
        sub = [r for r in rows if r[family] == fam and _finite(r.get(x)) and _finite(r.get(y))]
        if not sub:
            continue
        xs, ys = np.array([r[x] for r in sub], float), np.array([r[y] for r in sub], float)
        (line,) = ax.plot(xs, ys, "o", alpha=0.35, ms=4)
        f = pareto_front(xs, ys)
        ax.plot(xs[f], ys[f], "-o", color=line.get_color(), ms=5, label=f"{fam} ({len(sub)} points)")
    ax.set_xlabel(xlabel or x)
    ax.set_ylabel(ylabel or y)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no point with both costs finite", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)

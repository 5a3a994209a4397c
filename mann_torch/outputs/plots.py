r"""Matplotlib figures of the paper's kind (Sec. 5, Figs. 2--7).

* :func:`plot_response` -- ``y(t)`` with ``y_d`` around the abrupt changes, one curve per
  controller (Figs. 2, 4, 6).
* :func:`plot_memory` -- hidden-layer values ``q_i(j)`` with the memory read scaled by
  ``1/c_w``, ``M_{i,r}(j)/c_w``, around a change (Figs. 3, 7).
* :func:`plot_error_log` -- ``|e_1|`` on a log scale with the settling band.

The figures are built with the object-oriented API (:class:`matplotlib.figure.Figure`, no
``pyplot``): no GUI backend and no global state, so they are safe on headless machines and
in threads. Each function saves one image (its format, PNG, PDF, SVG or any other matplotlib
writes, taken from the suffix), and the same figure in each of ``extra_formats`` beside it, and
returns its path. Curves are labelled by ``labels`` (names for a reader, e.g. ``"MANN"``; the
trajectories' keys by default) and told apart by colour, line style and sparse markers, so that
curves lying on each other stay visible; the legend sits below the panels.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .._util import check_int as _check_int
from ..errors import ConfigError
from ..solve.trajectory import Trajectory, check_unbatched, to_numpy

__all__ = ["plot_response", "plot_memory", "plot_error_log"]

#: Seconds shown before a change and after it in the default windows of :func:`plot_response`.
PRE_CHANGE_S = 1.0
POST_CHANGE_S = 8.0
#: Relative settling band of the paper ("within 0.1 % error"): ``|e_1| <= 0.001 |y_d|``.
RELATIVE_BAND = 1e-3

#: Seconds after a change shown by the inset of :func:`plot_response` (and 10 % of that before).
INSET_S = 1.0

_CHANGE_LINE = dict(color="0.45", linestyle=":", linewidth=1.0)
_REF_LINE = dict(color="black", linestyle="--", linewidth=1.0)
#: Line styles and markers cycled over the controllers (with the colours), so coinciding curves
#: stay visible: the k-th curve gets colour ``C<k>``, ``_STYLES[k % 4]`` and ``_MARKERS[k % 6]``.
_STYLES = ("-", (0, (6, 2)), "-.", (0, (1, 1.5)))
_MARKERS = ("o", "s", "^", "D", "v", "x")


#: Markers per curve and panel (evenly spaced in time).
N_MARKERS = 10


def _curve(ax, t: np.ndarray, v: np.ndarray, k: int, label: str | None, a: float, b: float) -> None:
    """Plot the ``k``-th curve (0-based) over ``[a, b]``: colour, line style and ``N_MARKERS``
    markers evenly spaced in time, those of successive curves offset so that they do not hide
    each other."""
    m = _window_mask(t, a, b)
    tm, vm = t[m], v[m]
    step = (b - a) / N_MARKERS
    marks = np.unique(np.searchsorted(tm, a + step * (np.arange(N_MARKERS) + 0.5 + (k % 6) / 6 - 0.5)))
    ax.plot(
        tm,
        vm,
        label=label,
        color=f"C{k % 10}",
        linestyle=_STYLES[k % len(_STYLES)],
        marker=_MARKERS[k % len(_MARKERS)],
        markevery=[int(i) for i in marks if i < len(tm)],
        markersize=4.5,
        markerfacecolor="none",
        linewidth=1.3,
    )


# -- public functions ----------------------------------------------------------------------------
def plot_response(
    trajectories: Mapping[str, Trajectory],
    change_times,
    path,
    *,
    windows=None,
    labels: Mapping[str, str] | None = None,
    inset: bool = True,
    extra_formats: Sequence[str] = (),
    dpi: int = 120,
) -> Path:
    r"""Plant output ``y = x_1`` and reference ``y_d`` around the abrupt changes (Figs. 2, 4, 6).

    One panel per time window; in each panel every controller is one curve labelled by
    ``labels`` (module docstring), ``y_d`` is dashed and the change times are dotted vertical
    lines. With ``inset``, each panel holding a change gets an inset zoomed on the first
    ``INSET_S`` seconds after its first change (where the curves lie closest), placed where the
    curves are not: below them after a dip, above after a rise.

    Default windows (``windows=None``), with the changes ``c_1 < c_2 < ...`` strictly inside
    the horizon ``[t_0, t_end]``:

    * no change: the whole horizon;
    * one change: ``[c_1 - 1, c_1 + 8]``;
    * two or more: ``[c_1 - 1, min(c_2 + 8, c_3)]`` ("around the first two changes") and, with
      three or more, ``[c_last - 1, c_last + 8]`` ("around the last change"),

    each clipped to the horizon (the constants are ``PRE_CHANGE_S`` and ``POST_CHANGE_S``).

    Parameters
    ----------
    trajectories : Mapping[str, Trajectory]
        Controller name to an unbatched trajectory (``t (T,)``, ``x, x_d (T, n)``).
    change_times : Sequence[float] or None
        The abrupt-change times (s); ``None`` takes the first trajectory's ``change_times``.
    path : str or os.PathLike
        Output file; its suffix picks the format (``.png``). Missing parent directories are
        created.
    windows : Sequence[tuple[float, float]], optional
        ``(t_start, t_end)`` of each panel, in seconds, ``t_start < t_end``.
    labels : Mapping[str, str], optional
        Legend label of each controller (default: its key); keys among those of ``trajectories``.
    inset : bool, default True
        Draw the zoomed insets.
    extra_formats : Sequence[str], default ()
        Further formats (``"pdf"``, ``"svg"``, ...) to save the figure in, beside ``path``.
    dpi : int, default 120
        Resolution of the saved image (of raster formats).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ConfigError
        (a ``ValueError``) for a bad argument; the message names it.
    """
    trajs = _check_trajectories(trajectories, "trajectories")
    first = next(iter(trajs.values()))
    changes = _check_change_times(change_times, first)
    path = _check_path(path)
    extra = _check_formats(extra_formats)
    names = _check_labels(labels, trajs)
    dpi = _check_int(dpi, "dpi", minimum=1)
    if not isinstance(inset, bool):
        raise ConfigError(f"inset: expected True or False, got {inset!r}", key="inset")
    t_lo, t_hi = _horizon(trajs)
    wins = _default_windows(changes, t_lo, t_hi) if windows is None else _check_windows(windows, t_lo, t_hi)

    curves = {name: (to_numpy(traj.t), to_numpy(traj.y)) for name, traj in trajs.items()}
    t_ref, yd = to_numpy(first.t), to_numpy(first.y_d)
    fig = Figure(figsize=(6.0 * len(wins), 4.6), layout="constrained")
    axes = fig.subplots(1, len(wins), squeeze=False)[0]
    for ax, (a, b) in zip(axes, wins):
        for k, (name, (t, y)) in enumerate(curves.items()):
            _curve(ax, t, y, k, names[name], a, b)
        m = _window_mask(t_ref, a, b)
        ax.plot(t_ref[m], yd[m], label=r"$y_d$", **_REF_LINE)
        inside = [c for c in changes if a <= c <= b]
        for k, c in enumerate(inside):
            ax.axvline(c, label="change" if k == 0 else None, **_CHANGE_LINE)
        ax.set_xlim(a, b)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(r"$y$")
        where = ", ".join(f"{c:g}" for c in inside)
        ax.set_title(
            f"around the change{'s' if len(inside) > 1 else ''} at t = {where} s"
            if inside
            else f"t in [{a:g}, {b:g}] s"
        )
        ax.grid(True, alpha=0.3)
        if inset and inside:
            _inset(ax, curves, (t_ref, yd), inside[0], b)
    _legend_below(fig, axes[0])
    fig.suptitle(r"System response $y$ and reference $y_d$")
    return _save(fig, path, dpi, extra)


def _inset(ax, curves: Mapping[str, tuple], ref: tuple, c: float, b: float) -> None:
    """An inset of ``ax`` zoomed on ``[c - INSET_S / 10, min(c + INSET_S, b)]``, away from the curves."""
    a1, b1 = c - INSET_S / 10, min(c + INSET_S, b)
    lo, hi, below = math.inf, -math.inf, 0.0
    for t, y in curves.values():
        m = (t >= a1) & (t <= b1) & np.isfinite(y)
        if m.any():
            lo, hi = min(lo, float(y[m].min())), max(hi, float(y[m].max()))
    t_ref, yd = ref
    m = (t_ref >= a1) & (t_ref <= b1)
    if not (math.isfinite(lo) and hi > lo) or not m.any():
        return
    for t, y in curves.values():  # a dip (curves below y_d) puts the inset below, a rise above
        w = (t >= a1) & (t <= b1) & np.isfinite(y)
        below += float(np.sum(y[w] - np.interp(t[w], t_ref, yd)))
    pad = 0.06 * (hi - lo)
    box = [0.5, 0.08, 0.46, 0.42] if below < 0 else [0.5, 0.5, 0.46, 0.42]
    axins = ax.inset_axes(box)
    for k, (t, y) in enumerate(curves.values()):
        _curve(axins, t, y, k, None, a1, b1)
    w = _window_mask(t_ref, a1, b1)
    axins.plot(t_ref[w], yd[w], **_REF_LINE)
    axins.axvline(c, **_CHANGE_LINE)
    axins.set_xlim(a1, b1)
    axins.set_ylim(lo - pad, hi + pad)
    axins.tick_params(labelsize="x-small")
    axins.grid(True, alpha=0.3)
    ax.indicate_inset_zoom(axins, edgecolor="0.4")


def _legend_below(fig: Figure, ax) -> None:
    """One legend for the figure, below the panels (it never hides a curve)."""
    handles, names = ax.get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncol=min(len(names), 4), fontsize="small")


def plot_memory(
    trajectory: Trajectory,
    t_change: float,
    path,
    *,
    c_w: float,
    step: int = 1,
    units: Sequence[int] = (2, 3),
    window=5.0,
    compare: Mapping[str, Trajectory] | None = None,
    label: str = "MANN",
    extra_formats: Sequence[str] = (),
    dpi: int = 120,
) -> Path:
    r"""Hidden-layer values and the scaled memory read around a change (Figs. 3, 7).

    Top row, one panel per hidden unit ``j`` in ``units``: ``q_i(j)`` (solid) and
    ``M_{i,r}(j)/c_w`` (dashed) of ``trajectory`` for step ``i = step``, where

    .. math::

        q_i = \sigma(\hat V_i^\top x_{i,e}), \qquad M_{i,r} = \mu_i z_i

    (eqs. queryvec, memoryread). With ``c_w = 0`` the raw ``M_{i,r}(j)`` is drawn and labelled
    so. With ``compare``, a second row overlays their ``q_i(j)``, one curve each (the paper's
    bottom row: the ``c_w = 0`` controller; the plain NN fits as well), told apart by colour,
    line style and markers: controllers without a written memory have nearly the same hidden
    layer, and one row holds them all. Units are 1-based as in the paper.

    Parameters
    ----------
    trajectory : Trajectory
        Unbatched trajectory of a controller with memory at ``step``: ``q[step-1]`` and
        ``M_r[step-1]`` of shape ``(T, N)``.
    t_change : float
        The change (s) to centre on (the paper: the third one); inside the trajectory's horizon.
    path : str or os.PathLike
        Output file (``.png``); missing parent directories are created.
    c_w : float
        The controller's memory write constant, ``>= 0``.
    step : int, default 1
        Backstepping step ``i``, ``1 <= i <= n``.
    units : Sequence[int], default (2, 3)
        Hidden units ``j``, ``1 <= j <= N``.
    window : float or tuple[float, float], default 5.0
        A number ``w > 0`` shows ``[t_change - w/4, t_change + w]``; a pair ``(before, after)``
        of non-negative seconds shows ``[t_change - before, t_change + after]``.
    compare : Mapping[str, Trajectory], optional
        Curve label (e.g. ``"MANN-w (c_w = 0)"``) to an unbatched trajectory with ``q[step-1]``.
    label : str, default "MANN"
        Name of ``trajectory`` in the panel titles.
    extra_formats : Sequence[str], default ()
        Further formats (``"pdf"``, ``"svg"``, ...) to save the figure in, beside ``path``.
    dpi : int, default 120
        Resolution of the saved image (of raster formats).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ConfigError
        (a ``ValueError``) for a bad argument; the message names it.
    """
    traj = check_unbatched(trajectory, "trajectory")
    cmp = {} if compare is None else _check_trajectories(compare, "compare")
    path = _check_path(path)
    extra = _check_formats(extra_formats)
    dpi = _check_int(dpi, "dpi", minimum=1)
    c_w = _check_real(c_w, "c_w", minimum=0.0)
    n = traj.x.shape[-1]
    step = _check_int(step, "step", minimum=1)
    if step > n:
        raise ConfigError(f"step: expected 1 <= step <= n = {n}, got {step}", key="step")
    q = _step_signal(traj, "q", step, "trajectory")
    M = _step_signal(
        traj,
        "M_r",
        step,
        "trajectory",
        hint=" (no memory at this step: a plain NN controller belongs in compare)",
    )
    N = q.shape[-1]
    units = _check_units(units, N)
    t_change = _check_real(t_change, "t_change")
    t = to_numpy(traj.t)
    if not t[0] <= t_change <= t[-1]:
        raise ConfigError(
            f"t_change: expected a time inside the trajectory's horizon [{t[0]:g}, {t[-1]:g}] s, "
            f"got {t_change:g}",
            key="t_change",
        )
    a, b = _memory_window(window, t_change)
    cmp_q = {name: _step_signal(tr, "q", step, f"compare[{name!r}]") for name, tr in cmp.items()}
    for name, qc in cmp_q.items():
        if qc.shape[-1] < max(units):
            raise ConfigError(
                f"compare[{name!r}]: q_{step} has N = {qc.shape[-1]} units, units asks for {max(units)}",
                key="compare",
            )

    rows = 2 if cmp else 1
    fig = Figure(figsize=(5.5 * len(units), 3.6 * rows), layout="constrained")
    axes = fig.subplots(rows, len(units), squeeze=False)
    i = step

    def m_label(j: int) -> str:
        return rf"$M_{{{i},r}}({j})/c_w$" if c_w > 0 else rf"$M_{{{i},r}}({j})$ (raw, $c_w = 0$)"

    qn, Mn = to_numpy(q), to_numpy(M)
    if c_w > 0:
        Mn = Mn / c_w
    mask = _window_mask(t, a, b)
    for col, j in enumerate(units):
        ax = axes[0, col]
        ax.plot(t[mask], qn[mask, j - 1], label=rf"$q_{{{i}}}({j})$", linewidth=1.4)
        ax.plot(t[mask], Mn[mask, j - 1], label=m_label(j), linestyle="--", linewidth=1.4)
        ax.set_title(rf"{label}: $q_{{{i}}}({j})$ and " + m_label(j))
    for k, (name, tr) in enumerate(cmp.items()):
        tc, qc = to_numpy(tr.t), to_numpy(cmp_q[name])
        for col, j in enumerate(units):
            _curve(axes[1, col], tc, qc[:, j - 1], k, name, a, b)
    for col, j in enumerate(units[: len(units) if cmp else 0]):
        axes[1, col].set_title(rf"$q_{{{i}}}({j})$ without a written memory")
    for ax in axes.flat:
        ax.axvline(t_change, label="change", **_CHANGE_LINE)
        ax.set_xlim(a, b)
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
    for ax in axes[0]:
        ax.legend(loc="best", fontsize="small")
    if cmp:
        _legend_below(fig, axes[1, 0])
    fig.suptitle(f"Hidden layer and memory read of step {i} around the change at t = {t_change:g} s")
    return _save(fig, path, dpi, extra)


def plot_error_log(
    trajectories: Mapping[str, Trajectory],
    change_times,
    path,
    *,
    band=None,
    labels: Mapping[str, str] | None = None,
    extra_formats: Sequence[str] = (),
    dpi: int = 120,
) -> Path:
    r"""Tracking error ``|e_1| = |y - y_d|`` on a log scale with the settling band.

    The band is the horizontal line ``|e_1| = band``; by default the paper's "0.1 % error",
    ``band = 0.001 |y_d|`` (drawn as a curve when ``y_d`` varies, omitted when ``y_d = 0``).
    Change times are dotted vertical lines. Points where ``e_1 = 0`` are not drawn.

    Parameters
    ----------
    trajectories : Mapping[str, Trajectory]
        Controller name to an unbatched trajectory (``t (T,)``, ``e (T, n)``).
    change_times : Sequence[float] or None
        Abrupt-change times (s); ``None`` takes the first trajectory's ``change_times``.
    path : str or os.PathLike
        Output file (``.png``); missing parent directories are created.
    band : float, optional
        Absolute settling band, ``> 0``.
    labels : Mapping[str, str], optional
        Legend label of each controller (default: its key).
    extra_formats : Sequence[str], default ()
        Further formats (``"pdf"``, ``"svg"``, ...) to save the figure in, beside ``path``.
    dpi : int, default 120
        Resolution of the saved image (of raster formats).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ConfigError
        (a ``ValueError``) for a bad argument; the message names it.
    """
    trajs = _check_trajectories(trajectories, "trajectories")
    first = next(iter(trajs.values()))
    changes = _check_change_times(change_times, first)
    path = _check_path(path)
    extra = _check_formats(extra_formats)
    names = _check_labels(labels, trajs)
    dpi = _check_int(dpi, "dpi", minimum=1)
    if band is not None:
        band = _check_real(band, "band")
        if not band > 0:
            raise ConfigError(f"band: expected a value > 0, got {band:g}", key="band")

    fig = Figure(figsize=(10.0, 4.8), layout="constrained")
    ax = fig.subplots()
    t_lo, t_hi = _horizon(trajs)
    for k, (name, traj) in enumerate(trajs.items()):
        _curve(ax, to_numpy(traj.t), np.abs(to_numpy(traj.e)[:, 0]), k, names[name], t_lo, t_hi)
    ax.set_yscale("log", nonpositive="mask")
    if band is not None:
        ax.axhline(band, color="tab:red", linestyle="--", linewidth=1.0, label=f"band {band:.3g}")
    else:
        t, yd = to_numpy(first.t), np.abs(to_numpy(first.y_d))
        finite = yd[np.isfinite(yd)]
        if finite.size and finite.max() > 0:
            if np.allclose(finite, finite[0]):
                ax.axhline(
                    RELATIVE_BAND * finite[0],
                    color="tab:red",
                    linestyle="--",
                    linewidth=1.0,
                    label=rf"band $0.1\,\%\,|y_d|$ = {RELATIVE_BAND * finite[0]:.3g}",
                )
            else:
                ax.plot(
                    t,
                    RELATIVE_BAND * yd,
                    color="tab:red",
                    linestyle="--",
                    linewidth=1.0,
                    label=r"band $0.1\,\%\,|y_d(t)|$",
                )
    for k, c in enumerate(changes):
        ax.axvline(c, label="change" if k == 0 else None, **_CHANGE_LINE)
    ax.set_xlim(t_lo, t_hi)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$|e_1|$")
    ax.set_title(r"Tracking error $|e_1| = |y - y_d|$")
    ax.grid(True, which="both", alpha=0.25)
    _legend_below(fig, ax)
    return _save(fig, path, dpi, extra)


# -- helpers -------------------------------------------------------------------------------------
def _window_mask(t: np.ndarray, a: float, b: float) -> np.ndarray:
    """Points in ``[a, b]`` plus one neighbour on each side, so curves reach the panel edges."""
    inside = (t >= a) & (t <= b)
    idx = np.nonzero(inside)[0]
    if idx.size:
        inside[max(idx[0] - 1, 0)] = True
        inside[min(idx[-1] + 1, len(t) - 1)] = True
    return inside


def _horizon(trajs: Mapping[str, Trajectory]) -> tuple[float, float]:
    return (min(float(tr.t[0]) for tr in trajs.values()), max(float(tr.t[-1]) for tr in trajs.values()))


def _default_windows(changes: list[float], t_lo: float, t_hi: float) -> list[tuple[float, float]]:
    cs = [c for c in changes if t_lo < c < t_hi]

    def clip(a, b):
        return (max(a, t_lo), min(b, t_hi))

    if not cs:
        return [(t_lo, t_hi)]
    if len(cs) == 1:
        return [clip(cs[0] - PRE_CHANGE_S, cs[0] + POST_CHANGE_S)]
    end = cs[1] + POST_CHANGE_S if len(cs) == 2 else min(cs[1] + POST_CHANGE_S, cs[2])
    wins = [clip(cs[0] - PRE_CHANGE_S, end)]
    if len(cs) >= 3:
        wins.append(clip(cs[-1] - PRE_CHANGE_S, cs[-1] + POST_CHANGE_S))
    return wins


def _memory_window(window, t_change: float) -> tuple[float, float]:
    if isinstance(window, (tuple, list)):
        if len(window) != 2:
            raise ConfigError(
                f"window: expected a number or a pair (before, after), got {window!r}", key="window"
            )
        before = _check_real(window[0], "window")
        after = _check_real(window[1], "window")
        if before < 0 or after < 0 or before + after <= 0:
            raise ConfigError(
                f"window: expected (before, after) >= 0, not both 0, got {window!r}", key="window"
            )
        return t_change - before, t_change + after
    w = _check_real(window, "window")
    if not w > 0:
        raise ConfigError(f"window: expected a value > 0, got {w:g}", key="window")
    return t_change - w / 4, t_change + w


def _check_path(path) -> Path:
    if isinstance(path, bytes) or not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise ConfigError(
            f"path: expected a non-empty file path (str or os.PathLike), got {path!r}", key="path"
        )
    p = Path(path)
    fmt = p.suffix.lower().lstrip(".")
    supported = Figure().canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ConfigError(
            f"path: expected a file name ending in an image suffix ({', '.join(sorted(supported))}), "
            f"got {str(p)!r}",
            key="path",
        )
    if p.is_dir():
        raise ConfigError(f"path: {str(p)!r} is a directory", key="path")
    return p


def _save(fig: Figure, path: Path, dpi: int, extra: Sequence[str] = ()) -> Path:
    """Save ``fig`` as ``path`` and once more per extra format, as ``path`` with that suffix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    for fmt in extra:
        other = path.with_suffix("." + fmt)
        if other != path:
            fig.savefig(other, dpi=dpi)
    return path


def _check_formats(formats) -> list[str]:
    """``extra_formats``: a sequence of image formats matplotlib writes (``"pdf"``, ``"svg"``, ...)."""
    supported = Figure().canvas.get_supported_filetypes()
    if isinstance(formats, (str, bytes)) or not isinstance(formats, Sequence):
        raise ConfigError(
            f"extra_formats: expected a sequence of formats such as ('pdf', 'svg'), got {formats!r}",
            key="extra_formats",
        )
    out = []
    for f in formats:
        if not isinstance(f, str) or f.lower().lstrip(".") not in supported:
            raise ConfigError(
                f"extra_formats: expected formats among {', '.join(sorted(supported))}, got {f!r}",
                key="extra_formats",
            )
        out.append(f.lower().lstrip("."))
    return out


def _check_labels(labels, trajs: Mapping[str, Trajectory]) -> dict[str, str]:
    """Each controller's legend label: ``labels[name]``, or ``name`` where not given."""
    if labels is None:
        return {name: name for name in trajs}
    if not isinstance(labels, Mapping):
        raise ConfigError(
            f"labels: expected a mapping name -> label, got {type(labels).__name__}", key="labels"
        )
    extra = sorted(set(labels) - set(trajs), key=str)
    if extra:
        raise ConfigError(
            f"labels: unknown name(s) {extra}; expected names from trajectories {sorted(trajs)}", key="labels"
        )
    out = {}
    for name in trajs:
        v = labels.get(name, name)
        if not isinstance(v, str) or not v:
            raise ConfigError(f"labels[{name!r}]: expected a non-empty str, got {v!r}", key="labels")
        out[name] = v
    return out


def _check_trajectories(trajectories, arg: str) -> dict[str, Trajectory]:
    if not isinstance(trajectories, Mapping) or not trajectories:
        raise ConfigError(
            f"{arg}: expected a non-empty mapping name -> Trajectory, got {type(trajectories).__name__}",
            key=arg,
        )
    out = {}
    for name, traj in trajectories.items():
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{arg}: expected non-empty string names, got {name!r}", key=arg)
        out[name] = check_unbatched(traj, f"{arg}[{name!r}]")
    return out


def _check_change_times(change_times, first: Trajectory) -> list[float]:
    if change_times is None:
        change_times = first.change_times
    if isinstance(change_times, (str, bytes)) or not isinstance(change_times, Sequence):
        if hasattr(change_times, "tolist"):
            change_times = change_times.tolist()
        else:
            raise ConfigError(
                f"change_times: expected a sequence of times (s), got {type(change_times).__name__}",
                key="change_times",
            )
    out = [_check_real(c, "change_times") for c in change_times]
    return sorted(out)


def _check_windows(windows, t_lo: float, t_hi: float) -> list[tuple[float, float]]:
    if isinstance(windows, (str, bytes)) or not isinstance(windows, Sequence) or not windows:
        raise ConfigError(
            f"windows: expected a non-empty sequence of (t_start, t_end) pairs, got {windows!r}",
            key="windows",
        )
    out = []
    for w in windows:
        if isinstance(w, (str, bytes)) or not isinstance(w, Sequence) or len(w) != 2:
            raise ConfigError(f"windows: expected (t_start, t_end) pairs, got {w!r}", key="windows")
        a, b = _check_real(w[0], "windows"), _check_real(w[1], "windows")
        if not a < b:
            raise ConfigError(f"windows: expected t_start < t_end, got {w!r}", key="windows")
        if b < t_lo or a > t_hi:
            raise ConfigError(
                f"windows: window {w!r} lies outside the trajectories' horizon [{t_lo:g}, {t_hi:g}] s",
                key="windows",
            )
        out.append((a, b))
    return out


def _check_units(units, N: int) -> list[int]:
    if isinstance(units, (str, bytes)) or not isinstance(units, Sequence) or not units:
        raise ConfigError(
            f"units: expected a non-empty sequence of 1-based hidden units, got {units!r}", key="units"
        )
    out = []
    for j in units:
        if isinstance(j, bool) or not isinstance(j, numbers.Integral) or not 1 <= j <= N:
            raise ConfigError(
                f"units: expected integers 1 <= j <= N = {N} (1-based as in the paper), got {j!r}",
                key="units",
            )
        out.append(int(j))
    return out


def _step_signal(traj: Trajectory, name: str, step: int, arg: str, hint: str = ""):
    lst = getattr(traj, name)
    v = lst[step - 1] if step - 1 < len(lst) else None
    if v is None:
        raise ConfigError(f"{arg}: {name}[{step - 1}] (step {step}) is None{hint}", key=arg)
    return v


def _check_real(v, arg: str, *, minimum: float | None = None) -> float:
    if hasattr(v, "item") and getattr(v, "ndim", 0) == 0:
        v = v.item()
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise ConfigError(f"{arg}: expected a finite number, got {v!r}", key=arg)
    if minimum is not None and v < minimum:
        raise ConfigError(f"{arg}: expected a value >= {minimum:g}, got {v!r}", key=arg)
    return float(v)

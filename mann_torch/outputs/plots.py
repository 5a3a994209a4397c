r"""Matplotlib figures of the paper's kind (Sec. 5, Figs. 2--7).

* :func:`plot_response` -- ``y(t)`` with ``y_d`` around the abrupt changes, one curve per
  controller (Figs. 2, 4, 6).
* :func:`plot_memory` -- hidden-layer values ``q_i(j)`` with the memory read scaled by
  ``1/c_w``, ``M_{i,r}(j)/c_w``, around a change (Figs. 3, 7).
* :func:`plot_error_log` -- ``|e_1|`` on a log scale with the settling band.

The figures are built with the object-oriented API (:class:`matplotlib.figure.Figure`, no
``pyplot``): no GUI backend and no global state, so they are safe on headless machines and
in threads. Each function saves one image (PNG by default, any format matplotlib writes is
taken from the suffix) and returns its path.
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

_CHANGE_LINE = dict(color="0.45", linestyle=":", linewidth=1.0)
_REF_LINE = dict(color="black", linestyle="--", linewidth=1.0)
#: Line styles cycled over the controllers (with the colours), so coinciding curves stay visible.
_STYLES = ("-", (0, (6, 2)), "-.", (0, (1, 1.5)))


# -- public functions ----------------------------------------------------------------------------
def plot_response(
    trajectories: Mapping[str, Trajectory], change_times, path, *, windows=None, dpi: int = 120
) -> Path:
    r"""Plant output ``y = x_1`` and reference ``y_d`` around the abrupt changes (Figs. 2, 4, 6).

    One panel per time window; in each panel every controller is one curve labelled by its
    name (e.g. ``nn``, ``mann``, ``mann_cw0``), ``y_d`` is dashed and the change times are
    dotted vertical lines.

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
    dpi : int, default 120
        Resolution of the saved image.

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
    dpi = _check_int(dpi, "dpi", minimum=1)
    t_lo, t_hi = _horizon(trajs)
    wins = _default_windows(changes, t_lo, t_hi) if windows is None else _check_windows(windows, t_lo, t_hi)

    curves = {name: (to_numpy(traj.t), to_numpy(traj.y)) for name, traj in trajs.items()}
    t_ref, yd = to_numpy(first.t), to_numpy(first.y_d)
    fig = Figure(figsize=(6.0 * len(wins), 4.0), layout="constrained")
    axes = fig.subplots(1, len(wins), squeeze=False)[0]
    for ax, (a, b) in zip(axes, wins):
        for k, (name, (t, y)) in enumerate(curves.items()):
            m = _window_mask(t, a, b)
            ax.plot(t[m], y[m], label=name, linewidth=1.3, linestyle=_STYLES[k % len(_STYLES)])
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
    axes[0].legend(loc="best", fontsize="small")
    fig.suptitle(r"System response $y$ and reference $y_d$")
    return _save(fig, path, dpi)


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
    dpi: int = 120,
) -> Path:
    r"""Hidden-layer values and the scaled memory read around a change (Figs. 3, 7).

    Top row, one panel per hidden unit ``j`` in ``units``: ``q_i(j)`` (solid) and
    ``M_{i,r}(j)/c_w`` (dashed) of ``trajectory`` for step ``i = step``, where

    .. math::

        q_i = \sigma(\hat V_i^\top x_{i,e}), \qquad M_{i,r} = \mu_i z_i

    (eqs. queryvec, memoryread). With ``c_w = 0`` the raw ``M_{i,r}(j)`` is drawn and labelled
    so. Each entry of ``compare`` adds a row with its ``q_i(j)`` alone (the paper's bottom row:
    the ``c_w = 0`` controller; the plain NN fits as well). Units are 1-based as in the paper.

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
        Row label (e.g. ``"c_w = 0"``) to an unbatched trajectory with ``q[step-1]``.
    label : str, default "MANN"
        Name of ``trajectory`` in the panel titles.
    dpi : int, default 120
        Resolution of the saved image.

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

    rows = 1 + len(cmp)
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
    for row, (name, tr) in enumerate(cmp.items(), start=1):
        tc, qc = to_numpy(tr.t), to_numpy(cmp_q[name])
        mc = _window_mask(tc, a, b)
        for col, j in enumerate(units):
            ax = axes[row, col]
            ax.plot(tc[mc], qc[mc, j - 1], label=rf"$q_{{{i}}}({j})$", linewidth=1.4)
            ax.set_title(rf"{name}: $q_{{{i}}}({j})$")
    for ax in axes.flat:
        ax.axvline(t_change, label="change", **_CHANGE_LINE)
        ax.set_xlim(a, b)
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    fig.suptitle(f"Hidden layer and memory read of step {i} around the change at t = {t_change:g} s")
    return _save(fig, path, dpi)


def plot_error_log(
    trajectories: Mapping[str, Trajectory], change_times, path, *, band=None, dpi: int = 120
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
    dpi : int, default 120
        Resolution of the saved image.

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
    dpi = _check_int(dpi, "dpi", minimum=1)
    if band is not None:
        band = _check_real(band, "band")
        if not band > 0:
            raise ConfigError(f"band: expected a value > 0, got {band:g}", key="band")

    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    ax = fig.subplots()
    for k, (name, traj) in enumerate(trajs.items()):
        ax.plot(
            to_numpy(traj.t),
            np.abs(to_numpy(traj.e)[:, 0]),
            label=name,
            linewidth=1.2,
            linestyle=_STYLES[k % len(_STYLES)],
        )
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
    t_lo, t_hi = _horizon(trajs)
    ax.set_xlim(t_lo, t_hi)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$|e_1|$")
    ax.set_title(r"Tracking error $|e_1| = |y - y_d|$")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path, dpi)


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


def _save(fig: Figure, path: Path, dpi: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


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

r"""Write recorded :class:`~mann_torch.Trajectory` objects to TensorBoard.

One run (sub-directory of ``log_dir``) per controller, with two sub-runs for a dynamic memory.
The central view is the paper's Figs. 3 and 7: for every controller with a dynamic memory,
backstepping step ``i`` and hidden unit ``j``, one chart of the *Custom Scalars* dashboard overlays
the hidden-layer value and the memory read scaled by ``1/c_w``, in two colours (two runs), over the
whole run and zoomed on each change,

.. math::

    q_i = \sigma(\hat V_i^\top x_{i,e}), \qquad
    M_{i,r} = \mu_i z_i, \qquad \text{plotted: } q_i(j) \text{ and } M_{i,r}(j) / c_w ,

(eqs. queryvec, memoryread). The *Step* axis of every chart is the simulated time in
milliseconds; every chart title and every scalar's description says so.

:func:`write_tensorboard` writes them; :func:`change_windows` gives the zoomed windows.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
from tensorboard.compat.proto.tensor_pb2 import TensorProto
from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
from tensorboard.plugins.custom_scalar import layout_pb2
from tensorboard.plugins.custom_scalar import metadata as _cs_metadata
from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as _hparams_summaries

from .._util import check_int as _check_int
from ..errors import ConfigError
from ..layer import MEMORY_MODES
from ..solve.trajectory import Trajectory, check_unbatched, to_numpy

__all__ = ["write_tensorboard", "change_windows", "ChangeWindow"]

#: ``global_step`` per simulated second: a point at time ``t`` (s) is logged at step
#: ``round(STEPS_PER_SECOND * t)``, so TensorBoard's *Step* axis reads milliseconds.
STEPS_PER_SECOND = 1000

#: Hyperparameters ticked first (when they differ), in this order: what tells the runs apart.
HPARAMS_FIRST = ("memory", "c_w", "n_s")

#: Hyperparameters TensorBoard's HParams dashboard ticks (shows as columns) at most.
HPARAMS_TICKED = 5

#: The tag groups, prefixed so that TensorBoard's dashboards (which sort groups by name, and open
#: the Scalars dashboard's first three) show them in this order.
GROUPS = {
    "tracking": "1_tracking",
    "memory": "2_memory",
    "memory_at_changes": "3_memory_at_changes",
    "tracking_at_changes": "4_tracking_at_changes",
    "input": "5_input",
    "gains": "6_gains",
    "norms": "7_norms",
    "hidden": "8_hidden_layer",
    "time": "9_time",
}

#: The sub-runs of a controller with a dynamic memory, ``<controller>/<sub-run>``: the hidden layer
#: ``q_i`` and the memory read, ``M_{i,r} / c_w`` (or raw where ``c_w = 0``). TensorBoard colours
#: runs apart, so a memory chart's two curves differ in colour and the run list is their legend.
RUN_Q = "q"
RUN_M_OVER = "M_r_over_c_w"
RUN_M_RAW = "M_r_raw"

#: Seconds before and after a change shown by its zoomed views (cut at the next change).
ZOOM_BEFORE_S = 0.5
ZOOM_AFTER_S = 6.0

#: Relative tolerance of ``M_r == c_w q`` when the memory mode is inferred (float32 rounding).
STATIC_RTOL = 1e-5

_TIME_AXIS = "Step axis: simulated time in ms (step = round(1000 t), t in s)."
_T_MS = "vs t [ms]"
_RUN_NAME = re.compile(r"^[A-Za-z0-9_.+=-]+$")


def write_tensorboard(
    log_dir,
    trajectories: Mapping[str, Trajectory],
    *,
    c_w: Mapping[str, float],
    memory: Mapping[str, str] | None = None,
    hparams: Mapping[str, Mapping] | None = None,
    metrics: Mapping[str, Mapping[str, float | None]] | None = None,
    max_points: int = 1000,
    histogram_every: int | None = None,
    zoom: bool = True,
) -> dict[str, str]:
    r"""Write one TensorBoard run per controller, laid out to read at a glance.

    Each trajectory goes to ``log_dir/<name>``. Below, ``i`` is the backstepping step and
    ``j`` the hidden unit, both 1-based as in the paper; "NN i" is the network of step ``i``,
    which computes ``x_{i+1,d}`` (the last one, ``i = n``, computes ``u``). Per run:

    * **Scalars** (the *Time Series* and *Scalars* dashboards, all controllers overlaid per tag), in
      groups prefixed so that the dashboards, which sort groups by name, show them in reading order
      (``GROUPS``; the Scalars dashboard opens the first three): ``1_tracking/`` ``y``, ``y_d``,
      ``e_1..e_n``; ``4_tracking_at_changes/change_<k>_at_<t_k>s/`` the same, zoomed on each change
      (below); ``5_input/u``; ``6_gains/K_i`` and ``6_gains/K_i_minus_final``, ``K_i(t) - K_i(T)``
      (TensorBoard prints three significant digits on an axis, so the ticks of a gain of 30.1 that
      varies by 0.1 all read "30.1"; the difference has distinct ones); ``7_norms/W_hat_i``, ``V_hat_i``,
      ``mu_i`` (dynamic memory only); ``8_hidden_layer/q_i_j`` for every controller whose step
      records ``q``; ``9_time/t`` (seconds). Each tag's first event carries a description
      (``SummaryMetadata.summary_description``) naming the quantity and the time axis. Values are
      float32 tensor summaries, the form ``tf.summary.scalar`` writes (read them back with
      ``tensorboard.backend.event_processing.plugin_event_accumulator``).
    * **Memory sub-runs**, only for controllers with a *dynamic* memory: ``log_dir/<name>/q``
      (``RUN_Q``) holds the hidden layer ``q_i(j)`` and ``log_dir/<name>/M_r_over_c_w``
      (``RUN_M_OVER``) the read ``M_{i,r}(j)/c_w``, or ``log_dir/<name>/M_r_raw`` the raw read
      where the controller's ``c_w`` is 0 (division by zero), both under the same tag
      ``2_memory/<name>/step_<i>_unit_<j>`` (and ``3_memory_at_changes/<name>/change_<k>_at_<t_k>s/
      step_<i>_unit_<j>`` zoomed). TensorBoard colours runs apart, so the two curves of a memory
      chart have two colours, and the run list (``<name>/q``, ``<name>/M_r_over_c_w``) is their
      legend. The controller's name is in the tag because a custom-scalars chart selects tags, not
      runs: so each memory chart holds one controller's two curves. A static memory (``M_r = c_w
      q``, its ``M_r / c_w`` is ``q``) and a plain NN get no memory sub-runs.
    * **Zoomed views** (``zoom=True``): for each change ``t_c`` of the first trajectory strictly
      inside the horizon, the window ``[t_c - ZOOM_BEFORE_S, min(t_c + ZOOM_AFTER_S, next change)]``
      (:func:`change_windows`): the tracking and memory tags again, holding the window's points
      only (up to ``max_points`` of them), so that a chart of them spans the window alone.
    * **Custom-scalars layout**, the same in every run of one call (TensorBoard merges the
      runs' layouts and drops identical charts; each tag an anchored regular expression):
      ``tracking`` (``y`` with ``y_d``; ``e_1``), ``tracking, zoomed on each change`` (the same per
      window), then per dynamic controller with ``c_w > 0`` and step ``i`` the category ``memory of
      NN i (computes x_{i+1},d), <name> (runs <name>/q and <name>/M_r_over_c_w)`` with one chart per
      unit, ``<name>: q_i(j) and M_i,r(j)/c_w vs t [ms]`` (the paper's Figs. 3, 7), each followed
      by one category per change window, ``... zoomed on change <k> at t = <t_k> s, t in [a, b] s``;
      these start open for the first such controller and closed for the others (a category's
      ``closed``). For ``c_w = 0``: ``raw memory read of NN i (...), <name>, c_w = 0 (...)`` with
      charts of ``q_i(j)`` and the raw read, their scales being unrelated.
    * **HParams**: the flattened ``hparams[name]`` (nested keys joined with dots), plus
      ``controller`` (the run name), ``memory`` (the mode) and ``c_w`` unless given. Only the
      hyperparameters whose values *differ* between the runs of this call are logged
      (``controller`` always); constants shared by every run are left to the run's config. The
      dashboard ticks (shows as columns) five of them: ``memory``, ``c_w``, ``n_s``
      (``HPARAMS_FIRST``), then the others by name, ``controller`` last (the dashboard's first
      column names the run already). The experiment summary (the dashboard's columns) is the same
      in every run.
    * **Metrics**: each ``metrics[name][tag]`` is a scalar logged under ``tag`` *unchanged*,
      once, at the run's last step, and listed as a metric of the hparams dashboard. Name
      them ``<quantity>_<unit>/<where>`` so that the dashboards read without a legend, for
      example (the experiment runner's naming; ``k`` is the change's 1-based index, ``t_k``
      its time formatted with ``g``; errors are in the units of ``y``):

      - ``settling_time_s/change_<k>_at_<t_k>s``: settling time after change ``k`` (``None``
        for "not settled", logged as NaN);
      - ``peak_abs_e_1/change_<k>_at_<t_k>s``: peak ``|e_1|`` between change ``k`` and the
        next (the peak of ``table.md``);
      - ``iae_e_1/...``, ``ise_e_1/...``, ``itae_e_1/...``, ``step_info_rise_time_s/...``,
        ``step_info_settling_time_s/...``, ``step_info_overshoot_percent/...`` per change: the
        integral criteria and python-control's step_info characteristics
        (:data:`~mann_torch.outputs.metrics.WINDOW_SCALARS`);
      - ``peak_abs_e_1/after_first_change``: peak ``|e_1|`` from the first change to the end
        (the start transient, ``|y_d(0)|`` for ``x(0) = 0``, left out);
      - ``final_abs_e_1/at_<T>s``: ``|e_1|`` at the horizon ``T``;
      - ``peak_abs_u/<where>``, ``rms_u/<where>`` (``<where>`` a change window or ``whole_run``),
        ``total_variation_u/whole_run``: the control effort, in the units of ``u``;
      - ``W_hat_norm_drift/step_<i>_whole_run``, ``V_hat_norm_drift/step_<i>_whole_run``: the change
        of ``||W_hat_i||_F``, ``||V_hat_i||_F`` from ``t = 0`` to the end.
    * **Histograms** (opt-in): ``8_hidden_layer/q_i``, the ``N`` hidden-layer values, at every
      ``histogram_every``-th logged point and the last one.

    **Time axis.** ``global_step = round(1000 t)``: the simulated time in milliseconds
    (``STEPS_PER_SECOND``), said in every chart title (``vs t [ms]``) and scalar description.
    Output grids finer than one step are thinned to the first point of each step. Every
    event's ``walltime`` is the write time of the call plus the simulated time, so the
    *Relative* axis reads simulated time as well.

    **Subsampling.** With ``T > max_points`` output points, the logged indices are the union
    of: the first and the last point, the two points bracketing each change time (the last
    one before it and the first one at or after it, so a jump is drawn at its true time), and
    points evenly spaced in index filling the rest of the budget. At most ``max_points``
    points are logged per curve (if the change brackets alone overflow the budget, only the
    first, last and evenly spaced points are kept). TensorBoard's own server keeps 1000
    scalars per tag by default and downsamples at random beyond that, hence the default.

    Parameters
    ----------
    log_dir : str or os.PathLike
        Parent directory of the runs; created if missing. A run directory that already holds
        event files is refused (appending would duplicate steps).
    trajectories : Mapping[str, Trajectory]
        Controller name (the run name: letters, digits, ``_ . + = -``) to an *unbatched*
        trajectory (batch shape ``()``; use ``traj.select(b)`` for element ``b`` of a batch):
        ``t (T,)``, ``x, x_d, e, K (T, n)``, ``u (T,)``, norms ``(T, n)``, per step
        ``q[i-1], M_r[i-1] (T, N)`` (entries may be ``None``).
    c_w : Mapping[str, float]
        The memory write constant ``c_w >= 0`` of every controller (eq. memorywrite); keys
        exactly those of ``trajectories``.
    memory : Mapping[str, str], optional
        The memory mode of every controller, ``"dynamic"``, ``"static"`` or ``"off"`` (as in
        :class:`~mann_torch.BacksteppingMANN`); keys exactly those of ``trajectories``. Only
        ``"dynamic"`` controllers get memory charts. ``None`` infers each mode from its
        trajectory: ``"off"`` where no step records ``M_r``, ``"static"`` where every recorded
        ``M_r`` equals ``c_w q`` (to float32 rounding), else ``"dynamic"``. Pass it where known.
    hparams : Mapping[str, Mapping], optional
        Per controller, a (nested) mapping of hyperparameters. Values: bool, int, float, str;
        ``None``, NumPy/torch scalars and short lists/tuples of scalars are converted
        (to ``"None"``, a number, a string).
    metrics : Mapping[str, Mapping[str, float or None]], optional
        Per controller, a flat mapping tag -> final value (a real number; ``None``, e.g. "not
        settled", is logged as NaN). Tags are used as given (see **Metrics** above) and must
        not be one of the run's other tags.
    max_points : int, default 1000
        Most points logged per curve, ``>= 2``.
    histogram_every : int, optional
        Write ``8_hidden_layer/q_i`` histograms at every ``histogram_every``-th logged point (``>= 1``)
        and at the last one. ``None`` (the default) writes none: histograms of a few hidden
        units say less than the curves.
    zoom : bool, default True
        Write the views zoomed on each change window (above).

    Returns
    -------
    dict[str, str]
        Controller name to its run directory.

    Raises
    ------
    ConfigError
        (a ``ValueError``) for a bad argument; the message names it.
    """
    log_dir = _check_log_dir(log_dir)
    trajs = _check_trajectories(trajectories)
    cw = _check_c_w(c_w, trajs)
    modes = _check_memory(memory, trajs, cw)
    hp = _check_per_controller(hparams, trajs, "hparams")
    mt = _check_per_controller(metrics, trajs, "metrics")
    max_points = _check_int(max_points, "max_points", minimum=2)
    if histogram_every is not None:
        histogram_every = _check_int(histogram_every, "histogram_every", minimum=1)
    if not isinstance(zoom, bool):
        raise ConfigError(f"zoom: expected True or False, got {zoom!r}", key="zoom")

    t_lo = min(float(tr.t[0]) for tr in trajs.values())
    t_hi = max(float(tr.t[-1]) for tr in trajs.values())
    windows = change_windows(next(iter(trajs.values())).change_times, t_lo, t_hi) if zoom else []
    curves = {name: _curves(name, traj, modes[name], cw[name], windows) for name, traj in trajs.items()}
    flat_mt = {
        name: _metric_dict(name, mt.get(name), {s[0] for c in curves[name] for s in c.series})
        for name in trajs
    }
    flat_hp = _differing({name: _hparam_dict(name, cw[name], modes[name], hp.get(name)) for name in trajs})
    run_dirs = {name: os.path.join(log_dir, name) for name in trajs}
    for name, d in run_dirs.items():
        if os.path.isdir(d) and any(f.startswith("events.out.tfevents") for f in os.listdir(d)):
            raise ConfigError(
                f"log_dir: run directory {d!r} of controller {name!r} already holds TensorBoard "
                "event files; write to a fresh log_dir",
                key="log_dir",
            )

    layout = _custom_scalars_summary(_layout(trajs, modes, cw, windows))
    exp = _experiment_summary(flat_hp, flat_mt)
    t0_wall = time.time()
    for name, traj in trajs.items():
        subs = {c.run for c in curves[name] if c.run}
        for sub in sorted(subs):  # the memory sub-runs
            with SummaryWriter(log_dir=os.path.join(run_dirs[name], sub)) as writer:
                for c in curves[name]:
                    if c.run == sub:
                        _write_curves(writer, traj, c, max_points=max_points, t0_wall=t0_wall)
        with SummaryWriter(log_dir=run_dirs[name]) as writer:
            last = 0
            for c in curves[name]:
                if not c.run:
                    last = max(last, _write_curves(writer, traj, c, max_points=max_points, t0_wall=t0_wall))
            if histogram_every is not None:
                _write_histograms(writer, traj, histogram_every, max_points=max_points, t0_wall=t0_wall)
            writer.file_writer.add_summary(layout, 0)
            _write_hparams(writer, exp, flat_hp[name], flat_mt[name], step=last)
    return run_dirs


# -- time axis and subsampling -------------------------------------------------------------------
def _steps(t: np.ndarray) -> np.ndarray:
    """``global_step`` of each output time: simulated milliseconds."""
    return np.round(STEPS_PER_SECOND * t).astype(np.int64)


def _subsample(t: np.ndarray, change_times, max_points: int) -> np.ndarray:
    """Sorted output-grid indices to log (see :func:`write_tensorboard`), at most ``max_points``."""
    T = len(t)
    if max_points >= T:
        return np.arange(T)
    keep = {0, T - 1}
    for tc in change_times:
        if t[0] < tc <= t[-1]:
            after = int(np.searchsorted(t, tc, side="left"))
            keep.update((after - 1, after))
    if len(keep) > max_points:
        keep = {0, T - 1}
    spare = max_points - len(keep)
    even = np.round(np.linspace(0, T - 1, spare + 2)).astype(int)
    idx = np.union1d(np.fromiter(keep, dtype=int), even)
    assert len(idx) <= max_points
    return idx


def _logged(t: np.ndarray, change_times, max_points: int) -> np.ndarray:
    """The subsampled indices, thinned to the first point of each step (millisecond)."""
    idx = _subsample(t, change_times, max_points)
    _, first = np.unique(_steps(t[idx]), return_index=True)
    return idx[np.sort(first)]


# -- tags, descriptions and layout ---------------------------------------------------------------
def _computes(i: int, n: int) -> str:
    """What the network of step ``i`` of ``n`` computes (eqs. x2d, xk1d, u)."""
    return "computes u" if i == n else f"computes x_{i + 1},d"


def _exact(tag: str) -> str:
    """Custom-scalars charts match tags by regular-expression *search*: anchor the tag."""
    return "^" + re.escape(tag) + "$"


def _memory_steps(traj: Trajectory):
    """``(i, q_i (T, N), M_r_i (T, N) or None)`` for every step that records ``q``."""
    for k, q in enumerate(traj.q):
        if q is not None:
            M = traj.M_r[k] if k < len(traj.M_r) else None
            yield k + 1, q, M


@dataclass(frozen=True)
class ChangeWindow:
    """The zoomed view of change ``index`` (1-based) at ``t`` s: simulated times ``[start, end]``."""

    index: int
    t: float
    start: float
    end: float

    @property
    def name(self) -> str:
        """``change_<k>_at_<t>s``, as the run metrics name a change."""
        return f"change_{self.index}_at_{self.t:g}s"

    @property
    def title(self) -> str:
        return f"change {self.index} at t = {self.t:g} s, t in [{self.start:g}, {self.end:g}] s"


def change_windows(change_times, t_start: float, t_end: float) -> list[ChangeWindow]:
    """The zoomed windows: for each change ``t_c`` strictly inside ``(t_start, t_end]``, the times
    ``[t_c - ZOOM_BEFORE_S, min(t_c + ZOOM_AFTER_S, next change, t_end)]``."""
    cs = sorted({float(c) for c in change_times if t_start < float(c) <= t_end})
    out = []
    for k, c in enumerate(cs):
        nxt = cs[k + 1] if k + 1 < len(cs) else t_end
        out.append(ChangeWindow(k + 1, c, max(c - ZOOM_BEFORE_S, t_start), min(c + ZOOM_AFTER_S, nxt, t_end)))
    return out


@dataclass
class _Curves:
    """Scalar curves written together: to run ``run`` (``""`` the controller's own run, else its
    sub-run), over the times ``window`` (``None``: the whole run), as ``(tag, values (T,), description)``."""

    run: str
    window: ChangeWindow | None
    series: list[tuple[str, np.ndarray, str]] = field(default_factory=list)


def _memory_runs(c_w: float) -> tuple[str, str]:
    """The sub-runs of a dynamic memory: the hidden layer, and the read scaled by 1/c_w (or raw)."""
    return (RUN_Q, RUN_M_OVER if c_w > 0 else RUN_M_RAW)


def _memory_tag(name: str, i: int, j: int, window: ChangeWindow | None = None) -> str:
    """The tag of unit ``j`` of step ``i``'s memory chart, the same in both memory sub-runs."""
    if window is None:
        return f"{GROUPS['memory']}/{name}/step_{i}_unit_{j}"
    return f"{GROUPS['memory_at_changes']}/{name}/{window.name}/step_{i}_unit_{j}"


def _tracking_tag(what: str, window: ChangeWindow | None = None) -> str:
    if window is None:
        return f"{GROUPS['tracking']}/{what}"
    return f"{GROUPS['tracking_at_changes']}/{window.name}/{what}"


def _curves(name: str, traj: Trajectory, mode: str, c_w: float, windows: list[ChangeWindow]) -> list[_Curves]:
    """Every curve of one controller (see :func:`write_tensorboard`)."""
    n = traj.x.shape[-1]
    t = to_numpy(traj.t)
    e, K = to_numpy(traj.e), to_numpy(traj.K)
    Wn, Vn, mun = to_numpy(traj.W_hat_norm), to_numpy(traj.V_hat_norm), to_numpy(traj.mu_norm)
    y, y_d = to_numpy(traj.y), to_numpy(traj.y_d)
    has_mu = [mode == "dynamic" and k < len(traj.M_r) and traj.M_r[k] is not None for k in range(n)]

    def tracking(window):
        where = "" if window is None else f", zoomed on {window.title}"
        out = [
            (_tracking_tag("y", window), y, f"Plant output `y = x_1`{where}."),
            (_tracking_tag("y_d", window), y_d, f"Reference `y_d`{where}."),
        ]
        out += [
            (
                _tracking_tag(f"e_{i}", window),
                e[:, i - 1],
                f"Error `e_{i} = x_{i} - x_{i},d` of step {i}{where}.",
            )
            for i in range(1, n + 1)
        ]
        return out

    G = GROUPS
    main = tracking(None) + [(f"{G['input']}/u", to_numpy(traj.u), f"Plant input `u` (computed by NN {n}).")]
    for i in range(1, n + 1):
        K_T = float(K[-1, i - 1])
        main.append((f"{G['gains']}/K_{i}", K[:, i - 1], f"Gain `K_{i}` of backstepping step {i}."))
        main.append(
            (
                f"{G['gains']}/K_{i}_minus_final",
                K[:, i - 1] - K_T,
                f"Gain `K_{i}(t) - K_{i}(T)`, its distance from its last value K_{i}(T) = {K_T:.6g} at "
                f"T = {t[-1]:g} s: the gain's variation on an axis with distinct ticks.",
            )
        )
    for i in range(1, n + 1):
        main.append((f"{G['norms']}/W_hat_{i}", Wn[:, i - 1], f"Frobenius norm of `W_hat_{i}` (NN {i})."))
        main.append((f"{G['norms']}/V_hat_{i}", Vn[:, i - 1], f"Frobenius norm of `V_hat_{i}` (NN {i})."))
        if has_mu[i - 1]:
            main.append(
                (f"{G['norms']}/mu_{i}", mun[:, i - 1], f"Frobenius norm of the memory `mu_{i}` (NN {i}).")
            )
    run_q, run_m = _memory_runs(c_w)
    q_runs = {w: _Curves(run_q, w) for w in [None, *windows]}
    m_runs = {w: _Curves(run_m, w) for w in [None, *windows]}
    for i, q, M in _memory_steps(traj):
        qn = to_numpy(q)
        nn = f"NN {i} ({_computes(i, n)})"
        for j in range(1, qn.shape[-1] + 1):
            what = f"Hidden-layer value `q_{i}({j})` of {nn}, controller `{name}`"
            main.append((f"{G['hidden']}/q_{i}_{j}", qn[:, j - 1], what + "."))
        if mode != "dynamic" or M is None:
            continue
        Mn = to_numpy(M)
        read = Mn / c_w if c_w > 0 else Mn
        for w in [None, *windows]:
            for j in range(1, qn.shape[-1] + 1):
                tag = _memory_tag(name, i, j, w)
                ref_q, ref_m = _zoom_offsets(t, qn[:, j - 1], read[:, j - 1], c_w, w)
                where = "" if w is None else f", zoomed on {w.title}"
                less_q = "" if w is None else f", less {ref_q:.6g} (`q_{i}({j})` at t = {w.start:g} s)"
                q_runs[w].series.append(
                    (
                        tag,
                        qn[:, j - 1] - ref_q,
                        f"Hidden-layer value `q_{i}({j})` of {nn}, controller `{name}`{where}{less_q}.",
                    )
                )
                if c_w > 0:
                    desc = f"Memory read `M_{i},r({j}) / c_w` of {nn}, controller `{name}`, c_w = {c_w:g}"
                    desc += f"{where}{less_q}."
                else:
                    desc = f"Raw memory read `M_{i},r({j})` of {nn}, controller `{name}` (c_w = 0: not "
                    less_m = "" if w is None else f", less {ref_m:.6g} (its value at t = {w.start:g} s)"
                    desc += f"divided){where}{less_m}."
                m_runs[w].series.append((tag, read[:, j - 1] - ref_m, desc))
    main.append((f"{G['time']}/t", t, "Simulated time `t` in s."))
    out = [_Curves("", None, main)]
    out += [_Curves("", w, tracking(w)) for w in windows]
    out += [c for c in [*q_runs.values(), *m_runs.values()] if c.series]
    for c in out:
        c.series = [(tag, v, f"{desc} {_TIME_AXIS}") for tag, v, desc in c.series]
    return out


def _memory_title(name: str, i: int, j: int, read: str, c_w: float, w: ChangeWindow | None) -> str:
    """The title of unit ``j``'s memory chart (``read`` names the read, with ``{i}``, ``{j}``)."""
    if w is None:
        return f"{name}: q_{i}({j}) and {read.format(i=i, j=j)} {_T_MS}"
    less = f"less q_{i}({j}) at {w.start:g} s" if c_w > 0 else f"each less its value at {w.start:g} s"
    return f"{name}: q_{i}({j}) and {read.format(i=i, j=j)} {less}, {w.title} {_T_MS}"


def _zoom_offsets(t: np.ndarray, q: np.ndarray, read: np.ndarray, c_w: float, w: ChangeWindow | None):
    """What a zoomed memory chart subtracts from its two curves ``(T,)``: both less ``q`` at the
    window's first sample (so their distance stays), the raw read of ``c_w = 0`` less its own;
    ``(0, 0)`` for the whole run. TensorBoard's axes print three significant digits, so the ticks of
    a hidden unit near 0.615 that moves by 1e-3 would all read "0.615"; the differences have
    distinct ticks."""
    if w is None:
        return 0.0, 0.0
    k = min(int(np.searchsorted(t, w.start - 1e-9)), len(t) - 1)
    return float(q[k]), float(q[k] if c_w > 0 else read[k])


def _layout(trajs: Mapping[str, Trajectory], modes: Mapping[str, str], cw: Mapping[str, float], windows=()):
    """The custom-scalars layout shared by all runs (see :func:`write_tensorboard`)."""

    def chart(title: str, tags: list[str]) -> layout_pb2.Chart:
        return layout_pb2.Chart(
            title=title, multiline=layout_pb2.MultilineChartContent(tag=[_exact(t) for t in tags])
        )

    def tracking(w: ChangeWindow | None) -> list[layout_pb2.Chart]:
        where = "" if w is None else f", {w.title}"
        return [
            chart(f"y and y_d{where} {_T_MS}", [_tracking_tag("y", w), _tracking_tag("y_d", w)]),
            chart(f"e_1 = y - y_d{where} {_T_MS}", [_tracking_tag("e_1", w)]),
        ]

    cats = [layout_pb2.Category(title="tracking", chart=tracking(None))]
    if windows:
        zoom = [c for w in windows for c in tracking(w)]
        cats.append(layout_pb2.Category(title="tracking, zoomed on each change", chart=zoom))
    scaled: list[tuple[int, list[layout_pb2.Category]]] = []
    raw: list[tuple[int, list[layout_pb2.Category]]] = []
    first_open = next((k for k in trajs if modes[k] == "dynamic" and cw[k] > 0), None)
    for name, traj in trajs.items():
        if modes[name] != "dynamic":
            continue
        n = traj.x.shape[-1]
        run_q, run_m = (f"{name}/{r}" for r in _memory_runs(cw[name]))
        for i, q, M in _memory_steps(traj):
            if M is None:
                continue
            nn = f"NN {i} ({_computes(i, n)})"
            units = range(1, q.shape[-1] + 1)
            if cw[name] > 0:
                read, head = "M_{i},r({j})/c_w", f"memory of {nn}, {name}"
            else:
                read, head = (
                    "raw M_{i},r({j}), not divided by c_w = 0",
                    f"raw memory read of {nn}, {name}, c_w = 0",
                )
            legend = f"runs {run_q} and {run_m}"
            group = []
            for w in [None, *windows]:
                charts = [
                    chart(_memory_title(name, i, j, read, cw[name], w), [_memory_tag(name, i, j, w)])
                    for j in units
                ]
                title = f"{head} ({legend})" if w is None else f"{head}, zoomed on {w.title}"
                closed = w is not None and name != first_open
                group.append(layout_pb2.Category(title=title, chart=charts, closed=closed))
            (scaled if cw[name] > 0 else raw).append((i, group))
    for _, group in sorted(scaled, key=lambda ig: ig[0]):  # stable: controllers in given order
        cats += group
    for _, group in sorted(raw, key=lambda ig: ig[0]):
        cats += group
    return layout_pb2.Layout(category=cats)


def _custom_scalars_summary(layout: layout_pb2.Layout) -> Summary:
    tensor = TensorProto(
        dtype="DT_STRING", string_val=[layout.SerializeToString()], tensor_shape=TensorShapeProto()
    )
    value = Summary.Value(
        tag=_cs_metadata.CONFIG_SUMMARY_TAG, tensor=tensor, metadata=_cs_metadata.create_summary_metadata()
    )
    return Summary(value=[value])


# -- writing -------------------------------------------------------------------------------------
def _scalar_tensor(v: float) -> TensorProto:
    """A float32 scalar in the scalars plugin's tensor form (kept as float32, as TensorBoard does)."""
    return TensorProto(dtype="DT_FLOAT", float_val=[float(v)], tensor_shape=TensorShapeProto())


def _scalar_metadata(description: str) -> SummaryMetadata:
    """Scalars-plugin metadata, written with a tag's first value only (TensorBoard keeps the first)."""
    return SummaryMetadata(
        plugin_data=SummaryMetadata.PluginData(plugin_name="scalars"), summary_description=description
    )


def _write_curves(
    writer: SummaryWriter, traj: Trajectory, curves: _Curves, *, max_points: int, t0_wall
) -> int:
    """Write one set of curves (the whole run's or one window's); returns its last step."""
    t = to_numpy(traj.t)
    if curves.window is None:
        idx = _logged(t, traj.change_times, max_points)
    else:
        w = curves.window
        inside = np.nonzero((t >= w.start - 1e-9) & (t <= w.end + 1e-9))[0]
        if not inside.size:
            return 0
        idx = inside[_logged(t[inside], [w.t], max_points)]
    steps = _steps(t)

    # one event per logged time point holding every scalar (far faster than add_scalar per tag), as
    # tensor values: the first one carries each tag's metadata and description (both of TensorBoard's
    # readers keep a tag's first metadata; the fast one ignores it on legacy simple values)
    series = curves.series
    tags = [s[0] for s in series]
    table = np.stack([s[1] for s in series], axis=1)[idx]  # (P, n_tags)
    fw = writer.file_writer
    for p, (row, k) in enumerate(zip(table, idx)):
        if p == 0:
            values = [
                Summary.Value(tag=tag, tensor=_scalar_tensor(v), metadata=_scalar_metadata(desc))
                for (tag, _, desc), v in zip(series, row)
            ]
        else:
            values = [Summary.Value(tag=tag, tensor=_scalar_tensor(v)) for tag, v in zip(tags, row)]
        fw.add_summary(Summary(value=values), int(steps[k]), t0_wall + float(t[k] - t[0]))
    return int(steps[idx[-1]])


def _write_histograms(
    writer: SummaryWriter, traj: Trajectory, every: int, *, max_points: int, t0_wall
) -> None:
    t = to_numpy(traj.t)
    idx = _logged(t, traj.change_times, max_points)
    steps = _steps(t)
    hist = [(f"{GROUPS['hidden']}/q_{i}", to_numpy(q)) for i, q, _ in _memory_steps(traj)]
    picks = list(range(0, len(idx), every))
    if picks[-1] != len(idx) - 1:
        picks.append(len(idx) - 1)
    for p in picks:
        k = int(idx[p])
        for tag, qn in hist:
            if not np.isfinite(qn[k]).all():  # a partial (failed) trajectory: no histogram of NaN
                continue
            writer.add_histogram(tag, qn[k], global_step=int(steps[k]), walltime=t0_wall + float(t[k] - t[0]))


def _experiment_summary(flat_hp: Mapping[str, dict], flat_mt: Mapping[str, dict]) -> Summary:
    """The hparams plugin's experiment summary over the union of all runs' keys.

    TensorBoard orders the hyperparameters by ``(not differs, name)`` and ticks the first five
    (``HPARAMS_TICKED``). All logged ones differ; ``differs`` is set on the first five in the order
    ``HPARAMS_FIRST``, then by name, leaving out ``controller`` (the dashboard names each run in its
    first column already), so that these are the ones ticked and ``controller`` comes last.
    """
    union_hp: dict[str, Any] = {}
    for d in flat_hp.values():
        for k, v in d.items():
            union_hp.setdefault(k, v)
    union_mt = {k: 0.0 for d in flat_mt.values() for k in d}
    exp, _, _ = _hparams_summaries(union_hp, union_mt)
    plugin_data = exp.value[0].metadata.plugin_data
    content = HParamsPluginData.FromString(plugin_data.content)
    names = sorted((k for k in union_hp if k != "controller"), key=_hparam_rank)
    ticked = set(names[:HPARAMS_TICKED])
    for info in content.experiment.hparam_infos:
        info.differs = info.name in ticked
    plugin_data.content = content.SerializeToString()
    return exp


def _hparam_rank(name: str) -> tuple:
    """Sort key of the hyperparameters to tick: ``HPARAMS_FIRST`` in order, then by name."""
    return (HPARAMS_FIRST.index(name), "") if name in HPARAMS_FIRST else (len(HPARAMS_FIRST), name)


def _write_hparams(writer: SummaryWriter, exp, hp: dict, mt: dict, *, step: int) -> None:
    _, ssi, sei = _hparams_summaries(hp, mt)
    fw = writer.file_writer
    fw.add_summary(exp, step)
    fw.add_summary(ssi, step)
    fw.add_summary(sei, step)
    if mt:
        desc = f"Run metric, given by the caller, logged once at the run's last time. {_TIME_AXIS}"
        values = [
            Summary.Value(tag=tag, tensor=_scalar_tensor(v), metadata=_scalar_metadata(desc))
            for tag, v in mt.items()
        ]
        fw.add_summary(Summary(value=values), step)


# -- argument checking ---------------------------------------------------------------------------
def _check_log_dir(log_dir) -> str:
    if isinstance(log_dir, bytes) or not isinstance(log_dir, (str, os.PathLike)) or not os.fspath(log_dir):
        raise ConfigError(
            f"log_dir: expected a non-empty path (str or os.PathLike), got {log_dir!r}", key="log_dir"
        )
    p = Path(log_dir)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"log_dir: {str(p)!r} exists and is not a directory", key="log_dir")
    return os.fspath(p)


def _check_trajectories(trajectories) -> dict[str, Trajectory]:
    if not isinstance(trajectories, Mapping) or not trajectories:
        raise ConfigError(
            "trajectories: expected a non-empty mapping controller name -> Trajectory, "
            f"got {type(trajectories).__name__}",
            key="trajectories",
        )
    out = {}
    for name, traj in trajectories.items():
        if not isinstance(name, str) or not _RUN_NAME.match(name) or name in (".", ".."):
            raise ConfigError(
                f"trajectories: controller name {name!r} is not usable as a run directory name "
                "(letters, digits and _ . + = - only)",
                key="trajectories",
            )
        out[name] = check_unbatched(traj, f"trajectories[{name!r}]", key="trajectories")
    return out


def _check_keys(mapping: Mapping, trajs: Mapping, arg: str, *, require_all: bool) -> None:
    extra = sorted(set(map(str, mapping)) - set(trajs))
    if extra:
        raise ConfigError(
            f"{arg}: unknown controller name(s) {extra}; expected names from trajectories {sorted(trajs)}",
            key=arg,
        )
    missing = sorted(set(trajs) - set(mapping))
    if require_all and missing:
        raise ConfigError(f"{arg}: missing controller name(s) {missing}", key=arg)


def _check_c_w(c_w, trajs) -> dict[str, float]:
    if not isinstance(c_w, Mapping):
        raise ConfigError(
            f"c_w: expected a mapping controller name -> c_w, got {type(c_w).__name__}", key="c_w"
        )
    _check_keys(c_w, trajs, "c_w", require_all=True)
    out = {}
    for name in trajs:
        v = _scalar(c_w[name])
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"c_w[{name!r}]: expected a finite number >= 0, got {c_w[name]!r}", key="c_w")
        out[name] = float(v)
    return out


def _check_memory(memory, trajs, cw) -> dict[str, str]:
    if memory is None:
        return {name: _infer_memory(traj, cw[name]) for name, traj in trajs.items()}
    if not isinstance(memory, Mapping):
        raise ConfigError(
            f"memory: expected a mapping controller name -> memory mode, got {type(memory).__name__}",
            key="memory",
        )
    _check_keys(memory, trajs, "memory", require_all=True)
    for name in trajs:
        if memory[name] not in MEMORY_MODES:
            raise ConfigError(
                f"memory[{name!r}]: expected one of {MEMORY_MODES}, got {memory[name]!r}", key="memory"
            )
    return {name: memory[name] for name in trajs}


def _infer_memory(traj: Trajectory, c_w: float) -> str:
    """``"off"`` without any ``M_r``, ``"static"`` where every ``M_r`` is ``c_w q``, else ``"dynamic"``."""
    pairs = [(q, M) for q, M in zip(traj.q, traj.M_r) if M is not None]
    if not pairs:
        return "off"
    static = all(
        q is not None
        and np.allclose(to_numpy(M), c_w * to_numpy(q), rtol=STATIC_RTOL, atol=0.0, equal_nan=True)
        for q, M in pairs
    )
    return "static" if static else "dynamic"


def _check_per_controller(value, trajs, arg: str) -> dict[str, Mapping]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(
            f"{arg}: expected a mapping controller name -> mapping, got {type(value).__name__}", key=arg
        )
    _check_keys(value, trajs, arg, require_all=False)
    for name, v in value.items():
        if not isinstance(v, Mapping):
            raise ConfigError(f"{arg}[{name!r}]: expected a mapping, got {type(v).__name__}", key=arg)
    return dict(value)


def _scalar(v):
    """NumPy scalars and one-element tensors/arrays to Python numbers; anything else unchanged."""
    if isinstance(v, torch.Tensor):
        return v.item() if v.numel() == 1 else v
    if isinstance(v, np.ndarray):
        return v.item() if v.size == 1 else v
    if isinstance(v, np.generic):
        return v.item()
    return v


def _flatten(d: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _is_plain(v) -> bool:
    return isinstance(v, (bool, str, numbers.Real))


def _hparam_dict(name: str, c_w: float, mode: str, given: Mapping | None) -> dict[str, Any]:
    flat = _flatten(given or {})
    out: dict[str, Any] = {}
    for k, v in flat.items():
        v = _scalar(v)
        if v is None:
            v = "None"
        elif isinstance(v, (list, tuple)) and len(v) <= 16 and all(_is_plain(_scalar(a)) for a in v):
            v = str([_scalar(a) for a in v])
        if not _is_plain(v):
            raise ConfigError(
                f"hparams[{name!r}][{k!r}]: expected bool, int, float, str, None or a short list of "
                f"them, got {type(v).__name__}",
                key="hparams",
            )
        out[k] = v
    out.setdefault("controller", name)
    out.setdefault("memory", mode)
    out.setdefault("c_w", c_w)
    return out


def _same(v) -> str:
    """A comparison key for hyperparameter values: ``1`` and ``1.0`` agree, NaN agrees with NaN."""
    if isinstance(v, numbers.Real) and not isinstance(v, bool):
        return repr(float(v))
    return repr(v)


def _differing(flat_hp: Mapping[str, dict]) -> dict[str, dict]:
    """Per run, the hyperparameters whose values differ between the runs (``controller`` always),
    ``HPARAMS_FIRST`` first, the others in first-seen order. A key missing in some run differs."""
    keys: dict[str, None] = {}
    for d in flat_hp.values():
        keys.update(dict.fromkeys(d))
    missing = object()
    kept = [
        k for k in keys if k == "controller" or len({_same(d.get(k, missing)) for d in flat_hp.values()}) > 1
    ]
    order = [k for k in HPARAMS_FIRST if k in kept] + [k for k in kept if k not in HPARAMS_FIRST]
    return {name: {k: d[k] for k in order if k in d} for name, d in flat_hp.items()}


def _metric_dict(name: str, given: Mapping | None, taken: set[str]) -> dict[str, float]:
    """The metrics of one run, tags unchanged; ``taken`` holds the run's curve tags."""
    out = {}
    for k, v in (given or {}).items():
        if not isinstance(k, str) or not k or k.startswith("_hparams_/") or k in taken:
            raise ConfigError(
                f"metrics[{name!r}]: tag {k!r} is empty, not a str, reserved or already a curve of the "
                "run; name metrics <quantity>_<unit>/<where>, e.g. 'settling_time_s/change_2_at_10s'",
                key="metrics",
            )
        v = _scalar(v)
        if v is None:
            v = math.nan
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ConfigError(
                f"metrics[{name!r}][{k!r}]: expected a real number or None, got {v!r}", key="metrics"
            )
        out[k] = float(v)
    return out

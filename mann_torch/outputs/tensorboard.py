r"""Write recorded :class:`~mann_torch.Trajectory` objects to TensorBoard.

One run (sub-directory of ``log_dir``) per controller. The central view is the paper's Figs. 3
and 7: for every controller with a dynamic memory, backstepping step ``i`` and hidden unit ``j``,
one chart of the *Custom Scalars* dashboard overlays the hidden-layer value and the memory read
scaled by ``1/c_w``,

.. math::

    q_i = \sigma(\hat V_i^\top x_{i,e}), \qquad
    M_{i,r} = \mu_i z_i, \qquad \text{plotted: } q_i(j) \text{ and } M_{i,r}(j) / c_w ,

(eqs. queryvec, memoryread). The *Step* axis of every chart is the simulated time in
milliseconds; every chart title and every scalar's description says so.

Only :func:`write_tensorboard` is public.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import time
from collections.abc import Mapping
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

__all__ = ["write_tensorboard"]

#: ``global_step`` per simulated second: a point at time ``t`` (s) is logged at step
#: ``round(STEPS_PER_SECOND * t)``, so TensorBoard's *Step* axis reads milliseconds.
STEPS_PER_SECOND = 1000

#: Hyperparameters listed first (when logged), in this order: what tells the runs apart.
HPARAMS_FIRST = ("controller", "memory", "n_s")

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
) -> dict[str, str]:
    r"""Write one TensorBoard run per controller, laid out to read at a glance.

    Each trajectory goes to ``log_dir/<name>``. Below, ``i`` is the backstepping step and
    ``j`` the hidden unit, both 1-based as in the paper; "NN i" is the network of step ``i``,
    which computes ``x_{i+1,d}`` (the last one, ``i = n``, computes ``u``). Per run:

    * **Scalars** (the plain *Scalars* dashboard, all controllers overlaid per tag): ``t``
      (seconds), ``y``, ``y_d``, ``u``, ``e/e_1..e_n``, ``K/K_1..K_n``, ``norms/W_hat_i``,
      ``norms/V_hat_i``, ``norms/mu_i`` (dynamic memory only) and ``hidden/q_i_j`` for every
      controller whose step records ``q``. Each tag's first event carries a description
      (``SummaryMetadata.summary_description``) naming the quantity and the time axis. Values
      are float32 tensor summaries, the form ``tf.summary.scalar`` writes (read them back with
      ``tensorboard.backend.event_processing.plugin_event_accumulator``).
    * **Memory tags**, only for controllers with a *dynamic* memory:
      ``memory/<controller>/q_i_j`` and ``memory/<controller>/M_r_i_j_over_c_w``, or the raw
      read ``memory/<controller>/M_r_i_j`` where the controller's ``c_w`` is 0 (division by
      zero). The controller's name is in the tag because a custom-scalars chart selects tags,
      not runs: so each memory chart holds one controller's two curves. A static memory
      (``M_r = c_w q``, its ``M_r / c_w`` is ``q``) and a plain NN get no memory tags.
    * **Custom-scalars layout**, the same in every run of one call (TensorBoard merges the
      runs' layouts and drops identical charts; each tag an anchored regular expression):
      category ``tracking`` (``y`` with ``y_d``; ``e_1``), then per dynamic controller with
      ``c_w > 0`` and step ``i`` the category ``memory of NN i (computes x_{i+1},d), <name>``
      with one chart per unit, ``<name>: q_i(j) and M_i,r(j)/c_w vs t [ms]`` (the paper's
      Figs. 3, 7); for ``c_w = 0`` the category ``raw memory read of NN i (...), <name>,
      c_w = 0`` with charts of ``q_i(j)`` and the raw read, their scales being unrelated.
    * **HParams**: the flattened ``hparams[name]`` (nested keys joined with dots), plus
      ``controller`` (the run name), ``memory`` (the mode) and ``c_w`` unless given. Only the
      hyperparameters whose values *differ* between the runs of this call are logged
      (``controller`` always); constants shared by every run are left to the run's config.
      ``controller``, ``memory``, ``n_s`` (``HPARAMS_FIRST``) come first in the dashboard,
      which sorts the others by name and ticks the first five. The experiment summary (the
      dashboard's columns) is the same in every run.
    * **Metrics**: each ``metrics[name][tag]`` is a scalar logged under ``tag`` *unchanged*,
      once, at the run's last step, and listed as a metric of the hparams dashboard. Name
      them ``<quantity>_<unit>/<where>`` so that the dashboards read without a legend, for
      example (the experiment runner's naming; ``k`` is the change's 1-based index, ``t_k``
      its time formatted with ``g``; errors are in the units of ``y``):

      - ``settling_time_s/change_<k>_at_<t_k>s``: settling time after change ``k`` (``None``
        for "not settled", logged as NaN);
      - ``peak_abs_e_1/change_<k>_at_<t_k>s``: peak ``|e_1|`` between change ``k`` and the
        next (the peak of ``table.md``);
      - ``peak_abs_e_1/after_first_change``: peak ``|e_1|`` from the first change to the end
        (the start transient, ``|y_d(0)|`` for ``x(0) = 0``, left out);
      - ``final_abs_e_1/at_<T>s``: ``|e_1|`` at the horizon ``T``;
      - ``peak_abs_u/<where>``, ``rms_u/<where>`` (``<where>`` a change window or ``whole_run``),
        ``total_variation_u/whole_run``: the control effort, in the units of ``u``;
      - ``W_hat_norm_drift/step_<i>_whole_run``, ``V_hat_norm_drift/step_<i>_whole_run``: the change
        of ``||W_hat_i||_F``, ``||V_hat_i||_F`` from ``t = 0`` to the end.
    * **Histograms** (opt-in): ``hidden/q_i``, the ``N`` hidden-layer values, at every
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
        Write ``hidden/q_i`` histograms at every ``histogram_every``-th logged point (``>= 1``)
        and at the last one. ``None`` (the default) writes none: histograms of a few hidden
        units say less than the curves.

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

    series = {name: _series(name, traj, modes[name], cw[name]) for name, traj in trajs.items()}
    flat_mt = {name: _metric_dict(name, mt.get(name), {s[0] for s in series[name]}) for name in trajs}
    flat_hp = _differing({name: _hparam_dict(name, cw[name], modes[name], hp.get(name)) for name in trajs})
    run_dirs = {name: os.path.join(log_dir, name) for name in trajs}
    for name, d in run_dirs.items():
        if os.path.isdir(d) and any(f.startswith("events.out.tfevents") for f in os.listdir(d)):
            raise ConfigError(
                f"log_dir: run directory {d!r} of controller {name!r} already holds TensorBoard "
                "event files; write to a fresh log_dir",
                key="log_dir",
            )

    layout = _custom_scalars_summary(_layout(trajs, modes, cw))
    exp = _experiment_summary(flat_hp, flat_mt)
    for name, traj in trajs.items():
        with SummaryWriter(log_dir=run_dirs[name]) as writer:
            last = _write_run(
                writer, traj, series[name], max_points=max_points, histogram_every=histogram_every
            )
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


def _memory_tag(name: str, what: str, i: int, j: int) -> str:
    """``memory/<controller>/<what>_i_j``: what is ``q``, ``M_r`` (raw) or ``M_r_over``."""
    if what == "M_r_over":
        return f"memory/{name}/M_r_{i}_{j}_over_c_w"
    return f"memory/{name}/{what}_{i}_{j}"


def _exact(tag: str) -> str:
    """Custom-scalars charts match tags by regular-expression *search*: anchor the tag."""
    return "^" + re.escape(tag) + "$"


def _memory_steps(traj: Trajectory):
    """``(i, q_i (T, N), M_r_i (T, N) or None)`` for every step that records ``q``."""
    for k, q in enumerate(traj.q):
        if q is not None:
            M = traj.M_r[k] if k < len(traj.M_r) else None
            yield k + 1, q, M


def _series(name: str, traj: Trajectory, mode: str, c_w: float) -> list[tuple[str, np.ndarray, str]]:
    """Every scalar curve of one run: ``(tag, values (T,), description)``."""
    n = traj.x.shape[-1]
    e, K = to_numpy(traj.e), to_numpy(traj.K)
    Wn, Vn, mun = to_numpy(traj.W_hat_norm), to_numpy(traj.V_hat_norm), to_numpy(traj.mu_norm)
    out: list[tuple[str, np.ndarray, str]] = [
        ("t", to_numpy(traj.t), "Simulated time `t` in s."),
        ("y", to_numpy(traj.y), "Plant output `y = x_1`."),
        ("y_d", to_numpy(traj.y_d), "Reference `y_d`."),
        ("u", to_numpy(traj.u), f"Plant input `u` (computed by NN {n})."),
    ]
    has_mu = [mode == "dynamic" and k < len(traj.M_r) and traj.M_r[k] is not None for k in range(n)]
    per_step = [
        ("e/e_{i}", e, "Error `e_{i} = x_{i} - x_{i},d` of backstepping step {i}."),
        ("K/K_{i}", K, "Gain `K_{i}` of backstepping step {i}."),
        ("norms/W_hat_{i}", Wn, "Frobenius norm of `W_hat_{i}` (NN {i})."),
        ("norms/V_hat_{i}", Vn, "Frobenius norm of `V_hat_{i}` (NN {i})."),
        ("norms/mu_{i}", mun, "Frobenius norm of the memory `mu_{i}` (NN {i})."),
    ]
    for tag, values, desc in per_step:
        out.extend(
            (tag.format(i=i), values[:, i - 1], desc.format(i=i))
            for i in range(1, n + 1)
            if not tag.startswith("norms/mu") or has_mu[i - 1]
        )
    memory: list[tuple[str, np.ndarray, str]] = []
    for i, q, M in _memory_steps(traj):
        qn = to_numpy(q)
        nn = f"NN {i} ({_computes(i, n)})"
        for j in range(1, qn.shape[-1] + 1):
            what = f"Hidden-layer value `q_{i}({j})` of {nn}, controller `{name}`"
            out.append((f"hidden/q_{i}_{j}", qn[:, j - 1], what + "."))
            if mode == "dynamic" and M is not None:
                memory.append((_memory_tag(name, "q", i, j), qn[:, j - 1], what + ", for its memory chart."))
        if mode == "dynamic" and M is not None:
            Mn = to_numpy(M)
            for j in range(1, Mn.shape[-1] + 1):
                if c_w > 0:
                    desc = f"Memory read `M_{i},r({j}) / c_w` of {nn}, controller `{name}`, c_w = {c_w:g}."
                    memory.append((_memory_tag(name, "M_r_over", i, j), Mn[:, j - 1] / c_w, desc))
                else:
                    desc = (
                        f"Raw memory read `M_{i},r({j})` of {nn}, controller `{name}` (c_w = 0: not divided)."
                    )
                    memory.append((_memory_tag(name, "M_r", i, j), Mn[:, j - 1], desc))
    return [(tag, v, f"{desc} {_TIME_AXIS}") for tag, v, desc in out + memory]


def _layout(trajs: Mapping[str, Trajectory], modes: Mapping[str, str], cw: Mapping[str, float]):
    """The custom-scalars layout shared by all runs (see :func:`write_tensorboard`)."""

    def chart(title: str, tags: list[str]) -> layout_pb2.Chart:
        return layout_pb2.Chart(
            title=title, multiline=layout_pb2.MultilineChartContent(tag=[_exact(t) for t in tags])
        )

    tracking = layout_pb2.Category(
        title="tracking",
        chart=[chart(f"y and y_d {_T_MS}", ["y", "y_d"]), chart(f"e_1 = y - y_d {_T_MS}", ["e/e_1"])],
    )
    scaled: list[tuple[int, layout_pb2.Category]] = []
    raw: list[tuple[int, layout_pb2.Category]] = []
    for name, traj in trajs.items():
        if modes[name] != "dynamic":
            continue
        n = traj.x.shape[-1]
        for i, q, M in _memory_steps(traj):
            if M is None:
                continue
            nn = f"NN {i} ({_computes(i, n)})"
            units = range(1, q.shape[-1] + 1)
            if cw[name] > 0:
                charts = [
                    chart(
                        f"{name}: q_{i}({j}) and M_{i},r({j})/c_w {_T_MS}",
                        [_memory_tag(name, "q", i, j), _memory_tag(name, "M_r_over", i, j)],
                    )
                    for j in units
                ]
                scaled.append((i, layout_pb2.Category(title=f"memory of {nn}, {name}", chart=charts)))
            else:
                charts = [
                    chart(
                        f"{name}: q_{i}({j}) and raw M_{i},r({j}), not divided by c_w = 0 {_T_MS}",
                        [_memory_tag(name, "q", i, j), _memory_tag(name, "M_r", i, j)],
                    )
                    for j in units
                ]
                title = f"raw memory read of {nn}, {name}, c_w = 0"
                raw.append((i, layout_pb2.Category(title=title, chart=charts)))
    by_step = [c for _, c in sorted(scaled, key=lambda ic: ic[0])]  # stable: controllers in given order
    by_step += [c for _, c in sorted(raw, key=lambda ic: ic[0])]
    return layout_pb2.Layout(category=[tracking, *by_step])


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


def _write_run(
    writer: SummaryWriter,
    traj: Trajectory,
    series: list[tuple[str, np.ndarray, str]],
    *,
    max_points: int,
    histogram_every: int | None,
) -> int:
    """Write the curves (and histograms) of one run; returns its last step."""
    t = to_numpy(traj.t)
    idx = _logged(t, traj.change_times, max_points)
    steps = _steps(t)

    # one event per logged time point holding every scalar (far faster than add_scalar per tag), as
    # tensor values: the first one carries each tag's metadata and description (both of TensorBoard's
    # readers keep a tag's first metadata; the fast one ignores it on legacy simple values)
    tags = [s[0] for s in series]
    table = np.stack([s[1] for s in series], axis=1)[idx]  # (P, n_tags)
    t0_wall = time.time()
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

    if histogram_every is not None:
        hist = [(f"hidden/q_{i}", to_numpy(q)) for i, q, _ in _memory_steps(traj)]
        picks = list(range(0, len(idx), histogram_every))
        if picks[-1] != len(idx) - 1:
            picks.append(len(idx) - 1)
        for p in picks:
            k = int(idx[p])
            for tag, qn in hist:
                if not np.isfinite(qn[k]).all():  # a partial (failed) trajectory: no histogram of NaN
                    continue
                writer.add_histogram(
                    tag, qn[k], global_step=int(steps[k]), walltime=t0_wall + float(t[k] - t[0])
                )
    return int(steps[idx[-1]])


def _experiment_summary(flat_hp: Mapping[str, dict], flat_mt: Mapping[str, dict]) -> Summary:
    """The hparams plugin's experiment summary over the union of all runs' keys.

    TensorBoard orders the hyperparameters by ``(not differs, name)`` and ticks the first five;
    ``differs`` is set on ``HPARAMS_FIRST`` only (all logged ones differ), so these come first.
    """
    union_hp: dict[str, Any] = {}
    for d in flat_hp.values():
        for k, v in d.items():
            union_hp.setdefault(k, v)
    union_mt = {k: 0.0 for d in flat_mt.values() for k in d}
    exp, _, _ = _hparams_summaries(union_hp, union_mt)
    plugin_data = exp.value[0].metadata.plugin_data
    content = HParamsPluginData.FromString(plugin_data.content)
    for info in content.experiment.hparam_infos:
        info.differs = info.name in HPARAMS_FIRST
    plugin_data.content = content.SerializeToString()
    return exp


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

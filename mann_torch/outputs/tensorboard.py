r"""Write recorded :class:`~mann_torch.Trajectory` objects to TensorBoard.

One run (sub-directory of ``log_dir``, one :class:`~torch.utils.tensorboard.SummaryWriter`)
per controller, so TensorBoard overlays the controllers in every chart. The central view is
the paper's Figs. 3 and 7: for every backstepping step ``i`` and hidden unit ``j`` one chart
overlays the hidden-layer value ``q_i(j)`` and the memory read scaled by ``1/c_w``,

.. math::

    q_i = \sigma(\hat V_i^\top x_{i,e}), \qquad
    M_{i,r} = \mu_i z_i, \qquad \text{plotted: } q_i(j) \text{ and } M_{i,r}(j) / c_w ,

(eqs. queryvec, memoryread). These charts live in the *Custom Scalars* dashboard; the plain
*Scalars* dashboard shows every tag on its own.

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
from tensorboard.compat.proto.summary_pb2 import Summary
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as _hparams_summaries

from .._util import check_int as _check_int
from ..errors import ConfigError
from ..solve.trajectory import Trajectory, check_unbatched, to_numpy

__all__ = ["write_tensorboard"]

#: Number of histograms of ``q_i`` written per run when ``histogram_every`` is ``None``.
DEFAULT_HISTOGRAMS = 50

_RUN_NAME = re.compile(r"^[A-Za-z0-9_.+=-]+$")


def write_tensorboard(
    log_dir,
    trajectories: Mapping[str, Trajectory],
    *,
    c_w: Mapping[str, float],
    hparams: Mapping[str, Mapping] | None = None,
    metrics: Mapping[str, Mapping[str, float]] | None = None,
    max_points: int = 1000,
    histogram_every: int | None = None,
) -> dict[str, str]:
    r"""Write one TensorBoard run per controller.

    Each trajectory goes to ``log_dir/<name>``. Per run:

    * **Scalars** ``t``, ``y``, ``y_d``, ``u``, ``e/e_1..e_n``, ``K/K_1..K_n``,
      ``norms/W_hat_1..``, ``norms/V_hat_1..``, ``norms/mu_1..`` (``mu`` only for steps
      with a memory), ``memory/q_i_j`` and ``memory/M_r_i_j_over_c_w`` (``i`` the
      backstepping step, ``j`` the hidden unit, both 1-based as in the paper). Where the
      controller's ``c_w`` is 0 the raw read ``memory/M_r_i_j`` is logged instead (division
      by zero); where the step has no memory (plain NN, ``M_r`` is ``None``) no memory curve
      is logged.
    * **Custom-scalars layout**, written once per writer: category ``tracking`` (``y`` with
      ``y_d``) and one category ``memory: step i`` with a Multiline chart per unit ``j``
      overlaying ``q_i(j)`` and ``M_{i,r}(j)/c_w`` (the paper's Figs. 3, 7; titled ``q_i(j)``
      alone when no controller has that memory). The raw reads of ``c_w = 0`` controllers
      get charts of their own (with ``q_i(j)``), titled as raw, in category
      ``memory (raw M_r, c_w = 0): step i``. The layout is the *same* in every run of one
      call (the union of the tags the runs log; each tag an anchored regular expression), so
      TensorBoard, which merges the runs' layouts and drops identical duplicates, shows one
      chart per ``(i, j)`` holding ``q_i(j)`` of every controller and ``M_{i,r}(j)/c_w`` of
      the memory controllers.
    * **Histograms** ``hidden/q_i`` of the ``N`` hidden-layer values at about
      ``DEFAULT_HISTOGRAMS`` (50) times, or at every ``histogram_every``-th logged point.
    * **HParams**: the flattened ``hparams[name]`` (nested keys joined with dots, plus
      ``controller`` and ``c_w`` unless given) and the final metrics as scalars
      ``metrics/<key>``, written into the controller's own run (``SummaryWriter.add_hparams``
      would open an extra, time-stamped run per call). The experiment summary (the hparams
      dashboard's columns) is the union over all runs and identical in each of them.

    **Time axis.** ``global_step`` is the index of the point in the trajectory's output grid
    (``traj.t[step]`` is its time), not the rank among the logged points, so the *Step* axis
    stays proportional to the simulated time for the usual evenly spaced output grid (10 ms:
    step 2000 is ``t = 20 s``) even though points near the changes are kept additionally.
    Every event's ``walltime`` is the write time of the call plus the simulated time, so the
    *Relative* axis reads simulated seconds; and ``t`` itself is a scalar, to look up the
    time of a step.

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
    hparams : Mapping[str, Mapping], optional
        Per controller, a (nested) mapping of hyperparameters. Values: bool, int, float, str;
        ``None``, NumPy/torch scalars and short lists/tuples of scalars are converted
        (to ``"None"``, a number, a string).
    metrics : Mapping[str, Mapping[str, float]], optional
        Per controller, the final metrics (nested keys are flattened with dots). Values are
        real numbers; ``None`` (e.g. "not settled") is logged as NaN.
    max_points : int, default 1000
        Most points logged per curve, ``>= 2``.
    histogram_every : int, optional
        Write a ``q_i`` histogram at every ``histogram_every``-th logged point (``>= 1``);
        ``None`` spaces about 50 of them evenly. The last logged point always gets one.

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
    hp = _check_per_controller(hparams, trajs, "hparams")
    mt = _check_per_controller(metrics, trajs, "metrics")
    max_points = _check_int(max_points, "max_points", minimum=2)
    if histogram_every is not None:
        histogram_every = _check_int(histogram_every, "histogram_every", minimum=1)

    flat_hp = {name: _hparam_dict(name, cw[name], hp.get(name)) for name in trajs}
    flat_mt = {name: _metric_dict(name, mt.get(name)) for name in trajs}
    run_dirs = {name: os.path.join(log_dir, name) for name in trajs}
    for name, d in run_dirs.items():
        if os.path.isdir(d) and any(f.startswith("events.out.tfevents") for f in os.listdir(d)):
            raise ConfigError(
                f"log_dir: run directory {d!r} of controller {name!r} already holds TensorBoard "
                "event files; write to a fresh log_dir",
                key="log_dir",
            )

    layout = _layout(trajs, cw)
    exp = _experiment_summary(flat_hp, flat_mt)
    for name, traj in trajs.items():
        with SummaryWriter(log_dir=run_dirs[name]) as writer:
            _write_run(writer, traj, cw[name], max_points=max_points, histogram_every=histogram_every)
            writer.add_custom_scalars(layout)
            _write_hparams(writer, exp, flat_hp[name], flat_mt[name], step=len(traj.t) - 1)
    return run_dirs


# -- subsampling ---------------------------------------------------------------------------------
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


# -- tags and layout -----------------------------------------------------------------------------
def _q_tag(i: int, j: int) -> str:
    return f"memory/q_{i}_{j}"


def _m_tag(i: int, j: int, c_w: float) -> str:
    return f"memory/M_r_{i}_{j}_over_c_w" if c_w > 0 else f"memory/M_r_{i}_{j}"


def _exact(tag: str) -> str:
    """Custom-scalars charts match tags by regular-expression *search*: anchor the tag."""
    return "^" + re.escape(tag) + "$"


def _memory_steps(traj: Trajectory):
    """``(i, q_i (T, N), M_r_i (T, N) or None)`` for every step that records ``q``."""
    for k, q in enumerate(traj.q):
        if q is not None:
            M = traj.M_r[k] if k < len(traj.M_r) else None
            yield k + 1, q, M


def _layout(trajs: Mapping[str, Trajectory], cw: Mapping[str, float]) -> dict:
    """The custom-scalars layout shared by all runs: ``{category: {title: ["Multiline", regexes]}}``.

    Category ``memory: step i`` holds, per unit ``j``, ``q_i(j)`` with ``M_{i,r}(j)/c_w`` (the
    paper's figure); the raw reads of ``c_w = 0`` controllers get their own charts in category
    ``memory (raw M_r, c_w = 0): step i``, their scale being unrelated to ``q``.
    """
    scaled: dict[tuple[int, int], bool] = {}
    raw: dict[tuple[int, int], list[str]] = {}
    for name, traj in trajs.items():
        for i, q, M in _memory_steps(traj):
            for j in range(1, q.shape[-1] + 1):
                scaled.setdefault((i, j), False)
                if M is not None and cw[name] > 0:
                    scaled[(i, j)] = True
                elif M is not None:
                    raw.setdefault((i, j), []).append(name)
    layout: dict[str, dict] = {"tracking": {"y and y_d": ["Multiline", [_exact("y"), _exact("y_d")]]}}
    for (i, j), has_scaled in sorted(scaled.items()):
        if has_scaled:
            chart = {
                f"q_{i}({j}) and M_{i},r({j})/c_w": [
                    "Multiline",
                    [_exact(_q_tag(i, j)), _exact(_m_tag(i, j, 1.0))],
                ]
            }
        else:
            chart = {f"q_{i}({j})": ["Multiline", [_exact(_q_tag(i, j))]]}
        layout.setdefault(f"memory: step {i}", {}).update(chart)
    for (i, j), names in sorted(raw.items()):
        title = f"raw M_{i},r({j}), not divided by c_w = 0 ({', '.join(names)}), and q_{i}({j})"
        layout.setdefault(f"memory (raw M_r, c_w = 0): step {i}", {})[title] = [
            "Multiline",
            [_exact(_q_tag(i, j)), _exact(_m_tag(i, j, 0.0))],
        ]
    return layout


# -- writing -------------------------------------------------------------------------------------
def _write_run(
    writer: SummaryWriter, traj: Trajectory, c_w: float, *, max_points: int, histogram_every: int | None
) -> None:
    t = to_numpy(traj.t)
    idx = _subsample(t, traj.change_times, max_points)
    n = traj.x.shape[-1]
    series: list[tuple[str, np.ndarray]] = [
        ("t", t),
        ("y", to_numpy(traj.y)),
        ("y_d", to_numpy(traj.y_d)),
        ("u", to_numpy(traj.u)),
    ]
    e, K = to_numpy(traj.e), to_numpy(traj.K)
    Wn, Vn, mun = to_numpy(traj.W_hat_norm), to_numpy(traj.V_hat_norm), to_numpy(traj.mu_norm)
    series += [(f"e/e_{i + 1}", e[:, i]) for i in range(n)]
    series += [(f"K/K_{i + 1}", K[:, i]) for i in range(n)]
    series += [(f"norms/W_hat_{i + 1}", Wn[:, i]) for i in range(n)]
    series += [(f"norms/V_hat_{i + 1}", Vn[:, i]) for i in range(n)]
    has_memory = [k < len(traj.M_r) and traj.M_r[k] is not None for k in range(n)]
    series += [(f"norms/mu_{i + 1}", mun[:, i]) for i in range(n) if has_memory[i]]
    hist: list[tuple[str, np.ndarray]] = []
    for i, q, M in _memory_steps(traj):
        qn = to_numpy(q)
        hist.append((f"hidden/q_{i}", qn))
        Mn = None if M is None else (to_numpy(M) / c_w if c_w > 0 else to_numpy(M))
        for j in range(qn.shape[-1]):
            series.append((_q_tag(i, j + 1), qn[:, j]))
            if Mn is not None:
                series.append((_m_tag(i, j + 1, c_w), Mn[:, j]))

    # one event per logged time point holding every scalar (far faster than add_scalar per tag)
    tags = [s[0] for s in series]
    table = np.stack([s[1] for s in series], axis=1)[idx]  # (P, n_tags)
    t0_wall = time.time()
    fw = writer.file_writer
    for row, k in zip(table, idx):
        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(v)) for tag, v in zip(tags, row)])
        fw.add_summary(summary, int(k), t0_wall + float(t[k] - t[0]))

    if hist:
        every = histogram_every or max(1, math.ceil(len(idx) / DEFAULT_HISTOGRAMS))
        picks = list(range(0, len(idx), every))
        if picks[-1] != len(idx) - 1:
            picks.append(len(idx) - 1)
        for p in picks:
            k = int(idx[p])
            for tag, qn in hist:
                if not np.isfinite(qn[k]).all():  # a partial (failed) trajectory: no histogram of NaN
                    continue
                writer.add_histogram(tag, qn[k], global_step=k, walltime=t0_wall + float(t[k] - t[0]))


def _experiment_summary(flat_hp: Mapping[str, dict], flat_mt: Mapping[str, dict]):
    """The hparams plugin's experiment summary over the union of all runs' keys."""
    union_hp: dict[str, Any] = {}
    for d in flat_hp.values():
        for k, v in d.items():
            union_hp.setdefault(k, v)
    union_mt = {k: 0.0 for d in flat_mt.values() for k in d}
    exp, _, _ = _hparams_summaries(union_hp, union_mt)
    return exp


def _write_hparams(writer: SummaryWriter, exp, hp: dict, mt: dict, *, step: int) -> None:
    _, ssi, sei = _hparams_summaries(hp, mt)
    fw = writer.file_writer
    fw.add_summary(exp, step)
    fw.add_summary(ssi, step)
    fw.add_summary(sei, step)
    for tag, v in mt.items():
        writer.add_scalar(tag, v, step)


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


def _hparam_dict(name: str, c_w: float, given: Mapping | None) -> dict[str, Any]:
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
    out.setdefault("c_w", c_w)
    return out


def _metric_dict(name: str, given: Mapping | None) -> dict[str, float]:
    out = {}
    for k, v in _flatten(given or {}).items():
        v = _scalar(v)
        if v is None:
            v = math.nan
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ConfigError(
                f"metrics[{name!r}][{k!r}]: expected a real number or None, got {v!r}", key="metrics"
            )
        out[f"metrics/{k}"] = float(v)
    return out

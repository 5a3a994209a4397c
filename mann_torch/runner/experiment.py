"""Run a validated config: check it, solve every controller and write a run directory.

Everything that can be checked before solving is checked before the run directory exists
(:func:`prepare_experiment`): the plant factory and its functions on probe states, the weights
files, the reference and its derivatives on the output grid, the settling band, the initial
state against ``solver.max_abs_state``, and the memory and work the solves imply
(:mod:`mann_torch.runner.budget`). A failure there is a :class:`~mann_torch.ConfigError` naming the
key (the CLI's exit status 2) and nothing is written.

The run directory (never an existing one) then holds ``status.json`` (:mod:`~.rundir`),
``config.yaml`` (the resolved config), ``metrics.json``, ``table.md``,
``trajectory_<controller>.npz`` (``trajectory_<controller>.partial.npz`` for a controller whose
solve failed: what was solved before the failure), ``tensorboard/`` (one run per controller that
finished) and ``figures/*.png``. ``metrics.json`` and ``table.md`` are rewritten after every
controller, so an interrupted run keeps the controllers it finished; a failure after a solve
(metrics, TensorBoard, figures) is recorded and never discards what was solved. A file that
cannot be written (a full disk) is recorded too and the run solves on: every unwritten file is
named in the run's failures. Controller names whose files would collide (``a`` and ``a.partial``,
names equal but for case) are refused before anything is written (:func:`check_output_names`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..changes import regime_visits
from ..errors import ConfigError, OutputError, SimulationError
from ..outputs.metrics import WINDOW_SCALARS, change_metrics, run_metrics, startup_metrics
from ..outputs.report import criteria_table, effort_table, failure_lines, regime_table, settling_table
from ..solve.simulate import output_times, simulate
from ..solve.trajectory import Trajectory, to_numpy
from .budget import (
    available_memory,
    check_memory,
    check_work,
    dominant_key,
    estimate_solve,
    output_points,
    state_layout,
)
from .builders import (
    build_changes,
    build_initial_state,
    build_loops,
    build_plant,
    build_reference,
    check_plant_at,
)
from .config import ExperimentConfig, RegimeSpec, ScenarioSpec, dump_config
from .rundir import RunDir, atomic_savez, atomic_write_text, new_run_dir, staged_dir

__all__ = [
    "RunResult",
    "PreparedRun",
    "ProgressBar",
    "prepare_experiment",
    "run_experiment",
    "solve_controller",
    "check_start",
    "failure_status",
    "controller_metrics",
    "new_run_dir",
    "atomic_write_text",
    "band_of",
    "settling_band",
    "trajectory_file",
    "one_line",
]

#: ``max_memory`` default: ask the operating system what is available.
AUTO = "auto"


@dataclass
class RunResult:
    """What a run produced: its directory, the metrics mapping and each controller's trajectory
    (partial ones included, with ``complete=False``)."""

    run_dir: Path
    metrics: dict
    trajectories: dict[str, Trajectory] = field(default_factory=dict)
    #: ``table.md``'s text (printed by the CLI, also when the file could not be written)
    table: str = ""

    @property
    def ok(self) -> bool:
        return self.metrics.get("status") == "complete"

    @property
    def failures(self) -> list[str]:
        """One line per failure (controller or output), as the CLI prints them."""
        return failure_lines(self.metrics)


def one_line(text: object, limit: int = 400) -> str:
    """``text`` on one line (newlines folded), cut to ``limit`` characters."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def trajectory_file(name: str, complete: bool) -> str:
    """``trajectory_<name>.npz``, or ``trajectory_<name>.partial.npz`` for the partial trajectory of a
    failed solve."""
    return f"trajectory_{name}.npz" if complete else f"trajectory_{name}.partial.npz"


def controller_files(name: str) -> list[str]:
    """Every path a run writes for controller ``name`` (relative to the run directory), temporaries
    included: its trajectory (complete or partial, :func:`trajectory_file`, each through a
    temporary sibling), its memory figure and its TensorBoard run."""
    traj = [trajectory_file(name, True), trajectory_file(name, False)]
    return [*traj, *(f + ".tmp.npz" for f in traj), f"figures/memory_{name}.png", f"tensorboard/{name}"]


def check_output_names(cfg: ExperimentConfig) -> None:
    """Refuse controller names whose files would collide (module docstring): ``a`` and ``a.partial``
    would both write ``trajectory_a.partial.npz``, one overwriting the other's partial trajectory;
    names equal but for case are one file on a case-insensitive file system.

    Raises
    ------
    ConfigError
        Naming ``controllers.<name>`` of the second controller of a colliding pair.
    """
    owner: dict[str, str] = {}
    for name in cfg.controllers:
        for f in controller_files(name):
            other = owner.setdefault(f.casefold(), name)
            if other != name:
                raise ConfigError(
                    f"controllers.{name}: controllers {other!r} and {name!r} would both write {f!r} in the "
                    "run directory (names are parts of file names, compared ignoring case); rename one",
                    key=f"controllers.{name}",
                )


def band_of(cfg: ExperimentConfig, traj: Trajectory) -> float:
    """The absolute settling band: ``band * max|y_d|`` over the trajectory if relative, else ``band``."""
    if cfg.settling.relative:
        return float(cfg.settling.band * traj.y_d.abs().max())
    return float(cfg.settling.band)


def settling_band(cfg: ExperimentConfig, reference, n: int, change_times) -> float:
    """The absolute settling band of ``cfg``, from the reference on the output grid (before solving).

    Also checks that ``y_d`` and its derivatives up to order ``n`` (the networks' inputs) are
    finite on the grid.

    Raises
    ------
    ConfigError
        ``reference`` for a non-finite ``y_d^(k)``; ``settling.relative`` for a relative band
        that is 0 because ``y_d`` is 0 over the whole horizon.
    """
    t = output_times(0.0, cfg.horizon, cfg.solver.dt_out, change_times)
    with torch.no_grad():
        y = reference.derivatives(t, n)
    bad = ~torch.isfinite(y)
    if bad.any():
        i, k = (int(v) for v in torch.nonzero(bad)[0][-2:])
        what = "y_d" if k == 0 else f"y_d^({k})"
        raise ConfigError(
            f"reference: {what} is {float(y[i, k]):g} at t = {float(t[i]):g} s (the networks take y_d and "
            f"its derivatives up to order n = {n}); change the reference's parameters",
            key="reference",
        )
    if not cfg.settling.relative:
        return float(cfg.settling.band)
    peak = float(y[:, 0].abs().max())
    if peak == 0.0:
        raise ConfigError(
            f"settling.relative: the band is relative to max|y_d| = 0 over the horizon, so it would be 0 "
            f"and no error settles; set settling.relative: false with an absolute settling.band "
            f"(now {cfg.settling.band:g}), or a nonzero reference",
            key="settling.relative",
        )
    return float(cfg.settling.band * peak)


class ProgressBar:
    """A tqdm bar over simulated time (off when not on a terminal, or when asked)."""

    def __init__(self, enabled: bool, total: float, desc: str):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=round(total, 6),
                desc=desc,
                unit="s sim",
                disable=None,
                leave=False,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| t = {n:.2f}/{total:g} s "
                "[{elapsed}<{remaining}]",
            )
        self.last = 0.0

    def __call__(self, t: float, t_end: float) -> None:
        if self.bar is not None:
            self.bar.update(round(t - self.last, 6))
            self.last = t

    def close(self):
        if self.bar is not None:
            self.bar.close()


def failure_status(exc: BaseException, traj: Trajectory | None = None) -> dict:
    """The status mapping of a failed solve: ``message`` (one line), ``t_bad``, ``component``,
    ``t_interval`` and ``t_failed`` (the first of them known, else the last time reached)."""
    t_bad = getattr(exc, "t_bad", None)
    interval = getattr(exc, "t_interval", None)
    if isinstance(exc, SimulationError):
        message = str(exc)
    elif isinstance(exc, MemoryError):
        message = f"out of memory ({exc or 'MemoryError'}); see the estimate in the README, lower the sizes"
    else:
        message = f"{type(exc).__name__}: {exc}"
    t_failed = t_bad if t_bad is not None else (interval[0] if interval else None)
    if t_failed is None and traj is not None and len(traj.t):
        t_failed = float(traj.t[-1])
    return {
        "status": "failed",
        "stage": "solve",
        "message": one_line(message),
        "t_bad": t_bad,
        "component": getattr(exc, "component", None),
        "t_interval": list(interval) if interval else None,
        "t_failed": t_failed,
    }


def solve_controller(
    cfg: ExperimentConfig,
    name: str,
    loop,
    x0,
    *,
    progress: bool = False,
    record="default",
    batched: bool = False,
):
    """Solve one controller's closed loop; returns ``(trajectory or None, status dict)``: what a run
    does per controller and a sweep per point whose group's batched solve failed.

    A :class:`~mann_torch.SimulationError` gives the partial trajectory it carries; any other
    exception of the solve (a plant function raising, memory running out) fails this controller
    alone, with the exception's type and message, so the others still run. ``batched``: the
    solver options a sweep's groups use (:meth:`~mann_torch.runner.config.SolverSpec.simulate_kwargs`).
    """
    bar = ProgressBar(progress, cfg.horizon, name)
    try:
        traj = simulate(
            loop,
            x0,
            (0.0, cfg.horizon),
            progress=bar,
            record=record,
            **cfg.solver.simulate_kwargs(batched=batched),
        )
        return traj, {"status": "ok"}
    except SimulationError as exc:
        return exc.trajectory, failure_status(exc, exc.trajectory)
    except Exception as exc:
        return None, failure_status(exc)
    finally:
        bar.close()


def _partial_changes(t: np.ndarray, e1: np.ndarray, change_times, band: float, horizon: float) -> list[dict]:
    """Per-change metrics of a trajectory that stops at ``t[-1]`` before the horizon: windows
    solved whole as for a complete run, the others ``incomplete`` (with the peak of what was solved)."""
    times = sorted(float(c) for c in change_times)
    ends = times[1:] + [float(horizon)]
    t_reached = float(t[-1]) if len(t) else 0.0
    k = sum(1 for e in ends if e <= t_reached + 1e-12)
    out = []
    if k:
        keep = t < ends[k - 1] - 1e-12 if k < len(times) else np.ones(len(t), bool)
        out = [c.as_dict() for c in change_metrics(t[keep], e1[keep], times[:k], band, ends[k - 1])]
    for i in range(k, len(times)):
        w = (t >= times[i] - 1e-12) & (t <= ends[i] + 1e-12)
        a = np.abs(e1[w])
        out.append(
            {
                "index": i + 1,
                "t": times[i],
                "t_next": ends[i],
                "settling_time": None,
                "peak_abs_error": float(np.nanmax(a)) if np.isfinite(a).any() else None,
                "final_abs_error": None,
                "incomplete": True,
            }
        )
    return out


def tag_regimes(changes: list[dict], spec: RegimeSpec) -> None:
    """Mark each change window of a recurring-regime schedule with the regime it enters (``regime``,
    0-based in the order of ``spec.regimes``; ``level``) and its ``visit`` of that regime, 1-based
    (:func:`~mann_torch.changes.regime_visits` plus one): the run's start is regime 0's first visit,
    so the first change into regime 0 is its 2nd. A change at ``t = 0`` (a first level other than
    the neutral one) opens regime 0's first visit."""
    at_zero = 1 if changes and changes[0]["t"] <= 1e-12 else 0
    visits = regime_visits(len(changes) - at_zero, len(spec.regimes))
    for i, c in enumerate(changes):
        r, v = (0, 0) if i < at_zero else visits[i - at_zero]
        c["regime"], c["level"], c["visit"] = r, spec.regimes[r], v + 1


def controller_metrics(
    cfg: ExperimentConfig, traj: Trajectory | None, status: dict, band: float | None = None
) -> dict:
    """The metrics entry of one controller: its status and, from the (possibly partial)
    trajectory, the per-change metrics (:func:`~mann_torch.outputs.metrics.change_metrics`).

    ``band``: the absolute settling band (default: :func:`band_of` the trajectory). A failure
    while computing the metrics marks the entry failed (``stage: metrics``); it never raises.
    """
    m: dict[str, Any] = dict(status)
    if traj is None or len(traj.t) == 0:
        return m
    m["nfe"] = int(traj.nfe)
    m["solve_time_s"] = float(traj.solve_time_s)
    try:
        band = band_of(cfg, traj) if band is None else band
        t = to_numpy(traj.t)
        e1 = to_numpy(traj.e[:, 0])
        m["band"] = band
        if status["status"] == "ok":
            signals = {
                "u": to_numpy(traj.u),
                "W_hat_norm": to_numpy(traj.W_hat_norm),
                "V_hat_norm": to_numpy(traj.V_hat_norm),
            }
            hidden = {}
            if any(q is not None for q in traj.q):  # hidden share and W-path gain (record level default)
                hidden = {
                    k: [None if v is None else to_numpy(v) for v in getattr(traj, k)] for k in ("q", "M_r")
                }
            hidden["y_d"] = to_numpy(traj.y_d)  # the step_info metrics of each window
            m["changes"] = [
                c.as_dict()
                for c in change_metrics(t, e1, traj.change_times, band, cfg.horizon, **signals, **hidden)
            ]
            m["startup"] = startup_metrics(t, e1, traj.change_times, band, **signals, **hidden).as_dict()
            m.update(run_metrics(t, e1, traj.change_times, **signals))
        else:
            m["t_reached"] = float(t[-1])
            m["changes"] = _partial_changes(t, e1, traj.change_times, band, cfg.horizon)
        if isinstance(cfg.changes, RegimeSpec):
            tag_regimes(m["changes"], cfg.changes)
    except Exception as exc:  # the trajectory is saved already: record the failure, keep going
        m.update(
            status="failed",
            stage="metrics",
            message=one_line(f"metrics failed: {type(exc).__name__}: {exc}"),
        )
        m.pop("changes", None)
    return m


# -- checks before solving ----------------------------------------------------------------------
@dataclass
class PreparedRun:
    """A config checked and built: one closed loop per controller, with what was assumed."""

    cfg: ExperimentConfig
    loops: dict[str, tuple]
    band: float
    change_times: list[float]
    notes: list[str]
    memory_bytes: int


def _change_notes(cfg: ExperimentConfig, sched) -> list[str]:
    """Notes on a scenario preset's changes that lie past the horizon (an explicit list's are refused)."""
    if not isinstance(cfg.changes, ScenarioSpec):
        return []
    past = sorted({c.t for c in sched.changes if c.t >= cfg.horizon})
    if not past:
        return []
    ts = ", ".join(f"{t:g}" for t in past)
    return [
        f"changes: scenario {cfg.changes.scenario}'s changes at t = {ts} s lie at or past the horizon "
        f"({cfg.horizon:g} s) and are not applied"
    ]


def _paper_notes(cfg: ExperimentConfig, n_changes: int) -> list[str]:
    if cfg.paper is None:
        return []
    cut = sorted(k for k, v in cfg.paper.settling_times.items() if any(x is not None for x in v[n_changes:]))
    if not cut:
        return []
    return [
        f"paper.settling_times: values past the {n_changes} change(s) inside the horizon are not shown "
        f"(controllers {cut})"
    ]


def prepare_experiment(
    cfg: ExperimentConfig,
    *,
    base_dir: Path | None = None,
    allow_import: tuple[str, ...] = (),
    max_memory: int | str | None = AUTO,
) -> PreparedRun:
    """Check ``cfg`` as far as it can be checked without solving, and build its closed loops.

    Parameters
    ----------
    base_dir:
        The config's folder: relative weights files and plant-factory modules are found there
        (factories also in the working directory; :mod:`~mann_torch.runner.imports`).
    allow_import:
        Packages trusted as factory modules besides those (``--allow-import``).
    max_memory:
        Bytes the solves may use: ``"auto"`` (what the operating system reports available),
        a number, or ``None`` (no check).

    Raises
    ------
    ConfigError
        Naming the key, for anything that would fail or not fit (module docstring).
    """
    limit = available_memory() if max_memory == AUTO else max_memory
    notes: list[str] = []
    check_output_names(cfg)
    plant = build_plant(cfg, base_dir, allow_import=allow_import)
    n = plant.n
    x0 = build_initial_state(cfg, n)
    check_plant_at(cfg, plant, x0)  # the functions at the initial state too
    sched = build_changes(cfg, n)
    notes += _change_notes(cfg, sched)
    change_times = sched.change_times(0.0, cfg.horizon)
    notes += _paper_notes(cfg, len(change_times))
    T = output_points(cfg, len(change_times))
    check_work(cfg, T, len(change_times))

    # memory: every controller's recorded signals are kept; one solve's working set at a time
    estimates = {}
    for name in cfg.controllers:
        layout = state_layout(cfg, name, n)
        if layout is None:
            raise ConfigError(
                f"plant.params.n: a plant of order {n} gives controller {name!r} a state of more than 2^64 "
                "entries (x_tilde_k holds every earlier network's weights); lower the order",
                key="plant.params.n",
            )
        estimates[name] = (layout, estimate_solve(layout, cfg, T, 1, "default"))
    kept = sum(est.signals for _, est in estimates.values())
    worst = max(estimates, key=lambda k: estimates[k][1].solver + estimates[k][1].recorder)
    need = kept + estimates[worst][1].solver + estimates[worst][1].recorder
    biggest = max(estimates, key=lambda k: estimates[k][1].total)
    key, hint = dominant_key(cfg, biggest, estimates[biggest][1])
    check_memory(need, limit, f"solving {len(cfg.controllers)} controller(s)", key, hint=hint)

    band = settling_band(cfg, build_reference(cfg), n, change_times)
    loops = build_loops(cfg, base_dir=base_dir, notes=notes, plant=plant)
    for name, (loop, x0) in loops.items():
        assert loop.layout.D == estimates[name][0].D, (loop.layout.D, estimates[name][0].D)
        check_start(cfg, name, loop, x0)
    return PreparedRun(cfg, loops, band, change_times, notes, need)


def check_start(cfg: ExperimentConfig, name: str, loop, x0, *, weights: bool = True) -> None:
    """Refuse a closed loop whose initial state (``x0``, weights, memories) already counts as
    diverged: an entry not below ``solver.max_abs_state`` (naming ``initial_state`` or the
    controller's ``initial_weights``). ``weights=False`` checks ``x0`` alone."""
    if not float(x0.abs().max()) < cfg.solver.max_abs_state:
        raise ConfigError(
            f"initial_state: expected entries below solver.max_abs_state = {cfg.solver.max_abs_state:g} "
            f"in magnitude (a larger state counts as diverged), got {cfg.initial_state}",
            key="initial_state",
        )
    if not weights:
        return
    peak = float(loop.initial_state(x0).abs().max())
    if not (peak < cfg.solver.max_abs_state and math.isfinite(peak)):
        w = cfg.weights_for(name)
        wkey = (
            f"controllers.{name}.initial_weights"
            if cfg.controllers[name].initial_weights
            else "initial_weights"
        )
        wkey += ".file" if w.file else ".scale"
        raise ConfigError(
            f"{wkey}: controller {name!r} starts with a weight of magnitude {peak:g}, not below "
            f"solver.max_abs_state = {cfg.solver.max_abs_state:g} (it would count as diverged at t = 0)",
            key=wkey,
        )


# -- the run ------------------------------------------------------------------------------------
def _metrics_doc(cfg, status: str, change_times, band, ctrl_metrics, notes, output_errors) -> dict:
    doc = {
        "experiment": cfg.name,
        "status": status,
        "horizon": cfg.horizon,
        "change_times": change_times,
        "band": band,
        "controllers": ctrl_metrics,
    }
    doc["notes"] = notes
    doc["output_errors"] = output_errors  # appended to as outputs fail
    if cfg.paper is not None:
        doc["paper"] = {"settling_times": cfg.paper.settling_times}
    return doc


def table_text(cfg: ExperimentConfig, doc: dict) -> str:
    """The run's ``table.md``: the settling table (and the effort and regime tables) of ``doc``."""
    paper = cfg.paper.settling_times if cfg.paper else None
    ctrls = doc["controllers"]
    baseline = cfg.baseline(ctrls) or "nn"
    head = f"# {cfg.name}\n\n{cfg.description}\n\n"
    if doc["status"] != "complete":
        failed = sum(1 for m in ctrls.values() if m.get("status") != "ok")
        head += (
            f"**Run status: {doc['status']}** ({len(ctrls)} of {len(cfg.controllers)} controllers ran, "
            f"{failed} failed)\n\n"
        )
    effort = effort_table(doc)
    body = settling_table(doc, baseline=baseline, paper=paper)
    if effort:
        body += "\n## Control effort and weight drift\n\n" + effort
    criteria = criteria_table(doc)
    if criteria:
        body += "\n## Integral criteria and step response per change\n\n" + criteria
    regimes = regime_table(doc)
    if regimes:
        body += "\n## Recurring regimes\n\n" + regimes
    return head + body


class _Writes:
    """The run's file writes and its other outputs' failures (TensorBoard, figures): each failure is
    recorded, one line per output (the latest), and the run goes on, so a full disk costs the files
    that did not fit and never the solves after them; a file written whole later (``metrics.json``
    rewritten after each controller) is no failure. ``errors`` (the metrics' ``output_errors``) is
    kept equal to the lines, failed files first."""

    def __init__(self, run_dir: Path, errors: list[str]):
        self.run_dir, self.errors = run_dir, errors
        self.failed: dict[str, str] = {}  # file name -> line
        self.others: dict[str, str] = {}  # output (tensorboard, figures) -> line

    def __call__(self, write, name: str, *args) -> bool:
        try:
            write(self.run_dir / name, *args)
        except OutputError as exc:
            self.failed[name] = one_line(exc)
        else:
            self.failed.pop(name, None)
        self._sync()
        return name not in self.failed

    def record(self, name: str, line: str, *, file: bool = True) -> None:
        """A failure of the output ``name`` (a file of the run directory, or another output)."""
        (self.failed if file else self.others)[name] = one_line(line)
        self._sync()

    def unwritten(self) -> list[str]:
        """The outputs not written: file names, then ``tensorboard`` or ``figures``."""
        return [*self.failed, *self.others]

    def _sync(self) -> None:
        self.errors[:] = [*self.failed.values(), *self.others.values()]

    def tables(self, cfg: ExperimentConfig, doc: dict) -> str:
        """Write ``metrics.json`` and ``table.md``; returns the table's text."""
        self(atomic_write_text, "metrics.json", json.dumps(doc, indent=2, default=_json_default))
        text = table_text(cfg, doc)
        self(atomic_write_text, "table.md", text)
        return text


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def run_experiment(
    cfg: ExperimentConfig,
    *,
    out_dir: str | Path | None = None,
    base_dir: Path | None = None,
    progress: bool | None = None,
    allow_import: tuple[str, ...] = (),
    max_memory: int | str | None = AUTO,
    out_key: str | None = None,
) -> RunResult:
    """Check ``cfg`` (:func:`prepare_experiment`), solve every controller and write a new run directory
    under ``out_dir`` (default ``cfg.output.dir``).

    Parameters
    ----------
    base_dir, allow_import, max_memory:
        As for :func:`prepare_experiment`.
    out_key:
        The name of the output folder in error messages (default ``output.dir``, or ``out_dir``).

    Returns
    -------
    RunResult
        ``ok`` unless a controller or an output failed; ``metrics["status"]`` is ``"complete"``
        or ``"failed"`` (the run directory's ``status.json`` says the same). A file that cannot
        be written (disk full) fails the run but not the solves: every controller is solved, and
        ``metrics["output_errors"]`` (the CLI's stderr) names each file not written.

    Raises
    ------
    ConfigError
        Before anything is written (a bad config, an output folder that cannot hold directories).
    Interrupted
        After ``status.json`` and ``metrics.json`` say ``interrupted`` (with the controllers
        finished so far), naming the directory (:meth:`~mann_torch.runner.rundir.RunDir.interrupt`).
    """
    prep = prepare_experiment(cfg, base_dir=base_dir, allow_import=allow_import, max_memory=max_memory)
    key = out_key or ("out_dir" if out_dir is not None else "output.dir")
    root = out_dir if out_dir is not None else cfg.output.dir
    rd = RunDir.create(root, cfg.name, "run", len(cfg.controllers), key=key)
    run_dir, status = rd.path, rd.status
    progress = cfg.output.progress if progress is None else progress
    trajs: dict[str, Trajectory] = {}
    ctrl_metrics: dict[str, dict] = {}
    output_errors: list[str] = []
    doc = _metrics_doc(cfg, "running", prep.change_times, prep.band, ctrl_metrics, prep.notes, output_errors)
    writes = _Writes(run_dir, output_errors)
    table = ""
    solved = None  # the controller solved and not yet recorded: (name, trajectory, its status)

    def record(name: str, traj: Trajectory | None, st: dict) -> None:
        """Write one solved controller's trajectory and add its metrics."""
        written = False
        if traj is not None:
            trajs[name] = traj
            if cfg.output.save_trajectory:
                arrays = traj.as_numpy()
                arrays["complete"] = np.asarray(traj.complete)
                if not traj.complete and st.get("t_failed") is not None:
                    arrays["t_failed"] = np.asarray(st["t_failed"], dtype=float)
                written = writes(atomic_savez, trajectory_file(name, traj.complete), arrays)
        m = controller_metrics(cfg, traj, st, band=prep.band)
        if cfg.controllers[name].label:
            m["label"] = cfg.controllers[name].label
        if written and not traj.complete:
            m["trajectory_file"] = trajectory_file(name, False)
        ctrl_metrics[name] = m

    try:
        writes(atomic_write_text, "config.yaml", dump_config(cfg))
        for name in cfg.controllers:
            loop, x0 = prep.loops[name]
            solved = (name, *solve_controller(cfg, name, loop, x0, progress=progress))
            record(*solved)
            solved = None
            table = writes.tables(cfg, doc)
            status.try_update(done=len(ctrl_metrics))
        ok = {k: v for k, v in trajs.items() if ctrl_metrics[k]["status"] == "ok"}
        _write_extras(cfg, run_dir, ok, ctrl_metrics, prep, writes)
        failed = [k for k, m in ctrl_metrics.items() if m["status"] != "ok"]
        doc["status"] = "failed" if failed or output_errors else "complete"
        table = writes.tables(cfg, doc)
        if output_errors and doc["status"] == "complete":  # a table that did not fit fails the run too
            doc["status"] = "failed"
            table = writes.tables(cfg, doc)
        final = doc["status"]
        summary = ", ".join(
            part
            for part in (
                f"{len(failed)} controller(s) failed" if failed else "",
                f"{len(output_errors)} output(s) not written: {', '.join(writes.unwritten())}"
                if output_errors
                else "",
            )
            if part
        )
        if not status.try_update(final, message=summary) and final == "complete":
            doc["status"] = "failed"
            writes.record("status.json", f"could not write {run_dir / 'status.json'}")
    except KeyboardInterrupt as exc:
        doc["status"] = "interrupted"
        if solved is not None and solved[0] not in ctrl_metrics:  # a solved controller: keep it
            record(*solved)
        done = list(ctrl_metrics)
        summary = f"{len(done)} of {len(cfg.controllers)} controllers finished ({', '.join(done) or 'none'})"
        writes.tables(cfg, doc)
        raise rd.interrupt(exc, summary) from None
    except Exception as exc:  # a defect: the directory must not stay "running"
        rd.defect(exc)
        raise
    return RunResult(run_dir, doc, trajs, table)


def _write_extras(
    cfg, run_dir: Path, ok: dict, ctrl_metrics: dict, prep: PreparedRun, writes: _Writes
) -> None:
    """TensorBoard events and figures of the controllers that finished; a failure is recorded in
    ``writes`` (one line) and leaves no partial folder behind."""
    if cfg.output.tensorboard and ok:
        try:
            from ..outputs.tensorboard import write_tensorboard

            consts = {k: cfg.constants_for(k) for k in ok}
            with staged_dir(run_dir / "tensorboard") as tb:
                write_tensorboard(
                    tb,
                    ok,
                    c_w={k: consts[k]["c_w"] for k in ok},
                    memory={k: cfg.controllers[k].memory for k in ok},
                    hparams={k: {"memory": cfg.controllers[k].memory, **consts[k]} for k in ok},
                    metrics={k: scalar_metrics(ctrl_metrics[k], cfg.horizon) for k in ok},
                    max_points=cfg.output.tensorboard_points,
                )
        except Exception as exc:
            writes.record("tensorboard", f"tensorboard: {type(exc).__name__}: {exc}", file=False)
    if cfg.output.figures and ok:
        try:
            with staged_dir(run_dir / "figures") as fig_dir:
                _figures(cfg, ok, fig_dir, prep.change_times, prep.band)
        except Exception as exc:
            writes.record("figures", f"figures: {type(exc).__name__}: {exc}", file=False)


def scalar_metrics(m: dict, horizon: float) -> dict[str, float | None]:
    """The TensorBoard metrics of one controller's metrics entry, named ``<quantity>_<unit>/<where>``
    (:func:`~mann_torch.outputs.tensorboard.write_tensorboard`); ``u`` in the plant input's units."""
    out: dict[str, float | None] = {}
    for c in m["changes"]:  # None (not settled) is written as NaN by write_tensorboard
        where = f"change_{c['index']}_at_{c['t']:g}s"
        out[f"settling_time_s/{where}"] = c["settling_time"]
        out[f"peak_abs_e_1/{where}"] = c["peak_abs_error"]
        out[f"peak_abs_u/{where}"] = c.get("peak_abs_u")
        out[f"rms_u/{where}"] = c.get("rms_u")
        out.update({f"{name}/{where}": c[key] for key, name in WINDOW_SCALARS.items() if key in c})
    out[f"final_abs_e_1/at_{horizon:g}s"] = m["final_abs_error"]
    if m.get("peak_abs_error_after_first_change") is not None:
        out["peak_abs_e_1/after_first_change"] = m["peak_abs_error_after_first_change"]
    for key in ("peak_abs_u", "rms_u", "total_variation_u"):
        if m.get(key) is not None:
            out[f"{key}/whole_run"] = m[key]
    for key in ("W_hat_norm_drift", "V_hat_norm_drift"):
        for k, v in enumerate(m.get(key) or [], start=1):
            out[f"{key}/step_{k}_whole_run"] = v
    return out


def _figures(cfg: ExperimentConfig, trajs: dict[str, Trajectory], fig_dir: Path, change_times, band) -> None:
    from ..outputs.plots import plot_error_log, plot_memory, plot_response

    fmt, *extra = cfg.output.figure_formats
    labels = {k: cfg.controllers[k].label or k for k in trajs}
    plot_response(trajs, change_times, fig_dir / f"response.{fmt}", labels=labels, extra_formats=extra)
    plot_error_log(
        trajs, change_times, fig_dir / f"error_log.{fmt}", band=band, labels=labels, extra_formats=extra
    )
    if change_times:
        t_mem = change_times[min(cfg.output.memory_figure_change, len(change_times)) - 1]
        c_ws = {k: cfg.constants_for(k)["c_w"] for k in trajs}
        for name, traj in trajs.items():
            if traj.M_r and traj.M_r[0] is not None and cfg.controllers[name].memory == "dynamic":
                c_w = c_ws[name]
                if c_w > 0:
                    # the paper's bottom rows: q of the controllers without a written memory (c_w = 0, NN)
                    compare = {
                        labels[k]: v
                        for k, v in trajs.items()
                        if k != name
                        and (cfg.controllers[k].memory == "off" or c_ws[k] == 0)
                        and v.q
                        and v.q[0] is not None
                    }
                    plot_memory(
                        traj,
                        t_mem,
                        fig_dir / f"memory_{name}.{fmt}",
                        c_w=c_w,
                        compare=compare or None,
                        label=labels[name],
                        extra_formats=extra,
                    )

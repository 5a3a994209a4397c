r"""``simulate``: integrate a :class:`ClosedLoop` and record a :class:`Trajectory`.

Read top to bottom, a solve is: check the options (:func:`~mann_torch.solve.options.check_options`),
choose the right-hand side (the reference :class:`~mann_torch.closed_loop.IntervalField` or the
stacked :class:`~mann_torch.solve.stacked.StackedField`) and the driver (torchdiffeq, the integrator
of record, or the fast Dormand--Prince solver; :mod:`~mann_torch.solve.drivers`), then solve each
interval between abrupt changes with its own ``f`` map -- an adaptive solver never steps across a
change unaware -- streaming the rows to the :class:`~mann_torch.solve.recorder.Recorder`, and hand
back what it recorded. A failure at any point raises a :class:`SimulationError` that names the
first bad time and component and carries everything recorded before it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch
from torch import Tensor

from .._util import real_tensor, reject_unknown
from ..closed_loop import ClosedLoop, IntervalField
from ..errors import ConfigError, SimulationError
from .dopri5 import STEP_GROUP, BudgetExceeded, uses_batch_last
from .drivers import Budget, Driver, Fast, Torchdiffeq
from .options import (
    ADAPTIVE_METHODS,
    FIXED_METHODS,
    SOLVERS,
    Chunking,
    SolveOptions,
    check_options,
    check_work,
)
from .recorder import Divergence, Recorder
from .stacked import StackedField, stackable
from .trajectory import Trajectory

__all__ = ["simulate", "output_times", "ADAPTIVE_METHODS", "FIXED_METHODS", "SOLVERS", "Chunking"]


def output_times(
    t_start: float, t_end: float, dt_out: float, change_times, *, dtype=torch.float64, device=None
) -> Tensor:
    """A grid of spacing ``dt_out`` on ``[t_start, t_end]``, every change time and ``t_end`` added."""
    n = int((t_end - t_start) / dt_out + 1e-9)
    grid = [t_start + i * dt_out for i in range(n + 1)]
    pts = sorted({round(g, 12) for g in grid} | {float(c) for c in change_times} | {float(t_end)})
    return torch.tensor(pts, dtype=dtype, device=device)


def simulate(
    loop: ClosedLoop,
    x0,
    t_span: tuple[float, float] = (0.0, 30.0),
    *,
    dt_out: float = 0.01,
    method: str = "dopri5",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    step_size: float | None = None,
    max_segment: float | None = 1.0,
    record: str = "default",
    max_abs_state: float = 1e8,
    progress: Callable[[float, float], None] | None = None,
    solver: str = "torchdiffeq",
    compile: bool = False,
    max_nfe: int | None = 100_000,
    max_wall_s: float | None = None,
    rhs: str = "auto",
    chunking: Chunking | None = None,
    step_control: str = "shared",
    **kwargs,
) -> Trajectory:
    r"""Integrate the closed loop from ``x0`` and the modules' current weights over ``t_span``.

    Parameters
    ----------
    loop:
        The :class:`ClosedLoop`.
    x0:
        Initial plant state ``(*batch, n)`` (or ``(n,)``, broadcast to the batch).
    t_span:
        ``(t_start, t_end)`` in seconds.
    dt_out:
        Spacing of the recorded output times (change times are always added).
    method, rtol, atol, step_size:
        torchdiffeq solver and tolerances; ``step_size`` is required for fixed-step methods
        (``"rk4"``, ``"euler"``, ...) and optional (a first step) for adaptive ones.
    max_segment:
        Longest stretch (s) of output between progress reports and divergence checks; ``None``: one
        per interval between changes. torchdiffeq solves each stretch in its own call (its
        adaptive solvers restart their step size there); the fast solver solves each interval in
        one call and streams its rows in chunks of at most this length, so its steps do not depend
        on it, and a diverging solve stops within about this much output of the first bad row.
    record:
        ``"minimal"``, ``"default"`` or ``"full"`` (see :class:`Trajectory`).
    max_abs_state:
        A state entry above this magnitude counts as diverged.
    progress:
        Called as ``progress(t_reached, t_end)`` after each segment (torchdiffeq) or chunk (fast solver).
    solver:
        ``"torchdiffeq"`` (default, the integrator of record) or ``"fast"``: this package's
        Dormand--Prince solver (:func:`mann_torch.solve.dopri5.dopri5`), which takes torchdiffeq's
        dopri5 steps with less overhead (``method="dopri5"`` only; not differentiable).
    compile:
        With ``solver="fast"``: compile with ``torch.compile``. Below 32 plants each step is one
        compiled graph; from 32 plants, with the shared step on the CPU and where the plants can
        be cut into chunks (:meth:`~mann_torch.solve.stacked.StackedField.chunks`), each step is
        one compiled graph per chunk of at most
        :data:`~mann_torch.solve.dopri5.STEP_CHUNK` plants, else the stacked field is compiled and
        the steps run eagerly around it; the recorder is compiled for its chunks of full length
        (``record_points`` plant-times; shorter chunks are recorded eagerly). The first call of
        each shape compiles; past dynamo's recompile limit (graphs per function and process), or
        where a step cannot be one graph (the plant branching on a tensor's value, say: a warning
        says so), a solve whose steps are compiled steps uncompiled, with the same results.
        After its first steps such a solve skips dynamo's guard checks
        (``torch.compiler.set_stance``, which is process-wide): run no other compiled code in
        another thread meanwhile.
    max_nfe:
        Budget of right-hand-side evaluations for the whole solve (a 30 s paper scenario needs
        about 5,000); past it the solve stops with a :class:`SimulationError` instead of crawling
        through a stiff or runaway transient. ``None``: no limit.
    max_wall_s:
        Wall-clock budget (s) for the whole solve; past it the solve stops the same way. ``None``: no limit.
    rhs:
        The right-hand side: ``"reference"`` (:meth:`ClosedLoop.state_dot`, step by step as in the
        paper), ``"stacked"`` (:class:`~mann_torch.solve.stacked.StackedField`: the same equations
        with the steps' networks evaluated together) or ``"auto"``: stacked for the fast solver
        (when the controller can be stacked: every step a network of the same size and memory
        mode, no ``known_h`` step), else the reference. Both agree to rounding (tested).
    chunking:
        Memory knobs of the recorder and the fast solver's stream (:class:`Chunking`; the
        defaults hold at most 64 MiB of states).
    step_control:
        With ``solver="fast"`` and a batch: ``"shared"`` (default; torchdiffeq's) -- one step size
        for the batch, from the RMS error over all its plants; ``"per_plant"`` -- each plant its own
        time, step size, error norm and accept/reject, so that its solution equals its solve alone
        whatever its batch mates (a sweep point then does not change with the grid around it);
        ``"per_group"`` -- the shared step per group of at most
        :data:`~mann_torch.solve.dopri5.STEP_GROUP` plants (a plant's solution is its group's
        solved alone), the groups stepped in turn so that each stays in the cache: faster for
        big compiled batches on the CPU, for plants that share the controller's constants.
        docs/performance.md compares their cost.

    Returns
    -------
    Trajectory

    Raises
    ------
    ConfigError
        For an unknown keyword or a bad option (before anything is solved).
    SimulationError
        When the state becomes non-finite or exceeds ``max_abs_state``, the right-hand side
        returns a non-finite value, a budget is spent or the solver fails: the message names the
        first bad time and component where there is one, and ``.trajectory`` holds what was solved.
    """
    # -- 1. the options, checked once
    reject_unknown(kwargs, "simulate")
    if not isinstance(loop, ClosedLoop):
        raise ConfigError(f"loop: expected a ClosedLoop, got {type(loop).__name__}", key="loop")
    loop.check_dtype_and_device()  # a part converted on its own since the loop was built
    if progress is not None and not callable(progress):
        raise ConfigError(
            f"progress: expected None or a callable progress(t_reached, t_end), got {progress!r}",
            key="progress",
        )
    opts = check_options(
        t_span,
        dt_out=dt_out,
        method=method,
        rtol=rtol,
        atol=atol,
        step_size=step_size,
        max_segment=max_segment,
        record=record,
        max_abs_state=max_abs_state,
        solver=solver,
        compile=compile,
        max_nfe=max_nfe,
        max_wall_s=max_wall_s,
        rhs=rhs,
        chunking=chunking,
        step_control=step_control,
    )
    why_not_stacked = stackable(loop)
    if opts.rhs == "stacked" and why_not_stacked is not None:
        raise ConfigError(f"rhs: 'stacked' cannot evaluate this controller: {why_not_stacked}", key="rhs")

    # the work and memory, estimated before anything is allocated
    K = loop.controller.K
    x0 = real_tensor(x0, "x0", dtype=K.dtype, device=K.device)
    plants = loop.batch_shape(x0 if x0.dim() else None)
    if math.prod(plants) == 0:
        key = "x0" if x0.numel() == 0 else "batch_shape"
        raise ConfigError(
            f"{key}: expected a batch of at least one plant, got batch shape {tuple(plants)} (x0 of "
            f"shape {tuple(x0.shape)}, the loop's modules of batch shape {tuple(loop.batch_shape())}): "
            "nothing to simulate",
            key=key,
        )
    check_work(
        opts,
        n_changes=len(loop.changes.change_times(opts.t0, opts.t1)),
        plants=math.prod(plants),
        D=loop.state_size,
        n=loop.n,
        itemsize=K.element_size(),
    )

    # -- 2. the state, the right-hand side and the driver
    y = loop.initial_state(x0)
    batch = y.shape[:-1]
    big = uses_batch_last(StackedField, y.shape)  # the batch-last layout (the stacked field's rule)
    auto_stacked = opts.solver == "fast" and why_not_stacked is None
    stacked = opts.rhs == "stacked" or (opts.rhs == "auto" and auto_stacked)
    traceable = opts.compile and stacked and big  # compiled steps in chunks of columns (or field), recorder
    intervals = loop.changes.intervals(opts.t0, opts.t1, loop.n, dtype=y.dtype, device=y.device)
    change_times = loop.changes.change_times(opts.t0, opts.t1)
    t_all = output_times(opts.t0, opts.t1, opts.dt_out, change_times, dtype=y.dtype, device=y.device)
    layout = "batch-last" if opts.solver == "fast" and stacked and big else "batch-first"
    meta = dict(
        change_times=change_times,
        solver=dict(
            method=opts.method,
            rtol=opts.rtol,
            atol=opts.atol,
            step_size=opts.step_size,
            solver=opts.solver,
            compile=opts.compile,
            rhs="stacked" if stacked else "reference",
            layout=layout,
            step_control=opts.step_control,
        ),
    )

    def field_of(iv):
        if stacked:
            return StackedField(loop, iv.scale, iv.offset, batch, traceable=traceable)
        return IntervalField(loop, iv.scale, iv.offset)

    if opts.step_control == "per_group" and math.prod(batch) > STEP_GROUP:
        parts = field_of(intervals[0]).chunks(STEP_GROUP, balanced=True) if stacked and big else None
        if parts is None:
            raise ConfigError(
                "step_control: 'per_group' needs the stacked right-hand side and plants that share the "
                "controller's constants, the plant's functions and the reference, with no measurement "
                "noise (this batch's cannot be cut into groups); use 'per_plant' for plants that differ",
                key="step_control",
            )

    # one check of the vector field up front (torchcde style), none in the hot path
    probe = loop.evaluate(t_all[0], y, intervals[0].scale, intervals[0].offset).state_dot
    if probe.shape != y.shape:
        raise ConfigError(
            f"the closed loop's derivative has shape {tuple(probe.shape)}, but the state has shape "
            f"{tuple(y.shape)}: a plant, reference or constant returned an unexpected batch shape",
            key="loop",
        )
    driver: Driver = Fast(opts) if opts.solver == "fast" else Torchdiffeq(opts)
    recorder = Recorder(loop, len(t_all), opts, stacked=stacked, compile=traceable)
    budget = Budget(opts.max_nfe, opts.max_wall_s)
    start = time.perf_counter()
    failure = _Failure(loop, recorder, meta, budget, start, opts, tuple(batch))
    bad = _first_bad_state(y, opts.max_abs_state)
    if bad is not None:
        component, plant = bad
        name = loop.component_name(component)
        raise failure.error(
            f"the initial state is not finite or exceeds max_abs_state={opts.max_abs_state:g} at "
            f"{name}{failure._where(failure.recorder_batch(plant))}",
            y,
            t_bad=opts.t0,
            component=name,
        )

    # -- 3. each interval between changes, its rows streamed to the recorder
    for k, iv in enumerate(intervals):
        t_iv = t_all[(t_all >= iv.t_start) & (t_all <= iv.t_end)]
        if budget.left() is not None and budget.left() <= 0:
            raise failure.error(
                f"the solve needed more than max_nfe={opts.max_nfe} right-hand-side evaluations "
                f"before t = {iv.t_start:g} s",
                y,
                t_interval=(iv.t_start, iv.t_end),
            )
        recorder.start_interval(iv, len(t_iv), stage=opts.solver == "fast")
        stream = _Stream(recorder, t_iv, skip_first=k > 0, progress=progress, t_end=opts.t1)
        try:
            nfe = driver.solve(field_of(iv), y, t_iv, stream.emit, budget)
        except Exception as exc:
            budget.nfe += getattr(exc, "nfe", 0)
            if stream.raised is not None:  # the recorder's or progress's own error keeps its type
                raise stream.raised from None
            if stream.diverged is not None:  # rows handed over before the failure diverged first
                raise failure.diverged(stream.diverged, stream.t_bad) from None
            raise failure.solver_failed(exc, driver, stream.t_done(iv.t_start), float(t_iv[-1])) from None
        budget.nfe += nfe
        if stream.raised is not None:
            raise stream.raised
        if stream.diverged is not None:
            raise failure.diverged(stream.diverged, stream.t_bad)
        recorder.drain()
        y = recorder.last_state() if recorder.last is not None else y

    traj = recorder.trajectory(**meta, nfe=budget.nfe, final_state=y)
    traj.solve_time_s = time.perf_counter() - start
    return traj


class _Stream:
    """The ``emit`` of one interval: rows to the recorder (an interval's first row is the last row of
    the one before, recorded already), progress reports, and the first divergence or error seen."""

    def __init__(self, recorder: Recorder, t: Tensor, *, skip_first: bool, progress, t_end: float):
        self.recorder, self.t, self.skip_first, self.progress, self.t_end = (
            recorder,
            t,
            skip_first,
            progress,
            t_end,
        )
        self.diverged: Divergence | None = None
        self.t_bad = None
        self.raised: Exception | None = None
        self.reached = None

    def emit(self, j: int, rows: Tensor) -> bool:
        t_rows = self.t[j : j + len(rows)]
        try:
            bad = self.recorder.consume(t_rows, rows, 1 if j == 0 and self.skip_first else 0)
            if bad is None:
                self.reached = float(t_rows[-1])
                if self.progress is not None:
                    self.progress(self.reached, self.t_end)
        except Exception as exc:
            self.raised = exc
            return True
        if bad is not None:
            self.diverged, self.t_bad = bad, float(t_rows[bad.row])
        return bad is not None

    def t_done(self, t_start: float) -> float:
        """The last output time recorded in this interval (its start if none)."""
        return t_start if self.reached is None else self.reached


class _Failure:
    """Builds the :class:`SimulationError` of a failed solve, with the partial trajectory."""

    def __init__(
        self,
        loop,
        recorder: Recorder,
        meta: dict,
        budget: Budget,
        start: float,
        opts: SolveOptions,
        batch: tuple,
    ):
        self.loop, self.recorder, self.meta, self.budget, self.start, self.opts = (
            loop,
            recorder,
            meta,
            budget,
            start,
            opts,
        )
        self.batch = batch

    def error(self, message: str, y: Tensor | None = None, **kw) -> SimulationError:
        state = self.recorder.last_state()
        traj = self.recorder.trajectory(
            **self.meta, nfe=self.budget.nfe, complete=False, final_state=y if state is None else state
        )
        if traj is not None:
            traj.solve_time_s = time.perf_counter() - self.start
        return SimulationError(message, trajectory=traj, **kw)

    def _where(self, batch_index) -> str:
        return f" of batch element {tuple(batch_index)}" if batch_index else ""

    def diverged(self, bad: Divergence, t_bad: float) -> SimulationError:
        name = self.loop.component_name(bad.component)
        return self.error(
            f"the state diverged: {name}{self._where(bad.batch_index)} is {bad.value:g} (non-finite or above "
            f"max_abs_state={self.opts.max_abs_state:g}) first at t = {t_bad:g} s",
            t_bad=t_bad,
            component=name,
        )

    def solver_failed(self, exc: Exception, driver: Driver, t_a: float, t_b: float) -> SimulationError:
        if isinstance(exc, BudgetExceeded):
            if exc.kind == "wall":
                what = f"more than max_wall_s={self.opts.max_wall_s:g} s of wall-clock time"
            else:
                what = f"more than max_nfe={self.opts.max_nfe} right-hand-side evaluations"
            return self.error(
                f"the solve needed {what}; it stopped in [{t_a:g}, {t_b:g}] s (stiff or runaway?)",
                t_interval=(t_a, t_b),
            )
        found = driver.diagnose(exc)
        if found is not None:
            t_bad, what, component, flat_batch = found
            name = self.loop.component_name(component)
            batch = self.recorder_batch(flat_batch)
            kind = "the derivative of" if what == "derivative" else "the state"
            return self.error(
                f"{kind} {name}{self._where(batch)} became non-finite at t = {t_bad:g} s "
                f"(in a solver stage; the state was finite at t = {t_a:g} s)",
                t_bad=t_bad,
                component=name,
                t_interval=(t_a, t_b),
            )
        return self.error(
            f"the solver failed in [{t_a:g}, {t_b:g}] s ({type(exc).__name__}: {exc}); "
            f"the state was finite at t = {t_a:g} s",
            t_interval=(t_a, t_b),
        )

    def recorder_batch(self, flat: int) -> tuple:
        """A flat batch index as a batch index of the solve's batch shape."""
        if not self.batch:
            return ()
        return tuple(int(v) for v in torch.unravel_index(torch.tensor(flat), self.batch))


def _first_bad_state(y: Tensor, max_abs: float) -> tuple[int, int] | None:
    """``(component, flat plant index)`` of the first entry of ``y`` ``(*batch, D)`` (in batch order)
    not finite or above ``max_abs``."""
    bad = (~torch.isfinite(y) | (y.abs() > max_abs)).reshape(-1)
    if not bool(bad.any()):
        return None
    plant, component = divmod(int(torch.nonzero(bad)[0]), y.shape[-1])
    return component, plant

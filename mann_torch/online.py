r"""``OnlineController``: the backstepping (MA)NN controller as a sampled-data component.

For use inside someone else's loop (a simulator of their own, a real plant sampled at 1 kHz):
at each sample time ``t_k`` the measured state ``x_k`` comes in and the control ``u_k`` goes
out; between samples the controller's own state -- the weights ``Z = [Z_1, ..., Z_n]`` and the
memories ``mu`` -- evolves by the paper's laws with the measurement held (zero-order hold):

.. math::
    u_k = u(t_k, x_k, \theta(t_k)) \quad\text{(eqs. x2d, xk1d, u)}, \qquad
    \dot\theta(t) = F(t, x_k, \theta(t)), \; t \in [t_k, t_k + \Delta t]
    \quad\text{(eqs. nnupdate, memorywrite)}

with ``theta = [Z | mu]`` and ``F`` the controller's part of the closed loop's right-hand side
(:meth:`~mann_torch.BacksteppingMANN.evaluate`'s ``W_hat_dot``, ``V_hat_dot``, ``mu_dot``).
The reference ``y_d(t)`` is known, so it is evaluated at ``t`` inside the interval; only the
measurement is held. The interval is integrated by torchdiffeq: fixed-step RK4 with ``substeps``
steps (default) or adaptive dopri5 -- never an Euler step.

The plant the controller is given supplies only the known bounds ``g_bar`` (and their
theta-integral in the gain, Assumption 1); its ``f`` and ``g`` are never evaluated. As the sample
period shrinks the sampled loop converges to the continuous-time closed loop of
:class:`~mann_torch.ClosedLoop` (first order in the period: the zero-order hold; see
``docs/online.md`` for the measured figures).
"""

from __future__ import annotations

import itertools
import math
import numbers
import time

import numpy as np
import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from ._util import check_int, check_shape, physical_memory, reject_unknown
from .closed_loop import ClosedLoop, check_same_dtype_and_device
from .controller import BacksteppingMANN, ControlEval
from .errors import ConfigError, ShapeError, SimulationError
from .plants import PlantFunctions, StrictFeedbackPlant
from .references import Reference
from .solve.dopri5 import BATCH_LAST_MIN, _user_stance, compiled, guarded_call
from .solve.options import RHS_CHOICES
from .solve.stacked import StackedField, stackable

__all__ = ["OnlineController", "ONLINE_METHODS", "rk4_step"]

#: torchdiffeq methods the controller's state may be advanced with (fixed-step RK4 or adaptive dopri5).
ONLINE_METHODS = ("rk4", "dopri5")


#: Compiled, a batch of more plants than this is stepped in chunks of this many (:class:`_StackedSteps`).
ONLINE_CHUNK = 512

#: State-sized arrays one step holds at the least (the RK4 stages, their sums, the field's
#: temporaries): the up-front estimate that refuses a batch that cannot fit in memory.
STEP_COPIES = 12


class _OverBudget(Exception):
    """The integration of one interval ran past its budget (evaluations or wall-clock time)."""

    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


class _Budgeted(nn.Module):
    """A right-hand side of one interval with its budget, outside the math: the solver's
    evaluations (``max_nfe``) and the wall clock (``deadline``, ``time.perf_counter`` seconds)."""

    def __init__(self, max_nfe: int, deadline: float):
        super().__init__()
        self.max_nfe, self.deadline, self.calls = max_nfe, deadline, 0

    def _count(self) -> None:
        """One more evaluation, or :class:`_OverBudget` past either limit."""
        if self.calls >= self.max_nfe:
            raise _OverBudget(f"more than max_nfe={self.max_nfe} right-hand-side evaluations")
        if time.perf_counter() > self.deadline:
            raise _OverBudget("more than max_wall_s of wall-clock time")
        self.calls += 1


class _HeldField(_Budgeted):
    """``d theta / dt`` over one sample interval with the measurement ``x`` held (pure).

    ``theta = [Z | mu]`` ``(*batch, D - n)``; the closed loop's state is ``[x | theta]``.
    """

    def __init__(self, online: OnlineController, x: Tensor, g_bar: Tensor, max_nfe: int, deadline: float):
        super().__init__(max_nfe, deadline)
        self.online, self.x, self.g_bar = online, x, g_bar

    def forward(self, t: Tensor, theta: Tensor) -> Tensor:
        self._count()
        return self.online.controller.weights_dot(
            self.online._control(t, self.x, theta, self.g_bar, True).steps, theta
        )


_THIRD, _TWO_THIRDS = 1.0 / 3.0, 2.0 / 3.0
#: Evaluations of torchdiffeq's dopri5 over an interval it solves in one accepted step: two to
#: choose the first step, six for the step (the first stage is the second of those two).
_DOPRI5_ONE_STEP = 8


def _axpy(y: Tensor, k: Tensor, c) -> Tensor:
    """``y + c k`` in one kernel: ``c`` a float, or a tensor that broadcasts (0-dim, ``(B, 1)``)."""
    return torch.addcmul(y, k, c) if isinstance(c, Tensor) else torch.add(y, k, alpha=c)


def rk4_step(func, t0, t1, y: Tensor, k1: Tensor | None = None) -> Tensor:
    r"""One step of torchdiffeq's ``"rk4"`` from ``t0`` to ``t1``: Kutta's 3/8 rule.

    .. math::
        k_1 = f(t_0, y), \; k_2 = f(t_0 + h/3, y + h k_1/3), \;
        k_3 = f(t_0 + 2h/3, y + h (k_2 - k_1/3)), \; k_4 = f(t_1, y + h (k_1 - k_2 + k_3)),

        y_1 = y + h (k_1 + 3 (k_2 + k_3) + k_4) / 8, \qquad h = t_1 - t_0

    the tableau of torchdiffeq's ``rk4_alt_step_func``, its sums formed with multiply-adds (10
    state-sized operations per step instead of 17; for big batches they are memory-bound), so that
    a loop of these steps reproduces ``odeint(func, y, t, method="rk4")`` on the same grid to
    rounding. ``t0``, ``t1``: 0-dim tensors, floats, or anything that broadcasts against ``y``
    (e.g. ``(B, 1)`` times of ``B`` copies each at its own time); ``y`` any shape ``func`` takes;
    ``k1``: ``func(t0, y)`` where the caller has it already.
    """
    h = t1 - t0
    k1 = func(t0, y) if k1 is None else k1
    k2 = func(t0 + h * _THIRD, _axpy(y, k1, h * _THIRD))
    k3 = func(t0 + h * _TWO_THIRDS, _axpy(y, _axpy(k2, k1, -_THIRD), h))
    k4 = func(t1, _axpy(y, k1 - k2 + k3, h))
    return _axpy(y, _axpy(k1, k2 + k3, 3.0) + k4, h * 0.125)


def _held_xdot(x, u, f_scale=None, f_offset=None, g_bar=None):
    """``x' = 0``: over a sample interval the controller holds the measurement (zero-order hold)."""
    return torch.zeros_like(x)


class _HeldPlant(StrictFeedbackPlant):
    """The plant as the controller sees it over a sample interval: its known bounds ``g_bar`` (and
    their theta-integral), the measurement held (``x' = 0``). Its ``f`` and ``g`` are never asked for."""

    def __init__(self, plant: StrictFeedbackPlant):
        nn.Module.__init__(self)
        self.plant, self.n = plant, plant.n

    def functions(self) -> PlantFunctions:
        fns = self.plant.functions()
        return PlantFunctions(fns.g_bar, _held_xdot, fns.theta_integral)

    def g_bar(self, x: Tensor) -> Tensor:
        return self.plant.g_bar(x)

    def g_bar_k(self, x: Tensor, k: int) -> Tensor:
        return self.plant.g_bar_k(x, k)

    def g_bar_theta_integral(self, x, k, e_k, x_kd):
        return self.plant.g_bar_theta_integral(x, k, e_k, x_kd)

    def xdot(self, x, u, f_scale=None, f_offset=None, g_bar=None) -> Tensor:
        return _held_xdot(x, u)

    def batch_shape(self) -> torch.Size:
        return self.plant.batch_shape()


class _StackedSteps:
    """The sample interval on the stacked right-hand side, for one batch shape (and dtype, device).

    The closed loop's state ``S = [x | theta]`` is integrated whole with ``x' = 0`` (:class:`_HeldPlant`),
    so :class:`~mann_torch.solve.stacked.StackedField` -- the one fast formulation -- gives the laws,
    and the evaluation of the first RK4 stage gives ``u`` at the sample (dopri5: an evaluation of its
    own). ``S`` is ``(D, B)`` columns (plants innermost) for batches of ``BATCH_LAST_MIN`` and more,
    else batch-first ``(*batch, D)``. RK4 is :func:`rk4_step` on it, fused into one graph with
    ``compile``; dopri5 is torchdiffeq's on the ``theta`` rows (the same error norm as the reference
    path).

    Compiled, a batch of more than :data:`ONLINE_CHUNK` plants is stepped in chunks of that many
    columns, each chunk's whole step one graph (one graph per chunk size) that writes its columns of
    the batch's ``u`` and new state in place: a chunk's stages stay in the cache, the whole batch's
    do not (``docs/online.md``). Each column's arithmetic is the same
    as unchunked, so the results are too. Only where the field can be cut into chunks of one graph:
    the controller's constants the same for every plant (else each chunk's would be inputs of a
    graph of its own) and the plant's functions and the reference shared by the batch
    (:attr:`~mann_torch.solve.stacked.StackedField.selectable`).
    """

    def __init__(
        self, online: OnlineController, batch: torch.Size, compile: bool, field: StackedField | None = None
    ):
        self.n, self.batch = online.n, torch.Size(batch)
        self.B = math.prod(self.batch)
        # a chunk of a bigger batch (``field`` given) is columns whatever its size
        chunk = field is not None
        self.columns = chunk or (len(self.batch) > 0 and self.B >= BATCH_LAST_MIN)
        K = online.controller.K
        self.dtype, self.device = K.dtype, K.device
        if field is None:
            loop = ClosedLoop(_HeldPlant(online.plant), online.controller, online.reference)
            ones = torch.ones(self.n, dtype=K.dtype, device=K.device)
            # compiled: the many-columns formulation, whose kernels the compiler fuses (gathering the
            # columns suits the eager one-plant evaluation, which is dispatch-bound, not a fused graph)
            few = dict(gather_below=0) if compile else {}
            field = StackedField(loop, ones, ones * 0, self.batch, traceable=compile, **few)
        self.field, self.D = field, field.D
        self.f = self.field.batch_last if self.columns else self.field
        # one compiled function for every controller (a bound method would be a table entry each)
        # fullgraph: the guards of a graph break (a user's branch on a tensor's value) would be skipped
        # a chunk writes into the batch's results; ``eager``: the function uncompiled, the fallback
        self.eager = _interval_into if chunk else _interval
        self.rk4 = compiled(self.eager, dynamic=False, fullgraph=True) if compile else self.eager
        self.compile, self.guarded = compile, False
        self.chunks = self._chunks(online) if compile and self.columns and self.B > ONLINE_CHUNK else None

    def _chunks(self, online: OnlineController) -> list[tuple[int, int, _StackedSteps]] | None:
        """``(start, stop, steps)`` per chunk of at most :data:`ONLINE_CHUNK` columns, one
        :class:`_StackedSteps` per chunk size; ``None`` where the plants' constants differ (a chunk's
        constants would be graph inputs of their own) or the field cannot be cut
        (:meth:`~mann_torch.solve.stacked.StackedField.chunks`)."""
        parts = self.field.chunks(ONLINE_CHUNK)
        if parts is None:
            return None
        steps: dict[int, _StackedSteps] = {}
        for a, b, part in parts:
            if b - a not in steps:
                steps[b - a] = _StackedSteps(online, torch.Size((b - a,)), True, part)
        return [(a, b, steps[b - a]) for a, b, _ in parts]

    def state(self, x: Tensor, theta: Tensor) -> Tensor:
        """``S`` from the measurement ``x`` ``(*batch, n)`` and ``theta`` ``(*batch, D - n)`` (new)."""
        S = torch.cat([x, theta.expand(self.batch + theta.shape[-1:])], -1)
        return S.reshape(self.B, self.D).t().contiguous() if self.columns else S

    def theta(self, S: Tensor) -> Tensor:
        """``theta`` ``(*batch, D - n)`` of ``S``, a view."""
        return S[self.n :].t().view(self.batch + (self.D - self.n,)) if self.columns else S[..., self.n :]

    def hold(self, S: Tensor, x: Tensor) -> Tensor:
        """``S`` with the measurement ``x`` ``(*batch, n)`` in its ``x`` rows (a new tensor)."""
        if self.columns:
            return torch.cat([x.reshape(self.B, self.n).t(), S[self.n :]])
        return torch.cat([x, S[..., self.n :]], -1)

    def _rk4(self, grid: Tensor, x: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(u, S(t_end), max |entry|)`` over the grid ``(substeps + 1,)`` from ``S`` with the measurement
        ``x`` in its rows (columns: ``S`` holds it already, :meth:`step`): a pure function of its inputs.
        ``u`` (eq. u at the sample) comes from the first stage's evaluation of the field
        (:meth:`~mann_torch.solve.stacked.StackedField.with_u`)."""
        if not self.columns:
            S = self.hold(S, x)
        k1, u = self.field.with_u(grid[0], S, self.columns)
        for j in range(grid.shape[0] - 1):
            S = rk4_step(self.f, grid[j], grid[j + 1], S, k1 if j == 0 else None)
        return u, S, _peak(u, S)

    def step(self, grid: Tensor, x: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(u, S(t_end), max |entry|)``: :meth:`_rk4` whole, or chunk by chunk (class docstring).

        Columns: the measurement is first written into ``S``'s ``x`` rows, in place (a copy of the
        whole state otherwise, in the graph; no view of the controller's ``theta`` shares those rows,
        and the next step writes them again)."""
        if self.columns:
            S[: self.n].copy_(x.reshape(self.B, self.n).t())
        if self.chunks is not None:
            xs = x.reshape(self.B, self.n).contiguous()
            u, S1 = S.new_empty(self.B), torch.empty_like(S)
            # each chunk's graph writes its columns of u and S1 in place: no join of the parts
            parts = [(st, xs[a:b], S[:, a:b], (u[a:b], S1[:, a:b])) for a, b, st in self.chunks]
            if _user_stance() == "default" and all(st.guarded for st, *_ in parts):  # the stance once
                with torch.compiler.set_stance(skip_guard_eval_unsafe=True):
                    peaks = [st.rk4(st, grid, xc, Sc, *into) for st, xc, Sc, into in parts]
            else:
                peaks = [st.call(grid, xc, Sc, into) for st, xc, Sc, into in parts]
            return u.view(self.batch), S1, torch.stack(peaks).amax()
        return self.call(grid, x.contiguous(), S)  # contiguous: the strides the graph was built for

    def call(self, grid: Tensor, x: Tensor, S: Tensor, into: tuple[Tensor, Tensor] | None = None):
        """:func:`_interval` of this batch shape (compiled or not): ``(u, S(t_end), max |entry|)``, or
        with ``into = (u, S1)`` (a chunk's columns of the whole batch's) only the peak, ``u`` and ``S(t_end)``
        written into them."""
        args = (self, grid, x, S) if into is None else (self, grid, x, S, *into)
        fn = self.eager
        if self.rk4 is not fn and _user_stance() != "default":  # the caller's own (force_eager, ...)
            return fn(*args)  # this call uncompiled; the graph stays for later calls
        if self.guarded:  # the first call ran the compiled graph, its guards checked: skip them
            with torch.compiler.set_stance(skip_guard_eval_unsafe=True):
                return self.rk4(*args)
        if self.rk4 is fn:  # uncompiled
            return fn(*args)
        out, ran_compiled = guarded_call(self.rk4, fn, *args, whole_graph=True)
        if ran_compiled:
            self.guarded = True
        else:  # dynamo's recompile limit: this batch shape steps uncompiled, its results the same
            self.rk4 = fn
        return out

    def dopri5(self, grid: Tensor, S: Tensor, field: nn.Module, rtol: float, atol: float):
        """``(u, S(t_end))`` by torchdiffeq's dopri5 on the ``theta`` rows of ``S``."""
        n = self.n
        u = self.field.with_u(grid[0], S, self.columns)[1]
        x = S[:n] if self.columns else S[..., :n]
        theta = S[n:] if self.columns else S[..., n:]
        theta1 = odeint(field, theta, grid, method="dopri5", rtol=rtol, atol=atol)[-1]
        return u, torch.cat([x, theta1], 0 if self.columns else -1)


def _interval(steps: _StackedSteps, grid: Tensor, x: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:meth:`_StackedSteps._rk4` of ``steps``: the function the compiled step compiles."""
    return steps._rk4(grid, x, S)


def _interval_into(
    steps: _StackedSteps, grid: Tensor, x: Tensor, S: Tensor, u_out: Tensor, S_out: Tensor
) -> Tensor:
    """:func:`_interval` with ``u`` and ``S(t_end)`` written into ``u_out`` and ``S_out`` (a chunk's
    columns of the batch's results, so the compiled graph stores them in place); the peak returned.
    Run again on the same inputs (:func:`~mann_torch.solve.dopri5.guarded_call`'s eager retry), it
    writes the same values."""
    u, S1, peak = steps._rk4(grid, x, S)
    u_out.copy_(u)
    S_out.copy_(S1)
    return peak


def _peak(u: Tensor, S: Tensor) -> Tensor:
    """``max |entry|`` of ``S``, ``nan`` where an entry of ``u`` is not finite: the step's one check
    (:meth:`OnlineController.step`), what :meth:`OnlineController._check` asks of ``theta`` (bounded)
    and ``u`` (finite; ``u - u`` is 0 for a finite entry and nan otherwise, and the maximum keeps
    nan), so a big but finite ``u`` passes it as it passes ``_check``. Row by row first, so that the
    compiler folds it into the loop that writes ``S`` (a flat maximum would read ``S`` again, from a
    contiguous copy the graph then has to keep)."""
    return torch.maximum(S.abs().amax(-1).amax(), (u - u).amax())


class _StackedTheta(_Budgeted):
    """``d theta / dt`` from the stacked field, ``x`` held (for torchdiffeq), with the step's budget."""

    def __init__(self, steps: _StackedSteps, x: Tensor, max_nfe: int, deadline: float):
        super().__init__(max_nfe, deadline)
        self.steps, self.x = steps, x

    def forward(self, t: Tensor, theta: Tensor) -> Tensor:
        self._count()
        st = self.steps
        cat = 0 if st.columns else -1
        dS = st.f(t, torch.cat([self.x, theta], cat))
        return dS[st.n :] if st.columns else dS[..., st.n :]


class OnlineController(nn.Module):
    r"""A :class:`~mann_torch.BacksteppingMANN` for sampled-data use: ``u = online.step(x, t, dt)``.

    Parameters
    ----------
    controller:
        The controller; its buffers (constants, initial weights and memories) are the initial
        state and are never modified (:meth:`reset` returns to them).
    plant:
        A :class:`~mann_torch.StrictFeedbackPlant` of the same order, read only for the known
        bounds ``g_bar`` (and the gain's theta-integral): the controller does not know ``f``, ``g``.
    reference:
        ``y_d(t)`` with derivatives to order n (the same :class:`~mann_torch.Reference` objects
        as for :class:`~mann_torch.ClosedLoop`).
    method:
        ``"rk4"`` (default): ``substeps`` fixed RK4 steps per sample interval (torchdiffeq's
        ``rk4``); ``"dopri5"``: torchdiffeq's adaptive dopri5 at ``rtol``, ``atol``.
    substeps:
        RK4 steps per sample interval (``method="rk4"``).
    rtol, atol:
        Tolerances of ``method="dopri5"``.
    max_nfe:
        Right-hand-side evaluations allowed to one :meth:`step` (RK4 takes ``4 substeps``, checked
        here; dopri5 as many as its tolerances need). dopri5 estimates a step's work up front from
        the previous step's (the 8 evaluations of an interval solved in one step, plus the rest in
        proportion to the interval) and refuses an interval that
        would need more; either way an interval past the budget raises :class:`SimulationError`.
    max_wall_s:
        Wall-clock seconds allowed to one :meth:`step` (``None``: no limit): checked at each
        evaluation, and on the stacked RK4 path (a fixed count of evaluations in one call) when the
        interval's integration ends; a step past it raises :class:`SimulationError`, its result
        discarded.
    rhs:
        The right-hand side: ``"stacked"`` -- :class:`~mann_torch.solve.stacked.StackedField`, the
        one fast formulation, with RK4 as :func:`rk4_step` (torchdiffeq's tableau) fused over the
        whole closed-loop state; ``"reference"`` -- the paper-order
        :meth:`~mann_torch.BacksteppingMANN.evaluate` under ``torchdiffeq.odeint``; ``"auto"``
        (default): stacked where the controller can be stacked (no known ``h_k``, one ``N``,
        ``n_s`` and memory mode). Both give the same results to rounding (tested).
    compile:
        With ``rhs="stacked"`` and RK4: compile one sample interval (``u`` and the RK4 steps) with
        ``torch.compile`` into one graph, on the first :meth:`step` of each batch shape (tens of
        seconds, then cached on disk); the step a real-time loop wants (docs/online.md). A batch
        of more than :data:`ONLINE_CHUNK` plants that share the controller's constants, the
        plant's functions and the reference is stepped in chunks of that many, one graph per
        chunk size (the same results).
        The controller's constants are read when that graph is built (the first step, and after
        :meth:`reset`). Past dynamo's recompile limit (graphs of this function per process) a new
        controller or batch shape steps uncompiled, with the same results. A compiled step skips
        dynamo's guard checks after its first call (``torch.compiler.set_stance``, process-wide):
        run no other compiled code in another thread during a step.
    max_abs_state:
        Bound on the measurement and on the controller's state: a measurement above it is refused,
        and a step whose integrated weights or memories exceed it (or are not finite) raises
        :class:`SimulationError` naming the time and the component, the state unchanged -- a
        step too long for RK4's stability is caught here instead of leaving huge weights.

    Attributes
    ----------
    theta: ``(*batch, D - n)`` -- the controller's current state ``[Z | mu]`` in the layout of
        :class:`~mann_torch.layout.StateLayout` (``controller.layout``) without the ``x`` block.
        Before the first :meth:`step` its batch shape is the modules' own; the first step
        broadcasts it against the measurement's, and later steps keep that batch.
    t: 0-dim -- the time the state has reached (``nan`` before the first step).

    Notes
    -----
    ``state_dict()`` holds ``theta``, ``t`` and the wrapped modules' buffers; ``load_state_dict``
    into an ``OnlineController`` built the same way restores it, whatever the batch shape.
    The module follows ``.to(device)`` / ``.double()`` like any other; measurements are converted
    to its dtype and device and ``u`` is returned in them.
    """

    def __init__(
        self,
        controller: BacksteppingMANN,
        plant: StrictFeedbackPlant,
        reference: Reference,
        *,
        method: str = "rk4",
        substeps: int = 1,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        max_nfe: int = 1_000,
        max_wall_s: float | None = None,
        max_abs_state: float = 1e8,
        rhs: str = "auto",
        compile: bool = False,
        **kwargs,
    ):
        super().__init__()
        reject_unknown(kwargs, "OnlineController")
        if not isinstance(controller, BacksteppingMANN):
            raise ConfigError(
                f"controller: expected a BacksteppingMANN, got {type(controller).__name__}", key="controller"
            )
        if not isinstance(plant, StrictFeedbackPlant):
            raise ConfigError(
                f"plant: expected a StrictFeedbackPlant (for its bounds g_bar), got {type(plant).__name__}",
                key="plant",
            )
        if not isinstance(reference, Reference):
            raise ConfigError(
                f"reference: expected a Reference, got {type(reference).__name__}", key="reference"
            )
        if plant.n != controller.n:
            raise ConfigError(
                f"plant: expected order n = {controller.n} (the controller's), got n = {plant.n}", key="plant"
            )
        if method not in ONLINE_METHODS:
            raise ConfigError(f"method: expected one of {ONLINE_METHODS}, got {method!r}", key="method")
        for name, v in (("rtol", rtol), ("atol", atol), ("max_abs_state", max_abs_state)) + (
            (("max_wall_s", max_wall_s),) if max_wall_s is not None else ()
        ):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0 < v < math.inf:
                raise ConfigError(f"{name}: expected a finite number > 0, got {v!r}", key=name)
        check_same_dtype_and_device(
            dict(controller=controller, plant=plant, reference=reference), whole="OnlineController"
        )
        self.controller, self.plant, self.reference = controller, plant, reference
        self.n = controller.n
        self.layout = controller.layout
        self.method = method
        self.substeps = check_int(substeps, "substeps", minimum=1)
        self.max_nfe = check_int(max_nfe, "max_nfe", minimum=1)
        if method == "rk4" and 4 * self.substeps > self.max_nfe:
            raise ConfigError(
                f"substeps: {self.substeps} RK4 steps need {4 * self.substeps} evaluations per step, more "
                f"than max_nfe={self.max_nfe}",
                key="substeps",
            )
        self.max_wall_s = None if max_wall_s is None else float(max_wall_s)
        self.max_abs_state = float(max_abs_state)
        self.rtol, self.atol = float(rtol), float(atol)
        # dopri5: the last step's (evaluations, interval) for the estimate of the next (_interval)
        self._nfe_last: tuple[int, float] | None = None
        # the time reached as the float64 sum t + dt of the last step (self.t holds it in the
        # module's dtype); None before a step, and after reset() or load_state_dict()
        self._t_exact: float | None = None
        if rhs not in RHS_CHOICES:
            raise ConfigError(f"rhs: expected one of {RHS_CHOICES}, got {rhs!r}", key="rhs")
        why = stackable(ClosedLoop(plant, controller, reference))
        if rhs == "stacked" and why is not None:
            raise ConfigError(f"rhs: 'stacked' cannot evaluate this controller: {why}", key="rhs")
        self.rhs = "stacked" if rhs == "auto" and why is None else "reference" if rhs == "auto" else rhs
        if not isinstance(compile, bool):
            raise ConfigError(f"compile: expected True or False, got {compile!r}", key="compile")
        if compile and (self.rhs != "stacked" or method != "rk4"):
            raise ConfigError(
                f"compile: needs rhs='stacked' and method='rk4', got rhs={self.rhs!r}, method={method!r}",
                key="compile",
            )
        self.compile = compile
        self._steps: _StackedSteps | None = None  # the stacked path of the current batch shape
        self._S: Tensor | None = None  # the closed-loop state whose theta rows self.theta views
        K = controller.K
        self.register_buffer("theta", controller.flat_weights(self._module_batch()).clone())
        self.register_buffer("t", torch.full((), math.nan, dtype=K.dtype, device=K.device))

    # -- state ---------------------------------------------------------------------------
    def __getstate__(self) -> dict:
        """For pickle and ``copy.deepcopy``: the stacked path (field closures, a compiled graph) is
        built again on the next step; ``theta`` and ``t`` are kept."""
        state = dict(self.__dict__)
        state["_steps"] = state["_S"] = None
        return state

    def _module_batch(self) -> torch.Size:
        return torch.broadcast_shapes(
            self.controller.batch_shape(), self.plant.batch_shape(), self.reference.batch_shape()
        )

    @property
    def started(self) -> bool:
        """Whether :meth:`step` has run since construction or the last :meth:`reset`."""
        return not math.isnan(float(self.t))

    @property
    def batch_shape(self) -> torch.Size:
        """Batch shape of the controller's state ``theta``."""
        return self.theta.shape[:-1]

    def reset(self) -> None:
        """Return to the controller's initial weights and memories (its buffers) and forget the batch."""
        self.theta = self.controller.flat_weights(self._module_batch()).clone()
        self.t = torch.full_like(self.t, math.nan)
        self._steps = self._S = None
        self._nfe_last = self._t_exact = None

    def weights(self) -> dict[str, Tensor]:
        """The current weights and memories by interchange name: ``W_hat_k`` ``(*batch, N + 1)``,
        ``V_hat_k`` ``(*batch, m_k + 1, N)``, ``mu_k`` ``(*batch, N, n_s)`` (copies)."""
        state = torch.cat([self.theta.new_zeros(self.batch_shape + (self.n,)), self.theta], -1)
        out = {}
        for st in self.layout.steps:
            if not st.has_weights:
                continue
            out[f"W_hat_{st.k}"] = self.layout.W_hat(state, st.k).clone()
            out[f"V_hat_{st.k}"] = self.layout.V_hat(state, st.k).clone()
            mu = self.layout.mu_of(state, st.k)
            if mu is not None:
                out[f"mu_{st.k}"] = mu.clone()
        return out

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors):
        # theta's batch shape is whatever the saved controller had reached: take the saved shape
        theta = state_dict.get(prefix + "theta")
        if isinstance(theta, Tensor):
            if theta.dim() < 1 or theta.shape[-1] != self.theta.shape[-1]:
                want = self.theta.shape[-1]
                errors.append(f"theta: expected shape (*batch, {want}), got {tuple(theta.shape)}")
                return
            if not bool((theta.abs() <= self.max_abs_state).all()):  # non-finite too
                errors.append(
                    f"theta: expected finite values with |theta| <= max_abs_state = {self.max_abs_state:g}"
                )
                return
        t = state_dict.get(prefix + "t")
        if isinstance(t, Tensor) and t.numel() == 1 and math.isinf(float(t)):
            errors.append(f"t: expected a finite time (or nan: not started), got {float(t)}")
            return
        if isinstance(theta, Tensor):
            self.theta = self.theta.new_empty(theta.shape)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing, unexpected, errors)
        if self.t is t:  # load_state_dict(..., assign=True): t is filled in place by step, so own it
            self.t = t.clone()
        # the loaded constants (the wrapped modules' buffers) are read when the stacked path is
        # built again; the last step's time and work are the old state's
        self._steps = self._S = None
        self._nfe_last = self._t_exact = None

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """:meth:`torch.nn.Module.load_state_dict`, all or nothing: a dict refused (a bad ``theta`` or
        ``t``, or with ``strict`` a missing or unexpected key) leaves the controller, and the modules it
        wraps, as they were. (Loaded as a submodule of a module of your own, a refused dict is
        torch's partial load.)"""
        kept = {k: v.clone() for k, v in self.state_dict().items()}
        path = (self._steps, self._S, self._nfe_last, self._t_exact)
        try:
            return super().load_state_dict(state_dict, strict=strict, assign=assign)
        except BaseException:
            super().load_state_dict(kept)
            self._steps, self._S, self._nfe_last, self._t_exact = path
            raise

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        # step fills t in place (the hot path allocates nothing for it): a state dict holds a copy,
        # so a saved one keeps the time it was saved at
        super()._save_to_state_dict(destination, prefix, keep_vars)
        destination[prefix + "t"] = destination[prefix + "t"].clone()

    # -- inputs --------------------------------------------------------------------------
    def _time(self, value, name: str) -> float:
        if isinstance(value, (Tensor, np.ndarray)):
            if value.size != 1 if isinstance(value, np.ndarray) else value.numel() != 1:
                what = "a tensor" if isinstance(value, Tensor) else "an array"
                raise ConfigError(
                    f"{name}: expected a number, got {what} of shape {tuple(value.shape)}", key=name
                )
            if isinstance(value, Tensor) and value.device.type == "meta":
                raise ConfigError(f"{name}: expected a number, got a tensor on the meta device", key=name)
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{name}: expected a finite number, got {value!r}", key=name)
        try:
            out = float(value)
        except OverflowError:
            raise ConfigError(
                f"{name}: expected a finite number, got one too large for a float", key=name
            ) from None
        if not math.isfinite(out):
            raise ConfigError(f"{name}: expected a finite number, got {value!r}", key=name)
        return out

    def _measurement(self, x) -> Tensor:
        """``x`` as a tensor ``(*batch, n)`` in the module's dtype and device, checked."""
        dtype, device = self.theta.dtype, self.theta.device
        if isinstance(x, Tensor):
            if x.device.type == "meta":
                raise ConfigError(
                    f"x: expected a measurement with values, got a tensor on the meta device (the "
                    f"controller is on {device})",
                    key="x",
                )
            kind = (
                "complex"
                if x.is_complex()
                else "bool"
                if x.dtype == torch.bool
                else f"a {x.layout} tensor (expected a dense one)"
                if x.layout != torch.strided
                else None
            )
        else:
            try:
                arr = np.asarray(x)
            except Exception as exc:
                raise ConfigError(
                    f"x: expected real numbers (*batch, {self.n}), got {x!r} ({exc})", key="x"
                ) from exc
            kind = (
                None
                if arr.dtype.kind in "iuf"
                else "complex"
                if arr.dtype.kind == "c"
                else f"{type(x).__name__} {x!r:.60} ({arr.dtype})"
            )
            # numbers of a type torch does not take (long double, ...): float64 first
            x = arr.astype(np.float64) if kind is None and arr.dtype.itemsize > 8 else arr
        if kind is not None:
            what = "complex numbers (the imaginary part would be lost)" if kind == "complex" else kind
            raise ConfigError(f"x: expected a real measurement (*batch, {self.n}), got {what}", key="x")
        self._check_batch_fits(tuple(x.shape))
        x = torch.as_tensor(x, dtype=dtype, device=device)
        check_shape(x, (self.n,), "x")
        batch, have = x.shape[:-1], self.theta.shape[:-1]
        if batch == have:  # the common case in a loop: no broadcast to work out
            return x
        try:
            joint = torch.broadcast_shapes(batch, have)
        except RuntimeError:
            joint = None
        if joint is None or (self.started and joint != self.batch_shape):
            self._check_measurement(x)  # a bad value is named first, as it always was
            raise ShapeError(
                f"x: expected shape (*batch, {self.n}) with a batch that broadcasts to "
                f"{tuple(self.batch_shape)} (the controller's batch"
                + (" since its first step; reset() starts a new one" if self.started else "")
                + f"), got {tuple(x.shape)}"
            )
        return x.expand(joint + (self.n,))

    def _check_batch_fits(self, shape: tuple) -> None:
        """Refuse, before ``x`` is converted or anything allocated, a measurement of ``shape`` whose
        batch's state and a step's temporaries cannot fit in memory."""
        batch = tuple(shape[:-1])
        if not batch or batch == tuple(self.theta.shape[:-1]):
            return
        plants = max(math.prod(batch), math.prod(self.theta.shape[:-1]))
        D, limit = self.layout.D, physical_memory()
        need = STEP_COPIES * plants * D * self.theta.element_size()
        if limit is not None and need > limit:
            raise ConfigError(
                f"x: a step of {plants:,} plants with {D:,} state entries each needs about "
                f"{need / 1e9:.3g} GB ({STEP_COPIES} copies of the state), more than the "
                f"{limit / 1e9:.3g} GB of this machine's memory; the controller's state is unchanged",
                key="x",
            )

    def _check_measurement(self, x: Tensor) -> None:
        """A :class:`ConfigError` for an entry of ``x`` that is not finite or above ``max_abs_state``."""
        bad = ~(x.abs() <= self.max_abs_state)  # non-finite too
        if bad.any():
            first = tuple(int(i) for i in bad.nonzero()[0])
            v = x[first].item()
            want = (
                "a finite measurement"
                if not math.isfinite(v)
                else f"|x_i| <= max_abs_state = {self.max_abs_state:g}"
            )
            raise ConfigError(
                f"x: expected {want}, got {v} at x[{', '.join(map(str, first))}]"
                f" (x of shape {tuple(x.shape)}); the controller's state is unchanged",
                key="x",
            )

    def _time_tolerance(self, t, reached: float) -> float:
        """How far below the time reached a sample time ``t`` may be and still count as that time:
        two units of the coarser resolution of ``t``'s own type and of the time reached (float64 when
        the last step set it, else the dtype of the buffer ``t`` it was loaded into), so that
        ``k * dt`` against the sum ``(k - 1) * dt + dt``, or a float32 clock, is not refused, and a time
        earlier by more than rounding is."""
        dtype = getattr(t, "dtype", None)
        eps = torch.finfo(torch.float64).eps
        if isinstance(dtype, torch.dtype) and dtype.is_floating_point:
            eps = max(eps, torch.finfo(dtype).eps)
        elif isinstance(dtype, np.dtype) and dtype.kind == "f":
            eps = max(eps, float(np.finfo(dtype).eps))
        if self._t_exact is None:
            eps = max(eps, torch.finfo(self.t.dtype).eps)
        return 2 * eps * max(1.0, abs(reached))

    def _nfe_estimate(self, h: float) -> float | None:
        """dopri5: the evaluations an interval of ``h`` s would need, from the last step's: the
        evaluations of an interval solved in one step (:data:`_DOPRI5_ONE_STEP`), plus the last step's
        evaluations beyond those in proportion to the interval; ``None`` without a last step."""
        if self.method != "dopri5" or self._nfe_last is None:
            return None
        calls, h_last = self._nfe_last
        return _DOPRI5_ONE_STEP + max(0, calls - _DOPRI5_ONE_STEP) * h / h_last

    def _interval(self, t, dt) -> tuple[float, float, Tensor]:
        """``(t0, h, grid)``: the checked sample time and period, and the integration grid ``(S + 1,)``
        in the module's dtype (``[t0, t0 + h]`` for dopri5), strictly increasing."""
        t0 = self._time(t, "t")
        h = self._time(dt, "dt")
        if not h > 0:
            raise ConfigError(f"dt: expected a sample period > 0, got {dt!r}", key="dt")
        reached = self._t_exact if self._t_exact is not None else float(self.t)
        if self.started and t0 < reached - self._time_tolerance(t, reached):
            raise ConfigError(
                f"t: expected t >= {reached:.12g} (the time the controller's state has reached; "
                f"reset() starts again), got {t0!r}",
                key="t",
            )
        if not math.isfinite(t0 + h):
            raise ConfigError(
                f"dt: expected t + dt to be finite, got t + dt = {t0 + h} (t = {t0!r}, dt = {h!r})", key="dt"
            )
        dtype, device = self.theta.dtype, self.theta.device
        S = self.substeps if self.method == "rk4" else 1
        grid = torch.linspace(t0, t0 + h, S + 1, dtype=dtype, device=device)
        points = grid.tolist()
        if not all(a < b for a, b in itertools.pairwise(points)) or not math.isfinite(points[-1]):
            raise ConfigError(
                f"dt: expected t < t + dt/{S} < ... < t + dt in {dtype} (the integration grid), "
                f"got dt = {h!r} at t = {t0!r}: the period is below the resolution of t",
                key="dt",
            )
        need = self._nfe_estimate(h)
        if need is not None and need > self.max_nfe:
            raise SimulationError(
                f"OnlineController.step: dt = {h:g} s would need about {need:.3g} "
                f"right-hand-side evaluations by the last step's work, more than max_nfe={self.max_nfe}; "
                "the controller's state is unchanged",
                t_interval=(t0, t0 + h),
            )
        return t0, h, grid

    # -- the control law and the laws ----------------------------------------------------
    def _control(self, t: Tensor, x: Tensor, theta: Tensor, g_bar: Tensor, with_derivatives: bool):
        state = torch.cat([x, theta.expand(x.shape[:-1] + theta.shape[-1:])], -1)
        y_d = self.reference.derivatives(t, self.n)
        want = x.shape[:-1] + (self.n + 1,)
        if y_d.shape != want:
            y_d = y_d.expand(want)
        return self.controller.evaluate(t, state, y_d, self.plant, g_bar, with_derivatives)

    def evaluate(self, x, t) -> ControlEval:
        """The control signals for measurement ``x`` ``(*batch, n)`` at time ``t`` with the current
        state, without advancing it (:meth:`~mann_torch.BacksteppingMANN.evaluate`).

        Raises
        ------
        ShapeError, ConfigError
            As :meth:`step`.
        """
        x = self._measurement(x)
        self._check_measurement(x)
        t_ = torch.tensor(self._time(t, "t"), dtype=x.dtype, device=x.device)
        return self._control(t_, x, self.theta, self.plant.g_bar(x), False)

    @torch.no_grad()
    def step(self, x, t, dt) -> Tensor:
        r"""The control for the measurement ``x`` at ``t``, and the state advanced to ``t + dt``.

        ``u`` is eq. u at ``(t, x, theta(t))``; then ``theta`` follows eqs. nnupdate and
        memorywrite over ``[t, t + dt]`` with ``x`` held (module docstring).

        Parameters
        ----------
        x:
            Measured state ``(*batch, n)`` (a tensor or array-like); ``(n,)`` for one plant.
        t:
            Sample time (s), not earlier than the time the state has reached (:attr:`t`).
        dt:
            Sample period (s) over which ``u`` is held, ``> 0``.

        Returns
        -------
        u: ``(*batch,)``

        Raises
        ------
        ShapeError
            If ``x`` is not ``(*batch, n)`` or its batch does not broadcast to the controller's.
        ConfigError
            If ``x`` is not finite, or ``t`` / ``dt`` are not valid times, or a new batch's state
            and a step's temporaries (``STEP_COPIES`` copies) would exceed the machine's memory.
        SimulationError
            If the integrated state is not finite.
        In every case the controller's state is left as it was.

        Runs without autograd (a sampled-data loop of many steps would otherwise grow one graph);
        for gradients through a closed loop see :mod:`mann_torch.tuning`.
        """
        x = self._measurement(x)
        t0, h, grid = self._interval(t, dt)
        deadline = math.inf if self.max_wall_s is None else time.perf_counter() + self.max_wall_s
        field = None
        if x.numel() == 0:  # a batch of no plants: nothing to integrate, only the time moves on
            self.theta = self.theta.expand(x.shape[:-1] + self.theta.shape[-1:]).clone()
            self._reach(t0 + h)
            return x.new_empty(x.shape[:-1])
        stacked = self.rhs == "stacked"
        if not stacked or self.method != "rk4":
            self._check_measurement(x)
        try:
            if stacked:
                u, S1, theta1, peak, field = self._stacked(x, grid, deadline)
                if self.method == "rk4" and time.perf_counter() > deadline:  # one call, timed at its end
                    raise _OverBudget("more than max_wall_s of wall-clock time")
            else:
                u, theta1, field = self._reference(x, grid, deadline)
                peak = None
        except _OverBudget as exc:
            raise SimulationError(
                f"OnlineController.step: the interval [{t0:g}, {t0 + h:g}] s (dt = {h:g}) needed {exc.what} "
                "(stiff, runaway or too long an interval?); the controller's state is unchanged",
                t_interval=(t0, t0 + h),
            ) from None
        except (AssertionError, RuntimeError, OverflowError) as exc:  # torchdiffeq's underflow in dt
            raise SimulationError(
                f"OnlineController.step: the solver failed over [{t0:g}, {t0 + h:g}] s "
                f"({type(exc).__name__}: {exc}); the controller's state is unchanged",
                t_interval=(t0, t0 + h),
            ) from None
        if self.method == "dopri5":
            self._nfe_last = (field.calls, h)
        # the fused step's one check: its peak bounds the held x rows and theta, and is nan for a non-finite u
        if peak is None or not float(peak) <= self.max_abs_state:
            self._check_measurement(x)
            self._check(theta1, u, t0, h)
        if stacked:
            self._S = S1
            self._buffers["theta"] = theta1  # a view of S1's rows (set directly: the hot path)
        else:
            self.theta = theta1.contiguous()
        self._reach(t0 + h)
        return u

    def _reach(self, t1: float) -> None:
        """The state has reached ``t1`` (s): the buffer ``t`` filled in place (the hot path allocates
        nothing for it), and the float64 value kept beside it for the next step's time check."""
        self.t.fill_(t1)
        self._t_exact = t1

    def _reference(self, x: Tensor, grid: Tensor, deadline: float):
        """``(u, theta(t_end), field)`` on the paper-order right-hand side under torchdiffeq."""
        g_bar = self.plant.g_bar(x)
        theta0 = self.theta.expand(x.shape[:-1] + self.theta.shape[-1:])
        ts = grid[[0, -1]]
        u = self._control(ts[0], x, theta0, g_bar, False).u
        field = _HeldField(self, x, g_bar, self.max_nfe, deadline)
        if self.method == "rk4":
            options = dict(grid_constructor=lambda f, y0, t: grid)
            theta1 = odeint(field, theta0, ts, method="rk4", options=options)[-1]
        else:
            theta1 = odeint(field, theta0, ts, method="dopri5", rtol=self.rtol, atol=self.atol)[-1]
        return u, theta1, field

    def _stacked(self, x: Tensor, grid: Tensor, deadline: float):
        """``(u, S(t_end), theta(t_end), peak, field)`` on the stacked right-hand side; ``self`` untouched.

        ``S`` is carried from step to step (``self.theta`` views its rows); it is built anew when the
        batch shape changes or ``theta`` was replaced (``reset``, ``load_state_dict``, assignment)."""
        batch = x.shape[:-1]
        st = self._steps
        like = self.theta
        if st is None or st.batch != batch or st.dtype != like.dtype or st.device != like.device:
            st = self._steps = _StackedSteps(self, batch, self.compile)
            self._S = None
        S = self._S
        if S is None or not _same_view(st.theta(S), self.theta):
            S = st.state(x, self.theta)
        if self.method == "rk4":
            u, S1, peak = st.step(grid, x, S)
            return u, S1, st.theta(S1), peak, None
        S = st.hold(S, x)
        x_rows = S[: self.n] if st.columns else S[..., : self.n]
        field = _StackedTheta(st, x_rows, self.max_nfe, deadline)
        u, S1 = st.dopri5(grid[[0, -1]], S, field, self.rtol, self.atol)
        return u, S1, st.theta(S1), None, field

    def _check(self, theta1: Tensor, u: Tensor, t0: float, h: float) -> None:
        """A :class:`SimulationError` for a state above ``max_abs_state`` or not finite, or a non-finite
        ``u``."""
        bad = ~(theta1.abs() <= self.max_abs_state)  # non-finite too
        if bad.any():
            idx = tuple(int(i) for i in bad.nonzero()[0])
            name = self.layout.component_name(self.n + idx[-1])
            value = float(theta1[idx])
            raise SimulationError(
                f"OnlineController.step: the controller's state {name} at batch index {idx[:-1]} became "
                f"{value:g} (non-finite or above max_abs_state={self.max_abs_state:g}) at t = {t0 + h:g} s, "
                f"integrated over [{t0:g}, {t0 + h:g}] s (an interval too long for method={self.method!r}?); "
                "the controller's state is unchanged",
                t_bad=t0 + h,
                component=name,
                t_interval=(t0, t0 + h),
            )
        if not torch.isfinite(u).all():
            raise SimulationError(
                f"OnlineController.step: non-finite control u at t = {t0:g} s; state unchanged",
                t_bad=t0,
                component="u",
            )

    def forward(self, x, t, dt) -> Tensor:
        """:meth:`step`."""
        return self.step(x, t, dt)

    def extra_repr(self) -> str:
        return f"n={self.n}, method={self.method!r}, substeps={self.substeps}, rhs={self.rhs!r}"


def _same_view(a: Tensor, b: Tensor) -> bool:
    """Whether ``a`` and ``b`` are the same view of the same memory."""
    return a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride()

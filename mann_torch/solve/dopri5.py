r"""A Dormand--Prince 5(4) solver that takes torchdiffeq's ``dopri5`` steps with less overhead.

torchdiffeq stays the integrator of record (the default of :func:`mann_torch.simulate`); this
module is the ``solver="fast"`` path. It reproduces ``torchdiffeq.odeint(..., method="dopri5")``
step for step:

* the same Butcher tableau (Dormand & Prince 1980) and 4th-order dense output (Shampine's
  midpoint, torchdiffeq's ``DPS_C_MID``) at the output times -- steps are not cut at output
  times, the solution is interpolated there;
* the same error norm: the RMS over *all* entries of the (batched) state of
  ``err / (atol + rtol max(|y_0|, |y_1|))``, so one step size serves the whole batch;
* the same controller: accept when the ratio ``r <= 1``; next step
  ``h min(10, max(0.9 r^{-1/5}, f))`` with ``f = 1`` after an accepted and ``f = 0.2`` after a
  rejected step; the same initial step (Hairer, Norsett & Wanner, Sec. II.4); the same stage
  times, the last two evaluated one ulp before the step's end.

Results agree with torchdiffeq's to rounding (the two sum the stages in different orders). Big
batches of a field that can evaluate the transposed state (``batch_last``, as
:class:`~mann_torch.solve.stacked.StackedField` can) are solved on ``(D, B)`` columns, plants
innermost; the result has the usual shape either way.

Three implementations of the step share the tableau (:class:`_EagerSteps`, on a preallocated stage
buffer; :class:`_CompiledSteps`, a functional step that ``torch.compile`` turns into one graph; and
:class:`_ChunkedSteps`, the same functional step compiled per chunk of columns in the batch-last
layout); :class:`_Run` drives each. All run under ``torch.inference_mode``: the fast path is not
differentiable (use torchdiffeq for gradients).

With ``step_control="per_plant"`` each batch element (plant) has its own time, step size, error
norm (the RMS over its own entries) and accept/reject, over the same tableau and controller:
:class:`_PlantSteps` (the stages of a set of plants, each with its own step) driven by
:class:`_PlantRun` (the output written plant by plant, in chunks that every plant finishes before
the chunk is handed on). A plant's solution is then the one it gets solved alone.
"""

from __future__ import annotations

import bisect
import contextlib
import getpass
import io
import math
import os
import tarfile
import tempfile
import time
import typing
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "Solution",
    "dopri5",
    "DOPRI5_TABLEAU",
    "uses_batch_last",
    "output_buffer",
    "BudgetExceeded",
    "NonFiniteStep",
    "compiled",
    "BATCH_LAST_MIN",
    "STEP_CONTROLS",
    "compile_cache",
    "load_compile_cache",
]

# ---------------------------------------------------------------------------- tableau
_ALPHA = (1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_BETA = (
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_ERROR = (
    35 / 384 - 1951 / 21600,
    0.0,
    500 / 1113 - 22642 / 50085,
    125 / 192 - 451 / 720,
    -2187 / 6784 - -12231 / 42400,
    11 / 84 - 649 / 6300,
    -1.0 / 60.0,
)
_MID = (
    6025192743 / 30085553152 / 2,
    0.0,
    51252292925 / 65400821598 / 2,
    -2691868925 / 45128329728 / 2,
    187940372067 / 1594534317056 / 2,
    -1776094331 / 19743644256 / 2,
    11237099 / 235043384 / 2,
)


def _dense_output_matrix() -> list[list[float]]:
    r"""``Q`` ``(4, 7)`` with ``y(t_0 + x h) = y_0 + h [x, x^2, x^3, x^4] Q K`` on a step.

    torchdiffeq's quartic through ``y_0, y_1, y_mid`` with end slopes ``k_1, k_7``
    (``_interp_fit``), written in the stages ``K`` ``(7, D)``: with ``y_1 = y_0 + h b K`` and
    ``y_mid = y_0 + h m K``, the ``y_0`` terms of the higher coefficients cancel.
    """
    b = [*_BETA[5], 0.0]
    m = list(_MID)
    e0 = [1.0] + [0.0] * 6
    e6 = [0.0] * 6 + [1.0]

    def comb(*terms):
        return [sum(c * v[j] for c, v in terms) for j in range(7)]

    return [
        e0,
        comb((1, e6), (-4, e0), (-5, b), (16, m)),
        comb((5, e0), (-3, e6), (14, b), (-32, m)),
        comb((2, e6), (-2, e0), (-8, b), (16, m)),
    ]


_Q = np.asarray(_dense_output_matrix())
_Q_ROWS = tuple(tuple(row) for row in _Q.tolist())  # the same, as constants of a traced graph

#: The Dormand--Prince tableau as floats: ``alpha`` (6,), ``beta`` (6 rows), ``error`` (7,), ``mid`` (7,).
DOPRI5_TABLEAU = {"alpha": _ALPHA, "beta": _BETA, "error": _ERROR, "mid": _MID}

_SAFETY, _IFACTOR, _DFACTOR, _ORDER = 0.9, 10.0, 0.2, 5

#: Batch size from which a field with ``batch_last`` is solved in that layout (:func:`uses_batch_last`)
BATCH_LAST_MIN = 32

#: Columns per compiled graph of a step in the batch-last layout (:class:`_ChunkedSteps`): small
#: enough for a chunk's stages to stay in the cache, big enough to spread each call's fixed cost
STEP_CHUNK = 256

#: Plants per group of ``step_control="per_group"`` (:class:`_GroupRun`): a group's state and stages
#: fit the cache over its block of steps, as one chunk of :data:`STEP_CHUNK` columns does over a step
STEP_GROUP = STEP_CHUNK

#: The step-size controls of :func:`dopri5` (its docstring)
STEP_CONTROLS = ("shared", "per_plant", "per_group")


def _next_step(dt: float, ratio: float) -> float:
    """torchdiffeq's ``_optimal_step_size`` for dopri5."""
    if ratio == 0.0:
        return dt * _IFACTOR
    dfactor = 1.0 if ratio < 1.0 else _DFACTOR
    return dt * min(_IFACTOR, max(_SAFETY / ratio ** (1.0 / _ORDER), dfactor))


class BudgetExceeded(RuntimeError):
    """More right-hand-side evaluations than allowed (``max_nfe``) or past the wall-clock deadline.

    ``nfe``: the evaluations made before stopping (never more than the budget); ``t``: the time
    reached; ``kind``: ``"nfe"`` or ``"wall"``.
    """

    def __init__(self, message: str, nfe: int = 0, t: float | None = None, kind: str = "nfe"):
        super().__init__(message)
        self.nfe, self.t, self.kind = nfe, t, kind


class NonFiniteStep(RuntimeError):
    """A step's error estimate was not finite: a stage state or derivative was NaN or infinite.

    Attributes
    ----------
    t: the time of the first stage with a non-finite entry.
    t_step: the start of the step (the last accepted time).
    what: ``"derivative"`` (the right-hand side returned it) or ``"state"`` (a stage state held it).
    component, batch_index: the first non-finite entry, as a flat state index and a flat batch index.
    nfe: the evaluations made.
    """

    def __init__(
        self,
        message: str,
        *,
        t: float,
        t_step: float,
        what: str,
        component: int,
        batch_index: int,
        nfe: int = 0,
    ):
        super().__init__(message)
        self.t, self.t_step, self.what, self.component, self.batch_index = (
            t,
            t_step,
            what,
            component,
            batch_index,
        )
        self.nfe = nfe


# --------------------------------------------------------------------------- result
@dataclass
class Solution:
    """The solution at the output times and the solver's counts.

    Attributes
    ----------
    y: ``(T, *batch, D)`` -- the state at the output times (``y[0] = y0``). With ``emit``, the
        rows of the last chunk handed to it (``y[-1]``: the state at the last output time
        reached), a view of the chunk buffer.
    nfe: right-hand-side evaluations (each one covers the whole batch; with a step per group, those
        of the group that made most, each covering its group).
    n_accepted, n_rejected: steps taken (with a step per group: that group's).
    next_step: the step size the controller proposed after the last step (a solve that
        continues from ``y[-1]`` may start with it as ``first_step``; with a step per plant, the
        smallest of the plants').
    stopped: ``True`` if ``emit`` asked the solve to stop.
    plant_accepted, plant_rejected: ``(*batch,)`` -- with a step per plant, each plant's own steps
        (its own evaluations: :attr:`plant_own_evaluations`); with a step per group, its group's;
        ``None`` with the shared step.
    plant_evaluations: plants evaluated, summed over the evaluations (``nfe`` times the batch
        size with the shared step; less where a step per plant leaves the finished plants out).
    """

    y: Tensor
    nfe: int
    n_accepted: int
    n_rejected: int
    next_step: float = math.nan
    stopped: bool = False
    plant_accepted: Tensor | None = None
    plant_rejected: Tensor | None = None
    plant_evaluations: int = 0

    @property
    def plant_own_evaluations(self) -> Tensor | None:
        """``(*batch,)`` -- with a step per plant, the evaluations each plant's own steps make,
        ``2 + 6 (accepted + rejected)`` (``f(y0)``, the initial step's trial, six per attempt):
        those of its solve alone, to the rounding of its step decisions; ``None`` with the shared
        step."""
        if self.plant_accepted is None:
            return None
        return 2 + 6 * (self.plant_accepted + self.plant_rejected)


class _Tables:
    """The tableau as tensors of one dtype and device (cached)."""

    _cache: typing.ClassVar[dict] = {}

    def __init__(self, dtype, device):
        kw = dict(dtype=dtype, device=device)
        self.beta = [torch.tensor(row, **kw) for row in _BETA]
        self.last = torch.tensor(
            [list(_BETA[5]), list(_ERROR[:6])], **kw
        )  # (2, 6): y_6's weights and e_{1:6}
        self._kw, self._scalars = kw, {}

    def scalar(self, v: float) -> Tensor:
        """``v`` as a cached 0-dim tensor (a Python float would be wrapped anew by each kernel)."""
        if v not in self._scalars:
            self._scalars[v] = torch.scalar_tensor(v, **self._kw)
        return self._scalars[v]

    @classmethod
    def get(cls, dtype, device) -> _Tables:
        key = (dtype, str(device))
        if key not in cls._cache:
            cls._cache[key] = cls(dtype, device)
        return cls._cache[key]


def _rms(v: Tensor) -> float:
    return float(torch.linalg.vector_norm(v)) / math.sqrt(max(v.numel(), 1))


class _Clock:
    """Output and stage times as 0-dim tensors of the state's dtype and device."""

    def __init__(self, dtype, device):
        self.dtype, self.device = dtype, device

    def __call__(self, v: float, before: bool = False) -> Tensor:
        """``v`` as a tensor (``before``: one ulp below, as torchdiffeq's ``PREV``)."""
        if before and self.dtype == torch.float64:
            v = math.nextafter(v, -math.inf)
        tv = torch.scalar_tensor(v, dtype=self.dtype, device=self.device)
        return torch.nextafter(tv, tv - 1) if before and self.dtype != torch.float64 else tv


def _initial_step(rhs, t0: float, y0: Tensor, f0: Tensor, rtol: float, atol: float, clock: _Clock) -> float:
    """torchdiffeq's ``_select_initial_step`` (order 4 for dopri5); calls ``rhs`` once."""
    scale = y0.abs() * rtol + atol
    d0 = _rms(y0 / scale)
    d1 = _rms(f0 / scale)
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    if not h0 > 0:  # |f0| / scale overflowed: no step is small enough (ZeroDivisionError below)
        raise RuntimeError(
            f"dopri5: step size underflow at t = {t0:g}: the derivative is too large to step "
            f"(its scaled norm is {d1:g})"
        )
    f1 = rhs(clock(t0 + h0), y0 + f0 * h0)
    d2 = _rms((f1 - f0) / scale) / h0
    h1 = max(1e-6, h0 * 1e-3) if d1 <= 1e-15 and d2 <= 1e-15 else (0.01 / max(d1, d2)) ** (1.0 / _ORDER)
    return min(100 * h0, h1)


# ----------------------------------------------------------------------- the steps
class _EagerSteps:
    """Steps on one buffer: the stages ``K`` (rows 0--6), two ``[y | err]`` pairs (rows 7--8, 9--10),
    a stage state and the tolerance (11, 12): a step allocates nothing of the state's size.

    A step reads ``y0`` from one pair and writes ``[y1 | err]`` into the other (swapped on
    acceptance), so row 7 holds ``y0`` or ``y1`` and every output row is one matrix product with
    rows 0--7. Stage ``i`` is ``y_i = y0 + dt K[:i]^T beta_i`` (one ``addmv``); the last stage's
    combination and the error estimate share one pass over ``K[:6]``. ``func`` is called as
    ``func(t, y, out=row)`` when it writes into the stage row itself (``writes_out``); a field
    whose derivative does not depend on ``t`` (``fixed_time``) gets one time for all stages.
    """

    def __init__(self, func, y: Tensor, f0: Tensor, clock: _Clock, shape, writes_out: bool, fixed_time: bool):
        n = y.numel()
        self.func, self.clock, self.writes_out, self.fixed_time = func, clock, writes_out, fixed_time
        self.tab = _Tables.get(y.dtype, y.device)
        self.G = G = y.new_empty((13, n))
        self.K, self.KY = G[:7], G[:8]
        self.ys, self.tol = G[11], G[12]
        self.Kt = [None] + [self.K[:i].t() for i in range(1, 6)]
        self.stage_shape = None if tuple(shape) == (n,) else shape
        self.rows = [r.view(shape) for r in self.K.unbind(0)]
        self.K[0].copy_(f0)
        self.pairs = [G[7:9], G[9:11]]
        self.cur = 0
        self.y = self.pairs[0][0].copy_(y)
        self.a0, self.a1 = self.y.abs(), y.new_empty(n)
        # the dense output in the stage buffer: [Q | 0] against [K; y0 or y1], and y1 = y0 + dt b K
        self.Q8 = np.concatenate([_Q, np.zeros((4, 1))], axis=1)
        self.b_row = np.array([*_BETA[5], 0.0, 0.0])

    def attempt(self, t0: float, dt: float, rtol: float, atol: float) -> float:
        """Step ``dt`` from ``(t0, self.y)``; return the error ratio (``y1`` kept for :meth:`accept`)."""
        K, tab, clock = self.K, self.tab, self.clock
        y0, dest = self.y, self.pairs[1 - self.cur]
        t1 = t0 + dt
        t_fixed = clock(t0) if self.fixed_time else None
        t_end = None  # the last two stages' time, one ulp before t1
        for i in range(1, 7):
            a = _ALPHA[i - 1]
            if t_fixed is not None:
                t_i = t_fixed
            elif a == 1.0:
                t_i = t_end = clock(t1, before=True) if t_end is None else t_end
            else:
                t_i = clock(t0 + a * dt)
            if i < 6:
                y_i = torch.addmv(y0, self.Kt[i], tab.beta[i - 1], alpha=dt, out=self.ys)
            else:  # [b; e] K[:6] in one pass, then y_6 = y0 + dt b K
                torch.mm(tab.last, K[:6], out=dest)
                y_i = torch.add(y0, dest[0], alpha=dt, out=dest[0])
            y_s = y_i if self.stage_shape is None else y_i.view(self.stage_shape)
            if self.writes_out:
                self.func(t_i, y_s, out=self.rows[i])
            else:
                self.rows[i].copy_(self.func(t_i, y_s))
        err = dest[1].add_(K[6], alpha=_ERROR[6])  # sum_j e_j K_j
        torch.abs(dest[0], out=self.a1)
        tol = torch.maximum(self.a0, self.a1, out=self.tol)
        tol = torch.add(tab.scalar(atol), tol, alpha=rtol, out=tol)  # atol + rtol max(|y0|, |y1|)
        return abs(dt) * _rms(err.div_(tol))

    def dense(self, X: np.ndarray, dt: float, out: Tensor) -> None:
        """Rows ``y(t0 + x h)`` for ``X = [x, x^2, x^3, x^4]`` ``(k, 4)`` after an accepted step, into ``out``
        ``(k, n)``: ``y0 + dt P K = y1 + dt (P - b) K`` (row 7 holds ``y1`` once accepted)."""
        P = X @ self.Q8
        P *= dt
        if self.cur:
            P -= dt * self.b_row
        P[:, 7] = 1.0
        torch.mm(torch.from_numpy(P).to(dtype=out.dtype, device=out.device), self.KY, out=out)

    def accept(self) -> None:
        """Make the last attempt's ``y1`` the current state (``K[0] = K[6]``: first same as last)."""
        self.K[0].copy_(self.K[6])
        self.a0, self.a1 = self.a1, self.a0
        self.cur = 1 - self.cur
        self.y = self.pairs[self.cur][0]

    def stages(self, dt: float) -> list[tuple[int, Tensor, Tensor]]:
        """The last attempt's stages ``(i, y_i, K_i)``, for a failure report (``y_i`` recomputed)."""
        y0 = self.y
        ys = [y0] + [torch.addmv(y0, self.Kt[i], self.tab.beta[i - 1], alpha=dt) for i in range(1, 6)]
        ys.append(self.pairs[1 - self.cur][0])
        return [(i, ys[i], self.K[i]) for i in range(7)]

    def unguarded(self):
        return contextlib.nullcontext()


def _attempt_functional(func, t0: Tensor, dt: Tensor, y0: Tensor, f0: Tensor, rtol: float, atol: float):
    """The step without buffers, for ``torch.compile``: ``(y1, [K_1 .. K_7], q)`` with ``q`` the scaled
    error ``dt e K / (atol + rtol max(|y0|, |y1|))`` entry by entry (its RMS is the error ratio).

    ``t0`` and ``dt`` are 0-dim tensors, so one compiled graph serves every step.
    """
    t1 = t0 + dt
    ks = [f0]
    y_i = y0
    for i in range(1, 7):
        a = _ALPHA[i - 1]
        t_i = torch.nextafter(t1, t1 - 1.0) if a == 1.0 else t0 + dt * a
        y_i = y0 + _combination(_BETA[i - 1], ks) * dt
        ks.append(func(t_i, y_i))
    tol = torch.maximum(y0.abs(), y_i.abs()) * rtol + atol
    return y_i, ks, _combination(_ERROR, ks) * dt / tol


def _stage_states(y0: Tensor, ks, dt) -> list[Tensor]:
    """The states ``y_0 .. y_6`` at which a step's stages ``K_1 .. K_7`` were evaluated,
    ``y_i = y0 + dt sum_j beta_ij K_j`` (a failed step's report)."""
    return [y0] + [y0 + dt * _combination(_BETA[i - 1], ks) for i in range(1, 7)]


def _combination(coefficients, ks: list[Tensor]) -> Tensor:
    """``sum_j c_j K_j`` over the nonzero ``c_j``, in order (the functional steps' sums)."""
    out = None
    for c, k in zip(coefficients, ks):
        if c != 0.0:
            out = k * c if out is None else out + k * c
    return out


def _step_functional(func, t0: Tensor, dt: Tensor, y0: Tensor, f0: Tensor, rtol: float, atol: float):
    """:func:`_attempt_functional` as ``(y1, K (7, n), ratio (0-dim))``, one graph per step."""
    y1, ks, q = _attempt_functional(func, t0, dt, y0, f0, rtol, atol)
    return y1, torch.stack(ks), q.pow(2).mean().sqrt()


def _step_columns(func, t0: Tensor, dt: Tensor, y0, f0, rtol: float, atol: float, c_out, k7_out) -> Tensor:
    """:func:`_attempt_functional` on some columns of a ``(D, B)`` state, one graph per chunk. Writes
    ``[y1; C_1 .. C_4]`` into ``c_out``, five ``(D, W)`` views, with ``C = Q K`` the dense output's
    coefficients (``y(t0 + x h) = y0 + h (x C_1 + .. + x^4 C_4)``, and so ``y1 = y0 + h sum_q C_q``),
    and ``K_7`` (the next step's ``f0``) into ``k7_out`` ``(D, W)``: views of the step's buffers. Returns
    the sum of ``q**2`` over the columns (0-dim)."""
    y1, ks, q = _attempt_functional(func, t0, dt, y0, f0, rtol, atol)
    for c, value in zip(c_out, [y1, *(_combination(row, ks) for row in _Q_ROWS)], strict=True):
        c.copy_(value)  # each an input of the graph: written in place (a stack would be copied)
    k7_out.copy_(ks[6])
    return q.pow(2).sum()


def _call(func, t: Tensor, y: Tensor) -> Tensor:
    return func(t, y)


def _call_out(func, t: Tensor, y: Tensor, out: Tensor) -> Tensor:
    """``func(t, y)`` written into ``out``, compiled with it (one graph that writes the stage row)."""
    return out.copy_(func(t, y))


class _Stance:
    """The solve's ``skip_guard_eval_unsafe`` stance, held by its exit stack ``stack``: entered once
    each of ``needed`` step objects (a solve's one, or every group's of ``per_group``) has settled --
    run its first calls with their guards checked, or fallen back to eager code -- and one of them
    ran a compiled graph. Until then a settled object's calls keep their guards."""

    def __init__(self, stack: contextlib.ExitStack, needed: int = 1):
        self.stack, self.needed, self.settled, self.compiled, self.on = stack, needed, 0, False, False

    def settle(self, compiled: bool) -> None:
        self.settled += 1
        self.compiled = self.compiled or compiled
        if self.settled == self.needed and self.compiled:
            self.stack.enter_context(torch.compiler.set_stance(skip_guard_eval_unsafe=True))
            self.on = True

    def unguarded(self):
        """A context in which a caller's own compiled code keeps its guards."""
        if self.on:
            return torch.compiler.set_stance(skip_guard_eval_unsafe=False)
        return contextlib.nullcontext()


class _Guarded:
    """Steps whose compiled graphs run under ``skip_guard_eval_unsafe`` once settled (``self.step``:
    the compiled function, or ``eager`` once it fell back; ``self.stance``: the solve's
    :class:`_Stance`)."""

    guarded = False

    def run_step(self, run: Callable, eager: Callable, settle: bool = True):
        """``run(self.step)``; until settled, through :func:`guarded_call` (at the recompile limit or a
        graph break, ``run(eager)`` from then on). ``settle``: this call's inputs are the solve's
        from now on, so a compiled call settles (:class:`_Stance`)."""
        if self.guarded or self.step is eager:
            return run(self.step)
        out, ran_compiled = guarded_call(lambda: run(self.step), lambda: run(eager), whole_graph=True)
        if not ran_compiled:
            self.step = eager
            self.stance.settle(False)
        elif settle:
            self.guarded = True
            self.stance.settle(True)
        return out

    def unguarded(self):
        """A context in which a caller's own compiled code keeps its guards."""
        return self.stance.unguarded()


class _CompiledSteps(_Guarded):
    """Each step one compiled graph (:func:`_step_functional`); the interface of :class:`_EagerSteps`.

    After the first steps have run the compiled graph's full guards (with ``f0`` from the
    right-hand side and from a step's ``K``, whose strides may differ), the rest of the solve
    calls it with the same function, shapes, strides, dtypes and tolerances: it then runs under
    ``skip_guard_eval_unsafe``, checking only the guards that tell cache entries apart. The graph
    is whole (``fullgraph``: the guards of a graph break, such as a branch on a tensor's value,
    would be skipped too). Where a guarded step reaches dynamo's recompile limit or the field
    cannot be one graph (:func:`guarded_call`), the solve steps with :func:`_step_functional`
    uncompiled, its guards kept.
    """

    def __init__(self, func, y: Tensor, f0: Tensor, clock: _Clock, shape, stance: _Stance):
        self.func, self.clock, self.shape, self.stance = func, clock, shape, stance
        # one graph or none: a graph break's guards (a branch on a tensor's value) would be skipped
        self.step = compiled(_step_functional, fullgraph=True)
        self.y, self.f0, self.f0_from_step = y, f0, False

    def attempt(self, t0: float, dt: float, rtol: float, atol: float) -> float:
        args = (
            self.func,
            self.clock(t0),
            self.clock(dt),
            self.y.view(self.shape),
            self.f0.view(self.shape),
            rtol,
            atol,
        )
        # the first steps check the guards, until f0 comes from a step's K (its strides from then on)
        y1, K, ratio = self.run_step(lambda step: step(*args), _step_functional, settle=self.f0_from_step)
        self.y1, self.Ks = y1.view(-1), K.view(7, -1)
        return float(ratio)

    def dense(self, X: np.ndarray, dt: float, out: Tensor) -> None:
        P = torch.from_numpy(X @ _Q).to(dtype=out.dtype, device=out.device)
        torch.addmm(self.y, P, self.Ks, alpha=dt, out=out)

    def accept(self) -> None:
        self.y, self.f0, self.f0_from_step = self.y1, self.Ks[6], True

    def stages(self, dt: float) -> list[tuple[int, Tensor, Tensor]]:
        ys = _stage_states(self.y, list(self.Ks), dt)
        return [(i, ys[i], self.Ks[i]) for i in range(7)]


_COMPILED: dict = {}


def _hit_recompile_limit(exc: BaseException) -> bool:
    """Whether ``exc`` is what a ``fullgraph`` compiled function raises at dynamo's recompile limit."""
    from torch._dynamo.exc import FailOnRecompileLimitHit

    return isinstance(exc, FailOnRecompileLimitHit)


def guarded_call(fn: Callable, eager: Callable, *args, whole_graph: bool = False):
    """``(fn(*args), True)`` for a compiled ``fn``, its guards checked, or ``(eager(*args), False)``
    where dynamo's recompile limit (one cache per function for the whole process) is reached.

    Without this, dynamo runs ``fn`` eagerly at the limit without a word, and a caller that then
    enters ``skip_guard_eval_unsafe`` -- which checks only the guards that tell cache entries
    apart -- would run another solve's graph, its constants baked in. So a caller enters that
    stance only after a call that returned ``True``, and after ``False`` calls ``eager`` (the same
    function uncompiled) from then on. Under a stance of the caller's own (``force_eager``, ...)
    it calls ``eager`` and returns ``False``. ``fn`` must be pure in what it returns (``eager`` runs the
    call again after a partial compiled attempt). ``whole_graph``: ``fn`` is compiled with
    ``fullgraph``, and a field that cannot be one graph (a graph break: a user's function that
    branches on a tensor's value, say) also runs ``eager``, with a warning that says why."""
    from torch._dynamo.exc import TorchDynamoException, Unsupported, UserError

    if _user_stance() != "default":  # the caller's own stance (force_eager, ...) holds: no graph ran
        return eager(*args), False
    try:
        with torch._dynamo.config.patch(fail_on_recompile_limit_hit=True):
            return fn(*args), True
    except Exception as exc:
        cannot_compile = whole_graph and isinstance(exc, TorchDynamoException)
        if not (_hit_recompile_limit(exc) or cannot_compile):
            raise
        if cannot_compile:  # (dynamo itself warns at the recompile limit)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            why = (
                "the right-hand side cannot be compiled as one graph"
                if isinstance(exc, (Unsupported, UserError))
                else "compiling failed"
            )
            warnings.warn(
                f"compile: {why} ({type(exc).__name__}: {first}); this solve steps uncompiled", stacklevel=3
            )
    return eager(*args), False


def _user_stance() -> str:
    """The compiler's stance set by ``torch.compiler.set_stance`` (``"default"`` unless a caller set
    another, such as ``"force_eager"``, under which a compiled function runs no graph)."""
    from torch._dynamo import eval_frame

    stance = getattr(eval_frame, "_stance", None)
    return getattr(stance, "stance", "default")


class _ChunkedSteps(_Guarded):
    """Each step one compiled graph per chunk of columns (:func:`_step_columns`) in the batch-last
    layout; the interface of :class:`_EagerSteps`.

    For a field that can be cut (:meth:`~mann_torch.solve.stacked.StackedField.chunks`: its plants
    share the controller's constants and f map, the plant's functions and the reference, with no
    measurement noise), on the CPU: the columns ``a:b`` of ``(D, B)`` are stepped by one graph on
    the field of ``b - a`` plants, so that a chunk's stages can stay in the core's cache while the
    whole batch's cannot. A graph writes only what outlives the step: ``y1``, the dense output's four
    coefficients and ``K_7``, not the seven stages. The error ratio is the RMS over the whole batch,
    from the chunks' sums: one step size for all, as the eager steps'. ``chunks``: ``(a, b, field)``
    per chunk, one field (and one graph) per width; ``func``: the whole batch's field, eager, for a
    failed step's report. Two sets of buffers take turns, so that a graph never writes what it reads.

    After the first attempt the graphs run under ``skip_guard_eval_unsafe`` (a solve's later calls
    have its first call's shapes, strides, dtypes and tolerances), which is safe only if that call
    ran a compiled graph, not eager code (:func:`guarded_call`: at dynamo's recompile limit, one
    cache for every solve of the process, the solve steps with the same function uncompiled, its
    guards kept).
    """

    def __init__(self, chunks, func, y: Tensor, f0: Tensor, clock: _Clock, shape, stance: _Stance):
        D, B = shape
        self.chunks, self.func, self.clock, self.stance, self.n = chunks, func, clock, stance, y.numel()
        self.step = compiled(_step_columns, dynamic=False, fullgraph=True)
        self.C = [y.new_empty((5, D, B)) for _ in range(2)]  # [y; C_1 .. C_4], in turn
        self.F = [y.new_empty((D, B)) for _ in range(2)]  # f0 = K_7, in turn
        self.C[0][0].copy_(y.view(D, B))
        self.F[0].copy_(f0.view(D, B))
        self.cur, self.t0 = 0, None

    def attempt(self, t0: float, dt: float, rtol: float, atol: float) -> float:
        y0, f0 = self.C[self.cur][0], self.F[self.cur]
        C, F = self.C[1 - self.cur], self.F[1 - self.cur]
        self.t0, t0_, dt_ = t0, self.clock(t0), self.clock(dt)

        def run(step):
            return [
                step(f, t0_, dt_, y0[:, a:b], f0[:, a:b], rtol, atol, [c[:, a:b] for c in C], F[:, a:b])
                for a, b, f in self.chunks
            ]

        sq = self.run_step(run, _step_columns)  # the first attempt runs every width: it checks the guards
        return math.sqrt(float(torch.stack(sq).sum()) / self.n)

    def dense(self, X: np.ndarray, dt: float, out: Tensor) -> None:
        """Rows ``y(t0 + x h) = y1 + h ((x - 1) C_1 + .. + (x^4 - 1) C_4)`` for ``X = [x, .., x^4]``
        ``(k, 4)`` (the quartic through ``y1`` at ``x = 1``), into ``out`` ``(k, n)``: one product."""
        P = np.concatenate([np.ones((len(X), 1)), dt * (X - 1.0)], axis=1)
        torch.mm(
            torch.from_numpy(P).to(dtype=out.dtype, device=out.device),
            self.C[1 - self.cur].view(5, -1),
            out=out,
        )

    def accept(self) -> None:
        self.cur = 1 - self.cur

    def stages(self, dt: float) -> list[tuple[int, Tensor, Tensor]]:
        """The last attempt's stages ``(i, y_i, K_i)``, recomputed eagerly with ``func`` (the graphs
        keep none; these six evaluations are not counted in ``nfe``)."""
        y0, f0 = self.C[self.cur][0].reshape(-1), self.F[self.cur].reshape(-1)
        rhs = lambda tt, yy: self.func(tt, yy.view(self.C[0].shape[1:])).reshape(-1)  # noqa: E731
        ks = _attempt_functional(rhs, self.clock(self.t0), self.clock(dt), y0, f0, 1.0, 1.0)[1]
        ys = _stage_states(y0, ks, dt)
        return [(i, ys[i], ks[i]) for i in range(7)]


def _column_chunks(func, y: Tensor) -> list[tuple[int, int, Callable]] | None:
    """``(a, b, chunk's batch_last)`` per chunk of at most :data:`STEP_CHUNK` of the columns, one per
    width, where ``func`` can be cut (``chunks``, as
    :meth:`~mann_torch.solve.stacked.StackedField.chunks`: ``None`` where it cannot) and on the CPU
    (the cache that the chunks are sized for); else ``None``."""
    cut = getattr(func, "chunks", None)
    parts = cut(STEP_CHUNK) if y.device.type == "cpu" and callable(cut) else None
    if parts is None:
        return None
    methods = {id(f): f.batch_last for _, _, f in parts}  # one per chunk field: one graph per width
    return [(a, b, methods[id(f)]) for a, b, f in parts]


def compiled(fn: Callable, dynamic: bool | None = None, fullgraph: bool = False) -> Callable:
    r"""``torch.compile(fn)``, built once per process and function.

    The C++ wrapper keeps the per-call overhead small; inductor's on-disk cache makes a later
    process compile in seconds instead of tens of seconds. ``dynamic``, ``fullgraph``: as
    ``torch.compile``'s (``dynamic=False``: one graph per shape; ``fullgraph=True``: one graph or an
    error, and an error instead of running eagerly once dynamo's recompile limit is reached).
    """
    key = (fn, dynamic, fullgraph)
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(
            fn, dynamic=dynamic, fullgraph=fullgraph, options={"cpp_wrapper": True}
        )
    return _COMPILED[key]


def _inductor_cache_dir() -> Path:
    """Where inductor keeps this process's compiled graphs (``TORCHINDUCTOR_CACHE_DIR``, else torch's
    default under the temporary directory)."""
    try:
        from torch._inductor.runtime.cache_dir_utils import cache_dir
    except ImportError:  # another torch's layout: its documented rule
        env = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
        return Path(env) if env else Path(tempfile.gettempdir()) / f"torchinductor_{getpass.getuser()}"
    return Path(cache_dir())


def compile_cache() -> bytes | None:
    """This node's compiled code (inductor's on-disk cache) as a gzipped tar; ``None`` where it is empty.

    A process that compiled the fast solver's shapes (``compile=True``) hands these bytes to the
    workers of a sweep on fresh nodes, which call :func:`load_compile_cache` before their first
    solve: they then load the compiled graphs from disk instead of compiling them again
    (docs/performance.md: the first call cold, warm, and with these loaded). The cache holds every
    graph this node compiled; a ``TORCHINDUCTOR_CACHE_DIR`` of the sweep's own keeps it small.
    """
    root = _inductor_cache_dir()
    if not root.is_dir():
        return None
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and p.relative_to(root).parts[0] != "locks"]
    if not files:
        return None
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for path in files:
            tar.add(path, arcname=path.relative_to(root).as_posix())
    return buf.getvalue()


def load_compile_cache(blob: bytes | None) -> bool:
    """Unpack :func:`compile_cache`'s bytes into this process's inductor cache (files it has already
    are kept); ``False`` where there is nothing to load."""
    if not blob:
        return False
    root = _inductor_cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
        members = []
        for m in tar.getmembers():
            parts = Path(m.name).parts
            if not m.isfile() or Path(m.name).is_absolute() or ".." in parts:
                raise ValueError(f"load_compile_cache: {m.name!r} is not a cache file")
            if not (root / m.name).exists():
                members.append(m)
        for m in members:  # each file written whole, then moved into place (another process may read)
            target = root / m.name
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(target.name + f".{os.getpid()}.tmp")
            tmp.write_bytes(tar.extractfile(m).read())
            os.chmod(tmp, m.mode & 0o777 or 0o644)
            os.replace(tmp, target)
    return True


# ------------------------------------------------------------------------- solve
def dopri5(
    func: Callable[[Tensor, Tensor], Tensor],
    y0: Tensor,
    t: Tensor,
    *,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    first_step: float | None = None,
    compile: bool = False,
    max_steps: int = 2**31 - 1,
    max_nfe: int | None = None,
    deadline: float | None = None,
    out: Tensor | None = None,
    emit: Callable[[int, Tensor], bool | None] | None = None,
    chunk: int = 16,
    step_control: str = "shared",
) -> Solution:
    r"""Solve :math:`y' = f(t, y)` with Dormand--Prince 5(4) and return ``y`` at the times ``t``.

    Parameters
    ----------
    func:
        The right-hand side ``func(t, y) -> dy/dt``: ``t`` a 0-dim tensor of ``y``'s dtype,
        ``y`` and the result ``(*batch, D)``. It must be pure (it is called on rejected steps).
        If it also has a method ``batch_last(t, y_T, out=None)`` on ``(D, B)`` columns, batches
        of ``BATCH_LAST_MIN`` and more are solved in that layout (:func:`uses_batch_last`). A
        ``func`` with ``accepts_out = True`` is called as ``func(t, y, out=stage_row)`` and writes
        the derivative there; one with ``time_invariant = True`` (its derivative does not depend
        on ``t``) gets the step's start time for all six stages of a step.
    y0:
        Initial state ``(*batch, D)`` at ``t[0]``; dtype and device follow it.
    t:
        Output times ``(T,)``, strictly increasing.
    rtol, atol:
        Tolerances of the error norm (module docstring).
    first_step:
        Initial step; default: torchdiffeq's selection (one extra evaluation).
    compile:
        Compile with ``torch.compile`` (on first use per shape; pays off for long or batched
        solves): each step as one graph; in the batch-last layout on the CPU, each step as one
        graph per chunk of at most :data:`STEP_CHUNK` columns where ``func`` can be cut (a method
        ``chunks(width)``, as :meth:`~mann_torch.solve.stacked.StackedField.chunks`), else the
        field's ``batch_last`` alone, around which the steps run eagerly (docs/performance.md has
        the figures).
    max_steps:
        Steps (accepted and rejected) allowed before giving up.
    max_nfe:
        Right-hand-side evaluations allowed, the first ones included; a step that would
        exceed it is not started (:class:`BudgetExceeded`). ``None``: no limit.
    deadline:
        A ``time.perf_counter()`` value after which no step is started (:class:`BudgetExceeded`).
    out:
        Optional buffer ``(T, *batch, D)`` for the result (or ``(min(chunk, T), *batch, D)``
        with ``emit``), laid out as :func:`output_buffer` ``(T, y0, uses_batch_last(func,
        y0.shape))`` makes it; a caller reuses it across calls so that big batches do not
        page-fault fresh memory.
    emit:
        Stream the output instead of keeping it: the rows go into a buffer of ``chunk`` output
        times, and each time it is full (and at the end, and before an exception propagates)
        the solver calls ``emit(j, rows)`` -- ``rows`` ``(k, *batch, D)`` the states at
        ``t[j : j + k]``, valid only during the call (the buffer is reused). A true return value
        stops the solve (``Solution.stopped``). The steps are those of a solve that keeps every
        row: memory is bounded by ``chunk`` rows, not by ``T`` (with ``step_control="per_group"``,
        by ``chunk`` rows and those one step spans).
    chunk:
        Output times per chunk with ``emit`` (at least 1).
    step_control:
        ``"shared"`` (torchdiffeq's): one step size for the whole batch, from the RMS error over
        every entry of the state, so the solve is torchdiffeq's step for step. ``"per_plant"``:
        each batch element (plant) its own time, step size, error norm (the RMS over its own
        entries) and accept/reject -- its solution is the one it gets solved alone, whatever its
        batch mates; a plant that has finished waits (with a zero step) or, for a field with
        ``select(index)`` (and ``selectable`` true, as a :class:`~mann_torch.solve.stacked.StackedField`
        whose plant, reference and noise the batch shares), is left out of the evaluations.
        ``"per_group"``: the batch cut into groups of at most :data:`STEP_GROUP` plants (in
        batch order, sizes that differ by at most one), each group the shared step's solve of its
        own -- a plant's solution is its group's solved alone -- stepped group after group over
        each block of output rows, which keeps a group's state in the cache (faster than one
        shared step for big compiled batches on the CPU: docs/performance.md); for a ``func``
        that can be cut into groups (``chunks(width, balanced=True)``, as a
        :class:`~mann_torch.solve.stacked.StackedField` whose plants share the controller's
        constants), and the shared step's solve for a batch of at most :data:`STEP_GROUP`
        plants. With ``emit``, the groups take turns over blocks of ``chunk // 2`` rows (at least
        one; the halves of the chunk buffer take turns, and a step that spans more rows than a
        block holds its rows in a buffer more until every group has written them); ``max_nfe`` and
        ``max_steps`` are each group's; a failure is the batch's first in time (its group's plant
        named in the whole batch), with every plant's rows up to it handed to ``emit``. An
        unbatched ``y0`` is solved the same in every case.

    Returns
    -------
    Solution
        ``y`` ``(T, *batch, D)`` and the evaluation and step counts.

    Raises
    ------
    ValueError
        If ``t`` is not increasing, ``y0`` requires grad or ``out`` has the wrong shape, dtype,
        device or layout.
    NonFiniteStep
        If a step's error estimate is not finite (naming the first non-finite stage entry).
    BudgetExceeded
        If ``max_nfe`` evaluations would be exceeded or the ``deadline`` has passed.
    RuntimeError
        If the step size underflows or ``max_steps`` is exceeded. Every exception raised during
        the solve carries the evaluations made so far as ``nfe``.
    """
    if torch.is_grad_enabled() and y0.requires_grad:
        raise ValueError("dopri5: the fast solver is not differentiable; y0 requires grad (use torchdiffeq)")
    ts = np.asarray(t.detach().reshape(-1).cpu().numpy(), dtype=np.float64)
    if ts.size < 1 or np.any(np.diff(ts) <= 0):
        raise ValueError(f"dopri5: expected strictly increasing output times, got {ts[:5]}...")
    if emit is not None and not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ValueError(f"dopri5: chunk must be an int >= 1, got {chunk!r}")
    C = len(ts) if emit is None else min(chunk, len(ts))  # output rows held at once
    want = (C, *y0.shape)
    batch_last = uses_batch_last(func, y0.shape)
    if out is None:
        out = output_buffer(C, y0, batch_last)
    elif (
        tuple(out.shape) != want
        or out.dtype != y0.dtype
        or out.device != y0.device
        or not (out.movedim(-1, 1) if batch_last else out).is_contiguous()
    ):
        layout = "batch-last (see output_buffer)" if batch_last else "contiguous"
        raise ValueError(
            f"dopri5: out must be a {layout} {y0.dtype} tensor of shape {want} on {y0.device}, "
            f"got {out.dtype} {tuple(out.shape)} on {out.device}"
        )
    if step_control not in STEP_CONTROLS:
        raise ValueError(f"dopri5: step_control must be one of {STEP_CONTROLS}, got {step_control!r}")
    per_plant = step_control == "per_plant" and y0.dim() >= 2
    B = math.prod(y0.shape[:-1]) if y0.dim() else 1
    per_group = step_control == "per_group" and y0.dim() >= 2 and B > STEP_GROUP
    with torch.inference_mode():
        run = (_PlantRun if per_plant else _GroupRun if per_group else _Run)(
            func,
            y0,
            ts,
            out,
            batch_last,
            emit,
            float(rtol),
            float(atol),
            bool(compile),
            int(max_steps),
            math.inf if max_nfe is None else int(max_nfe),
            math.inf if deadline is None else float(deadline),
        )
        stopped = run.solve(first_step)
    if per_group:
        return run.solution(stopped)
    rows = out if emit is None else out[: run.last_chunk]
    if not per_plant:
        return Solution(
            rows, run.nfe, run.accepted, run.rejected, run.dt, stopped, plant_evaluations=run.nfe * B
        )
    shape = y0.shape[:-1]
    return Solution(
        rows,
        run.nfe,
        int(run.accepted.sum()),
        int(run.rejected.sum()),
        float(run.dt.min()),
        stopped,
        torch.from_numpy(run.accepted).view(shape),
        torch.from_numpy(run.rejected).view(shape),
        run.plant_evals,
    )


def uses_batch_last(func, shape) -> bool:
    """Whether :func:`dopri5` solves ``func`` on states of ``shape`` in the batch-last layout: for
    batches of at least ``BATCH_LAST_MIN`` elements when ``func`` has a ``batch_last(t, y_T,
    out=None)`` method evaluating ``(D, B)`` columns (as :class:`~mann_torch.solve.stacked.StackedField`
    does), so every kernel runs over long rows of plants."""
    shape = tuple(shape)
    return (
        len(shape) >= 2
        and math.prod(shape[:-1]) >= BATCH_LAST_MIN
        and callable(getattr(func, "batch_last", None))
    )


def output_buffer(T: int, y0: Tensor, batch_last: bool) -> Tensor:
    """An uninitialised ``(T, *batch, D)`` result for :func:`dopri5`'s ``out``.

    In the batch-last layout its memory is ``(T, D, *batch)`` (a permuted view), so the
    solver writes each output row contiguously; the values are the same either way.
    """
    if not batch_last:
        return y0.new_empty((T, *y0.shape))
    return y0.new_empty((T, y0.shape[-1], *y0.shape[:-1])).movedim(1, -1)


class _Run:
    """One :func:`dopri5` solve: the output stream, the budgets and the step loop.

    ``out`` holds ``C`` consecutive output rows at a time (all ``T`` without ``emit``), from output
    time ``base``; its rows are in the solver's layout (``rows``: ``(C, n)`` flat).
    """

    def __init__(
        self, func, y0, ts, out, batch_last, emit, rtol, atol, compile, max_steps, max_nfe, deadline
    ):
        self.ts, self.t_list, self.T = ts, ts.tolist(), len(ts)
        self.out, self.emit, self.C = out, emit, out.shape[0]
        self.scratch: Tensor | None = None  # put_rows' buffer for strided rows
        self.set_rows(out, batch_last)
        self.rtol, self.atol, self.max_steps, self.max_nfe, self.deadline = (
            rtol,
            atol,
            max_steps,
            max_nfe,
            deadline,
        )
        self.clock = _Clock(y0.dtype, y0.device)
        self.nfe = self.accepted = self.rejected = 0
        self.base = 0  # the output time of row 0 of out
        self.steps = None  # _EagerSteps, _CompiledSteps or _ChunkedSteps, made by solve()
        self.in_emit = False
        self.last_chunk = self.C
        self.dt = math.nan
        self.t0 = float(ts[0])
        self.batch_last = batch_last
        self.whole_step = compile and not batch_last  # compiled: one graph per step ...
        # the field writes each stage into the stage buffer itself (func(t, y, out=...))
        self.writes_out = batch_last or (not compile and getattr(func, "accepts_out", False))
        self.fixed_time = bool(getattr(func, "time_invariant", False))
        D = y0.shape[-1] if y0.dim() else 1
        n = y0.numel()
        self.chunks = None  # compiled in the batch-last layout: (a, b, field) per chunk of columns ...
        if batch_last:  # big batches: the state as (D, B) columns, plants innermost
            self.chunks = _column_chunks(func, y0) if compile else None
            func, self.shape = func.batch_last, (D, n // D)
            if compile and self.chunks is None:  # ... or eager steps around the compiled field
                f_T, c_out = func, compiled(_call_out, dynamic=False)

                def func(tt, yy, out=None):
                    return c_out(f_T, tt, yy, torch.empty_like(yy) if out is None else out)

            self.y = y0.reshape(-1, D).t().contiguous().view(-1)
        else:
            self.shape = y0.shape
            self.y = y0.reshape(-1).clone()
        self.func = func
        call = compiled(_call) if self.whole_step else _call
        shape = self.shape
        self.rhs = lambda tt, yy: call(func, tt, yy.view(shape)).reshape(-1)

    # -- budgets and the stream ------------------------------------------------------------
    def set_rows(self, out: Tensor, batch_last: bool) -> None:
        """Write the output rows into ``out`` from now on: ``rows``, row ``i`` ``y(t_i)`` flat ``(C, n)``,
        or ``(C, D, W)`` for a group's columns of a batch's rows (:class:`_GroupRun`: strided, so the
        dense output goes through ``scratch``, a few rows)."""
        self.out = out
        rows = out.movedim(-1, 1) if batch_last else out
        self.rows = rows.reshape(self.C, -1) if rows.is_contiguous() else rows

    def put_rows(self, pos: int, write: Callable[[Tensor], None], k: int) -> None:
        """``write(dest)`` of rows ``pos .. pos + k - 1``, ``dest`` ``(k, n)`` (a scratch buffer copied
        into strided rows)."""
        dest = self.rows[pos : pos + k]
        if dest.dim() == 2:
            write(dest)
            return
        if self.scratch is None or len(self.scratch) < k:  # the rows of one step: one or a few
            self.scratch = dest.new_empty((k, dest[0].numel()))
        write(self.scratch[:k])
        dest.copy_(self.scratch[:k].view(dest.shape))

    def spend(self, k: int) -> None:
        """Raise :class:`BudgetExceeded` unless ``k`` more evaluations fit and the deadline is not past."""
        if self.nfe + k > self.max_nfe:
            raise BudgetExceeded(
                f"dopri5: more than max_nfe={self.max_nfe:g} right-hand-side evaluations "
                f"needed (stopped at t = {self.t0:g})",
                self.nfe,
                self.t0,
            )
        if self.deadline != math.inf and time.perf_counter() > self.deadline:
            raise BudgetExceeded(
                f"dopri5: past the wall-clock deadline at t = {self.t0:g}", self.nfe, self.t0, "wall"
            )

    def flush(self, upto: int) -> bool:
        """Hand rows ``base .. upto - 1`` to ``emit``; ``True``: stop."""
        k = upto - self.base
        self.last_chunk = k
        self.in_emit = True
        with contextlib.nullcontext() if self.steps is None else self.steps.unguarded():
            stop = bool(self.emit(self.base, self.out[:k]))
        self.in_emit = False
        self.base = upto
        return stop

    def write_rows(self, j: int, j1: int, t1: float) -> bool:
        """The dense output at output times ``j .. j1 - 1`` of the step ending at ``t1``; ``True``: stop."""
        h = t1 - self.t0  # torchdiffeq's normalisation (t1 - t0 may differ from dt by an ulp)
        x = (self.ts[j:j1] - self.t0) / h
        X = np.cumprod(np.repeat(x[:, None], 4, axis=1), axis=1)  # [x, x^2, x^3, x^4], one product each
        done = 0
        while j < j1:  # in pieces that fit the rows left in out
            pos = j - self.base
            take = min(j1 - j, self.C - pos)
            rows = X[done : done + take]
            self.put_rows(pos, lambda dest, rows=rows: self.steps.dense(rows, self.dt, dest), take)
            j, done = j + take, done + take
            if self.emit is not None and j - self.base == self.C and self.flush(j):
                self.j = j
                return True
        self.j = j
        return False

    # -- the loop ----------------------------------------------------------------------------
    def solve(self, first_step: float | None) -> bool:
        """Run to the last output time (or until ``emit`` stops it); return whether it stopped early."""
        with contextlib.ExitStack() as stack:
            over = self.begin(first_step, _Stance(stack))
            if over is not None:
                return over
            if self.advance(self.T):
                return self.j < self.T
        return self.finish()

    def begin(self, first_step: float | None, stance: _Stance) -> bool | None:
        """The first row, ``f(y0)``, the first step size and the step object (its graphs' guard stance
        ``stance``); a bool where the solve is over already (:meth:`solve`'s result), else ``None``."""
        self.put_rows(0, lambda dest: dest[0].copy_(self.y), 1)
        self.spend(1)
        f0 = self.rhs(self.clock(self.t0), self.y)
        self.nfe = 1
        bad = ~torch.isfinite(f0)
        if bool(bad.any()):  # the step-size selection would divide by it: name the entry instead
            component, batch_index = self.unflat(int(torch.nonzero(bad.reshape(-1))[0]))
            raise NonFiniteStep(
                f"dopri5: non-finite derivative at t = {self.t0:g}",
                t=self.t0,
                t_step=self.t0,
                what="derivative",
                component=component,
                batch_index=batch_index,
                nfe=self.nfe,
            )
        if first_step is None:
            self.spend(1)
            self.dt = _initial_step(self.rhs, self.t0, self.y, f0, self.rtol, self.atol, self.clock)
            self.nfe += 1
        else:
            self.dt = float(first_step)
        self.j = 1
        if self.T == 1 or (self.emit is not None and self.C == 1):
            stop = self.emit is not None and self.flush(1)
            if self.T == 1 or stop:
                return self.T > 1
        if self.whole_step:
            self.steps = _CompiledSteps(self.func, self.y, f0, self.clock, self.shape, stance)
        elif self.chunks is not None:
            self.steps = _ChunkedSteps(self.chunks, self.func, self.y, f0, self.clock, self.shape, stance)
        else:
            self.steps = _EagerSteps(
                self.func, self.y, f0, self.clock, self.shape, self.writes_out, self.fixed_time
            )
        return None

    def advance(self, until: int, rows: bool = False) -> bool:
        """Step until the rows before output time ``until`` have been handed to ``emit`` (``rows``:
        written), or to the last output time; ``True``: ``emit`` stopped the solve."""
        try:
            while self.j < self.T and (self.j if rows else self.base) < until:
                if self.step():
                    return True
        except Exception as exc:  # the rows solved so far still reach emit; the evaluations go with the error
            if not hasattr(exc, "nfe"):
                exc.nfe = self.nfe
            if self.emit is not None and self.j > self.base and not self.in_emit:
                self.flush(self.j)
            raise
        return False

    def finish(self) -> bool:
        """Hand the last rows to ``emit``; ``False`` (the solve ran to its end)."""
        if self.emit is not None and self.j > self.base:
            self.flush(self.j)
        return False

    def step(self) -> bool:
        """Attempt one step, accept or reject it, write the output rows it covers; ``True``: stop."""
        t0, dt = self.t0, self.dt
        if self.accepted + self.rejected >= self.max_steps:
            raise RuntimeError(f"dopri5: max_steps={self.max_steps} exceeded at t = {t0:g}")
        if not (t0 + dt > t0):
            raise RuntimeError(f"dopri5: step size underflow (dt = {dt:g}) at t = {t0:g}")
        self.spend(6)
        ratio = self.steps.attempt(t0, dt, self.rtol, self.atol)
        self.nfe += 6
        if not math.isfinite(ratio):
            raise self.non_finite(t0, dt)
        t1 = t0 + dt
        stop = False
        if ratio <= 1.0:
            self.accepted += 1
            j1 = bisect.bisect_right(self.t_list, t1, self.j, self.T)  # the output times in (t0, t1]
            if j1 > self.j:
                stop = self.write_rows(self.j, j1, t1)
            self.steps.accept()
            self.t0 = t1
        else:
            self.rejected += 1
        self.dt = _next_step(dt, ratio)
        return stop

    def non_finite(self, t0: float, dt: float) -> NonFiniteStep:
        """The failure of a step whose error estimate is not finite, naming its first non-finite entry."""
        for i, y_i, k_i in self.steps.stages(dt):
            t_i = t0 + (_ALPHA[i - 1] * dt if i else 0.0)
            for what, v in (("state", y_i), ("derivative", k_i)):
                if v is None:
                    continue
                bad = ~torch.isfinite(v)
                if bool(bad.any()):
                    flat = int(torch.nonzero(bad.reshape(-1))[0])
                    component, batch_index = self.unflat(flat)
                    return NonFiniteStep(
                        f"dopri5: non-finite {what} in the step from t = {t0:g} (dt = {dt:g}), "
                        f"first at t = {t_i:g}",
                        t=t_i,
                        t_step=t0,
                        what=what,
                        component=component,
                        batch_index=batch_index,
                        nfe=self.nfe,
                    )
        return NonFiniteStep(
            f"dopri5: non-finite error estimate in the step from t = {t0:g} (dt = {dt:g})",
            t=t0,
            t_step=t0,
            what="state",
            component=-1,
            batch_index=-1,
            nfe=self.nfe,
        )

    def unflat(self, flat: int) -> tuple[int, int]:
        """``(component, flat batch index)`` of entry ``flat`` of a state in the solver's layout."""
        if self.batch_last:  # (D, B) columns
            B = self.shape[1]
            return flat // B, flat % B
        D = self.shape[-1] if len(self.shape) else 1
        return flat % D, flat // D


# ------------------------------------------------------------------ a step per group
class _GroupRun:
    """``step_control="per_group"``: the batch cut into groups of at most :data:`STEP_GROUP` plants
    (sizes that differ by at most one), each a shared-step solve of its own (a :class:`_Run` on its
    columns: its own time, step size, RMS error norm and accept/reject), so that a plant's solution is
    that of its group solved alone. The groups take turns, block by block of output rows: each steps
    until its rows of the block are written, so that its state and stages stay in the cache over
    those steps, where one step of the whole batch would not (docs/performance.md).

    Every group writes its columns of the same block buffer, the halves of ``out`` in turn (a
    buffer more only for a step that spans more than a block); a block goes to ``emit`` once every
    group has written it, so ``emit`` sees the rows of the whole batch in time order, as from
    :class:`_Run`. Where a group fails, the others are stepped on past its failed step's start
    (:meth:`first_failure`): the batch's failure is the first in time, and the rows that reach
    ``emit`` are every plant's up to it. Only for a field that can be cut into groups of one graph
    each (:meth:`~mann_torch.solve.stacked.StackedField.chunks`).
    """

    def __init__(
        self, func, y0, ts, out, batch_last, emit, rtol, atol, compile, max_steps, max_nfe, deadline
    ):
        cut = getattr(func, "chunks", None) if batch_last else None
        parts = cut(STEP_GROUP, balanced=True) if callable(cut) else None
        if parts is None:
            raise ValueError(
                "dopri5: step_control='per_group' needs a field that can be cut into groups of plants "
                "(a StackedField whose plants share the controller's constants, the plant's functions "
                "and the reference, with no measurement noise); use step_control='per_plant' for "
                "plants that differ"
            )
        self.T, self.emit = len(ts), emit
        self.D, self.batch = y0.shape[-1], y0.shape[:-1]
        flat_y0 = y0.reshape(-1, self.D)
        C = out.shape[0]
        # blocks of K rows: the two halves of out in turn (all T rows at once without emit)
        self.K = C if emit is None or C == 1 else C // 2
        self.free = [out[: self.K], out[self.K : 2 * self.K]] if emit is not None and C > 1 else [out]
        self.blocks: dict[int, Tensor] = {}  # block index -> its buffer (rows of the whole batch)
        self.like = out[0]  # a row (*batch, D), for a buffer more
        self.bounds = [(a, b) for a, b, _ in parts]
        self.runs = []
        for i, (a, b, field) in enumerate(parts):
            group_emit = None if emit is None else (lambda j, rows, i=i: self.written(i, j, rows))
            self.runs.append(
                _Run(
                    field,
                    flat_y0[a:b],
                    ts,
                    self.columns(self.buffer(0), i),
                    True,
                    group_emit,
                    rtol,
                    atol,
                    compile,
                    max_steps,
                    max_nfe,
                    deadline,
                )
            )
        self.last = out[:0]

    # -- the blocks ---------------------------------------------------------------------------
    def buffer(self, block: int) -> Tensor:
        """Block ``block``'s rows ``(K, *batch, D)``: a free half of ``out`` (or a new buffer)."""
        if block not in self.blocks:
            self.blocks[block] = self.free.pop() if self.free else output_buffer(self.K, self.like, True)
        return self.blocks[block]

    def columns(self, rows: Tensor, i: int) -> Tensor:
        """Group ``i``'s columns ``(K, W, D)`` of a block's rows (a strided view)."""
        a, b = self.bounds[i]
        return rows.reshape(rows.shape[0], -1, self.D)[:, a:b]

    def written(self, i: int, j: int, rows: Tensor) -> bool:
        """Group ``i`` handed its rows ``j .. j + k - 1``: at the end of its block, it writes the next."""
        end = j + len(rows)
        if end % self.K == 0 and end < self.T:  # its block is full (else the rows up to its failure)
            self.runs[i].set_rows(self.columns(self.buffer(end // self.K), i), True)
        return False

    def hand(self, block: int, k: int) -> bool:
        """Block ``block``'s first ``k`` rows to ``emit``; its buffer is free again. ``True``: stop. An
        error of ``emit``'s own carries the evaluations made (``nfe``), as from :class:`_Run`."""
        rows = self.blocks.pop(block)
        try:
            with self.stance.unguarded():
                stop = bool(self.emit(block * self.K, rows[:k]))
        except Exception as exc:
            if not hasattr(exc, "nfe"):
                exc.nfe = self.nfe
            raise
        self.last = rows[:k]
        self.free.append(rows)  # for a later block (buffers more: the blocks a long step spans)
        return stop

    # -- the loop ----------------------------------------------------------------------------
    def solve(self, first_step: float | None) -> bool:
        with contextlib.ExitStack() as stack:
            self.stance = _Stance(stack, len(self.runs))
            for i, run in enumerate(self.runs):
                self.guard(i, run.begin, first_step, self.stance)
            if self.emit is None:  # every row at once: group after group
                for i, run in enumerate(self.runs):
                    self.guard(i, run.advance, self.T)
                self.last = self.blocks[0]
                return False
            block = 0
            while block * self.K < self.T:
                end = min((block + 1) * self.K, self.T)
                for i, run in enumerate(self.runs):
                    self.guard(i, self.turn, run, end)
                if self.hand(block, end - block * self.K):
                    return end < self.T
                block += 1
        return False

    def turn(self, run: _Run, end: int) -> None:
        """A group's turn: its rows up to output row ``end`` (the block's end) written and handed on."""
        run.advance(end)
        if end == self.T:
            run.finish()

    def guard(self, i: int, call: Callable, *args) -> None:
        """``call(*args)`` for group ``i``; where it fails, the batch's failure (:meth:`first_failure`)
        is raised, naming its plant in the whole batch."""
        try:
            call(*args)
            return
        except Exception as exc:
            k, first = self.first_failure(i, exc)
            if isinstance(first, NonFiniteStep) and first.batch_index >= 0:
                first.batch_index += self.bounds[k][0]
            first.nfe = self.nfe
        try:  # the batch's failure is the one being handled while emit gets the rows before it
            raise first from None
        except Exception:
            self.keep_rows()
            raise

    def first_failure(self, i: int, exc: Exception) -> tuple[int, Exception]:
        """``(group, error)`` of the batch's first failure in time, as the shared step's solve reports
        its first: group ``i`` failed with ``exc`` after writing its rows before ``j``, so every other
        group that has begun steps on to row ``j`` (as far as it gets: it may fail earlier), and of
        the failures the one whose failed step started first is the batch's (the earliest group on
        a tie). :meth:`keep_rows` then hands the rows every group reached to ``emit``."""
        failures = [(i, exc)]
        upto = getattr(self.runs[i], "j", 0)
        if upto > 0 and self.begun:
            for k, run in enumerate(self.runs):
                if k != i:
                    try:
                        run.advance(min(upto + 1, self.T), rows=True)  # past the failed step's start
                    except Exception as other:
                        failures.append((k, other))
        return min(failures, key=lambda f: (self.runs[f[0]].t0, f[0]))

    def keep_rows(self) -> None:
        """After a failure, the rows of the current block that every group has written to ``emit``."""
        if self.emit is None or not self.blocks or not self.begun:
            return
        reached = min(run.j for run in self.runs)
        block = min(self.blocks)
        if reached > block * self.K:
            self.hand(block, reached - block * self.K)

    @property
    def begun(self) -> bool:
        """Whether every group has begun (its step object made: rows past the first can follow)."""
        return all(run.steps is not None for run in self.runs)

    # -- the counts -----------------------------------------------------------------------------
    @property
    def nfe(self) -> int:
        """The evaluations of the group that made most (each evaluation covers its group)."""
        return max(run.nfe for run in self.runs)

    def solution(self, stopped: bool) -> Solution:
        """The :class:`Solution`: the counts of the group that made the most evaluations, and each
        plant's its group's."""
        widths = [b - a for a, b in self.bounds]

        def per_plant(counts) -> Tensor:  # each plant its group's count, (*batch,)
            return torch.tensor(counts).repeat_interleave(torch.tensor(widths)).view(self.batch)

        top = max(self.runs, key=lambda run: run.nfe)
        return Solution(
            self.last,
            top.nfe,
            top.accepted,
            top.rejected,
            min(run.dt for run in self.runs),
            stopped,
            per_plant([run.accepted for run in self.runs]),
            per_plant([run.rejected for run in self.runs]),
            sum(run.nfe * w for run, w in zip(self.runs, widths, strict=True)),
        )


# ------------------------------------------------------------------ a step per plant
#: Entries of the temporaries of one batch of dense-output rows (bounds the memory of big batches)
_PAIR_ENTRIES = 2**21
#: Work sets from which the plants that wait are left out of the evaluations (below, a batch-last
#: evaluation costs about the same for any number of plants)
_COMPACT_MIN = 2 * BATCH_LAST_MIN
#: The per-plant work set is cut to the plants still stepping once this fraction of it waits (an
#: eighth: a cut costs a copy of the work set's state, a field cut to it and a new stage buffer).
_CUT_WAITING = 1 / 8


def _dense_output_matrix_8() -> np.ndarray:
    """``Q5`` ``(5, 8)``: ``[C_0; .. ; C_4] = Q5 [K; y0]`` -- the dense output's coefficients without
    the step's factor ``h`` (``C_0 = y0``; ``C_q = (Q K)_q``, the ``h`` applied to the powers)."""
    Q5 = np.zeros((5, 8))
    Q5[0, 7] = 1.0
    Q5[1:, :7] = _Q
    return Q5


class _Columns:
    """The plants' axis of a flat state of ``W`` plants in the solver's layout: batch-last ``(D, W)``
    (plants innermost) or batch-first ``(W, D)``."""

    def __init__(self, batch_last: bool, D: int):
        self.batch_last, self.D = batch_last, D
        self.pdim = 1 if batch_last else 0  # the plants' dim of a state matrix

    def mat(self, v: Tensor, W: int) -> Tensor:
        """A flat ``(D W)`` row as the state matrix ``(D, W)`` or ``(W, D)``; rows ``(r, D W)`` as
        ``(r, D, W)`` or ``(r, W, D)``."""
        lead = v.shape[:-1]
        return v.view(lead + ((self.D, W) if self.batch_last else (W, self.D)))

    def per_plant(self, h: Tensor, W: int) -> Tensor:
        """A ``(W,)`` vector against the state matrix."""
        return h.view(1, W) if self.batch_last else h.view(W, 1)

    def take(self, M: Tensor, idx: Tensor) -> Tensor:
        """The plants ``idx`` of a state matrix, or of rows of them (``(r, D, W)`` or ``(r, W, D)``)."""
        return M.index_select(self.pdim + M.dim() - 2, idx)

    def norms(self, M: Tensor) -> Tensor:
        """The RMS over ``D`` of each plant's entries of a state matrix, ``(W,)`` (a dot product
        along ``D``: ``vector_norm`` over a strided dim is several times slower)."""
        return torch.linalg.vecdot(M, M, dim=1 - self.pdim).sqrt_().div_(math.sqrt(self.D))


class _PlantSteps:
    """The stages of one attempt on the work set's ``W`` plants, on one buffer: the stages ``K``
    (rows 0--6), ``y0`` (7), ``y1`` and the error (8, 9), a stage increment and state (10, 11) and
    ``|y0|``, ``|y1|`` (12, 13).

    The step of plant ``w`` is ``h[w]`` (0 for a plant that does not step: its stages stay at
    ``y0``). Stage ``i`` is ``y_i = y0 + h (K[:i]^T beta_i)``; each plant's error ratio is the RMS
    over its own entries. ``call(t, y, out)`` evaluates the work set (``t`` per plant, or one 0-dim
    time for a time-invariant field).
    """

    def __init__(self, cols: _Columns, W: int, y0: Tensor, f0: Tensor, call, shape, fixed_time: bool):
        n = cols.D * W
        self.cols, self.W, self.call, self.shape, self.fixed_time = cols, W, call, shape, fixed_time
        self.tab = _Tables.get(y0.dtype, y0.device)
        self.G = G = y0.new_empty((14, n))
        self.K, self.KY = G[:7], G[:8]
        self.Kt = [None] + [self.K[:i].t() for i in range(1, 6)]
        self.rows = [r.view(shape) for r in self.K.unbind(0)]
        self.K[0].copy_(f0)
        self.y, self.dest = G[7].copy_(y0), G[8:10]
        self.incr, self.ys, self.a0, self.a1 = G[10], G[11], G[12], G[13]
        torch.abs(self.y, out=self.a0)
        self.Q5 = torch.tensor(_dense_output_matrix_8(), dtype=y0.dtype, device=y0.device)  # (5, 8)
        self.coef = y0.new_empty((5, n))

    def attempt(self, t0: np.ndarray, h: np.ndarray, rtol: float, atol: float, times) -> np.ndarray:
        """Step each plant by ``h`` from ``(t0, self.y)``; return the error ratios ``(W,)``."""
        K, tab, cols, W, dest = self.K, self.tab, self.cols, self.W, self.dest
        hv = cols.per_plant(torch.from_numpy(h).to(dtype=self.y.dtype, device=self.y.device), W)
        y0m = cols.mat(self.y, W)
        t_fixed = times(t0[:1].reshape(())) if self.fixed_time else None
        t_end = None
        for i in range(1, 7):
            a = _ALPHA[i - 1]
            if t_fixed is not None:
                t_i = t_fixed
            elif a == 1.0:  # the last two stages one ulp before t0 + h
                t_i = t_end = times(t0 + h, before=True) if t_end is None else t_end
            else:
                t_i = times(t0 + a * h)
            if i < 6:
                torch.mv(self.Kt[i], tab.beta[i - 1], out=self.incr)
                y_i = torch.addcmul(y0m, cols.mat(self.incr, W), hv, out=cols.mat(self.ys, W))
            else:  # [b; e] K[:6] in one pass, then y_6 = y0 + h b K
                torch.mm(tab.last, K[:6], out=dest)
                y_i = torch.addcmul(y0m, cols.mat(dest[0], W), hv, out=cols.mat(dest[0], W))
            self.call(t_i, y_i.view(self.shape), self.rows[i])
        err = dest[1].add_(K[6], alpha=_ERROR[6])  # sum_j e_j K_j
        torch.abs(dest[0], out=self.a1)
        tol = torch.maximum(self.a0, self.a1, out=self.incr)
        tol = torch.add(tab.scalar(atol), tol, alpha=rtol, out=tol)  # atol + rtol max(|y0|, |y1|)
        norms = cols.norms(cols.mat(err.div_(tol), W))
        return h * norms.cpu().numpy()

    def coefficients(self, idx: Tensor | None = None) -> Tensor:
        """The last attempt's dense output: ``C`` ``(5, D, W)`` or ``(5, W, D)`` with ``y(t0 + x h) =
        C_0 + h (x C_1 + .. + x^4 C_4)`` (torchdiffeq's quartic); of the work columns ``idx`` ``(k,)``
        alone where given (``(5, D, k)`` or ``(5, k, D)``)."""
        if idx is None:
            return self.cols.mat(torch.mm(self.Q5, self.KY, out=self.coef), self.W)
        KY = self.cols.take(self.cols.mat(self.KY, self.W), idx).reshape(8, -1)
        return self.cols.mat(torch.mm(self.Q5, KY), len(idx))

    def accept(self, acc: np.ndarray, every: bool) -> None:
        """Keep ``y1`` (and ``K[0] = K[6]``, first same as last) for the plants ``acc`` ``(W,)``
        (``every``: all of them)."""
        if every:
            self.y.copy_(self.dest[0])
            self.K[0].copy_(self.K[6])
            self.a0.copy_(self.a1)
            return
        cols, W = self.cols, self.W
        m = cols.per_plant(torch.from_numpy(acc).to(self.y.device), W)
        for new, old in ((self.dest[0], self.y), (self.K[6], self.K[0]), (self.a1, self.a0)):
            torch.where(m, cols.mat(new, W), cols.mat(old, W), out=cols.mat(old, W))

    def stages(self, h: np.ndarray) -> list[tuple[int, Tensor, Tensor]]:
        """The last attempt's stage states and derivatives as state matrices (for a failure report)."""
        cols, W = self.cols, self.W
        hv = cols.per_plant(torch.from_numpy(h).to(dtype=self.y.dtype, device=self.y.device), W)
        y0 = cols.mat(self.y, W)
        ys = [y0] + [y0 + hv * cols.mat(torch.mv(self.Kt[i], self.tab.beta[i - 1]), W) for i in range(1, 6)]
        ys.append(cols.mat(self.dest[0], W))
        return [(i, ys[i], cols.mat(self.K[i], W)) for i in range(7)]


class _PlantRun:
    """One :func:`dopri5` solve with a step per plant (``step_control="per_plant"``).

    Each plant ``p`` (flat batch index) has its own time ``t[p]``, proposed step ``dt[p]``, error
    ratio and next output row ``j[p]``. The output is written in chunks of ``C`` rows (all ``T``
    without ``emit``): a plant steps while it has rows of the current chunk to write (``j[p] <
    cend``); a step past the chunk's end keeps its dense output (``pend``) for the rows of the next
    chunks. When no plant has rows left in the chunk, the chunk goes to ``emit``.

    The *work set* is the plants whose columns are in the stage buffer. In the batch-last layout, a
    field that can be cut to some of its plants (``select``; eager) evaluates only the plants still
    stepping: when an eighth of the work set waits, the work set is cut to the others; each chunk starts
    with every plant that has rows in it. Else (and below ``_COMPACT_MIN`` plants) the work set is
    the whole batch, and a plant that does not step is carried with a zero step.
    """

    def __init__(
        self, func, y0, ts, out, batch_last, emit, rtol, atol, compile, max_steps, max_nfe, deadline
    ):
        self.ts, self.T = ts, len(ts)
        self.out, self.emit, self.C = out, emit, out.shape[0]
        self.batch = tuple(y0.shape[:-1])
        self.B = B = math.prod(self.batch)
        self.D = D = y0.shape[-1]
        self.cols = _Columns(batch_last, D)
        self.rows = (out.movedim(-1, 1) if batch_last else out).reshape(self.C, -1)  # row i: y(t_i), flat
        # rows as (C, D, B) or (C, B, D): the dense output writes plants' columns of them
        self.rows3 = self.rows.view(self.C, D, B) if batch_last else self.rows.view(self.C, B, D)
        self.rtol, self.atol, self.max_steps, self.max_nfe, self.deadline = (
            rtol,
            atol,
            max_steps,
            max_nfe,
            deadline,
        )
        self.dtype, self.device = y0.dtype, y0.device
        self.nfe = self.attempts = 0
        self.plant_evals = 0  # plants evaluated, summed over the evaluations
        self.base, self.in_emit, self.last_chunk = 0, False, self.C
        self.fixed_time = bool(getattr(func, "time_invariant", False))
        self.func, self.batch_last = func, batch_last
        self.compact = batch_last and not compile and bool(getattr(func, "selectable", False))
        if compile:  # the field compiled (one graph per shape), the steps eager around it
            f, c_out = (func.batch_last if batch_last else func), compiled(_call_out, dynamic=False)
            self.whole = lambda tt, yy, out: c_out(f, tt, yy, out)
        elif batch_last:
            self.whole = func.batch_last
        elif getattr(func, "accepts_out", False):
            self.whole = func
        else:
            self.whole = lambda tt, yy, out: out.copy_(func(tt, yy))
        self.y0 = (y0.reshape(-1, D).t().contiguous() if batch_last else y0.reshape(-1, D).clone()).view(-1)
        # per plant, over the batch (numpy: the bookkeeping is per-plant scalars)
        self.t = np.full(B, float(ts[0]))
        self.dt = np.zeros(B)
        self.j = np.ones(B, dtype=np.int64)
        self.accepted = np.zeros(B, dtype=np.int64)
        self.rejected = np.zeros(B, dtype=np.int64)
        self.pend = None  # (D B, 5): the dense output of a step past the chunk's end, as coefficients
        self.pend_t = np.zeros((B, 3))  # its (t0, t1, h)
        self.pend_j1 = np.zeros(B, dtype=np.int64)  # its last row + 1
        self.master = None  # (2, D B): y0 and f0 of the plants outside the work set
        self.steps = None
        self.ids = None  # the work set's plants (numpy), None: every plant in batch order

    # -- the field on a set of plants ---------------------------------------------------------
    def times(self, v: np.ndarray, before: bool = False) -> Tensor:
        """Per-plant times as a tensor of the state's dtype (``before``: one ulp below each)."""
        tv = torch.from_numpy(np.ascontiguousarray(v)).to(dtype=self.dtype, device=self.device)
        if before:
            tv = torch.nextafter(tv, tv - 1)
        return tv if v.ndim == 0 else tv.view(self.tshape)

    def evaluator(self, ids):
        """``(call, shape, tshape)`` evaluating the plants ``ids`` (``None``: the whole batch)."""
        if ids is None:
            shape = (self.D, self.B) if self.batch_last else self.batch + (self.D,)
            return self.whole, shape, self.batch
        sub = self.func.select(torch.from_numpy(ids).to(self.device))
        return sub.batch_last, (self.D, len(ids)), (len(ids),)

    # -- budgets and the stream (as _Run's) ----------------------------------------------------
    def spend(self, k: int) -> None:
        t = float(self.t.min())
        if self.nfe + k > self.max_nfe:
            raise BudgetExceeded(
                f"dopri5: more than max_nfe={self.max_nfe:g} right-hand-side evaluations "
                f"needed (stopped at t = {t:g})",
                self.nfe,
                t,
            )
        if self.deadline != math.inf and time.perf_counter() > self.deadline:
            raise BudgetExceeded(f"dopri5: past the wall-clock deadline at t = {t:g}", self.nfe, t, "wall")

    def flush(self, upto: int) -> bool:
        k = upto - self.base
        self.last_chunk = k
        self.in_emit = True
        stop = bool(self.emit(self.base, self.out[:k]))
        self.in_emit = False
        self.base = upto
        return stop

    # -- the loop ------------------------------------------------------------------------------
    def solve(self, first_step: float | None) -> bool:
        """Run to the last output time (or until ``emit`` stops it); return whether it stopped early."""
        B = self.B
        self.rows[0] = self.y0
        call, shape, self.tshape = self.evaluator(None)
        f0 = torch.empty_like(self.y0)
        self.spend(1)
        call(self.times(self.t[:1].reshape(())), self.y0.view(shape), f0.view(shape))
        self.nfe, self.plant_evals = 1, B
        bad = ~torch.isfinite(f0)
        if bool(bad.any()):
            raise self.named(bad, "non-finite derivative at t = {t:g}")
        if first_step is None:
            self.spend(1)
            self.dt = self.initial_steps(call, shape, f0)
            self.nfe, self.plant_evals = 2, 2 * B
        else:
            self.dt = np.full(B, float(first_step))
        self.cend = min(self.C, self.T)
        self.steps = _PlantSteps(self.cols, B, self.y0, f0, call, shape, self.fixed_time)
        try:
            while True:
                act = self.j_w() < self.cend
                if not act.any():  # every plant has written its rows of this chunk
                    if self.next_chunk():
                        return self.base < self.T
                    if self.base >= self.T:
                        return False
                    continue
                if self.compact and len(act) >= _COMPACT_MIN and int((~act).sum()) >= _CUT_WAITING * len(act):
                    self.reform(act)  # an eighth of the work set waits: leave it out
                    act = self.j_w() < self.cend
                self.step(act)
        except Exception as exc:  # the rows every plant has solved still reach emit
            if not hasattr(exc, "nfe"):
                exc.nfe = self.nfe
            done = int(self.j.min())
            if self.emit is not None and not self.in_emit and done > self.base:
                self.flush(done)
            raise

    def j_w(self) -> np.ndarray:
        return self.j if self.ids is None else self.j[self.ids]

    def initial_steps(self, call, shape, f0: Tensor) -> np.ndarray:
        """torchdiffeq's ``_select_initial_step`` for each plant (one evaluation of the batch)."""
        cols, B, y0 = self.cols, self.B, self.y0
        scale = y0.abs() * self.rtol + self.atol
        d0 = cols.norms(cols.mat(y0 / scale, B)).cpu().numpy()
        d1 = cols.norms(cols.mat(f0 / scale, B)).cpu().numpy()
        with np.errstate(divide="ignore", invalid="ignore"):
            h0 = np.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
        if not (h0 > 0).all():  # |f0| / scale overflowed: no step is small enough
            p = int(np.nonzero(~(h0 > 0))[0][0])
            raise RuntimeError(
                f"dopri5: step size underflow at t = {self.t[p]:g}: the derivative is too large to step "
                f"(its scaled norm is {d1[p]:g}, plant {p})"
            )
        hv = cols.per_plant(torch.from_numpy(h0).to(dtype=y0.dtype, device=y0.device), B)
        y1 = torch.addcmul(cols.mat(y0, B), cols.mat(f0, B), hv)
        f1 = torch.empty_like(y0)
        t1 = self.t[:1].reshape(()) if self.fixed_time else self.t + h0
        call(self.times(t1), y1.view(shape), f1.view(shape))
        d2 = cols.norms(cols.mat((f1 - f0) / scale, B)).cpu().numpy() / h0
        with np.errstate(divide="ignore"):
            h1 = np.where(
                (d1 <= 1e-15) & (d2 <= 1e-15),
                np.maximum(1e-6, h0 * 1e-3),
                (0.01 / np.maximum(d1, d2)) ** (1.0 / _ORDER),
            )
        return np.minimum(100 * h0, h1)

    def step(self, act: np.ndarray) -> None:
        """One attempt of the work set: each plant that steps accepts or rejects its own step."""
        sl = slice(None) if self.ids is None else self.ids
        t0, dt = self.t[sl], self.dt[sl]
        if self.attempts >= self.max_steps:
            raise RuntimeError(f"dopri5: max_steps={self.max_steps} exceeded at t = {float(t0.min()):g}")
        h = np.where(act, dt, 0.0)
        under = act & ~(t0 + h > t0)
        if under.any():
            w = int(np.nonzero(under)[0][0])
            raise RuntimeError(
                f"dopri5: step size underflow (dt = {dt[w]:g}) at t = {t0[w]:g} (plant {self.plant(w)})"
            )
        self.spend(6)
        ratio = self.steps.attempt(t0, h, self.rtol, self.atol, self.times)
        self.nfe += 6
        self.attempts += 1
        self.plant_evals += 6 * len(act)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            bad = act & ~np.isfinite(ratio)
            if bad.any():
                raise self.non_finite(t0, h, bad)
            acc = act & (ratio <= 1.0)
            # torchdiffeq's controller, per plant (ratio 0: the largest factor)
            dfactor = np.where(ratio < 1.0, 1.0, _DFACTOR)
            factor = np.minimum(_IFACTOR, np.maximum(_SAFETY / ratio ** (1.0 / _ORDER), dfactor))
        self.dt[sl] = np.where(act, dt * factor, dt)
        self.rejected[sl] += act & ~acc
        if not acc.any():
            return
        self.accepted[sl] += acc
        t1 = t0 + h
        j0 = self.j_w()
        hi = np.where(acc, np.searchsorted(self.ts, t1, side="right"), j0)  # rows in (t0, t1]
        need = np.nonzero(hi > j0)[0]  # the work columns with output rows in this step
        if len(need):
            cols = (j0, hi, t0, t1, h)
            if 2 * len(need) < len(hi):  # a few plants: the coefficients of their columns alone
                C = self.steps.coefficients(torch.from_numpy(need).to(self.device))
                plants = self.plants_of(need)
                cols = tuple(v[need] for v in cols)
            else:
                C, plants = self.steps.coefficients(), self.ids
            lo_c, hi_c, t0_c, t1_c, h_c = cols
            over = np.nonzero(hi_c > self.cend)[0]
            if len(over):  # steps past the chunk's end: their dense output kept for the next chunks
                owners = over if plants is None else plants[over]
                self.keep(C, over, owners, t0_c[over], t1_c[over], h_c[over], hi_c[over])
            self.write(C, lo_c, hi_c, t0_c, t1_c, h_c, plants)
        self.steps.accept(acc, bool(acc.all()))
        self.t[sl] = np.where(acc, t1, t0)
        self.j[sl] = np.minimum(hi, self.cend)

    # -- the dense output ----------------------------------------------------------------------
    def keep(self, C: Tensor, over: np.ndarray, plants: np.ndarray, t0, t1, h, hi) -> None:
        """Keep the coefficients of the columns ``over`` of ``C`` (the plants ``plants``) for their rows
        past the chunk's end (their steps end at output row ``hi``)."""
        cols = self.cols
        if self.pend is None:
            self.pend = C.new_empty((5, self.D * self.B))
        kept = cols.take(C, torch.from_numpy(over).to(self.device))
        cols.mat(self.pend, self.B).index_copy_(cols.pdim + 1, torch.from_numpy(plants).to(self.device), kept)
        self.pend_t[plants] = np.stack([t0, t1, h], 1)
        self.pend_j1[plants] = hi

    def write(self, C: Tensor, lo: np.ndarray, hi: np.ndarray, t0, t1, h, plants) -> None:
        """The dense output of ``Wc`` columns (coefficients ``C`` ``(5, D, Wc)`` or ``(5, Wc, D)``,
        steps ``(t0, t1]`` of length ``h``) at their output rows ``lo .. hi - 1`` within the chunk;
        ``plants``: each column's plant (``None``: the batch in order).

        A row that many columns write is evaluated over every column and written with a mask; the
        (row, column) pairs of the other rows are evaluated together, over their columns gathered,
        and written row by row: no scatter of single entries (slow on CPUs)."""
        cols, dev = self.cols, self.device
        Wc = len(lo)
        counts = np.maximum(np.minimum(hi, self.cend) - lo, 0)
        if not counts.any():
            return
        col = np.repeat(np.arange(Wc), counts)  # the (row, column) pairs
        row = lo[col] + (np.arange(len(col)) - (np.cumsum(counts) - counts)[col])
        r0 = int(row.min())
        per_row = np.bincount(row - r0)
        dense = np.nonzero(20 * per_row >= Wc)[0] + r0  # rows written over every column (a pass each)
        plants_t = None if plants is None else torch.from_numpy(plants).to(dev)
        span = t1 - t0  # torchdiffeq's normalisation (t1 - t0 may differ from the step by an ulp)

        def rows_of(C: Tensor, x: np.ndarray, hh: np.ndarray) -> Tensor:
            """``C_0 + sum_q (h x^q) C_q`` over the columns of ``C`` (``x``, ``hh`` per column)."""
            X = np.cumprod(np.repeat(x[None], 4, axis=0), axis=0) * hh  # h [x, x^2, x^3, x^4], (4, k)
            Xt = torch.from_numpy(X).to(dtype=self.dtype, device=dev)
            k = len(x)
            vals = torch.addcmul(C[0], C[1], cols.per_plant(Xt[0], k))
            for q in range(1, 4):
                vals.addcmul_(C[q + 1], cols.per_plant(Xt[q], k))
            return vals

        for j in dense:
            m = (lo <= j) & (j < lo + counts)
            x = np.zeros(Wc)
            x[m] = (self.ts[j] - t0[m]) / span[m]
            vals = rows_of(C, x, h)
            dest = self.rows3[j - self.base]  # (D, B) or (B, D)
            if plants_t is None:
                torch.where(cols.per_plant(torch.from_numpy(m).to(dev), Wc), vals, dest, out=dest)
            else:
                sel = torch.from_numpy(np.nonzero(m)[0]).to(dev)
                dest.index_copy_(cols.pdim, plants_t[sel], cols.take(vals, sel))
        sparse = ~np.isin(row, dense)
        if not sparse.any():
            return
        order = np.argsort(row[sparse], kind="stable")
        row, col = row[sparse][order], col[sparse][order]
        per = max(1, _PAIR_ENTRIES // (5 * self.D))
        for a in range(0, len(row), per):  # in batches of pairs (bounded temporaries)
            r, c = row[a : a + per], col[a : a + per]
            k = len(c)
            ct = torch.from_numpy(c).to(dev)
            vals = rows_of(cols.take(C, ct), (self.ts[r] - t0[c]) / span[c], h[c])
            dest_plants = ct if plants_t is None else plants_t[ct]
            starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
            for s0, s1 in zip(starts, [*starts[1:], k]):  # each row's pairs: a range of the columns
                part = vals[:, s0:s1] if cols.batch_last else vals[s0:s1]
                self.rows3[int(r[s0]) - self.base].index_copy_(cols.pdim, dest_plants[s0:s1], part)

    def plants_of(self, w: np.ndarray) -> np.ndarray:
        return w if self.ids is None else self.ids[w]

    def plant(self, w: int) -> int:
        return int(w if self.ids is None else self.ids[w])

    def next_chunk(self) -> bool:
        """Hand the full chunk to ``emit`` and start the next: the pending rows first; ``True``: stop."""
        if self.emit is not None:
            if self.flush(self.cend):
                return True
        else:
            self.base = self.cend
        if self.base >= self.T:
            return False
        self.cend = min(self.base + self.C, self.T)
        waiting = self.pend_j1 > self.j  # plants with rows of a step past the old chunk
        if waiting.any():
            lo = np.where(waiting, self.j, 0)
            hi = np.where(waiting, self.pend_j1, 0)
            pt = self.pend_t
            self.write(self.cols.mat(self.pend, self.B), lo, hi, pt[:, 0], pt[:, 1], pt[:, 2], None)
            self.j = np.where(waiting, np.minimum(self.pend_j1, self.cend), self.j)
        if self.compact:
            self.reform(None)
        return False

    # -- the work set -------------------------------------------------------------------------
    def reform(self, act: np.ndarray | None) -> None:
        """The work set anew: the plants of the work set that still step (``act``), or every plant
        with rows of the current chunk (``None``)."""
        if act is None:
            new = np.nonzero(self.j < self.cend)[0]
        else:
            new = np.nonzero(act)[0] if self.ids is None else self.ids[act]
        if len(new) == 0 or (len(new) == self.B and self.ids is None):
            return  # nothing steps, or the work set is the whole batch already
        B, cols, st, dev = self.B, self.cols, self.steps, self.device
        if self.master is None:
            self.master = self.y0.new_empty((2, self.D * B))
        master = [cols.mat(v, B) for v in self.master.unbind(0)]
        for m, v in zip(master, (st.y, st.K[0])):  # the work set's y0, f0 into the master store
            if self.ids is None:
                m.copy_(cols.mat(v, B))
            else:
                m.index_copy_(cols.pdim, torch.from_numpy(self.ids).to(dev), cols.mat(v, st.W))
        self.ids = None if len(new) == B else new
        idx = torch.from_numpy(new).to(dev)
        y0, f0 = (cols.take(m, idx).reshape(-1) for m in master)
        call, shape, self.tshape = self.evaluator(self.ids)
        self.steps = _PlantSteps(cols, len(new), y0, f0, call, shape, self.fixed_time)

    # -- failures ------------------------------------------------------------------------------
    def non_finite(self, t0: np.ndarray, h: np.ndarray, bad: np.ndarray) -> NonFiniteStep:
        """The failure of a step whose error ratio is not finite, naming its first non-finite entry
        among the plants ``bad``."""
        w = int(np.nonzero(bad)[0][0])
        p = self.plant(w)
        for i, y_i, k_i in self.steps.stages(h):
            t_i = float(t0[w] + (_ALPHA[i - 1] * h[w] if i else 0.0))
            for what, v in (("state", y_i), ("derivative", k_i)):
                nonfinite = ~torch.isfinite(v[:, w] if self.cols.batch_last else v[w])
                if bool(nonfinite.any()):
                    return NonFiniteStep(
                        f"dopri5: non-finite {what} in the step of plant {p} from t = {t0[w]:g} "
                        f"(dt = {h[w]:g}), first at t = {t_i:g}",
                        t=t_i,
                        t_step=float(t0[w]),
                        what=what,
                        component=int(torch.nonzero(nonfinite)[0]),
                        batch_index=p,
                        nfe=self.nfe,
                    )
        return NonFiniteStep(
            f"dopri5: non-finite error estimate in the step of plant {p} from t = {t0[w]:g}",
            t=float(t0[w]),
            t_step=float(t0[w]),
            what="state",
            component=-1,
            batch_index=p,
            nfe=self.nfe,
        )

    def named(self, bad: Tensor, message: str) -> NonFiniteStep:
        """The first non-finite entry of a whole-batch row (``bad``, a mask) as a :class:`NonFiniteStep`."""
        flat = int(torch.nonzero(bad.reshape(-1))[0])
        if self.cols.batch_last:
            component, p = flat // self.B, flat % self.B
        else:
            component, p = flat % self.D, flat // self.D
        return NonFiniteStep(
            message.format(t=self.t[p]),
            t=float(self.t[p]),
            t_step=float(self.t[p]),
            what="derivative",
            component=component,
            batch_index=p,
            nfe=self.nfe,
        )

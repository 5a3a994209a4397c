r"""The two integrators behind :func:`~mann_torch.simulate`, as drivers of one interface.

A driver solves one interval between abrupt changes: ``driver.solve(field, y0, t, emit)`` integrates
``y' = field(t, y)`` from ``y0`` at ``t[0]`` and streams the solution at the output times ``t`` to
``emit(j, rows)`` -- ``rows`` ``(k, *batch, D)`` the states at ``t[j : j + k]``, in order, starting
with ``j = 0`` (``y0`` itself), valid only during the call; a true return value stops the solve.
It returns the right-hand-side evaluations it made. Every exception it raises carries them as
``nfe``, and a failure of the field is reported through :meth:`Driver.diagnose`.

* :class:`Torchdiffeq` -- ``torchdiffeq.odeint``, the integrator of record: each interval in
  segments of at most ``max_segment`` seconds (its adaptive solvers restart their step size there).
* :class:`Fast` -- this package's Dormand--Prince solver (:func:`~mann_torch.solve.dopri5.dopri5`),
  which takes torchdiffeq's dopri5 steps: each interval in one call, its output streamed in
  chunks (at most ``max_segment`` seconds and ``chunk_bytes`` of states each).

Both share a :class:`Budget`: the evaluations and the wall-clock time left to the whole solve.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from typing import Protocol

from torch import Tensor, nn
from torchdiffeq import odeint

from .._util import first_non_finite
from .dopri5 import BudgetExceeded, NonFiniteStep, dopri5, output_buffer, uses_batch_last
from .options import SolveOptions

__all__ = ["Budget", "Driver", "Torchdiffeq", "Fast"]

Emit = Callable[[int, Tensor], bool]


class Budget:
    """The right-hand-side evaluations and the wall-clock time left to a solve (``None``: no limit)."""

    def __init__(self, max_nfe: int | None, max_wall_s: float | None):
        self.max_nfe, self.max_wall_s = max_nfe, max_wall_s
        self.nfe = 0
        self.deadline = None if max_wall_s is None else time.perf_counter() + max_wall_s

    def left(self) -> int | None:
        return None if self.max_nfe is None else self.max_nfe - self.nfe


class Driver(Protocol):
    """The interface of the two drivers (module docstring)."""

    rows_per_segment: int | None

    def solve(self, field, y0: Tensor, t: Tensor, emit: Emit, budget: Budget) -> int:
        """Integrate ``field`` from ``y0`` over ``t``, handing the output rows to ``emit``; returns
        the evaluations made."""
        ...

    def diagnose(self, exc: Exception):
        """``(t, what, component, batch_index)`` of the first non-finite entry behind ``exc``, or ``None``."""
        return None


class _Counting(nn.Module):
    """Counts torchdiffeq's calls of the field, enforces the budget and keeps the first call's of the
    current segment and the last call's ``(t, y, f)`` (references, for a failure report); outside the
    model's math, which stays pure."""

    def __init__(self, field, budget: Budget):
        super().__init__()
        self.field, self.budget, self.calls = field, budget, 0
        self.limit = math.inf if budget.left() is None else budget.left()
        self.first = self.last = None

    def forward(self, t, y):
        if self.calls >= self.limit:
            raise BudgetExceeded(
                f"more than max_nfe right-hand-side evaluations (stopped at t = {float(t):g} s)",
                self.calls,
                float(t),
            )
        if self.budget.deadline is not None and time.perf_counter() > self.budget.deadline:
            raise BudgetExceeded(
                f"past the wall-clock budget (stopped at t = {float(t):g} s)", self.calls, float(t), "wall"
            )
        self.calls += 1
        f = self.field(t, y)
        self.last = (t, y, f)
        if self.first is None:
            self.first = self.last
        return f


class Torchdiffeq(Driver):
    """``torchdiffeq.odeint`` over segments of at most ``max_segment`` seconds that end at output times."""

    def __init__(self, options: SolveOptions):
        self.opts = options
        self.method, self.rtol, self.atol = options.method, options.rtol, options.atol
        self.odeint_options = options.torchdiffeq_options()
        self.rows_per_segment = None
        self.counter: _Counting | None = None

    def segments(self, t: Tensor) -> list[int]:
        """Indices of ``t`` that start and end the segments: at most ``max_segment`` apart."""
        bounds = [0]
        if self.opts.max_segment is not None:
            tv = t.tolist()
            for j in range(1, len(tv)):
                if tv[j] - tv[bounds[-1]] > self.opts.max_segment + 1e-12:
                    bounds.append(j - 1 if j - 1 > bounds[-1] else j)
        if bounds[-1] != len(t) - 1:
            bounds.append(len(t) - 1)
        return bounds

    def solve(self, field, y0: Tensor, t: Tensor, emit: Emit, budget: Budget) -> int:
        self.counter = counter = _Counting(field, budget)
        try:
            if emit(0, y0.unsqueeze(0)):
                return counter.calls
            y = y0
            bounds = self.segments(t)
            for a, b in itertools.pairwise(bounds):
                counter.first = None  # the segment's first evaluation: at its (finite) start
                Y = odeint(
                    counter,
                    y,
                    t[a : b + 1],
                    method=self.method,
                    rtol=self.rtol,
                    atol=self.atol,
                    options=dict(self.odeint_options),
                )
                if emit(a + 1, Y[1:]):
                    break
                y = Y[-1]
        except Exception as exc:
            exc.nfe = counter.calls
            raise
        return counter.calls

    def diagnose(self, exc: Exception):
        """The failing segment's first evaluation where it is not finite (a derivative that is nan at
        the segment's start: torchdiffeq's later evaluations are at a nan time), else its last."""
        if self.counter is None or self.counter.last is None:
            return None
        for t, y, f in (self.counter.first, self.counter.last):
            found = first_non_finite(float(t), [("derivative", f), ("state", y)])
            if found is not None:
                return found
        return None


class Fast(Driver):
    """:func:`~mann_torch.solve.dopri5.dopri5` over each interval, its rows streamed in chunks."""

    def __init__(self, options: SolveOptions):
        self.opts = options
        self.rows_per_segment = (
            None
            if options.max_segment is None
            else max(1, math.floor(options.max_segment / options.dt_out + 1e-9))
        )
        self.buffer: Tensor | None = None

    def solve(self, field, y0: Tensor, t: Tensor, emit: Emit, budget: Budget) -> int:
        C = min(self.opts.chunking.chunk_rows(y0, self.rows_per_segment), len(t))
        batch_last = uses_batch_last(field, y0.shape)
        if self.buffer is None or self.buffer.shape[0] < C or self.buffer.shape[1:] != y0.shape:
            self.buffer = output_buffer(C, y0, batch_last)
        sol = dopri5(
            field,
            y0,
            t,
            rtol=self.opts.rtol,
            atol=self.opts.atol,
            first_step=self.opts.first_step,
            compile=self.opts.compile,
            out=self.buffer[:C],
            max_nfe=budget.left(),
            deadline=budget.deadline,
            emit=emit,
            chunk=C,
            step_control=self.opts.step_control,
        )
        return sol.nfe

    def diagnose(self, exc: Exception):
        if isinstance(exc, NonFiniteStep) and exc.component >= 0:
            return (exc.t, exc.what, exc.component, exc.batch_index)
        return None

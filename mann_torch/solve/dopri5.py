r"""A Dormand--Prince 5(4) solver that takes torchdiffeq's ``dopri5`` steps with less overhead.

torchdiffeq stays the integrator of record (the default of :func:`mann_torch.simulate`);
this module is the ``solver="fast"`` path. It reproduces ``torchdiffeq.odeint(...,
method="dopri5")`` step for step:

* the same Butcher tableau (Dormand & Prince 1980) and 4th-order dense output (Shampine's
  midpoint, torchdiffeq's ``DPS_C_MID``) at the output times -- steps are not cut at output
  times, the solution is interpolated there;
* the same error norm: the RMS over *all* entries of the (batched) state of
  ``err / (atol + rtol max(|y_0|, |y_1|))``, so one step size serves the whole batch;
* the same controller: accept when the ratio ``r <= 1``; next step
  ``h min(10, max(0.9 r^{-1/5}, f))`` with ``f = 1`` after an accepted and ``f = 0.2`` after a
  rejected step; the same initial step (Hairer, Norsett & Wanner, Sec. II.4); the same stage
  times, the last two evaluated one ulp before the step's end.

Results agree with torchdiffeq's to rounding (the two sum the stages in different orders).
Big batches of a field that can evaluate the transposed state (``batch_last``, as
:class:`~mann_torch.stacked.StackedField` can) are solved on ``(D, B)`` columns, plants
innermost; the result has the usual shape either way.
Two implementations of the step share the tableau: an eager one on a preallocated stage
buffer (two kernels per stage besides the right-hand side; the last stage's combination and
the error estimate share one pass over the stages), and a functional one that
``torch.compile`` turns into one fused graph per step (``compile=True``; in the batch-last
layout the eager step calls the compiled field instead). Both run under
``torch.inference_mode``; the fast path is not differentiable (use torchdiffeq for gradients).
"""

from __future__ import annotations

import bisect
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["Solution", "dopri5", "DOPRI5_TABLEAU", "uses_batch_last", "output_buffer", "BudgetExceeded"]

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
    b = list(_BETA[5]) + [0.0]
    m = list(_MID)
    e0 = [1.0] + [0.0] * 6
    e6 = [0.0] * 6 + [1.0]
    comb = lambda *terms: [sum(c * v[j] for c, v in terms) for j in range(7)]  # noqa: E731
    return [
        e0,
        comb((1, e6), (-4, e0), (-5, b), (16, m)),
        comb((5, e0), (-3, e6), (14, b), (-32, m)),
        comb((2, e6), (-2, e0), (-8, b), (16, m)),
    ]


_Q = _dense_output_matrix()

#: The Dormand--Prince tableau as plain floats: ``alpha`` (6,), ``beta`` (6 rows), ``error`` (7,), ``mid`` (7,).
DOPRI5_TABLEAU = {"alpha": _ALPHA, "beta": _BETA, "error": _ERROR, "mid": _MID}

_SAFETY, _IFACTOR, _DFACTOR, _ORDER = 0.9, 10.0, 0.2, 5


def _next_step(dt: float, ratio: float) -> float:
    """torchdiffeq's ``_optimal_step_size`` for dopri5."""
    if ratio == 0.0:
        return dt * _IFACTOR
    dfactor = 1.0 if ratio < 1.0 else _DFACTOR
    return dt * min(_IFACTOR, max(_SAFETY / ratio ** (1.0 / _ORDER), dfactor))


class BudgetExceeded(RuntimeError):
    """More right-hand-side evaluations than allowed (``max_nfe``: a stiff or runaway solve).

    ``nfe``: the evaluations made before stopping (never more than the budget).
    """

    def __init__(self, message: str, nfe: int = 0):
        super().__init__(message)
        self.nfe = nfe


# --------------------------------------------------------------------------- result
@dataclass
class Solution:
    """The solution at the output times and the solver's counts.

    Attributes
    ----------
    y: ``(T, *batch, D)`` -- the state at the output times (``y[0] = y0``).
    nfe: right-hand-side evaluations (each one covers the whole batch).
    n_accepted, n_rejected: steps taken.
    peak: ``(T,)`` -- ``max |y[i]|`` over batch and state at each output time (NaN where ``y[i]``
        has a NaN), taken while the rows are in cache, so callers can check for divergence
        without another pass over ``y``; ``None`` with ``peaks=False``.
    next_step: the step size the controller proposed after the last step (a solve that
        continues from ``y[-1]`` may start with it as ``first_step``).
    stopped: ``True`` if ``emit`` asked the solve to stop (:func:`dopri5`).

    With ``emit``, ``y`` and ``peak`` are those of the last chunk handed to it (``y[-1]``: the
    state at the last output time reached), views of the chunk buffer.
    """

    y: Tensor
    nfe: int
    n_accepted: int
    n_rejected: int
    peak: Tensor | None
    next_step: float = math.nan
    stopped: bool = False


class _Tables:
    """The tableau as tensors of one dtype and device (cached)."""

    _cache: dict = {}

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


def _initial_step(func, t0: float, y0: Tensor, f0: Tensor, rtol: float, atol: float, time) -> float:
    """torchdiffeq's ``_select_initial_step`` (order 4 for dopri5); calls ``func`` once."""
    scale = y0.abs() * rtol + atol
    d0 = _rms(y0 / scale)
    d1 = _rms(f0 / scale)
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    f1 = func(time(t0 + h0), y0 + f0 * h0)
    d2 = _rms((f1 - f0) / scale) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1.0 / (_ORDER))
    return min(100 * h0, h1)


# ----------------------------------------------------------------------- the steps
def _step_eager(
    func,
    t0: float,
    dt: float,
    y0: Tensor,
    K: Tensor,
    Kt: list,
    rows: list,
    tab: _Tables,
    time,
    shape,
    dest: Tensor,
    writes_out: bool = False,
    fixed_time: bool = False,
) -> Tensor:
    """One step on the stage buffer ``K`` ``(7, n)``: ``rows[i] = K[i]``, ``Kt[i] = K[:i].t()``.

    ``K[0]`` holds ``f(t0, y0)`` on entry. Stage ``i`` is ``y_i = y0 + dt K[:i]^T beta_i``
    (one ``addmv``) and ``K[i] = f(t_i, y_i)``. The last stage's combination and the error
    estimate's first six terms share one pass over ``K[:6]`` (one ``mm`` into ``dest`` ``(2, n)``):
    on return ``dest[0] = y1 = y_6``, the 5th-order solution, ``dest[1] = sum_j e_j K[j]`` (the
    error estimate divided by ``dt``), and ``K[6] = f(t1, y1)`` (first same as last). ``rows`` are
    shaped as the state (``shape``; ``None``: flat already); with ``writes_out``, ``func`` writes
    each stage there itself (``func(t, y, out=...)``); with ``fixed_time`` (a time-invariant
    ``func``) every stage gets the time ``t0``. Returns ``dest[1]``.
    """
    t1 = t0 + dt
    t_fixed = time(t0) if fixed_time else None
    t_end = None  # the last two stages' time, one ulp before t1
    for i in range(1, 7):
        a = _ALPHA[i - 1]
        if t_fixed is not None:
            t_i = t_fixed
        elif a == 1.0:
            t_i = t_end = time(t1, before=True) if t_end is None else t_end
        else:
            t_i = time(t0 + a * dt)
        if i < 6:
            y_i = torch.addmv(y0, Kt[i], tab.beta[i - 1], alpha=dt)
        else:  # [b; e] K[:6] in one pass, then y_6 = y0 + dt b K
            torch.mm(tab.last, K[:6], out=dest)
            y_i = torch.add(y0, dest[0], alpha=dt, out=dest[0])
        y_s = y_i if shape is None else y_i.view(shape)
        if writes_out:
            func(t_i, y_s, out=rows[i])
        else:
            rows[i].copy_(func(t_i, y_s))
    return dest[1].add_(K[6], alpha=_ERROR[6])


def _error_ratio_eager(
    a0: Tensor, y1: Tensor, err: Tensor, dt: float, rtol: float, atol: float, tab: _Tables, a1: Tensor
) -> float:
    """The step's error ratio from ``err = sum_j e_j K_j`` (overwritten); ``|y1|`` into ``a1``
    (the next step's ``a0 = |y0|``)."""
    torch.abs(y1, out=a1)
    tol = torch.maximum(a0, a1)
    tol = torch.add(tab.scalar(atol), tol, alpha=rtol, out=tol)  # atol + rtol max(|y0|, |y1|), one kernel
    return abs(dt) * _rms(err.div_(tol))


def _step_functional(func, t0: Tensor, dt: Tensor, y0: Tensor, f0: Tensor, rtol: float, atol: float):
    """The same step without buffers, for ``torch.compile``: ``(y1, K (7, n), ratio (0-dim))``.

    ``t0`` and ``dt`` are 0-dim tensors, so one compiled graph serves every step.
    """
    t1 = t0 + dt
    ks = [f0]
    y_i = y0
    for i in range(1, 7):
        a = _ALPHA[i - 1]
        t_i = torch.nextafter(t1, t1 - 1.0) if a == 1.0 else t0 + dt * a
        incr = None
        for c, k in zip(_BETA[i - 1], ks):
            if c != 0.0:
                incr = k * c if incr is None else incr + k * c
        y_i = y0 + incr * dt
        ks.append(func(t_i, y_i))
    err = None
    for c, k in zip(_ERROR, ks):
        if c != 0.0:
            err = k * c if err is None else err + k * c
    tol = torch.maximum(y0.abs(), y_i.abs()) * rtol + atol
    ratio = (err * dt / tol).pow(2).mean().sqrt()
    return y_i, torch.stack(ks), ratio


def _call(func, t: Tensor, y: Tensor) -> Tensor:
    return func(t, y)


def _call_out(func, t: Tensor, y: Tensor, out: Tensor) -> Tensor:
    """``func(t, y)`` written into ``out`` (compiled with it: 387 us at B = 1024 on the benchmark
    machine, against 425 us for the compiled ``func`` and an eager copy)."""
    return out.copy_(func(t, y))


_COMPILED: dict = {}


def compiled(fn: Callable, dynamic: bool | None = None) -> Callable:
    r"""``torch.compile(fn)``, built once per process and function.

    The C++ wrapper keeps the per-call overhead to a few microseconds; inductor's on-disk
    cache makes a later process compile in seconds instead of tens of seconds. ``dynamic``:
    as ``torch.compile``'s (``False``: one graph per shape).
    """
    key = (fn, dynamic)
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn, dynamic=dynamic, options={"cpp_wrapper": True})
    return _COMPILED[key]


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
    out: Tensor | None = None,
    emit: Callable[[int, Tensor, Tensor], bool | None] | None = None,
    chunk: int = 16,
    peaks: bool = True,
) -> Solution:
    r"""Solve :math:`y' = f(t, y)` with Dormand--Prince 5(4) and return ``y`` at the times ``t``.

    Parameters
    ----------
    func:
        The right-hand side ``func(t, y) -> dy/dt``: ``t`` a 0-dim tensor of ``y``'s dtype,
        ``y`` and the result ``(*batch, D)``. It must be pure (it is called on rejected steps).
        If it also has a method ``batch_last(t, y_T, out=None)`` on ``(D, B)`` columns, batches
        of 32 and more are solved in that layout (:func:`uses_batch_last`). A ``func`` with
        ``accepts_out = True`` is called as ``func(t, y, out=stage_row)`` and writes the
        derivative there; one with ``time_invariant = True`` (its derivative does not depend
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
        solves): each step as one graph, or in the batch-last layout the field's ``batch_last``
        alone, around which the steps run eagerly (at B = 1024 on the benchmark machine the
        whole step's fused kernel took 632 us per evaluation, a call of the compiled field 387 us).
    max_steps:
        Steps (accepted and rejected) allowed before giving up.
    max_nfe:
        Right-hand-side evaluations allowed, the first ones included; a step that would
        exceed it is not started (:class:`BudgetExceeded`). ``None``: no limit.
    out:
        Optional buffer ``(T, *batch, D)`` for the result (reused across calls by
        :func:`~mann_torch.simulate`, so big batches do not page-fault fresh memory), laid
        out as :func:`output_buffer` ``(T, y0, uses_batch_last(func, y0.shape))`` makes it.
        With ``emit``: ``(min(chunk, T), *batch, D)``, laid out the same way.
    emit:
        Stream the output instead of keeping it: the rows go into a buffer of ``chunk``
        output times, and each time it is full (and at the end) the solver calls
        ``emit(j, rows, peak)`` -- ``rows`` ``(k, *batch, D)`` the states at ``t[j : j + k]``,
        ``peak`` ``(k,)`` their peaks, both valid only during the call (the buffer is reused).
        A true return value stops the solve (``Solution.stopped``). The steps are those of
        a solve that keeps every row: memory is bounded by ``chunk`` rows, not by ``T``.
    chunk:
        Output times per chunk with ``emit`` (at least 1).
    peaks:
        Take ``Solution.peak`` (two passes over every output row); ``False``: ``peak`` is
        ``None`` (and ``emit`` gets ``None``), for a caller that checks the rows another way.

    Returns
    -------
    Solution
        ``y`` ``(T, *batch, D)`` and the evaluation and step counts.

    Raises
    ------
    ValueError
        If ``t`` is not increasing, ``y0`` requires grad or ``out`` has the wrong shape, dtype,
        device or layout.
    RuntimeError
        If the error ratio becomes non-finite, the step size underflows or ``max_steps`` is exceeded
        (an exception raised during the solve carries the evaluations made so far as ``nfe``).
    BudgetExceeded
        If ``max_nfe`` evaluations would be exceeded (its ``nfe``: the evaluations made).
    """
    if torch.is_grad_enabled() and y0.requires_grad:
        raise ValueError("dopri5: the fast solver is not differentiable; y0 requires grad (use torchdiffeq)")
    ts = np.asarray(t.detach().reshape(-1).cpu().numpy(), dtype=np.float64)
    if ts.size < 1 or np.any(np.diff(ts) <= 0):
        raise ValueError(f"dopri5: expected strictly increasing output times, got {ts[:5]}...")
    if emit is not None and not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ValueError(f"dopri5: chunk must be an int >= 1, got {chunk!r}")
    C = len(ts) if emit is None else min(chunk, len(ts))  # output rows held at once
    want = (C,) + tuple(y0.shape)
    batch_last = uses_batch_last(func, y0.shape)
    layout = "batch-last (see output_buffer)" if batch_last else "contiguous"
    if out is None:
        out = output_buffer(C, y0, batch_last)
    elif (
        tuple(out.shape) != want
        or out.dtype != y0.dtype
        or out.device != y0.device
        or not (out.movedim(-1, 1) if batch_last else out).is_contiguous()
    ):
        raise ValueError(
            f"dopri5: out must be a {layout} {y0.dtype} tensor of shape {want} on {y0.device}, "
            f"got {out.dtype} {tuple(out.shape)} on {out.device}"
        )
    rows = (out.movedim(-1, 1) if batch_last else out).reshape(
        C, -1
    )  # a view: row i is y(t_i) in the solver's layout
    peak = y0.new_empty(C) if peaks else None
    sink = None
    if emit is not None:
        last = [C]

        def sink(j: int, k: int) -> bool:
            last[0] = k
            return bool(emit(j, out[:k], None if peak is None else peak[:k]))

    with torch.inference_mode():
        sol = _solve(
            func,
            y0,
            ts,
            float(rtol),
            float(atol),
            first_step,
            bool(compile),
            int(max_steps),
            rows,
            peak,
            batch_last,
            math.inf if max_nfe is None else int(max_nfe),
            sink,
        )
    nfe, n_acc, n_rej, next_step, stopped = sol
    if emit is not None:
        out, peak = out[: last[0]], None if peak is None else peak[: last[0]]
    return Solution(out, nfe, n_acc, n_rej, peak, next_step, stopped)


def uses_batch_last(func, shape) -> bool:
    """Whether :func:`dopri5` solves ``func`` on states of ``shape`` in the batch-last layout.

    It does for batches of at least ``_BATCH_LAST_MIN`` elements when ``func`` has a
    ``batch_last(t, y_T, out=None)`` method evaluating ``(D, B)`` columns (as
    :class:`~mann_torch.stacked.StackedField` does): every kernel then runs over long rows
    of plants.
    """
    shape = tuple(shape)
    return (
        len(shape) >= 2
        and math.prod(shape[:-1]) >= _BATCH_LAST_MIN
        and callable(getattr(func, "batch_last", None))
    )


def output_buffer(T: int, y0: Tensor, batch_last: bool) -> Tensor:
    """An uninitialised ``(T, *batch, D)`` result for :func:`dopri5`'s ``out``.

    In the batch-last layout its memory is ``(T, D, *batch)`` (a permuted view), so the
    solver writes each output row contiguously; the values are the same either way.
    """
    if not batch_last:
        return y0.new_empty((T,) + tuple(y0.shape))
    return y0.new_empty((T, y0.shape[-1]) + tuple(y0.shape[:-1])).movedim(1, -1)


_ROWWISE_PEAKS = 4096  # state entries from which the output peaks are taken step by step
_BATCH_LAST_MIN = 32  # batch size from which a field with a batch_last method is solved in that layout (the crossover measured on the 2-core benchmark machine)


def _peaks(rows: Tensor, into: Tensor | None = None) -> Tensor:
    """``max |rows[i]|`` per row ``(T,)`` (NaN-propagating) without an ``abs`` temporary, into ``into`` if given."""
    return torch.maximum(rows.amax(1), rows.amin(1).neg_(), out=into)


def _solve(
    func,
    y0: Tensor,
    ts: np.ndarray,
    rtol: float,
    atol: float,
    first_step,
    compile: bool,
    max_steps: int,
    out: Tensor,
    peak: Tensor,
    batch_last: bool,
    max_nfe: float,
    sink=None,
):
    """Fill ``out`` ``(C, n)`` (rows in the solver's layout) and ``peak`` ``(C,)``; return
    ``(nfe, accepted, rejected, next_step, stopped)``.

    Without ``sink``, ``C = T``: row ``i`` is output time ``i``. With it, ``out`` holds ``C``
    consecutive output times at a time, from ``base``; when it is full (and at the end)
    ``sink(base, k)`` is called with the ``k`` rows filled, and a true result stops the solve.
    """

    def spend(k: int, t_at: float) -> None:
        """Raise :class:`BudgetExceeded` unless ``k`` more evaluations fit in ``max_nfe``."""
        if nfe + k > max_nfe:
            raise BudgetExceeded(
                f"dopri5: more than max_nfe={max_nfe:g} right-hand-side evaluations needed "
                f"(stopped at t = {t_at:g})",
                nfe,
            )

    dtype, device, shape = y0.dtype, y0.device, y0.shape
    n, T = y0.numel(), len(ts)
    t_list = ts.tolist()
    tab = _Tables.get(dtype, device)
    Q = np.asarray(_Q)

    def time(v: float, before: bool = False) -> Tensor:
        """``v`` as a 0-dim tensor of the state's dtype (``before``: one ulp below, as torchdiffeq's PREV)."""
        if before and dtype == torch.float64:
            v = math.nextafter(v, -math.inf)
        tv = torch.scalar_tensor(v, dtype=dtype, device=device)
        return torch.nextafter(tv, tv - 1) if before and dtype != torch.float64 else tv

    # big batches: the state as (D, B) columns, plants innermost (uses_batch_last)
    D = shape[-1] if len(shape) else 1
    # compiled: one graph per step, or in the batch-last layout eager steps around a compiled right-hand side
    whole_step = compile and not batch_last
    # the field writes each stage into the stage buffer itself (func(t, y, out=...))
    writes_out = batch_last or (not compile and getattr(func, "accepts_out", False))
    # a field whose derivative does not depend on t gets one time tensor for all stages
    fixed_time = bool(getattr(func, "time_invariant", False))
    if batch_last:
        func, shape = func.batch_last, (D, n // D)
        if compile:  # the compiled field writes each stage into its row of the stage buffer
            f_T, c_out = func, compiled(_call_out, dynamic=False)
            func = lambda tt, yy, out=None: c_out(f_T, tt, yy, torch.empty_like(yy) if out is None else out)  # noqa: E731
        y = y0.reshape(-1, D).t().contiguous().view(-1)
    else:
        y = y0.reshape(-1).clone()
    out[0] = y
    C = out.shape[0]
    base = 0  # the output time of row 0 of out

    in_sink = False
    guarded = False  # the compiled whole step runs with skip_guard_eval_unsafe (below)

    def flush(upto: int) -> bool:
        """Hand rows ``base .. upto - 1`` to the sink; ``True``: stop."""
        nonlocal base, in_sink
        k = upto - base
        if peak is not None and not rowwise:
            _peaks(out[:k], peak[:k])
        in_sink = True
        if guarded:  # compiled code in the sink (a caller's emit) keeps its guards
            with torch.compiler.set_stance(skip_guard_eval_unsafe=False):
                stop = sink(base, k)
        else:
            stop = sink(base, k)
        in_sink = False
        base = upto
        return stop

    if whole_step:
        step, crhs = compiled(_step_functional), compiled(_call)
        rhs = lambda tt, yy: crhs(func, tt, yy.view(shape)).reshape(-1)  # noqa: E731
    else:
        rhs = lambda tt, yy: func(tt, yy.view(shape)).reshape(-1)  # noqa: E731
    # peaks row by row while the rows are in cache (big states), or in one pass at the end (small ones)
    rowwise = peak is not None and n >= _ROWWISE_PEAKS
    if peak is not None:
        _peaks(out[:1], peak[:1])
    t0 = float(ts[0])
    nfe = 0
    spend(1, t0)
    f0 = rhs(time(t0), y)
    nfe = 1
    if first_step is None:
        spend(1, t0)
        dt = _initial_step(rhs, t0, y, f0, rtol, atol, time)
        nfe += 1
    else:
        dt = float(first_step)
    if sink is not None and C == 1 and flush(1):  # a one-row chunk is full with y0
        return nfe, 0, 0, dt, T > 1
    if T == 1:
        if sink is not None and base == 0:
            flush(1)
        return nfe, 0, 0, dt, False
    if not whole_step:
        # one buffer: the stages K (rows 0-6), then two [y | err] pairs (rows 7-8, 9-10); a step reads y0
        # from one pair and writes [y1 | err] into the other (swapped on acceptance), so row 7 holds
        # y0 or y1 and the output rows are one product with rows 0-7
        G = y0.new_empty((11, n))
        K, KY = G[:7], G[:8]
        Kt = [None] + [K[:i].t() for i in range(1, 6)]
        stage_shape = None if tuple(shape) == (n,) else shape
        rows = [r.view(shape) for r in K.unbind(0)]
        K[0].copy_(f0)
        pairs = [G[7:9], G[9:11]]
        Q8 = np.concatenate(
            [np.asarray(_Q), np.zeros((4, 1))], axis=1
        )  # the dense output's Q, and a column for row 7
        b_row = np.array(list(_BETA[5]) + [0.0, 0.0])  # y1 = y0 + dt b K
        y = pairs[0][0].copy_(y)
        cur = 0
        a0, a1 = y.abs(), y0.new_empty(n)

    j, accepted, rejected = 1, 0, 0
    f0_from_step = False
    with contextlib.ExitStack() as stack:
        try:
            while j < T:
                if accepted + rejected >= max_steps:
                    raise RuntimeError(f"dopri5: max_steps={max_steps} exceeded at t = {t0:g}")
                if not (t0 + dt > t0):
                    raise RuntimeError(f"dopri5: step size underflow (dt = {dt:g}) at t = {t0:g}")
                spend(6, t0)
                if whole_step:
                    y1, K, ratio_t = step(func, time(t0), time(dt), y.view(shape), f0.view(shape), rtol, atol)
                    y1, K = y1.view(-1), K.view(7, -1)
                    ratio = float(ratio_t)
                    if f0_from_step and not guarded:
                        # The calls so far ran the compiled graph's full guards, with f0 both from the
                        # right-hand side and from the last step's K (their strides may differ); the
                        # rest of this loop calls it with the same function, shapes, strides, dtypes and
                        # tolerances, so only the guards that tell cache entries apart are needed.
                        stack.enter_context(torch.compiler.set_stance(skip_guard_eval_unsafe=True))
                        guarded = True
                else:
                    dest = pairs[1 - cur]
                    err = _step_eager(
                        func, t0, dt, y, K, Kt, rows, tab, time, stage_shape, dest, writes_out, fixed_time
                    )
                    y1 = dest[0]
                    ratio = _error_ratio_eager(a0, y1, err, dt, rtol, atol, tab, a1)
                nfe += 6
                if math.isnan(ratio):
                    raise RuntimeError(
                        f"dopri5: non-finite error estimate in the step from t = {t0:g} (dt = {dt:g})"
                    )
                t1 = t0 + dt
                if ratio <= 1.0:
                    accepted += 1
                    j1 = bisect.bisect_right(t_list, t1, j, T)  # the output times in (t0, t1]
                    if j1 > j:
                        h = t1 - t0  # torchdiffeq's normalisation (t1 - t0 may differ from dt by an ulp)
                        X = [
                            (x, x * x, x * x * x, x * x * x * x)
                            for x in ((tv - t0) / h for tv in t_list[j:j1])
                        ]
                        if whole_step:
                            P = torch.from_numpy(np.array(X) @ Q).to(dtype=dtype, device=device)
                        else:  # y(t) = y0 + dt P K = y1 + dt (P - b) K: [dt (P or P - b) | 1] against [K; y0 or y1]
                            P = np.array(X) @ Q8
                            P *= dt
                            if cur:
                                P -= dt * b_row
                            P[:, 7] = 1.0
                            P = torch.from_numpy(P).to(dtype=dtype, device=device)
                        done = 0
                        while j < j1:  # in pieces that fit the rows left in out
                            pos = j - base
                            take = min(j1 - j, C - pos)
                            if whole_step:
                                torch.addmm(y, P[done : done + take], K, alpha=dt, out=out[pos : pos + take])
                            else:
                                torch.mm(P[done : done + take], KY, out=out[pos : pos + take])
                            if rowwise:
                                _peaks(out[pos : pos + take], peak[pos : pos + take])
                            j, done = j + take, done + take
                            if sink is not None and j - base == C and flush(j):
                                return nfe, accepted, rejected, _next_step(dt, ratio), j < T
                    y = y1
                    if whole_step:
                        f0, f0_from_step = K[6], True
                    else:
                        K[0].copy_(K[6])
                        a0, a1 = a1, a0
                        cur = 1 - cur
                    t0 = t1
                else:
                    rejected += 1
                dt = _next_step(dt, ratio)
        except (
            Exception
        ) as exc:  # the rows solved so far still reach the sink; the evaluations made go with the error
            if not hasattr(exc, "nfe"):
                exc.nfe = nfe
            if sink is not None and not in_sink and j > base:
                flush(j)
            raise
    if sink is None:
        if peak is not None and not rowwise:
            _peaks(out, peak)
    elif j > base:
        flush(j)
    return nfe, accepted, rejected, dt, False

r"""``simulate``: integrate a :class:`ClosedLoop` with torchdiffeq and record a :class:`Trajectory`.

torchdiffeq is the integrator of record and the default; ``solver="fast"`` takes the same
dopri5 steps with :func:`mann_torch.solvers.dopri5` (optionally compiled).

The horizon is split at every abrupt-change time; each interval is integrated by its own
solver call (``odeint``, or ``dopri5`` for ``solver="fast"``) with that interval's ``f`` map, so an adaptive solver never steps across a
change unaware. torchdiffeq's intervals are further cut into segments of at most
``max_segment`` seconds at output times (for progress reports and to keep what was solved
when a segment fails); the fast solver solves each interval in one call and streams its
output rows in chunks (at most ``max_segment`` seconds of them), each checked for divergence
as it comes, so it needs no restarts and holds only a chunk of states at a time (at most
``_CHUNK_BYTES``). Chunks of fewer than ``_RECORD_POINTS`` plant-times (small batches) are
staged, up to that many and at most ``_STAGE_BYTES``, and recorded together: the recorder's
cost per call hardly grows with its rows (one plant's 30 s run records in 10 against 32 ms).
Recorded signals are recomputed from the solution at the output times; nothing is logged
inside the right-hand side.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from .._util import check_int, reject_unknown
from ..closed_loop import ClosedLoop, IntervalField
from ..errors import ConfigError, SimulationError
from ..layer import MemoryAugmentedLayer
from .dopri5 import BudgetExceeded, _peaks, dopri5, output_buffer, uses_batch_last
from .stacked import StackedField, record_signals, stackable
from .trajectory import RECORD_LEVELS, Trajectory

__all__ = ["simulate", "output_times", "ADAPTIVE_METHODS", "FIXED_METHODS", "SOLVERS"]

SOLVERS = ("torchdiffeq", "fast")
RHS_CHOICES = ("auto", "reference", "stacked")
ADAPTIVE_METHODS = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")
FIXED_METHODS = ("euler", "midpoint", "heun3", "rk4", "explicit_adams", "implicit_adams")


class _CountingField(nn.Module):
    """Counts right-hand-side calls for the solver statistics and enforces the evaluation budget
    (outside the model's math, which stays pure)."""

    def __init__(self, field: nn.Module, budget: int | None = None):
        super().__init__()
        self.field = field
        self.calls = 0
        self.budget = budget

    def forward(self, t, y):
        if self.budget is not None and self.calls >= self.budget:
            raise BudgetExceeded(
                f"more than max_nfe right-hand-side evaluations (stopped at t = {float(t):g} s)", self.calls
            )
        self.calls += 1
        return self.field(t, y)


def output_times(
    t_start: float, t_end: float, dt_out: float, change_times, *, dtype=torch.float64, device=None
) -> Tensor:
    """A uniform grid of spacing ``dt_out`` on ``[t_start, t_end]`` with every change time and ``t_end`` added."""
    n = int(math.floor((t_end - t_start) / dt_out + 1e-9))
    grid = [t_start + i * dt_out for i in range(n + 1)]
    pts = sorted(set([round(g, 12) for g in grid] + [float(c) for c in change_times] + [float(t_end)]))
    return torch.tensor(pts, dtype=dtype, device=device)


# (time, batch element) pairs evaluated at once when recording (bounded temporaries; for the
# batch-last recorder the fastest of 2048..16384 at B = 1024 and 4096, 1 and 2 threads)
_RECORD_POINTS = 8192
# bytes of output rows the fast solver holds at once (its chunk buffer; the recorder reads them while they are in cache)
_CHUNK_BYTES = 64 * 2**20
# bytes of checked rows staged for the recorder when chunks are small (fewer than _RECORD_POINTS plant-times)
_STAGE_BYTES = 32 * 2**20


def _plants(y: Tensor) -> int:
    """Batch elements in a state (or a row of states) ``(*batch, D)``."""
    return max(1, y.numel() // max(y.shape[-1], 1))


def _record_rows(y: Tensor) -> int:
    """Output times the recorder evaluates at once for states like ``y``: ``_RECORD_POINTS`` plant-times."""
    return max(1, _RECORD_POINTS // _plants(y))


def _chunk_rows(y: Tensor, rows_per_segment: int | None) -> int:
    """Output rows per chunk of the fast solver's stream for states like ``y`` ``(*batch, D)``: at
    most ``_CHUNK_BYTES`` and ``rows_per_segment``, a multiple of the recorder's chunk where larger."""
    cap = max(1, _CHUNK_BYTES // max(1, y.numel() * y.element_size()))
    if rows_per_segment is not None:
        cap = min(cap, rows_per_segment)
    step = _record_rows(y)
    return cap if cap <= step else cap // step * step


def _stage_rows(y: Tensor, C: int, T: int) -> int:
    """Rows of checked chunks (``C`` rows each, ``T`` in the interval) staged for the recorder:
    one recorder chunk (:func:`_record_rows`), at most ``_STAGE_BYTES``; 0 where that would not
    merge two chunks (big batches, whose chunks already fill the recorder)."""
    S = min(T, _record_rows(y), max(1, _STAGE_BYTES // max(1, y.numel() * y.element_size())))
    return S if S >= 2 * C else 0


def _record(
    loop: ClosedLoop,
    t: Tensor,
    Y: Tensor,
    scale,
    offset,
    record: str,
    store: _SignalStore,
    fields: dict | None = None,
    compile: bool = False,
) -> None:
    """Signals at output times ``t`` ``(T,)`` from states ``Y`` ``(T, *batch, D)``, appended to ``store``.

    Evaluated in chunks of output times (bounded temporaries for big batches); each chunk is
    copied into the store's arrays, so nothing keeps ``Y`` alive. With ``fields`` (a cache), the
    controller's signals come from :func:`~mann_torch.stacked.record_signals` in the batch-last
    layout, else from :meth:`ClosedLoop.evaluate`. ``compile``: the chunks of full length from one
    compiled graph (one shape; a shorter last chunk is evaluated eagerly, not compiled again).
    """
    step = _record_rows(Y[0])
    for i in range(0, len(t), step):
        full = i + step <= len(t)
        out = _record_chunk(
            loop, t[i : i + step], Y[i : i + step], scale, offset, record, fields, compile and full
        )
        if record == "full":
            out["state"] = Y[i : i + step]
        store.add(out)


def _record_chunk(
    loop: ClosedLoop,
    t: Tensor,
    Y: Tensor,
    scale,
    offset,
    record: str,
    fields: dict | None,
    compile: bool = False,
) -> dict:
    per_step = record != "minimal"  # q, M_r, z per step
    if fields is None:
        c = loop.evaluate(
            t.view((-1,) + (1,) * (Y.dim() - 2)), Y, scale, offset, with_derivatives=False
        ).control
        out = {"x_d": c.x_d, "e": c.e, "u": c.u, "K": c.K, "h_hat": c.h_hat}
        for name in ("q", "M_r", "z"):
            out[name] = [None if ev is None or not per_step else getattr(ev, name) for ev in c.steps]
    else:
        out = record_signals(loop, scale, offset, t, Y, fields, per_step, compile)
    out.update(_state_signals(loop, Y, record, torch.zeros_like(out["u"]), norms="W_hat_norm" not in out))
    return out


def _state_signals(loop: ClosedLoop, Y: Tensor, record: str, zeros: Tensor, norms: bool = True) -> dict:
    """What is recorded straight from the states ``Y`` ``(T, *batch, D)``: ``x``, the weight and
    memory norms (unless ``norms`` is false: the recorder had them), and (by ``record`` level)
    the weights and memories (:func:`_record` adds the state itself for ``record="full"``)."""
    ctrl = loop.controller
    x = Y[..., : loop.n]
    out = {"x": x}  # views of Y: the store copies them
    Wn, Vn, Mn = [], [], []
    lists = {k: [] for k in ("W_hat", "V_hat", "mu")}
    for k, st in enumerate(ctrl.steps, start=1):
        if not isinstance(st, MemoryAugmentedLayer):
            Wn.append(zeros), Vn.append(zeros), Mn.append(zeros)
            for v in lists.values():
                v.append(None)
            continue
        W, V, M = ctrl.unflatten(Y, k)
        if norms:
            Wn.append(torch.linalg.vector_norm(W, dim=-1))
            Vn.append(torch.linalg.vector_norm(V, dim=(-2, -1)))
            Mn.append(zeros if M is None else torch.linalg.vector_norm(M, dim=(-2, -1)))
        lists["W_hat"].append(W if record != "minimal" else None)
        lists["V_hat"].append(V if record == "full" else None)
        lists["mu"].append(M if record == "full" else None)
    if norms:
        out.update(
            W_hat_norm=torch.stack(Wn, -1), V_hat_norm=torch.stack(Vn, -1), mu_norm=torch.stack(Mn, -1)
        )
    out.update(lists)
    return out


class _SignalStore:
    """The recorded signals of a solve, in arrays of their final length ``T``.

    The arrays are allocated when the first chunk arrives (its shapes and dtypes) and
    filled chunk by chunk, so the trajectory's memory is allocated once and never
    concatenated (each concatenation touched fresh pages: 0.85 s of a 17 s solve at
    B = 4096 on the benchmark machine). :meth:`signals` returns views of the rows filled.
    """

    def __init__(self, T: int):
        self.T, self.n = T, 0
        self.arrays: dict | None = None

    def _empty(self, v: Tensor) -> Tensor:
        return v.new_empty((self.T,) + tuple(v.shape[1:]))

    def add(self, chunk: dict) -> None:
        """Append ``chunk`` (signal name -> ``(k, ...)`` tensor or per-step list of them or ``None``)."""
        k = len(chunk["u"])
        if self.n + k > self.T:
            raise AssertionError(f"_SignalStore: {self.n + k} rows recorded, {self.T} expected")
        if self.arrays is None:
            self.arrays = {
                name: [None if p is None else self._empty(p) for p in v]
                if isinstance(v, list)
                else self._empty(v)
                for name, v in chunk.items()
            }
        rows = slice(self.n, self.n + k)
        for name, v in chunk.items():
            dest = self.arrays[name]
            if isinstance(v, list):
                for d, p in zip(dest, v):
                    if p is not None:
                        d[rows].copy_(p)
            else:
                dest[rows].copy_(v)
        self.n += k

    def truncate(self, n: int) -> None:
        """Forget the rows from ``n`` on (they are overwritten by the next :meth:`add`)."""
        self.n = min(self.n, n)

    def bound(self, n0: int) -> Tensor:
        """``(rows,)``: for the rows from ``n0`` on, the largest of ``|x|`` and the weight and memory
        norms over batch and steps -- a bound on every state entry (NaN where one is NaN)."""
        rows = slice(n0, self.n)
        parts = [self.arrays["x"][rows].abs()] + [
            self.arrays[k][rows] for k in ("W_hat_norm", "V_hat_norm", "mu_norm")
        ]
        return torch.stack([p.reshape(p.shape[0], -1).amax(1) for p in parts]).amax(0)

    def signals(self) -> dict:
        """The signals recorded so far: views ``[:n]`` of the arrays."""
        keep = slice(0, self.n)
        return {
            name: [None if d is None else d[keep] for d in v] if isinstance(v, list) else v[keep]
            for name, v in (self.arrays or {}).items()
        }


def _assemble(store: _SignalStore, times: list[Tensor], **meta) -> Trajectory:
    return Trajectory(t=torch.cat(times), **store.signals(), **meta)


def _first_bad(Y: Tensor, max_abs: float):
    """Index of the first output time with a bad state, the flat component and the batch index, or None."""
    rows = (
        Y.movedim(-1, 1) if Y.dim() > 2 and Y.movedim(-1, 1).is_contiguous() else Y
    )  # batch-last rows: a view
    peak = _peaks(rows.reshape(Y.shape[0], -1))  # NaN propagates, so "not <=" catches it
    per_time = ~(peak <= max_abs)
    if not per_time.any():
        return None
    i = int(torch.nonzero(per_time)[0])
    Yi = Y[i]
    b = (~torch.isfinite(Yi) | (Yi.abs() > max_abs)).reshape(-1, Y.shape[-1])
    elem = int(torch.nonzero(b.any(-1))[0])
    comp = int(torch.nonzero(b[elem])[0])
    batch_index = (
        tuple(int(v) for v in torch.unravel_index(torch.tensor(elem), Y.shape[1:-1])) if Y.dim() > 2 else ()
    )
    value = float(Y[i].reshape(-1, Y.shape[-1])[elem, comp])
    return i, comp, batch_index, value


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
    rhs: str = "auto",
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
        Longest stretch (s) of output between progress reports; ``None``: one per interval
        between changes. torchdiffeq solves each stretch in its own call (its adaptive
        solvers restart their step size there); the fast solver solves each interval in one
        call and checks its output rows for divergence (and reports progress) in chunks of at
        most this length (and at most ``_CHUNK_BYTES`` of states), so its steps do not depend on
        it, and a diverging solve stops within about this much output of the first bad row.
    record:
        ``"minimal"``, ``"default"`` or ``"full"`` (see :class:`Trajectory`).
    max_abs_state:
        A state entry above this magnitude counts as diverged.
    progress:
        Called as ``progress(t_reached, t_end)`` after each segment (torchdiffeq) or chunk (fast solver).
    max_nfe:
        Budget of right-hand-side evaluations for the whole solve (a 30 s paper scenario needs
        ~5,000); past it the solve stops with a :class:`SimulationError` instead of crawling
        through a stiff or runaway transient. ``None``: no limit.
    solver:
        ``"torchdiffeq"`` (default, the integrator of record) or ``"fast"``: this package's
        Dormand--Prince solver (:func:`mann_torch.solvers.dopri5`), which takes torchdiffeq's
        dopri5 steps with less overhead (``method="dopri5"`` only; not differentiable).
    compile:
        With ``solver="fast"``: compile with ``torch.compile``. From 32 plants with the stacked
        field (the batch-last layout; ``rhs="auto"`` takes it) the field is compiled and the
        steps run eagerly around it, and the recorder is compiled for its chunks of full length
        (8192 plant-times: with outputs every 0.01 s and 1 s chunks, from about 82 plants; shorter
        chunks are recorded eagerly). Otherwise (fewer plants, or ``rhs="reference"``) each step
        is one compiled graph. Each shape compiles once (seconds; cached on disk and per process);
        it pays for long or batched solves.
    rhs:
        Which implementation of the right-hand side the solver calls: ``"reference"``
        (:meth:`ClosedLoop.state_dot`, step by step as in the paper), ``"stacked"``
        (:class:`~mann_torch.stacked.StackedField`: the same equations with the steps'
        networks evaluated together, about half the kernels) or ``"auto"`` (default):
        stacked for the fast solver where the controller allows it (no ``known_h`` step),
        except compiled below 32 plants; else the reference. Both agree to rounding (tested).

    Returns
    -------
    Trajectory

    Raises
    ------
    ConfigError
        For an unknown keyword or a bad option.
    SimulationError
        When the state becomes non-finite or exceeds ``max_abs_state`` (naming the first bad
        output time and component), or the solver fails; ``.trajectory`` holds what was solved.
    """
    reject_unknown(kwargs, "simulate")
    if not isinstance(loop, ClosedLoop):
        raise ConfigError(f"loop: expected a ClosedLoop, got {type(loop).__name__}", key="loop")
    if record not in RECORD_LEVELS:
        raise ConfigError(f"record: expected one of {RECORD_LEVELS}, got {record!r}", key="record")
    if method not in ADAPTIVE_METHODS + FIXED_METHODS:
        raise ConfigError(
            f"method: expected one of {ADAPTIVE_METHODS + FIXED_METHODS}, got {method!r}", key="method"
        )
    if solver not in SOLVERS:
        raise ConfigError(f"solver: expected one of {SOLVERS}, got {solver!r}", key="solver")
    if solver == "fast" and method != "dopri5":
        raise ConfigError(f"method: solver='fast' implements 'dopri5' only, got {method!r}", key="method")
    if not isinstance(compile, bool):
        raise ConfigError(f"compile: expected True or False, got {compile!r}", key="compile")
    if compile and solver != "fast":
        raise ConfigError(
            "compile: only solver='fast' can be compiled (torchdiffeq runs eagerly)", key="compile"
        )
    if rhs not in RHS_CHOICES:
        raise ConfigError(f"rhs: expected one of {RHS_CHOICES}, got {rhs!r}", key="rhs")
    why_not_stacked = stackable(loop)
    if rhs == "stacked" and why_not_stacked is not None:
        raise ConfigError(f"rhs: 'stacked' cannot evaluate this controller: {why_not_stacked}", key="rhs")
    try:
        t0, t1 = (float(v) for v in t_span)
    except (TypeError, ValueError):
        raise ConfigError(f"t_span: expected (t_start, t_end), got {t_span!r}", key="t_span") from None
    if not t1 > t0:
        raise ConfigError(f"t_span: expected t_end > t_start, got {t_span!r}", key="t_span")
    if not (dt_out > 0):
        raise ConfigError(f"dt_out: expected a value > 0, got {dt_out!r}", key="dt_out")
    if max_segment is not None and not max_segment > 0:
        raise ConfigError(
            f"max_segment: expected a value > 0 or None, got {max_segment!r}", key="max_segment"
        )
    options = {}
    if method in FIXED_METHODS:
        if step_size is None or not step_size > 0:
            raise ConfigError(
                f"step_size: method {method!r} is fixed-step and needs step_size > 0, got {step_size!r}",
                key="step_size",
            )
        options["step_size"] = float(step_size)
    elif step_size is not None:
        if not step_size > 0:
            raise ConfigError(f"step_size: expected a value > 0, got {step_size!r}", key="step_size")
        options["first_step"] = float(step_size)
    if max_nfe is not None:
        max_nfe = check_int(max_nfe, "max_nfe", minimum=1)
    if not (rtol > 0 and atol > 0):
        raise ConfigError(f"rtol, atol: expected values > 0, got rtol={rtol!r}, atol={atol!r}", key="rtol")

    y = loop.initial_state(x0)
    dtype, device = y.dtype, y.device
    # compiled, a batch solved in the batch-last layout is stacked (eager steps around a compiled field and
    # recorder); a smaller one takes the reference field into one compiled graph per step
    big = uses_batch_last(StackedField, y.shape)  # a stacked field's rule: the class has its batch_last
    stacked = rhs == "stacked" or (
        rhs == "auto" and solver == "fast" and why_not_stacked is None and (big or not compile)
    )
    record_compiled = compile and stacked and big
    intervals = loop.changes.intervals(t0, t1, loop.n, dtype=dtype, device=device)
    change_times = loop.changes.change_times(t0, t1)
    t_all = output_times(t0, t1, dt_out, change_times, dtype=dtype, device=device)
    meta = dict(
        change_times=change_times,
        solver=dict(
            method=method,
            rtol=rtol,
            atol=atol,
            step_size=step_size,
            solver=solver,
            compile=compile,
            rhs="stacked" if stacked else "reference",
            layout="batch-first",
        ),
    )

    # one check of the vector field up front (torchcde style), none in the hot path
    probe = loop.evaluate(t_all[0], y, intervals[0].scale, intervals[0].offset).state_dot
    if probe.shape != y.shape:
        raise ConfigError(
            f"the closed loop's derivative has shape {tuple(probe.shape)}, but the state has shape "
            f"{tuple(y.shape)}: a plant, reference or constant returned an unexpected batch shape",
            key="loop",
        )

    store = _SignalStore(len(t_all))
    times: list[Tensor] = []
    counter_total = 0
    start = time.perf_counter()

    record_s = 0.0

    def timed_record(t_rec, Y_rec, iv, fields):
        nonlocal record_s
        r0 = time.perf_counter()
        _record(loop, t_rec, Y_rec, iv.scale, iv.offset, record, store, fields, record_compiled)
        record_s += time.perf_counter() - r0

    y_last = None  # a copy of the last row recorded, in the layout of the rows (settle() makes it the contiguous y)

    def settle():
        """``y`` := the last row recorded (copied out of the chunk buffer before the solver reuses it)."""
        nonlocal y, y_last
        if y_last is not None:
            y, y_last = y_last.clone(memory_format=torch.contiguous_format), None

    # the fast solver's small chunks (fewer than _RECORD_POINTS plant-times) are checked as they come
    # and staged, then recorded together: the recorder's cost per call does not grow with its rows
    staged = {"buf": None, "t": [], "n": 0, "iv": None, "fields": None}

    def drain():
        """Record the staged rows (every entry checked already) in one pass."""
        if staged["n"]:
            t_block, Y_block = torch.cat(staged["t"]), staged["buf"][: staged["n"]]
            staged["t"], staged["n"] = [], 0
            with (
                torch.inference_mode()
            ):  # as inside the solver's emit, where the store's arrays may have been made
                timed_record(t_block, Y_block, staged["iv"], staged["fields"])
            times.append(t_block)

    def fail(message, **kw):
        drain()
        settle()
        traj = (
            _assemble(
                store,
                times,
                **meta,
                nfe=counter_total,
                solve_time_s=time.perf_counter() - start,
                record_time_s=record_s,
                complete=False,
                final_state=y,
            )
            if store.n
            else None
        )
        raise SimulationError(message, trajectory=traj, **kw)

    bad = _first_bad(y.unsqueeze(0), max_abs_state)
    if bad is not None:
        fail(
            f"the initial state is not finite or exceeds max_abs_state={max_abs_state:g} at {loop.component_name(bad[1])}",
            t_bad=t0,
            component=loop.component_name(bad[1]),
        )

    def consume(t_rows: Tensor, Y: Tensor, lo: int, iv, fields):
        """Record the rows ``lo ..`` of ``Y`` (states at ``t_rows``) before the first bad one and
        keep the last good row for :func:`settle`; return the divergence (``_first_bad``) or ``None``.

        The rows are recorded first; the recorded ``|x|`` and weight and memory norms bound every
        entry of the state (``|y_i| <= ||W_hat||, ||V_hat||, ||mu||``; NaN propagates), so ``Y``
        itself is searched only where the bound exceeds ``max_abs_state``, and what was recorded
        from the first bad row on is dropped again. With a staging buffer (the fast solver's small
        chunks) the rows are searched right away instead and, if all are good, staged for
        :func:`drain`; a chunk with a bad row first drains what was staged, and that search's
        result is the one used.
        """
        nonlocal y_last
        n_ok, bad, searched = len(t_rows), None, False
        buf = staged["buf"]
        if buf is not None and len(t_rows) > lo:
            bad, searched = _first_bad(Y, max_abs_state), True
            if bad is None:  # every entry within bounds: stage the rows
                k = len(t_rows) - lo
                if staged["n"] + k > buf.shape[0]:
                    drain()
                buf[staged["n"] : staged["n"] + k].copy_(Y[lo:])
                staged["t"].append(t_rows[lo:])
                staged["n"] += k
                lo = len(t_rows)  # nothing left to record here
            else:
                drain()  # the staged rows come first; the rows below are recorded and searched
        n0 = store.n
        if len(t_rows) > lo:
            timed_record(t_rows[lo:], Y[lo:], iv, fields)
            if not searched and not bool((store.bound(n0) <= max_abs_state).all()):
                bad = _first_bad(Y, max_abs_state)
            if bad is not None:
                n_ok = bad[0]
                store.truncate(n0 + max(0, n_ok - lo))
        if n_ok > lo:
            times.append(t_rows[lo:n_ok])
        if n_ok > 0:  # copied in the rows' own layout (no transpose): the chunk buffer is about to be reused
            row = Y[n_ok - 1]
            if y_last is None or y_last.shape != row.shape or y_last.stride() != row.stride():
                y_last = torch.empty_like(row)
            y_last.copy_(row)
        if bad is None and progress is not None:
            progress(float(t_rows[-1]), t1)
        return bad

    def diverged(bad, t_rows: Tensor):
        i, comp, bidx, value = bad
        name = loop.component_name(comp)
        where = f" of batch element {bidx}" if bidx else ""
        fail(
            f"the state diverged: {name}{where} is {value:g} (non-finite or above "
            f"max_abs_state={max_abs_state:g}) first at t = {float(t_rows[i]):g} s",
            t_bad=float(t_rows[i]),
            component=name,
        )

    def solver_failed(exc: Exception, t_a: float, t_b: float):
        if isinstance(exc, BudgetExceeded):
            fail(
                f"the solve needed more than max_nfe={max_nfe} right-hand-side evaluations; it stopped in "
                f"[{t_a:g}, {t_b:g}] s (stiff or runaway?)",
                t_interval=(t_a, t_b),
            )
        fail(
            f"the solver failed in [{t_a:g}, {t_b:g}] s ({type(exc).__name__}: {exc}); "
            f"the state was finite at t = {t_a:g}",
            t_interval=(t_a, t_b),
        )

    first = True
    buffer = None
    rows_per_segment = None if max_segment is None else max(1, int(math.floor(max_segment / dt_out + 1e-9)))
    for iv in intervals:
        mask = (t_all >= iv.t_start) & (t_all <= iv.t_end)
        t_iv = t_all[mask]
        if max_nfe is not None and max_nfe - counter_total <= 0:
            fail(
                f"the solve needed more than max_nfe={max_nfe} right-hand-side evaluations before t = {iv.t_start:g} s",
                t_interval=(iv.t_start, iv.t_end),
            )
        impl = (
            StackedField(loop, iv.scale, iv.offset, y.shape[:-1])
            if stacked
            else IntervalField(loop, iv.scale, iv.offset)
        )
        if solver == "fast" and uses_batch_last(impl, y.shape):
            meta["solver"]["layout"] = "batch-last"
        fields = (
            {} if stacked else None
        )  # record with the stacked field too (batch-last over (time, batch) columns)
        field = _CountingField(impl, None if max_nfe is None else max_nfe - counter_total)
        lo0 = 0 if first else 1  # an interval's first row is the last one of the one before
        first = False
        if solver == "fast":
            # one solve per interval, its output streamed in chunks of rows into one reused buffer
            C = min(_chunk_rows(y, rows_per_segment), len(t_iv))
            layout = uses_batch_last(field.field, y.shape)
            if buffer is None or buffer.shape[0] < C:
                buffer = output_buffer(C, y, layout)
            S = _stage_rows(y, C, len(t_iv))
            if not S:
                staged["buf"] = None
            elif staged["buf"] is None or staged["buf"].shape[0] < S:
                staged["buf"] = output_buffer(S, y, layout)
            staged["iv"], staged["fields"] = iv, fields
            stop, raised = [], []

            def emit(j: int, rows: Tensor, peak: Tensor) -> bool:
                t_rows = t_iv[j : j + len(rows)]
                try:
                    bad = consume(t_rows, rows, lo0 if j == 0 else 0, iv, fields)
                except Exception as exc:
                    raised.append(exc)
                    return True
                if bad is not None:
                    stop.append((bad, t_rows))
                return bad is not None

            t_done = float(t_iv[0])
            try:
                sol = dopri5(
                    field.field,
                    y,
                    t_iv,
                    rtol=rtol,
                    atol=atol,
                    first_step=options.get("first_step"),
                    compile=compile,
                    out=buffer[:C],
                    max_nfe=field.budget,
                    emit=emit,
                    chunk=C,
                    peaks=False,
                )
            except Exception as exc:
                field.calls += getattr(exc, "nfe", 0)  # the evaluations of the interrupted solve
                counter_total += field.calls
                if raised:
                    raise raised[0] from None
                if stop:  # the rows handed over before the failure diverged first
                    diverged(*stop[0])
                drain()
                t_done = float(times[-1][-1]) if times else t_done
                solver_failed(exc, t_done, float(t_iv[-1]))
            field.calls += sol.nfe
            if raised:
                raise raised[0]
            if stop:
                counter_total += field.calls
                diverged(*stop[0])
            drain()
            settle()
            counter_total += field.calls
            continue
        # torchdiffeq: segment boundaries at output times, at most max_segment apart
        bounds = [0]
        if max_segment is not None:
            tv = t_iv.tolist()
            for j in range(1, len(tv)):
                if tv[j] - tv[bounds[-1]] > max_segment + 1e-12:
                    bounds.append(j - 1 if j - 1 > bounds[-1] else j)
        if bounds[-1] != len(t_iv) - 1:
            bounds.append(len(t_iv) - 1)
        for a, b in zip(bounds[:-1], bounds[1:]):
            t_seg = t_iv[a : b + 1]
            try:
                Y = odeint(field, y, t_seg, method=method, rtol=rtol, atol=atol, options=dict(options))
            except Exception as exc:
                counter_total += field.calls
                solver_failed(exc, float(t_seg[0]), float(t_seg[-1]))
            bad = consume(t_seg, Y, lo0 if a == 0 else 1, iv, fields)
            if bad is not None:
                counter_total += field.calls
                diverged(bad, t_seg)
            settle()
        counter_total += field.calls
    r0 = time.perf_counter()
    traj = _assemble(store, times, **meta, nfe=counter_total, final_state=y)
    traj.record_time_s = record_s + (time.perf_counter() - r0)
    traj.solve_time_s = time.perf_counter() - start
    return traj

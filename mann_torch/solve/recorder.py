r"""The recorder: the signals of a solve, evaluated from the solution's rows as they arrive.

Nothing is recorded inside the right-hand side (solvers call it on rejected steps too): the
drivers stream the solution at the output times, and :class:`Recorder` evaluates the controller's
signals from those states, appends them to arrays of their final length, and checks every row
for divergence. It owns everything that needs: the signal arrays (:class:`SignalStore`), the
staging of small chunks, the divergence bound and the search for the first bad entry, and a copy
of the last good row (the state the next interval starts from).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import torch
from torch import Tensor

from ..layer import MemoryAugmentedLayer
from .dopri5 import output_buffer
from .options import SolveOptions
from .stacked import StackedField
from .trajectory import Trajectory

__all__ = ["Recorder", "SignalStore", "Divergence", "first_bad"]


class Divergence(NamedTuple):
    """The first bad row of a block of states: its index, flat component, batch index and value."""

    row: int
    component: int
    batch_index: tuple
    value: float


def first_bad(Y: Tensor, max_abs: float) -> Divergence | None:
    """The first row of ``Y`` ``(T, *batch, D)`` with an entry not finite or above ``max_abs``."""
    rows = (
        Y.movedim(-1, 1) if Y.dim() > 2 and Y.movedim(-1, 1).is_contiguous() else Y
    )  # batch-last rows: a view
    flat = rows.reshape(Y.shape[0], -1)
    peak = torch.maximum(
        flat.amax(1), flat.amin(1).neg()
    )  # max |row|; NaN propagates, so "not <=" catches it
    per_time = ~(peak <= max_abs)
    if not per_time.any():
        return None
    i = int(torch.nonzero(per_time)[0])
    Yi = Y[i].reshape(-1, Y.shape[-1])
    bad = ~torch.isfinite(Yi) | (Yi.abs() > max_abs)
    elem = int(torch.nonzero(bad.any(-1))[0])
    comp = int(torch.nonzero(bad[elem])[0])
    batch = (
        tuple(int(v) for v in torch.unravel_index(torch.tensor(elem), Y.shape[1:-1])) if Y.dim() > 2 else ()
    )
    return Divergence(i, comp, batch, float(Yi[elem, comp]))


class SignalStore:
    """The recorded signals of a solve, in arrays of their final length ``T``.

    The arrays are allocated when the first chunk arrives (its shapes and dtypes) and filled
    chunk by chunk, so the trajectory's memory is allocated once and never concatenated.
    :meth:`signals` returns views of the rows filled.
    """

    def __init__(self, T: int):
        self.T, self.n = T, 0
        self.arrays: dict | None = None

    def _empty(self, v: Tensor) -> Tensor:
        return v.new_empty((self.T, *v.shape[1:]))

    def add(self, chunk: dict) -> None:
        """Append ``chunk`` (signal name -> ``(k, ...)`` tensor, or a per-step list of them or ``None``)."""
        k = len(chunk["u"])
        if self.n + k > self.T:
            raise AssertionError(f"SignalStore: {self.n + k} rows recorded, {self.T} expected")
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
        """Forget the rows from ``n`` on (the next :meth:`add` overwrites them)."""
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


class Recorder:
    """Records a solve's signals at its output times, checking each row for divergence.

    Parameters
    ----------
    loop: the :class:`~mann_torch.ClosedLoop` being solved.
    T: the number of output times of the whole solve.
    options: the solve's :class:`~mann_torch.solve.options.SolveOptions` (record level,
        ``max_abs_state``, chunking).
    stacked: evaluate the signals with the stacked field (:meth:`StackedField.signals`), else with
        the reference (:meth:`ClosedLoop.evaluate`); both give the same values.
    compile: record chunks of full length through one compiled graph (a traceable stacked field).

    Rows arrive with :meth:`consume`, interval by interval (:meth:`start_interval`). Rows are
    recorded first and checked after: the recorded ``|x|`` and weight and memory norms bound every
    entry of the state (``|y_i| <= ||W_hat||, ||V_hat||, ||mu||``; NaN propagates), so the states
    themselves are searched only where that bound exceeds ``max_abs_state``, and what was recorded
    from the first bad row on is dropped again. Small chunks are instead searched right away and
    staged, then recorded together (:meth:`drain`): the recorder's cost per call hardly grows
    with its rows.
    """

    def __init__(self, loop, T: int, options: SolveOptions, *, stacked: bool, compile: bool):
        self.loop, self.opts = loop, options
        self.stacked, self.compile = stacked, compile
        self.store = SignalStore(T)
        self.times: list[Tensor] = []
        self.record_s = 0.0
        self.last: Tensor | None = None  # a copy of the last good row, in the layout of the rows
        self.stage: Tensor | None = None  # the staging buffer (small chunks)
        self.staged_t: list[Tensor] = []
        self.n_staged = 0
        self.interval, self.T_interval, self.staging, self.stage_sized = None, 0, False, True
        self.fields: dict = {}

    # -- intervals -------------------------------------------------------------------------
    def start_interval(self, interval, T: int, stage: bool = False) -> None:
        """Rows of ``interval`` (its ``f`` map; ``T`` output times) follow. ``stage``: small chunks are
        staged (the fast solver's stream; :meth:`Chunking.stage_rows` decides at the first chunk)."""
        self.interval, self.fields, self.T_interval, self.staging = interval, {}, T, stage
        self.stage_sized = False

    def _size_stage(self, Y: Tensor) -> None:
        """The staging buffer for chunks like ``Y`` ``(C, *batch, D)`` (in their layout), or none."""
        self.stage_sized = True
        S = self.opts.chunking.stage_rows(Y[0], len(Y), self.T_interval) if self.staging else 0
        if not S:
            self.stage = None
            return
        batch_last = Y.dim() > 2 and Y.movedim(-1, 1).is_contiguous()
        if self.stage is None or self.stage.shape[0] < S or self.stage.shape[1:] != Y.shape[1:]:
            self.stage = output_buffer(S, Y[0], batch_last)

    def consume(self, t_rows: Tensor, Y: Tensor, lo: int = 0) -> Divergence | None:
        """Record rows ``lo ..`` of ``Y`` (states at ``t_rows``) before the first bad one and keep the last
        good row; return the first bad row's :class:`Divergence` (``row`` indexes ``Y``) or ``None``."""
        n_ok, bad, searched = len(t_rows), None, False
        if not self.stage_sized:
            self._size_stage(Y)
        if self.stage is not None and len(t_rows) > lo:
            bad, searched = first_bad(Y, self.opts.max_abs_state), True
            if bad is None:  # every entry within bounds: stage the rows
                k = len(t_rows) - lo
                if self.n_staged + k > self.stage.shape[0]:
                    self.drain()
                self.stage[self.n_staged : self.n_staged + k].copy_(Y[lo:])
                self.staged_t.append(t_rows[lo:])
                self.n_staged += k
                lo = len(t_rows)  # nothing left to record here
            else:
                self.drain()  # the staged rows come first; the rows below are recorded and searched
        n0 = self.store.n
        if len(t_rows) > lo:
            self._record(t_rows[lo:], Y[lo:])
            if not searched and not bool((self.store.bound(n0) <= self.opts.max_abs_state).all()):
                bad = first_bad(Y, self.opts.max_abs_state)
            if bad is not None:
                n_ok = bad.row
                self.store.truncate(n0 + max(0, n_ok - lo))
        if n_ok > lo:
            self.times.append(t_rows[lo:n_ok])
        if n_ok > 0:  # copied in the rows' own layout (no transpose): the solver reuses its buffer
            row = Y[n_ok - 1]
            if self.last is None or self.last.shape != row.shape or self.last.stride() != row.stride():
                self.last = torch.empty_like(row)
            self.last.copy_(row)
        return bad

    def drain(self) -> None:
        """Record the staged rows (every entry checked already) in one pass."""
        if self.n_staged:
            t_block, Y_block = torch.cat(self.staged_t), self.stage[: self.n_staged]
            self.staged_t, self.n_staged = [], 0
            with (
                torch.inference_mode()
            ):  # as inside the solver's emit, where the store's arrays may have been made
                self._record(t_block, Y_block)
            self.times.append(t_block)

    def last_state(self) -> Tensor | None:
        """The last good row recorded, as a contiguous state ``(*batch, D)`` (``None`` before any)."""
        return None if self.last is None else self.last.clone(memory_format=torch.contiguous_format)

    # -- the trajectory ----------------------------------------------------------------------
    def trajectory(self, **meta) -> Trajectory | None:
        """The signals recorded so far as a :class:`Trajectory` (``None`` if no row was recorded)."""
        self.drain()
        if not self.store.n:
            return None
        return Trajectory(
            t=torch.cat(self.times), **self.store.signals(), record_time_s=self.record_s, **meta
        )

    # -- evaluating the signals ---------------------------------------------------------------
    def _record(self, t: Tensor, Y: Tensor) -> None:
        """Signals at output times ``t`` ``(T,)`` of states ``Y`` ``(T, *batch, D)``, appended to the store,
        in chunks of ``record_points`` plant-times (bounded temporaries); each chunk is copied into the
        store's arrays, so nothing keeps ``Y`` alive. Compiled: only chunks of full length (one shape)."""
        r0 = time.perf_counter()
        step = self.opts.chunking.record_rows(Y[0])
        for i in range(0, len(t), step):
            rows = Y[i : i + step]
            out = self._signals(t[i : i + step], rows, compile=self.compile and i + step <= len(t))
            if self.opts.record == "full":
                out["state"] = rows
            self.store.add(out)
        self.record_s += time.perf_counter() - r0

    def _signals(self, t: Tensor, Y: Tensor, compile: bool) -> dict:
        loop, iv = self.loop, self.interval
        per_step = self.opts.record != "minimal"  # q, M_r, z per step
        if self.stacked:
            key = (tuple(Y.shape[:-1]), compile)
            if key not in self.fields:
                self.fields[key] = StackedField(loop, iv.scale, iv.offset, Y.shape[1:-1], traceable=compile)
            field = self.fields[key]
            if compile:
                from .dopri5 import compiled

                out = compiled(_signals_of, dynamic=False)(field, t, Y)
                out = _drop_per_step(out, per_step)
            else:
                out = field.signals(t, Y, per_step)
        else:
            c = loop.evaluate(
                t.view((-1,) + (1,) * (Y.dim() - 2)), Y, iv.scale, iv.offset, with_derivatives=False
            )
            c = c.control
            out = {"x_d": c.x_d, "e": c.e, "u": c.u, "K": c.K, "h_hat": c.h_hat}
            for name in ("q", "M_r", "z"):
                out[name] = [None if ev is None or not per_step else getattr(ev, name) for ev in c.steps]
        if loop.noise is not None:  # the controller's errors are of x + n(t): record the plant's own, x - x_d
            out["e"] = out["e"] - loop.noise(t.view((-1,) + (1,) * (Y.dim() - 2))).expand(out["e"].shape)
        out.update(self._state_signals(Y, torch.zeros_like(out["u"]), norms="W_hat_norm" not in out))
        return out

    def _state_signals(self, Y: Tensor, zeros: Tensor, norms: bool) -> dict:
        """What is recorded straight from the states ``Y`` ``(T, *batch, D)``: ``x``, the weight and
        memory norms (unless the signals had them), and (by record level) the weights and memories."""
        loop, record = self.loop, self.opts.record
        lay = loop.layout
        out = {"x": Y[..., lay.x]}  # views of Y: the store copies them
        Wn, Vn, Mn = [], [], []
        lists = {k: [] for k in ("W_hat", "V_hat", "mu")}
        for k, st in enumerate(loop.controller.steps, start=1):
            if not isinstance(st, MemoryAugmentedLayer):
                Wn.append(zeros), Vn.append(zeros), Mn.append(zeros)
                for v in lists.values():
                    v.append(None)
                continue
            W, V, M = lay.W_hat(Y, k), lay.V_hat(Y, k), lay.mu_of(Y, k)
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


def _signals_of(field: StackedField, t: Tensor, Y: Tensor) -> dict:
    """:meth:`StackedField.signals` with every per-step signal (the compiled recorder's one graph)."""
    return field.signals(t, Y, True)


def _drop_per_step(out: dict, per_step: bool) -> dict:
    if not per_step:
        for name in ("q", "M_r", "z"):
            out[name] = [None] * len(out[name])
    return out

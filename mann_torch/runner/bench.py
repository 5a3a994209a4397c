r"""``mann-torch bench``: the torch solvers against the NumPy/SciPy oracle and their peers, in one process.

Five measurements, on the same machine, tolerances and initial weights:

(a) **solo** -- one scenario-1 MANN run (default 30 s) with dopri5 at rtol 1e-8, atol 1e-10:
    torchdiffeq (the default path of :func:`~mann_torch.simulate`, reference right-hand side),
    the fast solver eagerly (stacked right-hand side) and compiled, against
    :func:`mann_torch.oracle.scipy_loop.simulate_scipy` (RK45). Solve
    seconds, right-hand-side evaluations, microseconds per evaluation and the ratio to SciPy.
    Both sides' times are end to end: torch's ``simulate`` (the recorded signals included),
    SciPy's ``solve_ivp`` calls plus its evaluation of the signals at the same output times
    (``ScipyResult.outputs_s``). The *integrate* figures leave the signals out on both sides.
(b) **batch** -- B independent plants (seeded weights) in one solve, B in {1, 16, 256, 1024, 4096}:
    total and per-run seconds, microseconds per plant per evaluation, and the peak memory: the
    eager fast solver (batch-last layout from B = 32), and where it compiles (the full benchmark,
    or ``--batch-compile``) the compiled one too for B >= 32 (``batch_compiled``: each step one
    graph per chunk of columns, the recorder compiled), and for B above ``STEP_GROUP`` compiled with
    a step per group of plants (``batch_compiled_per_group``: ``step_control="per_group"``, its
    evaluations counted as the group's that made most).
(c) **scaling** -- the fast solver's cost per evaluation for orders n in {1, 2, 3, 4} and hidden
    sizes N in {6, 32, 128}, with the fitted exponent of cost against state size D.
(d) **compile** -- the first compiled call of each shape (compilation or cache load), apart; and
    (full benchmark, or ``--compile-cache``) the compiled solo path's first call in fresh processes:
    with an empty inductor cache (*cold*), with that cache on disk (*warm*), and with an empty
    cache after loading the first process's cache as bytes (:func:`~mann_torch.solve.dopri5.compile_cache`,
    what a fresh node or worker is sent).
(e) **peers** -- the integrators on the same stacked right-hand side
    (:class:`~mann_torch.solve.stacked.StackedField`), each interval between changes solved with
    output at its ends only: ours with the shared step and with a step per plant, torchdiffeq's
    ``odeint`` (shared step) and torchode's ``Dopri5`` with its per-sample ``IntegralController``
    (where the optional ``torchode`` is installed; eager: torchode compiles with TorchScript, which
    needs a scriptable right-hand side), against the SciPy loop (one ``solve_ivp`` run per plant,
    its seconds per plant the mean over 16 plants of each kind);
    on a *homogeneous* batch (the paper's gains, seeded weights) and a *heterogeneous* one (16
    gain points tiled: ``K = 5, 8, .., 50``, ``C_w = C_v`` cycling through 5, 10, 20, 40), B in
    {16, 256, 1024, 4096}: seconds per plant and the speed-up over the SciPy loop.

Every time is the median of ``--repeats`` runs (the peers: ``--peer-repeats``). ``--json`` prints
one JSON object instead of the table. ``--quick`` shortens the horizon, shrinks the batches and
does not compile (a smoke test); ``--compile``/``--no-compile`` override. The command first tunes
glibc's ``malloc`` to keep freed memory (:mod:`mann_torch.runner.allocator`, as ``mann-torch
sweep`` and ``study`` do), which removes most of the page-fault cost of big batches;
``--no-retain-freed-memory`` measures glibc's defaults, what a library user's own process gets.
The targets the figures are read against live with the benchmark's documentation
(``experiments/render_bench.py --targets``), not here. ``python -m mann_torch.runner.bench`` works too.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import statistics
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from ..changes import paper_scenario
from ..closed_loop import ClosedLoop
from ..controller import BacksteppingMANN, input_sizes
from ..oracle import scipy_loop
from ..plants import paper_plant
from ..references import Constant
from ..solve.dopri5 import BATCH_LAST_MIN, STEP_GROUP, dopri5
from ..solve.options import MAX_OUTPUT_TIMES
from ..solve.simulate import simulate
from ..solve.stacked import StackedField
from . import allocator

__all__ = ["main", "run_benchmark", "format_table"]

RTOL, ATOL = 1e-8, 1e-10
#: The output interval of every run (simulate's and the SciPy loop's default).
BENCH_DT_OUT = 0.01
FULL = dict(
    horizon=30.0,
    batches=(1, 16, 256, 1024, 4096),
    orders=(1, 2, 3, 4),
    hidden=(6, 32, 128),
    repeats=3,
    compile=True,
    max_state=2_000_000,
    peer_batches=(16, 256, 1024, 4096),
    peer_repeats=1,
)
QUICK = dict(
    horizon=2.0,
    batches=(1, 16, 64),
    orders=(1, 2),
    hidden=(6, 32),
    repeats=1,
    compile=False,
    max_state=20_000,
    peer_batches=(4, 32),
    peer_repeats=1,
)


# ------------------------------------------------------------------------ helpers
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_time(
    fn: Callable[[], object], repeats: int, device: torch.device
) -> tuple[float, list[float], object]:
    """Median wall time of ``fn()`` over ``repeats`` calls (and all times, and the last result).

    Each call's result is dropped before the next call, so a peak-memory reading sees one
    result at a time.
    """
    times, out = [], None
    for _ in range(max(1, repeats)):
        out = None
        _sync(device)
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def _first_call(fn: Callable[[], object], device: torch.device) -> tuple[float, object]:
    """The first call of ``fn``: its wall time (device synchronised before and after) and its result.

    For a compiled path this is the compilation (or the load from inductor's cache) of the
    shape plus the run itself -- it is timed apart from the medians, which exclude it.
    """
    _sync(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    return time.perf_counter() - t0, out


def _timed_runs(run: Callable[[], object], repeats: int, device: torch.device):
    """:func:`_median_time` of a ``simulate`` call, plus the median time without the signal recording.

    ``simulate`` evaluates the recorded signals (``x_d, e, u, K, h_hat``, norms) at every output
    time and reports that part as ``record_time_s``: the wall time minus it is the integration
    time, compared with SciPy's ``solve_ivp`` calls alone (``scipy_solve_s``); the wall time is
    compared with SciPy's solve plus its own evaluation of the signals (``scipy_s``).
    """
    recs = []

    def timed():
        tr = run()
        recs.append(tr.record_time_s)
        return tr

    med, times, tr = _median_time(timed, repeats, device)
    return med, times, tr, statistics.median(t - r for t, r in zip(times, recs))


class _PeakRSS:
    """Peak resident memory of this process while the block runs, in bytes.

    On Linux the kernel's own high-water mark: ``/proc/self/clear_refs`` resets it on entry and
    ``VmHWM`` (``/proc/self/status``) is read on exit -- exact, and nothing runs beside the
    timed code. Where that is not possible, a thread samples the resident size every
    ``_SAMPLE_S`` seconds (a faster sampler would slow the timed solves it shares the cores with).
    """

    _SAMPLE_S = 0.05

    def __init__(self, device: torch.device):
        self.device = device
        self.peak = self.base = 0
        self.method = "none"
        self._thread = None

    @staticmethod
    def _rss() -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            return 0

    @staticmethod
    def _hwm() -> int | None:
        """``VmHWM`` in bytes, or ``None`` where there is no such line."""
        try:
            with open("/proc/self/status") as f:
                lines = [line for line in f if line.startswith("VmHWM:")]
            return int(lines[0].split()[1]) * 1024 if lines else None
        except (OSError, ValueError, IndexError):
            return None

    @staticmethod
    def _reset_hwm() -> bool:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return True
        except OSError:
            return False

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base = torch.cuda.memory_allocated(self.device)
            self.method = "cuda.max_memory_allocated"
            return self
        self.base = self.peak = self._rss()
        hwm = self._hwm() if self._reset_hwm() else None
        if (
            hwm is not None and hwm <= 1.1 * self.base + 2**26
        ):  # the reset took effect (the mark is the current size)
            self.method = "VmHWM"
            return self
        self.method = f"sampled every {self._SAMPLE_S * 1e3:g} ms"
        self._stop = threading.Event()

        def sample():
            while not self._stop.wait(self._SAMPLE_S):
                self.peak = max(self.peak, self._rss())

        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            self.peak = torch.cuda.max_memory_allocated(self.device)
            return False
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
        else:
            self.peak = max(self.peak, self._hwm() or 0)
        self.peak = max(self.peak, self._rss())
        return False


#: The quietness probe's state: the paper loop's closed-loop state (D = 274) of 4096 plants, float64.
PROBE_SHAPE = (274, 4096)


def quiet_probe(reps: int = 50) -> dict:
    """Evidence of how quiet the machine is, recorded with a benchmark (``meta.probe_start`` and
    ``probe_end``): the median time of one copy of a 4096-plant closed-loop state (9 MB; memory
    traffic that other processes and the host's other tenants slow down) over ``reps`` copies
    after one, and the 1-minute load average (``None`` where the OS has none)."""
    x = torch.zeros(PROBE_SHAPE, dtype=torch.float64)
    y = torch.empty_like(x)
    y.copy_(x)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        y.copy_(x)
        times.append(time.perf_counter() - t0)
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):  # no load average on this OS
        load = None
    return {"state_copy_us": statistics.median(times) * 1e6, "load_average_1min": load}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    except OSError:  # no /proc (not Linux): the platform's own description
        names = []
    return names[0] if names else (platform.processor() or platform.machine())


def _paper_loop(device, *, weights=None, batch: tuple[int, ...] = (), seed: int = 0) -> ClosedLoop:
    """Scenario 1 with the paper's MANN constants (explicit weights, or seeded uniform draws)."""
    kw = dict(dtype=torch.float64, device=device)
    if weights is not None:
        weights = {k: torch.as_tensor(v, **kw) for k, v in weights.items()}
    ctrl = BacksteppingMANN(
        2,
        N=6,
        n_s=1,
        memory="dynamic",
        K=20.0,
        C_w=10.0,
        C_v=10.0,
        kappa=0.0,
        k_z=0.0,
        c_w=0.75,
        weights=weights,
        seed=seed,
        batch_shape=batch,
        **kw,
    )
    return ClosedLoop(paper_plant(2, **kw), ctrl, Constant(0.1, **kw), paper_scenario(1))


def _run(loop: ClosedLoop, horizon: float, device, **kw):
    x0 = torch.zeros(2, dtype=torch.float64, device=device)
    return simulate(loop, x0, (0.0, horizon), rtol=RTOL, atol=ATOL, record="minimal", **kw)


# -------------------------------------------------------------------- (a) solo
def bench_solo(horizon: float, repeats: int, device, compile: bool) -> dict:
    """Torch paths against the SciPy oracle on one run with identical initial weights."""
    weights = scipy_loop.uniform_weights(0)
    oracle = scipy_loop.PaperClosedLoop(weights, memory="dynamic")
    scipy_runs = [
        scipy_loop.simulate_scipy(oracle, 1, t_end=horizon, rtol=RTOL, atol=ATOL)
        for _ in range(max(1, repeats))
    ]
    # end to end (the solve and the signals at the output times), as torch's times are; and the solve alone
    # (each a median of its own, so scipy_s need not equal scipy_solve_s + scipy_outputs_s;
    # us/eval: end to end, as torch's)
    scipy_s = statistics.median(r.solve_s + r.outputs_s for r in scipy_runs)
    scipy_solve_s = statistics.median(r.solve_s for r in scipy_runs)
    ref = scipy_runs[-1]
    out = {
        "horizon_s": horizon,
        "scipy_s": scipy_s,
        "scipy_solve_s": scipy_solve_s,
        "scipy_outputs_s": statistics.median(r.outputs_s for r in scipy_runs),
        "scipy_nfe": int(ref.nfev),
        "scipy_us_per_eval": scipy_s / ref.nfev * 1e6,
        "variants": {},
    }

    variants = [("torchdiffeq", {}), ("fast", {"solver": "fast"})]
    if compile:
        variants.append(("fast_compiled", {"solver": "fast", "compile": True}))
    loop = _paper_loop(device, weights=weights)
    for name, kw in variants:
        first = None
        if kw.get(
            "compile"
        ):  # the first call of the full run compiles (or loads from inductor's cache): timed apart
            first, _ = _first_call(lambda kw=kw: _run(loop, horizon, device, **kw), device)
        else:  # one-time lazy initialisation out of the timing
            _run(loop, min(horizon, 0.05), device, **kw)
        med, times, tr, integ = _timed_runs(lambda kw=kw: _run(loop, horizon, device, **kw), repeats, device)
        e1 = tr.e[:, 0].detach().cpu().numpy()
        de1 = float(np.max(np.abs(e1 - ref.e[:, 0]))) if e1.shape == ref.e[:, 0].shape else None
        out["variants"][name] = {
            "solve_s": med,
            "times_s": times,
            "nfe": int(tr.nfe),
            "us_per_eval": med / tr.nfe * 1e6,
            "ratio_to_scipy": med / scipy_s,
            "integrate_s": integ,
            "integrate_ratio_to_scipy": integ / scipy_solve_s,
            "max_abs_e1_minus_scipy": de1,
            **({"first_call_s": first, "compile_s": max(first - med, 0.0)} if first is not None else {}),
        }
    best = "fast_compiled" if compile else "fast"
    v = out["variants"]
    out.update(
        torch_s=v[best]["solve_s"],
        torch_path=best,
        ratio=v[best]["solve_s"] / scipy_s,
        ratio_no_compile=v["fast"]["solve_s"] / scipy_s,
        torchdiffeq_ratio=v["torchdiffeq"]["solve_s"] / scipy_s,
        nfe=v[best]["nfe"],
        us_per_eval=v[best]["us_per_eval"],
    )
    return out


# ------------------------------------------------------------------- (b) batch
def bench_batch(
    batches: Sequence[int],
    horizon: float,
    repeats: int,
    device,
    compile: bool,
    scipy_s: float,
    say: Callable[[str], None] = lambda s: None,
    scipy_solve_s: float | None = None,
    step_control: str = "shared",
) -> list[dict]:
    """B plants with independent seeded weights in one solve of the fast path.

    ``scipy_s``: SciPy's solo run end to end, against the per-run totals; ``scipy_solve_s``: its
    solve alone (default ``scipy_s``), against the per-run integration times.

    Eager by default: the stacked right-hand side, in the batch-last layout from B = 32
    (:func:`~mann_torch.solve.dopri5.uses_batch_last`); ``compile``: compiled (``simulate(compile=True)``).
    """
    rows = []
    kw = {"solver": "fast", "compile": compile, "step_control": step_control}
    group = ", per group" if step_control == "per_group" else ""
    for B in batches:
        say(f"  B = {B}" + (" (compiled" + group + ")" if compile else ""))
        loop = _paper_loop(device, batch=(B,), seed=1)
        # a first call timed apart from the medians: eager, a short one (lazy initialisation); compiled, the
        # whole
        # run, which compiles (or loads from inductor's cache) every shape the timed runs meet
        first, _ = _first_call(
            lambda loop=loop: _run(loop, horizon if compile else min(horizon, 0.05), device, **kw), device
        )
        if not compile:
            first = None
        with _PeakRSS(device) as mem:
            med, times, tr, integ = _timed_runs(
                lambda loop=loop: _run(loop, horizon, device, **kw), repeats, device
            )
        rows.append(
            {
                "B": B,
                "path": tr.solver["rhs"]
                + (", compiled" if compile else "")
                + (", batch-last" if tr.solver["layout"] == "batch-last" else "")
                + group,
                "total_s": med,
                "per_run_s": med / B,
                "us_per_plant_eval": med / (tr.nfe * B) * 1e6,
                "nfe": int(tr.nfe),
                "repeats": repeats,
                "times_s": times,
                "speedup_vs_scipy_loop": scipy_s / (med / B) if scipy_s else None,
                "integrate_s": integ,
                "us_per_plant_eval_integrate": integ / (tr.nfe * B) * 1e6,
                "speedup_vs_scipy_loop_integrate": (scipy_solve_s or scipy_s) / (integ / B)
                if scipy_s
                else None,
                "peak_memory_bytes": mem.peak,
                "memory_increase_bytes": max(mem.peak - mem.base, 0),
                "peak_memory_method": mem.method,
                **(
                    {"compile_or_load_s": max(first - med, 0.0), "first_call_s": first}
                    if first is not None
                    else {}
                ),
            }
        )
    return rows


# ----------------------------------------------------------------- (c) scaling
def _scaling_loop(n: int, N: int, device) -> ClosedLoop:
    kw = dict(dtype=torch.float64, device=device)
    ctrl = BacksteppingMANN(n, N=N, n_s=1, memory="dynamic", init="normal", init_scale=0.1, seed=0, **kw)
    return ClosedLoop(paper_plant(n, **kw), ctrl, Constant(0.1, **kw))


def _time_per_call(fn: Callable[[], object], device, budget_s: float) -> float:
    """Seconds per call of ``fn``, timed over at least ``budget_s`` (and 5 calls) after one warm-up."""
    fn()
    calls, t0 = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        _sync(device)
        spent = time.perf_counter() - t0
        if spent >= budget_s and calls >= 5:
            return spent / calls


def bench_scaling(
    orders: Sequence[int], hidden: Sequence[int], device, max_state: int, budget_s: float = 0.3
) -> dict:
    """Cost per evaluation of the fast path for each (n, N), and its log-log slope against D.

    ``rhs``: one right-hand-side evaluation of the closed loop (eager) at its initial state;
    ``stepper``: the fast solver's own work per evaluation, from a solve of ``y' = -y`` of the
    same size. (Timing the closed loop's own solve is not possible for every n: with the
    paper's gains the n >= 3 loops start with derivatives of 1e5 and more.)
    """
    points, skipped = [], []
    for n in orders:
        for N in hidden:
            # the state size before building anything (D reaches 1e9 at n = 4, N = 128): x, then per step
            # W_hat (N + 1), V_hat ((m_k + 1) N) and mu (N n_s, n_s = 1); _scaling_point reports
            # loop.state_size
            m = input_sizes(n, [N] * n)
            D = n + sum(N + 1 + (mk + 1) * N + N for mk in m)
            if max_state < D:
                skipped.append({"n": n, "N": N, "D": D})
                continue
            try:
                points.append(_scaling_point(n, N, D, device, budget_s))
            except (RuntimeError, MemoryError) as exc:
                skipped.append({"n": n, "N": N, "D": D, "error": f"{type(exc).__name__}: {exc}"})
    out = {"points": points, "skipped": skipped}
    if len(points) >= 2:
        D = np.log([p["D"] for p in points])
        c = np.log([p["us_per_eval"] for p in points])
        out["exponent"] = float(np.polyfit(D, c, 1)[0])
        big = [p for p in points if p["D"] >= 5000]
        if len(big) >= 2:
            out["exponent_large_D"] = float(
                np.polyfit(np.log([p["D"] for p in big]), np.log([p["us_per_eval"] for p in big]), 1)[0]
            )
    return out


def _scaling_point(n: int, N: int, D: int, device, budget_s: float) -> dict:
    loop = _scaling_loop(n, N, device)
    if loop.state_size != D:
        raise RuntimeError(f"state size {loop.state_size} of the built loop, expected {D} (n = {n}, N = {N})")
    iv = loop.changes.intervals(0.0, 1.0, n, dtype=torch.float64, device=device)[0]
    field = StackedField(loop, iv.scale, iv.offset)  # what the eager fast solver evaluates
    y0 = loop.initial_state(torch.full((n,), 0.05, dtype=torch.float64, device=device))
    t0 = torch.zeros((), dtype=torch.float64, device=device)
    with torch.inference_mode():
        rhs_s = _time_per_call(lambda: field(t0, y0), device, budget_s)
    t = torch.tensor([0.0, 1.0], dtype=torch.float64, device=device)
    last = {}

    def solve():
        last["sol"] = dopri5(lambda tt, yy: -yy, y0, t, rtol=1e-6, atol=1e-8)

    step_s = _time_per_call(solve, device, budget_s) / last["sol"].nfe
    return {
        "n": n,
        "N": N,
        "D": loop.state_size,
        "rhs_us": rhs_s * 1e6,
        "stepper_us": step_s * 1e6,
        "us_per_eval": (rhs_s + step_s) * 1e6,
    }


# ------------------------------------------------------------------- (e) peers
#: The heterogeneous batch: 16 gain points (K, C_w = C_v), tiled over the batch
HETEROGENEOUS = tuple((5.0 + 3.0 * i, (5.0, 10.0, 20.0, 40.0)[i % 4]) for i in range(16))
PEERS = ("fast", "fast_per_plant", "torchdiffeq", "torchode")


def _peer_loop(kind: str, B: int, device) -> ClosedLoop:
    """Scenario 1 with B seeded plants: the paper's gains (``homogeneous``) or :data:`HETEROGENEOUS`."""
    if kind == "homogeneous":
        return _paper_loop(device, batch=(B,), seed=1)
    kw = dict(dtype=torch.float64, device=device)
    K = torch.tensor([HETEROGENEOUS[b % 16][0] for b in range(B)], **kw)
    C = torch.tensor([HETEROGENEOUS[b % 16][1] for b in range(B)], **kw)
    ctrl = BacksteppingMANN(
        2,
        N=6,
        n_s=1,
        memory="dynamic",
        K=K,
        C_w=C,
        C_v=C,
        kappa=0.0,
        k_z=0.0,
        c_w=0.75,
        seed=1,
        batch_shape=(B,),
        **kw,
    )
    return ClosedLoop(paper_plant(2, **kw), ctrl, Constant(0.1, **kw), paper_scenario(1))


def torchode_available() -> str | None:
    """``None`` if torchode imports, else why not (the optional ``bench`` extra)."""
    try:
        import torchode  # noqa: F401
    except ImportError as exc:
        return f"torchode is not installed ({exc}); pip install 'mann_torch[bench]'"
    return None


def _integrate(
    peer: str, loop: ClosedLoop, horizon: float, device, index: Sequence[int] | None = None
) -> tuple[torch.Tensor, int, int, torch.Tensor | None]:
    """``peer`` over each interval between changes of ``loop`` (output at the interval's ends):
    the final state ``(B, D)``, the evaluations of the batch, the plant-evaluations, and with a
    step per plant each plant's evaluations on its own steps ``(B,)`` (summed over the intervals:
    :attr:`~mann_torch.solve.dopri5.Solution.plant_own_evaluations`; the carried waiting plants
    not counted), else ``None``. ``index`` (ours only): solve only those plants of
    the batch, the same plants (:meth:`~mann_torch.solve.stacked.StackedField.select`)."""
    from torchdiffeq import odeint

    y = loop.initial_state(torch.zeros(loop.n, dtype=torch.float64, device=device))
    whole = y.shape[:-1]
    if index is not None:
        if peer not in ("fast", "fast_per_plant"):
            raise ValueError(f"index: only for our peers, not {peer!r}")
        index = torch.as_tensor(list(index), dtype=torch.int64, device=device)
        y = y.reshape(-1, y.shape[-1])[index]
    batch = y.shape[:-1]
    B = math.prod(batch)
    nfe = plant_evals = 0
    own = torch.zeros(B, dtype=torch.int64) if peer == "fast_per_plant" else None
    with torch.inference_mode():
        for iv in loop.changes.intervals(0.0, horizon, loop.n, dtype=y.dtype, device=device):
            field = StackedField(loop, iv.scale, iv.offset, whole)
            if index is not None:
                field = field.select(index)
            t = torch.tensor([iv.t_start, iv.t_end], dtype=y.dtype, device=device)
            if peer in ("fast", "fast_per_plant"):
                sol = dopri5(
                    field,
                    y,
                    t,
                    rtol=RTOL,
                    atol=ATOL,
                    step_control="shared" if peer == "fast" else "per_plant",
                )
                y, nfe, plant_evals = sol.y[-1], nfe + sol.nfe, plant_evals + sol.plant_evaluations
                if own is not None:
                    own += sol.plant_own_evaluations.reshape(B).cpu()
            elif peer == "torchdiffeq":
                calls = [0]

                def counted(tt, yy, field=field, calls=calls):
                    calls[0] += 1
                    return field(tt, yy)

                y = odeint(counted, y, t, rtol=RTOL, atol=ATOL, method="dopri5")[-1]
                nfe, plant_evals = nfe + calls[0], plant_evals + calls[0] * B
            elif peer == "torchode":
                import torchode as to

                term = to.ODETerm(field)
                solver = to.AutoDiffAdjoint(
                    to.Dopri5(term=term), to.IntegralController(atol=ATOL, rtol=RTOL, term=term)
                )
                problem = to.InitialValueProblem(
                    y0=y, t_start=t[0].expand(B).contiguous(), t_end=t[1].expand(B).contiguous()
                )
                sol = solver.solve(problem)
                if not bool((sol.status == 0).all()):
                    raise RuntimeError(
                        f"torchode: status {sol.status.unique().tolist()} in [{iv.t_start:g}, {iv.t_end:g}]"
                    )
                y = sol.ys[:, -1]
                calls = int(sol.stats["n_f_evals"].max())
                nfe, plant_evals = nfe + calls, plant_evals + calls * B
            else:
                raise ValueError(f"peer {peer!r}: expected one of {PEERS}")
    return y, nfe, plant_evals, own


def _scipy_per_plant(kind: str, horizon: float, repeats: int) -> float:
    """SciPy's solve seconds per plant: the mean over 16 plants (initial weights
    ``uniform_weights(i)``, ``i < 16``), each solved ``repeats`` times (the median taken), at the
    paper's gains (``homogeneous``) or at the :data:`HETEROGENEOUS` gain points: both kinds the
    same number of runs, so that their ratio does not rest on one run."""
    times = []
    for i, (K, C) in enumerate(HETEROGENEOUS):
        gains = {} if kind == "homogeneous" else dict(K=K, C_w=C, C_v=C)
        oracle = scipy_loop.PaperClosedLoop(scipy_loop.uniform_weights(i), memory="dynamic", **gains)
        runs = [
            scipy_loop.simulate_scipy(oracle, 1, t_end=horizon, rtol=RTOL, atol=ATOL).solve_s
            for _ in range(max(1, repeats))
        ]
        times.append(statistics.median(runs))
    return statistics.fmean(times)


def bench_peers(
    batches: Sequence[int],
    horizon: float,
    repeats: int,
    device,
    peers: Sequence[str] = PEERS,
    say: Callable[[str], None] = lambda s: None,
) -> dict:
    """(e): every peer on the homogeneous and the heterogeneous batch at each B (module docstring).

    Per row: the peer's median seconds for the batch, seconds per plant, evaluations of the batch,
    plant-evaluations (with a step per plant also the plants' own, :func:`_integrate`),
    microseconds per plant-evaluation, the speed-up over the SciPy loop
    (SciPy's seconds per plant over the peer's) and the largest difference of its final states
    from ours (shared step)."""
    missing = torchode_available()
    peers = [p for p in peers if p != "torchode" or missing is None]
    out = {"peers": list(peers), "torchode": missing or "installed", "kinds": {}}
    for kind in ("homogeneous", "heterogeneous"):
        say(f"  peers, {kind}: SciPy loop")
        scipy_pp = _scipy_per_plant(kind, horizon, repeats)
        rows = []
        for B in batches:
            loop = _peer_loop(kind, B, device)
            ref = None
            for peer in peers:
                say(f"  peers, {kind}, B = {B}: {peer}")
                _integrate(peer, loop, min(horizon, 0.05), device)  # one-time lazy initialisation
                med, times, (y, nfe, pe, own) = _median_time(
                    lambda p=peer, lp=loop: _integrate(p, lp, horizon, device), repeats, device
                )
                if ref is None:
                    ref = y
                rows.append(
                    {
                        "B": B,
                        "peer": peer,
                        "total_s": med,
                        "times_s": times,
                        "per_plant_s": med / B,
                        "nfe": int(nfe),
                        "plant_evaluations": int(pe),
                        "us_per_plant_eval": med / pe * 1e6,
                        "speedup_vs_scipy_loop": scipy_pp / (med / B),
                        "max_abs_diff_vs_first": float((y - ref).abs().max()),
                    }
                    | ({} if own is None else {"own_plant_evaluations": int(own.sum())})
                )
        out["kinds"][kind] = {"scipy_per_plant_s": scipy_pp, "rows": rows}
    return out


# ------------------------------------------------------------ (d) cold and warm compilation
def bench_compile_cache(horizon: float) -> dict:
    """The compiled solo path's first call (compile, or load, plus the run) in fresh processes, one
    thread each: with an empty inductor cache (``cold_s``), with the cache the first left on disk
    (``warm_disk_s``), and with another empty cache after loading the first's cache from
    :func:`~mann_torch.solve.dopri5.compile_cache`'s bytes (``warm_sent_s``: what a fresh node gets
    when it is sent them)."""
    import subprocess
    import tempfile

    script = (
        "import json, os, sys, time, torch\n"
        "from mann_torch.runner import bench\n"
        "from mann_torch.solve import dopri5\n"
        "torch.set_num_threads(1)\n"
        "blob_in, blob_out = sys.argv[2], sys.argv[3]\n"
        "if blob_in != '-':\n"
        "    dopri5.load_compile_cache(open(blob_in, 'rb').read())\n"
        "loop = bench._paper_loop(torch.device('cpu'), weights=bench.scipy_loop.uniform_weights(0))\n"
        "t0 = time.perf_counter()\n"
        "bench._run(loop, float(sys.argv[1]), torch.device('cpu'), solver='fast', compile=True)\n"
        "first = time.perf_counter() - t0\n"
        "if blob_out != '-':\n"
        "    open(blob_out, 'wb').write(dopri5.compile_cache() or b'')\n"
        "print(json.dumps({'first_call_s': first}))\n"
    )
    out = {}
    with tempfile.TemporaryDirectory(prefix="mann_torch_bench_cache_") as tmp:
        blob = os.path.join(tmp, "cache.tar.gz")

        def first_call(cache_dir: str, blob_in: str, blob_out: str) -> float:
            env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": os.path.join(tmp, cache_dir)}
            env.pop("TORCHINDUCTOR_FX_GRAPH_REMOTE_CACHE", None)
            res = subprocess.run(
                [sys.executable, "-c", script, repr(horizon), blob_in, blob_out],
                capture_output=True,
                text=True,
                env=env,
                check=False,
            )
            if res.returncode != 0:
                raise RuntimeError(f"the compiled first call failed ({res.returncode}): {res.stderr[-1000:]}")
            return json.loads(res.stdout.strip().splitlines()[-1])["first_call_s"]

        out["cold_s"] = first_call("a", "-", blob)
        out["warm_disk_s"] = first_call("a", "-", "-")
        out["warm_sent_s"] = first_call("b", blob, "-")
        out["sent_bytes"] = os.path.getsize(blob)
    out["horizon_s"] = horizon
    return out


# -------------------------------------------------------------------- driver
def run_benchmark(
    *,
    quick: bool = False,
    device: str = "cpu",
    compile: bool | None = None,
    repeats: int | None = None,
    threads: int | None = 1,
    horizon: float | None = None,
    batches: Sequence[int] | None = None,
    batch_compile: bool | None = None,
    retain_freed_memory: bool = False,
    progress: Callable[[str], None] | None = None,
    peers: Sequence[str] | None = None,
    peer_batches: Sequence[int] | None = None,
    peer_repeats: int | None = None,
    compile_cache: bool | None = None,
    command: str | None = None,
) -> dict:
    """Run (a)--(e) and return the results as one dict (see the module docstring).

    ``compile`` times the compiled solo path; ``batch_compile`` (default: as ``compile``) also
    solves the batches of 32 plants and more compiled (``result["batch_compiled"]``);
    ``compile_cache`` (default: as ``compile``) times the cold and warm first calls in fresh
    processes. ``retain_freed_memory`` first tunes glibc's ``malloc`` for this process
    (:func:`mann_torch.runner.allocator.retain_freed_memory`, irreversible);
    ``machine["malloc_retains_freed_memory"]`` records whether that tuning was applied here.
    ``peers`` (default :data:`PEERS`; empty: no section (e)) at ``peer_batches``. ``command``: how
    it was run, kept with the date in ``result["meta"]``.
    """
    given = {
        "compile": compile,
        "repeats": repeats,
        "horizon": horizon,
        "batches": batches,
        "peer_batches": peer_batches,
        "peer_repeats": peer_repeats,
    }
    cfg = {**(QUICK if quick else FULL), **{k: v for k, v in given.items() if v is not None}}
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"--device {device!r}: not a torch device ({exc})") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {device}: expected cpu or cuda[:K], the devices the benchmark measures")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available here")
    outputs = cfg["horizon"] / BENCH_DT_OUT + 1  # every run records its outputs (simulate's cap)
    if not outputs <= MAX_OUTPUT_TIMES:
        raise ValueError(
            f"--horizon {cfg['horizon']:g}: expected at most {(MAX_OUTPUT_TIMES - 1) * BENCH_DT_OUT:g} s "
            f"(the runs record every {BENCH_DT_OUT:g} s, at most {MAX_OUTPUT_TIMES:,} output times)"
        )
    if threads is not None:
        torch.set_num_threads(int(threads))
    tuned = allocator.retain_freed_memory() if retain_freed_memory else False
    say = progress or (lambda s: None)
    result = {
        "meta": {
            "command": command or "run_benchmark()",
            "date": datetime.date.today().isoformat(),
            "probe_start": quiet_probe(),
        },
        "machine": {
            "platform": platform.platform(),
            "processor": _cpu_model(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "device": str(dev),
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES"),
            "malloc_retains_freed_memory": tuned,
        },
        "settings": {
            "quick": quick,
            "rtol": RTOL,
            "atol": ATOL,
            "dt_out": BENCH_DT_OUT,
            "record": "minimal",
            **cfg,
        },
    }
    say("solo run: SciPy, torchdiffeq, fast" + (", fast compiled" if cfg["compile"] else ""))
    result["solo"] = bench_solo(cfg["horizon"], cfg["repeats"], dev, cfg["compile"])
    batch_compile = cfg["compile"] if batch_compile is None else bool(batch_compile)
    result["settings"]["batch_compile"] = batch_compile
    scipy = (result["solo"]["scipy_s"], say, result["solo"]["scipy_solve_s"])
    say(f"batches {list(cfg['batches'])} (fast solver, eager)")
    result["batch"] = bench_batch(cfg["batches"], cfg["horizon"], cfg["repeats"], dev, False, *scipy)
    big = [B for B in cfg["batches"] if B >= BATCH_LAST_MIN]
    if batch_compile and big:
        say(f"batches {big} (fast solver, compiled)")
        result["batch_compiled"] = bench_batch(big, cfg["horizon"], cfg["repeats"], dev, True, *scipy)
        grouped = [B for B in big if B > STEP_GROUP]
        if grouped:
            say(f"batches {grouped} (fast solver, compiled, a step per group of plants)")
            result["batch_compiled_per_group"] = bench_batch(
                grouped, cfg["horizon"], cfg["repeats"], dev, True, *scipy, step_control="per_group"
            )
    say("scaling with n and N")
    result["scaling"] = bench_scaling(cfg["orders"], cfg["hidden"], dev, cfg["max_state"])
    peers = PEERS if peers is None else tuple(peers)
    result["settings"]["peers"] = list(peers)
    if peers and cfg["peer_batches"]:
        say(f"peers at B = {list(cfg['peer_batches'])}")
        result["peers"] = bench_peers(
            cfg["peer_batches"],
            cfg["horizon"],
            cfg["peer_repeats"],
            dev,
            peers,
            say,
        )
    comp = {"enabled": cfg["compile"]}
    if cfg["compile"]:
        comp["solo_first_call_s"] = result["solo"]["variants"]["fast_compiled"]["first_call_s"]
    if batch_compile:
        comp["batch_compile_or_load_s"] = {
            r["B"]: r["compile_or_load_s"] for r in result.get("batch_compiled", [])
        }
    if cfg["compile"] or batch_compile:
        comp["cache_dir"] = os.environ.get("TORCHINDUCTOR_CACHE_DIR", "default (torch's temp dir)")
    compile_cache = cfg["compile"] if compile_cache is None else bool(compile_cache)
    result["settings"]["compile_cache"] = compile_cache
    if compile_cache and dev.type == "cpu":
        say("the compiled solo path's first call, in fresh processes: cold, warm, from the cache sent")
        comp["first_call"] = bench_compile_cache(cfg["horizon"])
    result["compile"] = comp
    result["meta"]["probe_end"] = quiet_probe()
    return result


def _sci(v) -> str:
    return "-" if v is None else f"{v:.1e}"


def _mb(b) -> str:
    return f"{b / 2**20:.0f} MiB"


def format_table(r: dict) -> str:
    """The results as a readable plain-text report."""
    m, s = r["machine"], r["settings"]
    lines = [
        f"mann-torch bench  ({m['processor']}, {m['cpu_count']} CPUs, torch {m['torch']}, "
        f"{m['torch_threads']} torch thread(s), device {m['device']})",
        f"dopri5 rtol={s['rtol']:g} atol={s['atol']:g}, outputs every {s['dt_out']} s, "
        f"median of {s['repeats']} repeat(s){', quick' if s['quick'] else ''}; malloc: "
        + (
            "tuned (retain_freed_memory)"
            if m.get("malloc_retains_freed_memory")
            else f"GLIBC_TUNABLES={m['glibc_tunables']}"
            if m.get("glibc_tunables")
            else "glibc defaults"
        ),
    ]
    meta = r.get("meta", {})
    if "probe_start" in meta and "probe_end" in meta:
        a, b = meta["probe_start"], meta["probe_end"]
        lines.append(
            f"quietness (quiet_probe), start / end: one 4096-plant state copy {a['state_copy_us']:.0f} / "
            f"{b['state_copy_us']:.0f} us"
        )
    lines.append("")
    so = r["solo"]
    lines += [
        f"(a) one {so['horizon_s']:g} s scenario-1 MANN run, identical initial weights",
        f"    {'path':<16}{'solve [s]':>10}{'rhs evals':>11}{'us/eval':>9}{'x SciPy':>9}{'max|de1|':>10}"
        f"{'integrate [s]':>15}{'x SciPy':>9}",
        f"    {'SciPy RK45':<16}{so['scipy_s']:>10.3f}{so['scipy_nfe']:>11d}{so['scipy_us_per_eval']:>9.1f}"
        f"{1.0:>9.2f}{'':>10}{so['scipy_solve_s']:>15.3f}{1.0:>9.2f}",
    ]
    for name, v in so["variants"].items():
        lines.append(
            f"    {name:<16}{v['solve_s']:>10.3f}{v['nfe']:>11d}{v['us_per_eval']:>9.1f}"
            f"{v['ratio_to_scipy']:>9.2f}{_sci(v['max_abs_e1_minus_scipy']):>10}"
            f"{v['integrate_s']:>15.3f}{v['integrate_ratio_to_scipy']:>9.2f}"
        )
    lines.append(
        f"    (solve: end to end, the signals at the 0.01 s outputs included "
        f"(SciPy's: {so['scipy_outputs_s'] * 1e3:.1f} ms); integrate: without them, on both sides)"
    )
    lines += [
        "",
        "(b) batches, one solve each (fast solver, eager"
        + (", then compiled" if r.get("batch_compiled") else "")
        + (", then compiled per group" if r.get("batch_compiled_per_group") else "")
        + "; x SciPy loop: SciPy's solo time / per-run time (end to end; integrate: solve alone), "
        "one process)",
        f"    {'B':>6}{'total [s]':>11}{'per run [ms]':>14}{'us/plant/eval':>15}{'x SciPy loop':>14}"
        f"{'peak mem':>11}{'integrate: us':>15}{'x loop':>8}  path",
    ]
    for row in r["batch"] + r.get("batch_compiled", []) + r.get("batch_compiled_per_group", []):
        sp, spi = row["speedup_vs_scipy_loop"], row.get("speedup_vs_scipy_loop_integrate")
        lines.append(
            f"    {row['B']:>6}{row['total_s']:>11.2f}{row['per_run_s'] * 1e3:>14.3f}"
            f"{row['us_per_plant_eval']:>15.3f}{(f'{sp:.1f}' if sp else '-'):>14}"
            f"{_mb(row['peak_memory_bytes']):>11}"
            f"{row.get('us_per_plant_eval_integrate', float('nan')):>15.3f}"
            f"{(f'{spi:.1f}' if spi else '-'):>8}"
            f"  {row.get('path', '')}"
        )
    sc = r["scaling"]
    lines += [
        "",
        "(c) cost per evaluation against state size (fast solver, eager, one plant)",
        f"    {'n':>3}{'N':>5}{'D':>10}{'rhs [us]':>11}{'stepper [us]':>14}{'us/eval':>10}",
    ]
    for p in sc["points"]:
        lines.append(
            f"    {p['n']:>3}{p['N']:>5}{p['D']:>10d}{p['rhs_us']:>11.1f}{p['stepper_us']:>14.1f}"
            f"{p['us_per_eval']:>10.1f}"
        )
    for p in sc["skipped"]:
        why = p["error"] if "error" in p else f"state above {s['max_state']:,}"
        lines.append(f"    {p['n']:>3}{p['N']:>5}{p['D']:>10d}  skipped ({why})")
    if "exponent" in sc:
        lines.append(
            f"    fitted exponent of cost vs D: {sc['exponent']:.2f}"
            + (f" (D >= 5000: {sc['exponent_large_D']:.2f})" if "exponent_large_D" in sc else "")
        )
    c = r["compile"]
    lines += ["", "(d) compilation"]
    if c["enabled"]:
        v = so["variants"]["fast_compiled"]
        lines.append(
            f"    solo: first call {v['first_call_s']:.1f} s (compile or cache load {v['compile_s']:.1f} s)"
        )
    if c.get("batch_compile_or_load_s"):
        lines.append(
            "    batches, compile or cache load (first whole run less the median): "
            + ", ".join(f"B={b}: {t:.1f} s" for b, t in c["batch_compile_or_load_s"].items())
        )
    fc = c.get("first_call")
    if fc:
        lines.append(
            f"    solo, first call in a fresh process ({fc['horizon_s']:g} s run): cold cache "
            f"{fc['cold_s']:.1f} s, warm cache on disk {fc['warm_disk_s']:.1f} s, empty cache with the "
            f"cold run's cache loaded ({fc['sent_bytes'] / 2**20:.1f} MiB) "
            f"{fc['warm_sent_s']:.1f} s"
        )
    if not c["enabled"] and not c.get("batch_compile_or_load_s"):
        lines.append("    not compiled (use --compile)")
    pe = r.get("peers")
    if pe:
        lines += [
            "",
            "(e) peers on the same stacked right-hand side, output at the change times only "
            f"(torchode: {pe['torchode']}); s per plant, x SciPy loop",
        ]
        for kind, k in pe["kinds"].items():
            lines.append(f"    {kind} (SciPy loop: {k['scipy_per_plant_s'] * 1e3:.1f} ms per plant)")
            lines.append(
                f"    {'B':>6}  {'peer':<16}{'total [s]':>11}{'per plant [ms]':>16}{'evals':>8}"
                f"{'us/plant/eval':>15}{'x SciPy':>9}{'max|dy|':>10}"
            )
            for row in k["rows"]:
                lines.append(
                    f"    {row['B']:>6}  {row['peer']:<16}{row['total_s']:>11.2f}"
                    f"{row['per_plant_s'] * 1e3:>16.3f}"
                    f"{row['nfe']:>8d}{row['us_per_plant_eval']:>15.3f}{row['speedup_vs_scipy_loop']:>9.1f}"
                    f"{_sci(row['max_abs_diff_vs_first']):>10}"
                )
    return "\n".join(lines)


def peer_list(text: str) -> list[str]:
    """The peers named in ``text`` (comma-separated from :data:`PEERS`, or ``none``).

    Raises
    ------
    ValueError
        Naming the unknown peers.
    """
    if text == "none":
        return []
    peers = text.split(",")
    unknown = [p for p in peers if p not in PEERS]
    if unknown:
        raise ValueError(f"unknown peer(s) {unknown}; expected some of {list(PEERS)} or none")
    if len(set(peers)) < len(peers):
        raise ValueError(f"expected each peer once, got {text!r}")
    return peers


if __name__ == "__main__":  # python -m mann_torch.runner.bench: the command's arguments (cli.py)
    from .cli import main

    raise SystemExit(main(["bench", *sys.argv[1:]]))

r"""What a config will cost, estimated before anything is allocated, and the refusal of what cannot fit.

The closed loop's state has ``D`` entries (:attr:`mann_torch.layout.StateLayout.D`); it grows with
the hidden units ``N`` and, since every network's input ``x_tilde_k`` holds all earlier networks'
weights, at least as ``2^n`` with the plant order. A solve of ``B`` plants over ``T`` output times
holds, in float64 (8 bytes per value):

* the recorded signals: ``T B R`` values, ``R`` the values recorded per plant and output time at
  the solve's record level (:func:`row_values`);
* the solver's working set: the output rows of one segment (``max_segment / dt_out`` rows) and
  about ``SOLVER_COPIES`` copies of the state (stages, error estimate, interpolation, the
  right-hand side's temporaries): ``(rows + SOLVER_COPIES) B D``;
* the recorder's temporaries: the network inputs of up to ``RECORD_POINTS`` plant-times at
  once, each about a state long: ``RECORDER_COPIES min(RECORD_POINTS, rows B) D``.

:func:`check_memory` compares the sum with the memory available (``MemAvailable`` on Linux, or an
explicit limit: ``--max-memory``) and refuses with the bytes needed and the key to change. The
number of output times is capped at ``MAX_OUTPUT_POINTS`` (a work bound: each is recorded), and a
fixed-step method's evaluations (stages x steps) must fit ``solver.max_nfe``, as must the
evaluations torchdiffeq's segments need at the least (``SEGMENT_EVALUATIONS`` per ``odeint`` call:
its initial step selection and one step).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
from dataclasses import dataclass

from ..controller import input_sizes
from ..errors import ConfigError
from ..layout import StateLayout
from ..solve.options import MAX_OUTPUT_TIMES, Chunking, check_output_count, output_count
from .config import ExperimentConfig

__all__ = [
    "Estimate",
    "available_memory",
    "parse_size",
    "format_bytes",
    "output_points",
    "state_layout",
    "row_values",
    "estimate_solve",
    "check_memory",
    "check_work",
    "dominant_key",
    "MAX_OUTPUT_POINTS",
]

#: Most output times of one solve (``horizon / dt_out``): the library's cap, one for both.
MAX_OUTPUT_POINTS = MAX_OUTPUT_TIMES
#: State-sized arrays the solvers and the right-hand side hold besides the output rows.
SOLVER_COPIES = 24
#: Plant-times the recorder evaluates at once (the default :class:`~mann_torch.Chunking`), and the
#: state-sized temporaries per plant-time (the concatenated network input and its products).
RECORD_POINTS = Chunking().record_points
RECORDER_COPIES = 2
#: Right-hand-side evaluations per step of each fixed-step method, at the least: the Adams methods
#: evaluate once per step (the implicit one at least once more to correct), after a few rk4 steps.
_FIXED_STAGES = {"euler": 1, "midpoint": 2, "heun3": 3, "rk4": 4, "explicit_adams": 1, "implicit_adams": 2}
#: Right-hand-side evaluations an adaptive torchdiffeq call makes at the least: two to select the
#: initial step, one stage of a step (dopri5 makes 2 + 6).
SEGMENT_EVALUATIONS = 3
#: Right-hand-side evaluations the fast dopri5 makes per interval between changes at the least:
#: the derivative at its start and one step of six stages.
FAST_INTERVAL_EVALUATIONS = 7
_BYTES = 8  # float64


def format_bytes(n: float) -> str:
    """``n`` bytes as ``"3.4 GB"`` (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB", "EB"):
        if abs(n) < 1000 or unit == "EB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.3g} EB"  # pragma: no cover


def parse_size(text: str) -> int:
    """``"8G"``, ``"512MB"``, ``"2.5GiB"`` or a plain byte count as bytes.

    Raises
    ------
    ConfigError
        (key ``--max-memory``) for anything else.
    """
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([kKMGT]?)(i?)B?\s*", str(text))
    if not m:
        raise ConfigError(
            f"--max-memory: expected a size like 8G, 512MB or 2.5GiB, got {text!r}", key="--max-memory"
        )
    base = 1024 if m.group(3) else 1000
    power = " kMGT".index(m.group(2).replace("K", "k") or " ")
    value = float(m.group(1)) * base**power
    if not value > 0:
        raise ConfigError(f"--max-memory: expected a size > 0, got {text!r}", key="--max-memory")
    return int(value)


def _read_int(path: str) -> int | None:
    try:
        with open(path) as fh:
            text = fh.read().strip()
        return None if text in ("", "max") else int(text)
    except (OSError, ValueError):
        return None


def available_memory() -> int | None:
    """Bytes this process may still allocate, or ``None`` when unknown (no limit is enforced).

    The least of: ``MemAvailable`` of ``/proc/meminfo`` (Linux; else the physical memory), the
    control group's limit less its usage (cgroup v2 ``memory.max``, v1 ``memory.limit_in_bytes``:
    a container's share), and the address-space limit (``ulimit -v``) less this process's size.
    """
    candidates = []
    with contextlib.suppress(OSError, ValueError, IndexError), open("/proc/meminfo") as fh:
        candidates += [int(line.split()[1]) * 1024 for line in fh if line.startswith("MemAvailable:")]
    if not candidates:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            candidates.append(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        limit, usage = _read_int(limit_file), _read_int(usage_file)
        if limit is not None and limit < 2**60:
            candidates.append(max(0, limit - (usage or 0)))
    with contextlib.suppress(ImportError, OSError, ValueError):  # no limit we can read: none counted
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/statm") as fh:
                size = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
            candidates.append(max(0, soft - size))
    return min(candidates) if candidates else None


def output_points(cfg: ExperimentConfig, n_changes: int = 0) -> int:
    """Output times of a solve: the grid ``0, dt_out, ..., horizon`` plus the change times."""
    return output_count(cfg.horizon, cfg.solver.dt_out, n_changes)


def _count(n: float) -> str:
    """A count for a message: with thousands separators up to a trillion, then as ``3e+300``."""
    if not math.isfinite(n):
        return "more than 1e+308"
    if n < 10**12:
        return f"{n:,}"
    try:
        return f"{float(n):.3g}"
    except OverflowError:  # an integer beyond floating point
        return "more than 1e+308"


def state_layout(cfg: ExperimentConfig, name: str, n: int) -> StateLayout | None:
    """The state layout controller ``name`` of ``cfg`` will have for a plant of order ``n``,
    without building it; ``None`` when the state would exceed ``2^64`` entries (``n > 64``)."""
    if n > 64:
        return None
    c = cfg.constants_for(name)
    memory = cfg.controllers[name].memory
    sizes = input_sizes(n, [c["N"]] * n)
    return StateLayout.build(n, [(m, c["N"], c["n_s"] if memory == "dynamic" else 0) for m in sizes])


def row_values(layout: StateLayout, record: str) -> int:
    """Values recorded per plant and output time (``Trajectory`` at level ``record``)."""
    n = layout.n
    values = 8 * n + 1  # x, x_d, e, K, h_hat, three norms (n each), u
    for st in layout.steps:
        if not st.has_weights:
            continue
        if record != "minimal":
            values += 3 * st.N + 1 + max(st.n_s, 1)  # q, M_r, W_hat, z
        if record == "full":
            values += (st.m + 1) * st.N + st.N * st.n_s  # V_hat, mu
    if record == "full":
        values += layout.D  # the state itself
    return values


@dataclass
class Estimate:
    """Bytes one solve needs, by part, and the sizes they come from."""

    n: int
    D: int
    T: int
    batch: int
    signals: int
    solver: int
    recorder: int

    @property
    def total(self) -> int:
        return self.signals + self.solver + self.recorder


def estimate_solve(layout: StateLayout, cfg: ExperimentConfig, T: int, batch: int, record: str) -> Estimate:
    """The memory of one solve of ``batch`` plants with ``layout`` over ``T`` output times
    (the module docstring's model)."""
    s = cfg.solver
    rows = T if s.max_segment is None else min(T, int(s.max_segment / s.dt_out) + 2)
    D = layout.D
    return Estimate(
        n=layout.n,
        D=D,
        T=T,
        batch=batch,
        signals=_BYTES * T * batch * row_values(layout, record),
        solver=_BYTES * (rows + SOLVER_COPIES) * batch * D,
        recorder=_BYTES * RECORDER_COPIES * min(RECORD_POINTS, rows * batch) * D,
    )


def check_work(cfg: ExperimentConfig, T: int, n_changes: int = 0) -> None:
    """Refuse a solve with more than ``MAX_OUTPUT_POINTS`` output times, or one whose evaluations
    certainly exceed ``solver.max_nfe`` (it would stop there anyway, after the work): a fixed-step
    method's stages x steps, the fast solver's restarts at the changes (x
    ``FAST_INTERVAL_EVALUATIONS``), or torchdiffeq's segments (``horizon / max_segment`` calls plus
    one per change) x ``SEGMENT_EVALUATIONS``."""
    check_output_count(
        T, cfg.horizon, cfg.solver.dt_out, key="solver.dt_out", span_name="horizon", shorten="horizon"
    )
    s = cfg.solver
    stages = _FIXED_STAGES.get(s.method)
    if stages is not None and s.step_size is not None and s.max_nfe is not None:
        steps = cfg.horizon / s.step_size
        nfe = stages * math.ceil(steps) if math.isfinite(steps) else math.inf
        if nfe > s.max_nfe:
            raise ConfigError(
                f"solver.step_size: {s.method} with step {s.step_size:g} over {cfg.horizon:g} s takes "
                f"{_count(nfe)} right-hand-side evaluations, more than solver.max_nfe = "
                f"{_count(s.max_nfe)}; raise solver.step_size (or solver.max_nfe)",
                key="solver.step_size",
            )
    if s.solver == "fast" and s.max_nfe is not None and n_changes * FAST_INTERVAL_EVALUATIONS > s.max_nfe:
        raise ConfigError(
            f"solver.max_nfe: {n_changes:,} plant changes make as many solver restarts of at least "
            f"{FAST_INTERVAL_EVALUATIONS} right-hand-side evaluations each, more than solver.max_nfe = "
            f"{s.max_nfe:,}; fewer changes (a longer changes.period) or raise solver.max_nfe",
            key="solver.max_nfe",
        )
    if stages is None and s.solver == "torchdiffeq" and s.max_segment is not None and s.max_nfe is not None:
        calls = math.ceil(cfg.horizon / max(s.max_segment, s.dt_out)) + n_changes
        if calls * SEGMENT_EVALUATIONS > s.max_nfe:
            raise ConfigError(
                f"solver.max_nfe: {cfg.horizon:g} s in segments of at most {s.max_segment:g} s are "
                f"{calls:,} torchdiffeq calls of at least {SEGMENT_EVALUATIONS} right-hand-side evaluations "
                f"each, more than solver.max_nfe = {s.max_nfe:,}; raise solver.max_nfe or "
                "solver.max_segment, or use solver.solver: fast (one call per interval)",
                key="solver.max_nfe",
            )


def check_memory(need: int, limit: int | None, what: str, key: str, *, hint: str = "") -> None:
    """Refuse (``ConfigError`` naming ``key``) when ``need`` bytes exceed ``limit`` (``None``: no limit).

    ``what`` says what the bytes are for, ``hint`` what to change.
    """
    if limit is not None and need > limit:
        raise ConfigError(
            f"{key}: {what} needs about {format_bytes(need)}, more than the {format_bytes(limit)} "
            f"available{hint}",
            key=key,
        )


def dominant_key(
    cfg: ExperimentConfig, name: str, est: Estimate, *, batch_key: str | None = None
) -> tuple[str, str]:
    """The config key to change for an estimate that does not fit, and a hint naming its value:
    the output spacing where the recorded signals dominate, else ``batch_key`` for a batch, else
    the hidden units of controller ``name``."""
    if est.signals >= est.solver + est.recorder:
        return "solver.dt_out", (
            f"; {est.T:,} output times x {est.batch:,} plant(s): raise solver.dt_out (now "
            f"{cfg.solver.dt_out:g}) or shorten horizon ({cfg.horizon:g})"
        )
    if batch_key is not None and est.batch > 1:
        return batch_key, f"; {est.batch:,} plants of {est.D:,} state entries in one solve: lower {batch_key}"
    key = f"controllers.{name}.N" if cfg.controllers[name].N is not None else "constants.N"
    order = f" and plant order n = {est.n}" if est.n > 2 else ""
    also = " (or the plant order)" if est.n > 2 else ""
    return key, (
        f"; a state of {est.D:,} entries for controller {name!r} (N = {cfg.constants_for(name)['N']}"
        f"{order}): lower {key}{also}"
    )

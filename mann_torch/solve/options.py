"""The options of :func:`~mann_torch.simulate`, checked once into a frozen :class:`SolveOptions`.

Every option is validated here, before anything is built or solved (the way torchdiffeq's
``_check_inputs`` does it), so the solve path itself carries no checks. :class:`Chunking` holds the
memory knobs of the recorder and of the fast solver's output stream.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from .._util import (
    ADAPTIVE_METHODS,
    FIXED_METHODS,
    MAX_FIXED_STEPS,
    check_fixed_steps,
    check_t_span,
    physical_memory,
)
from ..errors import ConfigError
from .trajectory import RECORD_LEVELS

__all__ = [
    "SolveOptions",
    "Chunking",
    "check_options",
    "SOLVERS",
    "RHS_CHOICES",
    "STEP_CONTROLS",
    "ADAPTIVE_METHODS",
    "FIXED_METHODS",
    "RECORD_LEVELS",
    "MAX_OUTPUT_TIMES",
    "MAX_FIXED_STEPS",
    "output_count",
    "check_output_count",
    "check_work",
]

SOLVERS = ("torchdiffeq", "fast")
RHS_CHOICES = ("auto", "reference", "stacked")
#: The fast solver's step-size control of a batch (:func:`~mann_torch.solve.dopri5.dopri5`)
STEP_CONTROLS = ("shared", "per_plant", "per_group")
#: Most output times of one solve (each is recorded): 3,000 times the paper's 3,001, as the CLI's.
MAX_OUTPUT_TIMES = 10_000_000
#: State-sized arrays a solve holds besides its output rows (stages, error estimate, interpolation,
#: the right-hand side's temporaries), for the memory estimate of :func:`check_work`.
SOLVER_COPIES = 24


@dataclass(frozen=True)
class Chunking:
    """How much the solve holds in memory at once (throughput against memory).

    Attributes
    ----------
    record_points:
        (output time, batch element) pairs the recorder evaluates at once: bounded temporaries for
        big batches, and long enough rows for its kernels.
    chunk_bytes:
        Bytes of output rows the fast solver holds at once (its stream's chunk buffer).
    stage_bytes:
        Bytes of checked rows staged for the recorder when the fast solver's chunks are small
        (fewer than ``record_points`` pairs): they are recorded together, since the recorder's
        cost per call hardly grows with its rows.
    """

    record_points: int = 8192
    chunk_bytes: int = 64 * 2**20
    stage_bytes: int = 32 * 2**20

    def __post_init__(self):
        for name in ("record_points", "chunk_bytes", "stage_bytes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ConfigError(
                    f"chunking.{name}: expected an integer >= 1, got {v!r}", key=f"chunking.{name}"
                )

    @staticmethod
    def plants(y) -> int:
        """Batch elements in a state (or a row of states) ``(*batch, D)``."""
        return max(1, y.numel() // max(y.shape[-1], 1))

    def record_rows(self, y) -> int:
        """Output times the recorder evaluates at once for states like ``y`` (``record_points`` pairs)."""
        return max(1, self.record_points // self.plants(y))

    def chunk_rows(self, y, rows_per_segment: int | None) -> int:
        """Output rows per chunk of the fast solver's stream for states like ``y``: at most ``chunk_bytes``
        and ``rows_per_segment``, a multiple of the recorder's chunk where larger."""
        cap = max(1, self.chunk_bytes // max(1, y.numel() * y.element_size()))
        if rows_per_segment is not None:
            cap = min(cap, rows_per_segment)
        step = self.record_rows(y)
        return cap if cap <= step else cap // step * step

    def stage_rows(self, y, C: int, T: int) -> int:
        """Rows of checked chunks (``C`` rows each, ``T`` in the interval) staged for the recorder: one
        recorder chunk, at most ``stage_bytes``; 0 where that would not merge two chunks."""
        S = min(T, self.record_rows(y), max(1, self.stage_bytes // max(1, y.numel() * y.element_size())))
        return S if S >= 2 * C else 0


@dataclass(frozen=True)
class SolveOptions:
    """The checked options of one :func:`~mann_torch.simulate` call (see its docstring)."""

    t0: float
    t1: float
    dt_out: float
    method: str
    rtol: float
    atol: float
    step_size: float | None
    max_segment: float | None
    record: str
    max_abs_state: float
    solver: str
    compile: bool
    max_nfe: int | None
    max_wall_s: float | None
    rhs: str
    chunking: Chunking
    step_control: str = "shared"

    @property
    def fixed_step(self) -> bool:
        return self.method in FIXED_METHODS

    @property
    def first_step(self) -> float | None:
        """The first step of an adaptive method (``step_size``), or ``None``."""
        return None if self.fixed_step else self.step_size

    def torchdiffeq_options(self) -> dict:
        """``options`` for ``torchdiffeq.odeint``."""
        if self.step_size is None:
            return {}
        return {"step_size" if self.fixed_step else "first_step": self.step_size}


def _positive(value, name: str, *, allow_none: bool = False, integer: bool = False):
    if value is None and allow_none:
        return None
    kind = "an integer" if integer else "a number"
    tail = " or None" if allow_none else ""
    ok_type = isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool)
    if not ok_type or not math.isfinite(value) or not value > 0:
        raise ConfigError(f"{name}: expected {kind} > 0{tail}, got {value!r}", key=name)
    return int(value) if integer else float(value)


def check_options(
    t_span,
    *,
    dt_out,
    method,
    rtol,
    atol,
    step_size,
    max_segment,
    record,
    max_abs_state,
    solver,
    compile,
    max_nfe,
    max_wall_s,
    rhs,
    chunking,
    step_control="shared",
) -> SolveOptions:
    """Validate :func:`~mann_torch.simulate`'s options (one :class:`ConfigError` naming the first bad one)."""
    t0, t1 = check_t_span(t_span)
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
    if step_control not in STEP_CONTROLS:
        raise ConfigError(
            f"step_control: expected one of {STEP_CONTROLS}, got {step_control!r}", key="step_control"
        )
    if step_control != "shared" and solver != "fast":
        raise ConfigError(
            f"step_control: {step_control!r} needs solver='fast' (torchdiffeq steps the batch together)",
            key="step_control",
        )
    dt_out = _positive(dt_out, "dt_out")
    max_segment = _positive(max_segment, "max_segment", allow_none=True)
    if method in FIXED_METHODS and step_size is None:
        raise ConfigError(
            f"step_size: method {method!r} is fixed-step and needs step_size > 0, got None", key="step_size"
        )
    step_size = _positive(step_size, "step_size", allow_none=True)
    rtol, atol = _positive(rtol, "rtol"), _positive(atol, "atol")
    max_abs_state = _positive(max_abs_state, "max_abs_state")
    max_nfe = _positive(max_nfe, "max_nfe", allow_none=True, integer=True)
    max_wall_s = _positive(max_wall_s, "max_wall_s", allow_none=True)
    chunking = Chunking() if chunking is None else chunking
    if not isinstance(chunking, Chunking):
        raise ConfigError(
            f"chunking: expected a mann_torch.Chunking, got {type(chunking).__name__}", key="chunking"
        )
    return SolveOptions(
        t0,
        t1,
        dt_out,
        method,
        rtol,
        atol,
        step_size,
        max_segment,
        record,
        max_abs_state,
        solver,
        compile,
        max_nfe,
        max_wall_s,
        rhs,
        chunking,
        step_control,
    )


def output_count(span: float, dt_out: float, n_changes: int = 0) -> int | float:
    """Output times of a solve over ``span`` seconds: the grid ``0, dt_out, ..., span``, its end and
    the ``n_changes`` change times (``inf`` where ``span / dt_out`` leaves a float's range)."""
    ratio = span / dt_out
    return math.floor(ratio + 1e-9) + 2 + n_changes if math.isfinite(ratio) else math.inf


def check_output_count(
    T,
    span: float,
    dt_out: float,
    *,
    key: str = "dt_out",
    span_name: str = "(t_end - t_start)",
    shorten="t_span",
) -> None:
    """Refuse more than :data:`MAX_OUTPUT_TIMES` output times, before the grid is built: the one cap of
    :func:`~mann_torch.simulate` and of the runner's config checks (``key`` the option to raise,
    ``span_name`` and ``shorten`` what the span is called where the check is made)."""
    if T > MAX_OUTPUT_TIMES:
        count = f"{T:.3g}" if math.isfinite(T) else "more than 1e+308"  # span / dt_out beyond a float
        raise ConfigError(
            f"{key}: {span_name} / dt_out = {span:g} / {dt_out:g} gives {count} output times, more than "
            f"{MAX_OUTPUT_TIMES:,} (each is recorded); raise {key} or shorten {shorten}",
            key=key,
        )


def check_work(opts: SolveOptions, *, n_changes: int, plants: int, D: int, n: int, itemsize: int) -> None:
    """Refuse, before anything is allocated, a solve whose work or memory cannot be done.

    * more than ``MAX_OUTPUT_TIMES`` output times (``dt_out``);
    * a fixed-step method whose evaluations (stages x steps) exceed ``max_nfe`` -- it would stop
      there anyway, after the work -- or, with no budget, more than ``MAX_FIXED_STEPS`` steps
      (``step_size``);
    * a solve of ``plants`` plants with ``D`` state entries whose recorded signals (at least the
      ``8 n + 1`` values of the minimal level per plant and output time) and solver working set
      (one segment's output rows and ``SOLVER_COPIES`` copies of the state) exceed the machine's
      physical memory (``x0``: the batch).

    Each is a :class:`ConfigError` naming the option, the figure and the limit.
    """
    span = opts.t1 - opts.t0
    T = output_count(span, opts.dt_out, n_changes)
    check_output_count(T, span, opts.dt_out)
    if opts.fixed_step:
        check_fixed_steps(opts.method, opts.step_size, span, opts.max_nfe)
    rows = T if opts.max_segment is None else min(T, int(opts.max_segment / opts.dt_out) + 2)
    need = itemsize * plants * (T * (8 * n + 1) + (rows + SOLVER_COPIES) * D)
    limit = physical_memory()
    if limit is not None and need > limit:
        raise ConfigError(
            f"x0: a solve of {plants:,} plants with {D:,} state entries each over {T:,} output times needs "
            f"at least {need / 1e9:.3g} GB, more than the {limit / 1e9:.3g} GB of this machine's memory; "
            "solve fewer plants at a time (a smaller batch, or chunks of it) or fewer output times",
            key="x0",
        )

"""Small internal helpers: argument checking and tensor conversion."""

from __future__ import annotations

import math
import numbers
import os
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .errors import ConfigError, ShapeError

DEFAULT_DTYPE = torch.float64

#: The dtypes of the modules' constants and state (the paper's laws in half precision do not
#: integrate; an integer dtype would truncate the constants: ``Constant(0.1)`` to 0).
FLOAT_DTYPES = (torch.float32, torch.float64)


def check_float_dtype(dtype, name: str = "dtype") -> torch.dtype:
    """``dtype`` if it is one of :data:`FLOAT_DTYPES`, else a :class:`ConfigError` naming ``name``: the
    rule of every module (controller, plants, references, noise, changes), since a closed loop needs
    them all in one of these dtypes."""
    if dtype not in FLOAT_DTYPES:
        raise ConfigError(
            f"{name}: expected one of {[str(d) for d in FLOAT_DTYPES]}, got {dtype!r}", key=name
        )
    return dtype


def check_device(device: Any) -> torch.device:
    """``device`` as a ``torch.device`` that exists here; else a :class:`ConfigError` naming
    ``device`` (not torch's parse error, or its assertion that CUDA is not compiled in)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(
            f"device: expected a torch device such as 'cpu' or 'cuda', got {device!r}", key="device"
        ) from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"device: expected 'cpu' (this machine has no CUDA device), got {device!r}", key="device"
        )
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(
            f"device: expected a CUDA device index below {torch.cuda.device_count()}, got {device!r}",
            key="device",
        )
    return dev


def as_tensor(value: Any, name: str, *, dtype=None, device=None, positive=False, nonnegative=False) -> Tensor:
    """Convert a scalar or array-like design constant to a tensor, checking its sign.

    A constant may be a Python number (a 0-dim tensor results) or a tensor whose shape
    broadcasts against the batch shape ``(*batch,)`` of the simulation.
    """
    if device is not None:
        device = check_device(device)
    if torch.device(device or "cpu").type == "meta" or (isinstance(value, Tensor) and value.is_meta):
        raise ConfigError(
            f"device: a constant on the meta device has no values to check ({name}); build the module on "
            "a device with values and convert it (.to('meta'))",
            key="device",
        )
    array_like = isinstance(value, (numbers.Real, Tensor, list, tuple)) or hasattr(value, "__array__")
    if isinstance(value, bool) or not array_like:
        raise ConfigError(f"{name}: expected a real number or a tensor, got {value!r}", key=name)
    t = torch.as_tensor(value, dtype=dtype or DEFAULT_DTYPE, device=device)
    if not torch.isfinite(t).all():
        raise ConfigError(f"{name}: expected finite values, got {value!r}", key=name)
    if positive and not (t > 0).all():
        raise ConfigError(f"{name}: expected a value > 0, got {value!r}", key=name)
    if nonnegative and not (t >= 0).all():
        raise ConfigError(f"{name}: expected a value >= 0, got {value!r}", key=name)
    return t


def physical_memory() -> int | None:
    """The machine's physical memory in bytes, or ``None`` when unknown: the bound above which an
    up-front estimate refuses a request that certainly cannot fit."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):  # pragma: no cover - not POSIX
        return None


def real_tensor(value: Any, name: str, *, dtype, device) -> Tensor:
    """``value`` (a tensor or array-like) as a real tensor in ``dtype`` on ``device``; ``None``,
    strings, objects, bool and complex values are refused by name (no silent cast: a complex
    value would lose its imaginary part)."""
    if isinstance(value, Tensor):
        kind = "complex" if value.is_complex() else "bool" if value.dtype == torch.bool else None
        if value.device.type == "meta":
            raise ConfigError(f"{name}: expected values, got a tensor on the meta device", key=name)
    else:
        try:
            arr = np.asarray(value)
        except Exception as exc:  # e.g. a ragged list
            raise ConfigError(f"{name}: expected real numbers, got {value!r:.80} ({exc})", key=name) from exc
        kind = None if arr.dtype.kind in "iuf" else "complex" if arr.dtype.kind == "c" else str(arr.dtype)
        if kind is not None and (value is None or isinstance(value, str)):
            kind = "None" if value is None else f"a string {value!r:.40}"
        value = arr
    if kind is not None:
        what = "complex numbers (the imaginary part would be lost)" if kind == "complex" else kind
        raise ConfigError(f"{name}: expected real numbers, got {what}", key=name)
    return torch.as_tensor(value, dtype=dtype, device=device)


def col(c: Tensor, dims: int = 1) -> Tensor:
    """A constant of shape ``()`` or ``(*batch,)`` made to broadcast against ``(*batch, k)``
    (``dims`` trailing axes: ``(*batch, k, l)`` for 2).

    0-dim constants (the common case) are returned as they are: no extra kernel in the hot path.
    """
    return c if c.dim() == 0 else c.reshape(c.shape + (1,) * dims)


def check_int(value: Any, name: str, *, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {value!r}", key=name)
    if value < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {value}", key=name)
    return int(value)


def check_shape(t: Tensor, expected_tail: tuple[int, ...], name: str) -> None:
    """Raise :class:`ShapeError` unless ``t.shape`` ends with ``expected_tail``."""
    k = len(expected_tail)
    if t.dim() < k or tuple(t.shape[t.dim() - k :]) != tuple(expected_tail):
        want = "(*batch, " + ", ".join(str(s) for s in expected_tail) + ")" if k else "(*batch,)"
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(t.shape)}")


def reject_unknown(kwargs: dict, where: str) -> None:
    if kwargs:
        names = ", ".join(sorted(kwargs))
        raise ConfigError(f"{where}: unknown keyword argument(s): {names}", key=sorted(kwargs)[0])


#: torchdiffeq's methods that simulate and tracking_cost accept (the solve layer re-exports them).
ADAPTIVE_METHODS = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")
FIXED_METHODS = ("euler", "midpoint", "heun3", "rk4", "explicit_adams", "implicit_adams")


def check_t_span(t_span: Any) -> tuple[float, float]:
    """``(t_start, t_end)`` as floats: two finite numbers with ``t_end > t_start`` (a string would
    unpack as digits, a bool as 0 or 1: both refused). One check for simulate and tracking_cost."""
    try:
        if isinstance(t_span, (str, bytes)) or len(t_span) != 2:
            raise TypeError
        if any(isinstance(v, bool) or getattr(v, "dtype", None) in (bool, torch.bool) for v in t_span):
            raise TypeError
        t0, t1 = (float(v) for v in t_span)
    except (TypeError, ValueError, RuntimeError):  # RuntimeError: a tensor of several values
        raise ConfigError(
            f"t_span: expected (t_start, t_end), two numbers, got {t_span!r}", key="t_span"
        ) from None
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise ConfigError(f"t_span: expected finite t_end > t_start, got {t_span!r}", key="t_span")
    return t0, t1


def check_seed(seed: Any, name: str = "seed") -> int:
    """``seed`` if it is an integer ``torch.Generator`` takes: ``[0, 2**64 - 1]``, not a bool."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**64:
        raise ConfigError(
            f"{name}: expected an integer in [0, 2**64 - 1] (the range of torch.Generator's seeds), got "
            f"{seed!r}",
            key=name,
        )
    return int(seed)


def check_broadcasts(t: Tensor, batch_shape: tuple, name: str) -> None:
    """Refuse a constant whose shape does not broadcast against ``batch_shape`` (else the solve fails
    with torch's broadcast message)."""
    try:
        torch.broadcast_shapes(t.shape, tuple(batch_shape))
    except RuntimeError:
        raise ConfigError(
            f"{name}: expected a shape that broadcasts against batch_shape {tuple(batch_shape)}, got "
            f"{tuple(t.shape)}",
            key=name,
        ) from None


#: Right-hand-side evaluations per step of the fixed-step methods (the Adams methods: one, at the least).
FIXED_STAGES = {"euler": 1, "midpoint": 2, "heun3": 3, "rk4": 4, "explicit_adams": 1, "implicit_adams": 1}
#: Most steps of a fixed-step method in one solve without an evaluation budget (``max_nfe=None``):
#: torchdiffeq builds the grid of a segment's steps in memory.
MAX_FIXED_STEPS = 10**9


def check_fixed_steps(
    method: str, step_size: float, span: float, max_nfe: int | None, name: str = "step_size"
) -> None:
    """Refuse a fixed-step solve over ``span`` seconds whose evaluations (stages x steps) exceed
    ``max_nfe`` -- it would stop there anyway, after the work -- or, with no budget, of more than
    ``MAX_FIXED_STEPS`` steps (``step_size``). One check for simulate and tracking_cost."""
    steps = math.ceil(span / step_size * (1 - 1e-12))
    evals = FIXED_STAGES[method] * steps
    if max_nfe is not None and evals > max_nfe:
        raise ConfigError(
            f"{name}: {method} with step {step_size:g} over {span:g} s takes {evals:.3g} "
            f"right-hand-side evaluations, more than max_nfe={max_nfe:,}; raise {name} "
            "(or max_nfe)",
            key=name,
        )
    if steps > MAX_FIXED_STEPS:
        raise ConfigError(
            f"{name}: {method} with step {step_size:g} over {span:g} s takes {steps:.3g} "
            f"steps, more than {MAX_FIXED_STEPS:.0e} (torchdiffeq holds a segment's grid in memory); "
            f"raise {name}",
            key=name,
        )


def first_non_finite(t: float, candidates):
    """``(t, what, component, flat batch index)`` of the first non-finite entry of ``(*batch, D)`` tensors."""
    for what, v in candidates:
        if v is None:
            continue
        bad = ~torch.isfinite(v.detach())
        if bool(bad.any()):
            D = v.shape[-1]
            flat = int(torch.nonzero(bad.reshape(-1))[0])
            return (t, what, flat % D, flat // D)
    return None

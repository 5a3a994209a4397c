"""Small internal helpers: argument checking and tensor conversion."""

from __future__ import annotations

import numbers
from typing import Any

import torch
from torch import Tensor

from .errors import ConfigError, ShapeError

DEFAULT_DTYPE = torch.float64


def as_tensor(value: Any, name: str, *, dtype=None, device=None, positive=False, nonnegative=False) -> Tensor:
    """Convert a scalar or array-like design constant to a tensor, checking its sign.

    A constant may be a Python number (a 0-dim tensor results) or a tensor whose shape
    broadcasts against the batch shape ``(*batch,)`` of the simulation.
    """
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

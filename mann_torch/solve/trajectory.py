"""``Trajectory``: the recorded solution of one (batched) closed-loop solve.

Every time series is time-first, ``(T, *batch, ...)``, as ``odeint`` returns them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError

__all__ = ["Trajectory", "RECORD_LEVELS"]

RECORD_LEVELS = ("minimal", "default", "full")


@dataclass
class Trajectory:
    r"""Recorded signals at the output times.

    Attributes
    ----------
    t: ``(T,)`` output times.
    x, x_d, e, K, h_hat: ``(T, *batch, n)`` -- state, desired states (``x_d[..., 0] = y_d``),
        errors ``e_k = x_k - x_{k,d}`` (of the plant's state, also under measurement noise, where the
        controller works with ``x + n(t)``), gains ``K_k`` and network outputs ``h_hat_k``.
    u: ``(T, *batch)`` -- plant input.
    W_hat_norm, V_hat_norm, mu_norm: ``(T, *batch, n)`` -- Frobenius norms (0 for absent state).
    q, M_r, z, W_hat: per step lists of ``(T, *batch, N)``, ``(T, *batch, N)``,
        ``(T, *batch, n_s)``, ``(T, *batch, N+1)``; an entry is ``None`` where the step
        has no such signal (known ``h_k``, memory off) or the record level omits it.
    V_hat, mu: per step ``(T, *batch, m_k+1, N)``, ``(T, *batch, N, n_s)`` (``record="full"`` only).
    state: ``(T, *batch, D)`` flat ODE state (``record="full"`` only).
    final_state: ``(*batch, D)`` -- the state at the last time reached; feed it to
        :meth:`ClosedLoop.load_state` to continue learning in a later solve.
    change_times: the abrupt-change times inside the horizon.
    nfe: right-hand-side evaluations (all segments, all batch elements at once).
    solve_time_s: wall time of the solve including output evaluation.
    record_time_s: the part of ``solve_time_s`` spent evaluating the recorded signals at the
        output times (the rest is integration).
    solver: ``method, rtol, atol, step_size``, ``solver`` (torchdiffeq or fast), ``compile``, ``rhs``
        (stacked or reference) and ``layout`` (``batch-last``: the fast solver's (D, B) columns; else
        ``batch-first``).
    complete: ``False`` for the partial trajectory attached to a :class:`SimulationError`.
    """

    t: Tensor
    x: Tensor
    x_d: Tensor
    e: Tensor
    u: Tensor
    K: Tensor
    h_hat: Tensor
    W_hat_norm: Tensor
    V_hat_norm: Tensor
    mu_norm: Tensor
    q: list = field(default_factory=list)
    M_r: list = field(default_factory=list)
    z: list = field(default_factory=list)
    W_hat: list = field(default_factory=list)
    V_hat: list = field(default_factory=list)
    mu: list = field(default_factory=list)
    state: Tensor | None = None
    final_state: Tensor | None = None
    change_times: list = field(default_factory=list)
    nfe: int = 0
    solve_time_s: float = 0.0
    record_time_s: float = 0.0
    solver: dict = field(default_factory=dict)
    complete: bool = True

    _SERIES = ("x", "x_d", "e", "u", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm", "state")
    _LISTS = ("q", "M_r", "z", "W_hat", "V_hat", "mu")

    @property
    def batch_shape(self) -> torch.Size:
        return self.u.shape[1:]

    @property
    def y(self) -> Tensor:
        """Plant output ``y = x_1``, ``(T, *batch)``."""
        return self.x[..., 0]

    @property
    def y_d(self) -> Tensor:
        """Reference ``y_d``, ``(T, *batch)``."""
        return self.x_d[..., 0]

    def select(self, *index) -> Trajectory:
        """One batch element or a sub-batch: ``traj.select(3)``, ``traj.select(0, slice(None))``; an
        :class:`IndexError` naming the batch shape for more indices than batch dimensions or an
        integer index out of range."""
        batch = tuple(self.batch_shape)
        if len(index) > len(batch):
            raise IndexError(
                f"select: expected at most {len(batch)} indices (the batch shape {batch}), got {len(index)}"
            )
        for d, (i, size) in enumerate(zip(index, batch)):
            if isinstance(i, (int, np.integer)) and not isinstance(i, bool) and not -size <= i < size:
                raise IndexError(
                    f"select: index {i} of batch dimension {d} is out of range for the batch shape {batch}"
                )
        idx = (slice(None),) + tuple(index)
        kw: dict[str, Any] = {}
        for name in self._SERIES:
            v = getattr(self, name)
            kw[name] = None if v is None else v[idx]
        for name in self._LISTS:
            kw[name] = [None if v is None else v[idx] for v in getattr(self, name)]
        kw["final_state"] = None if self.final_state is None else self.final_state[tuple(index)]
        return replace(self, **kw)

    def as_numpy(self) -> dict[str, np.ndarray]:
        """All recorded arrays as NumPy, with per-step lists flattened to ``name_k`` (1-based)."""
        out = {"t": self.t.detach().cpu().numpy()}
        for name in self._SERIES:
            v = getattr(self, name)
            if v is not None:
                out[name] = v.detach().cpu().numpy()
        for name in self._LISTS:
            for k, v in enumerate(getattr(self, name), start=1):
                if v is not None:
                    out[f"{name}_{k}"] = v.detach().cpu().numpy()
        out["change_times"] = np.asarray(self.change_times, dtype=float)
        return out

    def __repr__(self) -> str:
        return (
            f"Trajectory(T={len(self.t)}, batch={tuple(self.batch_shape)}, n={self.x.shape[-1]}, "
            f"t=[{float(self.t[0]):g}, {float(self.t[-1]):g}], nfe={self.nfe}, complete={self.complete})"
        )


def to_numpy(x: Tensor) -> np.ndarray:
    """A recorded series as a float64 NumPy array (no copy when it already is one)."""
    return x.detach().cpu().numpy().astype(np.float64, copy=False)


def check_unbatched(traj, arg: str, key: str | None = None) -> Trajectory:
    """``traj`` if it is a non-empty unbatched :class:`Trajectory`, else a :class:`ConfigError`
    naming ``arg`` (and carrying ``key``, default ``arg``)."""
    key = arg if key is None else key
    if not isinstance(traj, Trajectory):
        raise ConfigError(f"{arg}: expected a mann_torch.Trajectory, got {type(traj).__name__}", key=key)
    if tuple(traj.batch_shape) != ():
        raise ConfigError(
            f"{arg}: expected an unbatched trajectory (batch shape ()), got batch shape "
            f"{tuple(traj.batch_shape)}; pass traj.select(b) for one element",
            key=key,
        )
    if len(traj.t) == 0:
        raise ConfigError(f"{arg}: the trajectory has no time points", key=key)
    return traj

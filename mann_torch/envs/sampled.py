r"""``SampledPlants``: B copies of a strict-feedback plant, each sampled at ``dt``, stepped as one tensor.

Between two samples the input of each copy is held (zero-order hold) and the plant

.. math::
    \dot x_i = s_i f_i(x_{1..i}) + b_i + g_i(x_{1..i})\, x_{i+1}, \quad
    \dot x_n = s_n f_n(x) + b_n + g_n(x)\, u \quad\text{(eq. strictfeedsys)}

is integrated together with the tracking cost :math:`J = \int e_1^2\, dt`, ``e_1 = x_1 - y_d(t)``,
by fixed-step RK4 (:func:`~mann_torch.online.rk4_step`, torchdiffeq's tableau) with
``substeps = ceil(dt / max_substep)`` steps per sample. Each copy keeps its own time (the copies of
a vector environment start their episodes at different moments), so a copy whose interval holds
an abrupt change (the affine map ``(s, b)`` of :class:`~mann_torch.ChangeSchedule`) integrates
each piece between changes with its own steps: no RK4 step crosses a change. The plant's
functions are its own (:meth:`~mann_torch.StrictFeedbackPlant.functions`): no second copy of them.

How accurate: RK4's error per sample falls as ``max_substep`` to the fourth power; on the paper's
plant at ``dt = 3`` and ``10`` ms with random inputs up to ``u = 100`` and a x20 change of ``f``, the
default ``max_substep = 1`` ms stays within ``5e-8`` of torchdiffeq's dopri5 at rtol ``1e-10`` on
states of order one (tested; measured 1.1e-9 and 1.4e-8, docs/online.md). A
stiff plant needs a smaller ``max_substep`` (RK4 is explicit: its steps must resolve the plant's
fastest time constant).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import Tensor

from ..changes import ChangeSchedule
from ..errors import ConfigError
from ..online import rk4_step
from ..plants import StrictFeedbackPlant
from ..references import Reference

__all__ = ["SampledPlants", "MAX_SUBSTEPS"]

#: RK4 steps per sample interval at most (``ceil(dt / max_substep)``): 100,000 evaluations, the
#: adaptive integrator's budget per interval. Past it each step would crawl (a hang, not an error).
MAX_SUBSTEPS = 25_000


class SampledPlants:
    r"""B copies of ``plant`` tracking ``reference``, each at its own sample index ``k`` (time ``k dt``).

    Parameters
    ----------
    plant, reference, changes:
        One plant, reference and change schedule without batch dimensions, shared by the copies.
    num:
        The number of copies ``B``.
    dt:
        Sample period (s).
    t_end:
        Episode length (s): the change schedule is resolved over ``[0, t_end]``.
    max_substep:
        The longest RK4 step (s): ``substeps = ceil(dt / max_substep)`` per sample.

    Notes
    -----
    State and cost are float64 tensors on the plant's device (its buffers'; the CPU for a plant of
    callables). :meth:`step` is pure: it returns new tensors and keeps nothing.
    """

    def __init__(
        self,
        plant: StrictFeedbackPlant,
        reference: Reference,
        changes: ChangeSchedule,
        *,
        num: int,
        dt: float,
        t_end: float,
        max_substep: float,
        device=None,
    ):
        self.plant, self.reference, self.n, self.B = plant, reference, plant.n, int(num)
        self.dt, self.t_end = float(dt), float(t_end)
        if not (isinstance(max_substep, (int, float)) and not isinstance(max_substep, bool)) or not (
            0 < max_substep < math.inf
        ):
            raise ConfigError(
                f"max_substep: expected a finite number > 0, got {max_substep!r}", key="max_substep"
            )
        self.substeps = max(1, math.ceil(self.dt / float(max_substep) * (1 - 1e-12)))
        if self.substeps > MAX_SUBSTEPS:
            raise ConfigError(
                f"max_substep: expected at most {MAX_SUBSTEPS:,} RK4 steps per sample (dt / max_substep), "
                f"got dt / max_substep = {self.dt:g} / {float(max_substep):g} = {self.substeps:.3g}",
                key="max_substep",
            )
        self._kw = dict(dtype=torch.float64, device=device)
        self._xdot = plant.functions().xdot
        # the affine map of f on each piece between changes, and where the pieces start
        intervals = changes.intervals(0.0, self.t_end, self.n, **self._kw)
        self._starts = np.array([iv.t_start for iv in intervals])
        n = self.n
        self._scale = torch.stack([torch.as_tensor(iv.scale, **self._kw).expand(n) for iv in intervals])
        self._offset = torch.stack([torch.as_tensor(iv.offset, **self._kw).expand(n) for iv in intervals])
        self._changes = np.array(changes.change_times(0.0, self.t_end), dtype=np.float64)
        # a reference that does not depend on t is read once
        self._y_d = None
        if reference.time_invariant:
            self._y_d = reference.derivatives(torch.zeros((), **self._kw), 0)[..., 0]

    def __getstate__(self) -> dict:  # the plant's function closures are made again (they may not pickle)
        state = dict(self.__dict__)
        del state["_xdot"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._xdot = self.plant.functions().xdot

    # -- the reference ------------------------------------------------------------------
    def y_d(self, t) -> Tensor:
        """``y_d`` at the times ``t`` ``(B,)`` (or one time, a float), broadcastable to ``(B,)``."""
        if self._y_d is not None:
            return self._y_d
        return self.reference.derivatives(torch.as_tensor(t, **self._kw), 0)[..., 0]

    def observation_rows(self, t: Tensor) -> Tensor:
        """``[y_d, y_d', .., y_d^(n)]`` at the times ``t`` ``(B,)``, ``(B, n + 1)``."""
        return self.reference.derivatives(t, self.n).expand(t.shape + (self.n + 1,))

    # -- one sample interval ------------------------------------------------------------
    def _pieces(self, k: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per copy, the pieces ``[a, b]`` of ``[k dt, (k + 1) dt]`` between changes: a list of
        ``(a, b)`` arrays ``(B,)``, empty pieces (``a = b``) where a copy has fewer."""
        t0, t1 = k * self.dt, (k + 1) * self.dt
        c = self._changes
        if c.size == 0:
            return [(t0, t1)]
        lo = np.searchsorted(c, t0, side="right")  # the first change after t0
        hi = np.searchsorted(c, t1, side="left")  # the first change at or after t1
        m = int((hi - lo).max(initial=0))
        if m == 0:
            return [(t0, t1)]
        cuts = [t0]
        for j in range(m):
            idx = np.minimum(lo + j, c.size - 1)
            cuts.append(np.where(lo + j < hi, c[idx], t1))
        cuts.append(t1)
        return list(itertools.pairwise(cuts))

    def step(self, x: Tensor, u: Tensor, k: np.ndarray) -> tuple[Tensor, Tensor]:
        """Integrate each copy over its interval ``[k dt, (k + 1) dt]`` with ``u`` held.

        Parameters
        ----------
        x: ``(B, n)`` -- the states at ``k dt``;  u: ``(B,)``;  k: ``(B,)`` int sample indices.

        Returns
        -------
        ``(x, J)``: the states at ``(k + 1) dt`` ``(B, n)`` and ``int e_1^2 dt`` over the interval ``(B,)``.
        """
        y = torch.cat([x, x.new_zeros(self.B, 1)], -1)
        S = self.substeps
        for a, b in self._pieces(np.asarray(k, dtype=np.float64)):
            # the f map of the piece: that of the interval holding its start (pieces end at changes)
            idx = np.searchsorted(self._starts, a, side="right") - 1 if len(self._starts) > 1 else np.zeros(1)
            idx = np.asarray(idx)
            if np.all(idx == idx.flat[0]):  # one piece for all copies (always with no change in it)
                i0 = int(idx.flat[0])
                scale, offset = self._scale[i0], self._offset[i0]
            else:
                i = torch.from_numpy(np.asarray(idx, dtype=np.int64)).to(self._scale.device)
                scale, offset = self._scale[i], self._offset[i]
            field = _PlantCost(self, u, scale, offset)
            if np.all(a == a.flat[0]) and np.all(b == b.flat[0]):  # the copies in step: one time
                t, h = float(a.flat[0]), (float(b.flat[0]) - float(a.flat[0])) / S
            else:  # each copy at its own time, (B, 1)
                ab = np.empty((2, self.B))
                ab[0], ab[1] = a, b
                ab = torch.from_numpy(ab).to(**self._kw).unsqueeze(-1)
                t, h = ab[0], (ab[1] - ab[0]) / S
            for _ in range(S):
                t1 = t + h
                y = rk4_step(field, t, t1, y)
                t = t1
        return y[:, : self.n], y[:, self.n]


class _PlantCost:
    """``d/dt [x, J] = [x_dot(x, u_held), (x_1 - y_d(t))^2]`` for the copies on one piece (pure)."""

    def __init__(self, plants: SampledPlants, u: Tensor, scale: Tensor, offset: Tensor):
        self.plants, self.u, self.scale, self.offset = plants, u, scale, offset
        self.n = plants.n

    def __call__(self, t, y: Tensor) -> Tensor:
        x = y[:, : self.n]
        e_1 = x[:, 0] - self.plants.y_d(t.view(-1) if isinstance(t, Tensor) else t)
        x_dot = self.plants._xdot(x, self.u, self.scale, self.offset)
        return torch.cat([x_dot, (e_1 * e_1).unsqueeze(-1)], -1)

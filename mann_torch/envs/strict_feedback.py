r"""``StrictFeedbackEnv``: a strict-feedback plant as a gymnasium environment, sampled at ``dt``.

Between two samples the action is held (zero-order hold) and the plant

.. math::
    \dot x_i = s_i f_i(x_{1..i}) + b_i + g_i(x_{1..i})\, x_{i+1}, \quad
    \dot x_n = s_n f_n(x) + b_n + g_n(x)\, u \quad\text{(eq. strictfeedsys)}

is integrated by torchdiffeq's adaptive dopri5 to tight tolerances, each piece between abrupt
changes (the affine map ``(s, b)`` of :class:`~mann_torch.ChangeSchedule`) in its own call, so
no step crosses a change. The reward is the exact negative integral of the squared tracking
error over the interval, integrated with the plant as one more state.
"""

from __future__ import annotations

import math
import numbers
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from .._util import reject_unknown
from ..changes import ChangeSchedule
from ..errors import ConfigError, ShapeError
from ..plants import StrictFeedbackPlant, paper_plant
from ..references import Constant, Reference
from . import GYM_INSTALL_HINT

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised by the import test with gymnasium hidden
    raise ImportError(
        f"mann_torch.envs.StrictFeedbackEnv needs gymnasium, which is not installed: {GYM_INSTALL_HINT}"
    ) from exc

__all__ = ["StrictFeedbackEnv", "ENV_ID"]

#: The id under which the environment is registered with gymnasium when this module is imported:
#: ``gymnasium.make(ENV_ID, plant=..., changes=..., dt=...)``.
ENV_ID = "mann_torch/StrictFeedback-v0"

RESET_OPTIONS = ("x0",)


class _PlantCostField(nn.Module):
    """``d/dt [x, J] = [x_dot(x, u_held), (x_1 - y_d(t))^2]`` for one piece of a sample interval (pure)."""

    def __init__(self, plant: StrictFeedbackPlant, reference: Reference, u: Tensor, scale, offset):
        super().__init__()
        self.plant, self.reference = plant, reference
        self.u, self.scale, self.offset = u, scale, offset

    def forward(self, t: Tensor, y: Tensor) -> Tensor:
        x = y[..., :-1]
        e_1 = x[..., 0] - self.reference.derivatives(t, 0)[..., 0]
        x_dot = self.plant.xdot(x, self.u, self.scale, self.offset)
        return torch.cat([x_dot, (e_1 * e_1).unsqueeze(-1)], -1)


def _number(value, name: str, *, positive=False, nonnegative=False) -> float:
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value)
    if ok and positive:
        ok = value > 0
    if ok and nonnegative:
        ok = value >= 0
    if not ok:
        want = "a finite number" + (" > 0" if positive else " >= 0" if nonnegative else "")
        raise ConfigError(f"{name}: expected {want}, got {value!r}", key=name)
    return float(value)


class StrictFeedbackEnv(gym.Env):
    r"""A :class:`~mann_torch.StrictFeedbackPlant` tracking a reference, as a gymnasium environment.

    One episode runs from ``t = 0`` to ``t_end`` in steps of ``dt``; the action of a step is held
    over its interval and the plant is integrated accurately (module docstring).

    Spaces
    ------
    observation: ``Box(-x_max, x_max, (2 n + 1,), float64)`` -- ``[x_1, ..., x_n, y_d, y_d', ...,
        y_d^{(n)}]`` at the sample time: the plant state and the reference with the derivatives
        the controller needs (eq. xk1d). Values are clipped into the box (the episode then ends).
    action: ``Box(-1, 1, (1,), float64)`` -- the normalised input; the plant receives
        ``u = u_max * clip(action, -1, 1)``.

    Reward, termination, info
    -------------------------
    reward: :math:`-\int_{t_k}^{t_k + dt} e_1^2\, dt` with ``e_1 = x_1 - y_d`` (exact, so an
        episode's return is minus the integral of the squared error over the horizon).
    terminated: the state left ``|x_i| <= x_max``, became non-finite or could not be integrated.
    truncated: ``t`` reached ``t_end``.
    info: ``t`` (the time of the observation), ``u`` (the input applied over the last interval),
        ``e_1``, ``saturated`` (``|action| > 1`` was clipped) and ``diverged``.

    Parameters
    ----------
    plant:
        Any :class:`~mann_torch.StrictFeedbackPlant` of order n without a batch (default: the
        paper's, :func:`~mann_torch.paper_plant`).
    reference:
        ``y_d(t)`` (default ``Constant(0.1)``, the paper's).
    changes:
        Abrupt changes of ``f`` (default: none); e.g. :func:`~mann_torch.paper_scenario`.
    dt:
        Sample period (s); ``t_end`` must be a whole number of periods.
    t_end:
        Episode length (s).
    x0, x0_spread:
        Initial state ``(n,)`` (default zeros) and the half-width of a uniform perturbation of
        each component drawn from the environment's seeded generator at :meth:`reset` (default
        0: every episode starts at ``x0``). ``reset(options={"x0": ...})`` sets it per episode.
    u_max:
        Input scale (the action bound): ``u = u_max * action``.
    x_max:
        State bound for termination and the observation box.
    rtol, atol:
        Tolerances of the adaptive solver between samples.
    render_mode:
        Only ``None``: there is nothing to render.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(
        self,
        plant: StrictFeedbackPlant | None = None,
        reference: Reference | None = None,
        changes: ChangeSchedule | None = None,
        *,
        dt: float = 1e-3,
        t_end: float = 30.0,
        x0=None,
        x0_spread: float = 0.0,
        u_max: float = 100.0,
        x_max: float = 100.0,
        rtol: float = 1e-10,
        atol: float = 1e-12,
        render_mode: str | None = None,
        **kwargs,
    ):
        super().__init__()
        reject_unknown(kwargs, "StrictFeedbackEnv")
        plant = paper_plant() if plant is None else plant
        reference = Constant(0.1) if reference is None else reference
        changes = ChangeSchedule() if changes is None else changes
        if not isinstance(plant, StrictFeedbackPlant):
            raise ConfigError(
                f"plant: expected a StrictFeedbackPlant, got {type(plant).__name__}", key="plant"
            )
        if not isinstance(reference, Reference):
            raise ConfigError(
                f"reference: expected a Reference, got {type(reference).__name__}", key="reference"
            )
        if not isinstance(changes, ChangeSchedule):
            raise ConfigError(
                f"changes: expected a ChangeSchedule, got {type(changes).__name__}", key="changes"
            )
        for name, shape in (
            ("plant", plant.batch_shape()),
            ("reference", reference.batch_shape()),
            ("changes", changes.batch_shape()),
        ):
            if len(shape) != 0:
                raise ShapeError(
                    f"{name}: expected no batch dimensions (one environment), got {tuple(shape)}"
                )
        if render_mode is not None:
            raise ConfigError(
                f"render_mode: expected None (nothing to render), got {render_mode!r}", key="render_mode"
            )
        self.render_mode = None
        self.plant, self.reference, self.changes = plant, reference, changes
        self.n = n = plant.n
        self.dt = _number(dt, "dt", positive=True)
        self.t_end = _number(t_end, "t_end", positive=True)
        self.steps_per_episode = round(self.t_end / self.dt)
        if (
            self.steps_per_episode < 1
            or abs(self.steps_per_episode * self.dt - self.t_end) > 1e-9 * self.t_end
        ):
            raise ConfigError(
                f"t_end: expected a whole number of periods dt = {self.dt:g}, got {t_end!r}", key="t_end"
            )
        self.x0_spread = _number(x0_spread, "x0_spread", nonnegative=True)
        self.u_max = _number(u_max, "u_max", positive=True)
        self.x_max = _number(x_max, "x_max", positive=True)
        self.rtol = _number(rtol, "rtol", positive=True)
        self.atol = _number(atol, "atol", positive=True)
        buffers = list(plant.buffers())
        self._device = buffers[0].device if buffers else torch.device("cpu")
        self._kw = dict(dtype=torch.float64, device=self._device)
        self.x0 = self._initial_state(np.zeros(n) if x0 is None else x0, "x0")
        # the f map of each piece between changes over the episode
        self._intervals = changes.intervals(0.0, self.t_end, n, **self._kw)
        self.change_times = changes.change_times(0.0, self.t_end)

        self.observation_space = spaces.Box(-self.x_max, self.x_max, (2 * n + 1,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
        self._x: Tensor | None = None
        self._k = 0
        self._done = True

    # -- helpers -------------------------------------------------------------------------
    def _initial_state(self, x0, name: str) -> np.ndarray:
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (self.n,):
            raise ShapeError(f"{name}: expected shape ({self.n},), got {x0.shape}")
        if not np.all(np.isfinite(x0)) or np.any(np.abs(x0) > self.x_max):
            raise ConfigError(
                f"{name}: expected finite values within |x_i| <= x_max, got {x0.tolist()}", key=name
            )
        return x0

    @property
    def t(self) -> float:
        """The time of the current observation (s)."""
        return self._k * self.dt

    def _observation(self, x: Tensor, t: float) -> np.ndarray:
        y_d = self.reference.derivatives(torch.tensor(t, **self._kw), self.n)
        obs = torch.cat([x, y_d]).detach().cpu().numpy().astype(np.float64)
        return np.clip(np.nan_to_num(obs, nan=self.x_max), -self.x_max, self.x_max)

    def _info(self, x: Tensor, t: float, u: float, saturated: bool, diverged: bool) -> dict:
        y_d = float(self.reference.derivatives(torch.tensor(t, **self._kw), 0)[..., 0])
        return {
            "t": t,
            "u": u,
            "e_1": float(x[0]) - y_d,
            "saturated": saturated,
            "diverged": diverged,
        }

    # -- the gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at ``t = 0``: ``x0`` (``options["x0"]`` if given) plus the seeded perturbation.

        Returns
        -------
        ``(observation, info)``
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ConfigError(
                f"options: unknown key(s) {sorted(unknown)}; expected some of {list(RESET_OPTIONS)}",
                key="options",
            )
        x0 = self._initial_state(options["x0"], "options['x0']") if "x0" in options else self.x0
        if self.x0_spread > 0:
            x0 = x0 + self.np_random.uniform(-self.x0_spread, self.x0_spread, self.n)
        self._x = torch.tensor(x0, **self._kw)
        self._k = 0
        self._done = False
        return self._observation(self._x, 0.0), self._info(self._x, 0.0, 0.0, False, False)

    def step(self, action):
        """Hold ``u = u_max * clip(action, -1, 1)`` over ``[t, t + dt]`` and integrate the plant.

        Returns
        -------
        ``(observation, reward, terminated, truncated, info)`` (class docstring).

        Raises
        ------
        gymnasium.error.ResetNeeded
            Before :meth:`reset`, or after the episode ended.
        ShapeError, ConfigError
            For an action that is not one finite number.
        """
        if self._done or self._x is None:
            raise gym.error.ResetNeeded("StrictFeedbackEnv.step: call reset() first (the episode has ended)")
        a = np.asarray(action, dtype=np.float64)
        if a.size != 1:
            raise ShapeError(f"action: expected shape (1,), got {a.shape}")
        a = float(a.reshape(()))
        if not math.isfinite(a):
            raise ConfigError(f"action: expected a finite number, got {a!r}", key="action")
        u = self.u_max * min(max(a, -1.0), 1.0)
        t0, t1 = self._k * self.dt, (self._k + 1) * self.dt
        y = torch.cat([self._x, self._x.new_zeros(1)])
        u_t = torch.tensor(u, **self._kw)
        diverged = False
        try:
            for piece in self._intervals:
                a0, b0 = max(piece.t_start, t0), min(piece.t_end, t1)
                if b0 <= a0:
                    continue
                field = _PlantCostField(self.plant, self.reference, u_t, piece.scale, piece.offset)
                ts = torch.tensor([a0, b0], **self._kw)
                options = dict(first_step=b0 - a0)  # the whole piece first: no initial-step probe
                y = odeint(field, y, ts, method="dopri5", rtol=self.rtol, atol=self.atol, options=options)[-1]
        except (AssertionError, RuntimeError):  # torchdiffeq's "underflow in dt" on a runaway state
            diverged = True
        x, cost = y[: self.n], float(y[self.n])
        diverged = diverged or not bool(torch.isfinite(y).all()) or bool((x.abs() > self.x_max).any())
        self._x = x
        self._k += 1
        terminated = diverged
        truncated = not terminated and self._k >= self.steps_per_episode
        self._done = terminated or truncated
        reward = -cost if math.isfinite(cost) else -math.inf
        obs = self._observation(x, t1)
        return obs, reward, terminated, truncated, self._info(x, t1, u, abs(a) > 1.0, diverged)

    def close(self):
        self._x = None
        self._done = True


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=f"{__name__}:StrictFeedbackEnv")

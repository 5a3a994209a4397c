r"""``StrictFeedbackEnv``: a strict-feedback plant as a gymnasium environment, sampled at ``dt``.

Between two samples the action is held (zero-order hold) and the plant

.. math::
    \dot x_i = s_i f_i(x_{1..i}) + b_i + g_i(x_{1..i})\, x_{i+1}, \quad
    \dot x_n = s_n f_n(x) + b_n + g_n(x)\, u \quad\text{(eq. strictfeedsys)}

is integrated by torchdiffeq's adaptive dopri5 to tight tolerances, each piece between abrupt
changes (the affine map ``(s, b)`` of :class:`~mann_torch.ChangeSchedule`) in its own call, so
no step crosses a change. The reward is the exact negative integral of the squared tracking
error over the interval, integrated with the plant as one more state.

An episode that leaves the bounds ends (``terminated``) with a reward no policy can gain by: the
worst tracking the bounds allow over the rest of the horizon (:class:`StrictFeedbackEnv`).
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
from . import ENV_ID, GYM_INSTALL_HINT, register

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised by the import test with gymnasium hidden
    raise ImportError(
        f"mann_torch.envs.StrictFeedbackEnv needs gymnasium, which is not installed: {GYM_INSTALL_HINT}"
    ) from exc

__all__ = ["StrictFeedbackEnv", "ENV_ID", "TERMINATIONS"]

RESET_OPTIONS = ("x0",)

#: Sample periods per episode above which the environment refuses to be built (its reference is
#: checked at every sample time when it is built).
MAX_STEPS_PER_EPISODE = 10**8

#: Right-hand-side evaluations allowed to the adaptive solver over one sample interval; past them
#: the episode ends (``info["termination"] == "solver_budget"``).
MAX_NFE_PER_STEP = 100_000

#: Why an episode terminated (``info["termination"]``), or ``None`` while it runs.
TERMINATIONS = ("state_bound", "error_bound", "non_finite", "solver_failed", "solver_budget")


class _OverBudget(Exception):
    """The adaptive solver needed more than ``MAX_NFE_PER_STEP`` evaluations in one interval."""


class _PlantCostField(nn.Module):
    """``d/dt [x, J] = [x_dot(x, u_held), (x_1 - y_d(t))^2]`` for one piece of a sample interval (pure)."""

    def __init__(self, plant: StrictFeedbackPlant, reference: Reference, u: Tensor, scale, offset):
        super().__init__()
        self.plant, self.reference = plant, reference
        self.u, self.scale, self.offset = u, scale, offset

        self.calls = 0  # the solver's evaluations (a budget, outside the math)

    def forward(self, t: Tensor, y: Tensor) -> Tensor:
        self.calls += 1
        if self.calls > MAX_NFE_PER_STEP:
            raise _OverBudget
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


def _real_array(value, name: str) -> np.ndarray:
    """``value`` as a float64 array; ``None``, complex, strings and objects are refused by name."""
    if value is None:
        raise ConfigError(f"{name}: expected real numbers, got None", key=name)
    try:
        arr = np.asarray(value)
    except Exception as exc:  # e.g. a ragged list
        raise ConfigError(f"{name}: expected real numbers, got {value!r} ({exc})", key=name) from exc
    if arr.dtype.kind not in "iuf":
        what = "complex numbers (the imaginary part would be lost)" if arr.dtype.kind == "c" else arr.dtype
        raise ConfigError(f"{name}: expected real numbers, got {what}: {value!r}", key=name)
    return arr.astype(np.float64)


def _action(action) -> float:
    """The action as one finite float; anything else raises, naming ``action``."""
    a = _real_array(action, "action")
    if a.size != 1:
        raise ShapeError(f"action: expected shape (1,), got {a.shape}")
    a = float(a.reshape(()))
    if not math.isfinite(a):
        raise ConfigError(f"action: expected a finite number, got {a!r}", key="action")
    return a


class StrictFeedbackEnv(gym.Env):
    r"""A :class:`~mann_torch.StrictFeedbackPlant` tracking a reference, as a gymnasium environment.

    One episode runs from ``t = 0`` to ``t_end`` in steps of ``dt``; the action of a step is held
    over its interval and the plant is integrated accurately (module docstring).

    Spaces
    ------
    observation: ``Box(-x_max, x_max, (2 n + 1,), float64)`` -- ``[x_1, ..., x_n, y_d, y_d', ...,
        y_d^{(n)}]`` at the sample time: the plant state and the reference with the derivatives
        the controller needs (eq. xk1d). The reference must stay in the box at every sample time
        (checked when the environment is built); a state that leaves it is clipped into it, and
        the episode then ends.
    action: ``Box(-1, 1, (1,), float64)`` -- the normalised input; the plant receives
        ``u = u_max * clip(action, -1, 1)``.

    Reward, termination, info
    -------------------------
    reward: :math:`r_k = -\int_{t_k}^{t_k + dt} e_1^2\, dt` with ``e_1 = x_1 - y_d`` (exact, so an
        episode's return is minus the integral of the squared error over the horizon).
    terminated: the episode left the bounds in the interval :math:`[t_k, t_k + dt]`, and its
        reward is then the termination penalty

        .. math:: r_k = -\bar e^2\,(t_\text{end} - t_k), \qquad \bar e = 2\, x_\text{max},

        the worst tracking the bounds allow over the rest of the horizon: while an episode runs,
        ``|x_1| <= x_max`` and ``|y_d| <= x_max`` at the samples and ``int e_1^2 dt <= e_bar^2 dt``
        over every interval (else it ends), so every reward is at least ``-e_bar^2 dt``. Hence the
        return of an episode that terminates at step ``k`` is at most that of any episode with the
        same first ``k`` steps that then stays in the bounds to ``t_end``, and at most
        ``-e_bar^2 (t_end - t_k)``: no policy gains by driving the plant out of the bounds.
        ``info["termination"]`` says why (``TERMINATIONS``): ``"state_bound"`` (some ``|x_i| >
        x_max`` at the sample), ``"error_bound"`` (``int e_1^2 dt`` over the interval above
        ``e_bar^2 dt``: the state left the box between samples), ``"non_finite"``,
        ``"solver_failed"`` (the adaptive solver gave up) or ``"solver_budget"`` (it needed more
        than ``MAX_NFE_PER_STEP`` evaluations); ``info["why"]`` says it in words.
    truncated: ``t`` reached ``t_end``.
    info: ``t`` (the time of the observation), ``u`` (the input applied over the last interval),
        ``e_1``, ``saturated`` (``|action| > 1`` was clipped), ``diverged`` (terminated),
        ``termination`` and ``why`` (``None`` while the episode runs).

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
        ``|x0_i| + x0_spread <= x_max``: every initial state lies in the box.
    u_max:
        Input scale (the action bound): ``u = u_max * action``.
    x_max:
        State bound for termination and the observation box; the termination penalty
        ``(2 x_max)^2 t_end`` must be a finite number.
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
        if self.steps_per_episode > MAX_STEPS_PER_EPISODE:
            raise ConfigError(
                f"t_end: expected at most {MAX_STEPS_PER_EPISODE:.0e} sample periods per episode, got "
                f"t_end / dt = {self.t_end:g} / {self.dt:g} = {self.steps_per_episode:.3g}",
                key="t_end",
            )
        self.x0_spread = _number(x0_spread, "x0_spread", nonnegative=True)
        self.u_max = _number(u_max, "u_max", positive=True)
        self.x_max = _number(x_max, "x_max", positive=True)
        #: the bound on |e_1| while an episode runs, and the termination penalty's rate e_bar^2
        self.e_bar = 2.0 * self.x_max
        self.penalty_rate = self.e_bar * self.e_bar  # inf, not OverflowError, for a huge x_max
        if not math.isfinite(self.penalty_rate * self.t_end):
            raise ConfigError(
                f"x_max: expected a bound whose termination penalty (2 x_max)^2 t_end is finite, got "
                f"x_max = {self.x_max:g} with t_end = {self.t_end:g}",
                key="x_max",
            )
        self.rtol = _number(rtol, "rtol", positive=True)
        self.atol = _number(atol, "atol", positive=True)
        buffers = list(plant.buffers())
        self._device = buffers[0].device if buffers else torch.device("cpu")
        self._kw = dict(dtype=torch.float64, device=self._device)
        if not self.x0_spread <= self.x_max:
            raise ConfigError(
                f"x0_spread: expected at most x_max = {self.x_max:g} (every initial state in the "
                f"observation box), got {self.x0_spread:g}",
                key="x0_spread",
            )
        self.x0 = self._initial_state(np.zeros(n) if x0 is None else x0, "x0")
        self._check_reference()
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
        x0 = _real_array(x0, name)
        if x0.shape != (self.n,):
            raise ShapeError(f"{name}: expected shape ({self.n},), got {x0.shape}")
        if not np.all(np.isfinite(x0)) or not np.max(np.abs(x0)) + self.x0_spread <= self.x_max:
            raise ConfigError(
                f"{name}: expected finite values with |x_i| + x0_spread <= x_max = {self.x_max:g} (every "
                f"initial state in the observation box), got {x0.tolist()} with x0_spread = "
                f"{self.x0_spread:g}",
                key=name,
            )
        return x0

    def _check_reference(self) -> None:
        """``|y_d^{(j)}(t_k)| <= x_max`` at every sample time (the observation box), in chunks of times."""
        K, chunk = self.steps_per_episode, 65536
        for k0 in range(0, K + 1, chunk):
            t = torch.arange(k0, min(K + 1, k0 + chunk), **self._kw) * self.dt
            y = self.reference.derivatives(t, self.n).reshape(len(t), self.n + 1)
            bad = ~(y.abs() <= self.x_max)  # non-finite too
            if bool(bad.any()):
                i, j = (int(v) for v in bad.nonzero()[0])
                what = "y_d" if j == 0 else f"y_d^({j})"
                raise ConfigError(
                    f"reference: expected |y_d^(j)(t)| <= x_max = {self.x_max:g} at every sample time (the "
                    f"observation box), got {what} = {float(y[i, j]):g} at t = {float(t[i]):g} s",
                    key="reference",
                )

    @property
    def t(self) -> float:
        """The time of the current observation (s)."""
        return self._k * self.dt

    def _observation(self, x: Tensor, t: float) -> np.ndarray:
        y_d = self.reference.derivatives(torch.tensor(t, **self._kw), self.n)
        obs = torch.cat([x, y_d]).detach().cpu().numpy().astype(np.float64)
        return np.clip(np.nan_to_num(obs, nan=self.x_max), -self.x_max, self.x_max)

    def _info(self, x: Tensor, t: float, u: float, saturated: bool, termination=None, why=None) -> dict:
        y_d = float(self.reference.derivatives(torch.tensor(t, **self._kw), 0)[..., 0])
        return {
            "t": t,
            "u": u,
            "e_1": float(x[0]) - y_d,
            "saturated": saturated,
            "diverged": termination is not None,
            "termination": termination,
            "why": why,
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
        if self.x0_spread > 0:  # spread * U(-1, 1): no overflow of high - low for a huge spread
            x0 = x0 + self.x0_spread * self.np_random.uniform(-1.0, 1.0, self.n)
        self._x = torch.tensor(x0, **self._kw)
        self._k = 0
        self._done = False
        return self._observation(self._x, 0.0), self._info(self._x, 0.0, 0.0, False)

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
        a = _action(action)
        u = self.u_max * min(max(a, -1.0), 1.0)
        t0, t1 = self._k * self.dt, (self._k + 1) * self.dt
        y = torch.cat([self._x, self._x.new_zeros(1)])
        u_t = torch.tensor(u, **self._kw)
        termination = why = None
        try:
            for piece in self._intervals:
                a0, b0 = max(piece.t_start, t0), min(piece.t_end, t1)
                if b0 <= a0:
                    continue
                field = _PlantCostField(self.plant, self.reference, u_t, piece.scale, piece.offset)
                ts = torch.tensor([a0, b0], **self._kw)
                options = dict(first_step=b0 - a0)  # the whole piece first: no initial-step probe
                y = odeint(field, y, ts, method="dopri5", rtol=self.rtol, atol=self.atol, options=options)[-1]
        except _OverBudget:
            termination = "solver_budget"
            why = f"the plant needed more than {MAX_NFE_PER_STEP} evaluations in [{t0:g}, {t1:g}] s"
        except (AssertionError, RuntimeError, OverflowError) as exc:  # torchdiffeq's "underflow in dt"
            termination = "solver_failed"
            why = f"the solver failed in [{t0:g}, {t1:g}] s ({type(exc).__name__}: {exc})"
        x, cost = y[: self.n], float(y[self.n])
        if termination is None:
            termination, why = self._bounds(x, cost, t1)
        self._x = x
        self._k += 1
        terminated = termination is not None
        truncated = not terminated and self._k >= self.steps_per_episode
        self._done = terminated or truncated
        # the termination penalty: the worst tracking the bounds allow over the rest (class docstring)
        reward = -self.penalty_rate * (self.t_end - t0) if terminated else -cost
        obs = self._observation(x, t1)
        return obs, reward, terminated, truncated, self._info(x, t1, u, abs(a) > 1.0, termination, why)

    def _bounds(self, x: Tensor, cost: float, t1: float):
        """``(termination, why)`` for the state ``x`` at ``t1`` and the interval's cost (or ``None``s)."""
        if not (bool(torch.isfinite(x).all()) and math.isfinite(cost)):
            return "non_finite", f"the state became non-finite by t = {t1:g} s"
        out = x.abs() > self.x_max
        if bool(out.any()):
            i = int(out.nonzero()[0, 0])
            return (
                "state_bound",
                f"x[{i}] = {float(x[i]):g} left |x_i| <= x_max = {self.x_max:g} at t = {t1:g} s",
            )
        if cost > self.penalty_rate * self.dt:
            return "error_bound", (
                f"int e_1^2 dt = {cost:g} over the interval ending at t = {t1:g} s exceeds (2 x_max)^2 dt = "
                f"{self.penalty_rate * self.dt:g}: the state left the box between samples"
            )
        return None, None

    def close(self):
        self._x = None
        self._done = True


register()

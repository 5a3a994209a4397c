r"""``StrictFeedbackEnv``: a strict-feedback plant as a gymnasium environment, sampled at ``dt``.

Between two samples the action is held (zero-order hold) and the plant

.. math::
    \dot x_i = s_i f_i(x_{1..i}) + b_i + g_i(x_{1..i})\, x_{i+1}, \quad
    \dot x_n = s_n f_n(x) + b_n + g_n(x)\, u \quad\text{(eq. strictfeedsys)}

is integrated together with the tracking cost :math:`\int e_1^2\, dt`, each piece between abrupt
changes (the affine map ``(s, b)`` of :class:`~mann_torch.ChangeSchedule`) on its own, so that
no step crosses a change: by default with fixed-step RK4 (:class:`~mann_torch.envs.sampled.SampledPlants`,
the same code as the vector environment's), or by torchdiffeq's adaptive dopri5 to tight
tolerances (``integrator="dopri5"``, the integrator of record).

:class:`TrackingTask` holds what the single and the vector environment share: the checked
parameters, the spaces, the reward and the termination rule. An episode that leaves the bounds
ends (``terminated``) with a reward no policy can gain by: the worst reward the bounds allow over
the rest of the horizon.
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
from .sampled import SampledPlants

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised by the import test with gymnasium hidden
    raise ImportError(
        f"mann_torch.envs.StrictFeedbackEnv needs gymnasium, which is not installed: {GYM_INSTALL_HINT}"
    ) from exc

__all__ = ["StrictFeedbackEnv", "TrackingTask", "ENV_ID", "TERMINATIONS", "INTEGRATORS"]

RESET_OPTIONS = ("x0",)

#: How the plant is integrated between samples: fixed-step RK4 (:mod:`~mann_torch.envs.sampled`)
#: or torchdiffeq's adaptive dopri5.
INTEGRATORS = ("rk4", "dopri5")

#: Sample periods per episode above which the environment refuses to be built (its reference is
#: checked at every sample time when it is built).
MAX_STEPS_PER_EPISODE = 10**8

#: Right-hand-side evaluations allowed to the adaptive solver over one sample interval; past them
#: the episode ends (``info["termination"] == "solver_budget"``).
MAX_NFE_PER_STEP = 100_000

#: Why an episode terminated (``info["termination"]``), or ``None`` while it runs.
TERMINATIONS = ("state_bound", "error_bound", "non_finite", "solver_failed", "solver_budget")

#: The finest ``rtol`` of ``integrator="dopri5"``: a finer one cannot be met in float64 (each
#: interval would run to its evaluation budget).
MIN_RTOL = 1e-14

#: Observation and action dtypes the spaces may have.
SPACE_DTYPES = (np.float32, np.float64)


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


def real_array(value, name: str) -> np.ndarray:
    """``value`` as a float64 array; ``None``, complex numbers, strings and objects are refused by name."""
    if value is None:
        raise ConfigError(f"{name}: expected real numbers, got None", key=name)
    try:
        arr = np.asarray(value)
    except Exception as exc:  # e.g. a ragged list
        raise ConfigError(f"{name}: expected real numbers, got {value!r} ({exc})", key=name) from exc
    if arr.dtype.kind not in "iuf":
        what = "complex numbers (the imaginary part would be lost)" if arr.dtype.kind == "c" else arr.dtype
        raise ConfigError(f"{name}: expected real numbers, got {what}: {value!r:.80}", key=name)
    return arr.astype(np.float64)


def is_seed(value) -> bool:
    """Whether ``value`` is ``None`` or an integer ``>= 0`` (a numpy integer too; not a bool)."""
    if value is None:
        return True
    return not isinstance(value, bool) and isinstance(value, numbers.Integral) and value >= 0


def check_seed(seed, name: str = "seed") -> int | None:
    """``seed`` as a Python int (a numpy integer too) for gymnasium's generator, or ``None``.

    gymnasium's ``np_random`` takes only a Python int ``>= 0`` and refuses anything else with its
    own ``gymnasium.error.Error``; a bool, a negative or a non-integer seed is refused here by name.
    """
    if not is_seed(seed):
        raise ConfigError(f"{name}: expected None or an integer >= 0, got {seed!r}", key=name)
    return None if seed is None else int(seed)


def _action(action) -> float:
    """The action as one finite float; anything else raises, naming ``action``."""
    a = real_array(action, "action")
    if a.size != 1:
        raise ShapeError(f"action: expected shape (1,), got {a.shape}")
    a = float(a.reshape(()))
    if not math.isfinite(a):
        raise ConfigError(f"action: expected a finite number, got {a!r}", key="action")
    return a


class TrackingTask:
    r"""The tracking task both environments pose: its checked parameters, spaces, reward and end.

    Reward
    ------
    Over the sample interval :math:`[t_k, t_k + dt]` with the clipped action ``a`` held:

    .. math:: r_k = -w_e \int_{t_k}^{t_k + dt} e_1^2\, dt - w_u\, a^2\, dt, \qquad e_1 = x_1 - y_d

    (``w_e = tracking_weight``, ``w_u = effort_weight``; the integral exact up to the integrator's
    error), so an episode's return is :math:`-\int_0^{t_\text{end}} (w_e e_1^2 + w_u a^2)\, dt`.

    Termination
    -----------
    An episode ends (``terminated``) when it leaves the bounds in an interval: some ``|x_i| > x_max``
    at the sample (``"state_bound"``), :math:`\int e_1^2 dt > \bar e^2 dt` over the interval with
    :math:`\bar e = 2 x_\text{max}` (``"error_bound"``: the state left the box between samples), a
    non-finite state (``"non_finite"``), or the adaptive solver gave up or ran past
    ``MAX_NFE_PER_STEP`` evaluations (``"solver_failed"``, ``"solver_budget"``). The reward of that
    step is then the termination penalty

    .. math:: r_k = -(w_e \bar e^2 + w_u)\,(t_\text{end} - t_k),

    the worst reward the bounds allow over the rest of the horizon: while an episode runs, the
    reference is within ``x_max`` (checked at every sample time when the task is built), so
    :math:`\int e_1^2 dt \le \bar e^2 dt` and ``a^2 <= 1`` give every reward at least
    :math:`-(w_e \bar e^2 + w_u) dt`. So the return of an episode that terminates at step ``k`` is
    at most that of any episode with the same first ``k`` steps that then stays in the bounds to
    ``t_end``: no policy gains by driving the plant out of the bounds.

    Parameters are those of :class:`StrictFeedbackEnv` (its docstring); ``dtype`` is the spaces'.
    """

    def __init__(
        self,
        plant: StrictFeedbackPlant | None,
        reference: Reference | None,
        changes: ChangeSchedule | None,
        *,
        dt: float,
        t_end: float,
        x0,
        x0_spread: float,
        u_max: float,
        x_max: float,
        tracking_weight: float,
        effort_weight: float,
        dtype,
    ):
        plant = paper_plant() if plant is None else plant
        reference = Constant(0.1) if reference is None else reference
        changes = ChangeSchedule() if changes is None else changes
        for name, value, cls in (
            ("plant", plant, StrictFeedbackPlant),
            ("reference", reference, Reference),
            ("changes", changes, ChangeSchedule),
        ):
            if not isinstance(value, cls):
                raise ConfigError(f"{name}: expected a {cls.__name__}, got {type(value).__name__}", key=name)
        for name, shape in (
            ("plant", plant.batch_shape()),
            ("reference", reference.batch_shape()),
            ("changes", changes.batch_shape()),
        ):
            if len(shape) != 0:
                raise ShapeError(
                    f"{name}: expected no batch dimensions (one plant per environment), got {tuple(shape)}"
                )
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
                f"t_end: expected a whole number of periods dt = {self.dt!r}, got {t_end!r}", key="t_end"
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
        self.tracking_weight = _number(tracking_weight, "tracking_weight", positive=True)
        self.effort_weight = _number(effort_weight, "effort_weight", nonnegative=True)
        if dtype not in SPACE_DTYPES:
            raise ConfigError(f"dtype: expected np.float32 or np.float64, got {dtype!r}", key="dtype")
        self.dtype = np.dtype(dtype)
        if not self.x_max <= float(np.finfo(self.dtype).max):
            raise ConfigError(
                f"x_max: expected at most the largest {self.dtype} ({np.finfo(self.dtype).max:g}), the "
                f"observation box's dtype, got {self.x_max:g}",
                key="x_max",
            )
        #: the bound on |e_1| while an episode runs, and the termination penalty's rate
        self.e_bar = 2.0 * self.x_max
        self.error_bound_rate = self.e_bar * self.e_bar  # inf, not OverflowError, for a huge x_max
        self.penalty_rate = self.tracking_weight * self.error_bound_rate + self.effort_weight
        if not math.isfinite(self.penalty_rate * self.t_end):
            self._refuse_penalty()
        if not self.x0_spread <= self.x_max:
            raise ConfigError(
                f"x0_spread: expected at most x_max = {self.x_max:g} (every initial state in the "
                f"observation box), got {self.x0_spread:g}",
                key="x0_spread",
            )
        buffers = list(plant.buffers())
        self.device = buffers[0].device if buffers else torch.device("cpu")
        for name, module in (("plant", plant), ("reference", reference)):
            for bname, b in module.named_buffers():
                if b.device != self.device or b.device.type == "meta":
                    raise ConfigError(
                        f"{name}: expected every buffer on one device with values (the plant's, "
                        f"{self.device}), got {bname} on {b.device}",
                        key=name,
                    )
        self.kw = dict(dtype=torch.float64, device=self.device)
        self.x0 = self.initial_state(np.zeros(n) if x0 is None else x0, "x0")
        self._check_reference()
        self.observation_space = spaces.Box(-self.x_max, self.x_max, (2 * n + 1,), self.dtype)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), self.dtype)

    # -- checks ----------------------------------------------------------------------------
    def _refuse_penalty(self) -> None:
        """Raise for a termination penalty ``(w_e (2 x_max)^2 + w_u) t_end`` that overflows, naming
        what made it: ``x_max`` if its bound alone overflows over ``t_end``, else the weight whose
        term overflows (of two finite terms whose sum does, the larger's)."""
        bound = self.error_bound_rate * self.t_end
        tracking = self.tracking_weight * bound
        effort = self.effort_weight * self.t_end
        if not math.isfinite(bound):
            raise ConfigError(
                f"x_max: expected a bound whose termination penalty (w_e (2 x_max)^2 + w_u) t_end is finite, "
                f"got x_max = {self.x_max:g} with t_end = {self.t_end:g}",
                key="x_max",
            )
        if math.isfinite(tracking) and (not math.isfinite(effort) or effort >= tracking):
            name, value = "effort_weight", self.effort_weight
        else:
            name, value = "tracking_weight", self.tracking_weight
        raise ConfigError(
            f"{name}: expected a weight whose termination penalty (w_e (2 x_max)^2 + w_u) t_end is finite, "
            f"got {name} = {value:g} (tracking_weight = {self.tracking_weight:g}, effort_weight = "
            f"{self.effort_weight:g}, x_max = {self.x_max:g}, t_end = {self.t_end:g})",
            key=name,
        )

    def initial_state(self, x0, name: str) -> np.ndarray:
        """``x0`` ``(n,)`` checked: real, finite, and ``|x0_i| + x0_spread <= x_max``."""
        x0 = real_array(x0, name)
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

    def draw(self, x0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """An initial state: ``x0`` plus ``x0_spread U(-1, 1)`` per component (no overflow of a
        ``high - low`` for a huge spread)."""
        if self.x0_spread > 0:
            return x0 + self.x0_spread * rng.uniform(-1.0, 1.0, self.n)
        return x0.copy()

    def _check_reference(self) -> None:
        """``|y_d^{(j)}(t_k)| <= x_max`` at every sample time (the observation box), in chunks of times."""
        K, chunk = self.steps_per_episode, 65536
        for k0 in range(0, K + 1, chunk):
            t = torch.arange(k0, min(K + 1, k0 + chunk), **self.kw) * self.dt
            y = self.reference.derivatives(t, self.n).expand(len(t), self.n + 1)
            bad = ~(y.abs() <= self.x_max)  # non-finite too
            if bool(bad.any()):
                i, j = (int(v) for v in bad.nonzero()[0])
                what = "y_d" if j == 0 else f"y_d^({j})"
                raise ConfigError(
                    f"reference: expected |y_d^(j)(t)| <= x_max = {self.x_max:g} at every sample time (the "
                    f"observation box), got {what} = {float(y[i, j]):g} at t = {float(t[i]):g} s",
                    key="reference",
                )

    # -- one step's outcome -------------------------------------------------------------------
    def outcome(self, x: Tensor, J: Tensor, a: np.ndarray, k: np.ndarray, failed: list | None = None):
        """Rewards and ends of ``B`` intervals ``[k dt, (k + 1) dt]``.

        Parameters
        ----------
        x: ``(B, n)`` -- the states at the intervals' ends;  J: ``(B,)`` -- ``int e_1^2 dt``;
        a: ``(B,)`` -- the clipped actions;  k: ``(B,)`` -- the sample indices at the starts;
        failed: ``None``, or per interval ``None`` or ``(termination, why)`` of a failed integration.

        Returns
        -------
        ``(reward (B,), terminated (B,), termination [B], why [B])`` (class docstring).
        """
        xs = x.detach().cpu().numpy()
        Js = J.detach().cpu().numpy()
        B = xs.shape[0]
        t0, t1 = k * self.dt, (k + 1) * self.dt
        finite = np.isfinite(xs).all(-1) & np.isfinite(Js)
        out = np.abs(xs) > self.x_max  # false for nan: the finiteness check names it
        over = Js > self.error_bound_rate * self.dt
        termination, why = [None] * B, [None] * B
        bad = ~finite | out.any(-1) | over | (np.array([f is not None for f in failed]) if failed else False)
        for b in np.flatnonzero(bad):
            if failed and failed[b] is not None:
                termination[b], why[b] = failed[b]
            elif not finite[b]:
                termination[b], why[b] = "non_finite", f"the state became non-finite by t = {t1[b]:g} s"
            elif out[b].any():
                i = int(np.flatnonzero(out[b])[0])
                termination[b] = "state_bound"
                why[b] = f"x[{i}] = {xs[b, i]:g} left |x_i| <= x_max = {self.x_max:g} at t = {t1[b]:g} s"
            else:
                termination[b] = "error_bound"
                why[b] = (
                    f"int e_1^2 dt = {Js[b]:g} over the interval ending at t = {t1[b]:g} s exceeds "
                    f"(2 x_max)^2 dt = {self.error_bound_rate * self.dt:g}: the state left the box "
                    "between samples"
                )
        running = -(self.tracking_weight * Js + self.effort_weight * a * a * self.dt)
        penalty = -self.penalty_rate * (self.t_end - t0)
        reward = np.where(bad, penalty, running)
        return reward, bad, termination, why

    def observations(self, x: Tensor, y_d_rows: Tensor) -> np.ndarray:
        """``[x, y_d, .., y_d^(n)]`` ``(B, 2 n + 1)`` in the spaces' dtype, clipped into the box (a
        state outside it ends the episode)."""
        obs = torch.cat([x, y_d_rows], -1).detach().cpu().numpy()
        if not np.isfinite(obs).all():
            obs = np.nan_to_num(obs, nan=self.x_max)
        return np.clip(obs, -self.x_max, self.x_max).astype(self.dtype)


class StrictFeedbackEnv(gym.Env):
    r"""A :class:`~mann_torch.StrictFeedbackPlant` tracking a reference, as a gymnasium environment.

    One episode runs from ``t = 0`` to ``t_end`` in steps of ``dt``; the action of a step is held
    over its interval and the plant is integrated accurately (module docstring).

    Spaces
    ------
    observation: ``Box(-x_max, x_max, (2 n + 1,), dtype)`` -- ``[x_1, ..., x_n, y_d, y_d', ...,
        y_d^{(n)}]`` at the sample time: the plant state and the reference with the derivatives
        the controller needs (eq. xk1d). The reference must stay in the box at every sample time
        (checked when the environment is built); a state that leaves it is clipped into it, and
        the episode then ends.
    action: ``Box(-1, 1, (1,), dtype)`` -- the normalised input; the plant receives
        ``u = u_max * clip(action, -1, 1)``.

    Reward, termination, info
    -------------------------
    reward: :math:`-w_e \int e_1^2 dt - w_u a^2 dt` over the interval; the termination penalty
        when the episode leaves the bounds (:class:`TrackingTask` states the rule and the bound
        that makes leaving them never pay).
    terminated: the episode left the bounds; ``info["termination"]`` says why (``TERMINATIONS``)
        and ``info["why"]`` in words.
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
        State bound for termination and the observation box; the termination penalty must be a
        finite number.
    tracking_weight, effort_weight:
        ``w_e > 0`` and ``w_u >= 0`` of the reward. The default ``w_e = 1`` gives the integral
        itself, about ``-e_1^2 dt`` per step; a learner does better with rewards of order one,
        e.g. ``w_e = 1 / (dt e_ref^2)`` for a typical error ``e_ref`` (docs/online.md).
    integrator:
        ``"rk4"`` (default): fixed-step RK4 with ``ceil(dt / max_substep)`` steps per sample
        (:class:`~mann_torch.envs.sampled.SampledPlants`, its accuracy documented there);
        ``"dopri5"``: torchdiffeq's adaptive dopri5 at ``rtol``, ``atol``.
    max_substep:
        The longest RK4 step (s); at most ``MAX_SUBSTEPS`` steps per sample
        (:mod:`~mann_torch.envs.sampled`).
    rtol, atol:
        Tolerances of ``integrator="dopri5"`` (``rtol`` at least ``MIN_RTOL``: a finer one cannot
        be met in float64).
    dtype:
        The spaces' dtype: ``np.float32`` (default; what most RL libraries expect) or ``np.float64``.
        The plant is integrated in float64 either way.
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
        tracking_weight: float = 1.0,
        effort_weight: float = 0.0,
        integrator: str = "rk4",
        max_substep: float = 1e-3,
        rtol: float = 1e-10,
        atol: float = 1e-12,
        dtype=np.float32,
        render_mode: str | None = None,
        **kwargs,
    ):
        super().__init__()
        reject_unknown(kwargs, "StrictFeedbackEnv")
        if render_mode is not None:
            raise ConfigError(
                f"render_mode: expected None (nothing to render), got {render_mode!r}", key="render_mode"
            )
        if integrator not in INTEGRATORS:
            raise ConfigError(
                f"integrator: expected one of {INTEGRATORS}, got {integrator!r}", key="integrator"
            )
        task = TrackingTask(
            plant,
            reference,
            changes,
            dt=dt,
            t_end=t_end,
            x0=x0,
            x0_spread=x0_spread,
            u_max=u_max,
            x_max=x_max,
            tracking_weight=tracking_weight,
            effort_weight=effort_weight,
            dtype=dtype,
        )
        self.task = task
        self.render_mode = None
        self.plant, self.reference, self.changes = task.plant, task.reference, task.changes
        self.n, self.dt, self.t_end, self.steps_per_episode = (
            task.n,
            task.dt,
            task.t_end,
            task.steps_per_episode,
        )
        self.x0, self.x0_spread, self.u_max, self.x_max = task.x0, task.x0_spread, task.u_max, task.x_max
        self.integrator = integrator
        self.rtol = _number(rtol, "rtol", positive=True)
        if self.rtol < MIN_RTOL:
            raise ConfigError(
                f"rtol: expected at least {MIN_RTOL:g} (a finer tolerance cannot be met in float64), "
                f"got {rtol!r}",
                key="rtol",
            )
        self.atol = _number(atol, "atol", positive=True)
        self._kw = task.kw
        self._plants = SampledPlants(
            task.plant,
            task.reference,
            task.changes,
            num=1,
            dt=task.dt,
            t_end=task.t_end,
            max_substep=max_substep,
            device=task.device,
        )
        # the f map of each piece between changes over the episode (dopri5)
        self._intervals = task.changes.intervals(0.0, self.t_end, self.n, **self._kw)
        self.change_times = task.changes.change_times(0.0, self.t_end)
        self._rows = None  # a time-invariant reference's observation rows
        if task.reference.time_invariant:
            self._rows = self._plants.observation_rows(torch.zeros(1, **self._kw))
        self.observation_space = task.observation_space
        self.action_space = task.action_space
        self._x: Tensor | None = None
        self._k = 0
        self._done = True

    # -- helpers -------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """The time of the current observation (s)."""
        return self._k * self.dt

    def _observe(self, x: Tensor, t: float):
        """``(observation, e_1)`` at ``t`` for the state ``x`` ``(1, n)``."""
        rows = self._rows
        if rows is None:
            rows = self._plants.observation_rows(torch.full((1,), t, **self._kw))
        obs = self.task.observations(x, rows)[0]
        return obs, float(x[0, 0]) - float(rows[0, 0])

    def _info(self, e_1: float, t: float, u: float, saturated: bool, termination=None, why=None) -> dict:
        return {
            "t": t,
            "u": u,
            "e_1": e_1,
            "saturated": saturated,
            "diverged": termination is not None,
            "termination": termination,
            "why": why,
        }

    # -- the gymnasium API ---------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at ``t = 0``: ``x0`` (``options["x0"]`` if given) plus the seeded perturbation.

        ``seed``: ``None`` (the generator goes on) or an integer ``>= 0`` (a numpy integer too).
        The seed and options are checked before anything changes: a refused reset leaves the
        generator and the running episode as they were.

        Returns
        -------
        ``(observation, info)``
        """
        seed = check_seed(seed)
        options = dict(options or {})
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ConfigError(
                f"options: unknown key(s) {sorted(unknown)}; expected some of {list(RESET_OPTIONS)}",
                key="options",
            )
        x0 = self.task.initial_state(options["x0"], "options['x0']") if "x0" in options else self.x0
        super().reset(seed=seed)  # after the checks: a refused reset re-seeds nothing
        self._x = torch.tensor(self.task.draw(x0, self.np_random), **self._kw).unsqueeze(0)
        self._k = 0
        self._done = False
        obs, e_1 = self._observe(self._x, 0.0)
        return obs, self._info(e_1, 0.0, 0.0, False)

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
            For an action that is not one finite real number.
        """
        if self._done or self._x is None:
            raise gym.error.ResetNeeded("StrictFeedbackEnv.step: call reset() first (the episode has ended)")
        a = _action(action)
        a_c = min(max(a, -1.0), 1.0)
        u = self.u_max * a_c
        k = np.array([self._k])
        failed = None
        if self.integrator == "rk4":
            x, J = self._plants.step(self._x, torch.full((1,), u, **self._kw), k)
        else:
            x, J, failed = self._dopri5(u)
        reward, terminated, termination, why = self.task.outcome(x, J, np.array([a_c]), k, failed)
        self._x = x
        self._k += 1
        terminated = bool(terminated[0])
        truncated = not terminated and self._k >= self.steps_per_episode
        self._done = terminated or truncated
        t1 = self._k * self.dt
        obs, e_1 = self._observe(x, t1)
        info = self._info(e_1, t1, u, abs(a) > 1.0, termination[0], why[0])
        return obs, float(reward[0]), terminated, truncated, info

    def _dopri5(self, u: float):
        """``(x, J, failed)`` of the interval by torchdiffeq's dopri5, each piece between changes apart."""
        t0, t1 = self._k * self.dt, (self._k + 1) * self.dt
        y = torch.cat([self._x[0], self._x.new_zeros(1)])
        u_t = torch.tensor(u, **self._kw)
        failed = None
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
            failed = [
                (
                    "solver_budget",
                    f"the plant needed more than {MAX_NFE_PER_STEP} evaluations in [{t0:g}, {t1:g}] s",
                )
            ]
        except (AssertionError, RuntimeError, OverflowError) as exc:  # torchdiffeq's "underflow in dt"
            failed = [
                ("solver_failed", f"the solver failed in [{t0:g}, {t1:g}] s ({type(exc).__name__}: {exc})")
            ]
        return y[: self.n].unsqueeze(0), y[self.n :], failed

    def close(self):
        self._x = None
        self._done = True


register()

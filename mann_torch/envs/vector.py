r"""``StrictFeedbackVectorEnv``: B copies of the tracking task stepped as one tensor (``VectorEnv``).

What one copy does is :class:`~mann_torch.envs.StrictFeedbackEnv` with ``integrator="rk4"``: the
same :class:`~mann_torch.envs.strict_feedback.TrackingTask` (spaces, reward, termination penalty)
and the same plant integration (:class:`~mann_torch.envs.sampled.SampledPlants`), so copy ``i``
seeded with ``s`` steps exactly as a single environment seeded with ``s`` (tested). The B plants
are one ``(B, n)`` tensor: one RK4 step advances all of them.

Autoreset follows gymnasium's ``AutoresetMode.NEXT_STEP`` (declared in ``metadata``): a copy that
terminates or truncates returns its last observation; on the next :meth:`step` it is reset (its
action ignored), returning the first observation of its new episode with reward 0 and neither
flag set. ``AutoresetMode.SAME_STEP`` (the new episode's first observation and reset info at
once, the ended step's observation and info in ``info["final_obs"]`` and ``info["final_info"]``,
as gymnasium's ``SyncVectorEnv`` fills them) and ``AutoresetMode.DISABLED``
(``reset(options={"reset_mask": ...})``) are options.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from .._util import check_int, physical_memory, reject_unknown
from ..changes import ChangeSchedule
from ..errors import ConfigError, ShapeError
from ..plants import StrictFeedbackPlant
from ..references import Reference
from .sampled import SampledPlants
from .strict_feedback import RESET_OPTIONS, TrackingTask, is_seed, real_array

__all__ = ["StrictFeedbackVectorEnv"]

#: Bytes each copy holds at the least (its generator, state, observation and info rows): the
#: up-front estimate that refuses a ``num_envs`` that cannot fit in memory.
BYTES_PER_COPY = 4096

#: The autoreset modes supported (gymnasium 1.x's conventions).
AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED)


class StrictFeedbackVectorEnv(gym.vector.VectorEnv):
    r"""``num_envs`` copies of :class:`~mann_torch.envs.StrictFeedbackEnv`'s task, natively batched.

    Spaces
    ------
    ``single_observation_space`` and ``single_action_space`` are those of the single environment;
    ``observation_space`` ``(num_envs, 2 n + 1)`` and ``action_space`` ``(num_envs, 1)`` batch them.

    Step
    ----
    ``step(actions)`` with ``actions`` ``(num_envs, 1)`` returns ``(obs (num_envs, 2 n + 1), reward
    (num_envs,), terminated, truncated (num_envs,) bool, info)``; ``info`` holds, per copy,
    ``t``, ``u``, ``e_1``, ``saturated``, ``termination`` and ``why`` (``None`` while the episode
    runs), each with gymnasium's ``_key`` mask (true for every copy).

    Parameters
    ----------
    num_envs:
        The number of copies B (refused up front where ``BYTES_PER_COPY`` per copy exceeds the
        machine's memory).
    plant, reference, changes, dt, t_end, x0, x0_spread, u_max, x_max, tracking_weight,
    effort_weight, max_substep, dtype:
        As for :class:`~mann_torch.envs.StrictFeedbackEnv` (shared by the copies).
    autoreset_mode:
        ``AutoresetMode.NEXT_STEP`` (default), ``SAME_STEP`` or ``DISABLED`` (module docstring).
    max_episode_steps:
        Optional: truncate the copies' episodes after this many steps if that comes before
        ``t_end`` (``gymnasium.make_vec`` passes the registration's, as ``make``'s time limit does).
    render_mode:
        Only ``None``.

    Seeding
    -------
    ``reset(seed=s)`` seeds copy ``i`` with ``s + i`` (as gymnasium's ``SyncVectorEnv`` does);
    ``reset(seed=[s_0, .., s_{B-1}])`` (a list, tuple or integer array) with one seed each, a
    ``None`` entry keeping that copy's generator. Seeds are integers ``>= 0`` (numpy integers
    too); anything else is refused by name. Only the copies being reset are seeded (those of
    ``options["reset_mask"]``), and a refused reset seeds none. Each copy draws its initial
    perturbation from its own generator, so copy ``i`` reproduces a single environment
    seeded alike, across autoresets too.
    """

    metadata: ClassVar[dict] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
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
        max_substep: float = 1e-3,
        dtype=np.float32,
        autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        **kwargs,
    ):
        reject_unknown(kwargs, "StrictFeedbackVectorEnv")
        self.num_envs = B = check_int(num_envs, "num_envs", minimum=1)
        limit, need = physical_memory(), B * BYTES_PER_COPY
        if limit is not None and need > limit:
            raise ConfigError(
                f"num_envs: {B:,} copies need at least {need / 1e9:.3g} GB ({BYTES_PER_COPY} "
                f"bytes each), more than the {limit / 1e9:.3g} GB of this machine's memory",
                key="num_envs",
            )
        if render_mode is not None:
            raise ConfigError(
                f"render_mode: expected None (nothing to render), got {render_mode!r}", key="render_mode"
            )
        given = autoreset_mode
        if isinstance(autoreset_mode, str):
            try:
                autoreset_mode = AutoresetMode(autoreset_mode)
            except ValueError:
                autoreset_mode = None
        if autoreset_mode not in AUTORESET_MODES:
            raise ConfigError(
                f"autoreset_mode: expected one of {[m.value for m in AUTORESET_MODES]}, got {given!r}",
                key="autoreset_mode",
            )
        self.task = task = TrackingTask(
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
        self.max_steps = task.steps_per_episode  # each copy truncates at t_end, or earlier if asked
        if max_episode_steps is not None:
            self.max_steps = min(self.max_steps, check_int(max_episode_steps, "max_episode_steps", minimum=1))
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.autoreset_mode = autoreset_mode
        self.render_mode = None
        self.n, self.dt, self.t_end = task.n, task.dt, task.t_end
        self.single_observation_space = task.observation_space
        self.single_action_space = task.action_space
        self.observation_space = batch_space(self.single_observation_space, B)
        self.action_space = batch_space(self.single_action_space, B)
        self._plants = SampledPlants(
            task.plant,
            task.reference,
            task.changes,
            num=B,
            dt=task.dt,
            t_end=task.t_end,
            max_substep=max_substep,
            device=task.device,
        )
        self._kw = task.kw
        self._rngs = [np.random.default_rng() for _ in range(B)]
        self._x0 = np.broadcast_to(task.x0, (B, self.n)).copy()  # the episodes' x0 (reset options)
        self._x = torch.zeros(B, self.n, **self._kw)
        self._k = np.zeros(B, dtype=np.int64)
        self._done = np.ones(B, dtype=bool)  # episodes that ended at the last step (NEXT_STEP: reset now)
        self._started = False

    # -- helpers ------------------------------------------------------------------------------
    def _observe(self, x: torch.Tensor, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(observations (B, 2 n + 1), e_1 (B,))`` for the states ``x`` at the sample indices ``k``."""
        rows = self._plants.observation_rows(torch.from_numpy(k * self.dt).to(**self._kw))
        return self.task.observations(x, rows), (x[:, 0] - rows[:, 0]).cpu().numpy()

    def _seeds(self, seed) -> list:
        """Each copy's seed, checked (nothing is seeded here): ``None`` for all, ``s + i`` for an
        integer ``s``, or the ``num_envs`` entries of a list, tuple or 1-d array, each ``None`` or an
        integer ``>= 0`` (numpy integers taken as Python ints, which gymnasium's generator needs)."""
        B = self.num_envs
        if isinstance(seed, np.ndarray) and seed.ndim == 0:
            seed = seed[()]
        if isinstance(seed, (list, tuple, np.ndarray)):
            bad = [i for i, s in enumerate(seed) if not is_seed(s)]
            if len(seed) != B or bad:
                why = f" ({seed[bad[0]]!r} for copy {bad[0]})" if len(seed) == B else ""
                raise ConfigError(
                    f"seed: expected None, an int >= 0 or {B} seeds (one per copy, each None or an int "
                    f">= 0), got {seed!r}{why}",
                    key="seed",
                )
            return [None if s is None else int(s) for s in seed]
        if seed is None:
            return [None] * B
        if not is_seed(seed):
            raise ConfigError(
                f"seed: expected None, an int >= 0 or {B} seeds (one per copy), got {seed!r}", key="seed"
            )
        s = int(seed)
        return [s + i for i in range(B)]

    def _start(self, mask: np.ndarray) -> None:
        """Start new episodes in the copies of ``mask``: ``k = 0``, ``x0`` plus each copy's draw."""
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            return
        x0 = np.stack([self.task.draw(self._x0[i], self._rngs[i]) for i in idx])
        self._x[torch.from_numpy(idx)] = torch.from_numpy(x0).to(**self._kw)
        self._k[idx] = 0
        self._done[idx] = False

    @staticmethod
    def _masked(info: dict) -> dict:
        """gymnasium's vector info: every key with its ``_key`` mask (all copies)."""
        out = {}
        for key, v in info.items():
            out[key] = v
            out["_" + key] = np.ones(len(v), dtype=bool)
        return out

    # -- the gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed=None, options: dict | None = None):
        """Start episodes in all copies (or those of ``options["reset_mask"]``, ``(num_envs,)`` bool).

        ``options["x0"]``: the initial state ``(n,)`` or one per copy ``(num_envs, n)``, kept for
        the copies' later autoresets.

        Returns
        -------
        ``(observations, info)``
        """
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        unknown = set(options) - set(RESET_OPTIONS)
        if unknown:
            raise ConfigError(
                f"options: unknown key(s) {sorted(unknown)}; expected some of "
                f"{[*RESET_OPTIONS, 'reset_mask']}",
                key="options",
            )
        B = self.num_envs
        if mask is None:
            mask = np.ones(B, dtype=bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == bool and mask.shape == (B,)):
            raise ConfigError(
                f"options['reset_mask']: expected a bool array of shape ({B},), got {mask!r:.80}",
                key="reset_mask",
            )
        if not self._started and not mask.all():
            raise ConfigError(
                "options['reset_mask']: the first reset must start every copy", key="reset_mask"
            )
        seeds = self._seeds(seed)
        checked = {}
        if "x0" in options:
            x0 = real_array(options["x0"], "options['x0']")
            if x0.shape not in ((self.n,), (B, self.n)):
                raise ShapeError(
                    f"options['x0']: expected shape ({self.n},) or ({B}, {self.n}), got {x0.shape}"
                )
            x0 = np.broadcast_to(x0, (B, self.n))
            checked = {i: self.task.initial_state(x0[i], "options['x0']") for i in np.flatnonzero(mask)}
        # everything checked: a refused reset changes nothing. Only the copies reset are seeded
        # (as SyncVectorEnv seeds only those of its reset_mask); a None seed keeps a generator.
        for i in np.flatnonzero(mask):
            if seeds[i] is not None:
                self._rngs[i] = gym.utils.seeding.np_random(seeds[i])[0]
        for i, row in checked.items():
            self._x0[i] = row
        self._start(mask)
        self._started = True
        obs, e_1 = self._observe(self._x, self._k)
        info = dict(t=self._k * self.dt, e_1=e_1)
        return obs, self._masked(info)

    def step(self, actions):
        """Advance every running copy by one sample interval, ``u = u_max * clip(action, -1, 1)`` held.

        Raises
        ------
        ShapeError, ConfigError
            For actions that are not ``(num_envs, 1)`` finite real numbers (nothing advances).
        gymnasium.error.ResetNeeded
            Before the first :meth:`reset`, or (``AutoresetMode.DISABLED``) for a copy whose
            episode ended and was not reset.
        """
        B = self.num_envs
        if not self._started:
            raise gym.error.ResetNeeded("StrictFeedbackVectorEnv.step: call reset() first")
        a = real_array(actions, "actions")
        if a.shape not in ((B, 1), (B,)):
            raise ShapeError(f"actions: expected shape ({B}, 1), got {a.shape}")
        a = a.reshape(B)
        if not np.isfinite(a).all():
            i = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ConfigError(f"actions: expected finite numbers, got {a[i]} for copy {i}", key="actions")
        mode = self.autoreset_mode
        resetting = self._done.copy() if mode == AutoresetMode.NEXT_STEP else np.zeros(B, dtype=bool)
        if mode == AutoresetMode.DISABLED and self._done.any():
            i = int(np.flatnonzero(self._done)[0])
            raise gym.error.ResetNeeded(
                f"StrictFeedbackVectorEnv.step: copy {i}'s episode has ended; reset it "
                "(options={'reset_mask': ...}) first (autoreset_mode DISABLED)"
            )
        a_c = np.clip(a, -1.0, 1.0)
        u = self.task.u_max * a_c
        k = self._k.copy()
        x, J = self._plants.step(self._x, torch.from_numpy(u).to(**self._kw), k)
        reward, terminated, termination, why = self.task.outcome(x, J, a_c, k)
        k1 = k + 1
        truncated = ~terminated & (k1 >= self.max_steps)
        running = ~resetting
        self._x = torch.where(torch.from_numpy(running).to(x.device).unsqueeze(-1), x, self._x)
        self._k = np.where(running, k1, self._k)
        reward = np.where(running, reward, 0.0)
        terminated, truncated = terminated & running, truncated & running
        termination = [None if r else v for v, r in zip(termination, resetting)]
        why = [None if r else v for v, r in zip(why, resetting)]
        self._done = np.where(running, terminated | truncated, self._done)
        self._start(resetting)  # NEXT_STEP: the copies that had ended start anew, this step
        obs, e_1 = self._observe(self._x, self._k)
        info = dict(
            t=self._k * self.dt,
            u=np.where(running, u, 0.0),
            e_1=e_1,
            saturated=running & (np.abs(a) > 1.0),
            termination=np.array(termination, dtype=object),
            why=np.array(why, dtype=object),
        )
        if mode == AutoresetMode.SAME_STEP and self._done.any():
            obs, info = self._reset_same_step(obs, info)
        else:
            info = self._masked(info)
        return obs, reward.astype(np.float64), terminated, truncated, info

    def _reset_same_step(self, obs: np.ndarray, info: dict) -> tuple[np.ndarray, dict]:
        """SAME_STEP: start the copies that just ended at once, as gymnasium's ``SyncVectorEnv`` does.

        Their ended step's observation goes to ``info["final_obs"]`` and its info to
        ``info["final_info"]`` (entries of the other copies ``None``, zero or false; every ``_key``
        mask and ``_final_obs``, ``_final_info`` true for the ended copies only). The returned
        observation and the main info of an ended copy are its reset's: ``t = 0``, the new
        ``e_1``, ``u = 0``, not saturated, ``termination`` and ``why`` ``None``.
        """
        ended = self._done.copy()
        final_obs = np.full(self.num_envs, None, dtype=object)
        for i in np.flatnonzero(ended):
            final_obs[i] = obs[i].copy()  # not a view: obs[i] becomes the new episode's
        final_info = {}
        for key, v in info.items():
            only = np.full_like(v, None) if v.dtype == object else np.zeros_like(v)
            only[ended] = v[ended]
            final_info[key], final_info["_" + key] = only, ended.copy()
        self._start(ended)
        new_obs, e_1 = self._observe(self._x, self._k)
        obs[ended] = new_obs[ended]
        info = {key: v.copy() for key, v in info.items()}
        info["t"] = self._k * self.dt
        info["e_1"][ended] = e_1[ended]
        info["u"][ended] = 0.0
        info["saturated"][ended] = False
        info["termination"][ended] = None
        info["why"][ended] = None
        info = self._masked(info)
        info.update(final_obs=final_obs, _final_obs=ended, final_info=final_info, _final_info=ended.copy())
        return obs, info

    def close_extras(self, **kwargs):
        self._started = False

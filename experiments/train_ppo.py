"""A short, seeded PPO run (stable-baselines3) on the tracking task: a learned policy against the zero action.

The paper's plant tracks ``y_d = 0.1`` from ``x(0) = 0`` (plus a seeded spread of 0.02) at 10 ms
samples over 2 s. The reward is scaled for a learner -- ``tracking_weight = 1 / (dt e_ref^2)`` with
``e_ref = 0.1``, so the zero action earns about -1 per step -- with a small effort penalty, and an
episode that leaves ``|x_i| <= x_max = 1`` ends with the termination penalty (no policy gains by
it). Training runs on ``--envs`` plants of :class:`~mann_torch.envs.StrictFeedbackVectorEnv`, stepped
as one tensor, behind a small adapter to stable-baselines3's ``VecEnv`` interface.

Needs the ``[rl]`` extra: ``pip install -e '.[gym,rl]'``. Run from the repository root::

    python experiments/train_ppo.py [--timesteps 40000] [--envs 16] [--seed 0]

It prints the evaluation returns (deterministic policy, 5 seeded episodes) of the zero action, the
untrained policy and the trained one, whether any episode terminated, and the final ``|e_1|``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

try:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv
except ImportError as exc:  # pragma: no cover - an example script
    raise SystemExit(f"this example needs stable-baselines3: pip install -e '.[gym,rl]' ({exc})") from None

from gymnasium.vector import AutoresetMode

import mann_torch as mt
from mann_torch.envs import StrictFeedbackEnv, StrictFeedbackVectorEnv

DT, T_END, E_REF = 0.01, 2.0, 0.1
TASK = dict(
    dt=DT,
    t_end=T_END,
    x0_spread=0.02,
    u_max=10.0,
    x_max=1.0,
    tracking_weight=1.0 / (DT * E_REF**2),
    effort_weight=0.01,
)


class BatchedVecEnv(VecEnv):
    """stable-baselines3's ``VecEnv`` over one :class:`StrictFeedbackVectorEnv` (same-step autoreset,
    the last observation of an ended episode in ``info["terminal_observation"]``, as SB3 expects)."""

    def __init__(self, num_envs: int, seed: int):
        self.vec = StrictFeedbackVectorEnv(num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **TASK)
        super().__init__(num_envs, self.vec.single_observation_space, self.vec.single_action_space)
        self._seed, self._actions = seed, None

    def reset(self):
        obs, _ = self.vec.reset(seed=self._seed)
        self._seed = None  # later resets continue each copy's generator
        return obs

    def step_async(self, actions):
        self._actions = np.asarray(actions).reshape(self.num_envs, 1)

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.vec.step(self._actions)
        done = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(done):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), done, infos

    def close(self):
        self.vec.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.vec, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        raise NotImplementedError("one batched environment: no per-copy attributes")

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise NotImplementedError("one batched environment: no per-copy methods")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        return range(self.num_envs) if indices is None else [indices] if isinstance(indices, int) else indices


def evaluate(policy, episodes: int = 5, seed: int = 1000) -> dict:
    """Returns, terminations and the final |e_1| of ``policy(obs) -> action`` over seeded episodes."""
    env = StrictFeedbackEnv(**TASK)
    returns, terminated_any, final_e = [], False, []
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        ret, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            ret += reward
            done = terminated or truncated
            terminated_any |= terminated
        returns.append(ret)
        final_e.append(abs(info["e_1"]))
    return dict(
        mean_return=float(np.mean(returns)), terminated=terminated_any, final_abs_e1=float(np.mean(final_e))
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=40_000)
    parser.add_argument("--envs", type=int, default=16, help="plants of the batched environment")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    venv = BatchedVecEnv(args.envs, args.seed)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=256,
        batch_size=512,
        learning_rate=3e-4,
        gamma=0.99,
        seed=args.seed,
        device="cpu",
        verbose=0,
    )

    def learned(obs):
        return model.predict(obs, deterministic=True)[0]

    zero = evaluate(lambda obs: np.zeros(1, dtype=np.float32))
    untrained = evaluate(learned)
    start = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    wall = time.perf_counter() - start
    trained = evaluate(learned)
    print(
        f"PPO, {args.timesteps} timesteps on {args.envs} batched plants, seed {args.seed}: {wall:.0f} s "
        f"({args.timesteps / wall:.0f} steps/s), torch {torch.__version__}, mann_torch {mt.__version__}\n"
    )
    print("| policy | mean return (5 episodes) | any terminated | final abs(e_1) |")
    print("|---|---|---|---|")
    for name, r in (("zero action", zero), ("untrained PPO", untrained), ("trained PPO", trained)):
        print(f"| {name} | {r['mean_return']:.1f} | {r['terminated']} | {r['final_abs_e1']:.4f} |")


if __name__ == "__main__":
    main()

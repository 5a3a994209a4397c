"""The paper's scenario 1 in the gymnasium environment, driven by the online (sampled-data) controller.

NN and MANN (the paper's constants, initial weights uniform on [0, 1), seed 0) each run one
episode of ``mann_torch.envs.StrictFeedbackEnv`` (the paper plant, ``y_d = 0.1``, ``f`` x20 at
5 s, x2 at 10 s, x1/40 at 20 s) with ``mann_torch.OnlineController`` sampling every ``--dt``
seconds; the settling times after each change (last exit from ``|e_1| <= 1e-4``) are printed
beside those of the continuous-time closed loop solved by ``mann_torch.simulate`` -- the
runner's numbers -- and MANN's reduction relative to NN.

Needs the ``[gym]`` extra: ``pip install -e '.[gym]'``. Run from the repository root::

    python experiments/gym_online.py [--dt 0.001] [--t-end 30]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import mann_torch as mt
from mann_torch.envs import StrictFeedbackEnv
from mann_torch.oracle.scipy_loop import settling_times

CONTROLLERS = {"NN": dict(memory="off"), "MANN": dict(memory="dynamic")}


def episode(memory: str, dt: float, t_end: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One episode; returns the sample times ``(K+1,)``, ``e_1`` ``(K+1,)`` and the return."""
    env = StrictFeedbackEnv(
        mt.paper_plant(), mt.Constant(0.1), mt.paper_scenario(1), dt=dt, t_end=t_end, dtype=np.float64
    )
    online = mt.OnlineController(
        mt.BacksteppingMANN(2, memory=memory, seed=0), mt.paper_plant(), mt.Constant(0.1)
    )
    obs, info = env.reset(seed=0)
    t, e_1, ret = [info["t"]], [info["e_1"]], 0.0
    done = False
    while not done:
        u = online.step(obs[: env.n], info["t"], env.dt)
        obs, reward, terminated, truncated, info = env.step(u.numpy().reshape(1) / env.u_max)
        if info["saturated"]:
            raise RuntimeError(f"|u| > u_max = {env.u_max} at t = {info['t']:g} s: raise u_max")
        t.append(info["t"])
        e_1.append(info["e_1"])
        ret += reward
        done = terminated or truncated
    if terminated:
        raise RuntimeError(f"the episode diverged at t = {info['t']:g} s")
    return np.array(t), np.array(e_1), ret


def continuous(memory: str, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    ctrl = mt.BacksteppingMANN(2, memory=memory, seed=0)
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), mt.paper_scenario(1))
    tr = mt.simulate(loop, torch.zeros(2), (0.0, t_end), dt_out=0.001, record="minimal", solver="fast")
    return tr.t.numpy(), tr.e[:, 0].numpy()


def _fmt(v):
    return "not settled" if v is None else f"{v:.3f}"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dt", type=float, default=0.001, help="sample period (s)")
    parser.add_argument("--t-end", type=float, default=30.0, help="episode length (s)")
    args = parser.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)  # small problems

    changes = [c for c in (5.0, 10.0, 20.0) if c < args.t_end]
    rows = {}
    for name, kw in CONTROLLERS.items():
        start = time.perf_counter()
        t, e_1, ret = episode(kw["memory"], args.dt, args.t_end)
        wall = time.perf_counter() - start
        tc, ec = continuous(kw["memory"], args.t_end)
        rows[name] = (
            settling_times(t, e_1, changes, t_end=args.t_end),
            settling_times(tc, ec, changes, t_end=args.t_end),
        )
        print(f"{name}: {len(t) - 1} steps of {args.dt * 1e3:g} ms in {wall:.0f} s, return {ret:.4e}")

    print(
        f"\nScenario 1, settling times (s) after each change; env + OnlineController at {args.dt * 1e3:g} ms"
    )
    print("vs the continuous-time loop (simulate); MANN's reduction relative to NN in parentheses.\n")
    print("| controller | loop | " + " | ".join(f"t = {c:g} s" for c in changes) + " |")
    print("|---|---|" + "---|" * len(changes))
    for name, (sampled, cont) in rows.items():
        for label, values in (("env + online", sampled), ("continuous", cont)):
            cells = []
            for i, v in enumerate(values):
                base = rows["NN"][0 if label == "env + online" else 1][i]
                red = "" if name == "NN" or v is None or not base else f" ({1 - v / base:.0%})"
                cells.append(_fmt(v) + red)
            print(f"| {name} | {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

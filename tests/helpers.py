"""Shared builders for the tests."""

from pathlib import Path

import torch

import mann_torch as mt

ROOT = Path(__file__).resolve().parents[1]  # the repository
PAPER = dict(N=6, n_s=1, K=20.0, C_w=10.0, C_v=10.0, kappa=0.0, k_z=0.0, c_w=0.75)
CONTROLLERS = {
    "nn": dict(memory="off"),
    "mann": dict(memory="dynamic"),
    "mann_cw0": dict(memory="dynamic", c_w=0.0),
}


def paper_loop(scenario=1, controller="mann", seed=0, **overrides):
    consts = {**PAPER, **CONTROLLERS[controller], **overrides}
    ctrl = mt.BacksteppingMANN(2, seed=seed, **consts)
    changes = scenario if isinstance(scenario, mt.ChangeSchedule) else mt.paper_scenario(scenario)
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), changes)


def three_scenarios_batched() -> mt.ChangeSchedule:
    """Scenarios 1, 2, 3 as one schedule with batch dim 3 (element k-1 is scenario k)."""
    C = mt.Change
    T = torch.tensor
    return mt.ChangeSchedule(
        [
            C(0.0, "shift", T([0.0, 0.001, 0.0])),
            C(5.0, "scale", T([20.0, 1.0, 200.0]), (1,)),
            C(5.0, "scale", T([20.0, 1.0, 1.0]), (2,)),
            C(5.0, "shift", T([0.0, 0.049, 0.0])),
            C(10.0, "scale", T([2.0, 1.0, 2.0]), (1,)),
            C(10.0, "scale", T([2.0, 1.0, 1.0]), (2,)),
            C(10.0, "shift", T([0.0, 0.05, 0.0])),
            C(20.0, "scale", T([1 / 40, 1.0, 1 / 400]), (1,)),
            C(20.0, "scale", T([1 / 40, 1.0, 1.0]), (2,)),
            C(20.0, "shift", T([0.0, -0.099, 0.0])),
        ]
    )


def third_order_plant() -> mt.StrictFeedbackPlant:
    """The 3rd-order example plant of experiments/example_plants.py (see its docstring)."""
    from experiments.example_plants import third_order

    return third_order()


def short_run(memory="dynamic", c_w=0.75, changes=((1.0, 20.0),), T=2.0):
    """A short scenario-like run (unbatched, float64) for the TensorBoard and figure tests."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        ctrl = mt.BacksteppingMANN(2, memory=memory, c_w=c_w, seed=0)
        sched = mt.ChangeSchedule([mt.Change(t, "scale", v) for t, v in changes])
        loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), sched)
        return mt.simulate(loop, torch.zeros(2), (0.0, T), rtol=1e-6, atol=1e-8)
    finally:
        torch.set_default_dtype(old)

"""The torch closed loop against the independent NumPy/SciPy oracle, with identical initial weights.

Each paper scenario to t = 30: e_1 agrees to 1e-7 and the settling times (oracle's
``settling_times`` on both trajectories) to 1e-3 s. Scenario 1 runs in the default suite
(MANN on torchdiffeq, the integrator of record; NN on the fast solver); the other runs are slow.
"""

import numpy as np
import pytest
import torch
from helpers import CONTROLLERS, PAPER, paper_loop

import mann_torch as mt
from mann_torch.oracle.scipy_loop import PaperClosedLoop, settling_times, simulate_scipy, uniform_weights

E1_TOL = 1e-7
SETTLING_TOL = 1e-3  # seconds
RTOL, ATOL = 1e-8, 1e-10


def _compare(scenario: int, controller: str, solver: str, seed: int = 0):
    weights = uniform_weights(seed)
    consts = {**PAPER, **CONTROLLERS[controller]}
    oracle = PaperClosedLoop(
        weights,
        memory=consts["memory"],
        N=consts["N"],
        n_s=consts["n_s"],
        K=consts["K"],
        C_w=consts["C_w"],
        C_v=consts["C_v"],
        kappa=consts["kappa"],
        k_z=consts["k_z"],
        c_w=consts["c_w"],
        y_d=0.1,
    )
    ref = simulate_scipy(oracle, scenario, t_end=30.0, rtol=RTOL, atol=ATOL)

    loop = paper_loop(scenario, controller, weights={k: torch.as_tensor(v) for k, v in weights.items()})
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 30.0), rtol=RTOL, atol=ATOL, record="minimal", solver=solver)

    t = tr.t.numpy()
    np.testing.assert_allclose(t, ref.t, rtol=0, atol=1e-12)
    e1 = tr.e[:, 0].numpy()
    err = np.abs(e1 - ref.e[:, 0]).max()
    assert err < E1_TOL, f"scenario {scenario} {controller}: max |e_1 torch - e_1 SciPy| = {err:.2e}"
    np.testing.assert_allclose(tr.u.numpy(), ref.u, rtol=0, atol=1e-4)  # u is K-amplified

    assert tr.change_times == ref.change_times
    st_torch = settling_times(t, e1, tr.change_times, t_end=30.0)
    st_ref = settling_times(ref.t, ref.e[:, 0], ref.change_times, t_end=30.0)
    for tc, a, b in zip(ref.change_times, st_torch, st_ref):
        assert (a is None) == (b is None), f"scenario {scenario} {controller}, change at {tc}: {a} vs {b}"
        if a is not None:
            assert abs(a - b) < SETTLING_TOL, (
                f"scenario {scenario} {controller}, change at {tc}: {a:.4f} vs {b:.4f} s"
            )
    return st_torch


def test_scenario1_mann_torchdiffeq_matches_oracle():
    settle = _compare(1, "mann", "torchdiffeq")
    assert all(s is not None for s in settle)  # MANN re-settles after every change


def test_scenario1_nn_fast_solver_matches_oracle():
    _compare(1, "nn", "fast")


@pytest.mark.slow
@pytest.mark.parametrize(
    "scenario, controller",
    [
        (1, "mann_cw0"),
        (2, "nn"),
        (2, "mann"),
        (2, "mann_cw0"),
        (3, "nn"),
        (3, "mann"),
        (3, "mann_cw0"),
    ],
)
def test_paper_scenarios_match_oracle(scenario, controller):
    _compare(scenario, controller, "torchdiffeq")

"""The paper's three scenarios to t = 30 for NN, MANN and c_w = 0; the theorem's settings; a 3rd-order plant.

Solved with the fast solver: these are properties of the closed loop, and the two solvers agree
(test_simulate, test_oracle_vs_torch).
"""

import pytest
import torch
from helpers import CONTROLLERS, PAPER, paper_loop, third_order_plant, three_scenarios_batched

import mann_torch as mt

BOUND = 10.0  # |x| stays far below this in every scenario


def test_batched_schedule_is_the_three_paper_scenarios():
    batched = three_scenarios_batched().intervals(0.0, 30.0, 2)
    for k in (1, 2, 3):
        solo = mt.paper_scenario(k).intervals(0.0, 30.0, 2)
        assert [(i.t_start, i.t_end) for i in solo] == [(i.t_start, i.t_end) for i in batched]
        for a, b in zip(solo, batched):
            torch.testing.assert_close(b.scale.expand(3, 2)[k - 1], a.scale)
            torch.testing.assert_close(b.offset.expand(3, 2)[k - 1], a.offset)


@pytest.mark.parametrize("controller", list(CONTROLLERS))
def test_paper_scenarios_run_bounded_and_settle(controller):
    loop = paper_loop(three_scenarios_batched(), controller)
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 30.0), record="minimal", solver="fast")
    assert tr.batch_shape == (3,)
    assert torch.isfinite(tr.x).all() and tr.x.abs().max() < BOUND
    final = tr.e[-1, :, 0].abs()
    assert final[0] < 1e-4 and final[1] < 1e-4, f"{controller}: final |e_1| = {final.tolist()}"
    assert final[2] < 1e-2  # scenario 3 (200x) is only required to stay bounded; it settles too


def test_theorem_settings_run_bounded():
    K = 20.0
    loop = paper_loop(1, "mann", kappa=K**-0.5, k_z=K)
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 30.0), record="minimal", solver="fast")
    assert torch.isfinite(tr.x).all() and tr.x.abs().max() < BOUND
    assert tr.W_hat_norm.max() < 1e3 and tr.mu_norm.max() < 1e3
    # a steady error of order 1e-3 remains (docs/paper.md), but tracking holds
    assert tr.e[-1, 0].abs() < 1e-2


def test_third_order_plant_tracks_a_sinusoid():
    """Plant: tests/helpers.third_order_plant (f3 couples x1 x2); y_d = 0.1 sin(t)."""
    plant = third_order_plant()
    ctrl = mt.BacksteppingMANN(3, **PAPER, memory="dynamic", init="normal", init_scale=0.1)
    loop = mt.ClosedLoop(plant, ctrl, mt.Sinusoid(amplitude=0.1, omega=1.0))
    tr = mt.simulate(loop, torch.zeros(3), (0.0, 10.0), rtol=1e-6, atol=1e-8, record="minimal", solver="fast")
    assert torch.isfinite(tr.x).all() and tr.x.abs().max() < BOUND
    late = tr.t > 7.0
    # tracks: the error stays below 10% of the reference amplitude (0.1) after the transient
    assert tr.e[late, 0].abs().max() < 0.1 * 0.1, f"max |e_1| late = {float(tr.e[late, 0].abs().max()):.3g}"

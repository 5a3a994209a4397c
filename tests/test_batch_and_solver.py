"""Batched equals looped; convergence order of a fixed-step solver; continuing a solve; dtype."""

import numpy as np
import torch
from conftest import BATCH_FIXED_TOL
from helpers import PAPER

import mann_torch as mt

B = 3


def _batched_loop(memory="dynamic"):
    K = torch.tensor([15.0, 20.0, 25.0])
    c_w = torch.tensor([0.75, 0.0, 0.5])
    ctrl = mt.BacksteppingMANN(2, **{**PAPER, "K": K, "c_w": c_w}, memory=memory, seed=1, batch_shape=(B,))
    changes = mt.ChangeSchedule([mt.Change(0.5, "scale", torch.tensor([20.0, 5.0, 2.0]))])
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(torch.tensor([0.1, 0.2, -0.1])), changes), ctrl


def _solo_loop(b, batched_ctrl, memory="dynamic"):
    K = [15.0, 20.0, 25.0][b]
    c_w = [0.75, 0.0, 0.5][b]
    w = {k: v[b] for k, v in batched_ctrl.weights_dict().items()}
    ctrl = mt.BacksteppingMANN(2, **{**PAPER, "K": K, "c_w": c_w}, memory=memory, weights=w)
    changes = mt.ChangeSchedule([mt.Change(0.5, "scale", [20.0, 5.0, 2.0][b])])
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant([0.1, 0.2, -0.1][b]), changes)


def test_batched_equals_looped_fixed_step():
    loop, ctrl = _batched_loop()
    x0 = torch.tensor([[0.0, 0.0], [0.05, -0.1], [0.1, 0.2]])
    tr = mt.simulate(loop, x0, (0.0, 1.0), method="rk4", step_size=1e-3, dt_out=0.01)
    for b in range(B):
        solo = mt.simulate(_solo_loop(b, ctrl), x0[b], (0.0, 1.0), method="rk4", step_size=1e-3, dt_out=0.01)
        err = (tr.x[:, b] - solo.x).abs().max()
        assert err < BATCH_FIXED_TOL, f"element {b}: {err:.3e}"
        assert (tr.final_state[b] - solo.final_state).abs().max() < BATCH_FIXED_TOL
        assert (tr.u[:, b] - solo.u).abs().max() < BATCH_FIXED_TOL * 1e3  # u is K-amplified


def test_batched_equals_looped_dopri5_to_tolerance():
    loop, ctrl = _batched_loop()
    x0 = torch.zeros(2)
    rtol, atol = 1e-9, 1e-11
    tr = mt.simulate(loop, x0, (0.0, 1.5), rtol=rtol, atol=atol)
    for b in range(B):
        solo = mt.simulate(_solo_loop(b, ctrl), x0, (0.0, 1.5), rtol=rtol, atol=atol)
        # different (shared vs own) step sizes: agreement to the solver's tolerance scale
        assert (tr.x[:, b] - solo.x).abs().max() < 1e-6


def _fitted_order(method, T, steps):
    """Slope of log |y_h - y_{h/2}| against log h (Richardson: no reference solution needed)."""
    from helpers import paper_loop

    def final(h):
        return mt.simulate(
            paper_loop(1, "mann"),
            torch.zeros(2),
            (0.0, T),
            method=method,
            step_size=h,
            dt_out=T,
            max_segment=None,
        ).final_state

    hs = [T / k for k in steps]
    ys = [final(h) for h in hs] + [final(hs[-1] / 2)]
    diffs = np.array([float((ys[i] - ys[i + 1]).abs().max()) for i in range(len(hs))])
    return np.polyfit(np.log(hs), np.log(diffs), 1)[0], diffs


def test_rk4_convergence_order():
    order, diffs = _fitted_order("rk4", 0.4, [256, 512, 1024])
    assert 3.7 < order < 4.3, f"fitted order {order:.2f}, differences {diffs}"


def test_euler_convergence_order():
    order, diffs = _fitted_order("euler", 0.2, [512, 1024, 2048])
    assert 0.9 < order < 1.1, f"fitted order {order:.2f}, differences {diffs}"


def test_continue_learning_from_final_state():
    """Two solves [0, 1] + [1, 2] with load_state in between equal one solve over [0, 2] (fixed step)."""
    from helpers import paper_loop

    full = mt.simulate(
        paper_loop(1, "mann"), torch.zeros(2), (0.0, 2.0), method="rk4", step_size=1e-3, dt_out=0.1
    )
    loop = paper_loop(1, "mann")
    first = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), method="rk4", step_size=1e-3, dt_out=0.1)
    loop.load_state(first.final_state)
    x1 = first.final_state[:2]
    # the same change schedule, shifted: nothing changes in [0, 2] for scenario 1 anyway
    second = mt.simulate(loop, x1, (1.0, 2.0), method="rk4", step_size=1e-3, dt_out=0.1)
    assert (second.final_state - full.final_state).abs().max() < 1e-12
    # the buffers hold the learned weights, not the initial ones
    W0 = paper_loop(1, "mann").controller.steps[0].W_hat
    assert (loop.controller.steps[0].W_hat - W0).abs().max() > 1e-3


def test_float32_and_dtype_follow_inputs():
    ctrl = mt.BacksteppingMANN(2, **PAPER, dtype=torch.float32)
    loop = mt.ClosedLoop(mt.paper_plant(dtype=torch.float32), ctrl, mt.Constant(0.1, dtype=torch.float32))
    tr = mt.simulate(loop, torch.zeros(2, dtype=torch.float32), (0.0, 0.5), rtol=1e-5, atol=1e-7)
    assert tr.x.dtype == torch.float32 and tr.u.dtype == torch.float32
    loop64 = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, **PAPER), mt.Constant(0.1)).double()
    assert loop64.initial_state(torch.zeros(2)).dtype == torch.float64


def test_default_dtype_is_float64():
    ctrl = mt.BacksteppingMANN(2)
    assert ctrl.steps[0].W_hat.dtype == torch.float64

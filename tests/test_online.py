"""``OnlineController`` in a sampled-data loop: the paper plant simulated by SciPy.

The plant is written in NumPy (``tests/sampled.py``, independent of ``mann_torch.plants``) and
integrated by ``solve_ivp`` (DOP853, tight tolerances) between samples with ``u`` held; the
controller sees the state only at the samples. As the sample period shrinks the loop converges, at first
order (the zero-order hold), to the continuous-time closed loop solved by ``simulate()``.
"""

import itertools
import math

import numpy as np
import pytest
import torch
from helpers import CONTROLLERS, PAPER
from sampled import sampled_loop

import mann_torch as mt
from mann_torch.online import _interval
from mann_torch.oracle.scipy_loop import settling_times

PERIODS = (0.01, 0.005, 0.002, 0.001)
ORDER_TOL = 0.15  # fitted order within 1 +- this
SETTLING_RTOL = 0.02  # the 2 %
EXACT_TOL = 1e-12


@pytest.fixture(autouse=True)
def one_thread():
    """Small problems: one intra-op thread (a loaded machine makes torch's parallel regions on tiny
    tensors, e.g. a batched softmax, take milliseconds); the conftest restores the count."""
    torch.set_num_threads(1)


def paper_controller(controller="mann", **overrides):
    return mt.BacksteppingMANN(2, seed=0, **{**PAPER, **CONTROLLERS[controller], **overrides})


def continuous(ctrl, schedule, t_end, dt_out):
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), schedule)
    return mt.simulate(loop, torch.zeros(2), (0.0, t_end), dt_out=dt_out, rtol=1e-11, atol=1e-13)


def fitted_order(periods, errors):
    return float(np.polyfit(np.log(periods), np.log(errors), 1)[0])


def convergence(controller, schedule, t_end, periods=PERIODS):
    """Max |x_sampled - x_continuous| on the common 10 ms grid, and the final weights' error, per period."""
    ctrl = paper_controller(controller)
    ref = continuous(ctrl, schedule, t_end, max(periods))
    x_errors, w_errors, runs = [], [], {}
    for dt in periods:
        online = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1))
        t, x = sampled_loop(online, schedule, np.zeros(2), t_end, dt)
        every = round(max(periods) / dt)
        x_errors.append(np.abs(x[::every, 0] - ref.x.numpy()).max())
        w_errors.append((online.theta - ref.final_state[2:]).abs().max().item())
        runs[dt] = (t, x[:, 0])
    return x_errors, w_errors, runs, ref


def test_sampled_loop_converges_to_continuous_loop_at_first_order():
    """0.2 s with a x20 change of f at 0.1 s: the error falls as the period to the first power."""
    schedule = mt.ChangeSchedule([mt.Change(0.1, "scale", 20.0)])
    x_err, w_err, _, _ = convergence("mann", schedule, 0.2)
    for errors in (x_err, w_err):
        assert all(a > b for a, b in itertools.pairwise(errors)), errors
        order = fitted_order(PERIODS, errors)
        assert abs(order - 1.0) < ORDER_TOL, (order, errors)


@pytest.mark.slow
def test_scenario1_convergence_and_settling_times_at_1ms():
    """The full 30 s scenario 1: order of convergence over 10..1 ms, and the settling times of the
    1 ms loop within 2 % of the continuous-time loop's (MANN and NN)."""
    schedule = mt.paper_scenario(1)
    for controller in ("mann", "nn"):
        periods = PERIODS if controller == "mann" else (0.001,)
        x_err, _, runs, _ = convergence(controller, schedule, 30.0, periods)
        if controller == "mann":
            order = fitted_order(periods, x_err)
            print(f"scenario 1, 30 s: max |x - x_cont| {x_err} at {periods} s: order {order:.3f}")
            assert abs(order - 1.0) < ORDER_TOL, (order, x_err)
        ref = continuous(paper_controller(controller), schedule, 30.0, 0.001)
        t, x1 = runs[0.001]
        st = settling_times(t, x1[:, 0] - 0.1, [5.0, 10.0, 20.0], t_end=30.0)
        st_ref = settling_times(ref.t.numpy(), ref.e[:, 0].numpy(), [5.0, 10.0, 20.0], t_end=30.0)
        print(f"{controller}: settling at 1 ms {st}, continuous {st_ref}")
        for a, b in zip(st, st_ref):
            assert a is not None and b is not None
            assert abs(a - b) <= SETTLING_RTOL * b, (controller, st, st_ref)


def test_first_control_is_the_closed_loop_input():
    """``u`` at a sample is eq. u of the closed loop at the same time, state and weights (a sinusoid,
    so ``y_d`` and its derivatives are read at ``t``)."""
    ctrl = paper_controller()
    ref = mt.Sinusoid(0.1, 2.0, 0.3)
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, ref)
    online = mt.OnlineController(ctrl, mt.paper_plant(), ref)
    x = torch.tensor([0.05, -0.2])
    u = online.step(x, 0.7, 0.001)
    want = loop.evaluate(torch.tensor(0.7), loop.initial_state(x)).control.u
    torch.testing.assert_close(u, want, rtol=0, atol=EXACT_TOL)


def test_interval_integration_is_converged():
    """RK4 with one step per 10 ms sample and tight dopri5 agree far below the zero-order-hold error."""
    ctrl = paper_controller()
    states = []
    for kw in (
        dict(method="rk4", substeps=1),
        dict(method="rk4", substeps=8),
        dict(method="dopri5", rtol=1e-12, atol=1e-14),
    ):
        online = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1), **kw)
        x = torch.tensor([0.02, -0.1])
        for k in range(5):
            online.step(x + 0.01 * k, 0.01 * k, 0.01)
        states.append(online.theta)
    assert (states[0] - states[2]).abs().max() < 1e-9  # measured 7e-11
    assert (states[1] - states[2]).abs().max() < 1e-11  # measured 7e-13
    assert (states[0] - states[1]).abs().max() > 0  # the substeps are really taken


def test_batches_equal_solo_runs():
    """Any leading batch shape; element b of a batched controller is the solo run of element b."""
    B = (2, 3)
    K = torch.tensor([15.0, 20.0, 25.0])
    ctrl = paper_controller(K=K, batch_shape=B)
    online = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1))
    gen = torch.Generator().manual_seed(1)
    xs = [0.1 * torch.randn(*B, 2, generator=gen) for _ in range(3)]
    us = torch.stack([online.step(x, 0.002 * k, 0.002) for k, x in enumerate(xs)])
    assert us.shape == (3, *B)
    assert online.theta.shape == (*B, ctrl.layout.D - 2)
    w = ctrl.weights_dict()
    for i, j in [(0, 0), (1, 2)]:
        solo = paper_controller(K=K[j], weights={k: v[i, j] for k, v in w.items()})
        solo_online = mt.OnlineController(solo, mt.paper_plant(), mt.Constant(0.1))
        u_solo = torch.stack([solo_online.step(x[i, j], 0.002 * k, 0.002) for k, x in enumerate(xs)])
        torch.testing.assert_close(us[:, i, j], u_solo, rtol=0, atol=EXACT_TOL)
        torch.testing.assert_close(online.theta[i, j], solo_online.theta, rtol=0, atol=EXACT_TOL)


def test_unbatched_controller_takes_the_measurements_batch():
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    assert online.batch_shape == ()
    u = online.step(torch.zeros(4, 2), 0.0, 0.001)
    assert u.shape == (4,) and online.batch_shape == (4,)
    assert online.step(torch.zeros(2), 0.001, 0.001).shape == (4,)  # broadcasts to the batch
    with pytest.raises(mt.ShapeError, match=r"x: expected shape \(\*batch, 2\).*\(4,\).*got \(3, 2\)"):
        online.step(torch.zeros(3, 2), 0.002, 0.001)
    online.reset()
    assert online.step(torch.zeros(3, 2), 0.0, 0.001).shape == (3,)


@pytest.mark.parametrize(
    ("x", "error", "match"),
    [
        (torch.zeros(3), mt.ShapeError, r"x: expected shape \(\*batch, 2\), got \(3,\)"),
        (torch.zeros(2, 1), mt.ShapeError, r"x: expected shape \(\*batch, 2\), got \(2, 1\)"),
        (
            torch.tensor([0.0, math.nan]),
            mt.ConfigError,
            r"x: expected a finite measurement, got nan at x\[1\]",
        ),
        (torch.tensor([[0.0, 0.0], [math.inf, 0.0]]), mt.ConfigError, r"got inf at x\[1, 0\]"),
    ],
)
def test_bad_measurement_is_rejected_and_leaves_the_state(x, error, match):
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    online.step(torch.tensor([0.01, 0.0]), 0.0, 0.001)
    before = {k: v.clone() for k, v in online.state_dict().items()}
    with pytest.raises(error, match=match):
        online.step(x, 0.001, 0.001)
    after = online.state_dict()
    assert before.keys() == after.keys()
    for k in before:
        torch.testing.assert_close(after[k], before[k], rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize(
    ("t", "dt", "match"),
    [
        (0.001, 0.0, r"dt: expected a sample period > 0, got 0.0"),
        (0.001, -1e-3, r"dt: expected a sample period > 0"),
        (0.001, math.nan, r"dt: expected a finite number, got nan"),
        (math.inf, 0.001, r"t: expected a finite number, got inf"),
        (0.0, 0.001, r"t: expected t >= 0.001 \(the time the controller's state has reached"),
        ("0.1", 0.001, r"t: expected a finite number, got '0.1'"),
    ],
)
def test_bad_times_are_rejected(t, dt, match):
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    online.step(torch.zeros(2), 0.0, 0.001)
    theta = online.theta.clone()
    with pytest.raises(mt.ConfigError, match=match):
        online.step(torch.zeros(2), t, dt)
    assert torch.equal(online.theta, theta) and float(online.t) == 0.001


def test_non_finite_state_is_an_error_and_leaves_the_state():
    """A huge measurement drives the weights to overflow in one interval: SimulationError, state kept."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), max_abs_state=1e300)
    theta = online.theta.clone()
    with pytest.raises(
        mt.SimulationError, match=r"state (W_hat|V_hat|mu)_.* became (nan|-?inf) \(non-finite"
    ):
        online.step(torch.tensor([1e150, 1e150]), 0.0, 1.0)
    assert torch.equal(online.theta, theta) and not online.started


def test_state_dict_round_trip_and_reset():
    ctrl = paper_controller()
    online = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1))
    x = torch.tensor([[0.01, 0.0], [0.05, -0.1]])
    first = online.step(x, 0.0, 0.002)
    for k in range(1, 4):
        online.step(x * k, 0.002 * k, 0.002)
    saved = online.state_dict()

    fresh = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    assert fresh.batch_shape == ()
    fresh.load_state_dict(saved)
    assert fresh.batch_shape == (2,) and float(fresh.t) == pytest.approx(0.008)
    for k in range(4, 7):
        torch.testing.assert_close(
            fresh.step(x, 0.002 * k, 0.002), online.step(x, 0.002 * k, 0.002), rtol=0, atol=0
        )
    torch.testing.assert_close(fresh.theta, online.theta, rtol=0, atol=0)
    assert set(fresh.weights()) == {"W_hat_1", "V_hat_1", "mu_1", "W_hat_2", "V_hat_2", "mu_2"}

    online.reset()
    assert not online.started and online.batch_shape == ()
    torch.testing.assert_close(online.theta, ctrl.flat_weights(()), rtol=0, atol=0)
    torch.testing.assert_close(online.step(x, 0.0, 0.002), first, rtol=0, atol=0)
    for name, w in ctrl.weights_dict().items():  # the wrapped controller's buffers were never touched
        torch.testing.assert_close(w, paper_controller().weights_dict()[name], rtol=0, atol=0)


@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_a_held_state_dict_keeps_the_state_it_was_saved_at(compile):
    """step fills ``t`` in place: a state dict saved earlier still reads the saved time and weights,
    and one dict loaded with ``assign=True`` into two controllers gives each its own time."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=compile)
    x = torch.tensor([[0.01, 0.0], [0.05, -0.1]])
    online.step(x, 0.0, 0.002)
    saved = online.state_dict()
    copy = {k: v.clone() for k, v in saved.items()}
    for k in range(1, 4):
        online.step(x * k, 0.002 * k, 0.002)
    assert float(online.t) == pytest.approx(0.008)
    for k, v in saved.items():
        torch.testing.assert_close(v, copy[k], rtol=0, atol=0, msg=k)

    a, b = (mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1)) for _ in "ab")
    for each in (a, b):
        each.load_state_dict(saved, assign=True)
    u_a = a.step(x, 0.002, 0.002)
    assert float(a.t) == pytest.approx(0.004) and float(b.t) == pytest.approx(0.002)
    torch.testing.assert_close(b.step(x, 0.002, 0.002), u_a, rtol=0, atol=0)  # b was not moved on
    torch.testing.assert_close(saved["t"], copy["t"], rtol=0, atol=0)


@pytest.mark.parametrize(
    "rhs, method, compile",
    [
        ("stacked", "rk4", False),
        ("stacked", "dopri5", False),
        ("reference", "rk4", False),
        pytest.param("stacked", "rk4", True, marks=pytest.mark.slow),
    ],
)
def test_a_batch_of_no_plants_steps_to_empty_results(rhs, method, compile):
    online = mt.OnlineController(
        paper_controller(), mt.paper_plant(), mt.Constant(0.1), rhs=rhs, method=method, compile=compile
    )
    D = online.theta.shape[-1]
    u = online.step(torch.zeros(0, 2), 0.0, 0.002)
    assert u.shape == (0,) and online.theta.shape == (0, D) and float(online.t) == pytest.approx(0.002)
    assert online.step(torch.zeros(0, 2), 0.002, 0.002).shape == (0,)
    with pytest.raises(mt.ShapeError, match=r"x: expected shape .* broadcasts to \(0,\)"):
        online.step(torch.zeros(3, 2), 0.004, 0.002)


@pytest.mark.parametrize("batch", [(), (64,)])
def test_a_big_finite_u_passes_the_fused_check_without_the_slow_one(batch, monkeypatch):
    """``max_abs_state`` bounds the state, not ``u``: a ``u`` above it (and finite) must not send
    every step through the slow per-entry check (``_check``), nor raise."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), max_abs_state=5.0)
    slow = []
    monkeypatch.setattr(online, "_check", lambda *a: slow.append(a))
    x = torch.tensor([0.5, -0.5]).expand(*batch, 2)
    for k in range(5):
        u = online.step(x, 0.001 * k, 0.001)
    assert float(u.abs().max()) > 5.0 > float(online.theta.abs().max())  # measured 1504 and 1.79
    assert slow == []


def test_dopri5_after_a_short_interval_steps_normal_ones_and_reset_forgets_its_work():
    """The work estimate of dopri5 scales only the evaluations beyond one step's with the interval:
    a jittered 1e-7 s interval (8 evaluations) must not make a 1 ms one look like 80,000."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), method="dopri5")
    x = torch.tensor([0.01, 0.0])
    online.step(x, 0.0, 1e-3)
    online.step(x, 1e-3, 1e-7)
    for _ in range(3):
        online.step(x, float(online.t), 1e-3)
    online.step(x, float(online.t), 0.02)  # 14 evaluations: 6 beyond one step's 8
    theta = online.theta.clone()
    with pytest.raises(
        mt.SimulationError, match=r"dt = 1e\+06 s would need about 3e\+08 .* more than max_nfe"
    ):
        online.step(x, float(online.t), 1e6)  # refused before solving
    assert torch.equal(online.theta, theta)
    online.reset()
    online.max_nfe = 35  # from the last step's work 0.1 s would look like 38; it needs 32
    online.step(x, 0.0, 0.1)  # reset forgot that work: solved, not refused up front


def test_sample_times_are_compared_to_rounding_not_to_a_fixed_slack():
    """``k * dt`` against the time reached (the sum of the last ``t`` and ``dt``) is the same time in
    float64 and in a float32 module (its ``t`` buffer rounds); a time earlier by more than rounding
    is refused, also at ``t = 1e6`` s (0.9 ms back was accepted with a slack of 1e-9 relative)."""
    x = torch.tensor([0.01, 0.0])
    for online in (
        mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1)),
        mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1)).float(),
    ):
        for k in range(100):
            online.step(x, k * 1e-3, 1e-3)
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    online.step(x, 1e6, 1e-3)
    online.step(x, 1e6 + 1e-3, 1e-3)
    with pytest.raises(mt.ConfigError, match=r"t: expected t >= 1000000\.002"):
        online.step(x, 1e6 + 2e-3 - 0.9e-3, 1e-3)
    online.step(x, np.float32(1e6 + 2e-3), 1e-3)  # a float32 clock: its own rounding is allowed


def test_load_state_dict_rebuilds_the_step_with_the_loaded_constants_and_is_all_or_nothing():
    x = torch.tensor([[0.01, 0.0], [0.05, -0.1]])

    def make(K):
        return mt.OnlineController(mt.BacksteppingMANN(2, seed=0, K=K), mt.paper_plant(), mt.Constant(0.1))

    src = make(50.0)
    src.step(x, 0.0, 1e-3)
    started, fresh = make(20.0), make(20.0)
    started.step(x, 0.0, 1e-3)  # its stacked step is built, with K = 20
    started.load_state_dict(src.state_dict())
    fresh.load_state_dict(src.state_dict())
    torch.testing.assert_close(started.step(x, 1e-3, 1e-3), fresh.step(x, 1e-3, 1e-3), rtol=0, atol=0)

    online = make(20.0)
    online.step(x[0], 0.0, 1e-3)
    before = {k: v.clone() for k, v in online.state_dict().items()}
    bad = dict(src.state_dict())
    del bad["controller.K"]
    with pytest.raises(RuntimeError, match="Missing key"):
        online.load_state_dict(bad)
    after = online.state_dict()
    assert after.keys() == before.keys()
    for k, v in before.items():
        torch.testing.assert_close(after[k], v, rtol=0, atol=0, msg=k)
    assert online.step(x[0], 1e-3, 1e-3).shape == ()


@pytest.mark.parametrize("rhs", ["stacked", "reference"])
def test_max_wall_s_holds_on_every_path(rhs):
    online = mt.OnlineController(
        paper_controller(), mt.paper_plant(), mt.Constant(0.1), rhs=rhs, substeps=50, max_wall_s=1e-6
    )
    theta = online.theta.clone()
    with pytest.raises(mt.SimulationError, match="more than max_wall_s"):
        online.step(torch.tensor([0.01, 0.0]), 0.0, 1e-3)
    assert torch.equal(online.theta, theta) and not online.started


def test_evaluate_and_step_refuse_odd_inputs_by_name():
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    x = torch.tensor([0.01, 0.0])
    with pytest.raises(mt.ConfigError, match=r"x: expected a finite measurement, got nan at x\[0\]"):
        online.evaluate(torch.tensor([math.nan, 0.0]), 0.0)
    for t, match in [
        (10**400, "t: expected a finite number, got one too large for a float"),
        (torch.tensor(0.0, device="meta"), "t: expected a number, got a tensor on the meta device"),
        (np.zeros(2), r"t: expected a number, got an array of shape \(2,\)"),
    ]:
        with pytest.raises(mt.ConfigError, match=match):
            online.step(x, t, 1e-3)
    with pytest.raises(mt.ConfigError, match=r"x: .* got a torch\.sparse_coo tensor"):
        online.step(x.to_sparse(), 0.0, 1e-3)
    assert not online.started
    u = online.step(np.array([0.01, 0.0], np.longdouble), np.array(0.0), 1e-3)  # a 0-dim array t
    fresh = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    torch.testing.assert_close(u, fresh.step(x.double(), 0.0, 1e-3), rtol=0, atol=0)


def test_load_state_dict_rejects_another_layout():
    nn_online = mt.OnlineController(paper_controller("nn"), mt.paper_plant(), mt.Constant(0.1))
    mann_online = mt.OnlineController(paper_controller("mann"), mt.paper_plant(), mt.Constant(0.1))
    with pytest.raises(RuntimeError, match=r"theta: expected shape \(\*batch, 260\), got \(272,\)"):
        nn_online.load_state_dict(mann_online.state_dict())


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("theta", math.nan, r"theta: expected finite values with \|theta\| <= max_abs_state = 1e\+08"),
        ("theta", 1e200, r"theta: expected finite values"),
        ("t", math.inf, r"t: expected a finite time \(or nan: not started\), got inf"),
    ],
    ids=["theta-nan", "theta-1e200", "t-inf"],
)
def test_attack_load_state_dict_refuses_values_and_keeps_the_state(key, value, match):
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    online.step(X, 0.0, 0.002)
    before = {k: v.clone() for k, v in online.state_dict().items()}
    bad = {k: v.clone() for k, v in before.items()}
    bad[key] = torch.full_like(bad[key], value) if key == "t" else bad[key].fill_(value)
    with pytest.raises(RuntimeError, match=match):
        online.load_state_dict(bad)
    for k, v in online.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0)


def test_dtype_and_device_follow_the_module():
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1)).float()
    u = online.step(np.zeros(2), 0.0, 0.001)  # an array-like measurement is converted
    assert u.dtype == torch.float32 and u.device == online.theta.device
    assert online.theta.dtype == torch.float32


def test_options_are_checked():
    args = (paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    with pytest.raises(mt.ConfigError, match=r"OnlineController: unknown keyword argument.*: step_size"):
        mt.OnlineController(*args, step_size=0.1)
    with pytest.raises(mt.ConfigError, match=r"method: expected one of \('rk4', 'dopri5'\), got 'euler'"):
        mt.OnlineController(*args, method="euler")
    with pytest.raises(mt.ConfigError, match="substeps: expected an integer >= 1, got 0"):
        mt.OnlineController(*args, substeps=0)
    with pytest.raises(mt.ConfigError, match="plant: expected order n = 2"):
        mt.OnlineController(args[0], mt.paper_plant(3), args[2])
    with pytest.raises(mt.ConfigError, match="reference: expected a Reference, got float"):
        mt.OnlineController(args[0], args[1], 0.1)


# ---------------------------------------------------------------------------------------------
# The attack on OnlineController, as a table that can be rerun: each row builds a controller,
# takes one good step (so that there is a state to keep), then makes the bad call, which must
# raise the package's error naming the argument and leave the state as it was.

X = (0.01, 0.0)


def _bad_dtype_plant():
    return mt.OnlineController(paper_controller().float(), mt.paper_plant(), mt.Constant(0.1))


# id, controller keywords, call (online -> None), error, message
ATTACKS = [
    (
        "dopri5-dt-1e6",
        dict(method="dopri5"),
        lambda o: o.step(X, 0.002, 1e6),
        mt.SimulationError,
        # after a 2 ms interval solved in one step the rate is not known: refused while solving
        r"needed more than max_nfe=1000 right-hand-side evaluations",
    ),
    (
        "dopri5-dt-1e6-first-step",
        dict(method="dopri5", max_nfe=200),
        None,
        mt.SimulationError,
        r"needed more than max_nfe=200 right-hand-side evaluations",
    ),
    (
        "dopri5-wall-budget",
        dict(method="dopri5", max_wall_s=1e-9),
        None,
        mt.SimulationError,
        r"needed more than max_wall_s of wall-clock time",
    ),
    (
        "rk4-dt-1e6",
        {},
        lambda o: o.step(X, 0.002, 1e6),
        mt.SimulationError,
        r"state (W_hat|V_hat|mu)_\d.* became .* above max_abs_state=1e\+08\) at t = 1e\+06 s",
    ),
    (
        "t+dt-overflow",
        {},
        lambda o: o.step(X, 1e308, 1e308),
        mt.ConfigError,
        r"dt: expected t \+ dt to be finite, got t \+ dt = inf",
    ),
    (
        "t+dt==t",
        {},
        lambda o: o.step(X, 1e20, 1e-3),
        mt.ConfigError,
        r"dt: expected t < t \+ dt/1 < \.\.\. < t \+ dt in torch.float64 .* below the resolution of t",
    ),
    (
        "substep-below-resolution",
        dict(substeps=4),
        lambda o: o.step(X, 1.0, 1e-16),
        mt.ConfigError,
        r"dt: expected t < t \+ dt/4 <",
    ),
    (
        "x-1e200",
        {},
        lambda o: o.step((1e200, 0.0), 0.002, 1e-3),
        mt.ConfigError,
        r"x: expected \|x_i\| <= max_abs_state = 1e\+08, got 1e\+200 at x\[0\]",
    ),
    (
        "x-string",
        {},
        lambda o: o.step("0.1, 0.2", 0.002, 1e-3),
        mt.ConfigError,
        r"x: expected a real measurement \(\*batch, 2\), got str '0.1, 0.2'",
    ),
    (
        "x-None",
        {},
        lambda o: o.step(None, 0.002, 1e-3),
        mt.ConfigError,
        r"x: expected a real measurement .*None",
    ),
    (
        "x-meta",
        {},
        lambda o: o.step(torch.zeros(2, device="meta"), 0.002, 1e-3),
        mt.ConfigError,
        r"x: expected a measurement with values, got a tensor on the meta device",
    ),
    (
        "x-complex",
        {},
        lambda o: o.step(torch.tensor([0.01 + 1j, 0.0]), 0.002, 1e-3),
        mt.ConfigError,
        r"x: expected a real measurement .* got complex numbers \(the imaginary part would be lost\)",
    ),
    (
        "x-complex-array",
        {},
        lambda o: o.step(np.array([0.01 + 1j, 0.0]), 0.002, 1e-3),
        mt.ConfigError,
        r"got complex numbers",
    ),
    (
        "x-bool",
        {},
        lambda o: o.step(torch.tensor([True, False]), 0.002, 1e-3),
        mt.ConfigError,
        r"x: expected a real measurement .* got bool",
    ),
    ("t-complex", {}, lambda o: o.step(X, 0.002 + 0j, 1e-3), mt.ConfigError, r"t: expected a finite number"),
    (
        "dt-tensor-of-two",
        {},
        lambda o: o.step(X, 0.002, torch.ones(2)),
        mt.ConfigError,
        r"dt: expected a number, got a tensor of shape \(2,\)",
    ),
    # a second round of cases, on the controller as it now is
    (
        "x-batch-beyond-memory",
        {},
        lambda o: o.step(torch.zeros(1, 2).expand(10**12, 2), 0.002, 1e-3),
        mt.ConfigError,
        r"x: a step of 1,000,000,000,000 plants with 274 state entries each needs about .* GB of this "
        r"machine's memory; the controller's state is unchanged",
    ),
    (
        "x-float32-huge-batch-not-converted",
        {},
        lambda o: o.step(torch.zeros(1, 2, dtype=torch.float32).expand(10**12, 2), 0.002, 1e-3),
        mt.ConfigError,
        r"x: a step of 1,000,000,000,000 plants",
    ),
]


@pytest.mark.parametrize("rhs", ["stacked", "reference"])
@pytest.mark.parametrize(
    ("kw", "call", "error", "match"), [r[1:] for r in ATTACKS], ids=[r[0] for r in ATTACKS]
)
def test_attack_is_refused_by_name_and_leaves_the_state(kw, call, error, match, rhs):
    """Each attack on both right-hand sides: the same error, the state untouched."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), rhs=rhs, **kw)
    if call is None:  # the first step itself is the attack: nothing to estimate from
        with pytest.raises(error, match=match):
            online.step(X, 0.0, 1e6)
        assert not online.started
        return
    online.step(X, 0.0, 0.002)
    before = {k: v.clone() for k, v in online.state_dict().items()}
    with pytest.raises(error, match=match):
        call(online)
    after = online.state_dict()
    for k in before:
        torch.testing.assert_close(after[k], before[k], rtol=0, atol=0, equal_nan=True)
    online.step(X, 0.002, 0.002)  # and it goes on


# id, build, error, message
BAD_BUILDS = [
    (
        "float-controller-float64-plant",
        _bad_dtype_plant,
        mt.ConfigError,
        r"plant: expected torch.float32 on cpu \(the controller's K\), got a as torch.float64",
    ),
    (
        "float64-controller-float-reference",
        lambda: mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1).float()),
        mt.ConfigError,
        r"reference: expected torch.float64 .* got value as torch.float32",
    ),
    (
        "substeps-beyond-max_nfe",
        lambda: mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), substeps=300),
        mt.ConfigError,
        r"substeps: 300 RK4 steps need 1200 evaluations per step, more than max_nfe=1000",
    ),
    (
        "max_abs_state-inf",
        lambda: mt.OnlineController(
            paper_controller(), mt.paper_plant(), mt.Constant(0.1), max_abs_state=math.inf
        ),
        mt.ConfigError,
        r"max_abs_state: expected a finite number > 0, got inf",
    ),
    (
        "max_wall_s-0",
        lambda: mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), max_wall_s=0),
        mt.ConfigError,
        r"max_wall_s: expected a finite number > 0, got 0",
    ),
    (
        "reference-on-meta",
        lambda: mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1).to("meta")),
        mt.ConfigError,
        r"reference: expected torch.float64 on cpu \(the controller's K\), got value as torch.float64 "
        r"on meta",
    ),
    (
        "controller-on-meta",
        lambda: mt.OnlineController(paper_controller().to("meta"), mt.paper_plant(), mt.Constant(0.1)),
        mt.ConfigError,
        r"controller: expected a controller with values, got one on the meta device",
    ),
]


@pytest.mark.parametrize(
    ("build", "error", "match"), [r[1:] for r in BAD_BUILDS], ids=[r[0] for r in BAD_BUILDS]
)
def test_attack_bad_builds_are_refused_up_front(build, error, match):
    with pytest.raises(error, match=match):
        build()


def test_a_converted_controller_as_a_whole_still_works():
    """``.float()`` of the OnlineController converts plant and reference with it: no error."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1)).float()
    assert online.step(np.zeros(2), 0.0, 0.001).dtype == torch.float32


# ---------------------------------------------------------------------------------------------
# The stacked path (the default where the controller can be stacked) against today's path, the
# paper-order right-hand side under torchdiffeq: the same results to rounding.
STACKED_TOL = 1e-12


@pytest.mark.parametrize(
    ("batch", "controller", "kw"),
    [
        ((), "mann", dict(method="rk4")),
        ((), "mann", dict(method="rk4", substeps=3)),
        ((3,), "nn", dict(method="rk4", substeps=2)),
        ((40,), "mann", dict(method="rk4")),  # columns (plants innermost)
        ((2, 20), "mann_cw0", dict(method="rk4")),
        ((), "mann", dict(method="dopri5")),
        ((40,), "nn", dict(method="dopri5")),
    ],
    ids=["solo", "solo-3-substeps", "B3-nn", "B40-columns", "B2x20-cw0", "solo-dopri5", "B40-dopri5"],
)
def test_stacked_step_is_todays_step_to_rounding(batch, controller, kw):
    ref = mt.Sinusoid(0.1, 2.0, 0.3)
    ctrl = paper_controller(controller)
    today = mt.OnlineController(ctrl, mt.paper_plant(), ref, rhs="reference", **kw)
    fast = mt.OnlineController(ctrl, mt.paper_plant(), ref, **kw)
    assert fast.rhs == "stacked" and today.rhs == "reference"
    gen = torch.Generator().manual_seed(2)
    for k in range(6):
        x = 0.1 * torch.randn(*batch, 2, generator=gen)
        u_today, u_fast = today.step(x, 0.004 * k, 0.004), fast.step(x, 0.004 * k, 0.004)
        torch.testing.assert_close(u_fast, u_today, rtol=STACKED_TOL, atol=STACKED_TOL)
    torch.testing.assert_close(fast.theta, today.theta, rtol=STACKED_TOL, atol=STACKED_TOL)
    assert fast.theta.shape == today.theta.shape == (*batch, ctrl.layout.D - 2)


def test_stacked_state_follows_reset_load_and_the_batch():
    """``theta`` views the carried closed-loop state: a reset, a loaded state or a new batch rebuilds it."""
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    today = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), rhs="reference")
    x = torch.tensor([0.02, -0.01])
    for k in range(3):
        online.step(x, 0.002 * k, 0.002)
    saved = {k: v.clone() for k, v in online.state_dict().items()}
    today.load_state_dict(saved)
    online.step(x, 0.006, 0.002)
    online.load_state_dict(saved)  # back: the carried state must not be reused
    torch.testing.assert_close(online.step(x, 0.006, 0.002), today.step(x, 0.006, 0.002), rtol=0, atol=1e-13)
    online.reset()
    today.reset()
    xb = torch.zeros(50, 2) + x  # a batch of columns after the reset
    torch.testing.assert_close(online.step(xb, 0.0, 0.002), today.step(xb, 0.0, 0.002), rtol=0, atol=1e-12)


def test_rhs_and_compile_options_are_checked():
    args = (paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    with pytest.raises(mt.ConfigError, match=r"rhs: expected one of \('auto', 'reference', 'stacked'\)"):
        mt.OnlineController(*args, rhs="fast")
    with pytest.raises(mt.ConfigError, match=r"compile: needs rhs='stacked' and method='rk4'"):
        mt.OnlineController(*args, method="dopri5", compile=True)
    with pytest.raises(mt.ConfigError, match=r"compile: expected True or False, got 1"):
        mt.OnlineController(*args, compile=1)
    known = mt.BacksteppingMANN(2, seed=0, known_h={1: lambda t, x: x[..., 0] * 0})
    assert mt.OnlineController(known, mt.paper_plant(), mt.Constant(0.1)).rhs == "reference"
    with pytest.raises(
        mt.ConfigError, match=r"rhs: 'stacked' cannot evaluate this controller: a step has a known"
    ):
        mt.OnlineController(known, mt.paper_plant(), mt.Constant(0.1), rhs="stacked")


@pytest.mark.slow
@pytest.mark.parametrize("batch", [(), (64,)], ids=["solo", "B64"])
def test_compiled_step_is_todays_step_to_rounding(batch):
    """``compile=True`` (torch.compile of one interval; tens of seconds to build) against today's path."""
    ctrl = paper_controller()
    today = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1), rhs="reference", substeps=2)
    fast = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1), compile=True, substeps=2)
    gen = torch.Generator().manual_seed(3)
    for k in range(4):
        x = 0.1 * torch.randn(*batch, 2, generator=gen)
        torch.testing.assert_close(
            fast.step(x, 0.002 * k, 0.002), today.step(x, 0.002 * k, 0.002), rtol=1e-12, atol=1e-12
        )
    torch.testing.assert_close(fast.theta, today.theta, rtol=1e-12, atol=1e-12)
    with pytest.raises(mt.ConfigError, match=r"x: expected a finite measurement, got nan"):  # the same errors
        fast.step(torch.full((*batch, 2), math.nan), 0.008, 0.002)
    theta = fast.theta.clone()
    with pytest.raises(mt.SimulationError, match=r"above max_abs_state"):
        fast.step(torch.zeros(*batch, 2), 0.008, 1e6)
    torch.testing.assert_close(fast.theta, theta, rtol=0, atol=0)


@pytest.mark.slow
def test_compiled_chunks_are_the_whole_batch_step(monkeypatch):
    """A compiled batch above ``ONLINE_CHUNK`` plants is stepped chunk by chunk (the last chunk
    smaller): the same ``u`` and weights as the whole batch in one graph, bit for bit, and the same
    errors. A batch whose plants' constants differ is not cut."""
    import mann_torch.online as online_mod

    gen = torch.Generator().manual_seed(5)
    xs = [0.1 * torch.randn(10, 10, 2, generator=gen) for _ in range(3)]
    runs = []
    for chunk in (40, 10**9):
        monkeypatch.setattr(online_mod, "ONLINE_CHUNK", chunk)
        online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=True)
        us = [online.step(x, 0.002 * k, 0.002) for k, x in enumerate(xs)]
        chunks = online._steps.chunks
        runs.append((torch.stack(us), online.theta.clone(), chunks and [(a, b) for a, b, _ in chunks]))
    (u_cut, theta_cut, cut), (u_whole, theta_whole, whole) = runs
    assert cut == [(0, 40), (40, 80), (80, 100)] and whole is None
    assert u_cut.shape == (3, 10, 10)
    torch.testing.assert_close(u_cut, u_whole, rtol=0, atol=0)
    torch.testing.assert_close(theta_cut, theta_whole, rtol=0, atol=0)
    monkeypatch.setattr(online_mod, "ONLINE_CHUNK", 40)
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=True)
    online.step(xs[0], 0.0, 0.002)
    theta = online.theta.clone()
    with pytest.raises(mt.SimulationError, match=r"above max_abs_state"):
        online.step(torch.zeros(10, 10, 2), 0.002, 1e6)
    torch.testing.assert_close(online.theta, theta, rtol=0, atol=0)
    K = torch.linspace(5.0, 50.0, 100, dtype=torch.float64)
    per_plant = mt.BacksteppingMANN(2, seed=0, K=K, batch_shape=(100,))
    online = mt.OnlineController(per_plant, mt.paper_plant(), mt.Constant(0.1), compile=True)
    online.step(xs[0].reshape(100, 2), 0.0, 0.002)
    assert online._steps.chunks is None


def test_docs_speed_tables_are_the_committed_bench_output():
    """The speed tables in docs/online.md are the committed output of experiments/bench_online.py."""
    from helpers import ROOT

    out = (ROOT / "docs" / "bench" / "online-bench.txt").read_text().splitlines()
    doc = (ROOT / "docs" / "online.md").read_text().splitlines()
    rows = [line for line in out if line.startswith("|") and not line.startswith("|---")]
    assert len(rows) >= 12 and [row for row in rows if row not in doc] == []
    assert (ROOT / "docs" / "bench" / "online-bench.json").is_file()


def test_pickles_and_deep_copies_mid_run():
    import copy
    import pickle

    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1))
    x = torch.tensor([0.02, -0.01])
    for k in range(3):
        online.step(x, 0.002 * k, 0.002)
    for k, make in enumerate((lambda o: pickle.loads(pickle.dumps(o)), copy.deepcopy), start=3):
        twin = make(online)
        torch.testing.assert_close(twin.theta, online.theta, rtol=0, atol=0)
        torch.testing.assert_close(
            twin.step(x, 0.002 * k, 0.002), online.step(x, 0.002 * k, 0.002), rtol=0, atol=0
        )
        torch.testing.assert_close(twin.theta, online.theta, rtol=0, atol=0)


@pytest.mark.slow
def test_compiled_step_past_dynamos_recompile_limit_is_the_controllers_own():
    """At dynamo's recompile limit (here 1 graph) a second controller of the same batch shape but
    other constants steps uncompiled, not with the first controller's graph (whose constants are
    baked in, and which ``skip_guard_eval_unsafe`` alone cannot tell apart): its ``u`` and weights
    are the uncompiled step's, step after step."""
    import torch._dynamo

    with torch._dynamo.config.patch(recompile_limit=1):
        first = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=True)
        for k in range(3):
            first.step(torch.zeros(2), 0.002 * k, 0.002)
        other = paper_controller(C_w=40.0, C_v=40.0)
        fast = mt.OnlineController(other, mt.paper_plant(), mt.Constant(0.1), compile=True)
        eager = mt.OnlineController(other, mt.paper_plant(), mt.Constant(0.1), rhs="stacked")
        for k in range(4):
            x = torch.full((2,), 0.01 * (k + 1))
            torch.testing.assert_close(fast.step(x, 0.002 * k, 0.002), eager.step(x, 0.002 * k, 0.002))
        torch.testing.assert_close(fast.theta, eager.theta)
        assert fast._steps.rk4 is _interval  # it fell back


@pytest.mark.slow
def test_compiled_step_of_a_branching_reference_and_strided_measurements():
    """A reference that branches on a tensor's value (y_d doubled from t = 5 ms) cannot be one
    graph: the compiled controller warns and steps uncompiled, with the uncompiled step's ``u``
    after the switch too (a graph break's skipped guards would keep the first branch). A
    measurement passed as a strided view after the first step is taken as it is."""

    class Switching(mt.Constant):
        time_invariant = False

        def derivatives(self, t, order):
            out = super().derivatives(t, order)
            return out * 2.0 if bool((torch.as_tensor(t) >= 0.005).all()) else out

    ref = Switching(0.1)
    with pytest.warns(UserWarning, match=r"cannot be compiled as one graph"):
        fast = mt.OnlineController(paper_controller(), mt.paper_plant(), ref, compile=True)
        fast.step(torch.zeros(2), 0.0, 0.001)
    eager = mt.OnlineController(paper_controller(), mt.paper_plant(), ref, rhs="stacked")
    eager.step(torch.zeros(2), 0.0, 0.001)
    for k in range(1, 9):
        x = torch.full((2,), 0.001 * k)
        torch.testing.assert_close(fast.step(x, 0.001 * k, 0.001), eager.step(x, 0.001 * k, 0.001))
    # the same reference in a batch stepped chunk by chunk: each chunk steps uncompiled, its own
    # columns of u and the state written in place
    import mann_torch.online as online_mod

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(online_mod, "ONLINE_CHUNK", 40)
        with pytest.warns(UserWarning, match=r"cannot be compiled as one graph"):
            cut = mt.OnlineController(paper_controller(), mt.paper_plant(), ref, compile=True)
            cut.step(torch.zeros(100, 2), 0.0, 0.001)
    assert [(a, b) for a, b, _ in cut._steps.chunks] == [(0, 40), (40, 80), (80, 100)]
    whole = mt.OnlineController(paper_controller(), mt.paper_plant(), ref, rhs="stacked")
    whole.step(torch.zeros(100, 2), 0.0, 0.001)
    gen = torch.Generator().manual_seed(2)
    for k in range(1, 9):
        x = 0.01 * torch.randn(100, 2, generator=gen, dtype=torch.float64)
        torch.testing.assert_close(cut.step(x, 0.001 * k, 0.001), whole.step(x, 0.001 * k, 0.001))
    torch.testing.assert_close(cut.theta, whole.theta)
    # strided measurements into a compiled controller that is one graph
    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=True)
    plain = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), rhs="stacked")
    X = 0.01 * torch.arange(12.0, dtype=torch.float64).view(2, 6)
    for k in range(6):
        x = X[:, k]  # a column: stride 6
        torch.testing.assert_close(online.step(x, 0.001 * k, 0.001), plain.step(x, 0.001 * k, 0.001))


def test_compiled_steps_share_one_compiled_function():
    """Every compiled controller, batch shape and ``reset`` steps through one compiled function
    (a bound method per ``_StackedSteps`` kept each one, and its field, in ``compiled``'s table)."""
    from mann_torch.online import _StackedSteps
    from mann_torch.solve import dopri5 as d5

    online = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=True)
    first = _StackedSteps(online, torch.Size(()), True)
    entries = len(d5._COMPILED)
    others = [_StackedSteps(online, torch.Size(b), True) for b in ((), (3,), (64,))]
    assert len(d5._COMPILED) == entries
    assert all(s.rk4 is first.rk4 for s in others)


@pytest.mark.slow
@pytest.mark.parametrize("B, chunk", [(None, None), (40, 16)], ids=["solo", "chunked"])
def test_a_callers_force_eager_stance_steps_uncompiled_then_compiled_again(B, chunk, monkeypatch):
    """A step under the caller's ``torch.compiler.set_stance("force_eager")`` runs uncompiled, after
    compiled steps too (the step's own guard-skipping stance must not override the caller's), with
    the uncompiled step's results; the steps after it run the compiled graphs again."""
    import mann_torch.online as online_mod

    if chunk is not None:
        monkeypatch.setattr(online_mod, "ONLINE_CHUNK", chunk)
    shape = () if B is None else (B,)
    fast = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), compile=True)
    plain = mt.OnlineController(paper_controller(), mt.paper_plant(), mt.Constant(0.1), rhs="stacked")
    gen = torch.Generator().manual_seed(4)
    xs = [0.05 * torch.randn(*shape, 2, generator=gen, dtype=torch.float64) for _ in range(5)]
    for k in range(2):
        torch.testing.assert_close(fast.step(xs[k], 0.001 * k, 0.001), plain.step(xs[k], 0.001 * k, 0.001))
    assert chunk is None or fast._steps.chunks is not None
    calls = []  # the uncompiled functions' calls (the compiled ones are built from the originals)
    st = fast._steps
    for steps in [st] + [c for _, _, c in st.chunks or ()]:
        eager = steps.eager
        monkeypatch.setattr(steps, "eager", lambda *a, eager=eager: calls.append(1) or eager(*a))
    with torch.compiler.set_stance("force_eager"):
        u = fast.step(xs[2], 0.002, 0.001)
    assert calls  # the uncompiled step ran
    torch.testing.assert_close(u, plain.step(xs[2], 0.002, 0.001))
    calls.clear()
    for k in (3, 4):
        torch.testing.assert_close(fast.step(xs[k], 0.001 * k, 0.001), plain.step(xs[k], 0.001 * k, 0.001))
    assert not calls  # compiled again
    torch.testing.assert_close(fast.theta, plain.theta)

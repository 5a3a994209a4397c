"""Shape properties over random n, N, n_s and batch shapes; bad arguments give clear errors."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import mann_torch as mt
from mann_torch import ConfigError, ShapeError, SimulationError


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 3),
    N=st.integers(1, 5),
    n_s=st.integers(1, 3),
    batch=st.sampled_from([(), (2,), (2, 3)]),
    memory=st.sampled_from(["dynamic", "static", "off"]),
)
def test_shapes(n, N, n_s, batch, memory):
    plant = mt.paper_plant(n)
    ctrl = mt.BacksteppingMANN(
        n, N=N, n_s=n_s, memory=memory, batch_shape=batch, init="normal", init_scale=0.1
    )
    loop = mt.ClosedLoop(plant, ctrl, mt.Sinusoid(0.1, 1.0))
    y0 = loop.initial_state(torch.zeros(n))
    m = mt.input_sizes(n, [N] * n)
    D = n + sum(N + 1 + (mk + 1) * N for mk in m) + (n * N * n_s if memory == "dynamic" else 0)
    assert y0.shape == batch + (D,) == batch + (loop.state_size,)
    assert loop(torch.tensor(0.0), y0).shape == y0.shape
    tr = mt.simulate(
        loop, torch.zeros(n), (0.0, 0.02), method="euler", step_size=0.01, dt_out=0.01, record="full"
    )
    T = 3
    assert tr.x.shape == tr.e.shape == tr.K.shape == tr.h_hat.shape == tr.x_d.shape == (T,) + batch + (n,)
    assert tr.u.shape == (T,) + batch
    assert tr.state.shape == (T,) + batch + (D,)
    for k in range(n):
        assert tr.q[k].shape == (T,) + batch + (N,)
        assert tr.W_hat[k].shape == (T,) + batch + (N + 1,)
        assert tr.V_hat[k].shape == (T,) + batch + (m[k] + 1, N)
        if memory == "dynamic":
            assert tr.z[k].shape == (T,) + batch + (n_s,)
            assert tr.mu[k].shape == (T,) + batch + (N, n_s)
        else:
            assert tr.z[k] is None and tr.mu[k] is None
        assert (tr.M_r[k] is None) == (memory == "off")


@settings(max_examples=15, deadline=None)
@given(
    m=st.integers(1, 6), N=st.integers(1, 6), n_s=st.integers(1, 4), batch=st.sampled_from([(), (3,), (2, 2)])
)
def test_layer_shapes(m, N, n_s, batch):
    layer = mt.MemoryAugmentedLayer(m, N, n_s, batch_shape=batch)
    x = torch.randn(*batch, m)
    out = layer(x)
    assert out.q.shape == out.M_r.shape == batch + (N,)
    assert out.z.shape == batch + (n_s,) and out.h_hat.shape == batch
    W_dot, V_dot, mu_dot = layer.derivatives(x, torch.randn(batch))
    assert (
        W_dot.shape == batch + (N + 1,)
        and V_dot.shape == batch + (m + 1, N)
        and mu_dot.shape == batch + (N, n_s)
    )


def test_paper_input_sizes():
    assert mt.input_sizes(2, [6, 6]) == [3, 36]
    ctrl = mt.BacksteppingMANN(2)
    assert ctrl.steps[1].V_hat.shape == (37, 6)


def test_seeded_initial_weights_are_reproducible():
    a, b = mt.BacksteppingMANN(2, seed=3), mt.BacksteppingMANN(2, seed=3)
    c = mt.BacksteppingMANN(2, seed=4)
    assert torch.equal(a.steps[1].V_hat, b.steps[1].V_hat)
    assert not torch.equal(a.steps[1].V_hat, c.steps[1].V_hat)
    assert (a.steps[0].V_hat >= 0).all() and (a.steps[0].V_hat < 1).all()  # uniform [0, 1)
    assert torch.count_nonzero(a.steps[0].mu) == 0
    z = mt.BacksteppingMANN(2, init="zeros")
    assert torch.count_nonzero(z.steps[0].W_hat) == 0


def test_state_dict_round_trip():
    a = mt.BacksteppingMANN(2, seed=1)
    b = mt.BacksteppingMANN(2, seed=2)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.steps[1].V_hat, b.steps[1].V_hat)


# ---- bad arguments -------------------------------------------------------------------


def test_layer_shape_errors_name_argument_and_shapes():
    layer = mt.MemoryAugmentedLayer(3, 6)
    with pytest.raises(ShapeError, match=r"x_tilde: expected shape \(\*batch, 3\), got \(2, 4\)"):
        layer(torch.zeros(2, 4))
    with pytest.raises(ShapeError, match=r"W_hat: expected shape \(\*batch, 7\), got \(6,\)"):
        layer(torch.zeros(3), W_hat=torch.zeros(6))


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(N=0), "N"),
        (dict(N=2.5), "N"),
        (dict(n_s=0), "n_s"),
        (dict(memory="sometimes"), "memory"),
        (dict(K=-1.0), "K"),
        (dict(C_w=0.0), "C_w"),
        (dict(kappa=-0.1), "kappa"),
        (dict(c_w=float("nan")), "c_w"),
        (dict(init="gaussian"), "init"),
        (dict(known_h={3: lambda t, x: x[..., 0]}), "known_h"),
        (dict(weights={"W_hat_9": torch.zeros(7)}), "weights"),
    ],
)
def test_controller_bad_arguments(kwargs, key):
    with pytest.raises(ConfigError, match=key) as info:
        mt.BacksteppingMANN(2, **kwargs)
    assert info.value.key.startswith(key)


def test_controller_wrong_weight_shape():
    w = {"W_hat_1": torch.zeros(7), "V_hat_1": torch.zeros(5, 6)}
    with pytest.raises(ShapeError, match=r"V_hat.*\(\*batch, 4, 6\), got \(5, 6\)"):
        mt.BacksteppingMANN(2, weights=w)


def test_plant_validation():
    x1 = lambda x: x[..., 0]  # noqa: E731
    one = lambda x: 1 + 0 * x[..., 0]  # noqa: E731
    with pytest.raises(ConfigError, match="same length"):
        mt.StrictFeedbackPlant([x1], [one, one], [one, one])
    with pytest.raises(ConfigError, match=r"f\[0\] depends on x\[\.\.\., 1:\]"):
        mt.StrictFeedbackPlant([lambda x: x[..., 1], x1], [one, one], [one, one])
    with pytest.raises(ConfigError, match="g_bar"):
        mt.StrictFeedbackPlant([x1], [lambda x: 2 + 0 * x[..., 0]], [one])
    with pytest.raises(ShapeError, match=r"g\[0\]: expected output shape"):
        mt.StrictFeedbackPlant([x1], [lambda x: 1 + 0 * x], [one])
    with pytest.raises(ConfigError, match=r"f\[0\]: expected a callable"):
        mt.StrictFeedbackPlant([3.0], [one], [one])


def test_simulate_bad_arguments():
    loop = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2), mt.Constant(0.1))
    with pytest.raises(ConfigError, match="unknown keyword argument.*tol"):
        mt.simulate(loop, torch.zeros(2), tol=1e-3)
    with pytest.raises(ConfigError, match="method"):
        mt.simulate(loop, torch.zeros(2), method="rk45")
    with pytest.raises(ConfigError, match="step_size"):
        mt.simulate(loop, torch.zeros(2), method="rk4")
    with pytest.raises(ConfigError, match="t_span"):
        mt.simulate(loop, torch.zeros(2), (1.0, 0.0))
    with pytest.raises(ConfigError, match="record"):
        mt.simulate(loop, torch.zeros(2), record="everything")
    with pytest.raises(ShapeError, match=r"x0: expected shape \(\*batch, 2\), got \(3,\)"):
        mt.simulate(loop, torch.zeros(3))


def test_closed_loop_order_mismatch():
    with pytest.raises(ConfigError, match="order n = 2"):
        mt.ClosedLoop(mt.paper_plant(2), mt.BacksteppingMANN(3), mt.Constant(0.1))


def test_incompatible_batch_shapes():
    ctrl = mt.BacksteppingMANN(2, batch_shape=(3,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(torch.tensor([0.1, 0.2])))
    with pytest.raises(ShapeError, match="batch shapes do not broadcast"):
        loop.initial_state(torch.zeros(2))


def test_divergence_raises_with_partial_trajectory():
    """f_1 = x^3 jumps by 1e6 at t = 0.3: the state blows up; what was solved before is kept."""
    plant = mt.StrictFeedbackPlant(
        [lambda x: x[..., 0] ** 3 + 1.0], [lambda x: 1 + 0 * x[..., 0]], [lambda x: 1 + 0 * x[..., 0]]
    )
    ctrl = mt.BacksteppingMANN(1, K=1.0, memory="off")
    changes = mt.ChangeSchedule([mt.Change(0.3, "scale", 1e6)])
    loop = mt.ClosedLoop(plant, ctrl, mt.Constant(0.1), changes)
    with pytest.raises(SimulationError) as info:
        mt.simulate(loop, torch.tensor([0.5]), (0.0, 2.0), max_abs_state=1e6)
    err = info.value
    traj = err.trajectory
    assert traj is not None and not traj.complete
    assert float(traj.t[-1]) >= 0.3 - 1e-12  # everything up to the change is kept
    if err.t_bad is not None:
        assert err.t_bad > float(traj.t[-1])
        assert err.component == "x[0]"
    else:
        assert err.t_interval[0] >= 0.3 - 1e-12
    assert torch.isfinite(traj.x).all()


def test_nonfinite_state_names_time_and_component():
    """A plant that returns NaN after t = 0.5 (via a change to +inf*0) is caught at the first bad output time."""
    plant = mt.paper_plant(1)
    ctrl = mt.BacksteppingMANN(1, memory="off")
    changes = mt.ChangeSchedule([mt.Change(0.5, "shift", 1e12)])
    loop = mt.ClosedLoop(plant, ctrl, mt.Constant(0.1), changes)
    with pytest.raises(SimulationError, match=r"x\[0\]|solver failed") as info:
        mt.simulate(loop, torch.zeros(1), (0.0, 1.0), method="rk4", step_size=0.01, max_abs_state=1e3)
    assert info.value.t_bad is not None and 0.5 < info.value.t_bad <= 1.0
    assert info.value.component == "x[0]"
    assert float(info.value.trajectory.t[-1]) < info.value.t_bad


@pytest.mark.parametrize("solver", ["torchdiffeq", "fast"])
def test_evaluation_budget_stops_a_crawling_solve(solver):
    """max_nfe turns a solve that would crawl on into a SimulationError that keeps what was solved."""
    loop = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2), mt.Constant(0.1))
    with pytest.raises(SimulationError, match="max_nfe") as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 5.0), max_nfe=400, solver=solver, max_segment=0.1)
    traj = info.value.trajectory
    assert traj is not None and not traj.complete and float(traj.t[-1]) > 0
    assert info.value.t_interval[0] == float(traj.t[-1])  # the failure is placed after the last row kept
    assert 400 - 6 <= traj.nfe <= 400  # every evaluation counted, the budget never exceeded
    # many short segments (each starts with its own f0): the budget still holds
    with pytest.raises(SimulationError, match="max_nfe") as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 1.0), max_nfe=150, solver=solver, max_segment=0.01)
    assert 150 - 6 <= info.value.trajectory.nfe <= 150
    with pytest.raises(ConfigError, match="max_nfe"):
        mt.simulate(loop, torch.zeros(2), (0.0, 1.0), max_nfe=0)

"""BacksteppingMANN and MemoryAugmentedLayer: shapes over random n, N, n_s and batch shapes, the
state layout they share, and clear errors for bad arguments."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import mann_torch as mt
from mann_torch import ConfigError, ShapeError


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


@pytest.mark.parametrize("init", ["uniform", "normal"])
def test_a_seed_draws_the_same_weights_in_every_dtype(init):
    """The draw is made in float64 and cast: a float32 controller of a seed starts from the float64
    one's weights rounded (they differed by up to 0.79 when the draw was made in float32)."""
    f64 = mt.BacksteppingMANN(2, seed=0, init=init, mu_init=init)
    f32 = mt.BacksteppingMANN(2, seed=0, init=init, mu_init=init, dtype=torch.float32)
    for name, w in f64.weights_dict().items():
        assert f32.weights_dict()[name].dtype == torch.float32
        assert torch.equal(f32.weights_dict()[name], w.float()), name


def test_gains_that_do_not_broadcast_together_are_refused_naming_their_shapes():
    with pytest.raises(mt.ShapeError, match=r"broadcast together, got K \(3,\), C_w of step 1 \(4,\)"):
        mt.BacksteppingMANN(2, K=torch.full((3,), 20.0), C_w=torch.full((4,), 10.0))
    ctrl = mt.BacksteppingMANN(2, batch_shape=(2,))
    ctrl.K = torch.full((3,), 20.0)  # a later change is named when the batch is asked for
    with pytest.raises(mt.ShapeError, match=r"got K \(3,\), W_hat of step 1 \(2,\)"):
        ctrl.batch_shape()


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


# ---- the state layout ----------------------------------------------------------------
@pytest.mark.parametrize("memory, n_s", [("dynamic", 2), ("static", 1), ("off", 1)])
def test_state_layout_tiles_the_state_and_names_every_entry(memory, n_s):
    """The layout's blocks tile [0, D) in the documented order, its views are the controller's
    weights, and component_name inverts the index maps."""
    n, N = 3, 4
    ctrl = mt.BacksteppingMANN(n, N=N, n_s=n_s, memory=memory, batch_shape=(2,), init="normal")
    loop = mt.ClosedLoop(mt.paper_plant(n), ctrl, mt.Constant(0.1))
    lay = loop.layout
    assert lay is ctrl.layout and loop.state_size == lay.D
    y = loop.initial_state(torch.zeros(n))
    covered = [lay.x] + [r for st in lay.steps for r in (st.W_hat, st.V_hat)] + [lay.mu]
    assert [s.start for s in covered[1:]] == [s.stop for s in covered[:-1]] and covered[-1].stop == lay.D
    for k, step in enumerate(lay.steps, start=1):
        assert step.k == k and step.m == ctrl.m[k - 1] and step.N == N
        assert torch.equal(lay.W_hat(y, k), ctrl.steps[k - 1].W_hat)
        assert torch.equal(lay.V_hat(y, k), ctrl.steps[k - 1].V_hat)
        assert step.Z_before == slice(n, lay.steps[0].W_hat.start if k == 1 else lay.steps[k - 1].W_hat.start)
        assert lay.component_name(step.V_hat_index(2, 3)) == f"V_hat_{k}[2, 3]"
        assert lay.component_name(step.W_hat.start + N) == f"W_hat_{k}[{N}]"
        if memory == "dynamic":
            assert torch.equal(lay.mu_of(y, k), ctrl.steps[k - 1].mu)
            assert lay.component_name(step.mu_index(N - 1, n_s - 1)) == f"mu_{k}[{N - 1}, {n_s - 1}]"
        else:
            assert step.mu is None and lay.mu_of(y, k) is None
    names = [lay.component_name(i) for i in range(lay.D)]
    assert len(set(names)) == lay.D and names[:n] == [f"x[{i}]" for i in range(n)]
    assert lay.component_name(lay.D) == f"state[{lay.D}]"
    x, Z, mu = loop.split(y)
    assert x.shape[-1] == n and Z.shape[-1] == ctrl.n_Z and mu.shape[-1] == ctrl.n_mu


def test_load_state_sets_the_buffers_from_a_state():
    loop = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, seed=1), mt.Constant(0.1))
    y = loop.initial_state(torch.zeros(2))
    y2 = y + 1.0
    loop.load_state(y2)
    assert torch.equal(loop.initial_state(torch.zeros(2))[2:], y2[2:])
    with pytest.raises(ShapeError, match="state"):
        loop.load_state(torch.zeros(5))


def test_a_known_h_of_the_wrong_shape_is_named():
    ctrl = mt.BacksteppingMANN(2, known_h={1: lambda t, x: x})  # (*b, m) instead of (*b,)
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1))
    with pytest.raises(
        mt.ShapeError, match=r"known_h\[1\]: expected h\(t, x_tilde\) of shape \(\) .* got \(3,\)"
    ):
        mt.simulate(loop, torch.zeros(2), (0.0, 0.1))

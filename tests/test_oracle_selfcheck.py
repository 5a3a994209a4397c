"""Self-checks of the NumPy/SciPy oracle (mann_torch.oracle.scipy_loop) on its own."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import expit

from mann_torch.oracle.scipy_loop import (
    Change,
    PaperClosedLoop,
    apply_change,
    covers,
    load_weights,
    scenario_changes,
    settling_times,
    simulate_scipy,
    uniform_weights,
    weight_shapes,
)


def _zero_weights(N=6, n_s=1):
    return {k: np.zeros(v) for k, v in weight_shapes(N, n_s).items()}


def _random_state(loop, seed=1):
    """A generic state: random weights, memory and a plant state away from y_d."""
    rng = np.random.default_rng(seed)
    y = loop.initial_state()
    y = y + 0.3 * rng.standard_normal(y.shape)
    y[:2] = [0.13, -0.05]
    return y


# ------------------------------------------------------------------------- layout
def test_layout_sizes_and_initial_state():
    w = uniform_weights(0)
    mann = PaperClosedLoop(w, memory="dynamic")
    nn = PaperClosedLoop(w, memory="off")
    assert mann.m == (3, 36)
    # 2 + (7 + 4*6) + (7 + 37*6) + 2 * 6
    assert mann.state_size == 2 + 31 + 229 + 12 == 274
    assert nn.state_size == 262
    shapes = weight_shapes(6, 1)
    assert shapes["V_hat_2"] == (37, 6) and shapes["mu_1"] == (6, 1)

    y0 = mann.initial_state()
    p = mann.unpack(y0)
    assert list(p) == ["x", "W_hat_1", "V_hat_1", "W_hat_2", "V_hat_2", "mu_1", "mu_2"]
    np.testing.assert_array_equal(y0[:2], 0.0)
    for name in ("W_hat_1", "V_hat_1", "W_hat_2", "V_hat_2", "mu_1", "mu_2"):
        np.testing.assert_array_equal(p[name], w[name])
    # order of the flat vector: x, W1, V1 row-major, W2, V2 row-major, mu1, mu2
    flat = np.concatenate(
        [np.zeros(2)] + [w[k].ravel() for k in ("W_hat_1", "V_hat_1", "W_hat_2", "V_hat_2", "mu_1", "mu_2")]
    )
    np.testing.assert_array_equal(y0, flat)
    assert "mu_1" not in nn.unpack(nn.initial_state())
    # N and n_s other than the paper's
    other = PaperClosedLoop(uniform_weights(3, N=4, n_s=3), N=4, n_s=3)
    assert other.m == (3, 2 + 3 + 5 + 16)
    assert other.state_size == 2 + (5 + 16) + (5 + 27 * 4) + 2 * 12


def test_load_weights_npz_roundtrip_and_optional_memory(tmp_path):
    w = uniform_weights(7)
    del w["mu_1"], w["mu_2"]
    path = tmp_path / "w.npz"
    np.savez(path, **w)
    got = load_weights(path)
    for k, v in w.items():
        np.testing.assert_array_equal(got[k], v)
    np.testing.assert_array_equal(got["mu_1"], np.zeros((6, 1)))
    # returned arrays are copies
    got2 = load_weights(w)
    got2["W_hat_1"][0] = 99.0
    assert w["W_hat_1"][0] != 99.0


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda w: w.pop("V_hat_2"), r"missing weight array 'V_hat_2'"),
        (
            lambda w: w.__setitem__("V_hat_2", np.zeros((36, 6))),
            r"'V_hat_2' has shape \(36, 6\), expected \(37, 6\)",
        ),
        (lambda w: w.__setitem__("mu_1", np.zeros((1, 6))), r"'mu_1' has shape \(1, 6\), expected \(6, 1\)"),
        (lambda w: w.__setitem__("W1", np.zeros(7)), r"unknown weight array name"),
        (lambda w: w["W_hat_1"].__setitem__(0, np.nan), r"'W_hat_1' contains non-finite"),
    ],
)
def test_load_weights_errors(mutate, match):
    w = uniform_weights(0)
    mutate(w)
    with pytest.raises(ValueError, match=match):
        load_weights(w)


def test_bad_arguments():
    w = uniform_weights(0)
    with pytest.raises(ValueError, match="memory"):
        PaperClosedLoop(w, memory="static")
    with pytest.raises(ValueError, match="N must be a positive integer"):
        PaperClosedLoop(w, N=0)
    with pytest.raises(ValueError, match="K must be"):
        PaperClosedLoop(w, K=float("nan"))
    with pytest.raises(ValueError, match="C_w must be >= 0"):
        PaperClosedLoop(w, C_w=-1.0)
    with pytest.raises(ValueError, match=r"'W_hat_1' has shape \(7,\), expected \(6,\)"):
        PaperClosedLoop(w, N=5)  # weights drawn for N = 6
    loop = PaperClosedLoop(w)
    with pytest.raises(ValueError, match="y must have shape"):
        loop.rhs(0.0, np.zeros(10), np.ones(2), np.zeros(2))
    with pytest.raises(ValueError, match="Y must have shape"):
        loop.outputs(0.0, np.zeros(loop.state_size))
    with pytest.raises(ValueError, match="scenario"):
        scenario_changes(4)
    with pytest.raises(ValueError, match="scenario"):
        simulate_scipy(loop, scenario=5, t_end=1.0)
    with pytest.raises(ValueError, match="t_eval"):
        simulate_scipy(loop, scenario=0, t_end=1.0, t_eval=[0.0, 2.0])
    with pytest.raises(ValueError, match="t_eval"):
        simulate_scipy(loop, scenario=0, t_end=1.0, t_eval=[0.0, 0.5, 0.4])
    with pytest.raises(ValueError, match="kind"):
        apply_change(np.ones(2), np.zeros(2), Change(1.0, "pow", 2.0, (0,)))
    with pytest.raises(ValueError, match="components"):
        apply_change(np.ones(2), np.zeros(2), Change(1.0, "mul", 2.0, (2,)))


# ---------------------------------------------------------------------- scenarios
def _cumulative(k):
    sc = scenario_changes(k)
    s, b = sc.s0, sc.b0
    out = [(s, b)]
    for c in sc.changes:
        s, b = apply_change(s, b, c)
        out.append((s, b))
    return sc, out


def test_scenarios_are_cumulative():
    sc, maps = _cumulative(1)
    assert [c.t for c in sc.changes] == [5.0, 10.0, 20.0]
    np.testing.assert_allclose([m[0][0] for m in maps], [1, 20, 40, 1])
    np.testing.assert_allclose([m[0][1] for m in maps], [1, 20, 40, 1])
    np.testing.assert_array_equal(maps[-1][1], 0.0)

    sc, maps = _cumulative(2)
    np.testing.assert_allclose([m[1][0] for m in maps], [0.001, 0.05, 0.1, 0.001], atol=1e-15)
    np.testing.assert_allclose([m[1][1] for m in maps], [0.001, 0.05, 0.1, 0.001], atol=1e-15)
    np.testing.assert_array_equal([m[0] for m in maps], np.ones((4, 2)))

    sc, maps = _cumulative(3)
    np.testing.assert_allclose([m[0][0] for m in maps], [1, 200, 400, 1])
    np.testing.assert_array_equal([m[0][1] for m in maps], [1, 1, 1, 1])
    # a multiplicative change also scales an existing offset
    s, b = apply_change([1.0, 1.0], [0.5, 0.5], Change(1.0, "mul", 3.0, (1,)))
    np.testing.assert_array_equal(s, [1.0, 3.0])
    np.testing.assert_array_equal(b, [0.5, 1.5])


# --------------------------------------------------------------- right-hand side
@pytest.mark.parametrize("memory", ["off", "dynamic"])
def test_rhs_is_pure(memory):
    loop = PaperClosedLoop(uniform_weights(2, n_s=2), memory=memory, n_s=2, kappa=0.3, k_z=0.7)
    y = _random_state(loop)
    s, b = np.array([20.0, 20.0]), np.array([0.01, -0.02])
    y_c, s_c, b_c = y.copy(), s.copy(), b.copy()
    r1 = loop.rhs(1.0, y, s, b)
    r2 = loop.rhs(1.0, y, s, b)
    assert r1 is not r2
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(y, y_c)
    np.testing.assert_array_equal(s, s_c)
    np.testing.assert_array_equal(b, b_c)
    assert r1.shape == (loop.state_size,) and np.all(np.isfinite(r1))
    # the controller does not depend on t
    np.testing.assert_array_equal(loop.rhs(7.0, y, s, b), r1)


@pytest.mark.parametrize("memory, n_s", [("off", 1), ("dynamic", 1), ("dynamic", 3)])
def test_rhs_and_outputs_match_matrix_form_of_the_paper(memory, n_s):
    """Recompute every law in the paper's matrix form (sigma_hat_prime as an (N+1, N) matrix,
    Frobenius norms, theta-integral by quadrature) and compare with rhs and outputs."""
    N, K, C_w, C_v, kappa, k_z, c_w, y_d = 6, 20.0, 10.0, 7.0, 0.3, 0.9, 0.75, 0.1
    loop = PaperClosedLoop(
        uniform_weights(5, n_s=n_s),
        memory=memory,
        n_s=n_s,
        K=K,
        C_w=C_w,
        C_v=C_v,
        kappa=kappa,
        k_z=k_z,
        c_w=c_w,
        y_d=y_d,
    )
    y = _random_state(loop, seed=4)
    p = loop.unpack(y)
    x1, x2 = p["x"]
    s_aff, b_aff = np.array([2.0, 0.5]), np.array([0.01, 0.03])
    gbar = lambda v: 1.0 + 0.1 * v**2  # noqa: E731

    def layer(x_tilde, W, V, mu, e, x_d):
        x_e = np.append(x_tilde, 1.0)
        sig = expit(V.T @ x_e)
        sigma_hat = np.append(sig, 1.0)
        sigma_prime = np.vstack([np.diag(sig * (1 - sig)), np.zeros((1, N))])  # (N+1, N)
        if mu is None:
            M_r, z, mu_norm = np.zeros(N), None, 0.0
        else:
            logits = mu.T @ sig
            z = np.exp(logits) / np.exp(logits).sum()
            M_r, mu_norm = mu @ z, np.linalg.norm(mu)
        h = W @ (sigma_hat + np.append(M_r, 0.0))
        integral = quad(lambda th: th * gbar(th * e + x_d), 0.0, 1.0, epsabs=1e-14)[0]
        gain = (
            K * (1 + integral)
            + K
            * (
                np.linalg.norm(np.outer(x_e, W @ sigma_prime)) ** 2
                + np.linalg.norm(sigma_prime @ V.T @ x_e) ** 2
            )
            + k_z * np.linalg.norm(W) * mu_norm
        )
        W_dot = C_w * ((sigma_hat - sigma_prime @ V.T @ x_e) * e - kappa * W)
        V_dot = C_v * (np.outer(x_e, W @ sigma_prime) * e - kappa * V)
        mu_dot = (
            None
            if mu is None
            else np.stack([z[j] * (-mu[:, j] + c_w * sig + W[:N] * e) for j in range(mu.shape[1])], axis=1)
        )
        return h, gain, W_dot, V_dot, mu_dot, sig, M_r

    mem = memory == "dynamic"
    e1 = x1 - y_d
    # gain depends on e only through the theta-integral: solve K_1 first with e known
    h1, K1, W1d, V1d, mu1d, q1, Mr1 = layer(
        [x1, y_d, 0.0], p["W_hat_1"], p["V_hat_1"], p["mu_1"] if mem else None, e1, y_d
    )
    x2d = (-K1 * e1 - h1) / gbar(x1)
    e2 = x2 - x2d
    Z1 = np.concatenate([p["W_hat_1"], p["V_hat_1"].ravel()])
    h2, K2, W2d, V2d, mu2d, _, _ = layer(
        np.concatenate([[x1, x2, y_d, 0.0, 0.0], Z1]),
        p["W_hat_2"],
        p["V_hat_2"],
        p["mu_2"] if mem else None,
        e2,
        x2d,
    )
    u = (-K2 * e2 - gbar(x1) * e1 - h2) / gbar(x2)
    f = lambda v: 0.1 * (-0.5 * v + v**2)  # noqa: E731
    xdot = [s_aff[0] * f(x1) + b_aff[0] + gbar(x1) * x2, s_aff[1] * f(x2) + b_aff[1] + gbar(x2) * u]

    ydot = loop.rhs(0.0, y, s_aff, b_aff)
    d = loop.unpack(ydot)
    tol = dict(rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(d["x"], xdot, **tol)
    np.testing.assert_allclose(d["W_hat_1"], W1d, **tol)
    np.testing.assert_allclose(d["V_hat_1"], V1d, **tol)
    np.testing.assert_allclose(d["W_hat_2"], W2d, **tol)
    np.testing.assert_allclose(d["V_hat_2"], V2d, **tol)
    if mem:
        np.testing.assert_allclose(d["mu_1"], mu1d, **tol)
        np.testing.assert_allclose(d["mu_2"], mu2d, **tol)

    o = loop.outputs(np.array([0.0, 1.0]), np.stack([y, y]))
    for row in range(2):
        np.testing.assert_allclose(o.e[row], [e1, e2], **tol)
        np.testing.assert_allclose(o.u[row], u, **tol)
        np.testing.assert_allclose(o.K[row], [K1, K2], **tol)
        np.testing.assert_allclose(o.h_hat[row], [h1, h2], **tol)
        np.testing.assert_allclose(o.q_1[row], q1, **tol)
        np.testing.assert_allclose(o.M_r_1[row], Mr1, **tol)


def test_outputs_consistent_with_rhs_along_a_trajectory():
    loop = PaperClosedLoop(uniform_weights(0), memory="dynamic")
    res = simulate_scipy(loop, scenario=1, t_end=6.0, t_eval=np.linspace(0, 6, 61))
    s, b = np.array([20.0, 20.0]), np.zeros(2)
    for k in (0, 30, 55):  # 55: t = 5.5, after the change
        sk, bk = (np.ones(2), np.zeros(2)) if res.t[k] < 5 else (s, b)
        ydot = loop.rhs(res.t[k], res.y[k], sk, bk)
        d = loop.unpack(ydot)
        # the output-bias law is W_dot[N] = C_w e
        np.testing.assert_allclose(
            [d["W_hat_1"][-1], d["W_hat_2"][-1]], 10.0 * res.e[k], rtol=1e-10, atol=1e-12
        )
        x2 = res.x[k, 1]
        g2 = 1 + 0.1 * x2**2
        u_from_rhs = (d["x"][1] - sk[1] * 0.1 * (-0.5 * x2 + x2**2) - bk[1]) / g2
        np.testing.assert_allclose(u_from_rhs, res.u[k], rtol=1e-9, atol=1e-12)


# -------------------------------------------------------------- closed-loop sanity
def test_zero_weights_memory_off_is_high_gain_law():
    """All weights 0, no adaptation (C_w = C_v = 0), memory off: h_hat = 0 and
    K_k = K(1 + I_k); the loop is a pure high-gain backstepping law."""
    loop = PaperClosedLoop(_zero_weights(), memory="off", C_w=0.0, C_v=0.0)
    y_eq = loop.initial_state()
    y_eq[0] = 0.1
    # with f = 0 the tracking equilibrium is exact: rhs = 0
    np.testing.assert_array_equal(loop.rhs(0.0, y_eq, np.zeros(2), np.zeros(2)), 0.0)
    o = loop.outputs(0.0, y_eq[None])
    np.testing.assert_array_equal(o.h_hat, 0.0)
    np.testing.assert_allclose(o.K[0], 20.0 * (1 + 0.5 + 0.1 * np.array([0.1**2 / 2, 0.0])))

    # f = 0: e_1 -> 0 from x(0) = 0
    res = simulate_scipy(loop, scenario=([], np.zeros(2), np.zeros(2)), t_end=4.0)
    assert abs(res.e[-1, 0]) < 1e-9 and abs(res.e[-1, 1]) < 1e-9
    np.testing.assert_array_equal(res.y[:, 2:], 0.0)  # weights never move
    # the paper's f, uncompensated: e_1 converges to a small steady error O(|f|/K)
    res = simulate_scipy(loop, scenario=0, t_end=4.0)
    e1 = res.e[:, 0]
    assert abs(e1[-1]) < 1e-3
    assert np.ptp(e1[res.t >= 3.0]) < 1e-9  # settled


def test_simulate_short_mann_run_crosses_a_change():
    loop = PaperClosedLoop(uniform_weights(0), memory="dynamic")
    res = simulate_scipy(loop, scenario=1, t_end=7.0)
    T, D = res.t.size, loop.state_size
    assert T == 701 and res.y.shape == (T, D) and res.x.shape == (T, 2)
    assert res.e.shape == (T, 2) and res.u.shape == (T,) and res.K.shape == (T, 2)
    assert res.h_hat.shape == (T, 2) and res.q_1.shape == (T, 6) and res.M_r_1.shape == (T, 6)
    assert res.change_times == [5.0]
    assert 5.0 in res.t and np.all(np.diff(res.t) > 0)
    assert res.nfev > 0 and res.solve_s > 0
    np.testing.assert_array_equal(res.y[0], loop.initial_state())
    # the change at t = 5 disturbs e_1 and the controller pulls it back
    e1 = np.abs(res.e[:, 0])
    before = e1[(res.t > 4.5) & (res.t <= 5.0)].max()
    after = e1[(res.t > 5.0) & (res.t < 6.0)].max()
    assert before < 1e-3 and after > 5 * before
    assert e1[-1] < after / 5


# ----------------------------------------------------------------------- settling
def test_settling_times_synthetic():
    t = np.linspace(0.0, 30.0, 3001)
    e = np.zeros_like(t)
    # window 1 (from t = 5): linear decay from 0.01 to 0 over [5, 6]: crosses 1e-4 at 5.99
    m = (t >= 5) & (t <= 6)
    e[m] = 0.01 * (6 - t[m])
    # window 2 (from t = 10, up to but excluding t = 20): never outside;
    # window 3 (from t = 20, t_end included): still outside at t_end
    e[t >= 20] = -0.01 * np.exp(-(t[t >= 20] - 20) / 10)
    st = settling_times(t, e, [5.0, 10.0, 20.0])
    assert st[0] == pytest.approx(0.99, abs=1e-9)
    assert st[1] == 0.0
    assert st[2] is None
    # sign-changing oscillation: the last exit counts; interpolation on e, negative side
    e2 = np.zeros_like(t)
    m = (t >= 10) & (t <= 12)
    e2[m] = -2e-4 * np.cos(np.pi * (t[m] - 10)) * (12 - t[m]) / 2
    st2 = settling_times(t, e2, [10.0, 20.0])
    tt = np.linspace(10, 12, 200001)
    ref = tt[np.abs(-2e-4 * np.cos(np.pi * (tt - 10)) * (12 - tt) / 2) > 1e-4][-1] - 10
    assert st2[0] == pytest.approx(ref, abs=2e-3)
    assert st2[1] == 0.0
    with pytest.raises(ValueError):
        settling_times(t, e, [31.0])
    with pytest.raises(ValueError):
        settling_times(t, e[:-1], [5.0])
    with pytest.raises(ValueError):
        settling_times(t, e, [5.0], band=0.0)


@pytest.mark.parametrize(
    "plant, params, reference, memory, says",
    [
        ("paper", {}, "constant", "dynamic", None),
        ("paper", {"n": 2, "a": 0.1, "b": 0.1}, "constant", "off", None),
        ("paper", {"a": 0.2}, "constant", "dynamic", "2nd-order plant (a = b = 0.1) only"),
        ("paper", {"n": 3}, "constant", "dynamic", "2nd-order plant"),
        (None, {}, "constant", "dynamic", "2nd-order plant"),
        ("paper", {}, "sinusoid", "dynamic", "a constant reference only"),
        ("paper", {}, "constant", "static", "no 'static' memory"),
    ],
)
def test_the_oracle_says_what_it_covers(plant, params, reference, memory, says):
    """The runner asks the oracle (a study's cross-check) instead of knowing the oracle's plant."""
    why = covers(plant, params, reference=reference, memory=memory)
    assert why is None if says is None else says in why


@pytest.mark.parametrize("memory", ["dynamic", "static", "off"])
def test_the_memory_modes_it_covers_are_those_it_solves(memory):
    weights = uniform_weights(0)
    if covers("paper", {}, reference="constant", memory=memory) is None:
        PaperClosedLoop(weights, memory=memory)
    else:
        with pytest.raises(ValueError, match="memory"):
            PaperClosedLoop(weights, memory=memory)

"""Recovery and effort metrics (mann_torch.outputs.metrics) on signals with known answers."""

import math

import numpy as np
import pytest

from mann_torch.outputs.metrics import (
    IntegralCriteria,
    change_metrics,
    drift,
    effort,
    hidden_share,
    holding_input,
    integral_criteria,
    reduction,
    run_metrics,
    settling_time,
    slope,
    startup_metrics,
    step_info,
    transient_effort,
    w_path_gain,
)

BAND = 1e-4


def test_settling_time_is_the_last_exit_interpolated_on_the_signed_error():
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    e = np.array([5, 3, 0.5, 0.2, 0.1]) * BAND
    # last outside sample at t = 1 (3 b), next inside (0.5 b): crossing of +b at 1 + (3 - 1) / (3 - 0.5)
    assert settling_time(t, e, BAND) == pytest.approx(1.0 + 2.0 / 2.5)
    # a sign change between two samples: +3 b then -0.5 b crosses +b at 1 + 2 / 3.5, not at the |e| crossing
    e2 = np.array([5, 3, -0.5, 0.2, 0.1]) * BAND
    assert settling_time(t, e2, BAND) == pytest.approx(1.0 + 2.0 / 3.5)
    assert settling_time(t, -e2, BAND) == pytest.approx(1.0 + 2.0 / 3.5)  # the same from below
    assert settling_time(t, np.abs(e2), BAND) == pytest.approx(1.0 + 2.0 / 2.5)  # |e| would place it later
    # re-exits count: the last exit is the one
    e3 = np.array([3, 0.5, 2, 0.5, 0.5]) * BAND
    assert settling_time(t, e3, BAND) == pytest.approx(2.0 + 1.0 / 1.5)
    assert settling_time(t, np.full(5, 0.5 * BAND), BAND) == 0.0  # never left the band
    assert settling_time(t, np.array([3, 2, 0.5, 0.5, 2]) * BAND, BAND) is None  # outside at the end
    assert settling_time(t, np.array([3, np.nan, 0.5, 0.5, 0.5]) * BAND, BAND) == pytest.approx(
        1.0
    )  # NaN: outside
    with pytest.raises(ValueError, match="band"):
        settling_time(t, e, 0.0)
    with pytest.raises(ValueError, match="t, e"):
        settling_time(t, e[:3], BAND)


def test_effort_of_a_sine_and_of_a_step():
    t = np.linspace(0.0, 1.0, 20001)
    peak, rms, tv = effort(t, 3.0 * np.sin(2 * math.pi * t))
    assert peak == pytest.approx(3.0, rel=1e-6)
    assert rms == pytest.approx(3.0 / math.sqrt(2), rel=1e-6)  # sqrt(int u^2 dt / T)
    assert tv == pytest.approx(12.0, rel=1e-6)  # up 3, down 6, up 3
    step = np.where(t < 0.5, -1.0, 2.0)
    assert effort(t, step)[2] == pytest.approx(3.0) and effort(t, step)[1] == pytest.approx(
        math.sqrt(2.5), rel=1e-3
    )
    assert effort([0.0], [-2.0]) == (2.0, 2.0, 0.0)


def test_drift_and_reduction():
    norms = np.stack([np.linspace(1.0, 3.0, 11), np.linspace(5.0, 4.0, 11)], -1)
    assert drift(norms) == pytest.approx([2.0, -1.0])
    with pytest.raises(ValueError, match="norms"):
        drift(np.ones(3))
    assert reduction(2.0, 4.0) == 0.5 and reduction(None, 1.0) is None and reduction(1.0, 0.0) is None


def test_change_windows_carry_every_metric():
    """Two changes at 1 and 2 s over a 3 s run: the windows [1, 2) and [2, 3], e_1 decaying after each
    (the first settles, the second never does), u and the norms linear."""
    t = np.round(np.arange(0.0, 3.0 + 1e-9, 0.01), 12)
    e = np.where(t < 1.0, 0.0, np.where(t < 2.0, 1e-2 * np.exp(-(t - 1.0) * 10), 1e-2))
    u = t.copy()
    W = np.stack([t, 2 * t], -1)
    V = np.stack([-t, 0 * t], -1)
    ms = change_metrics(t, e, [1.0, 2.0], BAND, 3.0, u=u, W_hat_norm=W, V_hat_norm=V)
    first, second = ms
    assert (first.index, first.t, first.t_next, second.t_next) == (1, 1.0, 2.0, 3.0)
    assert first.settling_time == pytest.approx(np.log(100) / 10, abs=1e-3) and second.settling_time is None
    assert first.peak_abs_error == pytest.approx(1e-2) and second.final_abs_error == pytest.approx(1e-2)
    assert first.initial_abs_error == pytest.approx(1e-2) and second.initial_abs_error == pytest.approx(1e-2)
    assert first.peak_abs_u == pytest.approx(1.99) and second.peak_abs_u == pytest.approx(3.0)
    assert second.rms_u == pytest.approx(math.sqrt((27 - 8) / 3), rel=1e-4)  # sqrt(int_2^3 t^2 dt)
    assert first.total_variation_u == pytest.approx(0.99)
    assert first.W_hat_norm_drift == pytest.approx([0.99, 1.98]) and second.V_hat_norm_drift == pytest.approx(
        [-1.0, 0.0]
    )
    run = run_metrics(t, e, [1.0, 2.0], u=u, W_hat_norm=W, V_hat_norm=V)
    assert run["peak_abs_error_after_first_change"] == pytest.approx(1e-2) and run["final_abs_error"] == 1e-2
    assert run["peak_abs_u"] == 3.0 and run["W_hat_norm_drift"] == pytest.approx([3.0, 6.0])
    assert run_metrics(t, e, [])["peak_abs_error_after_first_change"] is None
    # steady state: the last quarter [2.25, 3] of e = sin(2 pi t) has an RMS of 1 / sqrt(2)
    assert run_metrics(t, np.sin(2 * np.pi * t), [])["steady_rms_error"] == pytest.approx(2**-0.5, rel=1e-3)
    assert run["steady_rms_error"] == pytest.approx(1e-2)
    assert (
        "peak_abs_u" not in change_metrics(t, e, [1.0], BAND)[0].as_dict()
        or change_metrics(t, e, [1.0], BAND)[0].peak_abs_u is None
    )
    with pytest.raises(ValueError, match="no output samples"):
        change_metrics(t, e, [5.0], BAND, 6.0)


def test_holding_input_and_transient_effort_of_a_decaying_step():
    """u = u_ss + A e^{-t/tau} on [0, 10] with tau = 0.5: the holding input is u_ss to e^{-18}, the peak
    deviation A and the transient energy A^2 tau / 2 (1 - e^{-2 T / tau})."""
    t = np.linspace(0.0, 10.0, 100001)
    u_ss, A, tau = 1.5, -4.0, 0.5
    u = u_ss + A * np.exp(-t / tau)
    assert holding_input(t, u) == pytest.approx(u_ss, abs=1e-7)
    got_ss, peak, energy = transient_effort(t, u)
    assert got_ss == pytest.approx(u_ss, abs=1e-7) and peak == pytest.approx(abs(A), rel=1e-6)
    assert energy == pytest.approx(A * A * tau / 2 * (1 - math.exp(-2 * 10 / tau)), rel=1e-6)
    # a constant input costs nothing beyond holding; an explicit u_ss is used as given
    assert transient_effort(t, np.full_like(t, 2.0))[1:] == (0.0, 0.0)
    assert transient_effort(t, np.full_like(t, 2.0), u_ss=1.0)[2] == pytest.approx(10.0)
    # the holding input is the mean over the last tenth: a ramp 0 -> 10 gives 9.5
    assert holding_input(t, t) == pytest.approx(9.5, rel=1e-9)
    assert holding_input([0.0, 1.0], [3.0, 5.0], fraction=0.1) == 5.0  # one sample in the last tenth
    with pytest.raises(ValueError, match="fraction"):
        holding_input(t, u, fraction=0.0)


def test_hidden_share_is_the_hidden_part_of_the_squared_sigma_hat_norm():
    q = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.5, 0.5]])
    assert hidden_share(q) == pytest.approx([0.0, 0.5, 2 / 3, 0.5 / 1.5])
    with pytest.raises(ValueError, match="q"):
        hidden_share(np.ones(3))


def test_windows_carry_the_transient_effort_the_activity_and_the_hidden_share():
    """A start-up window [0, 1) and change windows [1, 2), [2, 3]: u steps from 0 to 1 at t = 1 and
    decays back (exactly known integrals); q of step 1 is constant per window, step 2 has none."""
    t = np.round(np.arange(0.0, 3.0 + 1e-9, 1e-3), 12)
    e = np.zeros_like(t)
    u = np.where(t < 1.0, 2.0, np.where(t < 2.0, 2.0 + np.exp(-(t - 1.0) * 20), 2.0 + np.sin(2 * np.pi * t)))
    q1 = np.where((t < 1.0)[:, None], [[1.0, 0.0]], [[1.0, 1.0]])
    first, second = change_metrics(t, e, [1.0, 2.0], BAND, 3.0, u=u, q=[q1, None])
    assert first.u_ss == pytest.approx(2.0, abs=1e-8) and first.peak_abs_du == pytest.approx(1.0)
    # the trapezoidal rule at 1 ms on a decay of rate 40/s: relative error (40 h)^2 / 12 ~ 1.3e-4
    assert first.transient_energy_u == pytest.approx((1 - math.exp(-40)) / 40, rel=2e-4)
    assert first.hidden_share == [pytest.approx(2 / 3), None]
    # a sine over one period: total variation 4 in 1 s
    assert second.total_variation_u_per_s == pytest.approx(4.0, rel=1e-4)
    start = startup_metrics(t, e, [1.0, 2.0], BAND, u=u, q=[q1, None])
    assert (start.index, start.t, start.t_next, start.settling_time) == (0, 0.0, 1.0, 0.0)
    assert start.peak_abs_du == 0.0 and start.hidden_share == [pytest.approx(0.5), None]
    assert start.total_variation_u_per_s == 0.0
    # no change: the start-up is the whole run
    whole = startup_metrics(t, np.exp(-t), [], 0.5)
    assert whole.t_next == 3.0 and whole.settling_time == pytest.approx(math.log(2), abs=1e-3)


@pytest.mark.parametrize("memory", ["static", "dynamic"])
def test_w_path_gain_is_the_ratio_of_the_w_laws_rates_of_h_hat(memory):
    """gamma = W_dot^T (sigma_hat + [M_r; 0]) / W_dot^T sigma_hat with the layer's own W-law (kappa = 0):
    the rate at which Lyapunov's W-law moves h_hat with the memory's read over the rate without it,
    from q and M_r alone; and the regressor's sigma_hat' V_hat^T x_e = q (1 - q) logit q by autograd."""
    import torch

    from mann_torch import MemoryAugmentedLayer

    g = torch.Generator().manual_seed(3)
    layer = MemoryAugmentedLayer(
        4, 5, 2, memory=memory, c_w=0.8, init="normal", generator=g, batch_shape=(7,)
    )
    mu = torch.rand(7, 5, 2, generator=g)
    x_tilde = torch.randn(7, 4, generator=g)
    ev = layer.evaluate(x_tilde, layer.W_hat, layer.V_hat, mu, e=torch.full((7,), 0.3))
    rate = lambda read: (ev.W_hat_dot * (torch.cat([ev.q, torch.ones(7, 1)], -1) + read)).sum(-1)  # noqa: E731
    want = rate(torch.cat([ev.M_r, torch.zeros(7, 1)], -1)) / rate(0.0)
    assert w_path_gain(ev.q.numpy(), ev.M_r.numpy()) == pytest.approx(want.numpy(), rel=1e-12)
    # sigma'(s) s by autograd at the pre-activation s, against the formula in q alone
    s = ev.s.clone().requires_grad_(True)
    (ds,) = torch.autograd.grad(torch.sigmoid(s).sum(), s)
    q = ev.q.numpy()
    assert (ds * ev.s).numpy() == pytest.approx(q * (1 - q) * np.log(q / (1 - q)), rel=1e-10)
    # no read: factor 1; saturated units (q = 0 or 1 exactly) are finite
    assert w_path_gain(q, np.zeros_like(q)) == pytest.approx(np.ones(7))
    assert np.isfinite(w_path_gain(np.array([[0.0, 1.0]]), np.array([[0.0, 0.75]]))).all()
    with pytest.raises(ValueError, match="q, M_r"):
        w_path_gain(q, q[:, :2])


def test_late_slopes_of_the_weight_norms_and_the_late_activity():
    """Norms that settle during the first half and then grow linearly (step 1, 0.2 per s) or stay put
    (step 2): the slope over the last half is exact; u a sine of 2 Hz and amplitude 1 in the last half
    moves 8 per second."""
    t = np.linspace(0.0, 100.0, 100001)
    W = np.stack([np.where(t < 50, 3.0 - np.exp(-t), 3.0 + 0.2 * (t - 50)), np.full_like(t, 2.0)], -1)
    u = np.where(t < 50, 0.0, np.sin(2 * math.pi * 2.0 * t))
    run = run_metrics(t, np.zeros_like(t), [], u=u, W_hat_norm=W, V_hat_norm=W)
    assert run["W_hat_norm_late_slope"] == pytest.approx([0.2, 0.0], abs=1e-9)
    assert run["late_total_variation_u_per_s"] == pytest.approx(8.0, rel=1e-4)
    assert slope([0.0, 1.0, 2.0], [[1.0], [3.0], [5.0]]) == pytest.approx([2.0])
    with pytest.raises(ValueError, match="T >= 2"):
        slope([0.0], [[1.0]])


# -- step-response characteristics (python-control's step_info) and integral criteria ----------------
FINE = np.linspace(0.0, 20.0, 200_001)  # 0.1 ms: sample-based times are exact to a sample
DT = FINE[1] - FINE[0]


def _second_order(t, zeta=0.3, omega=2.0):
    """The unit step response of omega^2 / (s^2 + 2 zeta omega s + omega^2)."""
    wd = omega * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * omega * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))


def test_step_info_of_a_first_order_response():
    tau = 0.5
    y = 1 - np.exp(-FINE / tau)
    si = step_info(FINE, y, y_final=1.0)
    assert si.rise_time == pytest.approx(tau * math.log(9), abs=2 * DT)  # 10 % to 90 %
    assert si.settling_time == pytest.approx(tau * math.log(50), abs=2 * DT)  # |y - 1| < 2 %
    assert si.overshoot == 0.0 and si.undershoot == 0.0 and si.steady_state_value == 1.0
    assert si.settling_min == pytest.approx(0.9, abs=1e-3) and si.settling_max == 1.0
    # a step downwards from 2 to 1 (y_initial = 2): the same times
    down = step_info(FINE + 3.0, 2 - y, y_final=1.0, y_initial=2.0)
    assert down.rise_time == pytest.approx(si.rise_time) and down.settling_time == pytest.approx(
        si.settling_time
    )
    assert down.overshoot == 0.0 and down.peak == pytest.approx(1.0, abs=1e-6)


def test_step_info_of_a_second_order_response():
    zeta, omega = 0.3, 2.0
    wd = omega * math.sqrt(1 - zeta**2)
    si = step_info(FINE, _second_order(FINE, zeta, omega), y_final=1.0)
    assert si.overshoot == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), rel=1e-6)
    assert si.peak_time == pytest.approx(math.pi / wd, abs=DT)
    assert si.peak == pytest.approx(1 + si.overshoot / 100, rel=1e-9)
    assert si.undershoot == 0.0
    # the settling time lies on an extremum's envelope crossing: e^{-zeta omega t} / sqrt(1 - zeta^2) ~ 2 %
    envelope = math.log(1 / (0.02 * math.sqrt(1 - zeta**2))) / (zeta * omega)
    assert si.settling_time < envelope + DT and si.settling_time > envelope - math.pi / wd


def test_step_info_undershoot_and_degenerate_steps():
    y = 1 - np.exp(-FINE) - 2 * FINE * np.exp(-FINE)  # dips to 1 - 2/sqrt(e) at t = 0.5 first
    si = step_info(FINE, y, y_final=1.0)
    assert si.undershoot == pytest.approx(100 * (2 / math.sqrt(math.e) - 1), rel=1e-6)
    assert si.overshoot == 0.0
    assert step_info([0.0, 1.0], [0.0, 0.0]).rise_time is None  # no step: y_final = y_initial
    assert step_info([0.0, 1.0, 2.0], [0.0, 0.05, 0.5], y_final=1.0).rise_time is None  # never at 90 %
    assert step_info([0.0, 1.0, 2.0], [0.0, 1.0, 1.5], y_final=1.0).settling_time is None  # out at the end
    assert step_info([0.0, 1.0], [1.0, 1.0]).settling_time == 0.0  # never out of the band
    with pytest.raises(ValueError, match="settling_threshold"):
        step_info(FINE, y, settling_threshold=0.0)
    with pytest.raises(ValueError, match="rise_time_limits"):
        step_info(FINE, y, rise_time_limits=(0.9, 0.1))


@pytest.mark.parametrize("case", ["second_order", "undershoot", "negative", "offset_grid"])
def test_step_info_agrees_with_python_control(case):
    control = pytest.importorskip("control", reason="python-control, of the test extra, is not installed")
    t = np.linspace(0.0, 15.0, 1501)
    y = {
        "second_order": _second_order(t),
        "undershoot": 1 - np.exp(-t) - 2 * t * np.exp(-t),
        "negative": -3 * _second_order(t, 0.5, 1.0),
        "offset_grid": 0.1 + 0.02 * np.sin(3 * t) * np.exp(-t),
    }[case]
    y_final = {"negative": -3.0, "offset_grid": 0.1}.get(case, 1.0)
    theirs = control.step_info(y, T=t, yfinal=y_final)
    ours = step_info(t + 7.0, y, y_final=y_final)  # our times run from the first sample
    pairs = {
        "RiseTime": ours.rise_time,
        "SettlingTime": ours.settling_time,
        "SettlingMin": ours.settling_min,
        "SettlingMax": ours.settling_max,
        "Overshoot": ours.overshoot,
        "Undershoot": ours.undershoot,
        "Peak": ours.peak,
        "PeakTime": ours.peak_time,
        "SteadyStateValue": ours.steady_state_value,
    }
    for key, v in pairs.items():
        assert v == pytest.approx(theirs[key], rel=1e-9, abs=1e-9), key


def test_integral_criteria_of_known_signals():
    a = 3.0
    crit = integral_criteria(FINE, 2 * np.exp(-a * FINE))
    assert crit.iae == pytest.approx(2 / a, rel=1e-6)
    assert crit.ise == pytest.approx(4 / (2 * a), rel=1e-6)
    assert crit.itae == pytest.approx(2 / a**2, rel=1e-6)
    t = np.linspace(5.0, 6.0, 20001)  # one period of a sine: ITAE from t[0]
    crit = integral_criteria(t, np.sin(2 * math.pi * t))
    assert crit.iae == pytest.approx(2 / math.pi, rel=1e-6) and crit.ise == pytest.approx(0.5, rel=1e-6)
    assert crit.itae == pytest.approx(1 / math.pi, rel=1e-6)
    assert integral_criteria([1.0], [2.0]) == IntegralCriteria(0.0, 0.0, 0.0)


def test_change_windows_carry_the_step_info_and_integral_criteria():
    """A reference step 0 -> 1 at t = 2 followed by a first-order output; a constant reference before."""
    tau = 0.25
    t = np.round(np.arange(0.0, 6.0 + 1e-9, 1e-3), 12)
    y_d = np.where(t < 2.0, 0.5, 1.0)
    y = np.where(t < 2.0, 0.5 * (1 - np.exp(-t / tau)), 1.0 - 0.5 * np.exp(-(t - 2.0) / tau))
    e = y - y_d
    first, second = change_metrics(t, e, [0.0, 2.0], BAND, 6.0, y_d=y_d)
    assert first.step_info_rise_time == pytest.approx(tau * math.log(9), abs=2e-3)
    assert first.step_info_settling_time == pytest.approx(tau * math.log(50), abs=2e-3)
    # the second window's step is from 0 (as python-control takes data): y starts at 50 % of y_final
    assert second.step_info_rise_time == pytest.approx(tau * math.log(5), abs=2e-3)  # 0.5 -> 0.9
    assert second.step_info_settling_time == pytest.approx(tau * math.log(25), abs=2e-3)
    assert second.step_info_overshoot == 0.0 and second.step_info_undershoot == 0.0
    assert second.iae == pytest.approx(0.5 * tau, rel=1e-3) and second.ise == pytest.approx(
        0.125 * tau, rel=1e-3
    )
    assert second.itae == pytest.approx(0.5 * tau**2, rel=1e-3)  # time from the change, not from 0
    assert first.settling_time != first.step_info_settling_time  # the project's band is 1e-4, not 2 %
    without = change_metrics(t, e, [0.0, 2.0], BAND, 6.0)[1]
    assert without.step_info_rise_time is None and without.iae == second.iae
    run = run_metrics(t, e, [0.0, 2.0])
    # the run's integral also holds the sample interval across the reference's jump at t = 2
    assert run["iae"] == pytest.approx(first.iae + second.iae + 0.5 * 0.5 * 1e-3, rel=1e-6)
    start = startup_metrics(t, e, [0.0, 2.0], BAND, y_d=y_d)  # the start-up window [0, 2)
    assert start.step_info_rise_time == pytest.approx(tau * math.log(9), abs=2e-3)
    assert start.iae == pytest.approx(first.iae, rel=1e-12)  # the same window here (a change at 0)
    assert startup_metrics(t, e, [0.0, 2.0], BAND).step_info_rise_time is None


# -- the times: increasing, degenerate windows, the origin of the times -------------------------------
def test_times_that_go_backwards_or_are_not_finite_are_refused_by_name():
    import mann_torch as mt

    for call in (
        lambda t: integral_criteria(t, [1.0, 1.0, 1.0]),  # IAE 1.0 over [0, 2] before the check
        lambda t: settling_time(t, [1.0, 1.0, 0.0], 0.1),
        lambda t: effort(t, [1.0, 1.0, 1.0]),
        lambda t: step_info(t, [0.0, 1.0, 1.0]),
        lambda t: change_metrics(t, [1.0, 1.0, 1.0], [0.0], 0.1),
        lambda t: run_metrics(t, [1.0, 1.0, 1.0], []),
    ):
        with pytest.raises(
            mt.ConfigError, match=r"t: expected non-decreasing times, got t\[1\] = 2 > t\[2\] = 1"
        ):
            call([0.0, 2.0, 1.0])
        with pytest.raises(mt.ConfigError, match=r"t: expected finite times, got t\[1\] = nan") as info:
            call([0.0, math.nan, 1.0])
        assert info.value.key == "t"
    # a repeated time (both sides of a jump) is no interval: it adds nothing to an integral
    assert integral_criteria([0.0, 1.0, 1.0, 2.0], [1.0, 1.0, 3.0, 3.0]).iae == pytest.approx(4.0)


def test_a_change_1e_15_s_after_another_keeps_one_sample_each():
    """simulate accepts changes 1e-15 s apart and puts both on its grid: the first window holds its one
    sample at t_c (settled or not, integrals 0), the second opens at its own time; the start-up window
    before a change at 1e-15 s likewise keeps t = 0."""
    from mann_torch.solve.simulate import output_times

    t = output_times(0.0, 0.5, 0.01, [0.25, 0.25 + 1e-15]).numpy()
    e = np.where(t < 0.25, 0.0, np.where(t == 0.25, 5e-5, 1e-2 * np.exp(-(t - 0.25) * 50)))
    first, second = change_metrics(t, e, [0.25, 0.25 + 1e-15], BAND, 0.5, u=t, y_d=0.1 + 0 * t)
    assert (first.t, first.t_next, second.t) == (0.25, 0.25 + 1e-15, 0.25 + 1e-15)
    assert first.initial_abs_error == first.peak_abs_error == 5e-5 and first.settling_time == 0.0
    assert first.iae == first.ise == first.itae == 0.0 and first.total_variation_u_per_s is None
    assert second.initial_abs_error == pytest.approx(1e-2)
    assert second.settling_time == pytest.approx(np.log(100) / 50, abs=1e-2)
    t0 = output_times(0.0, 0.1, 0.01, [1e-15]).numpy()
    start = startup_metrics(t0, np.ones_like(t0), [1e-15], BAND)
    assert (start.t, start.t_next, start.initial_abs_error, start.settling_time) == (0.0, 1e-15, 1.0, None)
    assert change_metrics(t0, np.ones_like(t0), [1e-15], BAND)[0].iae == pytest.approx(0.1)


def test_settling_time_and_itae_run_from_the_change_time():
    """t from elsewhere need not hold t_c: the settling time and ITAE are measured from t_c itself
    (the module docstring), not from the window's first sample; step_info's times from that sample."""
    t = np.round(np.arange(0.0, 3.0 + 1e-9, 0.1), 12)
    tc = 1.05  # between the samples 1.0 and 1.1
    e = np.where(t < tc, 0.0, np.where(t < 1.45, 1e-2, 0.0))  # out of the band from 1.1 to 1.4
    (window,) = change_metrics(t, e, [tc], BAND, 3.0)
    assert window.settling_time == pytest.approx(1.4 + 0.1 * 0.99 - tc)  # the band's edge between 1.4 and 1.5
    ts, es = t[t >= tc], e[t >= tc]
    assert window.itae == pytest.approx(integral_criteria(ts, es, t_from=tc).itae)
    assert window.itae > integral_criteria(ts, es).itae  # from 1.1 each weight would be 0.05 s less
    assert settling_time(ts, es, BAND, t_from=tc) == pytest.approx(settling_time(ts, es, BAND) + 0.05)
    import mann_torch as mt

    with pytest.raises(mt.ConfigError, match="t_from: expected a finite time or None, got nan"):
        integral_criteria(ts, es, t_from=math.nan)


@pytest.mark.filterwarnings("ignore:.*encountered in divide:RuntimeWarning")  # python-control at A = 0
def test_step_info_where_python_control_gives_nan_or_quietly_fails():
    """The StepInfo docstring's facts: a NaN sample makes peak and settling_min/max None where
    python-control gives NaN, and overshoot, undershoot, peak_time None where its comparisons with NaN
    fail (0, 0, the NaN's time); NaN counts as outside the settling band. For A = 0 python-control
    divides by zero, and it takes yfinal=0.0 for "not given"."""
    control = pytest.importorskip("control", reason="python-control, of the test extra, is not installed")
    t = np.linspace(0.0, 1.0, 11)
    clean = 1 - np.exp(-5 * t)
    for k_nan in (4, 10):  # before the 90 % rise (at t = 0.5) and at the last sample
        y = clean.copy()
        y[k_nan] = np.nan
        theirs = control.step_info(y, T=t, yfinal=1.0)
        ours = step_info(t, y, y_final=1.0)
        assert math.isnan(theirs["Peak"]) and ours.peak is None
        assert ours.rise_time == pytest.approx(theirs["RiseTime"])
        assert (ours.settling_min is None) == math.isnan(theirs["SettlingMin"]) == (k_nan == 10)
        assert (ours.settling_max is None) == math.isnan(theirs["SettlingMax"])
        assert theirs["Overshoot"] == theirs["Undershoot"] == 0 and theirs["PeakTime"] == t[k_nan]
        assert ours.overshoot is None and ours.undershoot is None and ours.peak_time is None
    assert control.step_info(y, T=t, yfinal=1.0)["SettlingTime"] == pytest.approx(0.8)  # NaN: inside
    assert step_info(t, y, y_final=1.0).settling_time is None  # NaN at the end: outside, not settled
    # A = 0: python-control treats yfinal=0.0 as not given and uses the last sample
    assert control.step_info(clean, T=t, yfinal=0.0)["SteadyStateValue"] == pytest.approx(clean[-1])
    zero = step_info(t, clean, y_final=0.0)
    assert zero.steady_state_value == 0.0 and zero.rise_time is None and zero.overshoot is None
    ends_at_0 = np.append(clean[:-1], 0.0)
    assert control.step_info(ends_at_0, T=t)["RiseTime"] == 0.0  # a figure without meaning, not NaN
    assert step_info(t, ends_at_0).rise_time is None

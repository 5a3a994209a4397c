"""Recovery and effort metrics (mann_torch.outputs.metrics) on signals with known answers."""

import math

import numpy as np
import pytest

from mann_torch.outputs.metrics import (
    IntegralCriteria,
    change_metrics,
    drift,
    effort,
    integral_criteria,
    reduction,
    run_metrics,
    settling_time,
    step_info,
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
    control = pytest.importorskip("control", reason="python-control is not installed (pip install control)")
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
    run = run_metrics(t, e, [0.0, 2.0], y_d=y_d)
    # the run's integral also holds the sample interval across the reference's jump at t = 2
    assert run["iae"] == pytest.approx(first.iae + second.iae + 0.5 * 0.5 * 1e-3, rel=1e-6)
    assert run["start_step_info"]["rise_time"] == pytest.approx(tau * math.log(9), abs=2e-3)  # [0, 2)
    assert "start_step_info" not in run_metrics(t, e, [0.0, 2.0])

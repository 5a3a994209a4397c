r"""Recovery and effort metrics after abrupt changes, per change window and for the whole run.

Windows (the paper's settling time as read in ``docs/paper.md``): for a change at ``t_c`` the
window runs to the next change (or the end of the horizon; the last window includes its end
sample). A window's samples are those at times ``t_c <= t < t_next``, each boundary loosened by
:data:`TIME_TOLERANCE` (times rounded elsewhere) but by at most half the gap to the previous change
or the first sample: a change ``1e-15`` s after another (which :func:`~mann_torch.simulate` accepts,
putting both times on its output grid) opens its own window and leaves the other one its sample at
``t_c``, a window of one sample, measured as such (``0`` s to settle if that sample is inside the
band, else not settled; integrals of 0). So a window of simulate's output always holds a sample;
one that holds none (``t`` misses a change time, or two change times are equal) is refused by name,
for there is nothing to measure. Times ``t`` must be finite and non-decreasing (a repeated time
adds nothing to an integral); others are refused by name. Per window:

* **settling time** -- the *last exit* from the band ``|e_1| <= band`` inside the window, measured
  from ``t_c`` itself (not from the window's first sample, which is ``t_c`` on simulate's grid and
  may lie after it in ``t`` from elsewhere). The crossing between the last sample outside and the
  next one (inside) is found by linear interpolation of the **signed** ``e_1``, so a sign change
  between two samples is placed where ``e_1`` crosses the band's edge on the side it left from.
  ``0`` if ``|e_1|`` never leaves the band, ``None`` ("not settled") if it is still outside at the
  end of the window;
* **peak, initial and final** ``|e_1|`` (the initial one at the change: a window that opens with
  ``|e_1|`` outside the band opens before the previous transient settled);
* **control effort** (from the recorded ``u`` at the output times) -- peak ``|u|``; RMS ``u``,
  :math:`\sqrt{\int u^2 dt / (t_1 - t_0)}` with the trapezoidal rule; total variation
  :math:`\sum_i |u_{i+1} - u_i|`, also per second of the window (control activity, e.g. under noise);
* **transient effort** -- what the recovery costs beyond holding the plant: with ``u_ss`` the
  holding input the window settles to (the mean of ``u`` over the window's last tenth, trapezoidal),
  the peak :math:`\max |u - u_{ss}|` and the energy :math:`\int (u - u_{ss})^2 dt` (trapezoidal).
  RMS ``u`` and peak ``|u|`` are dominated by the holding input, which every controller must
  supply alike; these two are not;
* **hidden share** -- per backstepping step, the window's time-mean of
  :math:`\rho_k = \|q_k\|^2 / \|\hat\sigma_k\|^2 = \|q_k\|^2 / (\|q_k\|^2 + 1)`, the share of
  :math:`\|\hat\sigma_k\|^2` that the hidden outputs carry (the rest is the bias entry 1): the
  memory's read ``c_w q`` scales the W-law's effect on :math:`\hat h_k` by about :math:`1 + c_w \rho_k`;
* **W-path gain factor** -- per step, the window's time-mean of
  :math:`\gamma_k = \phi_k^T(\hat\sigma_k + [M_{k,r}; 0]) / \phi_k^T\hat\sigma_k` with
  :math:`\phi_k = \hat\sigma_k - \hat\sigma_k'\hat V_k^T x_{k,e}` the regressor of the W-law (eq.
  nnupdate): the rate at which the W-law moves :math:`\hat h_k` per unit :math:`e_k`, over the same
  rate without the memory's read. An NN whose ``C_w`` is scaled by :math:`\gamma_k` moves
  :math:`\hat h_k` as fast (docs/studies/equivalent_gain.md). It is computed from ``q`` and
  ``M_r`` alone: :math:`\hat\sigma'\hat V^T x_e = q(1-q)\,\mathrm{logit}\,q` per unit;
* **weight drift** -- the change of the norms ``||W_hat_k||_F`` and ``||V_hat_k||_F`` over the window
  (last sample less first), per backstepping step;
* **integral criteria** of ``e_1`` over the window's samples, with the trapezoidal rule and the time
  measured from the change ``t_c`` (as the settling time): :math:`\mathrm{IAE} = \int |e_1| dt`,
  :math:`\mathrm{ISE} = \int e_1^2 dt`, :math:`\mathrm{ITAE} = \int (t - t_c) |e_1| dt`;
* **step-response characteristics** (given ``y_d``) -- :func:`step_info` of the output
  ``y = e_1 + y_d`` over the window, as python-control's ``step_info`` takes response data: the
  step starts from 0 and its final value is the reference at the window's last sample,
  ``y_final = y_d``. They are named ``step_info_*`` to keep them apart from the settling time above:
  ``step_info_settling_time`` uses step_info's band, 2 % of ``|y_final|`` (20 times the paper's
  0.1 %), and counts whole samples; ``step_info_rise_time`` is the 10 % to 90 % rise, 0 when the
  output is already past 90 % of ``y_d`` at the change (after a change of the plant under a
  constant reference); ``step_info_overshoot`` and ``step_info_undershoot`` are percentages of
  ``|y_final|``. Their times run from the window's first sample, as python-control's do from its
  data's first time (``t_c`` on simulate's grid).

:func:`startup_metrics` gives the same for the start-up window, from the first sample to the first
change (index 0; its settling time is measured from ``t[0]``): given ``y_d`` its ``step_info_*`` are
those of the response of the output to the reference from the initial state, a true step response
for a constant ``y_d``. :func:`run_metrics` gives the same effort and drift figures and integral
criteria (time from the run's start) for the whole run, and the peak ``|e_1|`` *after the first
change* (the whole run's peak is just ``|e_1(0)|`` in the paper's scenarios, so it tells nothing);
over the run's last half, the least-squares **slope** of each weight norm (a drift that has not
stopped, e.g. under noise without sigma-modification) and the control activity (total variation of
``u`` per second).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.special import xlogy

from ..errors import ConfigError

__all__ = [
    "TIME_TOLERANCE",
    "ChangeMetrics",
    "WINDOW_SCALARS",
    "StepInfo",
    "IntegralCriteria",
    "settling_time",
    "step_info",
    "integral_criteria",
    "effort",
    "holding_input",
    "transient_effort",
    "hidden_share",
    "w_path_gain",
    "slope",
    "drift",
    "change_metrics",
    "startup_metrics",
    "run_metrics",
    "reduction",
]

#: Per-window metrics beyond the settling time and the peaks, by :class:`ChangeMetrics` field, with
#: the quantity-and-unit name they are logged under in TensorBoard (``<name>/change_<k>_at_<t_k>s``).
WINDOW_SCALARS = {
    "iae": "iae_e_1",
    "ise": "ise_e_1",
    "itae": "itae_e_1",
    "step_info_rise_time": "step_info_rise_time_s",
    "step_info_settling_time": "step_info_settling_time_s",
    "step_info_overshoot": "step_info_overshoot_percent",
}

#: Sample times this close to a change time (s) count as the change's own (times rounded elsewhere);
#: never more than half the gap between two changes (module docstring).
TIME_TOLERANCE = 1e-12

#: python-control's ``step_info`` defaults: the settling band (a fraction of the step) and the rise limits.
STEP_INFO_SETTLING_THRESHOLD = 0.02
STEP_INFO_RISE_TIME_LIMITS = (0.1, 0.9)


@dataclass
class ChangeMetrics:
    """Metrics of the window after one change (times in seconds; see the module docstring)."""

    index: int
    t: float
    t_next: float
    settling_time: float | None
    peak_abs_error: float
    final_abs_error: float
    initial_abs_error: float | None = None
    peak_abs_u: float | None = None
    rms_u: float | None = None
    total_variation_u: float | None = None
    total_variation_u_per_s: float | None = None
    u_ss: float | None = None
    peak_abs_du: float | None = None
    transient_energy_u: float | None = None
    W_hat_norm_drift: list = field(default_factory=list)
    V_hat_norm_drift: list = field(default_factory=list)
    hidden_share: list = field(default_factory=list)
    gain_factor: list = field(default_factory=list)
    iae: float | None = None
    ise: float | None = None
    itae: float | None = None
    step_info_rise_time: float | None = None
    step_info_settling_time: float | None = None
    step_info_overshoot: float | None = None
    step_info_undershoot: float | None = None

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class StepInfo:
    r"""Step-response characteristics of one response, as python-control's ``step_info`` defines them.

    With the step ``s(t) = y(t) - y_initial`` of amplitude ``A = y_final - y_initial`` (python-control
    takes response data from ``y_initial = 0``) and times measured from the first sample:

    * ``rise_time``: from the first sample where ``s`` reaches 10 % of ``A`` to the first where it
      reaches 90 % (the limits ``rise_time_limits``); ``None`` if it never does;
    * ``settling_time``: the first sample after the last one with ``|s - A| >= 0.02 |A|`` (the
      ``settling_threshold``); 0 if none is, ``None`` if the last sample is;
    * ``settling_min``, ``settling_max``: the least and greatest ``y`` from the 90 % rise on, with
      ``y_final`` (``None`` without a rise);
    * ``overshoot``: ``100 (max(sign(A) s) - |A|) / |A|`` in percent, 0 if ``s`` never passes ``A``;
    * ``undershoot``: ``100 max(-sign(A) s) / |A|`` in percent, 0 if ``s`` never has the wrong sign;
    * ``peak``, ``peak_time``: the greatest ``|s|`` and the time it is first reached;
    * ``steady_state_value``: ``y_final``.

    All but ``steady_state_value`` are ``None`` when ``A`` is 0 or not finite. python-control
    0.10.2 returns NaN only for a non-finite ``A``: for ``A = 0`` (data ending at 0) it divides by
    zero and returns figures without meaning (a rise time of 0, an overshoot of 0, ...), and it
    takes ``yfinal=0.0`` for "not given" (using the last sample), where ``y_final=0`` here is the
    value given.

    A NaN sample of ``y`` (a response gone non-finite) makes ``peak`` ``None``, and
    ``settling_min``, ``settling_max`` ``None`` when it lies from the 90 % rise on: python-control's
    NaN. Where python-control's comparisons with NaN quietly fail, the figures here are ``None``
    too (unknown): ``overshoot`` and ``undershoot`` (python-control: 0) and ``peak_time``
    (python-control: the NaN's time). A NaN sample counts as outside the settling band (python-
    control: inside), so a response that ends in NaN has not settled. ``rise_time`` skips NaN
    samples, as python-control does.
    """

    rise_time: float | None
    settling_time: float | None
    settling_min: float | None
    settling_max: float | None
    overshoot: float | None
    undershoot: float | None
    peak: float | None
    peak_time: float | None
    steady_state_value: float | None

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class IntegralCriteria:
    r"""The integral criteria of an error ``e`` over ``[t_0, t_1]``, with the trapezoidal rule:
    :math:`\mathrm{IAE} = \int |e| dt`, :math:`\mathrm{ISE} = \int e^2 dt` and
    :math:`\mathrm{ITAE} = \int (t - t_0) |e| dt`."""

    iae: float
    ise: float
    itae: float


def _pair(t, v, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``t`` and ``v`` as float arrays: ``t`` ``(T,)`` finite and non-decreasing (the docs' sample
    times; backwards times would integrate with negative widths), ``v`` with ``T`` rows."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if t.ndim != 1 or v.shape[:1] != t.shape or len(t) == 0:
        raise ValueError(
            f"t, {what}: expected a 1-D t and {what} with as many rows, got shapes {t.shape}, {v.shape}"
        )
    if not np.isfinite(t).all():
        i = int(np.nonzero(~np.isfinite(t))[0][0])
        raise ConfigError(f"t: expected finite times, got t[{i}] = {t[i]}", key="t")
    back = np.nonzero(np.diff(t) < 0)[0]
    if back.size:
        i = int(back[0])
        raise ConfigError(
            f"t: expected non-decreasing times, got t[{i}] = {t[i]:g} > t[{i + 1}] = {t[i + 1]:g}", key="t"
        )
    return t, v


def _origin(t_from, t: np.ndarray) -> float:
    """The time origin ``t_from`` as a float (default ``t[0]``)."""
    if t_from is None:
        return float(t[0])
    if isinstance(t_from, bool) or not isinstance(t_from, numbers.Real) or not math.isfinite(t_from):
        raise ConfigError(f"t_from: expected a finite time or None, got {t_from!r}", key="t_from")
    return float(t_from)


def settling_time(t, e, band: float, *, t_from: float | None = None) -> float | None:
    """Last exit from ``|e| <= band`` measured from ``t_from``, on the signed ``e`` (module docstring).

    Parameters
    ----------
    t: ``(T,)`` non-decreasing sample times of one window; e: ``(T,)`` the signed ``e_1``; band: > 0;
    t_from: the time the settling time is measured from (default ``t[0]``; :func:`change_metrics`
    passes the change time ``t_c``). ``0`` if ``|e|`` never leaves the band.
    """
    t, e = _pair(t, e, "e")
    origin = _origin(t_from, t)
    if e.ndim != 1:
        raise ValueError(f"e: expected a 1-D array, got shape {e.shape}")
    if not band > 0:
        raise ValueError(f"band: expected a value > 0, got {band!r}")
    outside = ~(np.abs(e) <= band)  # NaN counts as outside
    if not outside.any():
        return 0.0
    last = int(np.nonzero(outside)[0][-1])
    if last == len(t) - 1:
        return None
    e0, e1 = e[last], e[last + 1]
    edge = band if e0 > 0 else -band  # the band's edge on the side e_1 left from
    frac = (e0 - edge) / (e0 - e1) if np.isfinite(e0) and e0 != e1 else 0.0
    return float(t[last] + min(max(frac, 0.0), 1.0) * (t[last + 1] - t[last]) - origin)


def _trapezoid(t: np.ndarray, v: np.ndarray) -> float:
    return float(np.sum((v[1:] + v[:-1]) * np.diff(t)) / 2) if len(t) > 1 else 0.0


def integral_criteria(t, e, *, t_from: float | None = None) -> IntegralCriteria:
    """IAE, ISE and ITAE of ``e`` ``(T,)`` at non-decreasing times ``t`` ``(T,)``, the time of ITAE
    from ``t_from`` (default ``t[0]``; :func:`change_metrics` passes the change time ``t_c``)
    (:class:`IntegralCriteria`); all 0 for one sample."""
    t, e = _pair(t, e, "e")
    if e.ndim != 1:
        raise ValueError(f"e: expected a 1-D array, got shape {e.shape}")
    a = np.abs(e)
    origin = _origin(t_from, t)
    return IntegralCriteria(_trapezoid(t, a), _trapezoid(t, e * e), _trapezoid(t, (t - origin) * a))


def step_info(
    t,
    y,
    *,
    y_final: float | None = None,
    y_initial: float = 0.0,
    settling_threshold: float = STEP_INFO_SETTLING_THRESHOLD,
    rise_time_limits: tuple[float, float] = STEP_INFO_RISE_TIME_LIMITS,
) -> StepInfo:
    """Step-response characteristics of samples ``y`` ``(T,)`` at increasing times ``t`` ``(T,)``
    (:class:`StepInfo` defines them), computed on the samples as they are (no interpolation), so
    that with ``y_initial = 0`` they are the figures python-control's ``step_info(y, t - t[0],
    yfinal=y_final)`` gives.

    Parameters
    ----------
    y_final: the steady-state value (default: the last sample, as python-control takes data).
    y_initial: the value the step starts from (python-control: 0).
    settling_threshold: the settling band, a fraction of the step's amplitude, in ``(0, 1)``.
    rise_time_limits: ``(low, high)``, ``0 <= low < high <= 1``.
    """
    t, y = _pair(t, y, "y")
    if y.ndim != 1:
        raise ValueError(f"y: expected a 1-D array, got shape {y.shape}")
    if not 0 < settling_threshold < 1:
        raise ValueError(f"settling_threshold: expected a value in (0, 1), got {settling_threshold!r}")
    low, high = rise_time_limits
    if not 0 <= low < high <= 1:
        raise ValueError(
            f"rise_time_limits: expected (low, high) with 0 <= low < high <= 1, got {rise_time_limits!r}"
        )
    y_final = float(y[-1]) if y_final is None else float(y_final)
    A = y_final - float(y_initial)
    s = y - float(y_initial)
    if A == 0 or not np.isfinite(A) or not np.isfinite(s).any():
        return StepInfo(
            None, None, None, None, None, None, None, None, y_final if np.isfinite(y_final) else None
        )
    sgn = np.sign(A)
    tau = t - t[0]

    def first_reaching(level: float) -> int | None:
        hit = np.nonzero(sgn * (s - level * A) >= 0)[0]
        return int(hit[0]) if hit.size else None

    i_low, i_high = first_reaching(low), first_reaching(high)
    rise = None if i_low is None or i_high is None else float(t[i_high] - t[i_low])
    outside = np.nonzero(~(np.abs(s - A) < settling_threshold * abs(A)))[0]  # NaN counts as outside
    settled = 0 if outside.size == 0 else int(outside[-1]) + 1
    settling = float(tau[settled]) if settled < len(t) else None
    after = y[i_high:] if i_high is not None else None
    if after is not None and np.isnan(after).any():  # python-control's NaN
        after = None
    if np.isnan(s).any():  # the extremes of a response with unknown samples are unknown (class doc)
        overshoot = undershoot = peak = peak_time = None
    else:
        s_max, s_min = float(np.max(sgn * s)), float(np.min(sgn * s))
        k_peak = int(np.argmax(np.abs(s)))
        overshoot = 100.0 * max(0.0, s_max - abs(A)) / abs(A)
        undershoot = 100.0 * max(0.0, -s_min) / abs(A)
        peak, peak_time = float(abs(s[k_peak])), float(tau[k_peak])
    return StepInfo(
        rise_time=rise,
        settling_time=settling,
        settling_min=None if after is None else float(min(np.min(after), y_final)),
        settling_max=None if after is None else float(max(np.max(after), y_final)),
        overshoot=overshoot,
        undershoot=undershoot,
        peak=peak,
        peak_time=peak_time,
        steady_state_value=y_final,
    )


def effort(t, u) -> tuple[float, float, float]:
    """``(peak |u|, RMS u, total variation of u)`` of samples ``u`` ``(T,)`` at times ``t`` (module doc).

    One sample: RMS is ``|u|`` and the total variation 0.
    """
    t, u = _pair(t, u, "u")
    peak = float(np.max(np.abs(u)))
    if len(t) == 1:
        return peak, peak, 0.0
    u2 = u * u
    rms = float(np.sqrt(np.sum((u2[1:] + u2[:-1]) * np.diff(t)) / 2 / (t[-1] - t[0])))  # trapezoidal rule
    return peak, rms, float(np.sum(np.abs(np.diff(u))))


def _trapezoid(t: np.ndarray, v: np.ndarray) -> float:
    return float(np.sum((v[1:] + v[:-1]) * np.diff(t)) / 2)


def holding_input(t, u, fraction: float = 0.1) -> float:
    """``u_ss``: the mean of ``u`` ``(T,)`` over the last ``fraction`` of the window ``[t[0], t[-1]]``
    (trapezoidal; the last sample alone where that stretch holds fewer than two samples)."""
    t, u = _pair(t, u, "u")
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction: expected a value in (0, 1], got {fraction!r}")
    m = t >= t[-1] - fraction * (t[-1] - t[0]) - 1e-12
    if m.sum() < 2:
        return float(u[-1])
    return _trapezoid(t[m], u[m]) / float(t[m][-1] - t[m][0])


def transient_effort(t, u, u_ss: float | None = None) -> tuple[float, float, float]:
    """``(u_ss, peak |u - u_ss|, integral of (u - u_ss)^2 dt)`` of one window (module docstring);
    ``u_ss`` defaults to :func:`holding_input`."""
    t, u = _pair(t, u, "u")
    u_ss = holding_input(t, u) if u_ss is None else float(u_ss)
    du = u - u_ss
    energy = _trapezoid(t, du * du) if len(t) > 1 else 0.0
    return u_ss, float(np.max(np.abs(du))), energy


def hidden_share(q) -> np.ndarray:
    """``rho = ||q||^2 / (||q||^2 + 1)`` ``(T,)`` of the hidden outputs ``q`` ``(T, N)``: the share of
    ``||sigma_hat||^2 = ||q||^2 + 1`` they carry (module docstring)."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2:
        raise ValueError(f"q: expected a (T, N) array, got shape {q.shape}")
    s = np.sum(q * q, axis=-1)
    return s / (s + 1.0)


def w_path_gain(q, M_r) -> np.ndarray:
    """``gamma`` ``(T,)`` of the hidden outputs ``q`` ``(T, N)`` and the memory read ``M_r`` ``(T, N)``
    (module docstring): ``1 + phi^T M_r / (phi^T q + 1)`` with ``phi = q - q (1 - q) logit(q)``."""
    q = np.asarray(q, dtype=float)
    M_r = np.asarray(M_r, dtype=float)
    if q.ndim != 2 or M_r.shape != q.shape:
        raise ValueError(f"q, M_r: expected two (T, N) arrays of one shape, got {q.shape}, {M_r.shape}")
    # q (1 - q) logit q = (1 - q) q log q - q (1 - q) log(1 - q), each term 0 at q = 0 or 1
    phi = q - ((1 - q) * xlogy(q, q) - q * xlogy(1 - q, 1 - q))
    return 1.0 + np.sum(phi * M_r, -1) / (np.sum(phi * q, -1) + 1.0)


def slope(t, values) -> list[float]:
    """The least-squares slope of each column of ``values`` ``(T, n)`` against ``t`` ``(T,)`` (per second)."""
    t, v = _pair(t, values, "values")
    if v.ndim != 2 or len(t) < 2:
        raise ValueError(f"t, values: expected (T,) and (T, n) with T >= 2, got {t.shape}, {v.shape}")
    tc = t - t.mean()
    return [float(x) for x in (tc @ (v - v.mean(0))) / (tc @ tc)]


def drift(norms) -> list[float]:
    """The change of each column of ``norms`` ``(T, n)`` from its first sample to its last."""
    norms = np.asarray(norms, dtype=float)
    if norms.ndim != 2 or len(norms) == 0:
        raise ValueError(f"norms: expected a (T, n) array, got shape {norms.shape}")
    return [float(v) for v in norms[-1] - norms[0]]


def _starts(t: np.ndarray, times: list[float]) -> list[int]:
    """The index of the first sample at or after each of the sorted change ``times`` (module
    docstring: within :data:`TIME_TOLERANCE`, at most half the gap to the change or sample before)."""
    starts, before = [], float(t[0])
    for tc in times:
        tol = min(TIME_TOLERANCE, max(tc - before, 0.0) / 2)
        starts.append(int(np.searchsorted(t, tc - tol, side="left")))
        before = tc
    return starts


def _windows(t: np.ndarray, change_times, t_end: float):
    """``(index, t_c, t_next, mask)`` of each change window; a window without a sample is refused."""
    times = sorted(float(c) for c in change_times)
    starts = _starts(t, times)
    stop = int(np.searchsorted(t, t_end + TIME_TOLERANCE, side="right"))  # the last window's end sample
    for i, tc in enumerate(times):
        last = i + 1 == len(times)
        tn = t_end if last else times[i + 1]
        m = np.zeros(len(t), dtype=bool)
        m[starts[i] : stop if last else starts[i + 1]] = True
        if not m.any():
            raise ConfigError(
                f"change_times: no output samples in the window [{tc:g}, {tn:g}); expected t (from "
                f"{t[0]:g} to {t[-1]:g} s) to hold each change time, and distinct change times",
                key="change_times",
            )
        yield i + 1, tc, tn, m


def _step_info_of_window(t: np.ndarray, e: np.ndarray, y_d: np.ndarray) -> StepInfo:
    """:func:`step_info` of ``y = e_1 + y_d`` from 0 to ``y_final = y_d`` at the last sample (module doc)."""
    return step_info(t, e + y_d, y_final=float(y_d[-1]))


def _window(
    index: int, tc: float, tn: float, t, e, m, band, u, W_hat_norm, V_hat_norm, q, M_r, y_d
) -> ChangeMetrics:
    """The metrics of the samples ``m`` of one window (module docstring), times from ``tc``."""
    aw = np.abs(e[m])
    cm = ChangeMetrics(
        index,
        tc,
        tn,
        settling_time(t[m], e[m], band, t_from=tc),
        float(np.nanmax(aw)) if np.isfinite(aw).any() else float("nan"),
        float(aw[-1]),
        float(aw[0]),
    )
    if u is not None:
        tw, uw = t[m], np.asarray(u, dtype=float)[m]
        cm.peak_abs_u, cm.rms_u, cm.total_variation_u = effort(tw, uw)
        span = float(tw[-1] - tw[0])
        cm.total_variation_u_per_s = cm.total_variation_u / span if span > 0 else None
        cm.u_ss, cm.peak_abs_du, cm.transient_energy_u = transient_effort(tw, uw)
    if W_hat_norm is not None:
        cm.W_hat_norm_drift = drift(np.asarray(W_hat_norm)[m])
    if V_hat_norm is not None:
        cm.V_hat_norm_drift = drift(np.asarray(V_hat_norm)[m])
    if q is not None:
        reads = [None] * len(q) if M_r is None else M_r
        for qk, Mk in zip(q, reads):
            qw = None if qk is None else np.asarray(qk)[m]
            cm.hidden_share.append(None if qw is None else float(np.mean(hidden_share(qw))))
            gain = None if qw is None else 1.0 if Mk is None else np.mean(w_path_gain(qw, np.asarray(Mk)[m]))
            cm.gain_factor.append(None if gain is None else float(gain))
    crit = integral_criteria(t[m], e[m], t_from=tc)
    cm.iae, cm.ise, cm.itae = crit.iae, crit.ise, crit.itae
    if y_d is not None:
        si = _step_info_of_window(t[m], e[m], y_d[m])
        cm.step_info_rise_time, cm.step_info_settling_time = si.rise_time, si.settling_time
        cm.step_info_overshoot, cm.step_info_undershoot = si.overshoot, si.undershoot
    return cm


def change_metrics(
    t,
    e1,
    change_times,
    band: float,
    t_end: float | None = None,
    *,
    u=None,
    W_hat_norm=None,
    V_hat_norm=None,
    q=None,
    M_r=None,
    y_d=None,
) -> list[ChangeMetrics]:
    """Per-change metrics of one trajectory.

    Parameters
    ----------
    t: ``(T,)`` non-decreasing output times (containing each change time: a window without a sample
    is refused, see the module docstring); e1: ``(T,)`` the tracking error;
    change_times: the abrupt changes; band: the absolute settling band; t_end: the end of the last
    window (default ``t[-1]``); u: ``(T,)`` the plant input (effort metrics); W_hat_norm, V_hat_norm:
    ``(T, n)`` the weight norms (drift metrics); q, M_r: per backstepping step the hidden outputs
    and the memory read ``(T, N)``, or ``None`` for a step without a network (without a memory):
    the hidden share and the W-path gain factor (1 without a memory read); y_d: ``(T,)`` the
    reference (the ``step_info_*`` metrics). The integral criteria need ``e1`` only.
    """
    t, e = _pair(t, e1, "e1")
    if y_d is not None:
        y_d = _pair(t, y_d, "y_d")[1]
    t_end = float(t[-1]) if t_end is None else float(t_end)
    return [
        _window(i, tc, tn, t, e, m, band, u, W_hat_norm, V_hat_norm, q, M_r, y_d)
        for i, tc, tn, m in _windows(t, change_times, t_end)
    ]


def startup_metrics(
    t, e1, change_times, band: float, *, u=None, W_hat_norm=None, V_hat_norm=None, q=None, M_r=None, y_d=None
) -> ChangeMetrics:
    """The metrics of the start-up window, ``[t[0], first change)`` (the whole run without changes),
    as :func:`change_metrics` gives them for a change window, with index 0 and ``t = t[0]``."""
    t, e = _pair(t, e1, "e1")
    if y_d is not None:
        y_d = _pair(t, y_d, "y_d")[1]
    times = sorted(float(c) for c in change_times if float(c) > t[0])
    tn = times[0] if times else float(t[-1])
    m = np.zeros(len(t), dtype=bool)
    m[: _starts(t, times[:1])[0] if times else len(t)] = True  # the same boundary as the first window's
    return _window(0, float(t[0]), tn, t, e, m, band, u, W_hat_norm, V_hat_norm, q, M_r, y_d)


def run_metrics(t, e1, change_times, *, u=None, W_hat_norm=None, V_hat_norm=None) -> dict:
    """Whole-run metrics: final ``|e_1|``, the peak ``|e_1|`` from the first change on (``None``
    without changes), ``steady_rms_error`` (the RMS of ``e_1`` over the run's last quarter, as
    :func:`effort` takes it of ``u``: the steady-state error, for example under sensor noise), and
    over the run the effort, the weight drift and ``iae``, ``ise``, ``itae`` (module docstring)."""
    t, e = _pair(t, e1, "e1")
    a = np.abs(e)
    out: dict = {"final_abs_error": float(a[-1])}
    changes = sorted(float(c) for c in change_times)
    after = t >= changes[0] - 1e-12 if changes else None
    out["peak_abs_error_after_first_change"] = (
        float(np.nanmax(a[after])) if changes and np.isfinite(a[after]).any() else None
    )
    last = t >= t[0] + 0.75 * (t[-1] - t[0]) - 1e-12
    out["steady_rms_error"] = effort(t[last], e[last])[1]
    half = t >= t[0] + 0.5 * (t[-1] - t[0]) - 1e-12
    if u is not None:
        out["peak_abs_u"], out["rms_u"], out["total_variation_u"] = effort(t, u)
        span = float(t[half][-1] - t[half][0])
        tv_half = effort(t[half], np.asarray(u, dtype=float)[half])[2]
        out["late_total_variation_u_per_s"] = tv_half / span if span > 0 else None
    for name, norms in (("W_hat_norm", W_hat_norm), ("V_hat_norm", V_hat_norm)):
        if norms is not None:
            out[f"{name}_drift"] = drift(norms)
            out[f"{name}_late_slope"] = slope(t[half], np.asarray(norms)[half]) if half.sum() >= 2 else None
    crit = integral_criteria(t, e)
    out["iae"], out["ise"], out["itae"] = crit.iae, crit.ise, crit.itae
    return out


def reduction(value: float | None, baseline: float | None) -> float | None:
    """Relative reduction ``1 - value / baseline`` (``None`` when either is missing or the baseline is 0)."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 1.0 - value / baseline

r"""Recovery and effort metrics after abrupt changes, per change window and for the whole run.

Windows (DESIGN.md): for a change at ``t_c`` the window runs to the next change (or the end of the
horizon; the last window includes its end sample). Per window:

* **settling time** -- the *last exit* from the band ``|e_1| <= band`` inside the window, measured
  from ``t_c``. The crossing between the last sample outside and the next one (inside) is found by
  linear interpolation of the **signed** ``e_1``, so a sign change between two samples is placed
  where ``e_1`` crosses the band's edge on the side it left from. ``0`` if ``|e_1|`` never leaves
  the band, ``None`` ("not settled") if it is still outside at the end of the window;
* **peak and final** ``|e_1|``;
* **control effort** (from the recorded ``u`` at the output times) -- peak ``|u|``; RMS ``u``,
  :math:`\sqrt{\int u^2 dt / (t_1 - t_0)}` with the trapezoidal rule; total variation
  :math:`\sum_i |u_{i+1} - u_i|`;
* **weight drift** -- the change of the norms ``||W_hat_k||_F`` and ``||V_hat_k||_F`` over the window
  (last sample less first), per backstepping step;
* **integral criteria** of ``e_1`` over the window's samples, with the trapezoidal rule and the time
  measured from the change: :math:`\mathrm{IAE} = \int |e_1| dt`, :math:`\mathrm{ISE} = \int e_1^2 dt`,
  :math:`\mathrm{ITAE} = \int (t - t_c) |e_1| dt`;
* **step-response characteristics** (given ``y_d``) -- :func:`step_info` of the output
  ``y = e_1 + y_d`` over the window, as python-control's ``step_info`` takes response data: the
  step starts from 0 and its final value is the reference at the window's last sample,
  ``y_final = y_d``. They are named ``step_info_*`` to keep them apart from the settling time above:
  ``step_info_settling_time`` uses step_info's band, 2 % of ``|y_final|`` (20 times the paper's
  0.1 %), and counts whole samples; ``step_info_rise_time`` is the 10 % to 90 % rise, 0 when the
  output is already past 90 % of ``y_d`` at the change (after a change of the plant under a
  constant reference); ``step_info_overshoot`` and ``step_info_undershoot`` are percentages of
  ``|y_final|``.

:func:`run_metrics` gives the same effort and drift figures and integral criteria (time from the
run's start) for the whole run, the peak ``|e_1|`` *after the first change* (the whole run's peak is
just ``|e_1(0)|`` in the paper's scenarios, so it tells nothing) and, given ``y_d``, the
step-response characteristics of the start, from ``t_0`` to the first change (the response of the
output to the reference from the initial state: a true step response for a constant ``y_d``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = [
    "ChangeMetrics",
    "WINDOW_SCALARS",
    "StepInfo",
    "IntegralCriteria",
    "settling_time",
    "step_info",
    "integral_criteria",
    "effort",
    "drift",
    "change_metrics",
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
    peak_abs_u: float | None = None
    rms_u: float | None = None
    total_variation_u: float | None = None
    W_hat_norm_drift: list = field(default_factory=list)
    V_hat_norm_drift: list = field(default_factory=list)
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

    All are ``None`` when ``A`` is 0 or not finite (python-control's NaN).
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
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if t.ndim != 1 or v.shape[:1] != t.shape or len(t) == 0:
        raise ValueError(
            f"t, {what}: expected a 1-D t and {what} with as many rows, got shapes {t.shape}, {v.shape}"
        )
    return t, v


def settling_time(t, e, band: float) -> float | None:
    """Last exit from ``|e| <= band`` measured from ``t[0]``, on the signed ``e`` (module docstring).

    Parameters
    ----------
    t: ``(T,)`` increasing sample times of one window; e: ``(T,)`` the signed ``e_1``; band: > 0.
    """
    t, e = _pair(t, e, "e")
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
    return float(t[last] + min(max(frac, 0.0), 1.0) * (t[last + 1] - t[last]) - t[0])


def _trapezoid(t: np.ndarray, v: np.ndarray) -> float:
    return float(np.sum((v[1:] + v[:-1]) * np.diff(t)) / 2) if len(t) > 1 else 0.0


def integral_criteria(t, e) -> IntegralCriteria:
    """IAE, ISE and ITAE of ``e`` ``(T,)`` at increasing times ``t`` ``(T,)``, the time of ITAE from
    ``t[0]`` (:class:`IntegralCriteria`); all 0 for one sample."""
    t, e = _pair(t, e, "e")
    if e.ndim != 1:
        raise ValueError(f"e: expected a 1-D array, got shape {e.shape}")
    a = np.abs(e)
    return IntegralCriteria(_trapezoid(t, a), _trapezoid(t, e * e), _trapezoid(t, (t - t[0]) * a))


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
    s_max, s_min = float(np.nanmax(sgn * s)), float(np.nanmin(sgn * s))
    k_peak = int(np.nanargmax(np.abs(s)))
    return StepInfo(
        rise_time=rise,
        settling_time=settling,
        settling_min=None if after is None else float(min(np.nanmin(after), y_final)),
        settling_max=None if after is None else float(max(np.nanmax(after), y_final)),
        overshoot=100.0 * max(0.0, s_max - abs(A)) / abs(A),
        undershoot=100.0 * max(0.0, -s_min) / abs(A),
        peak=float(abs(s[k_peak])),
        peak_time=float(tau[k_peak]),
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


def drift(norms) -> list[float]:
    """The change of each column of ``norms`` ``(T, n)`` from its first sample to its last."""
    norms = np.asarray(norms, dtype=float)
    if norms.ndim != 2 or len(norms) == 0:
        raise ValueError(f"norms: expected a (T, n) array, got shape {norms.shape}")
    return [float(v) for v in norms[-1] - norms[0]]


def _windows(t: np.ndarray, change_times, t_end: float):
    """``(index, t_c, t_next, mask)`` of each change window."""
    times = sorted(float(c) for c in change_times)
    for i, tc in enumerate(times):
        last = i + 1 == len(times)
        tn = t_end if last else times[i + 1]
        m = (t >= tc - 1e-12) & ((t <= tn + 1e-12) if last else (t < tn - 1e-12))
        if not m.any():
            raise ValueError(f"change_times: no output samples in the window [{tc:g}, {tn:g})")
        yield i + 1, tc, tn, m


def _step_info_of_window(t: np.ndarray, e: np.ndarray, y_d: np.ndarray) -> StepInfo:
    """:func:`step_info` of ``y = e_1 + y_d`` from 0 to ``y_final = y_d`` at the last sample (module doc)."""
    return step_info(t, e + y_d, y_final=float(y_d[-1]))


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
    y_d=None,
) -> list[ChangeMetrics]:
    """Per-change metrics of one trajectory.

    Parameters
    ----------
    t: ``(T,)`` output times (containing each change time); e1: ``(T,)`` the tracking error;
    change_times: the abrupt changes; band: the absolute settling band; t_end: the end of the last
    window (default ``t[-1]``); u: ``(T,)`` the plant input (effort metrics); W_hat_norm, V_hat_norm:
    ``(T, n)`` the weight norms (drift metrics); y_d: ``(T,)`` the reference (the ``step_info_*``
    metrics). The integral criteria need ``e1`` only.
    """
    t, e = _pair(t, e1, "e1")
    if y_d is not None:
        y_d = _pair(t, y_d, "y_d")[1]
    t_end = float(t[-1]) if t_end is None else float(t_end)
    a = np.abs(e)
    out = []
    for i, tc, tn, m in _windows(t, change_times, t_end):
        aw = a[m]
        cm = ChangeMetrics(
            i,
            tc,
            tn,
            settling_time(t[m], e[m], band),
            float(np.nanmax(aw)) if np.isfinite(aw).any() else float("nan"),
            float(aw[-1]),
        )
        if u is not None:
            cm.peak_abs_u, cm.rms_u, cm.total_variation_u = effort(t[m], np.asarray(u, dtype=float)[m])
        if W_hat_norm is not None:
            cm.W_hat_norm_drift = drift(np.asarray(W_hat_norm)[m])
        if V_hat_norm is not None:
            cm.V_hat_norm_drift = drift(np.asarray(V_hat_norm)[m])
        crit = integral_criteria(t[m], e[m])
        cm.iae, cm.ise, cm.itae = crit.iae, crit.ise, crit.itae
        if y_d is not None:
            si = _step_info_of_window(t[m], e[m], y_d[m])
            cm.step_info_rise_time, cm.step_info_settling_time = si.rise_time, si.settling_time
            cm.step_info_overshoot, cm.step_info_undershoot = si.overshoot, si.undershoot
        out.append(cm)
    return out


def run_metrics(t, e1, change_times, *, u=None, W_hat_norm=None, V_hat_norm=None, y_d=None) -> dict:
    """Whole-run metrics: final ``|e_1|``, the peak ``|e_1|`` from the first change on (``None``
    without changes), ``steady_rms_error`` (the RMS of ``e_1`` over the run's last quarter, as
    :func:`effort` takes it of ``u``: the steady-state error, for example under sensor noise), over
    the run the effort, the weight drift and ``iae``, ``ise``, ``itae``, and given ``y_d`` the
    ``start_step_info`` (a :meth:`StepInfo.as_dict`) of ``y`` from ``t[0]`` to the first change, or
    over the run without one (module docstring)."""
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
    if u is not None:
        out["peak_abs_u"], out["rms_u"], out["total_variation_u"] = effort(t, u)
    if W_hat_norm is not None:
        out["W_hat_norm_drift"] = drift(W_hat_norm)
    if V_hat_norm is not None:
        out["V_hat_norm_drift"] = drift(V_hat_norm)
    crit = integral_criteria(t, e)
    out["iae"], out["ise"], out["itae"] = crit.iae, crit.ise, crit.itae
    if y_d is not None:
        y_d = _pair(t, y_d, "y_d")[1]
        later = [c for c in changes if c > t[0] + 1e-12]
        start = t < later[0] - 1e-12 if later else np.ones(len(t), bool)
        out["start_step_info"] = _step_info_of_window(t[start], e[start], y_d[start]).as_dict()
    return out


def reduction(value: float | None, baseline: float | None) -> float | None:
    """Relative reduction ``1 - value / baseline`` (``None`` when either is missing or the baseline is 0)."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 1.0 - value / baseline

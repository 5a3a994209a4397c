r"""Recovery and effort metrics after abrupt changes, per change window and for the whole run.

Windows (the paper's settling time as read in ``docs/paper.md``): for a change at ``t_c`` the
window runs to the next change (or the end of the horizon; the last window includes its end
sample). Per window:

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
  (last sample less first), per backstepping step.

:func:`run_metrics` gives the same effort and drift figures for the whole run, and the peak
``|e_1|`` *after the first change* (the whole run's peak is just ``|e_1(0)|`` in the paper's
scenarios, so it tells nothing).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["ChangeMetrics", "settling_time", "effort", "drift", "change_metrics", "run_metrics", "reduction"]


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

    def as_dict(self) -> dict:
        return asdict(self)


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


def change_metrics(
    t, e1, change_times, band: float, t_end: float | None = None, *, u=None, W_hat_norm=None, V_hat_norm=None
) -> list[ChangeMetrics]:
    """Per-change metrics of one trajectory.

    Parameters
    ----------
    t: ``(T,)`` output times (containing each change time); e1: ``(T,)`` the tracking error;
        change_times: the abrupt changes; band: the absolute settling band; t_end: the end of the last
        window (default ``t[-1]``); u: ``(T,)`` the plant input (effort metrics); W_hat_norm, V_hat_norm:
        ``(T, n)`` the weight norms (drift metrics).
    """
    t, e = _pair(t, e1, "e1")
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
        out.append(cm)
    return out


def run_metrics(t, e1, change_times, *, u=None, W_hat_norm=None, V_hat_norm=None) -> dict:
    """Whole-run metrics: final ``|e_1|``, the peak ``|e_1|`` from the first change on (``None``
    without changes), ``steady_rms_error`` (the RMS of ``e_1`` over the run's last quarter, as
    :func:`effort` takes it of ``u``: the steady-state error, for example under sensor noise), and
    over the run the effort and the weight drift (module docstring)."""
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
    return out


def reduction(value: float | None, baseline: float | None) -> float | None:
    """Relative reduction ``1 - value / baseline`` (``None`` when either is missing or the baseline is 0)."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 1.0 - value / baseline

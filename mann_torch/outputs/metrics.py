r"""Recovery metrics after abrupt changes: settling time, peak deviation, final error.

Settling time (DESIGN.md): for a change at ``t_c`` the window runs to the next change
(or the end of the horizon). The settling time is the *last exit* from the band
``|e_1| <= band`` inside that window, measured from ``t_c``; the crossing is located by
linear interpolation of ``|e_1|`` between the last sample outside and the next sample
inside. It is ``0`` if ``|e_1|`` never leaves the band and ``None`` ("not settled") if
``|e_1|`` is still outside at the end of the window.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["ChangeMetrics", "settling_time", "change_metrics", "reduction"]


@dataclass
class ChangeMetrics:
    """Metrics of the window after one change (times in seconds)."""

    index: int
    t: float
    t_next: float
    settling_time: float | None
    peak_abs_error: float
    final_abs_error: float

    def as_dict(self) -> dict:
        return asdict(self)


def settling_time(t: np.ndarray, abs_e: np.ndarray, band: float) -> float | None:
    """Last exit from ``abs_e <= band`` measured from ``t[0]`` (see the module docstring).

    Parameters
    ----------
    t: ``(T,)`` increasing sample times of one window; abs_e: ``(T,)`` ``|e_1|``; band: > 0.
    """
    t = np.asarray(t, dtype=float)
    a = np.asarray(abs_e, dtype=float)
    if t.ndim != 1 or a.shape != t.shape or len(t) == 0:
        raise ValueError(
            f"t, abs_e: expected two 1-D arrays of the same length, got shapes {t.shape}, {a.shape}"
        )
    if not band > 0:
        raise ValueError(f"band: expected a value > 0, got {band!r}")
    outside = ~(a <= band)  # NaN counts as outside
    if not outside.any():
        return 0.0
    last = int(np.nonzero(outside)[0][-1])
    if last == len(t) - 1:
        return None
    a0, a1 = a[last], a[last + 1]
    frac = (a0 - band) / (a0 - a1) if np.isfinite(a0) and a0 != a1 else 0.0
    return float(t[last] + frac * (t[last + 1] - t[last]) - t[0])


def change_metrics(
    t: np.ndarray, e1: np.ndarray, change_times, band: float, t_end: float | None = None
) -> list[ChangeMetrics]:
    """Per-change metrics of one trajectory.

    Parameters
    ----------
    t: ``(T,)`` output times (containing each change time); e1: ``(T,)`` tracking error;
    change_times: the abrupt changes; band: absolute settling band; t_end: end of the last window.
    """
    t = np.asarray(t, dtype=float)
    a = np.abs(np.asarray(e1, dtype=float))
    t_end = float(t[-1]) if t_end is None else float(t_end)
    times = sorted(float(c) for c in change_times)
    out = []
    for i, tc in enumerate(times):
        tn = times[i + 1] if i + 1 < len(times) else t_end
        last = i + 1 == len(times)
        m = (t >= tc - 1e-12) & ((t <= tn + 1e-12) if last else (t < tn - 1e-12))
        if not m.any():
            raise ValueError(f"change_times: no output samples in the window [{tc:g}, {tn:g})")
        tw, aw = t[m], a[m]
        out.append(
            ChangeMetrics(
                i + 1,
                tc,
                tn,
                settling_time(tw, aw, band),
                float(np.nanmax(aw)) if np.isfinite(aw).any() else float("nan"),
                float(aw[-1]),
            )
        )
    return out


def reduction(value: float | None, baseline: float | None) -> float | None:
    """Relative reduction ``1 - value / baseline`` (``None`` when either is missing or the baseline is 0)."""
    if value is None or baseline is None or baseline == 0:
        return None
    return 1.0 - value / baseline

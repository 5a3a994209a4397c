"""Markdown tables of recovery metrics, with the reduction relative to a baseline and the paper's values.

A controller whose solve failed keeps its row: the changes it solved through show their
settling times, the change during which it failed says ``failed at t = ...``, later ones
a dash; a list of the failures (one line each) follows the table.
"""

from __future__ import annotations

from collections.abc import Mapping

from .metrics import reduction

__all__ = ["settling_table", "effort_table", "criteria_table", "regime_table", "fmt_time", "failure_lines"]


def fmt_time(v: float | None) -> str:
    return "not settled" if v is None else f"{v:.2f}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.0f}%"


def _num(v, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def failure_lines(metrics: Mapping) -> list[str]:
    """One line per failed controller (``name: failed at t = ... (component): reason``) and per
    failed output (``metrics["output_errors"]``)."""
    lines = []
    for name, m in metrics.get("controllers", {}).items():
        if m.get("status") == "ok":
            continue
        where = _when(m)
        if m.get("component"):
            where += f" ({m['component']})"
        stage = " in the metrics" if m.get("stage") == "metrics" else ""
        lines.append(f"controller {name!r} failed{stage}{where}: {m.get('message', 'no message')}")
    lines += [f"output failed: {e}" for e in metrics.get("output_errors", [])]
    return lines


def _when(m: Mapping) -> str:
    """`` at t = ...`` or `` in [a, b] s`` for a failed controller's metrics, or ``""``."""
    if m.get("t_bad") is not None:
        return f" at t = {m['t_bad']:g} s"
    if m.get("t_interval"):
        return " in [{:g}, {:g}] s".format(*m["t_interval"])
    return f" at t = {m['t_failed']:g} s" if m.get("t_failed") is not None else ""


def _failed_cells(m: Mapping, n_changes: int) -> list[str]:
    """The per-change cells of a failed controller's row."""
    cells, marked = [], False
    for ch in m.get("changes", [])[:n_changes]:
        if not ch.get("incomplete"):
            cells.append(fmt_time(ch["settling_time"]))
        elif not marked:
            cells.append("failed" + _when(m))
            marked = True
        else:
            cells.append("–")
    while len(cells) < n_changes:
        cells.append("–" if marked else "failed" + _when(m))
        marked = True
    return cells


def settling_table(metrics: Mapping, *, baseline: str = "nn", paper: Mapping[str, list] | None = None) -> str:
    """A Markdown table: one row per controller, per change the settling time (s), the reduction
    relative to ``baseline`` and, where given, the paper's value beside it; failed controllers
    marked (module docstring) and listed below the table.

    Parameters
    ----------
    metrics: the ``metrics.json`` mapping (``{"controllers": {name: {"changes": [...]}},
        "change_times": [...]}``; ``band`` may be missing or ``None`` when no controller was solved).
    paper: ``{controller: [settling time per change or None]}``.
    """
    ctrls = metrics["controllers"]
    times = metrics.get("change_times", [])
    paper = paper or {}
    head = (
        ["controller"]
        + [f"change {i + 1} (t = {t:g} s)" for i, t in enumerate(times)]
        + ["peak abs e_1", "final abs e_1"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    base = ctrls.get(baseline)
    base_ok = base is not None and base.get("status") == "ok"
    for name, m in ctrls.items():
        label = name + (f" ({m['label']})" if m.get("label") else "")
        label = label.replace("|", "\\|")  # a label's '|' would end the cell
        if m.get("status") != "ok":
            tail = ["–", "–"] if times else ["failed", "–"]
            lines.append(f"| {label} | " + " | ".join(_failed_cells(m, len(times)) + tail) + " |")
            continue
        cells = [label]
        for i, ch in enumerate(m["changes"]):
            s = fmt_time(ch["settling_time"])
            if base_ok and name != baseline:
                r = reduction(ch["settling_time"], base["changes"][i]["settling_time"])
                s += f" ({_pct(r)})"
            pv = paper.get(name)
            if pv is not None and i < len(pv) and pv[i] is not None:
                s += f" [paper {pv[i]:.2f}]"
            cells.append(s)
        peaks = [c["peak_abs_error"] for c in m["changes"] if c.get("peak_abs_error") is not None]
        cells.append(_num(max(peaks), ".3g") if peaks else "–")
        cells.append(_num(m.get("final_abs_error"), ".2g"))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    band = metrics.get("band")
    band_s = "not known" if band is None else f"{band:.3g}"
    lines.append(
        f"Settling times in seconds after each change (band |e_1| <= {band_s}); "
        f"in parentheses the reduction relative to `{baseline}`; in brackets the paper's value."
    )
    fails = failure_lines(metrics)
    if fails:
        lines += ["", "Failures:", ""] + [f"- {f}" for f in fails]
    notes = metrics.get("notes") or []
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _drift_cell(v) -> str:
    return "–" if not v else ", ".join(f"{d:+.3g}" for d in v)


def effort_table(metrics: Mapping) -> str:
    """A Markdown table of the whole run's control effort and weight drift, one row per controller
    that finished: peak ``|u|``, RMS ``u``, total variation of ``u``, the peak ``|e_1|`` after the
    first change and the change of ``||W_hat_k||_F``, ``||V_hat_k||_F`` (k = 1..n) over the run
    (:func:`~mann_torch.outputs.metrics.run_metrics`); ``""`` if no controller finished."""
    rows = [(n, m) for n, m in metrics["controllers"].items() if m.get("status") == "ok" and "rms_u" in m]
    if not rows:
        return ""
    head = [
        "controller",
        "peak abs u",
        "RMS u",
        "total variation u",
        "peak abs e_1 after change 1",
        "drift of norm W_hat_k",
        "drift of norm V_hat_k",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in rows:
        cells = [
            name.replace("|", "\\|"),
            _num(m["peak_abs_u"], ".4g"),
            _num(m["rms_u"], ".4g"),
            _num(m["total_variation_u"], ".4g"),
            _num(m.get("peak_abs_error_after_first_change"), ".3g"),
            _drift_cell(m.get("W_hat_norm_drift")),
            _drift_cell(m.get("V_hat_norm_drift")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Over the whole run: RMS u is the square root of the mean of u^2 (trapezoidal rule); "
        "the drifts are the last minus the first Frobenius norm, per backstepping step k = 1..n.",
    ]
    return "\n".join(lines) + "\n"


def criteria_table(metrics: Mapping) -> str:
    """A Markdown table of the integral criteria and step-response characteristics of every change
    window, one row per controller that finished and change: IAE, ISE, ITAE of ``e_1``, and the
    ``step_info_*`` rise time, settling time (2 % band), overshoot and undershoot of ``y``
    (:func:`~mann_torch.outputs.metrics.change_metrics`); ``""`` if no window carries them."""
    rows = [
        (name, c)
        for name, m in metrics["controllers"].items()
        if m.get("status") == "ok"
        for c in m.get("changes", [])
        if "iae" in c
    ]
    if not rows:
        return ""
    head = [
        "controller",
        "change",
        "IAE",
        "ISE",
        "ITAE",
        "rise time (s)",
        "settling time, 2 % (s)",
        "overshoot (%)",
        "undershoot (%)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, c in rows:
        st = c.get("step_info_settling_time")
        settle = "–" if c.get("step_info_rise_time") is None and st is None else fmt_time(st)
        cells = [
            name.replace("|", "\\|"),
            f"{c['index']} (t = {c['t']:g} s)",
            _num(c["iae"], ".3g"),
            _num(c.get("ise"), ".3g"),
            _num(c.get("itae"), ".3g"),
            _num(c.get("step_info_rise_time"), ".2f"),
            settle,
            _num(c.get("step_info_overshoot"), ".3g"),
            _num(c.get("step_info_undershoot"), ".3g"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "IAE, ISE and ITAE: the integrals of |e_1|, e_1^2 and (t - t_change) |e_1| over each change window "
        "(trapezoidal rule). Rise time, settling time, overshoot and undershoot: python-control's "
        "step_info of y over the window, from 0 to the reference at the window's end; its settling band "
        "is 2 % of |y_d|, not the band of the settling table, and the rise time is 0 where y is already "
        "past 90 % of y_d at the change.",
    ]
    return "\n".join(lines) + "\n"


def regime_table(metrics: Mapping) -> str:
    """A Markdown table of a recurring-regime run: per controller that finished and regime, the
    settling time after each entry into it (``visit`` 2, 3, ... for regime 0, whose first visit is
    the start; 1, 2, ... for the others), from the change entries' ``regime``, ``level`` and
    ``visit`` keys (:func:`~mann_torch.runner.experiment.tag_regimes`); ``""`` without them."""
    rows = {}
    for name, m in metrics["controllers"].items():
        if m.get("status") != "ok":
            continue
        for c in m.get("changes", []):
            if "visit" in c:
                rows.setdefault((name, c["regime"], c["level"]), {})[c["visit"]] = c["settling_time"]
    if not rows:
        return ""
    visits = sorted({v for r in rows.values() for v in r})
    head = ["controller", "regime (level)"] + [f"visit {v}" for v in visits]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (name, r, level), st in sorted(
        rows.items(), key=lambda kv: (list(metrics["controllers"]).index(kv[0][0]), kv[0][1])
    ):
        cells = [name.replace("|", "\\|"), f"{r} ({level:g})"]
        cells += [fmt_time(st[v]) if v in st else "–" for v in visits]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Settling time in seconds after entering the regime, by visit (the run starts in regime 0).",
    ]
    return "\n".join(lines) + "\n"

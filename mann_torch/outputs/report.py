"""Markdown tables of recovery metrics, with the reduction relative to a baseline and the paper's values."""

from __future__ import annotations

from collections.abc import Mapping

from .metrics import reduction

__all__ = ["settling_table", "fmt_time"]


def fmt_time(v: float | None) -> str:
    return "not settled" if v is None else f"{v:.2f}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.0f}%"


def settling_table(metrics: Mapping, *, baseline: str = "nn", paper: Mapping[str, list] | None = None) -> str:
    """A Markdown table: one row per controller, per change the settling time (s), the reduction
    relative to ``baseline`` and, where given, the paper's value beside it.

    Parameters
    ----------
    metrics: the ``metrics.json`` mapping (``{"controllers": {name: {"changes": [...]}}, "change_times": [...]}``).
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
    for name, m in ctrls.items():
        if m.get("status") != "ok":
            lines.append(
                f"| {name} | " + " | ".join(["failed"] * len(times)) + f" | – | {m.get('message', '')[:60]} |"
            )
            continue
        cells = [name + (f" ({m['label']})" if m.get("label") else "")]
        for i, ch in enumerate(m["changes"]):
            s = fmt_time(ch["settling_time"])
            if base is not None and name != baseline and base.get("status") == "ok":
                r = reduction(ch["settling_time"], base["changes"][i]["settling_time"])
                s += f" ({_pct(r)})"
            pv = paper.get(name)
            if pv is not None and i < len(pv) and pv[i] is not None:
                s += f" [paper {pv[i]:.2f}]"
            cells.append(s)
        cells.append(f"{max(c['peak_abs_error'] for c in m['changes']):.3g}" if m["changes"] else "–")
        cells.append(f"{m['final_abs_error']:.2g}")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"Settling times in seconds after each change (band |e_1| <= {metrics.get('band', float('nan')):.3g}); "
        f"in parentheses the reduction relative to `{baseline}`; in brackets the paper's value."
    )
    return "\n".join(lines) + "\n"

r"""Study analyses: the rows of a sweep in, flat rows (``study.csv``) and Markdown tables out.

Each analysis is two functions, so that the tables can be rendered again from the committed flat
rows (docs/studies/, checked by a test) without solving anything:

* ``extract(spec, keys, rows) -> flat``: the sweep's rows (one per point and controller, with the
  controller's ``memory`` mode and merged ``constants`` attached by the study runner) to the flat
  rows the tables are made of (the swept values under ``swept``);
* ``render(spec, keys, flat) -> lines``: those flat rows to Markdown (deterministic: every interval
  comes from a seeded bootstrap, :mod:`~mann_torch.outputs.stats`).

``spec`` is the study section (``change``, ``seed_key``, ``baseline``, ``margin``, ...); ``keys``
the swept keys. Figures are drawn by :func:`figures` from the same flat rows.

**Equivalent gain** (``kind: equivalent_gain``, docs/studies/equivalent_gain.md). For every memory
point (a controller with a memory read, nominal gain ``C_w = C_v``), the settling time after change
``change`` is matched on the curve of the baseline NN's settling time against its gain
``C_w = C_v = g`` (the ``baseline`` controllers, with the same values of every other swept key:
``K``, ``N``, seed, initialisation): piecewise linear in ``log g`` and ``log T``. The gain where the
two are equal, over the memory point's ``C_w``, is its **equivalent gain factor** ``gamma_eq``.
It is compared with three predictions: ``1 + c_w`` (the memory read's steady state ``c_w q`` taken
as a gain on the whole network), ``1 + c_w rho`` (``rho`` the hidden outputs' share of
``||sigma_hat||^2``, mean over the steps) and the W-path factors ``gamma_k`` measured in the run
(:func:`~mann_torch.outputs.metrics.w_path_gain`); and the memory's settling time with the NN's at
each predicted gain, as an equivalence test within ``margin``.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .stats import cluster_bootstrap, equivalence, fmt_interval

__all__ = ["ANALYSES", "figures", "md_table", "read_study_csv"]


def _cell(text: str):
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    if text.startswith("["):
        return json.loads(text)
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def read_study_csv(path: str | Path) -> list[dict]:
    """The flat rows of a ``study.csv`` with their types back (numbers, booleans, lists, ``None`` for an
    empty cell: a value that was ``None`` or a column the row did not have)."""
    with open(path, newline="") as fh:
        return [{k: _cell(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def md_table(head: Sequence[str], body: Sequence[Sequence]) -> list[str]:
    """A Markdown table."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + [
        "| " + " | ".join(str(c) for c in r) + " |" for r in body
    ]


def _finite(v) -> bool:
    return v is not None and not isinstance(v, str) and math.isfinite(float(v))


def _ok(rows):
    return [r for r in rows if r.get("status") == "ok"]


# -- equivalent gain ------------------------------------------------------------------------------
def _interp_loglog(xs: np.ndarray, ys: np.ndarray, x: float) -> float | None:
    """``y(x)`` piecewise linear in ``log x``, ``log y`` over sorted ``xs``; ``None`` outside."""
    if not (xs[0] <= x <= xs[-1]):
        return None
    return float(np.exp(np.interp(math.log(x), np.log(xs), np.log(ys))))


def _inverse_loglog(xs: np.ndarray, ys: np.ndarray, y: float) -> tuple[float | None, int | None, str]:
    """The smallest ``x`` with ``y(x) = y`` on the piecewise log-log curve, the index ``j`` of its
    bracket ``[xs[j], xs[j + 1]]`` and ``""``; or ``None, None`` and ``"below"`` (the curve is above
    ``y`` everywhere: a larger gain than the grid's would be needed) or ``"above"`` (a smaller one)."""
    ly, target = np.log(ys), math.log(y)
    for j in range(len(xs) - 1):
        a, b = ly[j], ly[j + 1]
        if a == target:
            return float(xs[j]), j, ""
        if (a - target) * (b - target) < 0:
            f = (a - target) / (a - b)
            return float(math.exp(math.log(xs[j]) + f * (math.log(xs[j + 1]) - math.log(xs[j])))), j, ""
    if ly[-1] == target:
        return float(xs[-1]), len(xs) - 2, ""
    return None, None, "below" if ly.min() > target else "above"


def _crossings(ys: np.ndarray, y: float) -> int:
    """How many brackets of the curve ``ys`` reach ``y``: more than one where the NN's settling time
    is not monotone in its gain (it falls, then rises again at high gains), so that the match
    :func:`_inverse_loglog` takes, the smallest gain, is one of several."""
    d = np.asarray(ys, dtype=float) - y
    return int(np.sum((d[:-1] * d[1:] < 0) | (d[:-1] == 0)) + (d[-1] == 0))


def _matched(spec, keys: Sequence[str]) -> list[str]:
    """The swept keys a memory point and its baseline curve share (all but the study's
    ``gain_keys``: the gains, the curve's abscissa, and constants the baseline does not use)."""
    return [k for k in keys if k not in spec.gain_keys]


def _curves(
    spec, rows, keys, baseline, change: int, fields: Sequence[str]
) -> dict[tuple, dict[str, np.ndarray]]:
    """Per matching key, the baseline's ``gain`` and ``fields`` of change ``change`` (0: start-up),
    sorted by gain, one entry per distinct gain, only gains where the settling time exists."""
    match = _matched(spec, keys)
    pts: dict[tuple, dict[float, list]] = {}
    for r in _ok(rows):
        if r["controller"] not in baseline:
            continue
        w = r["startup"] if change == 0 else r["changes"][change - 1]
        vals = [w.get(f) for f in fields]
        if not all(_finite(v) and float(v) > 0 for v in vals):
            continue
        pts.setdefault(tuple(_key(_swept(r, k)) for k in match), {})[float(r["constants"]["C_w"])] = vals
    out = {}
    for key, by_gain in pts.items():
        gains = np.array(sorted(by_gain))
        out[key] = {
            "gain": gains,
            **{f: np.array([by_gain[g][i] for g in gains]) for i, f in enumerate(fields)},
        }
    return out


def _swept(r: dict, key: str):
    """Row ``r``'s value of the swept ``key`` (from ``r["swept"]``, which the study runner attaches:
    a swept key may share its name with a metric, as ``changes`` does)."""
    return r["swept"][key] if "swept" in r else r.get(key)


def _key(v):
    return tuple(v) if isinstance(v, list) else v


def _baseline(spec, rows) -> set[str]:
    if spec.baseline:
        return set(spec.baseline)
    return {r["controller"] for r in rows if r.get("memory") == "off"}


EFFORTS = ("settling_time", "peak_abs_du", "transient_energy_u")


def _gain_extract(spec, keys: Sequence[str], rows: list[dict]) -> list[dict]:
    baseline = _baseline(spec, rows)
    match = _matched(spec, keys)
    windows = {spec.change: "change", 0: "startup"}
    curves = {w: _curves(spec, rows, keys, baseline, w, EFFORTS) for w in windows}
    flat = []
    for r in rows:
        if r["controller"] in baseline or r.get("memory") == "off":
            continue
        c = r["constants"]
        base = {
            "row": "memory",
            "family": r["controller"],
            "point": r["point"],
            **{k: _swept(r, k) for k in keys},
            "C_w": c["C_w"],
            "C_v": c["C_v"],
            "c_w": c["c_w"],
            "K": c["K"],
            "N": c["N"],
            "status": r.get("status"),
        }
        if r.get("status") != "ok":
            flat.append(base)
            continue
        key = tuple(_key(_swept(r, k)) for k in match)
        for w, prefix in windows.items():
            win = r["startup"] if w == 0 else r["changes"][w - 1]
            T = win.get("settling_time")
            share = [v for v in win.get("hidden_share") or [] if v is not None]
            gains = [v for v in win.get("gain_factor") or [] if v is not None]
            out = {
                f"{prefix}_settling_time": T,
                f"{prefix}_peak_abs_du": win.get("peak_abs_du"),
                f"{prefix}_transient_energy_u": win.get("transient_energy_u"),
                f"{prefix}_rho": float(np.mean(share)) if share else None,
                **{f"{prefix}_gamma_w_{k + 1}": g for k, g in enumerate(gains)},
                f"{prefix}_gamma_w_mean": float(np.mean(gains)) if gains else None,
            }
            base.update(out)
            curve = curves[w].get(key)
            if curve is None or len(curve["gain"]) < 2 or c["C_w"] != c["C_v"]:
                base[f"{prefix}_gamma_eq_censored"] = "no baseline curve"
                continue
            if _finite(T) and T > 0:
                g_eq, j, cens = _inverse_loglog(curve["gain"], curve["settling_time"], T)
                base[f"{prefix}_gamma_eq"] = None if g_eq is None else g_eq / c["C_w"]
                base[f"{prefix}_gamma_eq_censored"] = cens or None
                base[f"{prefix}_crossings"] = _crossings(curve["settling_time"], T)
                if j is not None:  # the bracket, and whether the curve falls all the way to it
                    base[f"{prefix}_bracket_low"] = float(curve["gain"][j])
                    base[f"{prefix}_bracket_high"] = float(curve["gain"][j + 1])
                    base[f"{prefix}_nn_monotone"] = bool(np.all(np.diff(curve["settling_time"][: j + 2]) < 0))
            predictions = {
                "naive": 1 + c["c_w"],
                "rho": None if out[f"{prefix}_rho"] is None else 1 + c["c_w"] * out[f"{prefix}_rho"],
                "w_1": out.get(f"{prefix}_gamma_w_1"),
                "w_mean": out[f"{prefix}_gamma_w_mean"],
            }
            for name, gamma in predictions.items():
                if gamma is None:
                    continue
                for f in EFFORTS:
                    mine = win.get(f)
                    theirs = _interp_loglog(curve["gain"], curve[f], gamma * c["C_w"])
                    ok = _finite(mine) and mine > 0 and theirs is not None
                    base[f"{prefix}_{f}_ratio_{name}"] = mine / theirs if ok else None
        flat.append(base)
    # the baseline curves themselves: each distinct gain once, with its settling time after the change
    # and the error of predicting it from its two neighbours (the interpolation's error, at twice the span)
    for key, curve in curves[spec.change].items():
        g, T = curve["gain"], curve["settling_time"]
        for j in range(len(g)):
            loo = None
            if 0 < j < len(g) - 1:
                loo = _interp_loglog(g[[j - 1, j + 1]], T[[j - 1, j + 1]], float(g[j])) / T[j] - 1
            flat.append(
                {
                    "row": "baseline",
                    **dict(zip(match, key)),
                    "C_w": float(g[j]),
                    "change_settling_time": float(T[j]),
                    "loo_error": loo,
                }
            )
    return flat


def _seed(spec, f) -> object:
    return f.get(spec.seed_key)


def _stat(spec, sub, field, *, level=0.95):
    vals = [(f[field], _seed(spec, f)) for f in sub if _finite(f.get(field))]
    if not vals:
        return None
    return cluster_bootstrap([v for v, _ in vals], [s for _, s in vals], np.median, level=level)


def _gain_render(spec, keys: Sequence[str], flat: list[dict]) -> list[str]:
    mem = [f for f in flat if f.get("row") == "memory"]
    ok = [f for f in mem if f.get("status") == "ok"]
    families = list(dict.fromkeys(f["family"] for f in mem))
    k, m = spec.change, spec.margin
    lines = [
        f"Every memory point against the baseline NN's settling-time curve over its gain C_w = C_v "
        f"(the same {', '.join(_matched(spec, keys))}), after change {k}. "
        f"Medians over the points with 95% cluster-bootstrap intervals over `{spec.seed_key}`; "
        f"equivalence: the 90% interval of the median ratio inside 1 ± {m:g} (two one-sided tests at 5%).",
        "",
        f"### The equivalent gain factor gamma_eq after change {k}",
        "",
        "gamma_eq: the NN's gain at which it settles as fast as the memory point, over the point's C_w. "
        "Predictions: 1 + c_w; 1 + c_w rho (rho: hidden outputs' share of the squared sigma_hat norm, "
        "mean over the steps); gamma_1 and the steps' mean of gamma_k (the W-law's rate of moving h_hat_k "
        "with the memory's read over the rate without it, measured in the run).",
        "",
    ]
    body = []
    for fam in families:
        sub = [f for f in ok if f["family"] == fam]
        have = [f for f in sub if _finite(f.get("change_gamma_eq"))]
        cens = {c: sum(1 for f in sub if f.get("change_gamma_eq_censored") == c) for c in ("below", "above")}
        unsettled = sum(1 for f in sub if not _finite(f.get("change_settling_time")))
        once = [
            {**f, "eq_over_w1": f["change_gamma_eq"] / f["change_gamma_w_1"]}
            for f in have
            if f.get("change_crossings") == 1 and _finite(f.get("change_gamma_w_1"))
        ]
        ratios = {}
        for name in ("naive", "rho", "w_1", "w_mean"):
            vals = []
            for f in have:
                pred = {
                    "naive": 1 + f["c_w"],
                    "rho": None if not _finite(f.get("change_rho")) else 1 + f["c_w"] * f["change_rho"],
                    "w_1": f.get("change_gamma_w_1"),
                    "w_mean": f.get("change_gamma_w_mean"),
                }[name]
                if _finite(pred):
                    vals.append((f["change_gamma_eq"] / pred, _seed(spec, f)))
            ratios[name] = (
                cluster_bootstrap([v for v, _ in vals], [s for _, s in vals], np.median) if vals else None
            )
        body.append(
            [
                fam,
                f"{len(have)} of {sum(1 for f in mem if f['family'] == fam)}",
                f"{cens['below']} / {cens['above']} / {unsettled}",
                fmt_interval(_stat(spec, have, "change_gamma_eq")),
                *[fmt_interval(ratios[n]) for n in ("naive", "rho", "w_1", "w_mean")],
                sum(1 for f in have if (f.get("change_crossings") or 0) > 1),
                fmt_interval(_stat(spec, once, "eq_over_w1")),
            ]
        )
    lines += md_table(
        [
            "family",
            "points matched",
            "outside the NN's gains (faster / slower) / not settled",
            "gamma_eq",
            "gamma_eq / (1 + c_w)",
            "gamma_eq / (1 + c_w rho)",
            "gamma_eq / gamma_1",
            "gamma_eq / mean gamma_k",
            "matched on a curve it crosses more than once",
            "gamma_eq / gamma_1, curve crossed once",
        ],
        body,
    )
    lines += [
        "",
        "Where the NN's settling time is not monotone in its gain (it falls, then rises again at high "
        "gains) a memory point's settling time can be met at more than one gain; gamma_eq is then the "
        "smallest, and the last column leaves those points out.",
    ]
    lines += ["", f"### Settling time at the matched gain, change {k}", ""]
    lines += [
        "The memory point's settling time over the NN's at C_w = C_v = gamma C_w (interpolated on its "
        f"curve), for each predicted gamma: median ratio [90% interval], verdict at ± {m:g}.",
        "",
    ]
    body = []
    for fam in families:
        sub = [f for f in ok if f["family"] == fam]
        row = [fam]
        for name in ("naive", "rho", "w_1", "w_mean"):
            ci = _stat(spec, sub, f"change_settling_time_ratio_{name}", level=0.90)
            n = sum(1 for f in sub if _finite(f.get(f"change_settling_time_ratio_{name}")))
            row.append(f"{fmt_interval(ci)} (n = {n}): {equivalence(ci, m)}")
        body.append(row)
    lines += md_table(
        ["family", "gamma = 1 + c_w", "gamma = 1 + c_w rho", "gamma = gamma_1", "gamma = mean gamma_k"], body
    )
    # the breakdown over the other swept keys, all memory families together
    others = [x for x in _matched(spec, keys) if x != spec.seed_key]
    for key in [*others, "constants.c_w"]:
        if key not in keys:
            continue
        lines += ["", f"### By `{key}` (all memory families), change {k}", ""]
        body = []
        for v in dict.fromkeys(_key(f.get(key)) for f in ok):
            sub = [f for f in ok if _key(f.get(key)) == v]
            have = [
                f for f in sub if _finite(f.get("change_gamma_eq")) and _finite(f.get("change_gamma_w_1"))
            ]
            eq_over = [{**f, "eq_over_w1": f["change_gamma_eq"] / f["change_gamma_w_1"]} for f in have]
            ci_t = _stat(spec, sub, "change_settling_time_ratio_w_1", level=0.90)
            body.append(
                [
                    v,
                    len(sub),
                    fmt_interval(_stat(spec, have, "change_gamma_eq")),
                    fmt_interval(_stat(spec, eq_over, "eq_over_w1")),
                    f"{fmt_interval(ci_t)}: {equivalence(ci_t, m)}",
                ]
            )
        lines += md_table(
            [key, "points", "gamma_eq", "gamma_eq / gamma_1", "settling ratio at gamma_1 [90%]: verdict"],
            body,
        )
    # effort at the matched gain, the change and the start-up
    lines += ["", "### Transient effort at the matched gain gamma_1", ""]
    lines += [
        "Ratios to the NN at C_w = C_v = gamma_1 C_w of the same window (its own gamma_1): the peak "
        "|u - u_ss| and the energy of u - u_ss (u_ss the holding input the window settles to), after "
        f"change {k} and in the start-up [0, first change); the start-up's settling time too. Medians "
        "[95% interval].",
        "",
    ]
    body = []
    for fam in families:
        sub = [f for f in ok if f["family"] == fam]
        body.append(
            [
                fam,
                fmt_interval(_stat(spec, sub, "change_peak_abs_du_ratio_w_1")),
                fmt_interval(_stat(spec, sub, "change_transient_energy_u_ratio_w_1")),
                fmt_interval(_stat(spec, sub, "startup_settling_time_ratio_w_1")),
                fmt_interval(_stat(spec, sub, "startup_peak_abs_du_ratio_w_1")),
                fmt_interval(_stat(spec, sub, "startup_transient_energy_u_ratio_w_1")),
            ]
        )
    lines += md_table(
        [
            "family",
            f"peak abs(u - u_ss), change {k}",
            f"energy of u - u_ss, change {k}",
            "start-up settling time",
            "start-up peak abs(u - u_ss)",
            "start-up energy of u - u_ss",
        ],
        body,
    )
    lines += ["", *_interpolation_note(spec, keys, flat, ok)]
    return lines + [""]


def _interpolation_note(spec, keys, flat, ok) -> list[str]:
    """How far the log-log interpolation on the NN's curves can be off where the matching used them:
    the error of predicting each bracket end's settling time from its neighbours (twice the span of
    a bracket, so an overestimate), and whether the curves fall monotonically up to the bracket."""
    match = _matched(spec, keys)
    loo = {
        (tuple(_key(f.get(k)) for k in match), f["C_w"]): f["loo_error"]
        for f in flat
        if f.get("row") == "baseline" and _finite(f.get("loo_error"))
    }
    used = set()
    for f in ok:
        if _finite(f.get("change_bracket_low")):
            key = tuple(_key(f.get(k)) for k in match)
            used |= {(key, f["change_bracket_low"]), (key, f["change_bracket_high"])}
    errors = np.abs([loo[u] for u in used if u in loo])
    mono = [f["change_nn_monotone"] for f in ok if f.get("change_nn_monotone") is not None]
    if not len(errors):
        return []
    return [
        "Interpolation on the NN's curves (log settling time linear in log gain): at the "
        f"{len(errors)} curve points that bracket a match, the settling time predicted from the two "
        f"neighbouring gains (a span twice a bracket's) is off by a median {np.median(errors):.2%} (95th "
        f"percentile {np.quantile(errors, 0.95):.2%}); the matched curves fall monotonically up to the "
        f"bracket for {sum(bool(v) for v in mono)} of {len(mono)} matched points."
    ]


# -- settling against effort ------------------------------------------------------------------------
#: The effort axes of the Pareto analysis: transient effort, which the holding input does not swamp.
PARETO_EFFORTS = (("peak_abs_du", "peak abs(u - u_ss)"), ("transient_energy_u", "energy of u - u_ss"))


def _pareto_extract(spec, keys: Sequence[str], rows: list[dict]) -> list[dict]:
    """One flat row per distinct solve (the NN's points that differ only in ``c_w`` are one): the
    settling time and transient effort after change ``change`` and in the start-up."""
    flat, seen = [], set()
    for r in _ok(rows):
        # points that differ only in constants their controller does not use are one solve, with
        # identical metrics to the last bit: counted once
        same = (r["controller"], json.dumps(r["changes"], default=float), r.get("final_abs_error"))
        if same in seen:
            continue
        seen.add(same)
        c, st = r["changes"][spec.change - 1], r.get("startup", {})
        flat.append(
            {
                "family": r["controller"],
                **{k: _label(_swept(r, k)) for k in keys},
                "t_change": c["t"],
                "settling_time": c["settling_time"],
                **{e: c.get(e) for e, _ in PARETO_EFFORTS},
                "startup_settling_time": st.get("settling_time"),
                **{f"startup_{e}": st.get(e) for e, _ in PARETO_EFFORTS},
            }
        )
    return flat


def _pareto_windows(spec) -> list[tuple[str, str]]:
    return [("", f"change {spec.change}"), ("startup_", "the start-up")]


def _pareto_render(spec, keys: Sequence[str], flat: list[dict]) -> list[str]:
    from .pareto import front_table

    families = list(dict.fromkeys(f["family"] for f in flat))
    t_k = flat[0]["t_change"] if flat else float("nan")
    lines = [
        f"Settling time after change {spec.change} (t = {t_k:g} s), and in the start-up [0, first change), "
        "against the transient effort of the same window (u_ss: the holding input the window settles to). "
        "The counts of front points are descriptive: they carry no interval.",
        "",
    ]
    summary = []
    for fam in families:
        sub = [f for f in flat if f["family"] == fam]
        settled = [f["settling_time"] for f in sub if _finite(f["settling_time"])]
        summary.append(
            [
                fam,
                len(sub),
                len(settled),
                f"{min(settled):.3g}" if settled else "–",
                fmt_interval(_stat(spec, sub, "settling_time"), ".3g"),
            ]
        )
    for prefix, where in _pareto_windows(spec):
        for effort, label in PARETO_EFFORTS:
            front = front_table(flat, "family", prefix + effort, prefix + "settling_time", keys)
            on = {fam: sum(1 for f in front if f["family"] == fam and f["overall"]) for fam in families}
            for row, fam in zip(summary, families):
                row.append(on[fam])
            lines += [f"### Fronts: settling time against {label}, {where}", ""]
            lines += md_table(
                ["family", *keys, label, "settling time (s)", "on the overall front"],
                [
                    [
                        f["family"],
                        *[f.get(k) for k in keys],
                        f"{f[prefix + effort]:.4g}",
                        f"{f[prefix + 'settling_time']:.3g}",
                        "yes" if f["overall"] else "no",
                    ]
                    for f in front
                ],
            )
            lines += ["", f"![{label}, {where}](pareto_{prefix}{effort}.png)", ""]
    head = ["family", "points", "settled", "best settling (s)", "median settling (s) [95%]"]
    head += [
        f"on the overall front ({label}, {where})"
        for _, where in _pareto_windows(spec)
        for _, label in PARETO_EFFORTS
    ]
    return ["### Summary", "", *md_table(head, summary), "", *lines]


def _pareto_figures(spec, keys, flat: list[dict], out_dir: Path, title: str) -> list[str]:
    from .pareto import plot_fronts

    names = []
    for prefix, where in _pareto_windows(spec):
        for effort, label in PARETO_EFFORTS:
            name = f"pareto_{prefix}{effort}.png"
            plot_fronts(
                flat,
                "family",
                prefix + effort,
                prefix + "settling_time",
                Path(out_dir) / name,
                title=f"{title}: {where}",
                xlabel=f"{label} in {where}",
                ylabel=f"settling time in {where} (s)",
            )
            names.append(name)
    return names


# -- recurring regimes --------------------------------------------------------------------------
def _label(v) -> object:
    """A swept value as a hashable, readable label: a regime schedule as its kind and levels
    (``scale [1, 20]``), other lists and mappings as compact JSON."""
    if isinstance(v, dict) and "regimes" in v:
        return f"{v.get('kind', 'scale')} {json.dumps(v['regimes'], separators=(', ', ': '))}"
    if isinstance(v, (list, dict)):
        return json.dumps(v, sort_keys=True, separators=(", ", ": "))
    return v


def _regimes_extract(spec, keys: Sequence[str], rows: list[dict]) -> list[dict]:
    """One flat row per (point, controller, change window) of a recurring-regime sweep: the regime
    and visit, whether the window opened with ``|e_1|`` inside the band (``clean``), its settling
    time and transient effort."""
    others = [k for k in keys if k != spec.seed_key]
    flat = []
    for r in _ok(rows):
        band = r.get("band")
        for c in r.get("changes", []):
            start = c.get("initial_abs_error")
            flat.append(
                {
                    "family": r["controller"],
                    **{k: _label(_swept(r, k)) for k in others},
                    spec.seed_key: _swept(r, spec.seed_key),
                    "regime": c["regime"],
                    "level": _label(c["level"]),
                    "visit": c["visit"],
                    "t": c["t"],
                    "clean": bool(_finite(start) and _finite(band) and start <= band),
                    "settling_time": c.get("settling_time"),
                    "peak_abs_du": c.get("peak_abs_du"),
                    "transient_energy_u": c.get("transient_energy_u"),
                }
            )
    return flat


def _recall(spec, sub: list[dict]) -> tuple[list[tuple[float, object]], int]:
    """Per seed, the mean settling time of the clean visits after the first clean one over the
    first clean one's (a ratio below 1: the regime is recovered faster when it comes back); and
    how many seeds had fewer than two clean settled visits."""
    by_seed: dict = {}
    for f in sub:
        by_seed.setdefault(f.get(spec.seed_key), []).append(f)
    out, short = [], 0
    for seed, fs in by_seed.items():
        clean = sorted(
            (f for f in fs if f["clean"] and _finite(f["settling_time"])), key=lambda f: f["visit"]
        )
        if len(clean) < 2 or clean[0]["settling_time"] <= 0:
            short += 1
            continue
        later = np.mean([f["settling_time"] for f in clean[1:]])
        out.append((float(later / clean[0]["settling_time"]), seed))
    return out, short


def _regimes_render(spec, keys: Sequence[str], flat: list[dict]) -> list[str]:
    others = [k for k in keys if k != spec.seed_key]
    cells: dict[tuple, list[dict]] = {}
    for f in flat:
        # labels again: a list read back from study.csv is a list, not its label
        key = (f["family"], *[_label(f.get(k)) for k in others], f["regime"], _label(f["level"]))
        cells.setdefault(key, []).append(f)
    visits = sorted({f["visit"] for f in flat})
    m = spec.margin
    n_clean = sum(f["clean"] for f in flat)
    lines = [
        f"Settling time after each entry into a regime. A visit counts only when it opens with |e_1| inside "
        f"the band (the previous transient settled): {n_clean} of {len(flat)} windows did; the others are "
        f"left out. Recall: per `{spec.seed_key}`, the mean settling time of the later clean visits over the "
        f"first clean visit's; median over the seeds [90% cluster-bootstrap interval]; equivalent to 1 "
        f"within ± {m:g} means nothing is recalled (two one-sided tests at 5%), below: recovered faster "
        "when the regime comes back.",
        "",
    ]
    body = []
    for key, fs in cells.items():
        row = [*key[:-2], f"{key[-2]} ({key[-1]})"]
        for v in visits:
            vs = [f for f in fs if f["visit"] == v]
            ok = [f["settling_time"] for f in vs if f["clean"] and _finite(f["settling_time"])]
            row.append(
                f"{np.mean(ok):.2f} ({len(ok)}/{len(vs)})" if ok else ("–" if not vs else f"– (0/{len(vs)})")
            )
        ratios, short = _recall(spec, fs)
        ci = (
            cluster_bootstrap([r for r, _ in ratios], [s for _, s in ratios], np.median, level=0.90)
            if ratios
            else None
        )
        row.append(f"{fmt_interval(ci)}: {equivalence(ci, m)}" + (f" ({short} seeds short)" if short else ""))
        body.append(row)
    head = [
        "family",
        *others,
        "regime (level)",
        *[f"visit {v}" for v in visits],
        "recall: later / first clean visit",
    ]
    lines += [
        "Mean settling time (s) of the clean visits (clean/all) and the recall ratio:",
        "",
        *md_table(head, body),
        "",
    ]
    return lines


# -- long-horizon noise ----------------------------------------------------------------------------
def _noise_extract(spec, keys: Sequence[str], rows: list[dict]) -> list[dict]:
    """One flat row per point and controller: the steady error, the weight norms' slopes over the
    last half, the late control activity, and for a failed solve when and why it stopped."""
    others = [k for k in keys if k != spec.seed_key]
    baseline = _baseline(spec, rows)
    flat = []
    for r in rows:
        f = {
            "family": r["controller"],
            "baseline": r["controller"] in baseline,
            **{k: _label(_swept(r, k)) for k in others},
            spec.seed_key: _swept(r, spec.seed_key),
            "status": r.get("status"),
        }
        if r.get("status") == "ok":
            f["steady_rms_error"] = r.get("steady_rms_error")
            f["late_total_variation_u_per_s"] = r.get("late_total_variation_u_per_s")
            for which in ("W_hat", "V_hat"):
                for k, v in enumerate(r.get(f"{which}_norm_late_slope") or []):
                    f[f"{which}_{k + 1}_late_slope"] = v
        else:
            f["t_reached"] = r.get("t_reached")
            f["message"] = r.get("message")
        flat.append(f)
    return flat


def _noise_render(spec, keys: Sequence[str], flat: list[dict]) -> list[str]:
    others = [k for k in keys if k != spec.seed_key]
    groups: dict[tuple, list[dict]] = {}
    for f in flat:
        groups.setdefault((f["family"], *[f.get(k) for k in others]), []).append(f)
    steps = sorted({int(k.split("_")[2]) for f in flat for k in f if k.startswith("W_hat_") and "slope" in k})
    body = []
    for key, fs in groups.items():
        ok = [f for f in fs if f["status"] == "ok"]
        failed = [f for f in fs if f["status"] != "ok"]
        stopped = [f["t_reached"] for f in failed if _finite(f.get("t_reached"))]
        body.append(
            [
                *key,
                f"{len(ok)}/{len(fs)}",
                f"{min(stopped):.4g} s" if stopped else ("–" if not failed else "failed"),
                fmt_interval(_stat(spec, ok, "steady_rms_error"), ".3g"),
                *[fmt_interval(_stat(spec, ok, f"W_hat_{k}_late_slope"), ".3g") for k in steps],
                fmt_interval(_stat(spec, ok, "late_total_variation_u_per_s"), ".3g"),
            ]
        )
    head = ["family", *others, "finished", "first stop (diverged)", "steady RMS e_1"]
    head += [f"slope of norm W_hat_{k} (1/s)" for k in steps] + ["activity: TV of u per s"]
    lines = [
        f"Medians over `{spec.seed_key}` [95% cluster-bootstrap intervals]. Steady RMS e_1: over the last "
        "quarter of the run; the slopes: least squares over the last half; the activity: total variation "
        "of u per second over the last half. A point that diverged is counted out of the medians; the "
        "first stop is the earliest time a diverging solve reached.",
        "",
        *md_table(head, body),
        "",
    ]
    return lines + _noise_paired(spec, others, steps, flat)


def _noise_paired(spec, others, steps, flat) -> list[str]:
    """Each memory family's slopes less the baseline NN's under the same noise draw (paired by
    ``seed_key`` and every other swept value): median difference [95% interval]."""
    base = [f for f in flat if f.get("baseline") and f["status"] == "ok"]
    names = list(dict.fromkeys(f["family"] for f in base))
    if len(names) != 1 or not steps:
        return []
    ref = {(*[f.get(k) for k in others], f.get(spec.seed_key)): f for f in base}
    groups: dict[tuple, list[dict]] = {}
    for f in flat:
        if not f.get("baseline") and f["status"] == "ok":
            groups.setdefault((f["family"], *[f.get(k) for k in others]), []).append(f)
    fields = [f"W_hat_{k}_late_slope" for k in steps]
    body = []
    for key, fs in groups.items():
        row = list(key)
        for field in fields:
            pairs = []
            for f in fs:
                b = ref.get((*key[1:], f.get(spec.seed_key)))
                if b is not None and _finite(f.get(field)) and _finite(b.get(field)):
                    pairs.append((f[field] - b[field], f.get(spec.seed_key)))
            ci = cluster_bootstrap([d for d, _ in pairs], [c for _, c in pairs]) if pairs else None
            row.append(fmt_interval(ci, ".3g"))
        body.append(row)
    if not body:
        return []
    head = ["family", *others, *[f"slope of norm W_hat_{k} less {names[0]}'s (1/s)" for k in steps]]
    return [
        f"Paired by noise draw: each family's slope less `{names[0]}`'s under the same draw and values "
        "(median difference [95% cluster-bootstrap interval]; an interval that excludes 0 is a difference).",
        "",
        *md_table(head, body),
        "",
    ]


# -- figures --------------------------------------------------------------------------------------
def _gain_figures(spec, keys, flat: list[dict], out_dir: Path, title: str) -> list[str]:
    from matplotlib.figure import Figure

    ok = [f for f in flat if f.get("row") == "memory" and _finite(f.get("change_gamma_eq"))]
    if not ok:
        return []
    fig = Figure(figsize=(10, 4.2))
    panels = (("change_gamma_w_1", "gamma_1 measured in the run"), ("c_w", "1 + c_w"))
    markers = "osd^v<>"
    lim = [math.inf, -math.inf]
    for j, (field, label) in enumerate(panels):
        ax = fig.add_subplot(1, 2, j + 1)
        for i, fam in enumerate(dict.fromkeys(f["family"] for f in ok)):
            sub = [f for f in ok if f["family"] == fam and _finite(f.get(field))]
            xs = [f[field] if field != "c_w" else 1 + f["c_w"] for f in sub]
            ys = [f["change_gamma_eq"] for f in sub]
            ax.scatter(xs, ys, s=9, marker=markers[i % len(markers)], alpha=0.6, label=fam)
            if xs:
                lim = [min(lim[0], *xs, *ys), max(lim[1], *xs, *ys)]
        ax.set_xscale("log")  # factors: a ratio reads the same anywhere on the axis
        ax.set_yscale("log")
        ax.set_xlabel(f"predicted factor: {label}")
        ax.set_ylabel("equivalent gain factor gamma_eq (measured)")
        ax.grid(alpha=0.3)
    for ax in fig.axes:
        ax.plot(lim, lim, "k--", lw=1, label="equal")
        ax.legend(fontsize=7)
    fig.suptitle(f"{title}: the NN gain that settles as fast as each memory point, change {spec.change}")
    fig.tight_layout()
    name = "equivalent_gain.png"
    fig.savefig(out_dir / name, dpi=110)
    return [name]


def _no_figures(spec, keys, flat, out_dir, title) -> list[str]:
    return []


ANALYSES: dict[str, tuple] = {
    "equivalent_gain": (_gain_extract, _gain_render, _gain_figures),
    "pareto": (_pareto_extract, _pareto_render, _pareto_figures),
    "regimes": (_regimes_extract, _regimes_render, _no_figures),
    "noise": (_noise_extract, _noise_render, _no_figures),
}


def figures(spec, keys, flat: list[dict], out_dir: Path, title: str) -> list[str]:
    """Draw the analysis' figures into ``out_dir``; the file names."""
    return ANALYSES[spec.kind][2](spec, keys, flat, Path(out_dir), title)

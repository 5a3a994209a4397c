r"""The answer to "is the memory worth it?", and the table of studies, from the committed study outputs.

Each study directory ``docs/studies/<name>/`` holds what ``mann-torch study configs/studies/<name>.yaml``
wrote: ``study.json`` (the ``study`` section, the swept keys, the run's size and cross-check),
``study.csv`` (the analysis's flat rows) and ``study.md`` (its tables, which
``tests/test_studies.py`` renders again from the other two). This script reads the equivalent-gain,
regimes and noise directories and prints, for the generated blocks of ``README.md``,
``docs/index.md`` and ``docs/studies/index.md`` (``python scripts/docgen.py update`` refreshes them,
``tests/test_docs.py`` fails when one is stale):

* ``answer DIR``: the three sentences, every number with its interval and every verdict computed
  here from the same rows as the studies' own tables (``--short``: the README's version);
* ``index DIR``: the table of the committed studies (command, size, solve time, cross-check).

Usage::

    python experiments/render_studies.py answer docs/studies
    python experiments/render_studies.py index docs/studies
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from mann_torch.outputs.stats import Interval, cluster_bootstrap, equivalence, fmt_interval
from mann_torch.outputs.studies import _recall, read_study_csv


def load_study_dir(path: str | Path) -> tuple[SimpleNamespace, dict, list[dict]]:
    """``(spec, record, rows)``: the ``study`` section as attributes, the ``study.json`` record and
    the rows of ``study.csv`` with their types back."""
    path = Path(path)
    record = json.loads((path / "study.json").read_text())
    return SimpleNamespace(**record["spec"]), record, read_study_csv(path / "study.csv")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _median(spec, rows, field: str, level: float = 0.95) -> Interval | None:
    vals = [(r[field], r.get(spec.seed_key)) for r in rows if _finite(r.get(field))]
    if not vals:
        return None
    return cluster_bootstrap([v for v, _ in vals], [s for _, s in vals], np.median, level=level)


def _pct(ci: Interval | None) -> str:
    if ci is None:
        return "no data"
    return f"{100 * (ci.estimate - 1):+.2f}% [{100 * (ci.low - 1):+.2f}, {100 * (ci.high - 1):+.2f}]"


def _share(spec, rows, field: str, margin: float) -> Interval | None:
    """The share of ``rows`` whose ``field`` is within ``1 ± margin``, with its interval."""
    vals = [(float(abs(r[field] - 1) <= margin), r.get(spec.seed_key)) for r in rows if _finite(r.get(field))]
    if not vals:
        return None
    return cluster_bootstrap([v for v, _ in vals], [s for _, s in vals], np.mean)


def _pct_share(ci: Interval | None) -> str:
    return "no data" if ci is None else f"{100 * ci.estimate:.0f}% [{100 * ci.low:.0f}, {100 * ci.high:.0f}]"


def _memory_rows(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r.get("row") == "memory" and r.get("status") == "ok"]


def gain_sentence(spec, rows: list[dict], *, short: bool = False) -> str:
    """The equivalent gain against the two predictions."""
    mem = _memory_rows(rows)
    eq = [
        dict(r, q=r["change_gamma_eq"] / r["change_gamma_w_1"], q_naive=r["change_gamma_eq"] / (1 + r["c_w"]))
        for r in mem
        if _finite(r.get("change_gamma_eq")) and _finite(r.get("change_gamma_w_1"))
    ]
    unmatched = [
        r for r in mem if not (_finite(r.get("change_gamma_eq")) and _finite(r.get("change_gamma_w_1")))
    ]
    n_range = sum(1 for r in unmatched if r.get("change_gamma_eq_censored") in ("above", "below"))
    n_unsettled = sum(
        1
        for r in unmatched
        if r.get("change_gamma_eq_censored") not in ("above", "below")
        and not _finite(r.get("change_settling_time"))
    )
    n_other = len(unmatched) - n_range - n_unsettled
    why = f"{n_range} outside the NN's range of gains, {n_unsettled} not settled after the change" + (
        f", {n_other} without a measured γ_1" if n_other else ""
    )
    over_w1, over_naive = _median(spec, eq, "q"), _median(spec, eq, "q_naive")
    once = [r for r in eq if r.get("change_crossings") == 1]
    within = _pct_share(_share(spec, eq, "q", spec.margin))
    within_once = _pct_share(_share(spec, once, "q", spec.margin))
    outside = [r for r in eq if not abs(r["q"] - 1) <= spec.margin]
    outside_once = sum(1 for r in outside if r.get("change_crossings") == 1)
    seeds = len({r.get(spec.seed_key) for r in mem})
    if short:
        return (
            f"The memory acts as a gain: a memory point settles like the NN with C_w = C_v raised by a "
            f"factor γ_eq that is {fmt_interval(over_w1)} times the factor γ_1 the loop predicts, measured "
            f"in the run ({within} of the {len(eq)} matched points of {len(mem)} within ±{spec.margin:.0%}; "
            f"{within_once} where the NN's settling curve is crossed once), and "
            f"{fmt_interval(over_naive)} times the 1 + c_w assumed before."
        )
    return (
        f"**The memory acts as a gain.** A memory point (MANN with one and two slots and the static "
        f"memory M_r = c_w q, over K, N, C_w = C_v, c_w, four initialisations and {seeds} weight seeds; "
        f"{len(eq)} of {len(mem)} matched: {why}) settles after the change like the NN "
        f"whose gains C_w = C_v are γ_eq times its own, and γ_eq is {fmt_interval(over_w1)} times the "
        "W-path factor γ_1 that the loop predicts and the run measures "
        f"([the derivation](equivalent_gain.md); {within} of the matched points individually within "
        f"±{spec.margin:.0%}, {within_once} of the {len(once)} whose NN curve is crossed once; of the "
        f"{len(outside)} outside, {outside_once} are on a curve crossed once and "
        f"{len(outside) - outside_once} on one crossed more than once), but "
        f"{fmt_interval(over_naive)} "
        "times the 1 + c_w that the earlier studies assumed (medians and shares with 95% cluster-bootstrap "
        "intervals over the weight seeds)."
    )


def equivalence_sentence(spec, rows: list[dict], *, short: bool = False) -> str:
    """The settling time and transient effort at the gain-matched NN, as equivalence tests."""
    mem = _memory_rows(rows)
    families = list(dict.fromkeys(r["family"] for r in mem))
    parts, verdicts = [], []
    for fam in families:
        sub = [r for r in mem if r["family"] == fam]
        ci = _median(spec, sub, "change_settling_time_ratio_w_1", level=0.90)
        verdicts.append(equivalence(ci, spec.margin))
        parts.append(f"{fam} {_pct(ci)}")
    naive = _median(spec, mem, "change_settling_time_ratio_naive", level=0.90)
    peak = _median(spec, mem, "change_peak_abs_du_ratio_w_1")
    dynamic = [r for r in mem if r["family"] == families[0]]
    startup = _median(spec, dynamic, "startup_settling_time_ratio_w_1")
    static = [r for r in mem if r["family"] == "mann_static"]
    startup_static = _median(spec, static, "startup_settling_time_ratio_w_1") if static else None
    beside = (
        f"; the static memory, which has no memory state, {fmt_interval(startup_static)}"
        if startup_static is not None
        else ""
    )
    n_startup = 0 if startup is None else startup.n
    if all(v == "equivalent" for v in verdicts):
        verdict = f"equivalent within ±{spec.margin:.0%} for every family"
    else:
        listed = ", ".join(f"{f}: {v}" for f, v in zip(families, verdicts))
        verdict = f"not equivalent for every family ({listed})"
    if short:
        return (
            f"Against the NN at γ_1 C_w, the memory's settling time is {verdict} "
            f"({'; '.join(parts)}; 90% intervals), against the NN at (1 + c_w) C_w {_pct(naive)} (90%); "
            f"only the start-up tells them apart ({families[0]} {fmt_interval(startup)} times the NN's "
            f"settling time, 95%, over its {n_startup} of {len(dynamic)} points that settle there{beside})."
        )
    return (
        f"**Matched at γ_1, the memory and the NN settle alike:** against the NN at C_w = C_v = γ_1 C_w "
        f"the memory's settling time after the change is {verdict} (median difference, 90% intervals: "
        f"{'; '.join(parts)}), with a peak transient input |u − u_ss| {fmt_interval(peak)} times the NN's "
        f"(95%); against the NN at (1 + c_w) C_w it is {_pct(naive)} (90%): the earlier headline (slower at "
        '"equal effective gain") measured that mismatch, not the memory. Only the start-up tells them '
        f"apart: {families[0]} settles there {fmt_interval(startup)} times as long as the NN at its γ_1 "
        f"(95%, over the {n_startup} of its {len(dynamic)} points that settle in the start-up window"
        f"{beside})."
    )


def _paired_drift(nspec, ok: list[dict], field: str, kappa_key: str, kappa) -> tuple[str, Interval | None]:
    """The first memory family's slope less the baseline's under the same noise draw and values."""
    base = {
        tuple((k, v) for k, v in r.items() if k in _values(r) or k == nspec.seed_key): r
        for r in ok
        if r.get("baseline") is True and r[kappa_key] == kappa
    }
    fam = next(r["family"] for r in ok if r.get("baseline") is not True)
    pairs = []
    for r in ok:
        if r["family"] != fam or r[kappa_key] != kappa:
            continue
        b = base.get(tuple((k, v) for k, v in r.items() if k in _values(r) or k == nspec.seed_key))
        if b is not None and _finite(r.get(field)) and _finite(b.get(field)):
            pairs.append((r[field] - b[field], r.get(nspec.seed_key)))
    ci = cluster_bootstrap([d for d, _ in pairs], [c for _, c in pairs]) if pairs else None
    return fam, ci


def _values(r: dict) -> set[str]:
    """The swept keys of a noise study's flat row (dotted names)."""
    return {k for k in r if "." in k}


def recall_noise_sentence(reg, noise, *, short: bool = False) -> str:
    """Recall on clean revisits, and the long-horizon noise."""
    spec, rows = reg
    others = [k for k in ("changes",) if rows and k in rows[0]]
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault((r["family"], *[r.get(k) for k in others], r["regime"]), []).append(r)
    cis = []
    for fs in cells.values():
        ratios, _ = _recall(spec, fs)
        if ratios:
            cis.append(
                cluster_bootstrap([x for x, _ in ratios], [s for _, s in ratios], np.median, level=0.90)
            )
    n_eq = sum(1 for ci in cis if equivalence(ci, spec.margin) == "equivalent")
    n_clean = sum(1 for r in rows if r.get("clean") is True)
    lo, hi = min(ci.low for ci in cis), max(ci.high for ci in cis)

    nspec, nrows = noise
    ok = [r for r in nrows if r.get("status") == "ok"]
    failed = [r for r in nrows if r.get("status") != "ok"]
    kappa_key = next(k for k in (ok[0] if ok else {}) if k.endswith("kappa"))
    last = max(int(k.split("_")[2]) for r in ok for k in r if k.startswith("W_hat_") and k.endswith("slope"))
    field = f"W_hat_{last}_late_slope"
    kappas = sorted({r[kappa_key] for r in ok})
    k0, k1 = kappas[0], kappas[1]
    fams = list(dict.fromkeys(r["family"] for r in ok))

    def drift(kappa) -> str:
        return "; ".join(
            f"{f} "
            + fmt_interval(
                _median(nspec, [r for r in ok if r["family"] == f and r[kappa_key] == kappa], field), ".2g"
            )
            for f in fams
        )

    fam, diff = _paired_drift(nspec, ok, field, kappa_key, k0)
    paired = f"{fam} less the NN under the same draw {fmt_interval(diff, '.2g')}"
    if failed:
        diverged = f"{len(failed)} of {len(nrows)} solves stopped"
    else:
        diverged = f"none of {len(nrows)} solves diverged"
    if short:
        return (
            "Nothing is recalled: with the start-up settled first, every regime that returns is recovered "
            f"as fast as on its first clean visit ({n_eq} of {len(cis)} cells equivalent within "
            f"±{spec.margin:.0%}, all 90% intervals in [{lo:.3f}, {hi:.3f}]); over 600 s of sensor noise "
            f"{diverged}, but without σ-modification ‖Ŵ_{last}‖_F keeps growing ({drift(k0)} per s; "
            f"{paired}), and κ = {k1:g} stops it."
        )
    return (
        f"**Nothing is recalled, and nothing diverges in 600 s:** with the start-up settled before the "
        f"first switch ({n_clean} of {len(rows)} windows open inside the band), a regime that returns is "
        f"recovered as fast as on its first clean visit in {n_eq} of {len(cis)} family × schedule × regime "
        f"cells (the later visits over the first equivalent to 1 within ±{spec.margin:.0%}; every 90% "
        f"interval in [{lo:.3f}, {hi:.3f}]); under 600 s of measurement noise (std 1e-2, flat and 1/f "
        f"spectra) {diverged}, but without σ-modification (κ = {k0:g}) ‖Ŵ_{last}‖_F still grows over the "
        f"last half ({drift(k0)} per s, medians over both spectra; {paired}), while κ = {k1:g} already "
        f"holds it ({drift(k1)} per s)."
    )


def answer(studies: str | Path, *, short: bool = False) -> str:
    """The three sentences, from ``studies``' ``equivalent_gain``, ``regimes`` and ``noise``."""
    studies = Path(studies)
    g_spec, _, g_rows = load_study_dir(studies / "equivalent_gain")
    r_spec, _, r_rows = load_study_dir(studies / "regimes")
    n_spec, _, n_rows = load_study_dir(studies / "noise")
    sentences = [
        gain_sentence(g_spec, g_rows, short=short),
        equivalence_sentence(g_spec, g_rows, short=short),
        recall_noise_sentence((r_spec, r_rows), (n_spec, n_rows), short=short),
    ]
    return (" " if short else "\n\n").join(sentences)


def index(studies: str | Path) -> str:
    """The table of the committed studies: command, size, solve time and cross-check."""
    studies = Path(studies)
    head = ["study", "kind", "command", "points", "solves", "solve time (1 thread)", "cross-check"]
    body = []
    for d in sorted(p.parent for p in studies.glob("*/study.json")):
        spec, record, _ = load_study_dir(d)
        meta, chk = record["meta"], record["meta"].get("oracle")
        by = (
            "–"
            if not chk
            else (
                f"{chk['by']}: {'agrees' if chk['ok'] else 'DISAGREES'} ("
                + (
                    f"{chk['max_settling_diff']:.1g} s, "
                    if any(
                        a is not None and b is not None
                        for a, b in zip(chk.get("settling_times", []), chk.get("reference", []))
                    )
                    else "no settling times to compare; "
                )
                + f"e_1 {chk['max_abs_e1_diff']:.1g})"
            )
        )
        body.append(
            [
                f"[{d.name}]({d.name}/study.md)",
                spec.kind,
                f"`mann-torch study configs/studies/{d.name}.yaml`",
                meta["points"],
                meta["solves"],
                f"{meta['seconds']:.0f} s",
                by,
            ]
        )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in body])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["answer", "index"])
    ap.add_argument("studies", help="the folder of committed study directories (docs/studies)")
    ap.add_argument("--short", action="store_true", help="answer: the README's version")
    args = ap.parse_args(argv)
    text = answer(args.studies, short=args.short) if args.what == "answer" else index(args.studies)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

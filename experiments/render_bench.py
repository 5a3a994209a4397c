"""Render ``mann-torch bench --json`` output as the Markdown of docs/performance.md.

    python experiments/render_bench.py docs/bench/run.json [more.json ...] > section.md

Each file becomes one section: the machine and the settings it was run with, the solo table
(seconds end to end, the ratio to SciPy, integration alone), the batch tables (µs per plant per
right-hand-side evaluation, per-run time, speed-up over the SciPy loop) and the targets.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _fmt(v, spec=".3g", none="–"):
    return none if v is None else format(v, spec)


def render(r: dict, name: str = "") -> str:
    m, s, so = r["machine"], r["settings"], r["solo"]
    out = [f"### {name or 'bench'}", ""]
    out.append(
        f"{m['processor']}, {m['cpu_count']} CPUs, torch {m['torch']}, {m['torch_threads']} torch thread(s), "
        f"device {m['device']}; malloc {'tuned' if m.get('malloc_retains_freed_memory') else 'default'}."
    )
    out.append(
        f"Settings: horizon {s['horizon']:g} s, rtol {s['rtol']:g}, atol {s['atol']:g}, outputs every "
        f"{s['dt_out']:g} s, medians of {s['repeats']} repeat(s)."
    )
    out += [
        "",
        "| one run | total s | × SciPy | integrate s | × SciPy | rhs evals |",
        "|---|---|---|---|---|---|",
    ]
    out.append(
        f"| SciPy RK45 | {so['scipy_s']:.3f} | 1.00 | {so['scipy_solve_s']:.3f} | 1.00 | {so['scipy_nfe']} |"
    )
    for v_name, v in so["variants"].items():
        out.append(
            f"| {v_name} | {v['solve_s']:.3f} | {v['ratio_to_scipy']:.2f} | {v['integrate_s']:.3f} | "
            f"{v['integrate_ratio_to_scipy']:.2f} | {v['nfe']} |"
        )
    for key, label in (("batch", "eager"), ("batch_compiled", "compiled")):
        rows = r.get(key) or []
        if not rows:
            continue
        out += [
            "",
            f"| B ({label}) | µs / plant-eval | integrate µs | per run ms | × SciPy loop | peak memory |",
            "|---|---|---|---|---|---|",
        ]
        for row in rows:
            out.append(
                f"| {row['B']} | {row['us_per_plant_eval']:.3f} | {row['us_per_plant_eval_integrate']:.3f} | "
                f"{row['per_run_s'] * 1e3:.3f} | {_fmt(row.get('speedup_vs_scipy_loop'), '.1f')} | "
                f"{row['peak_memory_bytes'] / 2**30:.2f} GiB |"
            )
    sc = r.get("scaling", {})
    if "exponent" in sc:
        out += [
            "",
            f"Cost per evaluation against state size: fitted exponent {sc['exponent']:.2f}"
            + (f" ({sc['exponent_large_D']:.2f} for D ≥ 5000)" if "exponent_large_D" in sc else "")
            + ".",
        ]
    targets = r.get("targets", {})
    if targets:
        out += [
            "",
            "Targets: "
            + ", ".join(f"{k}: {'–' if v is None else ('yes' if v else 'NO')}" for k, v in targets.items()),
        ]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    paths = sys.argv[1:] if argv is None else argv
    if not paths:
        print(__doc__, file=sys.stderr)
        return 2
    for p in paths:
        sys.stdout.write(render(json.loads(Path(p).read_text()), Path(p).stem) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

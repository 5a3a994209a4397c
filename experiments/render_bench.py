"""Render ``mann-torch bench --json`` output as the Markdown of docs/performance.md, and read it
against the benchmark's targets.

    python experiments/render_bench.py docs/bench/run.json [more.json ...] > section.md
    python experiments/render_bench.py --targets docs/bench/run.json
    python experiments/render_bench.py --page docs/performance.md

Each file becomes one section: the machine, the command and date it was run with (the bench's
``meta``), the settings, the solo table (seconds end to end, the
ratio to SciPy, integration alone), the batch tables (µs per plant per right-hand-side evaluation,
per-run time, speed-up over the SciPy loop), the compiled first calls, the peers and the targets.
``--targets`` prints only the targets, each as the measured ratio against its limit. ``--page``
rewrites, in place, every section of a page between ``<!-- rendered from FILE: do not edit by
hand -->`` and ``<!-- end of FILE -->`` as FILE's rendering (FILE relative to the repository).

The targets live here, not in the package: each is a ratio within one bench run (per core: one
torch thread against one SciPy process).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path


def _fmt(v, spec=".3g", none="–"):
    return none if v is None else format(v, spec)


def _rows(r: dict, key: str) -> dict:
    return {row["B"]: row for row in r.get(key) or []}


def _peer(r: dict, kind: str, B: int, peer: str) -> dict | None:
    for row in ((r.get("peers") or {}).get("kinds", {}).get(kind) or {}).get("rows", []):
        if row["B"] == B and row["peer"] == peer:
            return row
    return None


#: The batch sections of a bench result and their labels: eager, compiled (shared step), compiled
#: with a step per group of plants
BATCHES = (
    ("batch", "eager"),
    ("batch_compiled", "compiled"),
    ("batch_compiled_per_group", "compiled, per group"),
)


def _ours(r: dict, kind: str, B: int) -> dict | None:
    """Our faster step control on the peers' batch (shared or per plant)."""
    rows = [x for x in (_peer(r, kind, B, p) for p in ("fast", "fast_per_plant")) if x is not None]
    return min(rows, key=lambda x: x["per_plant_s"]) if rows else None


def targets(r: dict) -> list[tuple[str, float | None, str, float, bool | None]]:
    """``(what, measured, relation, limit, met)`` for each target this run has the figures for."""
    out = []

    def add(what, value, rel, limit):  # limit None: a figure for reference, no target
        met = None
        if value is not None and limit is not None:
            met = value <= limit if rel == "<=" else value >= limit
        out.append((what, value, rel, limit, met))

    solo = r["solo"]
    if solo["torch_path"] == "fast_compiled":
        add("solo compiled, x SciPy (end to end)", solo["ratio"], "<=", 1.0)
    add("solo eager, x SciPy (end to end)", solo["ratio_no_compile"], "<=", 2.5)
    add("solo eager, x SciPy (integration)", solo["variants"]["fast"]["integrate_ratio_to_scipy"], "<=", 2.5)
    for key, tag in BATCHES:
        rows = _rows(r, key)
        if 1024 in rows:
            add(
                f"B = 1024 {tag}, speed-up over the SciPy loop (end to end)",
                rows[1024]["speedup_vs_scipy_loop"],
                ">=",
                60.0,
            )
            add(
                f"B = 1024 {tag}, speed-up over the SciPy loop (integration)",
                rows[1024]["speedup_vs_scipy_loop_integrate"],
                ">=",
                60.0,
            )
        if 4096 in rows:
            add(
                f"B = 4096 {tag}, µs per plant-evaluation (end to end)",
                rows[4096]["us_per_plant_eval"],
                "<=",
                1.5,
            )
            add(
                f"B = 4096 {tag}, µs per plant-evaluation (integration)",
                rows[4096]["us_per_plant_eval_integrate"],
                "<=",
                1.5,
            )
    for B in sorted(
        {row["B"] for k in (r.get("peers") or {}).get("kinds", {}).values() for row in k["rows"]}
    ):
        het, hom = _ours(r, "heterogeneous", B), _ours(r, "homogeneous", B)
        if het and hom:
            add(
                f"B = {B}: heterogeneous / homogeneous, s per plant (ours)",
                het["per_plant_s"] / hom["per_plant_s"],
                "<=",
                1.2,
            )
        own = [_peer(r, kind, B, "fast_per_plant") for kind in ("heterogeneous", "homogeneous")]
        if all(x and x.get("own_plant_evaluations") for x in own):
            add(  # each plant's evaluations on its own steps: the work ratio at equal cost per evaluation
                f"B = {B}: heterogeneous / homogeneous, the plants' own evaluations (reference)",
                own[0]["own_plant_evaluations"] / own[1]["own_plant_evaluations"],
                "",
                None,
            )
        tode = _peer(r, "heterogeneous", B, "torchode")
        if het and tode:
            add(
                f"B = {B}: heterogeneous, ours / torchode, s per plant",
                het["per_plant_s"] / tode["per_plant_s"],
                "<=",
                1.0,
            )
    kinds = (r.get("peers") or {}).get("kinds", {})
    if all("scipy_per_plant_s" in kinds.get(k, {}) for k in ("heterogeneous", "homogeneous")):
        add(  # the work the plants' own solves need: what a step per plant could reach at best
            "heterogeneous / homogeneous, s per plant, the SciPy loop (reference)",
            kinds["heterogeneous"]["scipy_per_plant_s"] / kinds["homogeneous"]["scipy_per_plant_s"],
            "",
            None,
        )
    if "exponent" in r.get("scaling", {}):
        add("cost against state size, fitted exponent", r["scaling"]["exponent"], "<=", 1.0)
    return out


def render_targets(r: dict) -> str:
    lines = ["| target | measured | limit | met |", "|---|---|---|---|"]
    for what, value, rel, limit, met in targets(r):
        verdict = "–" if met is None else ("yes" if met else "no")
        bound = "–" if limit is None else f"{rel} {limit:g}"
        lines.append(f"| {what} | {_fmt(value)} | {bound} | {verdict} |")
    return "\n".join(lines) + "\n"


def _probe(meta: dict) -> str:
    """The quietness probes of a record: one 9 MB state copy (µs) and the 1-minute load average."""
    a, b = meta["probe_start"], meta["probe_end"]

    def load(p):
        return "–" if p["load_average_1min"] is None else f"{p['load_average_1min']:.2f}"

    return (
        f"one copy of a 4096-plant state {a['state_copy_us']:.0f} / {b['state_copy_us']:.0f} µs, "
        f"load average {load(a)} / {load(b)}"
    )


def render(r: dict, name: str = "") -> str:
    m, s, so = r["machine"], r["settings"], r["solo"]
    meta = r.get("meta", {})
    out = [f"### {name or 'bench'}", ""]
    if meta:
        out.append(f"Command: `{meta['command']}`, {meta['date']}.")
    if "probe_start" in meta and "probe_end" in meta:
        out.append(f"Quietness (`mann_torch.runner.bench.quiet_probe`), start / end: {_probe(meta)}.")
    malloc = "tuned (keeps freed memory)" if m.get("malloc_retains_freed_memory") else "glibc defaults"
    out.append(
        f"{m['processor']}, {m['cpu_count']} CPUs, torch {m['torch']}, {m['torch_threads']} torch thread(s), "
        f"device {m['device']}; malloc {malloc}."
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
    for key, label in BATCHES:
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
    comp = r.get("compile", {})
    fc = comp.get("first_call")
    if comp.get("enabled") or fc:
        out += ["", "| compiled solo path, first call | s |", "|---|---|"]
        if comp.get("enabled"):
            first = so["variants"]["fast_compiled"]["first_call_s"]
            out.append(f"| in the bench's process (cache as found) | {first:.1f} |")
        if fc:
            out += [
                f"| fresh process, empty cache (cold) | {fc['cold_s']:.1f} |",
                f"| fresh process, the cold run's cache on disk | {fc['warm_disk_s']:.1f} |",
                "| fresh process, empty cache, the cold run's cache sent and loaded "
                f"({fc['sent_bytes'] / 2**20:.1f} MiB) | {fc['warm_sent_s']:.1f} |",
            ]
    pe = r.get("peers")
    if pe:
        out += [
            "",
            "Peers on the same stacked right-hand side, each interval between changes solved with output at "
            f"its ends (torchode: {pe['torchode']}); seconds per plant and the speed-up over the SciPy loop "
            "(one `solve_ivp` run per plant, its seconds per plant the mean over 16 plants):",
        ]
        for kind, k in pe["kinds"].items():
            peers = pe["peers"]
            out += [
                "",
                f"| {kind}: B | " + " | ".join(peers) + " |",
                "|---|" + "---|" * len(peers),
            ]
            by_B: dict[int, dict] = {}
            for row in k["rows"]:
                by_B.setdefault(row["B"], {})[row["peer"]] = row
            for B, cells in by_B.items():
                out.append(
                    f"| {B} | "
                    + " | ".join(
                        f"{cells[p]['per_plant_s'] * 1e3:.2f} ms ({cells[p]['speedup_vs_scipy_loop']:.1f}×)"
                        if p in cells
                        else "–"
                        for p in peers
                    )
                    + " |"
                )
            out.append(
                f"| SciPy loop | {k['scipy_per_plant_s'] * 1e3:.1f} ms per plant |" + " |" * (len(peers) - 1)
            )
    out += ["", render_targets(r)]
    return "\n".join(out) + "\n"


_ROOT = Path(__file__).resolve().parents[1]
_SECTION = re.compile(
    r"(<!-- rendered from (?P<file>[\w./-]+\.json): do not edit by hand -->\n)"
    r"(?P<body>.*?)(<!-- end of (?P=file) -->)",
    re.S,
)


def render_page(text: str, root: Path = _ROOT) -> str:
    """``text`` with each marked section replaced by its file's rendering (module docstring)."""

    def section(m: re.Match) -> str:
        path = m.group("file")
        body = render(json.loads((root / path).read_text()), Path(path).stem)
        return m.group(1) + body + m.group(4)

    return _SECTION.sub(section, text)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--page"] and len(args) == 2:
        page = Path(args[1])
        page.write_text(render_page(page.read_text()))
        return 0
    only_targets = "--targets" in args
    paths = [a for a in args if a != "--targets"]
    if not paths:
        print(__doc__, file=sys.stderr)
        return 2
    for p in paths:
        r = json.loads(Path(p).read_text())
        sys.stdout.write((render_targets(r) if only_targets else render(r, Path(p).stem)) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

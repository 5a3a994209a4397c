"""Old commit against new on the same machine, in one command, with ``mann-torch bench --json``.

Each side runs from its own detached git worktree (made under a temporary folder) with this
environment's packages, its own bench in a subprocess; the sides alternate round by round and
thread count by thread count, so a slow spell of the machine hits both. The result is one JSON
file with every run's bench output and a Markdown before/after table of the figures that
docs/performance.md quotes (medians over the rounds)::

    python experiments/bench_ab.py --old <commit> --new HEAD --threads 1,2 --rounds 2 \\
        --out /tmp/ab.json -- --compile --batch-compile --batches 1024,4096 --horizon 10

Arguments after ``--`` go to both benches (``--json`` is added); an option a side's bench does
not know (a newer one) is left out of that side's command, with its value. The result is a
measurement to quote in a commit message, not a file for the repository.
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# runs a bench module from a source tree: the editable install of this checkout is taken off the path
BOOT = (
    "import runpy, sys; src, mod = sys.argv[1], sys.argv[2]; "
    "sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in type(f).__module__.lower()]; "
    "sys.path.insert(0, src); sys.argv = [mod] + sys.argv[3:]; runpy.run_module(mod, run_name='__main__')"
)


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


def _bench_module(src: Path) -> str:
    return (
        "mann_torch.runner.bench"
        if (src / "mann_torch" / "runner" / "bench.py").exists()
        else "mann_torch.bench"
    )


def _options(src: Path) -> set[str]:
    """The options the bench of ``src`` defines, as its own ``--help`` lists them (wherever it
    parses them: its bench module, or the CLI they later moved to; ``--no-X`` where it has one)."""
    cmd = [sys.executable, "-c", BOOT, str(src), _bench_module(src), "--help"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(
            f"bench_ab: the bench of {src} has no --help ({out.returncode}):\n{out.stderr[-2000:]}"
        )
    return set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", out.stdout))


def _known(src: Path, extra: list[str]) -> list[str]:
    """``extra`` without the options the bench of ``src`` does not define (and their values)."""
    known = _options(src)
    out, skip = [], False
    for a in extra:
        if skip and not a.startswith("--"):
            skip = False
            continue
        skip = False
        if a.startswith("--") and a.split("=", 1)[0] not in known:
            skip = True
            continue
        out.append(a)
    return out


def _run(src: Path, threads: int, extra: list[str]) -> dict:
    extra = _known(src, extra)
    cmd = [
        sys.executable,
        "-c",
        BOOT,
        str(src),
        _bench_module(src),
        "--json",
        "--threads",
        str(threads),
        *extra,
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"bench_ab: the bench of {src} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout)


def figures(r: dict) -> dict[str, float]:
    """The quoted figures of one bench result: seconds per run (solo) or per plant (batches)."""
    out = {}
    solo = r["solo"]
    for name in ("fast", "fast_compiled", "torchdiffeq"):
        if name in solo["variants"]:
            out[f"solo {name} [s]"] = solo["variants"][name]["solve_s"]
    out["solo SciPy [s]"] = solo["scipy_s"]
    sections = (("batch", "eager"), ("batch_compiled", "compiled"), ("batch_compiled_per_group", "per group"))
    for key, tag in sections:
        for row in r.get(key, []):
            out[f"B = {row['B']} {tag} [us/plant-eval]"] = row["us_per_plant_eval"]
    return out


def table(runs: dict) -> str:
    lines = []
    for threads, sides in runs.items():
        old = [figures(r) for r in sides["old"]]
        new = [figures(r) for r in sides["new"]]
        lines += [
            f"\n{threads} thread(s), medians of {len(old)} round(s):\n",
            "| figure | old | new | new / old |",
            "|---|---|---|---|",
        ]
        for key in old[0]:
            if all(key in f for f in old + new):
                a, b = statistics.median(f[key] for f in old), statistics.median(f[key] for f in new)
                lines.append(f"| {key} | {a:.4g} | {b:.4g} | {b / a:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, help="the commit to compare against")
    p.add_argument("--new", default="HEAD", help="the commit to measure (default HEAD)")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--rounds", type=int, default=2, help="old/new pairs per thread count")
    p.add_argument("--out", type=Path, required=True, help="JSON file to write (its .md beside it)")
    args = p.parse_args(own)
    shas = {side: _git("rev-parse", getattr(args, side)) for side in ("old", "new")}
    # a kill (SIGTERM) unwinds like Ctrl-C, so that the worktrees below are removed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit("bench_ab: terminated; no result written"))
    with tempfile.TemporaryDirectory(prefix="bench_ab_") as tmp:
        trees = {}
        for side, sha in shas.items():
            trees[side] = Path(tmp) / side
            _git("worktree", "add", "--detach", str(trees[side]), sha)
        try:
            runs = {}
            for threads in (int(v) for v in args.threads.split(",")):
                runs[threads] = {"old": [], "new": []}
                for rnd in range(args.rounds):
                    for side in ("old", "new") if rnd % 2 == 0 else ("new", "old"):
                        print(
                            f"... {threads} thread(s), round {rnd + 1}: {side} ({shas[side][:7]})",
                            file=sys.stderr,
                        )
                        runs[threads][side].append(_run(trees[side], threads, extra))
        finally:
            for tree in trees.values():
                _git("worktree", "remove", "--force", str(tree))
    result = {"date": datetime.date.today().isoformat(), "commits": shas, "bench_args": extra, "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    md = f"old {shas['old'][:7]} against new {shas['new'][:7]}, `mann-torch bench --json {' '.join(extra)}`\n"
    md += table({str(k): v for k, v in runs.items()})
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The stacked right-hand side of several commits, timed in one process at a few batch sizes.

``bench_ab.py`` compares whole solves of two commits in two processes; between processes the
timings of this project's VMs drift by more than the effect of a small change to the field. This
script loads each commit's ``StackedField`` into one process (the module file read with ``git show``;
the rest of the package is this checkout's, whose paper math is the same), checks that every
commit's derivative equals the first one's, and times them round-robin on the same state::

    python experiments/ab_field.py <old> HEAD . --batches 1,16 --rounds 24

From ``BATCH_LAST_MIN`` plants on, the field is called as the fast solver calls it, on ``(D, B)``
columns (``batch_last``). It prints, per batch size, the microseconds per call (the 25th
percentile of the rounds: the machine's slow spells sit in the upper tail) and the ratio to the
first commit. ``--solve S`` times instead a whole fast solve of the first S seconds (outputs
every 0.01 s, the shared step) with each commit's own solver module
(``mann_torch/solve/dopri5.py``) and field; ``--cpu-time`` times with the thread's CPU time
(``time.thread_time``), which a busy machine's scheduling disturbs less than the wall clock.
Commits from before the solve-layer redesign (``mann_torch/stacked.py``) get the two controller
attributes and the ``solvers.compiled`` they read, derived from today's
:class:`~mann_torch.layout.StateLayout`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import torch

from mann_torch.oracle import scipy_loop
from mann_torch.runner.bench import _paper_loop
from mann_torch.solve.dopri5 import BATCH_LAST_MIN

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("mann_torch/solve/stacked.py", "mann_torch/stacked.py")  # after, before the redesign


def load(rev: str, folder: Path):
    """``rev``'s stacked module, loaded beside this checkout's package."""
    for path in PATHS:
        if rev == ".":  # the working tree
            if (ROOT / path).exists():
                source = (ROOT / path).read_text()
                break
            continue
        shown = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True)
        if shown.returncode == 0:
            source = shown.stdout
            break
    else:
        raise SystemExit(f"ab_field: {rev} has none of {PATHS}")
    package = "mann_torch.solve" if path.startswith("mann_torch/solve/") else "mann_torch"
    if package == "mann_torch":  # the pre-redesign module imports solvers.compiled
        sys.modules.setdefault(
            "mann_torch.solvers", types.SimpleNamespace(compiled=lambda fn, dynamic=None: fn)
        )
    name = f"{package}._ab_{'worktree' if rev == '.' else rev.replace('~', '_').replace('^', '_')}"
    file = folder / f"{name.rsplit('.', 1)[-1]}.py"
    file.write_text(source)
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def paper_loop(B: int):
    """Scenario 1, B plants (unbatched for B = 1), with what the pre-redesign field reads."""
    loop = _paper_loop(
        torch.device("cpu"),
        weights=None if B > 1 else scipy_loop.uniform_weights(0),
        batch=(B,) if B > 1 else (),
    )
    lay, ctrl = loop.layout, loop.controller
    ctrl._z_slices = [
        (st.W_hat.start - lay.n, st.W_hat.stop - lay.n, st.V_hat.stop - lay.n) for st in lay.steps
    ]
    ctrl._mu_slices = [
        (st.mu.start - lay.mu.start, st.mu.stop - lay.mu.start) if st.mu is not None else (0, 0)
        for st in lay.steps
    ]
    return loop


def load_solver(rev: str, folder: Path):
    """``rev``'s ``mann_torch/solve/dopri5.py`` (self-contained), loaded beside this checkout's package."""
    path = "mann_torch/solve/dopri5.py"
    if rev == ".":
        source = (ROOT / path).read_text()
    else:
        shown = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True)
        if shown.returncode != 0:
            raise SystemExit(f"ab_field: {rev} has no {path}")
        source = shown.stdout
    name = (
        f"mann_torch.solve._ab_dopri5_{'worktree' if rev == '.' else rev.replace('~', '_').replace('^', '_')}"
    )
    file = folder / f"{name.rsplit('.', 1)[-1]}.py"
    file.write_text(source)
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("revs", nargs="+", help="commits ('.': the working tree); the first is the baseline")
    ap.add_argument("--batches", default="1,16", help="comma-separated batch sizes (default 1,16)")
    ap.add_argument("--rounds", type=int, default=24, help="rounds of calls per commit and batch")
    ap.add_argument("--calls", type=int, default=500, help="calls per round")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--solve", type=float, default=None, help="time whole solves of this many seconds")
    ap.add_argument("--cpu-time", action="store_true", help="the thread's CPU time, not the wall clock")
    args = ap.parse_args(argv)
    clock = time.thread_time if args.cpu_time else time.perf_counter
    torch.set_num_threads(args.threads)
    result = {"revs": args.revs, "torch": torch.__version__, "threads": args.threads, "batches": {}}
    with tempfile.TemporaryDirectory() as tmp:
        modules = {rev: load(rev, Path(tmp)) for rev in args.revs}
        solvers = {rev: load_solver(rev, Path(tmp)) for rev in args.revs} if args.solve else {}
        for B in (int(b) for b in args.batches.split(",")):
            loop = paper_loop(B)
            iv = loop.changes.intervals(0.0, 1.0, loop.n, dtype=torch.float64, device="cpu")[0]
            shape = (B,) if B > 1 else ()
            y = loop.initial_state(torch.full(shape + (loop.n,), 0.05, dtype=torch.float64))
            t = torch.zeros((), dtype=torch.float64)
            fields = {r: m.StackedField(loop, iv.scale, iv.offset, shape) for r, m in modules.items()}
            if args.solve:  # whole solves: each commit's solver on its field
                result["batches"][B] = _time_solves(args, clock, solvers, fields, y)
                continue
            if B >= BATCH_LAST_MIN:  # what the fast solver evaluates: (D, B) columns
                y = y.t().contiguous()
                fields = {r: f.batch_last for r, f in fields.items()}
            outs = {r: torch.empty_like(y) for r in fields}
            times = {r: [] for r in fields}
            with torch.inference_mode():
                for r, f in fields.items():
                    for _ in range(100):
                        f(t, y, out=outs[r])
                first = outs[args.revs[0]]
                for r, o in outs.items():
                    if not torch.allclose(o, first, rtol=1e-12, atol=1e-14):
                        raise SystemExit(
                            f"ab_field: {r}'s derivative differs from {args.revs[0]}'s at B = {B}"
                        )
                for _ in range(args.rounds):
                    for r, f in fields.items():
                        o = outs[r]
                        t0 = clock()
                        for _ in range(args.calls):
                            f(t, y, out=o)
                        times[r].append((clock() - t0) / args.calls * 1e6)
            p25 = {r: sorted(v)[len(v) // 4] for r, v in times.items()}
            result["batches"][B] = {
                r: {"us_per_call_p25": p25[r], "ratio": p25[r] / p25[args.revs[0]], "us_per_call": times[r]}
                for r in fields
            }
    if args.json:
        print(json.dumps(result))
        return 0
    what = f"a {args.solve:g} s fast solve" if args.solve else "StackedField per call"
    rounds = f"{args.rounds} rounds" + ("" if args.solve else f" of {args.calls} calls")
    clock_name = "CPU time" if args.cpu_time else "wall clock"
    print(f"{what}, scenario 1, {args.threads} thread(s), p25 of {rounds} ({clock_name})")
    print("| B | " + " | ".join(args.revs) + " |")
    print("|---|" + "---|" * len(args.revs))
    for B, row in result["batches"].items():
        cells = [f"{row[r]['us_per_call_p25']:.1f} us ({row[r]['ratio']:.3f})" for r in args.revs]
        print(f"| {B} | " + " | ".join(cells) + " |")
    return 0


def _time_solves(args, clock, solvers, fields, y0) -> dict:
    """p25 microseconds of whole solves per commit (each its own dopri5 and field), alternating."""
    t = torch.arange(0.0, args.solve + 1e-9, 0.01, dtype=torch.float64)
    times = {r: [] for r in fields}
    with torch.inference_mode():
        outs = {r: solvers[r].dopri5(f, y0, t, rtol=1e-8, atol=1e-10) for r, f in fields.items()}
        first = outs[args.revs[0]]
        for r, sol in outs.items():
            if sol.nfe != first.nfe or not torch.allclose(sol.y, first.y, rtol=1e-10, atol=1e-12):
                raise SystemExit(f"ab_field: {r}'s solve differs from {args.revs[0]}'s")
        for _ in range(args.rounds):
            for r, f in fields.items():
                t0 = clock()
                solvers[r].dopri5(f, y0, t, rtol=1e-8, atol=1e-10)
                times[r].append((clock() - t0) * 1e6)
    p25 = {r: sorted(v)[len(v) // 4] for r, v in times.items()}
    return {
        r: {"us_per_call_p25": p25[r], "ratio": p25[r] / p25[args.revs[0]], "us_per_call": times[r]}
        for r in fields
    }


if __name__ == "__main__":
    raise SystemExit(main())

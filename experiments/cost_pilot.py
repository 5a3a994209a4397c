r"""Does grouping a heterogeneous batch by cost pay, with a pilot's estimate or with the true costs?
(issue of record: groups of similar cost, ``docs/performance.md``).

Usage (a quiet machine, one torch thread)::

    OMP_NUM_THREADS=1 .venv/bin/python experiments/cost_pilot.py [--horizon 10] [--pilot 0.5]

The bench's heterogeneous batch (:data:`~mann_torch.runner.bench.HETEROGENEOUS`: 16 gain points
tiled, seeded weights) is solved with the fast solver's per-plant steps over the horizon: whole,
and split three ways, each part the same plants as in the whole batch (their seeded weights):
the batches :func:`~mann_torch.runner.batching.cost_groups` cuts from the costs
:func:`~mann_torch.runner.batching.pilot_costs` estimates over the first ``--pilot`` seconds (the
pilot's time included in the split's), those it cuts from the true costs (each plant's
evaluations on its own steps in the whole solve: what it makes solved alone, the best any
estimate could give), and the plants sorted by true cost cut into four equal batches. First, for
a batch of the 16 gain points, each plant's true cost beside its pilot estimate, and their rank
correlation.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--pilot", type=float, default=0.5)
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 1024])
    args = ap.parse_args()
    torch.set_num_threads(1)
    from mann_torch import BacksteppingMANN, ClosedLoop
    from mann_torch.changes import paper_scenario
    from mann_torch.plants import paper_plant
    from mann_torch.references import Constant
    from mann_torch.runner import bench
    from mann_torch.runner.batching import cost_groups, pilot_costs

    H = bench.HETEROGENEOUS
    kw = dict(dtype=torch.float64, device="cpu")

    def loop_of(idx):
        K = torch.tensor([H[b % 16][0] for b in idx], **kw)
        C = torch.tensor([H[b % 16][1] for b in idx], **kw)
        ctrl = BacksteppingMANN(
            2, N=6, n_s=1, memory="dynamic", K=K, C_w=C, C_v=C, kappa=0.0, k_z=0.0, c_w=0.75, seed=1,
            batch_shape=(len(idx),), **kw,
        )  # fmt: skip
        return ClosedLoop(paper_plant(2, **kw), ctrl, Constant(0.1, **kw), paper_scenario(1))

    commit = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    )
    print("# OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "(unset)"), "python", *sys.argv)
    print(
        f"# cost_pilot: {time.strftime('%Y-%m-%d %H:%M %Z')}, {platform.node()}, torch {torch.__version__}, "
        f"commit {commit.stdout.strip()}\n"
    )
    print(f"heterogeneous batch, scenario 1, horizon {args.horizon:g} s, pilot {args.pilot:g} s\n")

    def solve(loop, index=None) -> tuple[float, list[int]]:
        """Seconds and each plant's own evaluations, the per-plant step on ``loop``'s plants ``index``
        (after a short solve of the same shape: its one-time initialisation is not timed)."""
        bench._integrate("fast_per_plant", loop, 0.05, "cpu", index)
        t0 = time.perf_counter()
        own = bench._integrate("fast_per_plant", loop, args.horizon, "cpu", index)[3]
        return time.perf_counter() - t0, own.tolist()

    loop16 = loop_of(list(range(16)))
    true16 = solve(loop16)[1]
    pilot = pilot_costs(loop16, torch.zeros(16, 2, **kw), args.pilot).tolist()
    ranks = lambda v: np.argsort(np.argsort(v))  # noqa: E731
    rho = float(np.corrcoef(ranks(true16), ranks(pilot))[0, 1])
    print("| gain point (K, C_w = C_v) | evaluations, own steps | pilot estimate |")
    print("|---|---|---|")
    for (K, C), s, p in zip(H, true16, pilot):
        print(f"| ({K:g}, {C:g}) | {s:,} | {p:,.0f} |")
    print(f"\nrank correlation of the pilot with the whole solve: {rho:.2f}\n")

    print("| B | grouping | estimate s | batches | split s (estimate included) | split / whole |")
    print("|---|---|---|---|---|---|")
    for B in args.batches:
        loop = loop_of(list(range(B)))
        whole, true = solve(loop)
        t0 = time.perf_counter()
        costs = pilot_costs(loop, torch.zeros(B, 2, **kw), args.pilot).tolist()
        t_pilot = time.perf_counter() - t0
        by_cost = [int(i) for i in np.argsort(true, kind="stable")]
        quarters = [by_cost[q * B // 4 : (q + 1) * B // 4] for q in range(4)]
        for name, t_est, groups in (
            ("pilot estimate, cost_groups", t_pilot, cost_groups(costs, B)),
            ("true costs, cost_groups", 0.0, cost_groups(true, B)),
            ("true costs, sorted, 4 batches", 0.0, quarters),
        ):
            split = t_est + sum(solve(loop, g)[0] for g in groups)
            sizes = "+".join(str(len(g)) for g in groups)
            print(f"| {B} | {name} | {t_est:.2f} | {sizes} | {split:.2f} | {split / whole:.3f} |", flush=True)
        print(f"| {B} | none (whole: {whole:.2f} s) | | {B} | {whole:.2f} | 1.000 |", flush=True)


if __name__ == "__main__":
    main()

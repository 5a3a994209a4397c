"""Throughput of a sweep in-process and on a local Ray instance, and the per-task overhead of Ray.

Prints the figures that ``docs/scaling.md`` quotes (run it at least twice: the machine may be shared)::

    .venv/bin/python experiments/ray_scaling.py [--points 512] [--max-batch 64] [--horizon 10]

1. The same sweep (scenario 1's MANN over weight seeds, ``--points`` points in groups of
   ``--max-batch``) in-process with 1 and 2 torch threads, and as Ray tasks of 1 CPU on local Ray
   instances of 1 and 2 CPUs (each Ray sweep twice: the first starts the worker processes).
2. Per-task overhead: one group of B plants sent to a warm 1-CPU Ray worker, the round trip less
   the task's time in the worker (stacking and pickling in the driver, scheduling, transfer,
   unpickling), fitted as ``a + b B``, against the same group solved in-process; also the time
   in the worker against in-process, a no-op task's round trip and the payload's size.
3. The driver's serial work per point (resolving the config, building the loop, stacking and
   pickling it), which bounds the throughput of any cluster.

With ``--store ROWS`` it measures the result store alone instead (``docs/scaling.md``): writing
ROWS rows of a real point's metrics in the groups the plan of a ROWS-point sweep makes (up to
``--store-group`` rows, each group one file: :class:`~mann_torch.runner.store.GroupStore`),
reading them all back as ``--resume`` does, and deriving the summaries from them as the sweep does
at its end, for the JSON store and (with pyarrow) the Parquet store::

    .venv/bin/python experiments/ray_scaling.py --store 100000 [--store-group 4096]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _sweep_file(folder: Path, points: int, max_batch: int, horizon: float) -> Path:
    p = folder / "scaling.yaml"
    data = {
        "name": "scaling",
        "base": str(ROOT / "configs" / "scenario1.yaml"),
        "max_batch": max_batch,
        "set": {
            "horizon": horizon,
            "changes": {"scenario": 1},
            "controllers": {"mann": {"memory": "dynamic"}},
            "output": {"tensorboard": False, "figures": False},
            "solver": {"solver": "fast"},
        },
        "grid": {"initial_weights.seed": list(range(points))},
        "max_points": max(points, 10_000),
    }
    p.write_text(yaml.safe_dump(data))
    return p


def _timed_sweep(path: Path, out: Path, backend=None) -> tuple[float, float, int]:
    """Wall seconds of the whole sweep, the groups' summed solve seconds and the points solved."""
    from mann_torch.runner.sweep import load_sweep, run_sweep

    t0 = time.perf_counter()
    sw, points = load_sweep(path)
    res = run_sweep(sw, points, out_dir=out, base_dir=path.parent, progress=False, backend=backend)
    wall = time.perf_counter() - t0
    return wall, sum(g["seconds"] for g in res.timing), len(res.rows)


def throughput(path: Path, tmp: Path) -> None:
    import ray

    from mann_torch.runner.ray_backend import RayBackend

    print("## Throughput (solves per second of the whole sweep, driver included)\n")
    print("| run | wall s | solves/s | summed group solve s |")
    print("|---|---|---|---|")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for r in range(2):
            wall, solve, n = _timed_sweep(path, tmp / f"local{threads}-{r}")
            what = f"in-process, {threads} thread(s), run {r + 1}"
            print(f"| {what} | {wall:.2f} | {n / wall:.1f} | {solve:.2f} |")
    torch.set_num_threads(1)
    for cpus in (1, 2):
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, logging_level="warning")
        try:
            for r in range(3):
                backend = RayBackend(cpus_per_task=1)
                wall, solve, n = _timed_sweep(path, tmp / f"ray{cpus}-{r}", backend=backend)
                what = "cold (workers start)" if r == 0 else f"warm, run {r}"
                print(
                    f"| Ray, {cpus} worker(s) of 1 CPU, {what} | {wall:.2f} | {n / wall:.1f} | {solve:.2f} |"
                )
        finally:
            ray.shutdown()
    print()


def _timed_task(task: dict, base: dict) -> float:
    """A group's task as a worker runs it, returning the seconds it took there."""
    from mann_torch.runner.plan import resolve_point
    from mann_torch.runner.sweep import solve_group_task

    t0 = time.perf_counter()
    solve_group_task(task, lambda _, values: resolve_point(base, values, task["controllers"]))
    return time.perf_counter() - t0


def overhead(path: Path, sizes: list[int], repeats: int) -> None:
    import ray
    from ray import cloudpickle

    from mann_torch.runner.builders import build_loop
    from mann_torch.runner.sweep import load_sweep, set_base, solve_and_measure, sweep_source

    torch.set_num_threads(1)
    sw, points = load_sweep(path)
    cfg = points[0].cfg
    loops = [build_loop(p.cfg, "mann") for p in points[: max(sizes)]]  # the in-process solve's
    base = set_base(sw, sweep_source(sw)["base"])  # what a worker resolves its points from
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, logging_level="warning")
    try:
        noop = ray.remote(lambda: None)
        ray.get(noop.remote())
        rtt = []
        for _ in range(50):
            t0 = time.perf_counter()
            ray.get(noop.remote())
            rtt.append(time.perf_counter() - t0)
        print("## Per-task overhead (1 thread, a warm 1-CPU worker; minimum over repeats)\n")
        print(f"no-op task round trip: median {1e3 * statistics.median(rtt):.2f} ms over 50\n")
        remote = ray.remote(_timed_task)
        base_ref = ray.put(base)
        ray.get(remote.remote(_task(points[:1], cfg), base_ref))  # the worker's first solve (imports, caches)
        print(
            "| B | in-process s | in the worker s | round trip s | overhead ms | overhead % of the "
            "in-process solve | payload kB | task + pickle ms |"
        )
        print("|---|---|---|---|---|---|---|---|")
        fits = []
        for B in sizes:
            group = loops[:B]
            local, inside, trip, prep = [], [], [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                solve_and_measure(cfg, group, list(range(B)), [None] * B)
                local.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                task = _task(points[:B], cfg)
                size = len(cloudpickle.dumps(task))
                prep.append(time.perf_counter() - t0)
                there = ray.get(remote.remote(task, base_ref))
                trip.append(time.perf_counter() - t0)
                inside.append(there)
            over = min(t - i for t, i in zip(trip, inside))  # the round trip less the work in the worker
            fits.append((B, over))
            print(
                f"| {B} | {min(local):.3f} | {min(inside):.3f} | {min(trip):.3f} | {1e3 * over:.1f} | "
                f"{100 * over / min(local):.2f} | {size / 1e3:.0f} | {1e3 * min(prep):.1f} |"
            )
        n = len(fits)
        mb = sum(b for b, _ in fits) / n
        mo = sum(o for _, o in fits) / n
        slope = sum((b - mb) * (o - mo) for b, o in fits) / sum((b - mb) ** 2 for b, _ in fits)
        print(f"\nfit: overhead = {1e3 * (mo - slope * mb):.1f} ms + {1e3 * slope:.3f} ms x B\n")
    finally:
        ray.shutdown()


def _task(points, cfg) -> dict:
    """A group's task as the sweep sends it (:func:`~mann_torch.runner.sweep.group_task`): the
    points' swept values, from which the worker resolves and builds their loops."""
    B = len(points)
    return {
        "cfg": cfg,
        "points": [p.index for p in points],
        "unique": [(p.values, "mann") for p in points],
        "where": list(range(B)),
        "bands": [None] * B,
        "controllers": None,
        "record": "minimal",
        "base_dir": None,
        "allow_import": [],
        "cwd": str(ROOT),
    }


def driver(path: Path) -> None:
    """The driver's serial work per point before the groups go out: resolving the configs, and
    planning the jobs and groups (one loop built and checked per structure class; workers build
    the groups' loops)."""
    from mann_torch.runner.budget import available_memory
    from mann_torch.runner.plan import make_plan
    from mann_torch.runner.sweep import load_sweep

    sw, points = load_sweep(path)
    t0 = time.perf_counter()
    for i in range(len(points)):
        points.resolve(i)
    t_load = (time.perf_counter() - t0) / len(points)
    t0 = time.perf_counter()
    plan = make_plan(sw, points, base_dir=path.parent, limit=available_memory())
    t_plan = (time.perf_counter() - t0) / len(points)
    print("## Driver's serial work per point (1 thread)\n")
    print(
        f"resolve the config {1e3 * t_load:.2f} ms; plan the points into {len(plan.groups)} groups "
        f"(resolving each once) {1e3 * t_plan:.3f} ms per point\n"
    )


def store(rows: int, group: int, tmp: Path) -> None:
    """Write a sweep of ``rows`` points (groups of ``group``, as the plan makes them) into the store
    and read it back, per store format, and derive the summaries from it (``points.csv``,
    ``points.md``, ``metrics.json``, ``summary.png``: the group files merged by point, as the
    sweep does at its end)."""
    import importlib.util

    from mann_torch.runner.plan import make_plan
    from mann_torch.runner.store import GroupStore
    from mann_torch.runner.sweep import _iter_rows, _shape, _write_outputs, load_sweep, run_sweep

    one = _sweep_file(tmp, 1, 1, 0.3)
    sw1, points1 = load_sweep(one)
    res = run_sweep(sw1, points1, out_dir=tmp / "one", base_dir=one.parent, progress=False)
    keys = list(sw1.grid)
    metrics = {k: v for k, v in res.rows[0].items() if k not in ("point", "controller", "group", *keys)}
    path = _sweep_file(tmp, rows, group, 0.3)
    sw, points = load_sweep(path)
    t0 = time.perf_counter()
    plan = make_plan(sw, points, base_dir=path.parent)
    t_plan = time.perf_counter() - t0
    formats = ["json"] + (["parquet"] if importlib.util.find_spec("pyarrow") else [])
    n_groups = len(plan.groups)
    print(f"## Result store: {rows:,} rows in {n_groups:,} groups of up to {group:,}\n")
    print(f"planning the {rows:,} points (not timed below): {t_plan:.1f} s\n")
    print(
        "| store | write s | write us/row | read s | read us/row | summaries s | summaries us/row "
        "| MB on disk |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for fmt in formats:
        run_dir = tmp / fmt
        (run_dir / "groups").mkdir(parents=True)
        st = GroupStore(run_dir, keys, fmt)
        timing = []
        t0 = time.perf_counter()
        for gi, g in enumerate(plan.groups):
            record = {
                "group": gi + 1,
                "size": len(g),
                "solved": len(g.unique),
                "mode": "batched",
                "seconds": 0.0,
            }
            st.write(gi, plan.members(gi), plan.values(gi), record, [metrics] * len(g))
            timing.append(record)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        read = sum(len(st.read(gi)["metrics"]) for gi in range(n_groups))
        t_read = time.perf_counter() - t0
        assert read == rows
        shape = _shape([metrics])
        t0 = time.perf_counter()
        count, failed = _write_outputs(
            run_dir,
            plan,
            _iter_rows(plan, st, {}, range(n_groups)),
            timing,
            shape,
            status="complete",
            figure=True,
        )
        t_out = time.perf_counter() - t0
        assert count == rows and not failed
        size = sum(f.stat().st_size for f in (run_dir / "groups").iterdir()) / 1e6
        print(
            f"| {fmt} | {t_write:.2f} | {1e6 * t_write / rows:.1f} | {t_read:.2f} "
            f"| {1e6 * t_read / rows:.1f} | {t_out:.2f} | {1e6 * t_out / rows:.1f} | {size:.1f} |"
        )
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--max-batch", type=int, default=64)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="1,4,16,64,256")
    ap.add_argument("--store", type=int, default=None, metavar="ROWS", help="measure the result store only")
    ap.add_argument("--store-group", type=int, default=4096, metavar="B")
    args = ap.parse_args()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    print("# OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "(unset)"), "python", *sys.argv)
    print(
        f"# ray_scaling: {time.strftime('%Y-%m-%d %H:%M %Z')}, {platform.node()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, commit {commit}\n"
    )
    if args.store is None:
        print(
            f"sweep: scenario 1, MANN, {args.points} seeds, horizon {args.horizon:g} s, "
            f"max_batch {args.max_batch}\n"
        )
    if args.store is not None:
        with tempfile.TemporaryDirectory(prefix="store-") as tmp:
            store(args.store, args.store_group, Path(tmp))
        return
    with tempfile.TemporaryDirectory(prefix="ray_scaling-") as tmp:
        tmp = Path(tmp)
        path = _sweep_file(tmp, args.points, args.max_batch, args.horizon)
        driver(path)
        overhead(path, [int(s) for s in args.sizes.split(",")], args.repeats)
        throughput(path, tmp)


if __name__ == "__main__":
    main()

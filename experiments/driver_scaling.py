r"""The sweep driver's time and peak memory per point, at growing point counts (``docs/scaling.md``).

Usage (a quiet machine, one torch thread)::

    OMP_NUM_THREADS=1 .venv/bin/python experiments/driver_scaling.py [--points 1000 10000 100000]
        [--horizon 0.05] [--ray] [--out docs/bench/driver_scaling.txt]

The sweep: scenario 1's MANN over weight seeds (``initial_weights.seed``: 0 ... P-1), no change in
the horizon, groups of ``max_batch`` 4096. Each line is one fresh Python process, so its peak
resident memory (``ru_maxrss``) is that run's alone:

* ``plan``: the driver's planning only (:func:`~mann_torch.runner.plan.make_plan`: every point
  resolved once and checked, one loop built per structure class, the groups formed);
* ``in-process``: the whole sweep solved in the process (``mann-torch sweep``'s default backend),
  run directory and tables included;
* ``Ray``: the same sweep on a local Ray instance with two 1-CPU workers; the driver solves
  nothing, so its peak is the driver's own;
* with ``--fixed-mmap``, ``in-process`` again with glibc's mmap threshold fixed
  (``MALLOC_MMAP_THRESHOLD_=131072``): what of the in-process growth is the allocator keeping
  the memory of earlier groups' solves (glibc raises its threshold as large blocks are freed).

``base MB`` is the process's resident memory once torch and the package are imported; ``per point``
divides the growth above it by P.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _sweep_file(folder: Path, points: int, horizon: float) -> Path:
    path = folder / f"sweep-{points}.yaml"
    data = {
        "name": f"driver-{points}",
        "base": str(ROOT / "configs" / "scenario1.yaml"),
        "set": {
            "horizon": horizon,
            "paper": None,
            "controllers": {"mann": {"memory": "dynamic"}},
            "output": {"tensorboard": False, "figures": False},
            "solver": {"dt_out": horizon / 5},
        },
        "controllers": ["mann"],
        "grid": {"initial_weights.seed": list(range(points))},
        "max_points": points,
    }
    path.write_text(json.dumps(data))
    return path


def child(mode: str, path: Path, out: Path) -> dict:
    """One measurement in this (fresh) process: ``mode`` is ``plan``, ``local`` or ``ray``."""
    import resource

    import torch  # noqa: F401 - in the base

    from mann_torch.runner.budget import available_memory
    from mann_torch.runner.plan import make_plan
    from mann_torch.runner.sweep import load_sweep, run_sweep

    def rss_mb() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6

    base = rss_mb()
    sw, points = load_sweep(path)
    t0 = time.perf_counter()
    if mode == "plan":
        plan = make_plan(sw, points, base_dir=path.parent, limit=available_memory())
        groups = len(plan.groups)
    else:
        backend = None
        if mode == "ray":
            from mann_torch.runner.ray_backend import RayBackend

            os.environ.setdefault("RAY_worker_niceness", "0")
            backend = RayBackend(cpus_per_task=1)
        res = run_sweep(sw, points, out_dir=out, base_dir=path.parent, progress=False, backend=backend)
        assert res.results == len(points) and not res.failed, (res.results, len(res.failed))
        groups = len(res.timing)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
    return {"mode": mode, "points": len(points), "groups": groups, "wall": wall, "base": base, "peak": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[1000, 10_000, 100_000])
    ap.add_argument("--horizon", type=float, default=0.05)
    ap.add_argument("--ray", action="store_true", help="also on a local Ray instance with two workers")
    ap.add_argument(
        "--fixed-mmap", action="store_true", help="also in-process with glibc's mmap threshold fixed"
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the report here")
    ap.add_argument("--child", nargs=3, metavar=("MODE", "SWEEP", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        mode, path, out = args.child
        print(json.dumps(child(mode, Path(path), Path(out))))
        return
    import torch

    import mann_torch

    lines = [
        "# OMP_NUM_THREADS=1 python experiments/driver_scaling.py "
        f"--points {' '.join(map(str, args.points))} --horizon {args.horizon:g}"
        + (" --ray" if args.ray else "")
        + (" --fixed-mmap" if args.fixed_mmap else ""),
        f"# driver_scaling: {time.strftime('%Y-%m-%d %H:%M %Z')}, {platform.node()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, mann_torch {mann_torch.__version__}, commit {_commit()}",
        "",
        f"sweep: scenario 1, MANN, P weight seeds, horizon {args.horizon:g} s, max_batch 4096, "
        "one torch thread",
        "",
        "| run | P | groups | wall s | ms per point | base MB | peak MB | peak - base, bytes per point |",
        "|---|---|---|---|---|---|---|---|",
    ]
    print("\n".join(lines), flush=True)
    modes = ["plan", "local"] + (["ray"] if args.ray else []) + (["fixed"] if args.fixed_mmap else [])
    names = {
        "plan": "plan only",
        "local": "in-process",
        "ray": "Ray, 2 workers of 1 CPU",
        "fixed": "in-process, glibc mmap threshold fixed",
    }
    with tempfile.TemporaryDirectory(prefix="driver_scaling-") as tmp:
        for mode in modes:
            for P in args.points:
                path = _sweep_file(Path(tmp), P, args.horizon)
                env = {**os.environ, "OMP_NUM_THREADS": "1"}
                if mode == "fixed":
                    env["MALLOC_MMAP_THRESHOLD_"] = "131072"
                proc = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--child",
                        "local" if mode == "fixed" else mode,
                        str(path),
                        str(Path(tmp) / f"out-{mode}-{P}"),
                    ],
                    capture_output=True,
                    text=True,
                    env=env,
                    check=False,
                )
                if proc.returncode != 0:
                    raise SystemExit(f"driver_scaling: {mode} at P={P} failed:\n{proc.stderr[-3000:]}")
                r = json.loads(proc.stdout.strip().splitlines()[-1])
                line = (
                    f"| {names[mode]} | {P:,} | {r['groups']} | {r['wall']:.1f} | {1e3 * r['wall'] / P:.3f} "
                    f"| {r['base']:.0f} | {r['peak']:.0f} | {1e6 * (r['peak'] - r['base']) / P:,.0f} |"
                )
                lines.append(line)
                print(line, flush=True)
    if args.out is not None:
        args.out.write_text("\n".join(lines) + "\n")


def _commit() -> str:
    """The checkout's commit, marked where tracked files differ from it."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True
        ).stdout

    try:
        head = git("rev-parse", "--short", "HEAD").strip()
        dirty = git("status", "--porcelain", "--untracked-files=no").strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (" with uncommitted changes" if dirty else "")


if __name__ == "__main__":
    main()

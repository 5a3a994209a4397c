"""Benchmark of the online controller and the gymnasium environments, per core.

Times, with one torch thread (``torch.set_num_threads(1)``) and the paper's plant, controller and
``y_d = 0.1``:

* ``OnlineController.step`` at batch 1 and at a big batch (default 4096), 1 ms sample period, one
  RK4 step per interval: today's path (``rhs="reference"``, torchdiffeq over the paper-order
  right-hand side), the stacked path (``rhs="stacked"``, eager) and, with ``--compile``, the
  compiled stacked path (``compile=True``; the first step's compile time is reported apart);
* beside them the floors: one eager evaluation of the stacked right-hand side
  (``StackedField``) at that batch -- an RK4 interval needs four, the first of which also gives
  ``u`` -- and one copy of the closed-loop state (the memory traffic a step cannot avoid);
* with ``--compile --chunk-sizes 64,128,...``, the compiled step of a controller of each of those
  sizes alone (each one graph: the graph a chunk of that size in a bigger batch runs, there with its
  state colder in the cache), and the fixed cost per call extrapolated from the two smallest
  (:func:`by_size`): what the chunk size of a big batch trades, the calls' fixed cost against the
  cache;
* ``StrictFeedbackEnv.step`` (RK4, the default, and torchdiffeq's dopri5) and
  ``StrictFeedbackVectorEnv.step`` at B plants (default 1024), as plant-steps per second, beside
  gymnasium's ``SyncVectorEnv`` of single environments.

Each figure is the median over ``--rounds`` rounds of ``--reps`` calls (after a warm-up call).
Prints the tables, then the speed goals (:data:`TARGETS`) as ratios -- the measured time over
the goal's, so a ratio of at most 1 meets it -- each with the physical floor beside it where
there is one; or one JSON object with ``--json`` (the goals under ``"targets"``). Timings on a
loaded machine are provisional: run it on a quiet one for figures of record (docs/online.md
names the command)::

    python experiments/bench_online.py [--compile] [--json] [--out FILE] [--batches 1,4096] \\
        [--vector-batch 1024] [--chunk-sizes 64,128,256,512] [--retain-freed-memory] [--quick]

``--quick`` is a smoke run (small batches, few calls, a second or so before any compilation):
it checks that every path and table runs, and its figures are not the goals' batches.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time

import numpy as np
import torch

import mann_torch as mt
from mann_torch.online import ONLINE_CHUNK
from mann_torch.solve.dopri5 import BATCH_LAST_MIN, compiled
from mann_torch.solve.stacked import StackedField

DT = 1e-3


def _timed(fn, reps: int, rounds: int) -> float:
    """Median seconds per call over ``rounds`` rounds of ``reps`` calls (one warm-up call first)."""
    fn()
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(reps):
            fn()
        times.append((time.perf_counter() - start) / reps)
    return statistics.median(times)


def _online(batch: tuple, **kw) -> tuple[mt.OnlineController, torch.Tensor]:
    ctrl = mt.BacksteppingMANN(2, seed=0)
    online = mt.OnlineController(ctrl, mt.paper_plant(), mt.Constant(0.1), **kw)
    x = 0.01 + torch.zeros(*batch, 2)
    return online, x


#: The speed goals: (key, what, batch the goal is stated at, the measured figure's place in the
#: result, the goal in microseconds per plant-step, the floor's place or None). A throughput goal
#: (plant-steps per second) is stated as its time per plant-step: 1e5 per s is 10 us.
TARGETS = (
    ("online_b1", "OnlineController.step at batch 1", 1, ("online", "1"), 100.0, ("online", "1", "floor")),
    (
        "online_b4096",
        "OnlineController.step per plant-step at batch 4096",
        4096,
        ("online", "4096"),
        1.0,
        ("online", "4096", "floor"),
    ),
    ("vector_b1024", "vector env, >= 1e5 plant-steps/s at B = 1024", 1024, ("envs", "vector"), 10.0, None),
    ("env_single", "single env step (RK4)", 1, ("envs", "env_rk4"), 200.0, None),
)
ONLINE_PATHS = ("reference", "stacked", "compiled")


def _at(result: dict, where: tuple):
    for key in where:
        if not isinstance(result, dict) or key not in result:
            return None
        result = result[key]
    return result


def _floors_us(floor: dict | None, B: int) -> tuple[float | None, float | None, float | None]:
    """Three floors of one online step, per plant-step: the memory floor -- one copy of the
    closed-loop state, the traffic no step can avoid (the physical floor) --, the eager floor:
    the ``evals_per_step`` eager stacked-field evaluations a step makes, plus that copy (what an
    uncompiled step cannot beat), and the compiled floor: as many compiled evaluations of the whole
    batch at once, each on a state already in the cache, plus the copy: a reference rather than a
    bound, since the compiled step evaluates big batches in chunks (``None`` without ``--compile``
    and below ``BATCH_LAST_MIN`` plants, where the batch-first step is one graph that beats four
    separate calls)."""
    if floor is None:
        return None, None, None
    copy = floor["state_copy_us"] / B
    compiled = floor.get("compiled_field_eval_us")
    evals = floor["evals_per_step"]
    return (
        copy,
        copy + evals * floor["field_eval_us"] / B,
        None if compiled is None else copy + evals * compiled / B,
    )


def targets(result: dict) -> list[dict]:
    """The goals of :data:`TARGETS` against ``result`` (what :func:`main` measured): per goal and
    measured path, the figure in us per plant-step, ``ratio`` = figure / goal (at most 1 meets it),
    the floors beside it (:func:`_floors_us`; online goals only), and the batch measured
    (``at_goal_batch`` false in a ``--quick`` run)."""
    rows = []
    for key, what, B_goal, where, goal_us, floor_at in TARGETS:
        found = None
        if where[0] == "online":  # the batch measured closest to the goal's
            batches = [int(b) for b in result.get("online", {})]
            if batches:
                B = min(batches, key=lambda b: (abs(math.log(b) - math.log(B_goal)), -b))
                where = ("online", str(B))
                floor_at = ("online", str(B), "floor")
                found = [(p, _at(result, (*where, p))) for p in ONLINE_PATHS]
                found = [(p, v["us_per_plant_step"], B) for p, v in found if v is not None]
        else:
            v = _at(result, where)
            if v is not None:
                B = v.get("num_envs", 1)
                found = [(where[-1], 1e6 / v["plant_steps_per_s"], B)]
        for path, us, B in found or []:
            memory_floor, eager_floor, compiled_floor = _floors_us(
                _at(result, floor_at) if floor_at else None, B
            )
            rows.append(
                dict(
                    key=key,
                    what=what,
                    path=path,
                    batch=B,
                    at_goal_batch=B_goal == B,
                    us_per_plant_step=us,
                    goal_us_per_plant_step=goal_us,
                    ratio=us / goal_us,
                    meets=us <= goal_us,
                    memory_floor_us_per_plant_step=memory_floor,
                    eager_floor_us_per_plant_step=eager_floor,
                    compiled_floor_us_per_plant_step=compiled_floor,
                )
            )
    return rows


def bench_online(B: int, reps: int, rounds: int, compile: bool) -> dict:
    """Microseconds per step (and per plant-step) of the three paths at batch ``B``, and the floors."""
    batch = () if B == 1 else (B,)
    out = {}
    paths = [("reference", dict(rhs="reference")), ("stacked", dict(rhs="stacked"))]
    if compile:
        paths.append(("compiled", dict(compile=True)))
    for name, kw in paths:
        n = reps if name != "reference" or B == 1 else max(1, reps // 10)
        online, x = _online(batch, **kw)
        first, s = _steps_timed(online, x, n, rounds)
        out[name] = {"us_per_step": s * 1e6, "us_per_plant_step": s * 1e6 / B}
        if name == "compiled":
            out[name]["first_step_s"] = first
    # the floors: one eager evaluation of the stacked field of the closed loop (the layout the step
    # uses: (D, B) columns from BATCH_LAST_MIN plants), and one copy of the state
    loop = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, seed=0), mt.Constant(0.1))
    ones = torch.ones(2)
    f = StackedField(loop, ones, ones * 0, batch)
    S = loop.initial_state(x)
    t = torch.zeros(())
    if B >= BATCH_LAST_MIN:
        S = S.t().contiguous()
        f = f.batch_last
    with torch.inference_mode():
        field = _timed(lambda: f(t, S), reps, rounds)
        copy = _timed(lambda: S.clone(), reps, rounds)
    out["floor"] = {
        "field_eval_us": field * 1e6,
        "field_eval_us_per_plant": field * 1e6 / B,
        "state_copy_us": copy * 1e6,
        "evals_per_step": 4,
    }
    if compile and B >= BATCH_LAST_MIN:  # the formulation the compiled step uses: columns, traceable
        # (below BATCH_LAST_MIN a step is one graph, cheaper than four separate calls: no floor)
        fc = StackedField(loop, ones, ones * 0, batch, traceable=True, gather_below=0).batch_last
        g = compiled(lambda t, S: fc(t, S), dynamic=False)
        with torch.inference_mode():
            field_c = _timed(lambda: g(t, S), reps, rounds)
        out["floor"]["compiled_field_eval_us"] = field_c * 1e6
    return out


def by_size(us_per_step: dict[int, float]) -> dict:
    """The compiled step at each batch size (``us_per_step``, at least two sizes): per size, us per
    plant-step and the added us per added plant from the size before; the fixed cost per call (the
    straight line through the two smallest sizes at ``B = 0``); and the cheapest size per plant-step."""
    sizes = sorted(us_per_step)
    if len(sizes) < 2:
        raise ValueError(f"by_size: expected at least two batch sizes, got {sizes}")
    rows, before = {}, None
    for B in sizes:
        us = us_per_step[B]
        added = None if before is None else (us - us_per_step[before]) / (B - before)
        rows[str(B)] = {"us_per_step": us, "us_per_plant_step": us / B, "added_us_per_added_plant": added}
        before = B
    a, b = sizes[:2]
    best = min(sizes, key=lambda B: us_per_step[B] / B)
    return {
        "sizes": rows,
        "fixed_us_per_call": us_per_step[a] - rows[str(b)]["added_us_per_added_plant"] * a,
        "cheapest": {"batch": best, "us_per_plant_step": us_per_step[best] / best},
    }


def bench_sizes(sizes: list[int], reps: int, rounds: int) -> dict:
    """:func:`by_size` of the compiled step of a controller of each size alone (one graph each)."""
    return by_size({B: _steps_timed(*_online((B,), compile=True), reps, rounds)[1] * 1e6 for B in sizes})


def _steps_timed(online: mt.OnlineController, x: torch.Tensor, reps: int, rounds: int) -> tuple[float, float]:
    """``(first step s, median s per step)`` of ``online`` at ``x``, one sample period apart: the first
    step builds (and compiles) the path, then :func:`_timed`."""
    start = time.perf_counter()
    online.step(x, 0.0, DT)
    first = time.perf_counter() - start
    clock = {"k": 1}

    def step():
        online.step(x, clock["k"] * DT, DT)
        clock["k"] += 1

    return first, _timed(step, reps, rounds)


def bench_envs(B: int, reps: int, rounds: int, quick: bool = False) -> dict:
    """The single environment's step (RK4, dopri5) and the vector environment's at ``B`` plants."""
    import gymnasium as gym

    from mann_torch.envs import ENV_ID, StrictFeedbackEnv, StrictFeedbackVectorEnv

    out = {}
    for integrator in ("rk4", "dopri5"):
        env = StrictFeedbackEnv(dt=DT, t_end=1e3, integrator=integrator)
        env.reset(seed=0)
        a = np.array([0.0], dtype=np.float32)  # the zero action: the plant stays in its box

        def step(env=env, a=a) -> None:  # an ended episode (not expected here) starts again
            if any(env.step(a)[2:4]):
                env.reset()

        s = _timed(step, reps, rounds)
        out[f"env_{integrator}"] = {"us_per_step": s * 1e6, "plant_steps_per_s": 1 / s}
    vec = StrictFeedbackVectorEnv(B, dt=DT, t_end=1e3)
    vec.reset(seed=0)
    a = np.zeros((B, 1), dtype=np.float32)
    s = _timed(lambda: vec.step(a), max(1, reps // 10), rounds)
    out["vector"] = {"num_envs": B, "us_per_step": s * 1e6, "plant_steps_per_s": B / s}
    n_sync = 2 if quick else 8
    sync = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID, dt=DT, t_end=1e3) for _ in range(n_sync)])
    sync.reset(seed=0)
    a = np.zeros((n_sync, 1), dtype=np.float32)
    s = _timed(lambda: sync.step(a), max(1, reps // 10), rounds)
    out["sync_vector_of_single_envs"] = {
        "num_envs": n_sync,
        "us_per_step": s * 1e6,
        "plant_steps_per_s": n_sync / s,
    }
    sync.close()
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="1,4096", help="online-controller batch sizes")
    parser.add_argument("--vector-batch", type=int, default=1024, help="plants of the vector environment")
    parser.add_argument("--reps", type=int, default=200, help="calls per round (fewer for big batches)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--compile", action="store_true", help="also the compiled online step")
    parser.add_argument(
        "--chunk-sizes",
        help=f"with --compile: also a controller of each size alone ({BATCH_LAST_MIN} to {ONLINE_CHUNK})",
    )
    parser.add_argument("--no-envs", action="store_true", help="skip the environments")
    parser.add_argument("--retain-freed-memory", action="store_true", help="tune glibc malloc first")
    parser.add_argument("--quick", action="store_true", help="a smoke run: batches 1,64, few calls")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--out", help="also write the JSON object to this file")
    args = parser.parse_args(argv)
    sizes = _chunk_sizes(parser, args)
    if args.quick:
        args.batches, args.vector_batch, args.reps, args.rounds = "1,64", 64, 3, 1
    torch.set_num_threads(1)  # per core
    torch.set_default_dtype(torch.float64)
    tuned = False
    if args.retain_freed_memory:
        from mann_torch.runner.allocator import retain_freed_memory

        tuned = retain_freed_memory()
    result = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "torch": torch.__version__,
        },
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "threads": torch.get_num_threads(),
        "retain_freed_memory": tuned,
        "quick": args.quick,
        "online": {},
    }
    for B in (int(b) for b in args.batches.split(",")):
        reps = args.reps if B < 64 else max(2, args.reps // 50)
        result["online"][str(B)] = bench_online(B, reps, args.rounds, args.compile)
    if sizes:
        result["compiled_by_batch"] = bench_sizes(sizes, max(2, args.reps // 4), args.rounds)
    if not args.no_envs:
        result["envs"] = bench_envs(args.vector_batch, args.reps, args.rounds, quick=args.quick)
    result["targets"] = targets(result)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=1)
    if args.json:
        print(json.dumps(result, indent=1))
        return result
    print(f"one torch thread; {result['machine']['platform']}; torch {torch.__version__}; {result['date']}")
    print("\nOnlineController.step (1 ms, one RK4 step per interval):")
    print("| B | path | us per step | us per plant-step |")
    print("|---|---|---|---|")
    for B, paths in result["online"].items():
        for name, v in paths.items():
            if name == "floor":
                needs = v["evals_per_step"]
                print(
                    f"| {B} | floor: one stacked-field eval (a step needs {needs}) | "
                    f"{v['field_eval_us']:.1f} | {v['field_eval_us_per_plant']:.3f} |"
                )
                if "compiled_field_eval_us" in v:
                    us = v["compiled_field_eval_us"]
                    print(f"| {B} | floor: one compiled stacked-field eval | {us:.1f} | {us / int(B):.3f} |")
                print(f"| {B} | floor: one copy of the state | {v['state_copy_us']:.1f} | |")
            else:
                extra = f" (first step {v['first_step_s']:.0f} s)" if "first_step_s" in v else ""
                print(f"| {B} | {name}{extra} | {v['us_per_step']:.1f} | {v['us_per_plant_step']:.3f} |")
    if "envs" in result:
        print("\nEnvironments (1 ms samples):")
        print("| environment | us per step | plant-steps per s |")
        print("|---|---|---|")
        for name, v in result["envs"].items():
            label = name + (f" (B = {v['num_envs']})" if "num_envs" in v else "")
            print(f"| {label} | {v['us_per_step']:.1f} | {v['plant_steps_per_s']:.3g} |")
    print("\nSpeed goals (us per plant-step; ratio = measured / goal, at most 1 meets it):")
    print(
        "| goal | path | B | measured | goal | ratio | meets | memory floor | eager floor | compiled floor |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in result["targets"]:
        B = f"{r['batch']}" + ("" if r["at_goal_batch"] else " (not the goal's)")
        floors = [r[f"{k}_floor_us_per_plant_step"] for k in ("memory", "eager", "compiled")]
        floors = " | ".join("" if f is None else f"{f:.3g}" for f in floors)
        meets = "yes" if r["meets"] else "no"
        print(
            f"| {r['what']} | {r['path']} | {B} | {r['us_per_plant_step']:.3g} | "
            f"{r['goal_us_per_plant_step']:g} | {r['ratio']:.3g} | {meets} | {floors} |"
        )
    if "compiled_by_batch" in result:
        by = result["compiled_by_batch"]
        print(
            "\nThe compiled step of a controller of each size alone (one graph each; a chunk of a"
            "\nbigger batch runs the graph of its size, with its state colder in the cache):"
        )
        print("| B | us per step | us per plant-step | added us per added plant |")
        print("|---|---|---|---|")
        for B, v in by["sizes"].items():
            added = v["added_us_per_added_plant"]
            added = "" if added is None else f"{added:.3f}"
            print(f"| {B} | {v['us_per_step']:.1f} | {v['us_per_plant_step']:.3f} | {added} |")
        best = by["cheapest"]
        print(
            f"fixed cost per call (the two smallest sizes' line at B = 0): {by['fixed_us_per_call']:.1f} us; "
            f"cheapest per plant-step: B = {best['batch']}, {best['us_per_plant_step']:.3f} us"
        )
    return result


def _chunk_sizes(parser: argparse.ArgumentParser, args) -> list[int]:
    """``--chunk-sizes`` as sorted ints (``[]`` without it); a parser error for a bad one."""
    if not args.chunk_sizes:
        return []
    if not args.compile:
        parser.error("--chunk-sizes: needs --compile (the sizes' compiled steps)")
    try:
        sizes = sorted({int(b) for b in args.chunk_sizes.split(",")})
    except ValueError:
        parser.error(f"--chunk-sizes: expected comma-separated integers, got {args.chunk_sizes!r}")
    bad = [b for b in sizes if not BATCH_LAST_MIN <= b <= ONLINE_CHUNK]
    if bad or len(sizes) < 2:
        parser.error(
            f"--chunk-sizes: expected at least two sizes from {BATCH_LAST_MIN} to {ONLINE_CHUNK} "
            f"(the chunk's layout, and no chunking within a size), got {args.chunk_sizes!r}"
        )
    return sizes


if __name__ == "__main__":
    main()

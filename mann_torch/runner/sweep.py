"""Parameter sweeps as batched solves.

A sweep config names a base experiment and the values to sweep, by dotted key:

.. code-block:: yaml

    base: scenario1.yaml            # an experiment config (relative to this file)
    set: {horizon: 30}              # fixed overrides of the base
    grid:                           # cartesian product
      constants.c_w: [0.0, 0.25, 0.5, 0.75, 1.0]
      initial_weights.seed: [0, 1, 2]
    zip: {}                         # lists of equal length, varied together
    controllers: [nn, mann]         # which of the base's controllers (default: all)
    summary: {x: constants.c_w, change: 2}

Every (point, controller) becomes one closed loop; loops of the same structure (same
memory mode, N, n_s, plant form, change times, solver) are stacked and solved together
as one batched solve. Points whose solves are identical (they differ only in constants
their memory mode leaves unused) are solved once; groups with more than ``max_batch``
(default 4096) distinct solves are split. A group whose batched solve fails is re-solved
point by point, so a diverging point is reported as failed without losing the others.

Before anything is built the number of points is checked against ``max_points`` (default
10,000); before anything is solved, every point's config, plant, weights and reference, and the
memory of the loops and of the largest batched solve (:mod:`~mann_torch.runner.budget`). The
run directory's ``points.csv``, ``points.md`` and ``metrics.json`` are rewritten after every
group, and ``status.json`` says how many groups are done (:mod:`~mann_torch.runner.rundir`), so
an interrupted sweep keeps the groups it finished. The command's exit status is 1 when any
point failed.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from pydantic import Field, ValidationError, model_validator

from ..errors import ConfigError, OutputError
from ..outputs.report import fmt_time
from ..solve.simulate import simulate
from .batching import stack_loops
from .budget import (
    available_memory,
    check_memory,
    check_work,
    dominant_key,
    estimate_solve,
    format_bytes,
    output_points,
    state_layout,
)
from .builders import MAX_ORDER, build_loop, build_plant
from .config import (
    ExperimentConfig,
    Name,
    Number,
    StrictModel,
    Text,
    apply_overrides,
    format_validation_error,
    parse_config,
    read_config_file,
)
from .experiment import (
    AUTO,
    ProgressBar,
    check_start,
    controller_metrics,
    failure_status,
    one_line,
    settling_band,
)
from .rundir import RunStatus, atomic_write_text, new_run_dir

__all__ = ["SweepConfig", "SweepPoint", "load_sweep", "sweep_from_mapping", "run_sweep", "run_sweep_cli"]


#: A sweep file's sections of user-named entries (:func:`~mann_torch.runner.config.apply_overrides`).
SWEEP_NAMED_ENTRIES = {("set", "controllers"): "controller in set.controllers"}


class SummarySpec(StrictModel):
    x: Text | None = None
    change: Annotated[int, Number, Field(ge=1)] = 1


class SweepConfig(StrictModel):
    """The sweep section (see the module docstring)."""

    name: Name = "sweep"
    base: Text | None = None
    set: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    zip: dict[str, list[Any]] = Field(default_factory=dict)
    controllers: list[Text] | None = None
    summary: SummarySpec = Field(default_factory=SummarySpec)
    out: Text = "runs"
    max_batch: Annotated[int, Number, Field(ge=1)] = 4096
    max_points: Annotated[int, Number, Field(ge=1)] = 10_000

    @model_validator(mode="after")
    def _check(self):
        for k, v in {**self.grid, **self.zip}.items():
            if not v:
                raise ConfigError(f"expected a non-empty list of values, got {v!r}", key=k)
        lens = {len(v) for v in self.zip.values()}
        if len(lens) > 1:
            raise ConfigError(f"expected lists of equal length, got lengths {sorted(lens)}", key="zip")
        both = set(self.grid) & set(self.zip)
        if both:
            raise ConfigError(f"a key may be in grid or zip, not both: {sorted(both)}", key=sorted(both)[0])
        keys = list(self.grid) + list(self.zip)
        if self.summary.x is not None and self.summary.x not in keys:
            raise ConfigError(
                f"expected one of the swept keys {keys}, got {self.summary.x!r} (the figure would be empty)",
                key="summary.x",
            )
        count = self.n_points()
        if count > self.max_points:
            sizes = " x ".join(str(len(v)) for v in self.grid.values())
            raise ConfigError(
                f"expected at most max_points = {self.max_points:,} points, got {count:,} "
                f"(grid {sizes or '1'}"
                f"{f' x zip {len(next(iter(self.zip.values())))}' if self.zip else ''}); shrink the grid or "
                "raise max_points",
                key="grid",
            )
        return self

    def n_points(self) -> int:
        """Points of the sweep: the grid's product times the zip's length."""
        count = math.prod(len(v) for v in self.grid.values())
        return count * (len(next(iter(self.zip.values()))) if self.zip else 1)


class SweepPoint:
    """One sweep point: its index, swept values and resolved experiment config."""

    def __init__(self, index: int, values: dict[str, Any], cfg: ExperimentConfig):
        self.index, self.values, self.cfg = index, values, cfg


def _fmt_override(key: str, value: Any) -> str:
    return f"{key}={json.dumps(value)}"


def load_sweep(path: str | Path, overrides: list[str] | None = None) -> tuple[SweepConfig, list[SweepPoint]]:
    """Read a sweep file and resolve every point's experiment config (all validated up front)."""
    path = Path(path)
    raw = apply_overrides(read_config_file(path), overrides or [], named=SWEEP_NAMED_ENTRIES)
    return sweep_from_mapping(raw, path)


def sweep_from_mapping(raw: dict, path: Path) -> tuple[SweepConfig, list[SweepPoint]]:
    """:func:`load_sweep` of a mapping already read (and overridden) from the file ``path``, whose
    folder a relative ``base`` is found in."""
    try:
        sw = SweepConfig.model_validate(raw)
    except ValidationError as exc:
        raise format_validation_error(exc) from None
    base: dict = {}
    if sw.base is not None:
        bp = Path(sw.base)
        if not bp.is_absolute():
            bp = path.parent / bp
        base = read_config_file(bp, key="base")
    base.pop("paper", None)  # sweep tables do not show the paper's values
    base = apply_overrides(base, [_fmt_override(k, v) for k, v in sw.set.items()])
    keys = list(sw.grid)
    combos = list(itertools.product(*[sw.grid[k] for k in keys])) or [()]
    zip_rows = [dict(zip(sw.zip, row)) for row in zip(*sw.zip.values())] if sw.zip else [{}]
    points = []
    for combo in combos:
        for zrow in zip_rows:
            values = {**dict(zip(keys, combo)), **zrow}
            data = apply_overrides(base, [_fmt_override(k, v) for k, v in values.items()])
            try:
                cfg = parse_config(data)
            except ConfigError as exc:
                raise ConfigError(f"sweep point {values}: {exc}", key=exc.key) from None
            if sw.controllers is not None:
                missing = [c for c in sw.controllers if c not in cfg.controllers]
                if missing:
                    raise ConfigError(
                        f"expected controller names from {sorted(cfg.controllers)}, got {missing}",
                        key="controllers",
                    )
                cfg = cfg.model_copy(update={"controllers": {c: cfg.controllers[c] for c in sw.controllers}})
            points.append(SweepPoint(len(points), values, cfg))
    return sw, points


def _structure_key(loop, cfg: ExperimentConfig) -> tuple:
    """Loops with equal keys can be stacked into one batch."""
    shapes = tuple((k, tuple(v.shape)) for k, v in loop.named_buffers())
    ch = tuple((c.t, c.kind, c.components) for c in loop.changes.changes)
    plant = (
        type(loop.plant).__name__,
        cfg.plant.factory,
        json.dumps(cfg.plant.params, sort_keys=True) if cfg.plant.factory else "",
    )
    modes = tuple(getattr(s, "memory", None) for s in loop.controller.steps)
    return (
        plant,
        type(loop.reference).__name__,
        shapes,
        ch,
        modes,
        cfg.horizon,
        cfg.solver.model_dump_json(),
        cfg.settling.model_dump_json(),
    )


def _solve_fingerprint(loop, x0) -> bytes:
    """A digest of everything the solve of ``loop`` from ``x0`` depends on.

    Every buffer of the loop, the changes and ``x0`` -- except the constants that a step's
    memory mode leaves unused (``c_w`` and ``mu`` without memory, ``mu`` for the static
    ablation, the controller's ``k_z`` when no step has a memory state): so the NN points of
    a ``c_w`` sweep, for example, are one solve.
    """
    steps = list(loop.controller.steps)
    skip = set()
    for i, st in enumerate(steps):
        mode = getattr(st, "memory", None)
        if mode == "off":
            skip |= {f"controller.steps.{i}.c_w", f"controller.steps.{i}.mu"}
        elif mode == "static":
            skip.add(f"controller.steps.{i}.mu")
    if not any(getattr(st, "memory", None) == "dynamic" for st in steps):
        skip.add("controller.k_z")
    h = hashlib.sha256()

    def add(tag: str, v) -> None:
        a = np.ascontiguousarray(torch.as_tensor(v).detach().cpu().numpy())
        h.update(f"{tag}|{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())

    for name, buf in loop.named_buffers():
        if name not in skip:
            add(name, buf)
    for c in loop.changes.changes:
        add(f"change|{c.t!r}|{c.kind}|{c.components}", c.value)
    add("x0", x0)
    return h.digest()


def _unique(members: list) -> tuple[list, list[int]]:
    """The members with distinct solves, and for each member the index of its solve among them."""
    first: dict[bytes, int] = {}
    unique, where = [], []
    for m in members:
        fp = _solve_fingerprint(m[2], m[3])
        if fp not in first:
            first[fp] = len(unique)
            unique.append(m)
        where.append(first[fp])
    return unique, where


def run_sweep(
    sw: SweepConfig,
    points: list[SweepPoint],
    *,
    out_dir: str | Path | None = None,
    base_dir: Path | None = None,
    progress: bool = True,
    raw_text: str | None = None,
    allow_import: tuple[str, ...] = (),
    max_memory: int | str | None = AUTO,
) -> tuple[Path, list[dict]]:
    """Solve all points (batched by structure) and write the sweep's run directory.

    Returns the directory and one row per (point, controller) with the swept values,
    status and metrics. ``allow_import`` and ``max_memory`` as for
    :func:`~mann_torch.runner.experiment.prepare_experiment`.

    Raises
    ------
    ConfigError
        Before anything is written, for a point that cannot run or a sweep that does not fit.
    KeyboardInterrupt
        After ``status.json`` says ``interrupted`` (the groups finished are written); its
        ``run_dir`` attribute names the directory.
    """
    run_dir, rows, _ = _run_sweep(
        sw,
        points,
        out_dir=out_dir,
        base_dir=base_dir,
        progress=progress,
        raw_text=raw_text,
        allow_import=allow_import,
        max_memory=max_memory,
    )
    return run_dir, rows


def _groups(jobs: list, max_batch: int) -> list[tuple[list, list, list[int]]]:
    """The batched solves: ``(members, distinct solves, for each member the index of its solve)`` each.

    Jobs of one structure are deduplicated first (points that differ only in unused
    constants are one solve), then their distinct solves are split into chunks of at most
    ``max_batch``: per-plant cost grows past ~8k plants (allocator page faults). A chunk's
    members are the jobs whose solve is in it, in their original order.
    """
    by_key: dict[tuple, list] = {}
    for job in jobs:
        by_key.setdefault(_structure_key(job[2], job[0].cfg), []).append(job)
    groups = []
    for members in by_key.values():
        unique, where = _unique(members)
        for lo in range(0, len(unique), max_batch):
            hi = min(lo + max_batch, len(unique))
            mine = [(m, w - lo) for m, w in zip(members, where) if lo <= w < hi]
            groups.append(([m for m, _ in mine], unique[lo:hi], [w for _, w in mine]))
    return groups


def _check_jobs_memory(points: list[SweepPoint], base_dir, allow_import, limit) -> None:
    """Refuse, before building any, closed loops whose buffers (and their stacked copies) exceed
    ``limit``: each loop's state size comes from its layout (:func:`~.budget.state_layout`); a
    factory's plant is built once per distinct factory and parameters, for its order."""
    orders: dict[tuple, int] = {}
    held, count, largest = 0, 0, 0
    for p in points:
        cfg = p.cfg
        n = cfg.plant.order()
        if cfg.plant.factory is not None:
            key = (cfg.plant.factory, json.dumps(cfg.plant.params, sort_keys=True, default=repr))
            if key not in orders:
                try:
                    orders[key] = build_plant(cfg, base_dir, allow_import=allow_import).n
                except ConfigError as exc:
                    raise ConfigError(f"sweep point {p.values}: {exc}", key=exc.key) from None
            n = orders[key]
        if n is None or n > MAX_ORDER:
            continue  # the point's build reports it
        for name in cfg.controllers:
            D = state_layout(cfg, name, n).D
            held += 2 * 8 * D
            count += 1
            largest = max(largest, D)
    check_memory(
        held,
        limit,
        f"building the sweep's {count:,} closed loops",
        "grid",
        hint=f" (states of up to {largest:,} entries): shrink the grid or lower constants.N",
    )


def _build_jobs(points: list[SweepPoint], base_dir, allow_import, limit) -> tuple[list, dict]:
    """Every (point, controller) as ``(point, name, loop, x0)``, checked as a run checks its
    controllers (plant, weights, reference, band, initial state, work), and each point's band.

    The loops' memory is checked against ``limit`` before any is built.
    """
    _check_jobs_memory(points, base_dir, allow_import, limit)
    jobs, bands, band_cache = [], {}, {}
    for p in points:
        cfg = p.cfg
        try:
            for name in cfg.controllers:
                loop, x0 = build_loop(cfg, name, base_dir=base_dir, allow_import=allow_import)
                if p.index not in bands:
                    change_times = loop.changes.change_times(0.0, cfg.horizon)
                    check_work(cfg, output_points(cfg, len(change_times)), len(change_times))
                    bkey = (
                        cfg.reference.model_dump_json(),
                        cfg.settling.model_dump_json(),
                        cfg.horizon,
                        cfg.solver.dt_out,
                        tuple(change_times),
                        loop.n,
                    )
                    if bkey not in band_cache:
                        band_cache[bkey] = settling_band(cfg, loop.reference, loop.n, change_times)
                    bands[p.index] = band_cache[bkey]
                check_start(cfg, name, loop, x0)
                jobs.append((p, name, loop, x0))
        except ConfigError as exc:
            raise ConfigError(f"sweep point {p.values}: {exc}", key=exc.key) from None
    return jobs, bands


def _check_group_memory(groups, jobs_bytes: int, limit, max_batch: int) -> None:
    """Refuse when the loops plus the largest group's batched solve exceed ``limit``."""
    worst = None
    for members, unique, _ in groups:
        cfg, name, loop = members[0][0].cfg, members[0][1], members[0][2]
        layout = state_layout(cfg, name, loop.n)
        T = output_points(cfg, len(loop.changes.change_times(0.0, cfg.horizon)))
        est = estimate_solve(layout, cfg, T, len(unique), "minimal")
        if worst is None or est.total > worst[0].total:
            worst = (est, cfg, name)
    if worst is None:
        return
    est, cfg, name = worst
    key, hint = dominant_key(cfg, name, est, batch_key="max_batch")
    if key == "max_batch":
        hint += f" (now {max_batch:,})"
    check_memory(
        jobs_bytes + est.total,
        limit,
        f"the largest batched solve ({est.batch:,} plants) with the sweep's loops "
        f"({format_bytes(jobs_bytes)})",
        key,
        hint=hint,
    )


def _solve_group(members, unique, where, cfg, bar, kw) -> tuple[list, str]:
    """Solve one group: batched, or point by point when the batched solve fails (any exception)."""
    try:
        loop, x0 = stack_loops([m[2] for m in unique], [m[3] for m in unique])
        traj = simulate(loop, x0, (0.0, cfg.horizon), progress=bar, **kw)
        return [(traj.select(b), {"status": "ok"}) for b in range(len(unique))], "batched"
    except Exception:
        pass  # re-solve one by one: keep the points that do not fail
    return [_solve_one(m[2], m[3], cfg, kw) for m in unique], "one by one (batched solve failed)"


def _solve_one(loop, x0, cfg, kw) -> tuple:
    """``(trajectory, status)`` of one point's solve; any exception fails this point alone."""
    try:
        return simulate(loop, x0, (0.0, cfg.horizon), **kw), {"status": "ok"}
    except Exception as exc:
        traj = getattr(exc, "trajectory", None)
        return traj, failure_status(exc, traj)


def _run_sweep(
    sw: SweepConfig,
    points: list[SweepPoint],
    *,
    out_dir,
    base_dir,
    progress,
    raw_text,
    allow_import=(),
    max_memory=AUTO,
) -> tuple[Path, list[dict], list[dict]]:
    """:func:`run_sweep`, also returning the per-group timing records (as written to metrics.json)."""
    limit = available_memory() if max_memory == AUTO else max_memory
    jobs, bands = _build_jobs(points, base_dir, allow_import, limit)
    groups = _groups(jobs, sw.max_batch)
    _check_group_memory(groups, sum(2 * 8 * j[2].layout.D for j in jobs), limit, sw.max_batch)
    run_dir = new_run_dir(
        out_dir if out_dir is not None else sw.out, sw.name, key="--out" if out_dir else "out"
    )
    status = RunStatus(run_dir, "sweep", len(groups))
    rows: list[dict] = []
    timing: list[dict] = []
    order = {(p.index, c): i for p in points for i, c in enumerate(p.cfg.controllers)}
    try:
        if raw_text is not None:
            atomic_write_text(run_dir / "sweep.yaml", raw_text)
        for gi, (members, unique, where) in enumerate(groups):
            cfg = members[0][0].cfg
            kw = dict(cfg.solver.simulate_kwargs(), record="minimal")
            bar = ProgressBar(progress, cfg.horizon, f"group {gi + 1}/{len(groups)} (B={len(unique)})")
            t0 = time.perf_counter()
            try:
                results, mode = _solve_group(members, unique, where, cfg, bar, kw)
            finally:
                bar.close()
            timing.append(
                {
                    "group": gi + 1,
                    "size": len(members),
                    "solved": len(unique),
                    "mode": mode,
                    "seconds": time.perf_counter() - t0,
                }
            )
            for (p, name, _, _), (tr, st) in zip(members, [results[i] for i in where]):
                m = controller_metrics(p.cfg, tr, st, band=bands.get(p.index))
                rows.append({"point": p.index, "controller": name, **p.values, "group": gi + 1, **m})
            rows.sort(key=lambda r: (r["point"], order[(r["point"], r["controller"])]))
            _write_outputs(run_dir, sw, points, rows, timing, status="running")
            status.update(done=gi + 1)
        failed = [r for r in rows if r["status"] != "ok"]
        final = "failed" if failed else "complete"
        _write_outputs(run_dir, sw, points, rows, timing, status=final, figure=True)
        status.update(final, message=f"{len(failed)} of {len(rows)} results failed" if failed else "")
    except KeyboardInterrupt as exc:
        summary = (
            f"{len(timing)} of {len(groups)} groups finished ({len(rows)} of {len(jobs)} results in "
            "points.csv)"
        )
        with contextlib.suppress(OutputError):
            _write_outputs(run_dir, sw, points, rows, timing, status="interrupted")
        status.try_update("interrupted", message=summary)
        exc.run_dir, exc.summary = run_dir, summary
        raise
    except OutputError as exc:
        status.try_update("failed", message=one_line(exc))
        raise OutputError(f"{exc} (run directory {run_dir})") from None
    except Exception as exc:  # a defect: the directory must not stay "running"
        status.try_update("failed", message=one_line(f"{type(exc).__name__}: {exc}"))
        raise
    return run_dir, rows, timing


def _flat_row(row: dict, keys: list[str], n_changes: int, n_steps: int) -> dict:
    out = {
        "point": row["point"],
        "controller": row["controller"],
        **{k: row.get(k) for k in keys},
        "status": row["status"],
    }
    ch = row.get("changes", [])
    for i in range(n_changes):
        c = ch[i] if i < len(ch) else {}
        for key in ("settling_time", "peak_abs_error", "peak_abs_u", "rms_u"):
            out[f"{key}_{i + 1}"] = c.get(key)
    out["final_abs_error"] = row.get("final_abs_error")
    for key in ("steady_rms_error", "peak_abs_u", "rms_u", "total_variation_u"):
        out[key] = row.get(key)
    for key in ("W_hat_norm_drift", "V_hat_norm_drift"):
        for k in range(n_steps):
            v = row.get(key) or []
            out[f"{key}_{k + 1}"] = v[k] if k < len(v) else None
    return out


def _write_outputs(
    run_dir: Path, sw: SweepConfig, points, rows, timing, *, status: str, figure=False
) -> None:
    keys = list(sw.grid) + list(sw.zip)
    n_changes = max((len(r.get("changes", [])) for r in rows), default=0)
    n_steps = max((len(r.get("W_hat_norm_drift") or []) for r in rows), default=0)
    flat = [_flat_row(r, keys, n_changes, n_steps) for r in rows]
    buf = io.StringIO()
    if flat:
        w = csv.DictWriter(buf, fieldnames=list(flat[0]))
        w.writeheader()
        w.writerows(flat)
    atomic_write_text(run_dir / "points.csv", buf.getvalue())
    head = list(flat[0]) if flat else []
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in flat:
        cells = []
        for k in head:
            v = r[k]
            if k.startswith("settling_time"):
                cells.append(fmt_time(v) if r["status"] == "ok" else "–")
            elif isinstance(v, float):
                cells.append(f"{v:.3g}")
            else:
                cells.append(str(v))
        md.append("| " + " | ".join(cells) + " |")
    atomic_write_text(run_dir / "points.md", f"# {sw.name}\n\n" + "\n".join(md) + "\n")
    atomic_write_text(
        run_dir / "metrics.json",
        json.dumps(
            {"sweep": sw.name, "status": status, "keys": keys, "groups": timing, "points": rows},
            indent=2,
            default=float,
        ),
    )
    if figure:
        try:
            _summary_figure(run_dir / "summary.png", sw, flat)
        except Exception as exc:  # the points are written: a figure is not worth failing for
            print(f"mann-torch: note: summary.png not written ({type(exc).__name__}: {exc})", file=sys.stderr)


def _summary_figure(path: Path, sw: SweepConfig, flat: list[dict]) -> None:
    """Settling time after change ``summary.change`` against ``summary.x`` (first swept key by default),
    per controller."""
    keys = list(sw.grid) + list(sw.zip)
    x = sw.summary.x or (keys[0] if keys else None)
    col = f"settling_time_{sw.summary.change}"
    if x is None or not flat or col not in flat[0]:
        return
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    for ctrl in dict.fromkeys(r["controller"] for r in flat):
        pts = {}
        for r in flat:
            if (
                r["controller"] == ctrl
                and r["status"] == "ok"
                and r[col] is not None
                and isinstance(r.get(x), (int, float))
            ):
                pts.setdefault(float(r[x]), []).append(r[col])
        if pts:
            xs = sorted(pts)
            ys = [float(np.mean(pts[v])) for v in xs]
            ax.plot(xs, ys, "o-", label=ctrl)
    ax.set_xlabel(x)
    ax.set_ylabel(f"settling time after change {sw.summary.change} (s)")
    ax.set_title(f"{sw.name}: mean over the other swept keys")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no settled points to show", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run_sweep_cli(args, *, allow_import: tuple[str, ...] = (), max_memory=AUTO) -> int:
    """The ``sweep`` command: 0 when every point finished, 1 when any failed (one line each)."""
    from .allocator import retain_freed_memory

    path = Path(args.config)
    sw, points = load_sweep(path, args.overrides)
    retain_freed_memory()  # an application entry point: keep freed memory for the big batched steps
    run_dir, rows, timing = _run_sweep(
        sw,
        points,
        out_dir=args.out,
        base_dir=path.resolve().parent,
        progress=not args.no_progress,
        raw_text=path.read_text(),
        allow_import=allow_import,
        max_memory=max_memory,
    )
    sys.stdout.write((run_dir / "points.md").read_text())
    failed = [r for r in rows if r["status"] != "ok"]
    solved = sum(g["solved"] for g in timing)
    print(
        f"sweep directory: {run_dir} ({len(points)} points, {len(rows)} results from {solved} distinct "
        "solves, "
        f"{len(failed)} failed; status: {'failed' if failed else 'complete'})"
    )
    for r in failed[:20]:
        values = ", ".join(f"{k}={r[k]}" for k in list(sw.grid) + list(sw.zip))
        print(
            f"mann-torch: point {r['point']} ({values}) controller {r['controller']!r} failed: "
            f"{r.get('message')}",
            file=sys.stderr,
        )
    if len(failed) > 20:
        print(f"mann-torch: ... and {len(failed) - 20} more failures (see points.csv)", file=sys.stderr)
    return 1 if failed else 0

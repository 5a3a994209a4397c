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
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import Field, ValidationError, model_validator

from ..errors import ConfigError, SimulationError
from ..outputs.report import fmt_time
from ..solve.simulate import simulate
from .batching import stack_loops
from .builders import build_loop
from .config import ExperimentConfig, _format_error, _Strict, apply_overrides, parse_config, read_config_file
from .experiment import _Progress, atomic_write_text, controller_metrics, new_run_dir

__all__ = ["SweepConfig", "SweepPoint", "load_sweep", "run_sweep"]


class SummarySpec(_Strict):
    x: str | None = None
    change: int = Field(default=1, ge=1)


class SweepConfig(_Strict):
    """The sweep section (see the module docstring)."""

    name: str = "sweep"
    base: str | None = None
    set: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    zip: dict[str, list[Any]] = Field(default_factory=dict)
    controllers: list[str] | None = None
    summary: SummarySpec = Field(default_factory=SummarySpec)
    out: str = "runs"
    max_batch: int = Field(default=4096, ge=1)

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
        return self


class SweepPoint:
    """One sweep point: its index, swept values and resolved experiment config."""

    def __init__(self, index: int, values: dict[str, Any], cfg: ExperimentConfig):
        self.index, self.values, self.cfg = index, values, cfg


def _fmt_override(key: str, value: Any) -> str:
    return f"{key}={json.dumps(value)}"


def load_sweep(path: str | Path, overrides: list[str] | None = None) -> tuple[SweepConfig, list[SweepPoint]]:
    """Read a sweep file and resolve every point's experiment config (all validated up front)."""
    path = Path(path)
    raw = apply_overrides(read_config_file(path), overrides or [])
    try:
        sw = SweepConfig.model_validate(raw)
    except ValidationError as exc:
        raise _format_error(exc) from None
    base: dict = {}
    if sw.base is not None:
        bp = Path(sw.base)
        if not bp.is_absolute():
            bp = path.parent / bp
        base = read_config_file(bp)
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
) -> tuple[Path, list[dict]]:
    """Solve all points (batched by structure) and write the sweep's run directory.

    Returns the directory and one row per (point, controller) with the swept values,
    status and metrics.
    """
    run_dir, rows, _ = _run_sweep(
        sw, points, out_dir=out_dir, base_dir=base_dir, progress=progress, raw_text=raw_text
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


def _run_sweep(
    sw: SweepConfig, points: list[SweepPoint], *, out_dir, base_dir, progress, raw_text
) -> tuple[Path, list[dict], list[dict]]:
    """:func:`run_sweep`, also returning the per-group timing records (as written to metrics.json)."""
    jobs = []  # (point, controller name, loop, x0)
    for p in points:
        for name in p.cfg.controllers:
            loop, x0 = build_loop(p.cfg, name, base_dir=base_dir)
            jobs.append((p, name, loop, x0))
    groups = _groups(jobs, sw.max_batch)
    run_dir = new_run_dir(out_dir if out_dir is not None else sw.out, sw.name)
    if raw_text is not None:
        atomic_write_text(run_dir / "sweep.yaml", raw_text)
    rows: list[dict] = []
    timing = []
    for gi, (members, unique, where) in enumerate(groups):
        cfg = members[0][0].cfg
        kw = dict(cfg.solver.simulate_kwargs(), record="minimal")
        bar = _Progress(progress, cfg.horizon, f"group {gi + 1}/{len(groups)} (B={len(unique)})")
        t0 = time.perf_counter()
        try:
            loop, x0 = stack_loops([m[2] for m in unique], [m[3] for m in unique])
            traj = simulate(loop, x0, (0.0, cfg.horizon), progress=bar, **kw)
            results = [(traj.select(b), {"status": "ok"}) for b in range(len(unique))]
            mode = "batched"
        except SimulationError:
            results = []
            for m in unique:  # re-solve one by one: keep the points that do not diverge
                try:
                    results.append((simulate(m[2], m[3], (0.0, cfg.horizon), **kw), {"status": "ok"}))
                except SimulationError as exc:
                    results.append(
                        (exc.trajectory, {"status": "failed", "message": str(exc), "t_bad": exc.t_bad})
                    )
            mode = "one by one (batched solve failed)"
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
        for (p, name, _, _), (tr, status) in zip(members, [results[i] for i in where]):
            m = controller_metrics(p.cfg, tr, status)
            rows.append({"point": p.index, "controller": name, **p.values, "group": gi + 1, **m})
    rows.sort(key=lambda r: (r["point"], list(points[r["point"]].cfg.controllers).index(r["controller"])))
    _write_outputs(run_dir, sw, points, rows, timing)
    return run_dir, rows, timing


def _flat_row(row: dict, keys: list[str], n_changes: int) -> dict:
    out = {
        "point": row["point"],
        "controller": row["controller"],
        **{k: row.get(k) for k in keys},
        "status": row["status"],
    }
    for i in range(n_changes):
        ch = row.get("changes", [])
        out[f"settling_time_{i + 1}"] = ch[i]["settling_time"] if i < len(ch) else None
        out[f"peak_abs_error_{i + 1}"] = ch[i]["peak_abs_error"] if i < len(ch) else None
    out["final_abs_error"] = row.get("final_abs_error")
    return out


def _write_outputs(run_dir: Path, sw: SweepConfig, points, rows, timing) -> None:
    keys = list(sw.grid) + list(sw.zip)
    n_changes = max((len(r.get("changes", [])) for r in rows), default=0)
    flat = [_flat_row(r, keys, n_changes) for r in rows]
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
            {"sweep": sw.name, "keys": keys, "groups": timing, "points": rows}, indent=2, default=float
        ),
    )
    _summary_figure(run_dir / "summary.png", sw, flat)


def _summary_figure(path: Path, sw: SweepConfig, flat: list[dict]) -> None:
    """Settling time after change ``summary.change`` against ``summary.x`` (first swept key by default), per controller."""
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


def run_sweep_cli(args) -> int:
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
    )
    sys.stdout.write((run_dir / "points.md").read_text())
    failed = [r for r in rows if r["status"] != "ok"]
    solved = sum(g["solved"] for g in timing)
    print(
        f"sweep directory: {run_dir} ({len(points)} points, {len(rows)} results from {solved} distinct solves, "
        f"{len(failed)} failed)"
    )
    return 0

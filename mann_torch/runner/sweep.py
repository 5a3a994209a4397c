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
    record: minimal                 # or default: also the hidden layers (the metrics' hidden share)

Every (point, controller) becomes one closed loop; loops of the same structure (same
memory mode, N, n_s, plant form, change times, solver) are stacked and solved together
as one batched solve; with the fast solver each plant of it takes its own steps (``solver.step_control:
auto``, :class:`~mann_torch.runner.config.SolverSpec`), so a point's result is its solo run's whatever the
grid around it. Points whose solves are identical (they differ only in constants
their memory mode leaves unused) are solved once; groups with more than ``max_batch``
(default 4096) distinct solves are split. A group whose batched solve fails is re-solved
point by point, so a diverging point is reported as failed without losing the others.

Before any point is resolved the number of points is checked against ``max_points`` (default
10,000) and the driver's bookkeeping against the memory available; before anything is solved,
every point's config and work, one loop of each structure class (plant, weights, reference and
initial state: :func:`structure_class`), and the memory of the largest group's loops and batched
solve (:mod:`~mann_torch.runner.plan`, :mod:`~mann_torch.runner.budget`). The driver keeps no
loop and no point's config: the structure keys come from one loop per class, the distinct solves
from the configs (:func:`solve_class`), and a group is a few arrays of point indices; the backend
resolves its points and builds their loops where it solves them (:func:`solve_group_task`).

Each finished group is written once, atomically, to ``groups/<k>.json`` (or ``groups/<k>.parquet``
with ``store: parquet``: :mod:`~mann_torch.runner.store`) in the run directory as it
arrives, and ``status.json`` says how many groups are done (:mod:`~mann_torch.runner.rundir`),
so an interrupted sweep keeps the groups it finished. ``points.csv``, ``points.md`` and
``metrics.json`` are derived from the groups once, at the end or at an interrupt, row by row (the
group files merged by point, each read when the merge reaches it): no file is rewritten per group
and no result is held by the driver (``--resume`` derives them for a sweep whose process was killed outright).
``resume.json`` records what the sweep was made from (:func:`read_sweep_source`) and its groups'
members, and :func:`resume_sweep` (``mann-torch sweep --resume RUN_DIR``) solves only the groups
without a file, writing the outputs of an uninterrupted run. The groups are solved by a backend:
:class:`LocalBackend` in this process (the default) or
:class:`~mann_torch.runner.ray_backend.RayBackend`, one Ray task per group (``docs/scaling.md``).
The command's exit status is 1 when any point failed.
"""

from __future__ import annotations

import contextlib
import csv
import heapq
import json
import math
import socket
import sys
import textwrap
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

from pydantic import Field, PrivateAttr, ValidationError, model_validator

from ..errors import ConfigError, OutputError
from ..outputs.report import fmt_time
from ..solve.simulate import simulate
from .batching import stack_loops
from .budget import available_memory
from .builders import build_loops
from .config import (
    ExperimentConfig,
    Name,
    Number,
    RegimeSpec,
    StrictModel,
    Text,
    apply_overrides,
    format_validation_error,
    read_config_file,
)
from .experiment import (
    AUTO,
    ProgressBar,
    check_start,
    controller_metrics,
    one_line,
    solve_controller,
    tag_regimes,
)
from .plan import (
    Group,
    Plan,
    SweepPoint,
    SweepPoints,
    check_store_size,
    fmt_override,
    make_plan,
    resolve_point,
    solve_class,
    structure_class,
)
from .rundir import RunDir, atomic_open, atomic_write_text, read_status
from .store import GroupStore, check_format

__all__ = [
    "SweepConfig",
    "SweepPoint",
    "SweepPoints",
    "Group",
    "Plan",
    "Backend",
    "read_sweep_source",
    "source_from_mapping",
    "sweep_from_source",
    "load_sweep",
    "sweep_from_mapping",
    "resolve_point",
    "set_base",
    "sweep_source",
    "SweepResult",
    "run_sweep",
    "resume_sweep",
    "read_resume_record",
    "failure_lines",
    "LocalBackend",
    "solve_and_measure",
    "solve_group_task",
    "structure_class",
    "solve_class",
    "build_members",
]


#: A sweep file's sections of user-named entries (:func:`~mann_torch.runner.config.apply_overrides`).
SWEEP_NAMED_ENTRIES = {("set", "controllers"): "controller in set.controllers"}
#: A sweep file's sections keyed by dotted config keys: ``--set grid.constants.K=[20]`` sets the
#: entry ``constants.K`` of ``grid`` (:func:`~mann_torch.runner.config.apply_overrides`).
SWEEP_FLAT_SECTIONS = frozenset({("grid",), ("zip",), ("set",)})


class SummarySpec(StrictModel):
    """The sweep's summary figure (``summary.png``)."""

    #: the swept key on the figure's x axis; default: the first swept key
    x: Text | None = None
    #: the change whose settling time the figure shows (1-based)
    change: Annotated[int, Number, Field(ge=1)] = 1


class SweepConfig(StrictModel):
    """The sweep section (see the module docstring)."""

    #: the run directory's name stem (``<out>/<name>-<timestamp>``)
    name: Name = "sweep"
    #: the experiment config every point starts from (a path relative to the sweep file)
    base: Text | None = None
    #: fixed overrides of the base, dotted keys to values, applied to every point
    set: dict[str, Any] = Field(default_factory=dict)
    #: dotted keys to lists of values: every combination is a point (the product)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    #: dotted keys to lists of one length, stepped together (crossed with the grid)
    zip: dict[str, list[Any]] = Field(default_factory=dict)
    #: the base's controllers to solve at every point; default: all of them
    controllers: list[Text] | None = None
    #: the summary figure
    summary: SummarySpec = Field(default_factory=SummarySpec)
    #: the folder the run directory is made in (``--out`` overrides it)
    out: Text = "runs"
    #: the most plants one batched solve stacks
    max_batch: Annotated[int, Number, Field(ge=1)] = 4096
    #: the most points the grid may expand to (a guard against a grid made too big by mistake)
    max_points: Annotated[int, Number, Field(ge=1)] = 10_000
    #: the format of the finished groups in ``groups/``: JSON, or Parquet (the ``store`` extra)
    store: Literal["json", "parquet"] = "json"
    #: the record level of the batched solves: ``default`` adds the hidden layers ``q_k`` (the
    #: metrics' hidden share, for the equivalent-gain study) at the memory of ``T B N`` more values
    record: Literal["minimal", "default"] = "minimal"
    _source: dict | None = PrivateAttr(default=None)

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
        for parent in keys:  # a parent's value replaces its child's: the table would show values not run
            child = next((k for k in keys if k.startswith(parent + ".")), None)
            if child is not None:
                raise ConfigError(
                    f"a key and its parent may not both be swept (in grid or zip): {parent!r} and {child!r}",
                    key=child,
                )
        if self.controllers is not None and not self.controllers:
            raise ConfigError("expected at least one controller name, got an empty list", key="controllers")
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


@dataclass
class SweepResult:
    """What a sweep produced (:func:`run_sweep`, :func:`resume_sweep`): the sweep, its points, the
    run directory and one timing record per group.

    ``rows`` (one per (point, controller), with the swept values, status and metrics) is read from
    the run directory's store when first asked for: the driver does not hold the results while it
    solves. ``results`` counts them and ``failed`` holds those whose status is not ``ok``.
    """

    sw: SweepConfig
    points: Sequence
    run_dir: Path
    timing: list[dict]
    results: int = 0
    failed: list[dict] = field(default_factory=list)
    #: the run directory's lifecycle, left running by ``finish=False`` for the caller to finish
    rundir: RunDir | None = field(default=None, repr=False, compare=False)
    _read: Any = field(default=None, repr=False, compare=False)
    _rows: list | None = field(default=None, repr=False, compare=False)

    @property
    def rows(self) -> list[dict]:
        """Every result, by point and then in the order of the point's controllers."""
        if self._rows is None:
            self._rows = list(self._read()) if self._read is not None else []
        return self._rows

    @property
    def solves(self) -> int:
        """Distinct solves of the groups."""
        return sum(g["solved"] for g in self.timing)


class Backend(Protocol):
    """What solves a sweep's groups (:class:`LocalBackend`, :class:`~.ray_backend.RayBackend`)."""

    name: str

    def open(self) -> None:
        """Connect (before the run directory is made: a bad address leaves nothing behind)."""

    def solve(self, plan: Plan, todo: list[int]) -> Iterator[tuple[int, dict]]:
        """Yield ``(group index, result)`` as each group of ``todo`` (indices into ``plan.groups``)
        is solved; ``result`` holds ``metrics`` (one entry per member), ``mode`` and ``seconds``,
        or ``mode``, ``seconds`` and ``error`` for a group that could not be solved at all, and
        ``attempts`` where the backend counts them (:meth:`LocalBackend.solve`)."""

    def close(self) -> None:
        """Release what :meth:`open` took (after an interrupt too)."""


def read_sweep_source(path: str | Path, overrides: list[str] | None = None) -> dict:
    """The sweep file at ``path`` with ``overrides`` applied and its base config read in.

    Returns ``{"sweep": <the sweep mapping>, "base": <the base mapping>}``: plain data (what a
    run directory keeps in ``resume.json``) from which :func:`sweep_from_source` resolves the same
    points without reading any file again.

    Raises
    ------
    ConfigError
        For a bad file, override or sweep section (naming the key).
    """
    path = Path(path)
    raw = apply_overrides(
        read_config_file(path), overrides or [], named=SWEEP_NAMED_ENTRIES, flat=SWEEP_FLAT_SECTIONS
    )
    return source_from_mapping(raw, path)


def source_from_mapping(raw: dict, path: Path) -> dict:
    """:func:`read_sweep_source` of a mapping already read (and overridden) from the file ``path``,
    whose folder a relative ``base`` is found in."""
    sw = _validate_sweep(raw)
    base: dict = {}
    if sw.base is not None:
        bp = Path(sw.base)
        if not bp.is_absolute():
            bp = path.parent / bp
        base = read_config_file(bp, key="base")
    base.pop("paper", None)  # sweep tables do not show the paper's values
    return {"sweep": raw, "base": base}


def _validate_sweep(raw: dict) -> SweepConfig:
    try:
        return SweepConfig.model_validate(raw)
    except ValidationError as exc:
        raise format_validation_error(exc) from None


def sweep_from_source(source: dict) -> tuple[SweepConfig, SweepPoints]:
    """The sweep section and its points (:class:`~mann_torch.runner.plan.SweepPoints`, resolved
    when asked for: :func:`run_sweep` resolves and checks every one before anything is written)
    from :func:`read_sweep_source`'s data. The source is kept on the sweep (:func:`sweep_source`)."""
    sw = _validate_sweep(source["sweep"])
    sw._source = source
    return sw, SweepPoints(sw, set_base(sw, source["base"]))


def set_base(sw: SweepConfig, base: dict) -> dict:
    """The base mapping with the sweep's fixed ``set`` overrides applied."""
    return apply_overrides(base, [fmt_override(k, v) for k, v in sw.set.items()])


def sweep_source(sw: SweepConfig) -> dict | None:
    """The source data a sweep was resolved from (``None`` for a sweep built otherwise)."""
    return sw._source


def load_sweep(path: str | Path, overrides: list[str] | None = None) -> tuple[SweepConfig, SweepPoints]:
    """Read a sweep file: its sweep section and its points (:func:`sweep_from_source`)."""
    return sweep_from_source(read_sweep_source(path, overrides))


def sweep_from_mapping(raw: dict, path: Path) -> tuple[SweepConfig, SweepPoints]:
    """:func:`load_sweep` of a mapping already read (and overridden) from the file ``path``, whose
    folder a relative ``base`` is found in."""
    return sweep_from_source(source_from_mapping(raw, Path(path)))


def run_sweep(
    sw: SweepConfig,
    points: SweepPoints | list[SweepPoint],
    *,
    out_dir: str | Path | None = None,
    base_dir: Path | None = None,
    progress: bool = True,
    raw_text: str | None = None,
    allow_import: tuple[str, ...] = (),
    max_memory: int | str | None = AUTO,
    backend: Backend | None = None,
    command: str = "sweep",
    resume_record: dict | None = None,
    finish: bool = True,
) -> SweepResult:
    """Solve all points (batched by structure) and write the sweep's run directory.

    ``allow_import`` and ``max_memory`` as for
    :func:`~mann_torch.runner.experiment.prepare_experiment`. ``backend`` solves the groups:
    :class:`LocalBackend` (the default, in this process) or
    :class:`~mann_torch.runner.ray_backend.RayBackend`. Each finished group is written to the
    store (``groups/<k>.json`` or ``.parquet``) as it arrives; a sweep from :func:`load_sweep`
    also records in ``resume.json`` what :func:`resume_sweep` needs to finish it.

    ``command`` names the command in ``status.json`` and in the resume command (``mann-torch
    <command> --resume RUN_DIR``); ``resume_record`` adds entries to ``resume.json`` (a study's
    section);
    with ``finish=False`` the status is left ``running`` for the caller to finish (a study's
    analysis comes after its sweep).

    Returns
    -------
    SweepResult
        One row per (point, controller) with the swept values, status and metrics.

    Raises
    ------
    ConfigError
        Before anything is written, for a point that cannot run or a sweep that does not fit.
    Interrupted
        After ``status.json`` says ``interrupted`` (the groups finished are written), naming the
        directory and the command that finishes it.
    """
    return _run_sweep(
        sw,
        points,
        out_dir=out_dir,
        base_dir=base_dir,
        progress=progress,
        raw_text=raw_text,
        allow_import=allow_import,
        max_memory=max_memory,
        backend=backend,
        command=command,
        resume_record=resume_record,
        finish=finish,
    )


def resume_sweep(
    run_dir: str | Path,
    *,
    progress: bool = True,
    max_memory: int | str | None = AUTO,
    backend: Backend | None = None,
    command: str = "sweep",
    finish: bool = True,
) -> SweepResult:
    """Finish an interrupted sweep: solve the groups without a file in ``groups/`` and write the
    final outputs, as an uninterrupted run of the sweep recorded in ``run_dir/resume.json`` would.

    ``command`` and ``finish`` as for :func:`run_sweep`.

    Raises
    ------
    ConfigError
        Naming ``--resume`` when ``run_dir`` is no resumable sweep directory, another sweep is
        writing it, or its points no longer make the groups recorded.
    """
    run_dir = Path(run_dir)
    path = run_dir / "resume.json"
    record = read_resume_record(run_dir)
    missing = [
        k
        for k, ok in (
            ("source", isinstance(record.get("source"), dict)),
            ("base_dir", isinstance(record.get("base_dir", 0), (str, type(None)))),
            ("allow_import", isinstance(record.get("allow_import"), list)),
            ("plan", isinstance(record.get("plan"), list)),
        )
        if not ok
    ]
    if missing:
        raise ConfigError(
            f"--resume: expected a resume.json with source, base_dir, allow_import and plan, got {path} "
            f"without a valid {missing[0]!r} (damaged? start the sweep anew)",
            key="--resume",
        )
    sw, points = sweep_from_source(record["source"])
    base_dir = Path(record["base_dir"]) if record["base_dir"] is not None else None
    return _run_sweep(
        sw,
        points,
        out_dir=None,
        base_dir=base_dir,
        progress=progress,
        raw_text=None,
        allow_import=tuple(record["allow_import"]),
        max_memory=max_memory,
        backend=backend,
        resume_dir=run_dir,
        command=command,
        finish=finish,
    )


def read_resume_record(run_dir: str | Path) -> dict:
    """The ``resume.json`` of a sweep's (or study's) run directory, checked as far as its form.

    Raises
    ------
    ConfigError
        Naming ``--resume`` when ``run_dir`` is no resumable run directory.
    """
    run_dir = Path(run_dir)
    path = run_dir / "resume.json"
    if not run_dir.is_dir():
        raise ConfigError(f"--resume: expected a sweep's run directory, got {str(run_dir)!r}", key="--resume")
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"--resume: expected a sweep directory with a readable resume.json, got {str(run_dir)!r} "
            f"({getattr(exc, 'strerror', None) or exc})",
            key="--resume",
        ) from None
    if not isinstance(record, dict) or record.get("format") != 1:
        raise ConfigError(f"--resume: {path} is not a resume record of this version", key="--resume")
    return record


def _solve_group(loops: list[tuple], cfg, bar, record: str) -> tuple[list, str]:
    """Solve the distinct ``(loop, x0)`` pairs of one group: stacked, or point by point when the
    batched solve fails (any exception), each point then as a run solves a controller
    (:func:`~.experiment.solve_controller`)."""
    kw = dict(cfg.solver.simulate_kwargs(batched=True), record=record)
    with contextlib.suppress(Exception):  # a failure is re-solved one by one: the others are kept
        loop, x0 = stack_loops([lp for lp, _ in loops], [x0 for _, x0 in loops])
        traj = simulate(loop, x0, (0.0, cfg.horizon), progress=bar, **kw)
        return [(traj.select(b), {"status": "ok"}) for b in range(x0.shape[0])], "batched"
    return [
        solve_controller(cfg, "", lp, x0, record=record, batched=True) for lp, x0 in loops
    ], "one by one (batched solve failed)"


def _plain(m: dict) -> dict:
    """``m`` as JSON gives it back (NumPy scalars to floats): fresh and reloaded results are equal."""
    return json.loads(json.dumps(m, default=float))


def solve_and_measure(
    cfg: ExperimentConfig,
    loops: list[tuple],
    where: list[int],
    bands: list,
    bar=None,
    record: str = "minimal",
    cfgs: list[ExperimentConfig] | None = None,
    refused: dict[int, dict] | None = None,
) -> tuple[list[dict], str, float]:
    """Solve one group's distinct loops and measure each member: what a backend runs per group.

    Parameters
    ----------
    cfg: the config of the group's first point (horizon, solver and settling are the group's).
    loops: the B distinct ``(loop, x0 (n,))`` pairs, solved stacked
        (:func:`~mann_torch.runner.batching.stack_loops`), or one by one should that fail.
    where: for each member of the group, the index of its solve.
    bands: for each member, its absolute settling band (or ``None``).
    bar: a progress callback for the batched solve, or ``None``.
    record: the solve's record level (:attr:`SweepConfig.record`).
    cfgs: the config of each distinct solve, whose recurring-regime schedule (if any) tags its
        change windows (:func:`~mann_torch.runner.experiment.tag_regimes`: a grid over the
        regimes' levels shares one group).
    refused: the distinct solves that may not start (index to failed status): not solved, their
        members failed rows with that status; the others are solved stacked.

    Returns
    -------
    The metrics entry of each member (:func:`~mann_torch.runner.experiment.controller_metrics`,
    as JSON data), the solve mode and the seconds the solve took. Members that share a solve and
    a band share one measurement.
    """
    t0 = time.perf_counter()
    refused = refused or {}
    keep = [w for w in range(len(loops)) if w not in refused]  # a solve that may not start is not solved
    kept = [loops[w] for w in keep]
    solved, mode = _solve_group(kept, cfg, bar, record) if kept else ([], "not solved (no point could start)")
    results = [(None, refused.get(w)) for w in range(len(loops))]
    for w, res in zip(keep, solved):
        results[w] = res
    seconds = time.perf_counter() - t0
    cache: dict[tuple, dict] = {}
    metrics = []
    for w, band in zip(where, bands):
        if (w, band) not in cache:
            tr, st = results[w]
            m = controller_metrics(cfg, tr, st, band=band)
            own = cfgs[w] if cfgs is not None else cfg
            if isinstance(own.changes, RegimeSpec) and m.get("changes"):
                tag_regimes(m["changes"], own.changes)
            cache[(w, band)] = _plain(m)
        metrics.append(dict(cache[(w, band)]))
    return metrics, mode, seconds


def build_members(entries: list[tuple[Any, ExperimentConfig, str]], base_dir, allow_import) -> list[tuple]:
    """The ``(loop, x0)`` of each ``(point key, config, controller)`` of ``entries``, in order: what a
    backend builds for a group's distinct solves where it solves them (the driver sends points, not
    loops). A point's controllers share its plant (built once per point key,
    :func:`~mann_torch.runner.builders.build_loops`)."""
    names: dict[Any, list[str]] = {}
    cfgs: dict[Any, ExperimentConfig] = {}
    for key, cfg, name in entries:
        cfgs.setdefault(key, cfg)
        names.setdefault(key, []).append(name)
    built = {
        key: build_loops(cfgs[key], names[key], base_dir=base_dir, allow_import=tuple(allow_import))
        for key in names
    }
    return [built[key][name] for key, _, name in entries]


def _start_status(cfg: ExperimentConfig, name: str, loop, x0) -> dict | None:
    """The failed status of a loop that may not start (:func:`~.experiment.check_start`), else ``None``."""
    try:
        check_start(cfg, name, loop, x0)
    except ConfigError as exc:
        return {"status": "failed", "stage": "start", "message": one_line(exc)}
    return None


def solve_group_task(task: dict, resolve, bar=None) -> tuple[list[dict], str, float]:
    """Solve one group from its task (:meth:`~mann_torch.runner.plan.Plan.task`): resolve its
    distinct points (``resolve(index, values)`` gives a point's config), build their loops
    (:func:`build_members`) and :func:`solve_and_measure` them stacked (one by one should the
    batched solve fail). What every backend runs per group: in this process, or in a Ray task
    that resolves the points from the base config.

    Raises
    ------
    ConfigError
        For a point whose loop cannot be built (the driver checked one point of its class).
    """
    base_dir = Path(task["base_dir"]) if task["base_dir"] is not None else None
    cfgs: dict[int, ExperimentConfig] = {}
    entries = []
    for index, (values, name) in zip(task["points"], task["unique"]):
        if index not in cfgs:
            cfgs[index] = resolve(index, values)
        entries.append((index, cfgs[index], name))
    loops = build_members(entries, base_dir, task["allow_import"])
    # the driver checked one point of each class; a point's own seed may still not start
    starts = [_start_status(cfg, name, loop, x0) for (loop, x0), (_, cfg, name) in zip(loops, entries)]
    refused = {w: st for w, st in enumerate(starts) if st is not None}
    return solve_and_measure(
        task["cfg"],
        loops,
        task["where"],
        task["bands"],
        bar,
        record=task.get("record", "minimal"),
        cfgs=[cfg for _, cfg, _ in entries],
        refused=refused,
    )


class LocalBackend:
    """Solve the groups one after the other in this process (the default backend)."""

    name = "local"

    def __init__(self, progress: bool = True):
        self.progress = progress

    def open(self) -> None:
        """Nothing to connect to."""

    def solve(self, plan: Plan, todo: list[int]) -> Iterator[tuple[int, dict]]:
        """Yield ``(group index, result)`` as each group is solved (:meth:`Backend.solve`); a group
        whose loops cannot be built is ``not solved`` (solved again on ``--resume``)."""
        for gi in todo:
            g = plan.groups[gi]
            bar = ProgressBar(
                self.progress, g.cfg.horizon, f"group {gi + 1}/{len(plan.groups)} (B={len(g.unique)})"
            )
            try:
                metrics, mode, seconds = solve_group_task(
                    plan.task(gi), lambda index, _: plan.points.resolve(index), bar
                )
            except ConfigError as exc:  # the driver checked one point of each class, not this one
                yield gi, {"mode": "not solved", "seconds": 0.0, "error": one_line(exc)}
                continue
            finally:
                bar.close()
            yield gi, {"metrics": metrics, "mode": mode, "seconds": seconds}

    def close(self) -> None:
        """Nothing to release: the groups ran in this process."""


class SweepProgress:
    """The sweep's progress on stderr, the same whatever the backend: groups done of all, the points
    per second since this process started solving, and an estimate of the time left (a tqdm bar,
    off when stderr is not a terminal or when asked)."""

    def __init__(self, enabled: bool, total: int, done: int, name: str):
        self.bar, self.points, self.t0 = None, 0, time.perf_counter()
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc=name, unit="group", disable=None, leave=False)

    def group(self, points: int) -> None:
        """One group of ``points`` points done."""
        self.points += points
        if self.bar is not None:
            rate = self.points / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix_str(f"{rate:.3g} points/s", refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _check_inputs(run_dir: Path, recorded: dict | None, now: dict[str, str]) -> None:
    """Refuse to resume when an input file differs from the one the sweep started with."""
    if recorded is None:  # a record from before inputs were recorded
        return
    for what in sorted(set(recorded) | set(now)):
        if recorded.get(what) != now.get(what):
            was, is_ = recorded.get(what, "absent"), now.get(what, "absent")
            raise ConfigError(
                f"--resume: {what} differs from the one {run_dir}'s sweep started with (sha256 "
                f"{was[:12]} then, {is_[:12]} now): its finished groups were solved from the old one; "
                "restore it, or start the sweep anew",
                key="--resume",
            )


def _check_not_running(run_dir: Path) -> None:
    """Refuse to resume a sweep whose ``status.json`` says ``running`` with a live heartbeat from
    another host (:func:`~mann_torch.runner.rundir.read_status`): the ``.lock`` keeps out a sweep of
    this host, but a lock may not reach across the hosts of a shared file system."""
    try:
        report = read_status(run_dir)
    except ConfigError:  # no readable status: nothing says it runs
        return
    if report.status == "running" and report.alive and report.data.get("host") != socket.gethostname():
        raise ConfigError(
            f"--resume: {run_dir} may still be running on another host ({report.line()}); resume it once "
            f"its heartbeat has stopped (mann-torch status {run_dir})",
            key="--resume",
        )


def _lock(run_dir: Path, key: str):
    """An exclusive lock on ``run_dir/.lock`` for the sweep's lifetime (released when the process ends).

    Raises
    ------
    ConfigError
        Naming ``key`` when another sweep holds it.
    """
    import fcntl

    fh = open(run_dir / ".lock", "a+")  # noqa: SIM115 - held until the sweep ends
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise ConfigError(
            f"{key}: {run_dir} is being written by another sweep (its .lock is held); wait for it to end",
            key=key,
        ) from None
    return fh


def _check_plan(run_dir: Path, recorded: list, plan: Plan) -> None:
    """Refuse to resume when the points no longer make the groups ``resume.json`` recorded."""
    if len(recorded) != len(plan.groups) or any(
        recorded[gi] != plan.members(gi) for gi in range(len(recorded))
    ):
        raise ConfigError(
            f"--resume: the groups of {run_dir}'s sweep are not those recorded in its resume.json "
            f"({len(recorded)} recorded, {len(plan.groups)} now): was mann_torch changed? Start it anew",
            key="--resume",
        )


def _shape(metrics: list[dict]) -> dict:
    """What the tables need to know of a group's metrics before they are written: the most change
    windows and weight steps of a member, and how many members failed."""
    return {
        "changes": max((len(m.get("changes", [])) for m in metrics), default=0),
        "steps": max((len(m.get("W_hat_norm_drift") or []) for m in metrics), default=0),
        "failed": sum(1 for m in metrics if m.get("status") != "ok"),
    }


def _finished_groups(run_dir: Path, store: GroupStore, plan: Plan) -> dict[int, dict]:
    """The groups of ``plan`` whose file in the store holds their members with the swept values the
    points have now, each as its timing record and :func:`_shape` (one file read at a time). A file
    of other members, or damaged, is solved again.

    Raises
    ------
    ConfigError
        When a group's file records other swept values than the points of ``resume.json`` give its
        members now (its grid or zip was edited since the group was solved): the group's rows would
        carry values it was not solved under.
    """
    done = {}
    for gi in range(len(plan.groups)):
        data = store.read(gi)
        members = plan.members(gi)
        if data is None or data["members"] != members or not isinstance(data["values"], list):
            continue
        now = plan.values(gi)
        for (point, controller), was, is_ in zip(members, data["values"], now):
            if not isinstance(was, dict):
                continue
            for key in sorted(set(was) | set(is_)):
                if was.get(key, "absent") != is_.get(key, "absent"):
                    raise ConfigError(
                        f"--resume: {key} of point {point} is {is_.get(key, 'absent')!r} in "
                        f"{run_dir}/resume.json but {was.get(key, 'absent')!r} in "
                        f"{store.path(gi).relative_to(run_dir)} (finished group {gi + 1}, {controller!r}): "
                        "one of them was edited since the group was solved; restore it, or start the "
                        "sweep anew",
                        key="--resume",
                    )
        if data["values"] != now or len(data["metrics"]) != len(members):
            continue
        done[gi] = {"timing": data["timing"], **_shape(data["metrics"])}
    return done


def _iter_rows(
    plan: Plan, store: GroupStore, held: dict[int, list[dict]], finished: Iterable[int]
) -> Iterator[dict]:
    """Every member's row of the ``finished`` groups, by point and then in the order of the point's
    controllers: the groups' files (and ``held``, the failed rows of groups not solved, which have
    none) merged, each file read when the merge reaches its first member and dropped when it is
    used up, so only the groups whose points overlap are held at once. A file of another run (one
    ``--resume`` has yet to solve again) is not read."""
    groups = plan.groups
    pending = sorted(((groups[gi].points[0], groups[gi].ranks[0]), gi) for gi in set(finished))
    pending.reverse()  # popped from the end, smallest first
    heap: list = []
    while pending or heap:
        if pending and (not heap or pending[-1][0] <= heap[0][0]):
            _, gi = pending.pop()
            metrics = held.get(gi)
            if metrics is None:
                data = store.read(gi)
                if data is None or len(data["metrics"]) != len(groups[gi]):
                    continue  # removed or damaged since it was written: not a result any more
                metrics = data["metrics"]
            g = plan.groups[gi]
            heapq.heappush(heap, ((g.points[0], g.ranks[0]), gi, 0, metrics))
            continue
        _, gi, j, metrics = heapq.heappop(heap)
        g = plan.groups[gi]
        p = g.points[j]
        yield {
            "point": p,
            "controller": g.controllers[j],
            **plan.points.values(p),
            "group": gi + 1,
            **metrics[j],
        }
        if j + 1 < len(g):
            heapq.heappush(heap, ((g.points[j + 1], g.ranks[j + 1]), gi, j + 1, metrics))


def _write_json_streamed(fh, doc: dict, key: str, items, indent: int | None = None) -> None:
    """Write ``doc`` as JSON to ``fh`` with its last entry ``key`` a list of ``items`` written one by
    one (a sweep's plan or rows, never held whole)."""
    assert list(doc)[-1] == key and doc[key] == []
    text = json.dumps(doc, indent=indent, default=float)
    before, after = text.rsplit(f'"{key}": []', 1)
    fh.write(before + f'"{key}": [')
    sep = ", " if indent is None else ","
    first = True
    for item in items:
        body = json.dumps(item, indent=indent, default=float)
        if indent is not None:
            body = "\n" + textwrap.indent(body, " " * 2 * indent)
        fh.write(body if first else sep + body)
        first = False
    fh.write(("" if indent is None or first else "\n" + " " * indent) + "]" + after)


def _run_sweep(
    sw: SweepConfig,
    points,
    *,
    out_dir,
    base_dir,
    progress,
    raw_text,
    allow_import=(),
    max_memory=AUTO,
    backend: Backend | None = None,
    resume_dir: Path | None = None,
    command: str = "sweep",
    resume_record: dict | None = None,
    finish: bool = True,
) -> SweepResult:
    """:func:`run_sweep` and :func:`resume_sweep` (``resume_dir``): one code path."""
    limit = available_memory() if max_memory == AUTO else max_memory
    check_store_size(
        points, resume_dir if resume_dir is not None else (out_dir if out_dir is not None else sw.out)
    )
    plan = make_plan(sw, points, base_dir=base_dir, allow_import=tuple(allow_import), limit=limit)
    groups = plan.groups
    keys = list(sw.grid) + list(sw.zip)
    lock = None
    done: dict[int, dict] = {}
    if resume_dir is not None:  # checked before anything is written or connected
        run_dir = Path(resume_dir)
        lock = _lock(run_dir, "--resume")
        try:
            _check_not_running(run_dir)
            saved = json.loads((run_dir / "resume.json").read_text())
            _check_plan(run_dir, saved["plan"], plan)
            _check_inputs(run_dir, saved.get("inputs"), plan.inputs)
            store = GroupStore(run_dir, keys, saved.get("store", "json"))  # older sweeps wrote JSON
            done = _finished_groups(run_dir, store, plan)
        except ConfigError:
            lock.close()
            raise
    backend = backend if backend is not None else LocalBackend(progress)
    try:  # connect (to a cluster) before anything is written: a bad address leaves no directory
        backend.open()  # behind, and an interrupted sweep's status as it was
        resume = f"mann-torch {command} --resume {{run_dir}}" if sweep_source(sw) is not None else None
        if resume_dir is None:
            root = out_dir if out_dir is not None else sw.out
            key = "--out" if out_dir is not None else "out"
            check_format(sw.store)  # before anything is written
            rd = RunDir.create(root, sw.name, command, len(groups), key=key, resume=resume)
            run_dir = rd.path
            store = GroupStore(run_dir, keys, sw.store)
            lock = _lock(run_dir, "--out")
        else:
            rd = RunDir.reopen(run_dir, command, len(groups), resume=resume)
        plan.context["run_dir"] = str(Path(run_dir).resolve())  # workers may run elsewhere
    except BaseException:
        backend.close()
        if lock is not None:
            lock.close()
        raise
    timing: list[dict] = []
    held: dict[int, list[dict]] = {}  # the failed rows of groups not solved (not in the store)
    shape = {"changes": 0, "steps": 0, "failed": 0}

    def add(record: dict, seen: dict) -> None:
        timing.append(record)
        shape.update(
            changes=max(shape["changes"], seen["changes"]),
            steps=max(shape["steps"], seen["steps"]),
            failed=shape["failed"] + seen["failed"],
        )

    def rows() -> Iterator[dict]:
        return _iter_rows(plan, store, held, [r["group"] - 1 for r in timing])

    def outputs(status: str, figure: bool = False) -> tuple[int, list[dict]]:
        timing.sort(key=lambda r: r["group"])
        return _write_outputs(run_dir, plan, rows(), timing, shape, status=status, figure=figure)

    try:
        if resume_dir is None:
            if raw_text is not None:
                atomic_write_text(run_dir / "sweep.yaml", raw_text)
            source = sweep_source(sw)
            if source is not None:  # what --resume needs to finish this sweep
                context = {k: v for k, v in plan.context.items() if k != "run_dir"}
                doc = {"format": 1, "source": source, **context, "inputs": plan.inputs}
                doc["store"] = store.format
                doc.update(resume_record or {})
                doc["plan"] = []
                with atomic_open(run_dir / "resume.json") as fh:
                    _write_json_streamed(fh, doc, "plan", (plan.members(gi) for gi in range(len(groups))))
        (run_dir / "groups").mkdir(exist_ok=True)
        for gi in sorted(done):
            add(done[gi]["timing"], done[gi])
        rd.status.update(done=len(done), resumed=resume_dir is not None)
        todo = [gi for gi in range(len(groups)) if gi not in done]
        bar = SweepProgress(progress, len(groups), len(done), sw.name)
        try:
            for gi, res in backend.solve(plan, todo):
                g = groups[gi]
                bar.group(len(g))
                record = {
                    "group": gi + 1,
                    "size": len(g),
                    "solved": len(g.unique),
                    "mode": res["mode"],
                    "seconds": res["seconds"],
                }
                if "attempts" in res:
                    record["attempts"] = res["attempts"]
                if "error" in res:  # not solved (a worker lost too often): failed here, solved on --resume
                    failed = {"status": "failed", "stage": "backend", "message": res["error"]}
                    held[gi] = [dict(failed) for _ in range(len(g))]
                    add(record, _shape(held[gi]))
                else:
                    store.write(gi, plan.members(gi), plan.values(gi), record, res["metrics"])
                    add(record, _shape(res["metrics"]))
                rd.status.update(done=len(timing))
        finally:
            bar.close()
            backend.close()
        final = "failed" if shape["failed"] else "complete"
        results, failed = outputs(final, figure=True)
        message = f"{len(failed)} of {results} results failed" if failed else ""
        if finish:
            rd.status.update(final, message=message)
        else:
            rd.status.update(message="the sweep is solved" + (f" ({message})" if message else ""))
    except KeyboardInterrupt as exc:
        finished = sum(r["size"] for r in timing)
        summary = (
            f"{len(timing)} of {len(groups)} groups finished ({finished} of {plan.jobs} results in "
            "points.csv)"
        )
        interrupt = rd.interrupt(exc, summary)  # recorded first: the outputs may be cut short too
        with contextlib.suppress(Exception, KeyboardInterrupt):
            outputs("interrupted")
        raise interrupt from None
    except OutputError as exc:
        written = sum(1 for gi in range(len(groups)) if store.written(gi))
        rd.status.try_update("failed", message=one_line(exc))
        tail = f"; finish it with {rd.resume}" if rd.resume else ""
        raise OutputError(
            f"{exc} (run directory {run_dir}: {written} of {len(groups)} groups written, the others not "
            f"solved or not written{tail})"
        ) from None
    except Exception as exc:  # a defect: the directory must not stay "running"
        rd.defect(exc)
        raise
    finally:
        if finish:
            rd.status.close()
        lock.close()
    return SweepResult(sw, plan.points, run_dir, timing, results, failed, rd, _read=rows)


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


def _md_cell(key: str, value, status: str) -> str:
    if key.startswith("settling_time"):
        return fmt_time(value) if status == "ok" else "–"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def _write_outputs(
    run_dir: Path, plan: Plan, rows, timing: list[dict], shape: dict, *, status: str, figure: bool = False
) -> tuple[int, list[dict]]:
    """Write ``points.csv``, ``points.md`` and ``metrics.json`` (and ``summary.png`` with ``figure``)
    from ``rows`` (:func:`_iter_rows`), row by row: each file through a temporary, none held
    whole. ``shape`` gives the tables' columns (:func:`_shape` over every group). Returns the
    number of rows and the failed ones."""
    sw = plan.sw
    keys = list(sw.grid) + list(sw.zip)
    curves: dict[str, dict[float, list]] = {}  # the summary figure: controller -> x -> [sum, count]
    x = sw.summary.x or (keys[0] if keys else None)
    col = f"settling_time_{sw.summary.change}"
    count, failed = 0, []
    doc = {"sweep": sw.name, "status": status, "keys": keys, "groups": timing, "points": []}
    with (
        atomic_open(run_dir / "points.csv") as fc,
        atomic_open(run_dir / "points.md") as fm,
        atomic_open(run_dir / "metrics.json") as fj,
    ):
        fm.write(f"# {sw.name}\n\n")
        if status == "interrupted":  # a table of the finished groups only must not look whole
            done = f"{len(timing)} of {len(plan.groups)} groups"
            fm.write(f"**Interrupted: the rows of {done} only** (status.json says how to finish it).\n\n")
        writer = None

        def stream():
            nonlocal writer, count
            for r in rows:
                flat = _flat_row(r, keys, shape["changes"], shape["steps"])
                if writer is None:
                    writer = csv.DictWriter(fc, fieldnames=list(flat))
                    writer.writeheader()
                    fm.write("| " + " | ".join(flat) + " |\n|" + "---|" * len(flat) + "\n")
                writer.writerow(flat)
                fm.write("| " + " | ".join(_md_cell(k, v, flat["status"]) for k, v in flat.items()) + " |\n")
                if r["status"] != "ok":
                    failed.append(r)
                elif x is not None and flat.get(col) is not None and isinstance(flat.get(x), (int, float)):
                    acc = curves.setdefault(r["controller"], {}).setdefault(float(flat[x]), [0.0, 0])
                    acc[0] += flat[col]
                    acc[1] += 1
                count += 1
                yield r

        _write_json_streamed(fj, doc, "points", stream(), indent=2)
        if writer is None:
            fm.write("|  |\n|\n")
    if figure and x is not None and count and not shape["changes"]:
        print("mann-torch: note: summary.png not written (no changes within the horizon)", file=sys.stderr)
    elif figure and x is not None and count and sw.summary.change <= shape["changes"]:
        try:
            _summary_figure(run_dir / "summary.png", sw, x, curves)
        except Exception as exc:  # the points are written: a figure is not worth failing for
            print(f"mann-torch: note: summary.png not written ({type(exc).__name__}: {exc})", file=sys.stderr)
    return count, failed


def _summary_figure(path: Path, sw: SweepConfig, x: str, curves: dict) -> None:
    """Settling time after change ``summary.change`` against ``summary.x`` (first swept key by default),
    per controller, the mean over the other swept keys (``curves``: controller -> x -> [sum, count])."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    for ctrl, pts in curves.items():
        xs = sorted(pts)
        ax.plot(xs, [pts[v][0] / pts[v][1] for v in xs], "o-", label=ctrl)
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


def failure_lines(sw: SweepConfig, rows: list[dict], limit: int = 20) -> list[str]:
    """One ``mann-torch: point ... failed: ...`` line per failed result of ``rows`` (the first
    ``limit``, then a count): what the ``sweep`` and ``study`` commands print on stderr."""
    failed = [r for r in rows if r.get("status") != "ok"]
    lines = []
    for r in failed[:limit]:
        values = ", ".join(f"{k}={r.get(k)}" for k in list(sw.grid) + list(sw.zip))
        lines.append(
            f"mann-torch: point {r['point']} ({values}) controller {r['controller']!r} failed: "
            f"{r.get('message')}"
        )
    if len(failed) > limit:
        lines.append(f"mann-torch: ... and {len(failed) - limit} more failures (see points.csv)")
    return lines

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

Before anything is built the number of points is checked against ``max_points`` (default
10,000); before anything is solved, every point's config and work, one loop of each structure
class (plant, weights, reference and initial state: :func:`structure_class`), and the memory of
the loops and of the largest batched solve (:mod:`~mann_torch.runner.budget`). The driver keeps
no loop: the structure keys come from one loop per class, the distinct solves from the configs
(:func:`solve_class`), and a group carries its points; the backend builds their loops where it
solves them (:func:`build_members`).

Each finished group is written once, atomically, to ``groups/<k>.json`` (or ``groups/<k>.parquet``
with ``store: parquet``: :mod:`~mann_torch.runner.store`) in the run directory as it
arrives, and ``status.json`` says how many groups are done (:mod:`~mann_torch.runner.rundir`),
so an interrupted sweep keeps the groups it finished. ``points.csv``, ``points.md`` and
``metrics.json`` are derived from the groups once, at the end or at an interrupt: no file is
rewritten per group (``--resume`` derives them for a sweep whose process was killed outright).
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
import hashlib
import io
import itertools
import json
import math
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

import numpy as np
import torch
from pydantic import Field, PrivateAttr, ValidationError, model_validator

from ..closed_loop import ClosedLoop
from ..errors import ConfigError, OutputError
from ..outputs.report import fmt_time
from ..solve.simulate import simulate
from .batching import chunk_solves, stack_loops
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
from .builders import MAX_ORDER, build_changes, build_loops, build_plant, weights_path
from .config import (
    ExperimentConfig,
    Name,
    Number,
    RegimeSpec,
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
    tag_regimes,
)
from .rundir import RunDir, atomic_write_text, read_status
from .store import GroupStore, check_format

__all__ = [
    "SweepConfig",
    "SweepPoint",
    "Job",
    "Group",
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
    "group_task",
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
    run directory, one row per (point, controller) and one timing record per group."""

    sw: SweepConfig
    points: list[SweepPoint]
    run_dir: Path
    rows: list[dict]
    timing: list[dict]
    #: the run directory's lifecycle, left running by ``finish=False`` for the caller to finish
    rundir: RunDir | None = field(default=None, repr=False, compare=False)

    @property
    def failed(self) -> list[dict]:
        """The rows whose status is not ``ok``."""
        return [r for r in self.rows if r.get("status") != "ok"]

    @property
    def solves(self) -> int:
        """Distinct solves of the groups."""
        return sum(g["solved"] for g in self.timing)


@dataclass
class SweepPoint:
    """One sweep point: its index, swept values and resolved experiment config."""

    index: int
    values: dict[str, Any]
    cfg: ExperimentConfig


@dataclass
class Job:
    """One (point, controller) of a sweep. The driver builds no loop for it (a group carries its
    points, and the backend builds their loops where it solves them: :func:`build_members`);
    ``loop`` and its initial state ``x0`` ``(n,)`` are set only where a caller built them."""

    point: SweepPoint
    controller: str
    loop: ClosedLoop | None = None
    x0: torch.Tensor | None = None


@dataclass
class Group:
    """One batched solve of a sweep: its members, the distinct solves among them (``unique``: points
    that differ only in constants their memory mode leaves unused are one solve) and, for each
    member, the index of its solve in ``unique``."""

    members: list[Job]
    unique: list[Job]
    where: list[int]

    @property
    def cfg(self) -> ExperimentConfig:
        """The config of the group's first point: its horizon, solver and settling are the group's."""
        return self.members[0].point.cfg


class Backend(Protocol):
    """What solves a sweep's groups (:class:`LocalBackend`, :class:`~.ray_backend.RayBackend`)."""

    name: str

    def open(self) -> None:
        """Connect (before the run directory is made: a bad address leaves nothing behind)."""

    def solve(
        self, todo: list[int], groups: list[Group], sw: SweepConfig, bands: dict, context: dict
    ) -> Iterator[tuple[int, dict]]:
        """Yield ``(group index, result)`` as each group of ``todo`` is solved
        (:meth:`LocalBackend.solve`)."""

    def close(self) -> None:
        """Release what :meth:`open` took (after an interrupt too)."""


def _yaml_text(value: Any) -> str:
    """``value`` as YAML flow text: JSON, but for the floats JSON has no word for (``.nan``,
    ``.inf``, ``-.inf``: JSON's ``NaN`` would read back as a string)."""
    if isinstance(value, float) and not math.isfinite(value):
        return ".nan" if value != value else (".inf" if value > 0 else "-.inf")
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {_yaml_text(v)}" for k, v in value.items()) + "}"
    return json.dumps(value)


def _fmt_override(key: str, value: Any) -> str:
    return f"{key}={_yaml_text(value)}"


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


def resolve_point(base: dict, values: dict[str, Any], controllers: list[str] | None) -> ExperimentConfig:
    """The experiment config of one sweep point: ``base`` (the base with the sweep's ``set`` applied)
    with the point's swept ``values``, restricted to ``controllers`` (all when ``None``).

    Raises
    ------
    ConfigError
        ``sweep point {values}: ...`` naming the key.
    """
    data = apply_overrides(base, [_fmt_override(k, v) for k, v in values.items()])
    try:
        cfg = parse_config(data)
    except ConfigError as exc:
        raise ConfigError(f"sweep point {values}: {exc}", key=exc.key) from None
    if controllers is not None:
        missing = [c for c in controllers if c not in cfg.controllers]
        if missing:
            raise ConfigError(
                f"expected controller names from {sorted(cfg.controllers)}, got {missing}",
                key="controllers",
            )
        cfg = cfg.model_copy(update={"controllers": {c: cfg.controllers[c] for c in controllers}})
    return cfg


def sweep_from_source(source: dict) -> tuple[SweepConfig, list[SweepPoint]]:
    """The sweep section and every point's resolved config from :func:`read_sweep_source`'s data
    (all validated up front). The source is kept on the sweep (:func:`sweep_source`)."""
    sw = _validate_sweep(source["sweep"])
    base = set_base(sw, source["base"])
    keys = list(sw.grid)
    combos = list(itertools.product(*[sw.grid[k] for k in keys])) or [()]
    zip_rows = [dict(zip(sw.zip, row)) for row in zip(*sw.zip.values())] if sw.zip else [{}]
    points = []
    for combo in combos:
        for zrow in zip_rows:
            values = {**dict(zip(keys, combo)), **zrow}
            points.append(SweepPoint(len(points), values, resolve_point(base, values, sw.controllers)))
    sw._source = source
    return sw, points


def set_base(sw: SweepConfig, base: dict) -> dict:
    """The base mapping with the sweep's fixed ``set`` overrides applied."""
    return apply_overrides(base, [_fmt_override(k, v) for k, v in sw.set.items()])


def sweep_source(sw: SweepConfig) -> dict | None:
    """The source data a sweep was resolved from (``None`` for a sweep built otherwise)."""
    return sw._source


def load_sweep(path: str | Path, overrides: list[str] | None = None) -> tuple[SweepConfig, list[SweepPoint]]:
    """Read a sweep file and resolve every point's experiment config (all validated up front)."""
    return sweep_from_source(read_sweep_source(path, overrides))


def sweep_from_mapping(raw: dict, path: Path) -> tuple[SweepConfig, list[SweepPoint]]:
    """:func:`load_sweep` of a mapping already read (and overridden) from the file ``path``, whose
    folder a relative ``base`` is found in."""
    return sweep_from_source(source_from_mapping(raw, Path(path)))


#: The constants whose values are only values of a closed loop (scalar buffers), never its structure.
_VALUE_CONSTANTS = ("K", "C_w", "C_v", "kappa", "k_z", "c_w")
#: The weight initialisation's fields that choose the weights' values, not their shapes.
_VALUE_WEIGHTS = ("scheme", "seed", "scale", "mu_scheme")


def structure_class(cfg: ExperimentConfig, controller: str) -> str:
    """The resolved config of controller ``controller``'s loop less what only sets its values: a
    text equal for two (point, controller) pairs whose loops have equal structure keys (the plant,
    the reference's kind, the shapes of every buffer, the changes' times, kinds and components,
    the memory modes, the horizon, solver and settling: what decides whether loops can be
    stacked into one batched solve), computed from the config alone.

    What is left out: the gains and memory constants but ``N`` and ``n_s`` (scalar buffers), the
    weight initialisation but a weights file (``initial_weights.file``: its arrays' shapes), the
    initial state (not a buffer), the noise's seed, the other controllers and what a solve never
    reads (``name``, ``description``, ``output``, ``paper``, a controller's ``label``). The plant,
    reference, changes, noise, memory mode, ``N``, ``n_s``, device, horizon, solver and settling stay.
    Equal classes have equal structure keys, so a sweep builds one loop per class to read the key
    from; unequal classes may still share a key (two memory-less controllers at other gains), and
    then share a group.
    """
    d = cfg.model_dump(mode="json")
    for k in ("name", "description", "output", "paper", "initial_state"):
        d.pop(k, None)
    for k in _VALUE_CONSTANTS:
        d["constants"].pop(k, None)
    for k in _VALUE_WEIGHTS:
        d["initial_weights"].pop(k, None)
    ctrl = d.pop("controllers")[controller]
    for k in (*_VALUE_CONSTANTS, "label"):
        ctrl.pop(k, None)
    if ctrl.get("initial_weights") is not None:
        for k in _VALUE_WEIGHTS:
            ctrl["initial_weights"].pop(k, None)
    if d.get("noise") is not None:
        d["noise"].pop("seed", None)
    d["controller"] = ctrl
    return json.dumps(d, sort_keys=True, default=repr)


def _structure_key(loop, cfg: ExperimentConfig) -> tuple:
    """Loops with equal keys can be stacked into one batch: the plant, the reference's kind, the
    shapes of every buffer, the changes' times, kinds and components, the memory modes, the
    horizon, solver and settling."""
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


def solve_class(cfg: ExperimentConfig, controller: str) -> bytes:
    """A digest of everything the solve of controller ``controller``'s loop of ``cfg`` depends on,
    from the config alone: two (point, controller) pairs of one structure with equal digests are
    one solve.

    The resolved config less what a solve never reads (``name``, ``description``, ``output``,
    ``paper``, the controllers' names and labels), with the controller's merged constants and
    initial weights, and without the constants its memory mode leaves unused (``c_w`` without
    memory, ``k_z`` without a memory state) or the seed and scale of weights that are all zeros:
    so the NN points of a ``c_w`` sweep, for example, are one solve.
    """
    d = cfg.model_dump(mode="json")
    for k in ("name", "description", "output", "paper", "controllers", "constants", "initial_weights"):
        d.pop(k, None)
    memory = cfg.controllers[controller].memory
    constants = dict(cfg.constants_for(controller))
    if memory == "off":
        constants.pop("c_w")
    if memory != "dynamic":
        constants.pop("k_z")
    weights = cfg.weights_for(controller).model_dump(mode="json")
    if weights["file"] is None and weights["scheme"] == weights["mu_scheme"] == "zeros":
        weights.pop("seed")
        weights.pop("scale")
    d.update(memory=memory, constants=constants, weights=weights)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=repr).encode()).digest()


def _unique(members: list, digests: list[bytes]) -> tuple[list, list[int]]:
    """The members with distinct solves (``digests``: :func:`solve_class`), and for each member the
    index of its solve among them."""
    first: dict[bytes, int] = {}
    unique, where = [], []
    for m, fp in zip(members, digests):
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


@dataclass
class _Planned:
    """The driver's plan of a sweep's jobs (:func:`_plan_jobs`): for each job its structure key, solve
    digest and plant order, each point's band, and the state sizes of the loops."""

    jobs: list[Job]
    keys: list[tuple]
    digests: list[bytes]
    orders: dict[int, int]
    bands: dict
    loops_bytes: int


def _groups(plan: _Planned, max_batch: int) -> list[Group]:
    """The batched solves.

    Jobs of one structure key are deduplicated first (points that differ only in unused
    constants are one solve: :func:`solve_class`), then their distinct solves are split into
    chunks of at most ``max_batch``: per-plant cost grows past ~8k plants (allocator page faults).
    A chunk's members are the jobs whose solve is in it, in their original order.
    """
    by_key: dict[tuple, list[int]] = {}
    for i, key in enumerate(plan.keys):
        by_key.setdefault(key, []).append(i)
    groups = []
    for idx in by_key.values():
        members = [plan.jobs[i] for i in idx]
        unique, where = _unique(members, [plan.digests[i] for i in idx])
        groups += [Group(*g) for g in chunk_solves(members, unique, where, max_batch)]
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


def _check_class(cfg: ExperimentConfig, controller: str, structure: str) -> str:
    """What a build's checks read beyond the structure class (:func:`structure_class`): the initial
    state (probed on the plant, bounded by ``solver.max_abs_state``) and the weights' scheme and
    scale (the initial weights' magnitude). Points of one check class are checked once."""
    w = cfg.weights_for(controller)
    return json.dumps([structure, cfg.initial_state, w.scheme, w.mu_scheme, w.scale], default=repr)


def _plan_jobs(points: list[SweepPoint], base_dir, allow_import, limit) -> _Planned:
    """Every (point, controller) as a :class:`Job` with its structure key and solve digest, and
    each point's band, building and checking one loop per check class (:func:`_check_class`) as a
    run checks its controllers (plant, weights, reference, initial state), and checking each
    point's work; no loop is kept.

    The loops' memory is checked against ``limit`` before any is built.
    """
    _check_jobs_memory(points, base_dir, allow_import, limit)
    jobs, keys, digests, orders, bands, band_cache = [], [], [], {}, {}, {}
    checked: dict[str, tuple] = {}  # check class -> (structure key, n, change times, reference, D)
    loops_bytes = 0
    for p in points:
        cfg = p.cfg
        try:
            classes = {}
            for name in cfg.controllers:
                structure = structure_class(cfg, name)
                classes[name] = _check_class(cfg, name, structure)
            new = [name for name in cfg.controllers if classes[name] not in checked]
            loops = build_loops(cfg, new, base_dir=base_dir, allow_import=allow_import) if new else {}
            for name, (loop, _) in loops.items():
                change_times = tuple(loop.changes.change_times(0.0, cfg.horizon))
                checked[classes[name]] = (
                    _structure_key(loop, cfg),
                    loop.n,
                    change_times,
                    loop.reference,
                    loop.layout.D,
                )
            for i, name in enumerate(cfg.controllers):
                key, n, change_times, reference, D = checked[classes[name]]
                if i == 0:
                    check_work(cfg, output_points(cfg, len(change_times)), len(change_times))
                    bkey = (
                        cfg.reference.model_dump_json(),
                        cfg.settling.model_dump_json(),
                        cfg.horizon,
                        cfg.solver.dt_out,
                        change_times,
                        n,
                    )
                    if bkey not in band_cache:
                        band_cache[bkey] = settling_band(cfg, reference, n, list(change_times))
                    bands[p.index] = band_cache[bkey]
                    orders[p.index] = n
                if name in loops:
                    check_start(cfg, name, *loops[name])
                jobs.append(Job(p, name))
                keys.append(key)
                digests.append(solve_class(cfg, name))
                loops_bytes += 2 * 8 * D
        except ConfigError as exc:
            raise ConfigError(f"sweep point {p.values}: {exc}", key=exc.key) from None
    return _Planned(jobs, keys, digests, orders, bands, loops_bytes)


def _check_group_memory(
    groups, orders: dict[int, int], jobs_bytes: int, limit, max_batch: int, record: str = "minimal"
) -> None:
    """Refuse when the loops plus the largest group's batched solve exceed ``limit`` (``orders``: each
    point's plant order)."""
    worst = None
    for g in groups:
        cfg, name, unique = g.cfg, g.members[0].controller, g.unique
        n = orders[g.members[0].point.index]
        layout = state_layout(cfg, name, n)
        T = output_points(cfg, len(build_changes(cfg, n).change_times(0.0, cfg.horizon)))
        est = estimate_solve(layout, cfg, T, len(unique), record)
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


def _solve_group(batch, loops, cfg, bar, kw) -> tuple[list, str]:
    """Solve one group: batched, or point by point when the batched solve fails (any exception).

    ``batch`` is the stacked ``(loop, x0)``, a callable making it, or ``None`` when the loops could
    not be stacked; ``loops`` a callable returning
    the distinct ``(loop, x0)`` pairs, called only when the batched solve fails.
    """
    if batch is not None:
        with contextlib.suppress(Exception):  # a failure is re-solved one by one: the others are kept
            loop, x0 = batch() if callable(batch) else batch
            traj = simulate(loop, x0, (0.0, cfg.horizon), progress=bar, **kw)
            return [(traj.select(b), {"status": "ok"}) for b in range(x0.shape[0])], "batched"
    return [_solve_one(lp, x0, cfg, kw) for lp, x0 in loops()], "one by one (batched solve failed)"


def _solve_one(loop, x0, cfg, kw) -> tuple:
    """``(trajectory, status)`` of one point's solve; any exception fails this point alone."""
    try:
        return simulate(loop, x0, (0.0, cfg.horizon), **kw), {"status": "ok"}
    except Exception as exc:
        traj = getattr(exc, "trajectory", None)
        return traj, failure_status(exc, traj)


def _plain(m: dict) -> dict:
    """``m`` as JSON gives it back (NumPy scalars to floats): fresh and reloaded results are equal."""
    return json.loads(json.dumps(m, default=float))


def solve_and_measure(
    cfg: ExperimentConfig, batch, loops, where: list[int], bands: list, bar=None, record: str = "minimal"
) -> tuple[list[dict], str, float]:
    """Solve one group's distinct loops and measure each member: what a backend runs per group.

    Parameters
    ----------
    cfg: the config of the group's first point (horizon, solver and settling are the group's).
    batch: the distinct loops stacked, ``(loop, x0 (B, n))``
        (:func:`~mann_torch.runner.batching.stack_loops`), or a callable returning them.
    loops: a callable returning the B distinct ``(loop, x0 (n,))`` pairs, called only when the
        batched solve fails (they are then solved one by one).
    where: for each member of the group, the index of its solve.
    bands: for each member, its absolute settling band (or ``None``).
    bar: a progress callback for the batched solve, or ``None``.
    record: the solve's record level (:attr:`SweepConfig.record`).

    Returns
    -------
    The metrics entry of each member (:func:`~mann_torch.runner.experiment.controller_metrics`,
    as JSON data), the solve mode and the seconds the solve took. Members that share a solve and
    a band share one measurement.
    """
    kw = dict(cfg.solver.simulate_kwargs(batched=True), record=record)
    t0 = time.perf_counter()
    results, mode = _solve_group(batch, loops, cfg, bar, kw)
    seconds = time.perf_counter() - t0
    cache: dict[tuple, dict] = {}
    metrics = []
    for w, band in zip(where, bands):
        if (w, band) not in cache:
            tr, st = results[w]
            cache[(w, band)] = _plain(controller_metrics(cfg, tr, st, band=band))
        metrics.append(dict(cache[(w, band)]))
    return metrics, mode, seconds


def group_task(sw: SweepConfig, group: Group, bands: dict, context) -> dict:
    """What a worker needs to solve one group: the group's config and the swept values of its
    distinct points (from which, with the base config, it resolves them and builds their loops:
    :func:`solve_group_task`), each member's solve and band.

    ``context`` holds ``base_dir``, ``allow_import`` and ``cwd`` (folders a plant factory may come from).
    """
    return {
        "cfg": group.cfg,
        "points": [m.point.index for m in group.unique],
        "unique": [(m.point.values, m.controller) for m in group.unique],
        "where": list(group.where),
        "bands": [bands.get(m.point.index) for m in group.members],
        "controllers": sw.controllers,
        "record": sw.record,
        **context,
    }


def solve_group_task(task: dict, base: dict) -> tuple[list[dict], str, float]:
    """The worker side of :func:`group_task`: resolve the distinct points from ``base`` (the base with
    the sweep's ``set``) and their swept values, build their loops (:func:`build_members`), and
    :func:`solve_and_measure` them stacked (one by one should the batched solve fail).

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
            cfgs[index] = resolve_point(base, values, task["controllers"])
        entries.append((index, cfgs[index], name))
    loops = build_members(entries, base_dir, task["allow_import"])
    return solve_and_measure(
        task["cfg"],
        lambda: stack_loops([lp for lp, _ in loops], [x0 for _, x0 in loops]),
        lambda: loops,
        task["where"],
        task["bands"],
        record=task.get("record", "minimal"),
    )


class LocalBackend:
    """Solve the groups one after the other in this process (the default backend)."""

    name = "local"

    def __init__(self, progress: bool = True):
        self.progress = progress

    def open(self) -> None:
        """Nothing to connect to."""

    def solve(
        self, todo: list[int], groups: list[Group], sw: SweepConfig, bands: dict, context: dict
    ) -> Iterator[tuple[int, dict]]:
        """Yield ``(group index, result)`` as each group is solved; ``result`` holds ``metrics``,
        ``mode``, ``seconds`` (and ``error`` when the group could not be solved at all)."""
        for gi in todo:
            g = groups[gi]
            bar = ProgressBar(
                self.progress, g.cfg.horizon, f"group {gi + 1}/{len(groups)} (B={len(g.unique)})"
            )
            try:
                try:  # the group's distinct loops, built here from their points
                    loops = build_members(
                        [(m.point.index, m.point.cfg, m.controller) for m in g.unique],
                        context["base_dir"] and Path(context["base_dir"]),
                        context["allow_import"],
                    )
                except ConfigError as exc:  # the driver checked one point of each class, not this one
                    yield gi, {"mode": "not solved", "seconds": 0.0, "error": one_line(exc)}
                    continue
                metrics, mode, seconds = solve_and_measure(
                    g.cfg,
                    lambda loops=loops: stack_loops([lp for lp, _ in loops], [x0 for _, x0 in loops]),
                    lambda loops=loops: loops,
                    g.where,
                    [bands.get(m.point.index) for m in g.members],
                    bar,
                    record=sw.record,
                )
                del loops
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


def input_digests(points: list[SweepPoint], base_dir: Path | None) -> dict[str, str]:
    """The SHA-256 of every file the points read besides their config: weights files
    (``initial_weights.file``) and the modules of plant factories (after they were imported).

    ``resume.json`` records them, and ``--resume`` refuses to finish a sweep whose inputs changed:
    its finished groups were solved from the old ones.
    """
    out: dict[str, str] = {}
    seen: set = set()
    for p in points:
        cfg = p.cfg
        for name in cfg.controllers:
            file = cfg.weights_for(name).file
            if file is not None and ("w", file) not in seen:
                seen.add(("w", file))
                out[f"initial_weights.file {file}"] = _digest(weights_path(file, base_dir))
        factory = cfg.plant.factory
        if factory is not None and ("f", factory) not in seen:
            seen.add(("f", factory))
            module = sys.modules.get(factory.split(":", 1)[0])
            path = getattr(module, "__file__", None)
            if path is not None:
                out[f"plant.factory module {factory.split(':', 1)[0]} ({path})"] = _digest(Path(path))
    return out


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(2**20), b""):
                h.update(block)
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc})"
    return h.hexdigest()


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


def _check_group_values(run_dir: Path, store: GroupStore, plan: list, values: list) -> None:
    """Refuse to resume when a finished group's file records other swept values than the points of
    ``resume.json`` give its members now (its grid or zip was edited since the group was solved):
    the group's rows would carry values it was not solved under."""
    for gi, members in enumerate(plan):
        data = store.read(gi)
        if data is None or data["members"] != members or not isinstance(data["values"], list):
            continue  # no file, or a damaged one: solved again
        now = store.plain(values[gi])
        for (point, controller), was, is_ in zip(members, data["values"], now):
            if not isinstance(was, dict):
                continue
            for key in sorted(set(was) | set(is_)):
                if was.get(key, "absent") != is_.get(key, "absent"):
                    raise ConfigError(
                        f"--resume: {key} of point {point} is {is_.get(key, 'absent')!r} in "
                        f"{run_dir}/resume.json, but its finished group {gi + 1} ({controller!r}) was "
                        f"solved at {was.get(key, 'absent')!r}: resume.json was edited since; restore "
                        "it, or start the sweep anew",
                        key="--resume",
                    )


def _plan(groups) -> list[list[list]]:
    """The members ``[point, controller]`` of each group: what ``resume.json`` records."""
    return [[[m.point.index, m.controller] for m in g.members] for g in groups]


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
    backend: Backend | None = None,
    resume_dir: Path | None = None,
    command: str = "sweep",
    resume_record: dict | None = None,
    finish: bool = True,
) -> SweepResult:
    """:func:`run_sweep` and :func:`resume_sweep` (``resume_dir``): one code path."""
    limit = available_memory() if max_memory == AUTO else max_memory
    planned = _plan_jobs(points, base_dir, allow_import, limit)
    jobs, bands = planned.jobs, planned.bands
    groups = _groups(planned, sw.max_batch)
    _check_group_memory(groups, planned.orders, planned.loops_bytes, limit, sw.max_batch, sw.record)
    del planned
    plan = _plan(groups)
    values = [[_plain(m.point.values) for m in g.members] for g in groups]
    keys = list(sw.grid) + list(sw.zip)
    inputs = input_digests(points, base_dir)
    context = {
        "base_dir": str(base_dir) if base_dir is not None else None,
        "allow_import": list(allow_import),
        "cwd": str(Path.cwd()),
    }
    lock = None
    done: dict[int, dict] = {}
    if resume_dir is not None:  # checked before anything is written or connected
        run_dir = Path(resume_dir)
        lock = _lock(run_dir, "--resume")
        try:
            _check_not_running(run_dir)
        except ConfigError:
            lock.close()
            raise
        saved = json.loads((run_dir / "resume.json").read_text())
        recorded = saved["plan"]
        if recorded != plan:
            lock.close()
            raise ConfigError(
                f"--resume: the groups of {run_dir}'s sweep are not those recorded in its resume.json "
                f"({len(recorded)} recorded, {len(plan)} now): was mann_torch changed? Start it anew",
                key="--resume",
            )
        try:
            _check_inputs(run_dir, saved.get("inputs"), inputs)
        except ConfigError:
            lock.close()
            raise
        store = GroupStore(run_dir, keys, saved.get("store", "json"))  # older sweeps wrote JSON
        done = store.done(plan, values)
        try:
            _check_group_values(run_dir, store, plan, values)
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
    except BaseException:
        backend.close()
        if lock is not None:
            lock.close()
        raise
    rows: list[dict] = []
    timing: list[dict] = []
    order = {(p.index, c): i for p in points for i, c in enumerate(p.cfg.controllers)}

    def add(gi: int, metrics: list[dict], record: dict) -> None:
        timing.append(record)
        for job, m in zip(groups[gi].members, metrics):
            p = job.point
            if isinstance(p.cfg.changes, RegimeSpec) and m.get("changes"):
                # the group measured its members with its first point's config: the levels are each
                # point's own (a grid over changes.regimes shares one group)
                tag_regimes(m["changes"], p.cfg.changes)
            rows.append({"point": p.index, "controller": job.controller, **p.values, "group": gi + 1, **m})

    try:
        if resume_dir is None:
            if raw_text is not None:
                atomic_write_text(run_dir / "sweep.yaml", raw_text)
            source = sweep_source(sw)
            if source is not None:  # what --resume needs to finish this sweep
                doc = {"format": 1, "source": source, **context, "plan": plan, "inputs": inputs}
                doc["store"] = store.format
                doc.update(resume_record or {})
                atomic_write_text(run_dir / "resume.json", json.dumps(doc, default=float))
        (run_dir / "groups").mkdir(exist_ok=True)
        for gi in sorted(done):
            add(gi, done[gi]["metrics"], done[gi]["timing"])
        rd.status.update(done=len(done), resumed=resume_dir is not None)
        todo = [gi for gi in range(len(groups)) if gi not in done]
        bar = SweepProgress(progress, len(groups), len(done), sw.name)
        try:
            for gi, res in backend.solve(todo, groups, sw, bands, context):
                g = groups[gi]
                bar.group(len(g.members))
                record = {
                    "group": gi + 1,
                    "size": len(g.members),
                    "solved": len(g.unique),
                    "mode": res["mode"],
                    "seconds": res["seconds"],
                }
                if "error" in res:  # not solved (a worker lost too often): failed here, solved on --resume
                    failed = {"status": "failed", "stage": "backend", "message": res["error"]}
                    add(gi, [dict(failed) for _ in g.members], record)
                else:
                    store.write(gi, plan[gi], values[gi], record, res["metrics"])
                    add(gi, res["metrics"], record)
                rd.status.update(done=len(timing))
        finally:
            bar.close()
            backend.close()
        rows.sort(key=lambda r: (r["point"], order[(r["point"], r["controller"])]))
        timing.sort(key=lambda r: r["group"])
        failed = [r for r in rows if r["status"] != "ok"]
        final = "failed" if failed else "complete"
        _write_outputs(run_dir, sw, points, rows, timing, status=final, figure=True)
        message = f"{len(failed)} of {len(rows)} results failed" if failed else ""
        if finish:
            rd.status.update(final, message=message)
        else:
            rd.status.update(message="the sweep is solved" + (f" ({message})" if message else ""))
    except KeyboardInterrupt as exc:
        summary = (
            f"{len(timing)} of {len(groups)} groups finished ({len(rows)} of {len(jobs)} results in "
            "points.csv)"
        )
        rows.sort(key=lambda r: (r["point"], order[(r["point"], r["controller"])]))
        timing.sort(key=lambda r: r["group"])
        with contextlib.suppress(OutputError):
            _write_outputs(run_dir, sw, points, rows, timing, status="interrupted")
        raise rd.interrupt(exc, summary) from None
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
    return SweepResult(sw, points, run_dir, rows, timing, rd)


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

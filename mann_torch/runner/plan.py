r"""A sweep's plan: its points, resolved when asked for, and the groups a backend solves.

The driver's part of a sweep (:mod:`~mann_torch.runner.sweep`), in the order it runs:

1. :class:`SweepPoints`, the grid's points as a sequence: a point's swept values come from its
   index (the grid's product, the last key fastest, then the zip), its config is resolved when
   asked for and not kept.
2. :func:`check_driver_memory`, before any point is resolved: the driver's bookkeeping (a few
   numbers per (point, controller), :data:`DRIVER_BYTES_PER_JOB`) against the memory available.
3. :func:`make_plan`, one pass over the points: each is resolved once, its work checked, its
   settling band computed (cached), and each of its controllers given a structure class
   (:func:`structure_class`); one loop per class (and per initial state and weight scale, which
   the build's checks read: :func:`check_class`) is built and checked as a run checks its
   controllers, its structure key read (:func:`structure_key`) and the loop dropped. What the plan
   keeps per (point, controller) is its point index, controller name and rank, and the index of
   its solve: the config is dropped once the point is planned.
4. The groups: the members of one structure key, their distinct solves merged by their configs
   (:func:`solve_class`), split into chunks of at most ``max_batch`` distinct solves
   (:func:`~mann_torch.runner.batching.chunk_solves`). The largest group's loops and batched
   solve are checked against the memory available.

A backend solves a group from :meth:`Plan.task`: the group's config and the swept values of its
distinct points, from which the worker (in this process or a Ray task) resolves them and builds
their loops (:func:`~mann_torch.runner.sweep.solve_group_task`).
"""

from __future__ import annotations

import hashlib
import json
import math
import operator
import sys
from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError
from .batching import chunk_solves
from .budget import (
    check_memory,
    check_work,
    dominant_key,
    estimate_solve,
    format_bytes,
    output_points,
    state_layout,
)
from .builders import MAX_ORDER, build_loops, build_plant, weights_path
from .config import ExperimentConfig, apply_overrides, parse_config
from .experiment import check_start, settling_band

if TYPE_CHECKING:
    from .sweep import SweepConfig

__all__ = [
    "DRIVER_BYTES_PER_JOB",
    "STORE_BYTES_PER_ROW",
    "SweepPoint",
    "SweepPoints",
    "Group",
    "Plan",
    "check_driver_memory",
    "check_store_size",
    "make_plan",
    "resolve_point",
    "structure_class",
    "structure_key",
    "solve_class",
    "check_class",
]

#: An estimate, with room to spare, of the disk a result takes: its row in a JSON group file
#: (about 1.6 kB measured: ``docs/scaling.md``) and its lines in ``points.csv``, ``points.md`` and
#: ``metrics.json``.
STORE_BYTES_PER_ROW = 4096

#: A bound of the driver's memory per (point, controller) while the points are planned: the group
#: arrays, the band index and the merge of identical solves while a structure is grouped, with
#: room to spare (``docs/scaling.md`` has the measured figure).
DRIVER_BYTES_PER_JOB = 1024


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


def fmt_override(key: str, value: Any) -> str:
    """``key=value`` as an override (:func:`~mann_torch.runner.config.apply_overrides`)."""
    return f"{key}={_yaml_text(value)}"


def resolve_point(base: dict, values: dict[str, Any], controllers: list[str] | None) -> ExperimentConfig:
    """The experiment config of one sweep point: ``base`` (the base with the sweep's ``set`` applied)
    with the point's swept ``values``, restricted to ``controllers`` (all when ``None``).

    Raises
    ------
    ConfigError
        ``sweep point {values}: ...`` naming the key.
    """
    data = apply_overrides(base, [fmt_override(k, v) for k, v in values.items()])
    try:
        cfg = parse_config(data)
    except ConfigError as exc:
        raise ConfigError(f"sweep point {values}: {exc}", key=exc.key) from None
    if controllers is not None:
        missing = [c for c in controllers if c not in cfg.controllers]
        if missing:
            raise ConfigError(
                f"controllers: expected controller names from {sorted(cfg.controllers)}, got {missing}",
                key="controllers",
            )
        cfg = cfg.model_copy(update={"controllers": {c: cfg.controllers[c] for c in controllers}})
    return cfg


@dataclass
class SweepPoint:
    """One sweep point: its index, swept values and resolved experiment config."""

    index: int
    values: dict[str, Any]
    cfg: ExperimentConfig


class SweepPoints(Sequence):
    """The points of a sweep, in the grid's order (its product, the last key varying fastest, each
    combination crossed with the zip's rows), resolved when asked for.

    ``points[i]`` is a :class:`SweepPoint` whose config is resolved then (and not kept here),
    :meth:`values` a point's swept values without resolving it; a slice gives a list.

    Parameters
    ----------
    sw: the sweep section.
    base: the base config's mapping with the sweep's ``set`` applied
        (:func:`~mann_torch.runner.sweep.set_base`).
    """

    def __init__(self, sw: SweepConfig, base: dict):
        self.sw, self.base = sw, base
        self._sizes = [(k, len(v)) for k, v in sw.grid.items()]
        self._rows = len(next(iter(sw.zip.values()))) if sw.zip else 1

    def __len__(self) -> int:
        return self.sw.n_points()

    def _index(self, index) -> int:
        i = operator.index(index)
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"sweep point {index} out of range for {n:,} points")
        return i

    def values(self, index: int) -> dict[str, Any]:
        """The swept values of point ``index`` (a new dict; the values are the grid's own)."""
        combo, row = divmod(self._index(index), self._rows)
        picked = []
        for key, size in reversed(self._sizes):
            combo, j = divmod(combo, size)
            picked.append((key, self.sw.grid[key][j]))
        out = dict(reversed(picked))
        for key, column in self.sw.zip.items():
            out[key] = column[row]
        return out

    def resolve(self, index: int) -> ExperimentConfig:
        """The resolved config of point ``index`` (:func:`resolve_point`)."""
        return resolve_point(self.base, self.values(index), self.sw.controllers)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        i = self._index(index)
        values = self.values(i)
        return SweepPoint(i, values, resolve_point(self.base, values, self.sw.controllers))

    def __iter__(self) -> Iterator[SweepPoint]:
        for i in range(len(self)):
            yield self[i]


class _GivenPoints(Sequence):
    """A list of resolved :class:`SweepPoint` (a sweep built without a source) as :class:`SweepPoints`."""

    def __init__(self, points: Sequence[SweepPoint]):
        for i, p in enumerate(points):
            if p.index != i:
                raise ConfigError(
                    f"expected sweep points numbered 0, 1, ..., got index {p.index} at {i}", key="points"
                )
        self.items, self.base = list(points), None

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index):
        return self.items[index]

    def values(self, index: int) -> dict[str, Any]:
        return self.items[index].values

    def resolve(self, index: int) -> ExperimentConfig:
        return self.items[index].cfg


def as_points(points) -> SweepPoints | _GivenPoints:
    """``points`` as a sequence with :meth:`SweepPoints.values` and :meth:`SweepPoints.resolve`."""
    return points if isinstance(points, (SweepPoints, _GivenPoints)) else _GivenPoints(points)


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


def structure_key(loop, cfg: ExperimentConfig) -> tuple:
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


def check_class(cfg: ExperimentConfig, controller: str, structure: str) -> str:
    """What a build's checks read beyond the structure class (:func:`structure_class`): the initial
    state (probed on the plant, bounded by ``solver.max_abs_state``) and the weights' scheme and
    scale (the initial weights' magnitude). Points of one check class are checked once."""
    w = cfg.weights_for(controller)
    return json.dumps([structure, cfg.initial_state, w.scheme, w.mu_scheme, w.scale], default=repr)


@dataclass
class Group:
    """One batched solve of a sweep.

    ``points[i]``, ``controllers[i]`` and ``ranks[i]`` are member ``i``'s point index, controller
    and the controller's place among its point's (the order of the rows), in the order of the
    points; ``unique`` the members whose solves are distinct (points that differ only in constants
    their memory mode leaves unused are one solve); ``where[i]`` the index in ``unique`` of member
    ``i``'s solve; ``cfg`` the config of the first member's point (the group's horizon, solver and
    settling); ``n`` and ``n_changes`` the plant's order and the changes within the horizon.
    """

    points: array
    controllers: list[str]
    ranks: array
    unique: array
    where: array
    cfg: ExperimentConfig = field(repr=False)
    #: the plant's order and the number of changes within the horizon (the group's memory)
    n: int = 0
    n_changes: int = 0

    def __len__(self) -> int:
        return len(self.points)

    @property
    def members(self) -> list[tuple[int, str]]:
        """``(point index, controller)`` of each member."""
        return list(zip(self.points, self.controllers))


@dataclass
class Plan:
    """What a sweep solves: its points, groups and each point's settling band, and the digests of
    the files the points read (:func:`make_plan`).

    ``context`` holds ``base_dir``, ``allow_import`` and ``cwd`` (the folders a plant factory or a
    weights file may come from), which a worker needs to build the loops, and, once the sweep has
    made it, ``run_dir`` (where a Ray worker marks each run of a task: the retries recorded).
    """

    sw: SweepConfig
    points: SweepPoints | _GivenPoints
    groups: list[Group]
    bands: list
    band_of: array = field(repr=False)
    inputs: dict[str, str]
    context: dict
    jobs: int

    def band(self, point: int):
        """The absolute settling band of point ``point`` (or ``None``)."""
        return self.bands[self.band_of[point]]

    def members(self, gi: int) -> list[list]:
        """``[point, controller]`` of each member of group ``gi``: what ``resume.json`` and the store
        record."""
        g = self.groups[gi]
        return [[p, c] for p, c in zip(g.points, g.controllers)]

    def values(self, gi: int) -> list[dict]:
        """The swept values of each member of group ``gi``, as JSON data."""
        return [_plain(self.points.values(p)) for p in self.groups[gi].points]

    def task(self, gi: int) -> dict:
        """What a worker needs to solve group ``gi``: the group's config and the swept values of its
        distinct points (from which, with the base config, it resolves them and builds their loops:
        :func:`~mann_torch.runner.sweep.solve_group_task`), each member's solve and band."""
        g = self.groups[gi]
        return {
            "group": gi + 1,
            "cfg": g.cfg,
            "points": [g.points[u] for u in g.unique],
            "unique": [(self.points.values(g.points[u]), g.controllers[u]) for u in g.unique],
            "where": list(g.where),
            "bands": [self.band(p) for p in g.points],
            "controllers": self.sw.controllers,
            "record": self.sw.record,
            **self.context,
        }


def _plain(m):
    """``m`` as JSON gives it back (NumPy scalars to floats): fresh and reloaded values are equal."""
    return json.loads(json.dumps(m, default=float))


def _base_controllers(points) -> int:
    """The controllers a point solves, read from the base config before any point is resolved."""
    sw = points.sw if isinstance(points, SweepPoints) else None
    if sw is not None and sw.controllers is not None:
        return len(sw.controllers)
    base = getattr(points, "base", None) or {}
    ctrls = base.get("controllers")
    return len(ctrls) if isinstance(ctrls, dict) and ctrls else 1


def check_driver_memory(points, limit: int | None) -> None:
    """Refuse, before any point is resolved, a sweep whose driver would need more than ``limit``
    bytes to plan it: :data:`DRIVER_BYTES_PER_JOB` per (point, controller), the count from the
    grid's size and the base's controllers."""
    jobs = len(points) * _base_controllers(points)
    check_memory(
        jobs * DRIVER_BYTES_PER_JOB,
        limit,
        f"planning the sweep's {jobs:,} (point, controller) pairs",
        "grid",
        hint=" (the driver's bookkeeping): shrink the grid or split the sweep",
    )


def check_store_size(points, folder: Path) -> None:
    """Refuse, before any point is resolved, a sweep whose results would not fit the disk under
    ``folder`` (the output folder, or the run directory it resumes): :data:`STORE_BYTES_PER_ROW`
    per (point, controller) against the space free there.

    Raises
    ------
    ConfigError
        Naming ``grid``, with the estimate and the space free.
    """
    import shutil

    rows = len(points) * _base_controllers(points)
    where = Path(folder).resolve()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        free = shutil.disk_usage(where).free
    except OSError:  # nothing to measure: the writes will say
        return
    need = rows * STORE_BYTES_PER_ROW
    if need > free:
        raise ConfigError(
            f"grid: the sweep's {rows:,} results need about {format_bytes(need)} on disk (the group files "
            f"and the tables), more than the {format_bytes(free)} free under {where}: shrink the grid, "
            "split the sweep or write elsewhere (--out)",
            key="grid",
        )


class _Structure:
    """The members of one structure key while the points are planned."""

    def __init__(self, n: int, n_changes: int):
        self.n, self.n_changes = n, n_changes
        self.points, self.ranks = array("q"), array("h")
        self.controllers: list[str] = []
        self.solve_ids = array("q")  # index of the member's solve among the structure's distinct solves
        self.first = array("q")  # the member of each distinct solve
        self.seen: dict[bytes, int] | None = {}

    def add(self, point: int, controller: str, rank: int, digest: bytes) -> None:
        sid = self.seen.setdefault(digest[:16], len(self.first))
        if sid == len(self.first):
            self.first.append(len(self.points))
        self.points.append(point)
        self.controllers.append(controller)
        self.ranks.append(rank)
        self.solve_ids.append(sid)


def _seeded(cfg: ExperimentConfig, controller: str) -> bool:
    """Whether controller ``controller``'s initial weights are drawn from its seed (not a file, not
    all zeros): then points of one check class differ in them."""
    w = cfg.weights_for(controller)
    return w.file is None and not (w.scheme == w.mu_scheme == "zeros")


def _loop_order(cfg: ExperimentConfig, orders: dict, base_dir, allow_import) -> int | None:
    """The plant's order, from the config or from its factory (built once per factory and params)."""
    if cfg.plant.factory is None:
        return cfg.plant.order()
    key = (cfg.plant.factory, json.dumps(cfg.plant.params, sort_keys=True, default=repr))
    if key not in orders:
        orders[key] = build_plant(cfg, base_dir, allow_import=allow_import).n
    return orders[key]


def make_plan(
    sw: SweepConfig,
    points,
    *,
    base_dir: Path | None,
    allow_import: tuple[str, ...] = (),
    limit: int | None = None,
) -> Plan:
    """Plan a sweep (the module docstring): resolve each point once, check it, group its
    (point, controller) pairs and check the memory, building one loop per check class.

    ``points``: :class:`SweepPoints`, or a list of :class:`SweepPoint` numbered from 0.

    Raises
    ------
    ConfigError
        ``sweep point {values}: ...`` for a point that cannot run, naming the key; naming ``grid``
        (or the key to change) for a sweep whose driver or largest group does not fit ``limit``.
    """
    points = as_points(points)
    check_driver_memory(points, limit)
    checked: dict[str, tuple] = {}  # check class -> (structure key, n, change times, reference)
    structures: dict[tuple, _Structure] = {}
    orders: dict[tuple, int] = {}
    band_ids: dict[tuple, int] = {}
    bands: list = []
    band_of = array("i")
    weights_files: set[str] = set()
    factories: set[str] = set()
    jobs = 0
    changes = 0  # the most changes within a point's horizon (the summary figure's)
    for i in range(len(points)):
        cfg = points.resolve(i)
        try:
            classes = {name: check_class(cfg, name, structure_class(cfg, name)) for name in cfg.controllers}
            new = [name for name in cfg.controllers if classes[name] not in checked]
            if new:
                n = _loop_order(cfg, orders, base_dir, allow_import)
                if n is not None and n <= MAX_ORDER:
                    for name in new:
                        D = state_layout(cfg, name, n).D
                        check_memory(
                            2 * 8 * D,
                            limit,
                            f"building a closed loop of {D:,} state entries",
                            "grid",
                            hint=": lower constants.N",
                        )
                loops = build_loops(cfg, new, base_dir=base_dir, allow_import=allow_import)
                for name, (loop, x0) in loops.items():
                    # the initial weights' magnitude is the class's only where no seed draws them;
                    # else each point's is checked where its group is solved (a failed row)
                    check_start(cfg, name, loop, x0, weights=not _seeded(cfg, name))
                    checked[classes[name]] = (
                        structure_key(loop, cfg),
                        loop.n,
                        tuple(loop.changes.change_times(0.0, cfg.horizon)),
                        loop.reference,
                    )
                del loops
            for rank, name in enumerate(cfg.controllers):
                key, n, change_times, reference = checked[classes[name]]
                if rank == 0:
                    check_work(cfg, output_points(cfg, len(change_times)), len(change_times))
                    changes = max(changes, len(change_times))
                    bkey = (
                        cfg.reference.model_dump_json(),
                        cfg.settling.model_dump_json(),
                        cfg.horizon,
                        cfg.solver.dt_out,
                        change_times,
                        n,
                    )
                    if bkey not in band_ids:
                        band_ids[bkey] = len(bands)
                        bands.append(settling_band(cfg, reference, n, list(change_times)))
                    band_of.append(band_ids[bkey])
                structure = structures.get(key)
                if structure is None:
                    structure = structures[key] = _Structure(n, len(change_times))
                structure.add(i, name, rank, solve_class(cfg, name))
                jobs += 1
                file = cfg.weights_for(name).file
                if file is not None:
                    weights_files.add(file)
        except ConfigError as exc:
            raise ConfigError(f"sweep point {points.values(i)}: {exc}", key=exc.key) from None
        if cfg.plant.factory is not None:
            factories.add(cfg.plant.factory)
    _check_summary_change(sw, changes)
    groups = []
    for structure in structures.values():
        structure.seen = None  # the digests are not needed once the solves are numbered
        m = len(structure.points)
        for mine, unique, where in chunk_solves(
            list(range(m)), list(structure.first), list(structure.solve_ids), sw.max_batch
        ):
            local = {pos: k for k, pos in enumerate(mine)}
            groups.append(
                Group(
                    array("q", (structure.points[j] for j in mine)),
                    [structure.controllers[j] for j in mine],
                    array("h", (structure.ranks[j] for j in mine)),
                    array("q", (local[u] for u in unique)),
                    array("q", where),
                    points.resolve(structure.points[mine[0]]),
                    structure.n,
                    structure.n_changes,
                )
            )
    plan = Plan(
        sw,
        points,
        groups,
        bands,
        band_of,
        input_digests(weights_files, factories, base_dir),
        {
            "base_dir": str(base_dir) if base_dir is not None else None,
            "allow_import": list(allow_import),
            "cwd": str(Path.cwd()),
        },
        jobs,
    )
    check_group_memory(plan, limit)
    return plan


def _check_summary_change(sw: SweepConfig, changes: int) -> None:
    """Refuse a ``summary.change`` beyond the most changes within a point's horizon (``changes``):
    the summary figure would be empty (a swept ``summary.x`` is checked by the sweep section).
    Points without changes have no settling times to show whatever the change: their sweep writes
    no figure and says so (a sweep file's change stays valid with ``set.changes=[]``)."""
    if (sw.grid or sw.zip) and 0 < changes < sw.summary.change:
        raise ConfigError(
            f"summary.change: expected at most {changes} (the changes within the horizon), got "
            f"{sw.summary.change} (the figure would be empty)",
            key="summary.change",
        )


def check_group_memory(plan: Plan, limit: int | None) -> None:
    """Refuse when the largest group (its distinct loops, which the backend builds where it solves
    it, and its batched solve) with the driver's bookkeeping exceeds ``limit``."""
    worst = None
    for g in plan.groups:
        name = g.controllers[0]
        layout = state_layout(g.cfg, name, g.n)
        est = estimate_solve(layout, g.cfg, output_points(g.cfg, g.n_changes), len(g.unique), plan.sw.record)
        total = est.total + 2 * 8 * layout.D * len(g.unique)
        if worst is None or total > worst[0]:
            worst = (total, est, g.cfg, name)
    if worst is None:
        return
    total, est, cfg, name = worst
    key, hint = dominant_key(cfg, name, est, batch_key="max_batch")
    if key == "max_batch":
        hint += f" (now {plan.sw.max_batch:,})"
    driver = plan.jobs * DRIVER_BYTES_PER_JOB
    check_memory(
        total + driver,
        limit,
        f"the largest batched solve ({est.batch:,} plants) with its loops and the driver's bookkeeping "
        f"({format_bytes(driver)})",
        key,
        hint=hint,
    )


def input_digests(weights_files, factories, base_dir: Path | None) -> dict[str, str]:
    """The SHA-256 of every file the points read besides their config: weights files
    (``initial_weights.file``) and the modules of plant factories (after they were imported).

    ``resume.json`` records them, and ``--resume`` refuses to finish a sweep whose inputs changed:
    its finished groups were solved from the old ones.
    """
    out: dict[str, str] = {}
    for file in sorted(weights_files):
        out[f"initial_weights.file {file}"] = _digest(weights_path(file, base_dir))
    for factory in sorted(factories):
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

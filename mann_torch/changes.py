r"""Abrupt changes of the unknown functions ``f_i``, as data.

The plant uses ``f_eff_i = s_i f_i + b_i`` with ``(s, b)`` piecewise constant between
change times. Changes are cumulative (``docs/paper.md``): a multiplicative change by ``a`` maps
``(s, b) -> (a s, a b)`` (the whole current ``f_eff`` is scaled), an additive change by
``c`` maps ``b -> b + c``. A change at or before the start time is folded into the initial
map (scenario 2's ``+0.001`` from ``t = 0``) and is not counted as an abrupt change.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ._util import DEFAULT_DTYPE, as_tensor, check_float_dtype, real_tensor
from .errors import ConfigError

__all__ = ["Change", "ChangeSchedule", "Interval", "paper_scenario", "regime_cycle", "regime_visits"]


@dataclass(frozen=True)
class Change:
    """One abrupt change at time ``t``.

    Parameters
    ----------
    t: change time (s).
    kind: ``"scale"`` (multiply ``f_eff``) or ``"shift"`` (add to ``f_eff``).
    value: the factor or the offset; a real number, or a real tensor or array broadcasting
        against ``(*batch,)``.
    components: 1-based indices ``i`` of the affected ``f_i``: one integer or a sequence of them
        (numpy integers too; stored as a tuple of ints), or ``None``: all. Each must be at most the
        plant order ``n``, checked when the schedule meets a plant (:meth:`ChangeSchedule.intervals`).

    Raises
    ------
    ConfigError
        At construction, for a ``kind``, ``t``, ``value`` or ``components`` of the wrong kind (so
        that a bad change is named where it is written, not in the middle of a solve).
    """

    t: float
    kind: str
    value: object
    components: tuple[int, ...] | None = None

    def __post_init__(self):
        if self.kind not in ("scale", "shift"):
            raise ConfigError(f"change.kind: expected 'scale' or 'shift', got {self.kind!r}", key="kind")
        if isinstance(self.t, bool) or not isinstance(self.t, numbers.Real):
            raise ConfigError(f"change.t: expected a number, got {self.t!r}", key="t")
        if not math.isfinite(self.t):  # a change at nan or inf would silently never be applied
            raise ConfigError(f"change.t: expected a finite time, got {self.t!r}", key="t")
        if isinstance(self.value, numbers.Real) and not isinstance(self.value, bool):
            try:
                finite = math.isfinite(float(self.value))
            except OverflowError:  # an int beyond the floats
                finite = False
        else:
            try:  # None, strings, bool and complex values: refused by name here, not deep in a solve
                finite = bool(
                    torch.isfinite(real_tensor(self.value, "change.value", dtype=None, device=None)).all()
                )
            except ConfigError as exc:
                raise ConfigError(str(exc), key="value") from None
        if not finite:
            raise ConfigError(f"change.value: expected finite values, got {self.value!r:.80}", key="value")
        object.__setattr__(self, "components", _components(self.components))


def _components(components) -> tuple[int, ...] | None:
    """``components`` of a :class:`Change` as a tuple of ints ``>= 1`` (or ``None``); a
    :class:`ConfigError` naming ``components`` for anything else."""
    if components is None:
        return None
    items = (components,) if isinstance(components, numbers.Integral) else components
    try:
        if isinstance(items, (str, bytes)):
            raise TypeError
        items = tuple(items)
    except TypeError:
        items = None
    if (
        not items
        or any(isinstance(i, bool) or not isinstance(i, numbers.Integral) for i in items)
        or any(i < 1 for i in items)
    ):
        raise ConfigError(
            "change.components: expected a 1-based index of f_i (an integer >= 1), a non-empty sequence "
            f"of them, or None (all), got {components!r}",
            key="components",
        )
    return tuple(int(i) for i in items)


@dataclass(frozen=True)
class Interval:
    """A time interval with constant ``f`` map: ``f_eff = scale * f + offset`` (``(*b, n)``)."""

    t_start: float
    t_end: float
    scale: Tensor
    offset: Tensor


@dataclass
class ChangeSchedule:
    """A list of :class:`Change`, applied in time order (ties in list order)."""

    changes: Sequence[Change] = field(default_factory=list)

    def __post_init__(self):
        if isinstance(self.changes, Change):
            raise ConfigError(
                "changes: expected a list of Change, got one Change (write ChangeSchedule([change]))",
                key="changes",
            )
        try:
            changes = list(self.changes)
        except TypeError:
            raise ConfigError(
                f"changes: expected a list of Change, got {type(self.changes).__name__}", key="changes"
            ) from None
        for c in changes:
            if not isinstance(c, Change):
                raise ConfigError(
                    f"changes: expected a list of Change, got an entry {type(c).__name__} {c!r:.60}",
                    key="changes",
                )
        self.changes = sorted(changes, key=lambda c: c.t)

    def change_times(self, t_start: float, t_end: float) -> list[float]:
        """Distinct change times strictly inside ``(t_start, t_end)``: the abrupt changes."""
        return sorted({float(c.t) for c in self.changes if t_start < c.t < t_end})

    def _mask(self, c: Change, n: int, dtype, device) -> Tensor:
        """1 at the components ``c`` changes, 0 elsewhere (``(n,)``). Their type and lower bound were
        checked when ``c`` was made; the upper bound needs the plant's order ``n``, known here."""
        mask = torch.zeros(n, dtype=dtype, device=device)
        comps = range(1, n + 1) if c.components is None else c.components
        for i in comps:
            if not 1 <= i <= n:
                raise ConfigError(
                    f"change.components: expected 1-based indices in 1..{n} (the plant has n = {n} "
                    f"functions f_1..f_{n}), got {list(c.components)} at t = {c.t:g}",
                    key="components",
                )
            mask[i - 1] = 1.0
        return mask

    def intervals(
        self, t_start: float, t_end: float, n: int, *, dtype=DEFAULT_DTYPE, device=None
    ) -> list[Interval]:
        """Split ``[t_start, t_end]`` at the change times and give each piece its ``(scale, offset)``.

        Changes after ``t_end`` are not reached (a shortened horizon); the experiment
        config rejects change times outside its horizon.
        """
        dtype = check_float_dtype(dtype)
        scale = torch.ones(n, dtype=dtype, device=device)
        offset = torch.zeros(n, dtype=dtype, device=device)
        pending = list(self.changes)
        apply = lambda c, s, o: self._apply(c, s, o, n, dtype, device)  # noqa: E731

        while pending and pending[0].t <= t_start:
            scale, offset = apply(pending.pop(0), scale, offset)
        out, t0 = [], float(t_start)
        for tc in self.change_times(t_start, t_end) + [float(t_end)]:
            out.append(Interval(t0, tc, scale, offset))
            while pending and pending[0].t <= tc:
                scale, offset = apply(pending.pop(0), scale, offset)
            t0 = tc
        return out

    def affine_at(self, t: float, n: int, *, dtype=DEFAULT_DTYPE, device=None) -> tuple[Tensor, Tensor]:
        """``(scale, offset)`` in force at time ``t`` (changes with ``c.t <= t`` applied)."""
        dtype = check_float_dtype(dtype)
        scale = torch.ones(n, dtype=dtype, device=device)
        offset = torch.zeros(n, dtype=dtype, device=device)
        for c in self.changes:
            if c.t > t:
                break
            scale, offset = self._apply(c, scale, offset, n, dtype, device)
        return scale, offset

    def _apply(self, c: Change, scale: Tensor, offset: Tensor, n: int, dtype, device):
        mask = self._mask(c, n, dtype, device)
        v = as_tensor(c.value, "change.value", dtype=dtype, device=device).unsqueeze(-1)
        if c.kind == "scale":
            factor = 1.0 + mask * (v - 1.0)
            return scale * factor, offset * factor
        return scale, offset + mask * v

    def batch_shape(self) -> torch.Size:
        shapes = [torch.as_tensor(c.value).shape for c in self.changes]
        return torch.broadcast_shapes(*shapes) if shapes else torch.Size()


def paper_scenario(k: int) -> ChangeSchedule:
    """The paper's abrupt-change scenarios 1--3 (Sec. 5, as read in ``docs/paper.md``).

    1. all ``f_i``: x20 at t=5, x2 at t=10, x1/40 at t=20 (cumulative: 20, 40, then 1).
    2. all ``f_i``, additive: offset 0.001 from t=0, 0.05 from t=5, 0.1 from t=10, 0.001 from t=20.
    3. ``f_1`` only: x200 at t=5, x2 at t=10, x1/400 at t=20.
    """
    if k == 1:
        return ChangeSchedule(
            [Change(5.0, "scale", 20.0), Change(10.0, "scale", 2.0), Change(20.0, "scale", 1.0 / 40.0)]
        )
    if k == 2:
        return ChangeSchedule(
            [
                Change(0.0, "shift", 0.001),
                Change(5.0, "shift", 0.049),
                Change(10.0, "shift", 0.05),
                Change(20.0, "shift", -0.099),
            ]
        )
    if k == 3:
        return ChangeSchedule(
            [
                Change(5.0, "scale", 200.0, (1,)),
                Change(10.0, "scale", 2.0, (1,)),
                Change(20.0, "scale", 1.0 / 400.0, (1,)),
            ]
        )
    raise ConfigError(f"scenario: expected 1, 2 or 3, got {k!r}", key="scenario")


def regime_cycle(
    levels: Sequence[float | Sequence[float]],
    period: float,
    t_end: float,
    *,
    kind: str = "scale",
    components: tuple[int, ...] | None = None,
    start: float | None = None,
) -> ChangeSchedule:
    """A schedule that cycles through plant regimes, switching every ``period`` seconds.

    The regime ``i`` is ``f_eff = levels[i] f`` (``kind="scale"``) or ``f_eff = f + levels[i]``
    (``kind="shift"``) on ``components``; the regimes follow one another in the order of
    ``levels`` and start over (``levels = [1, 20]``: ``f``, ``20 f``, ``f``, ``20 f``, ...). A level
    may also be a sequence, one value per ``f_i`` from ``f_1`` (``[[20, 1], [1, 20]]``: ``f_1`` and
    ``f_2`` scaled in turn; ``components`` must then be ``None``), so that regimes can conflict.
    Changes are cumulative (module docstring), so each switch is the ratio (or the difference) of
    two levels; a first level other than 1 (or 0) is a change at ``t = 0``, folded into the initial
    map. The first switch is at ``start`` (default ``period``: a longer first stay lets the start-up
    transient settle before the first switch), then every ``period``. The change after window
    ``j`` of the run (0-based) enters regime ``(j + 1) % len(levels)`` (:func:`regime_visits`).

    Raises
    ------
    ConfigError
        For fewer than two levels, a zero scale level, levels of different lengths, vector levels
        with ``components``, or a period, start or horizon that is not positive.
    """
    if len(levels) < 2:
        raise ConfigError(f"levels: expected at least two regimes, got {list(levels)}", key="levels")
    vector = [isinstance(v, Sequence) for v in levels]
    if any(vector) and not all(vector):
        raise ConfigError(
            f"levels: expected all numbers or all sequences (one value per f_i), got {list(levels)}",
            key="levels",
        )
    rows = [[float(x) for x in v] if isinstance(v, Sequence) else [float(v)] for v in levels]
    if len({len(r) for r in rows}) > 1 or min(len(r) for r in rows) == 0:
        raise ConfigError(
            f"levels: expected sequences of one non-zero length, got {list(levels)}", key="levels"
        )
    if any(vector) and components is not None:
        raise ConfigError(
            "components: a level per f_i names its components itself (the i-th value is f_i's); got "
            f"components {list(components)}",
            key="components",
        )
    if kind not in ("scale", "shift"):
        raise ConfigError(f"kind: expected 'scale' or 'shift', got {kind!r}", key="kind")
    if kind == "scale" and any(v == 0 for r in rows for v in r):
        raise ConfigError(
            f"levels: a scale level must not be 0 (f would vanish for good), got {list(levels)}", key="levels"
        )
    start = period if start is None else start
    if not (period > 0 and t_end > 0 and start > 0):
        raise ConfigError(
            f"period, start, t_end: expected values > 0, got {period!r}, {start!r}, {t_end!r}", key="period"
        )
    neutral = 1.0 if kind == "scale" else 0.0
    comps = [(i + 1,) for i in range(len(rows[0]))] if any(vector) else [components]

    def switch(t: float, new: list[float], old: list[float]) -> list[Change]:
        # every component at every switch (a factor 1 where it stays): one change window per switch
        return [Change(t, kind, b / a if kind == "scale" else b - a, c) for a, b, c in zip(old, new, comps)]

    out = [c for c in switch(0.0, rows[0], [neutral] * len(rows[0])) if c.value != neutral]
    k, t = 1, float(start)
    while t < t_end - 1e-12:
        out += switch(round(t, 12), rows[k % len(rows)], rows[(k - 1) % len(rows)])
        k, t = k + 1, float(start) + k * float(period)
    return ChangeSchedule(out)


def regime_visits(n_changes: int, n_regimes: int) -> list[tuple[int, int]]:
    """For each change of a :func:`regime_cycle` schedule, ``(regime, visit)``: the regime it enters
    (0-based, the order of ``levels``) and how many times that regime has been entered before
    (the first stay, from ``t = 0``, in regime 0 counts as visit 0; so the first change into regime 0
    is its visit 1)."""
    visits = [0] * n_regimes
    visits[0] = 1  # the run starts in regime 0
    out = []
    for j in range(n_changes):
        r = (j + 1) % n_regimes
        out.append((r, visits[r]))
        visits[r] += 1
    return out

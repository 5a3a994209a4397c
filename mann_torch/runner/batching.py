"""Stack many closed loops of the same structure into one batched closed loop.

Loops share a structure when they differ only in tensor values: design constants,
initial weights (seeds), plant and reference parameters, change magnitudes. Buffers
that differ are stacked along a new leading batch dimension; equal ones are shared.
"""

from __future__ import annotations

import copy

import torch

from ..changes import Change, ChangeSchedule
from ..closed_loop import ClosedLoop
from ..errors import ConfigError

__all__ = ["stack_loops", "pilot_costs", "cost_groups", "chunk_solves"]


def _stack_changes(schedules: list[ChangeSchedule], dtype: torch.dtype) -> ChangeSchedule:
    first = schedules[0].changes
    for s in schedules[1:]:
        if [(c.t, c.kind, c.components) for c in s.changes] != [(c.t, c.kind, c.components) for c in first]:
            raise ConfigError(
                "changes: loops with different change times, kinds or components cannot share a batch",
                key="changes",
            )
    out = []
    for j, c in enumerate(first):
        values = [torch.as_tensor(s.changes[j].value, dtype=dtype) for s in schedules]
        same = all(torch.equal(v, values[0]) for v in values)
        out.append(Change(c.t, c.kind, values[0] if same else torch.stack(values), c.components))
    return ChangeSchedule(out)


def stack_loops(loops: list[ClosedLoop], x0s: list[torch.Tensor]) -> tuple[ClosedLoop, torch.Tensor]:
    """One :class:`ClosedLoop` with batch shape ``(B,)`` whose element b equals ``loops[b]``.

    Parameters
    ----------
    loops: B unbatched loops of identical structure (same modules, shapes and change times).
    x0s: B initial states ``(n,)``.

    Returns
    -------
    The batched loop and ``x0`` ``(B, n)``.

    Raises
    ------
    ConfigError
        If the loops differ in structure.
    """
    if not loops:
        raise ConfigError("loops: expected at least one closed loop", key="loops")
    base = loops[0]
    for lp in loops:
        if lp.batch_shape() != torch.Size():
            raise ConfigError("loops: expected unbatched closed loops", key="loops")
    buffers = [dict(lp.named_buffers()) for lp in loops]
    names = list(buffers[0])
    for b in buffers[1:]:
        if list(b) != names or any(b[k].shape != buffers[0][k].shape for k in names):
            raise ConfigError("loops: closed loops of different structure cannot share a batch", key="loops")
    batched = copy.deepcopy(base)
    for name in names:
        vals = [b[name] for b in buffers]
        if all(torch.equal(v, vals[0]) for v in vals[1:]):
            continue
        module_path, _, leaf = name.rpartition(".")
        module = batched.get_submodule(module_path) if module_path else batched
        setattr(module, leaf, torch.stack(vals))
    dtype = base.controller.K.dtype  # the loops' own dtype
    batched.changes = _stack_changes([lp.changes for lp in loops], dtype)
    return batched, torch.stack([torch.as_tensor(x, dtype=dtype) for x in x0s])


# ---------------------------------------------------------------- groups of similar cost
def pilot_costs(
    loop: ClosedLoop, x0: torch.Tensor, pilot_s: float, *, rtol: float = 1e-8, atol: float = 1e-10
) -> torch.Tensor:
    """A cheap estimate of each plant's cost: its right-hand-side evaluations over the first
    ``pilot_s`` seconds, solved with a step per plant (its own steps, whatever its batch mates).

    ``loop`` is a batched loop (:func:`stack_loops`) and ``x0`` its ``(B, n)`` initial states; the
    pilot runs the fast solver on the stacked right-hand side of the first interval between changes
    (up to ``pilot_s``). Returns ``(B,)`` evaluation counts.

    The early transient is costly and ranks points only roughly by their cost over a whole run (the
    later transients after the changes weigh differently): a pilot good enough to order points is
    a noticeable part of the run, so it pays only for big mixed batches.
    """
    from ..solve.dopri5 import dopri5
    from ..solve.stacked import StackedField

    y0 = loop.initial_state(x0)
    iv = loop.changes.intervals(0.0, float(pilot_s), loop.n, dtype=y0.dtype, device=y0.device)[0]
    field = StackedField(loop, iv.scale, iv.offset, y0.shape[:-1])
    t = torch.tensor([iv.t_start, min(iv.t_end, float(pilot_s))], dtype=y0.dtype, device=y0.device)
    sol = dopri5(field, y0, t, rtol=rtol, atol=atol, step_control="per_plant")
    return sol.plant_own_evaluations.reshape(-1)


def cost_groups(
    costs,
    max_batch: int,
    *,
    fixed: float = 150.0,
    min_saving: float = 0.1,
) -> list[list[int]]:
    """Split points into batches of similar cost where that saves time, else chunks in their order.

    A batch solved with one step (the fast solver's shared step, or its per-plant step with the
    plants that wait carried) costs about its most expensive member's evaluations times the cost of
    an evaluation of the batch, which is ``fixed + n`` plant-evaluations for ``n`` plants (``fixed``:
    the cost of an evaluation that does not grow with the batch -- dispatch -- in plant-evaluations).
    The points sorted by ``costs`` are cut into consecutive batches of at most ``max_batch`` that
    minimise the sum of those costs (dynamic programming over the cut points); the cut is used when
    it saves at least ``min_saving`` of the cost of the plain chunks of ``max_batch`` in the given
    order, else the plain chunks are returned.

    Parameters
    ----------
    costs: ``(P,)`` estimated evaluations per point (e.g. :func:`pilot_costs`).
    max_batch: the largest batch.

    Returns
    -------
    The batches as lists of point indices (sorted by cost within and across batches when cut).
    """
    import numpy as np

    c = np.asarray(costs, dtype=float).reshape(-1)
    P = len(c)
    if P == 0:
        return []
    if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
        raise ConfigError(f"max_batch: expected an integer >= 1, got {max_batch!r}", key="max_batch")

    def cost(group_costs) -> float:
        return float(np.max(group_costs)) * (fixed + len(group_costs))

    plain = [list(range(lo, min(lo + max_batch, P))) for lo in range(0, P, max_batch)]
    plain_cost = sum(cost(c[g]) for g in plain)
    order = np.argsort(c, kind="stable")
    s = c[order]
    # best[i]: the least cost of the first i sorted points; the last batch of a cut ends at a point
    # whose cost is its maximum (sorted), so a batch (j, i] costs s[i - 1] (fixed + i - j)
    best = np.full(P + 1, np.inf)
    best[0] = 0.0
    cut = np.zeros(P + 1, dtype=int)
    for i in range(1, P + 1):
        j = np.arange(max(0, i - max_batch), i)
        total = best[j] + s[i - 1] * (fixed + i - j)
        k = int(np.argmin(total))
        best[i], cut[i] = total[k], j[k]
    if best[P] > (1.0 - min_saving) * plain_cost:
        return plain
    groups, i = [], P
    while i > 0:
        groups.append([int(v) for v in order[cut[i] : i]])
        i = cut[i]
    return groups[::-1]


def chunk_solves(members: list, unique: list, where: list[int], max_batch: int, costs=None) -> list[tuple]:
    """A sweep's batched solves of one structure: ``(members, distinct solves, for each member the
    index of its solve)`` per batch.

    ``unique`` are the distinct solves and ``where[i]`` the index of member ``i``'s solve among them.
    Without ``costs``: consecutive chunks of at most ``max_batch`` solves; with ``costs`` (one per
    distinct solve): :func:`cost_groups`' batches of similar cost where they save time. A batch's
    members are the members whose solve is in it, in their original order.
    """
    batches = (
        [list(range(lo, min(lo + max_batch, len(unique)))) for lo in range(0, len(unique), max_batch)]
        if costs is None
        else cost_groups(costs, max_batch)
    )
    out = []
    for idx in batches:
        pos = {u: k for k, u in enumerate(idx)}
        mine = [(m, pos[w]) for m, w in zip(members, where) if w in pos]
        out.append(([m for m, _ in mine], [unique[u] for u in idx], [k for _, k in mine]))
    return out

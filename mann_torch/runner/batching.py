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

__all__ = ["stack_loops"]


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

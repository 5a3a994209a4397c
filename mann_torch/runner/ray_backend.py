r"""Sweeps on a Ray cluster: each group of a sweep is one Ray task (``mann-torch sweep --backend ray``).

Ray is an optional extra (``pip install -e '.[ray]'``); nothing here imports it before a
:class:`RayBackend` is made.

What a task carries (:func:`~mann_torch.runner.sweep.group_task`) is the group's distinct closed loops
stacked into one batched loop, as the in-process sweep stacks them (one module whose buffers
carry the batch: a few kB per plant, far cheaper to send than B loops and cheaper than building
them again), the group's config and the swept values of its points. The worker solves the batch
and returns each member's metrics (:func:`~mann_torch.runner.sweep.solve_and_measure`), so what
travels back is small and the metrics come from the same code as in the in-process sweep. Should
the batched solve fail, the worker builds the distinct loops from the base config (put in the
object store once per sweep) and solves them one by one, as the in-process sweep does.

Resources and faults:

* a task asks for ``cpus_per_task`` CPUs (and one GPU where the config's ``device`` is ``cuda``)
  and sets torch's thread count to the CPUs Ray assigned it;
* a worker process that dies in a task (killed, out of memory, node lost) is a system failure:
  Ray runs the task again, at most ``max_retries`` times. The task is a pure function of its
  input, so a rerun gives the same results and the driver counts each group once, when its
  result arrives;
* a point that fails for a reason of its own (divergence, the evaluation budget) is no exception
  of the task: it comes back as a failed row with its reason, as in the in-process sweep, and is
  never retried (``retry_exceptions=False``: an exception of the task code, a defect or a plant
  module that the worker cannot import, is not retried either);
* a group whose retries are spent is reported failed (``stage: backend``) and not written to
  ``groups/``, so ``mann-torch sweep --resume RUN_DIR`` solves it again.

Factory modules and weights files are read by the workers from the paths the driver saw (the
sweep file's folder and the working directory): on a cluster of several machines, those must be
on a shared file system at the same paths.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import sys
from collections.abc import Iterator

from ..errors import ConfigError

__all__ = ["INSTALL", "RayBackend", "import_ray", "solve_sweep_group"]

#: The command that installs the extra.
INSTALL = "pip install -e '.[ray]'"

#: How long the driver waits for a result before it looks at signals again (seconds).
POLL_S = 0.5


def import_ray():
    """The ``ray`` module.

    Raises
    ------
    ConfigError
        Naming ``--backend`` with the install command when Ray is not installed.
    """
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(
            f"--backend: ray is not installed ({exc}); install the extra with {INSTALL}", key="--backend"
        ) from None
    return ray


def solve_sweep_group(task: dict, base: dict) -> tuple[list[dict], str, float]:
    """The Ray task of one group: :func:`~mann_torch.runner.sweep.solve_group_task` run in the
    driver's working directory, with torch's threads set to the CPUs Ray assigned."""
    import ray
    import torch

    from .sweep import solve_group_task

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)
    torch.set_num_threads(max(1, int(cpus)))
    here = os.getcwd()
    with contextlib.ExitStack() as stack:
        if os.path.isdir(task["cwd"]):  # the folder a factory module may come from (as in the driver)
            os.chdir(task["cwd"])
            stack.callback(os.chdir, here)
        return solve_group_task(task, base)


class RayBackend:
    """Solve a sweep's groups as Ray tasks and yield their results as they arrive.

    Parameters
    ----------
    address: a running cluster's address (``ray start --head`` prints it; ``"auto"`` finds one on
        this machine), or ``None`` to start a Ray instance for this sweep alone. Where the caller
        has called ``ray.init`` already, that session is used (and left open).
    cpus_per_task: CPUs each task asks for (also torch's thread count in the task).
    max_retries: how often a task whose worker died is run again.

    Raises
    ------
    ConfigError
        Naming ``--backend`` when Ray is not installed, ``--cpus-per-task`` or ``--max-retries``
        when out of range.
    """

    name = "ray"

    def __init__(self, *, address: str | None = None, cpus_per_task: float = 1, max_retries: int = 3):
        self.ray = import_ray()
        if not cpus_per_task > 0:
            raise ConfigError(
                f"--cpus-per-task: expected a number > 0, got {cpus_per_task!r}", key="--cpus-per-task"
            )
        if max_retries < 0:
            raise ConfigError(f"--max-retries: expected 0 or more, got {max_retries!r}", key="--max-retries")
        self.address, self.cpus_per_task, self.max_retries = address, cpus_per_task, max_retries
        self.pending: dict = {}
        self.connected_here = False

    def _connect(self) -> None:
        ray = self.ray
        if ray.is_initialized():  # the caller's Ray session: used as it is, and left open
            return
        import logging

        try:
            ray.init(
                address=self.address,
                include_dashboard=False,
                logging_level=logging.WARNING,
                log_to_driver=False,
            )
        except ConnectionError as exc:
            raise ConfigError(
                f"--address: could not connect to a Ray cluster at {self.address!r} ({exc})", key="--address"
            ) from None
        self.connected_here = True

    def solve(self, todo: list[int], groups, sw, bands, context) -> Iterator[tuple[int, dict]]:
        """Submit the groups of ``todo`` (at most two per CPU of the cluster in flight, the next
        as one finishes) and yield ``(group index, result)`` as each arrives (see
        :meth:`~mann_torch.runner.sweep.LocalBackend.solve`)."""
        from .sweep import group_task, set_base, sweep_source

        if not todo:
            return
        ray = self.ray
        self._connect()
        source = sweep_source(sw)
        if source is None:
            raise ConfigError(
                "--backend: a sweep on Ray needs its source (load it with load_sweep)", key="--backend"
            )
        base_ref = ray.put(set_base(sw, source["base"]))
        _pickle_factories_by_value(groups[gi][0][0][0].cfg for gi in todo)
        remote = ray.remote(solve_sweep_group)
        queue = collections.deque(todo)

        def submit() -> None:
            gi = queue.popleft()
            members, unique, where = groups[gi]
            device = str(getattr(members[0][0].cfg, "device", "cpu"))
            opts = dict(
                num_cpus=self.cpus_per_task,
                num_gpus=1 if device.startswith("cuda") else 0,
                max_retries=self.max_retries,
                retry_exceptions=False,
            )
            task = group_task(sw, members, unique, where, bands, context)
            self.pending[remote.options(**opts).remote(task, base_ref)] = gi

        # keep every CPU of the cluster busy, with one task queued behind each, but no more: the
        # stacked loops of a large sweep are made as the tasks go out, not all at once
        cpus = ray.cluster_resources().get("CPU", 1.0)
        window = max(2, 2 * math.ceil(cpus / self.cpus_per_task))
        while queue and len(self.pending) < window:
            submit()
        while self.pending:
            ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=POLL_S)
            for ref in ready:
                gi = self.pending.pop(ref)
                try:
                    metrics, mode, seconds = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    cause = exc.cause if exc.cause is not None else exc
                    yield gi, {"mode": "not solved", "seconds": 0.0, "error": _short(cause)}
                except ray.exceptions.RayError as exc:  # the worker died more than max_retries times
                    yield (
                        gi,
                        {
                            "mode": "not solved",
                            "seconds": 0.0,
                            "error": f"{type(exc).__name__} after {self.max_retries} retries: {_short(exc)}",
                        },
                    )
                else:
                    yield gi, {"metrics": metrics, "mode": mode, "seconds": seconds}
                if queue:
                    submit()

    def close(self) -> None:
        """Cancel what is still running (after Ctrl-C) and disconnect, if this backend connected."""
        ray = self.ray
        for ref in list(self.pending):
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        self.pending.clear()
        if self.connected_here and ray.is_initialized():
            ray.shutdown()
            self.connected_here = False


def _pickle_factories_by_value(cfgs) -> None:
    """Send the code of the plant factories' own modules (from the config's folder or the working
    directory) with the tasks, so that workers need not import them; this package's are imported."""
    from ray import cloudpickle

    for cfg in cfgs:
        factory = cfg.plant.factory
        if factory is None:
            continue
        module = factory.split(":", 1)[0]
        if module.split(".")[0] != "mann_torch" and module in sys.modules:
            with contextlib.suppress(ValueError):  # registered already
                cloudpickle.register_pickle_by_value(sys.modules[module])


def _short(exc: BaseException, limit: int = 300) -> str:
    s = " ".join(f"{type(exc).__name__}: {exc}".split())
    return s if len(s) <= limit else s[: limit - 3] + "..."

r"""Sweeps on a Ray cluster: each group of a sweep is one Ray task (``mann-torch sweep --backend ray``).

Ray is an optional extra (``pip install -e '.[ray]'``); nothing here imports it before a
:class:`RayBackend` is made.

What a task carries (:meth:`~mann_torch.runner.plan.Plan.task`) is the group's config, the swept
values of its distinct points, each member's solve and band: no loop. The worker resolves the
points from the base config (put in the object store once per sweep) and their values, builds
their loops and stacks them, as the in-process sweep does where it solves a group
(:func:`~mann_torch.runner.sweep.solve_group_task`), solves the batch (one by one should the
batched solve fail) and returns each member's metrics
(:func:`~mann_torch.runner.sweep.solve_and_measure`), so what travels either way is small and
the metrics come from the same code as in the in-process sweep.

Compiled sweeps (``solver: {solver: fast, compile: true}``): the first group goes out alone and its
worker sends back its node's compiled code (:func:`~mann_torch.solve.dopri5.compile_cache`, the
inductor cache as bytes, put in the object store once); every later task loads it
(:func:`~mann_torch.solve.dopri5.load_compile_cache`) before its first solve, so workers on fresh
nodes load the compiled graphs instead of each compiling them cold. The rest of the cluster waits
for that first group.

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
import socket
import sys
import time
from collections.abc import Iterator

from ..errors import ConfigError

__all__ = ["INSTALL", "CONNECT_TIMEOUT_S", "RayBackend", "check_address", "import_ray", "solve_sweep_group"]

#: The command that installs the extra.
INSTALL = "pip install -e '.[ray]'"

#: How long the driver waits for a result before it looks at signals again (seconds).
POLL_S = 0.5
#: How often the driver probes the cluster's control store (GCS) while tasks are out (seconds).
WATCH_S = 2.0
#: How long the control store may not answer before the sweep stops as interrupted (seconds):
#: well before Ray's own driver gives up (60 s, then it ends the process with no word of ours).
LOST_S = 15.0
#: Seconds the connection check waits for the cluster's address to answer, and (rounded up) the
#: seconds Ray itself may then take to reach the cluster's control store before giving up.
CONNECT_TIMEOUT_S = 5.0
#: Seconds Ray may take to connect to a cluster whose address answered (its own wait is a minute
#: or more, and endless where a port answers that is no Ray cluster's).
RAY_CONNECT_S = 30.0
#: Ray's client port, where ``ray://HOST`` gives none.
CLIENT_PORT = 10001

_FORMS = "HOST:PORT (as `ray start --head` prints it), ray://HOST[:PORT] or auto"


def _host_port(address: str, text: str, default_port: int | None) -> tuple[str, int]:
    """``(host, port)`` of ``address`` (``text``: the address as the user gave it, for messages)."""
    host, sep, port = address.rpartition(":")
    if not sep:
        host, port = address, ""
    if host.startswith("[") and host.endswith("]"):  # [IPv6]:port
        host = host[1:-1]
    if not port and default_port is not None:
        port = str(default_port)
    if not host or any(c.isspace() for c in host) or "/" in host or not port.isdigit():
        raise ConfigError(f"--address: expected {_FORMS}, got {text!r}", key="--address")
    if not 0 < int(port) < 65536:
        raise ConfigError(f"--address: expected a port in 1..65535, got {port} in {text!r}", key="--address")
    return host, int(port)


def check_address(address: str | None, *, timeout: float = CONNECT_TIMEOUT_S) -> str | None:
    """Check that a Ray cluster's address answers, before anything is started or written.

    ``None`` (start a Ray instance for the sweep) is taken from ``RAY_ADDRESS`` when that is set,
    as Ray does; ``auto`` is the cluster that ``ray start`` last started on this machine. The
    address must be ``HOST:PORT`` or ``ray://HOST[:PORT]``; its host must resolve and its port
    accept a TCP connection within ``timeout`` seconds.

    Returns
    -------
    The address Ray is to be given (``None``: start a local instance).

    Raises
    ------
    ConfigError
        Naming ``--address``, with one line saying what was tried and what answered (nothing
        listening, no answer in time, a host that does not resolve, no running cluster for
        ``auto``, a malformed address).
    """
    import socket

    text = address
    if address is None:
        address = os.environ.get("RAY_ADDRESS") or None
        if address is None:
            return None
        text = f"{address} (from RAY_ADDRESS)"
    address = address.strip()
    if address == "local":
        return address
    if address == "auto":
        try:
            from ray._private.services import canonicalize_bootstrap_address_or_die

            address = canonicalize_bootstrap_address_or_die("auto")
        except Exception as exc:  # ConnectionError, or a Ray whose private helper moved
            raise ConfigError(
                f"--address: 'auto' found no Ray cluster running on this machine ({_short(exc, 160)}); "
                "start one with `ray start --head`, or give its HOST:PORT",
                key="--address",
            ) from None
        text = f"auto ({address})"
    scheme, sep, rest = address.partition("://")
    if sep and scheme != "ray":
        raise ConfigError(f"--address: expected {_FORMS}, got {text!r}", key="--address")
    host, port = _host_port(rest if sep else address, text, CLIENT_PORT if sep else None)
    try:
        socket.create_connection((host, port), timeout=timeout).close()  # the probe: a connection at all
    except socket.gaierror as exc:
        raise ConfigError(
            f"--address: could not resolve the host {host!r} of {text!r} ({exc.strerror or exc})",
            key="--address",
        ) from None
    except ConnectionRefusedError:
        raise ConfigError(
            f"--address: nothing listens at {host}:{port} ({text!r}: connection refused); is the cluster "
            "started (`ray start --head`) and is this its address?",
            key="--address",
        ) from None
    except TimeoutError:
        raise ConfigError(
            f"--address: no answer from {host}:{port} ({text!r}) within {timeout:g} s (an unroutable host, "
            "a firewall, or a cluster that is down)",
            key="--address",
        ) from None
    except OSError as exc:
        raise ConfigError(
            f"--address: could not reach {host}:{port} ({text!r}: {exc.strerror or exc})", key="--address"
        ) from None
    return address


#: The HTTP/2 client preface and an empty SETTINGS frame: what a gRPC client (Ray's driver, talking
#: to a cluster's control store or client server) sends first; a gRPC server answers with a
#: SETTINGS frame of its own (frame type 4 in the fourth byte).
_HTTP2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
#: Seconds :func:`grpc_answer` waits for the first bytes of an answer.
PROBE_S = 2.0


def grpc_answer(host: str, port: int, *, timeout: float = PROBE_S) -> str | None:
    """What the peer at ``host:port`` answers to a gRPC (HTTP/2) greeting: ``None`` when it answers
    as a gRPC server does (a SETTINGS frame), else a few words for a message: no answer within
    ``timeout`` s, the connection closed, or the first bytes it sent.

    Ray's clusters speak gRPC on the addresses ``--address`` takes (the control store, GCS, at
    ``HOST:PORT``; the client server at ``ray://``), so a peer that does not is not a Ray cluster,
    whatever Ray's own error says (without a token, Ray reports an authentication problem for any
    peer)."""
    import socket

    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.settimeout(timeout)
            sock.sendall(_HTTP2_HELLO)
            first = sock.recv(64)
    except TimeoutError:
        return f"it sent nothing back within {timeout:g} s"
    except OSError as exc:
        return f"the connection failed ({exc.strerror or exc})"
    if not first:
        return "it closed the connection without a word"
    if len(first) >= 4 and first[3] == 4:
        return None
    return f"it sent {first[:24]!r}"


def _grpc_heard(address: str) -> str | None:
    """:func:`grpc_answer` of a checked ``HOST:PORT`` or ``ray://HOST[:PORT]``."""
    host, port = _host_port(address.partition("://")[2] or address, address, CLIENT_PORT)
    return grpc_answer(host, port)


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


def solve_sweep_group(
    task: dict, base: dict, compiled_code: bytes | None = None, send_compiled: bool = False
) -> tuple[list[dict], str, float, bytes | None]:
    """The Ray task of one group: :func:`~mann_torch.runner.sweep.solve_group_task` run in the
    driver's working directory, with torch's threads set to the CPUs Ray assigned.

    ``compiled_code``: another node's compiled code, loaded into this node's inductor cache first;
    ``send_compiled``: return this node's compiled code after the solve (else ``None``)."""
    import ray
    import torch

    from ..solve.dopri5 import compile_cache, load_compile_cache
    from .plan import resolve_point
    from .sweep import solve_group_task

    _mark_attempt(task)
    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)
    torch.set_num_threads(max(1, int(cpus)))
    load_compile_cache(compiled_code)
    here = os.getcwd()
    with contextlib.ExitStack() as stack:
        if os.path.isdir(task["cwd"]):  # the folder a factory module may come from (as in the driver)
            os.chdir(task["cwd"])
            stack.callback(os.chdir, here)
        metrics, mode, seconds = solve_group_task(
            task, lambda _, values: resolve_point(base, values, task["controllers"])
        )
    return metrics, mode, seconds, compile_cache() if send_compiled else None


def _attempts_dir(task_or_context: dict) -> str | None:
    run_dir = task_or_context.get("run_dir")
    return os.path.join(run_dir, ".attempts") if run_dir else None


def _mark_attempt(task: dict) -> None:
    """Leave a marker file for this run of the task in the run directory's ``.attempts`` folder
    (where the worker can reach it: a shared file system), from which the driver counts how often
    Ray ran each group (:meth:`RayBackend.solve`); nothing when the folder cannot be written."""
    folder = _attempts_dir(task)
    if folder is None or "group" not in task:
        return
    with contextlib.suppress(OSError):
        os.makedirs(folder, exist_ok=True)
        name = f"{task['group']}-{socket.gethostname()}-{os.getpid()}-{time.time_ns()}"
        os.close(os.open(os.path.join(folder, name), os.O_CREAT | os.O_EXCL | os.O_WRONLY))


def _count_attempts(folder: str | None, group: int) -> int:
    """The markers of group ``group`` (removed as they are counted): how often a worker started it."""
    if folder is None:
        return 0
    try:
        names = [n for n in os.listdir(folder) if n.split("-", 1)[0] == str(group)]
    except OSError:
        return 0
    for n in names:
        with contextlib.suppress(OSError):
            os.remove(os.path.join(folder, n))
    return len(names)


def _answers(host: str, port: str) -> bool:
    """Whether a TCP connection to ``host:port`` opens within a second."""
    try:
        socket.create_connection((host, int(port)), timeout=1.0).close()
    except (OSError, ValueError):
        return False
    return True


class _Watch:
    """The cluster's control store probed every :data:`WATCH_S` while tasks are out; raises
    :class:`~mann_torch.runner.rundir.Interrupted` once it has not answered for :data:`LOST_S`."""

    def __init__(self, address: str | None):
        self.address, self.next, self.lost_since = address, time.monotonic() + WATCH_S, None

    def heard(self) -> None:
        """A result arrived: the cluster answers."""
        self.lost_since = None

    def check(self) -> None:
        if self.address is None or time.monotonic() < self.next:
            return
        self.next = time.monotonic() + WATCH_S
        host, _, port = self.address.rpartition(":")
        host = host.strip("[]")  # an IPv6 address: [::1]:6379
        if _answers(host, port):
            self.lost_since = None
            return
        now = time.monotonic()
        self.lost_since = self.lost_since if self.lost_since is not None else now
        if now - self.lost_since >= LOST_S:
            from .rundir import Interrupted

            raise Interrupted(
                reason=f"the Ray cluster at {self.address} stopped answering for {LOST_S:g} s "
                "(its head node lost?)"
            )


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
        when out of range, ``--address`` when the address does not answer (:func:`check_address`).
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
        self.target = check_address(address)  # fails fast, before the sweep is even resolved
        self.pending: dict = {}
        self.connected_here = False
        self.gcs_address: str | None = None
        self.lost = False

    def open(self) -> None:
        """Connect to the cluster (or start a Ray instance), before the sweep writes anything.

        The address was checked when the backend was made (:func:`check_address`: a few
        seconds at most); Ray's own wait for the cluster is bounded by ``RAY_CONNECT_S``, and
        SIGINT and SIGTERM while connecting are the command's interrupts, handled at once. A Ray
        instance of this machine (no ``--address``) is started from the calling thread (its
        processes die with the thread that started them), within Ray's own time limits. Idempotent.

        Raises
        ------
        ConfigError
            Naming ``--address``: what was tried and what answered.
        """
        import logging
        import signal
        import threading

        ray = self.ray
        if self.connected_here or ray.is_initialized():  # the caller's Ray session: used, left open
            self.gcs_address = self.gcs_address or _gcs_address(ray)
            return
        address = self.target
        # Ray connects to a cluster in a thread of its own: this one waits in short steps, so SIGINT
        # and SIGTERM are handled at once by the command's handlers (Ray installs none outside the
        # main thread), and a connection that takes too long is given up on (Ray's wait can be endless)
        result: dict = {}

        def connect() -> None:
            try:
                ray.init(
                    address=address,
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                    log_to_driver=False,
                )
            except BaseException as exc:
                result["error"] = exc

        worker_log = logging.getLogger("ray._private.worker")
        worker_log.addFilter(_no_sigterm_note)  # ours handles SIGTERM: Ray's note that it does not is noise
        main = threading.current_thread() is threading.main_thread()
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
        if address in (None, "local"):
            # a Ray instance started here: started from this thread, since Ray ties its processes to
            # the thread that starts them (a parent-death signal): they would die with a connect thread
            with _RayStderr() as ray_said:
                connect()
        else:
            ray_said = self._connect_in_thread(connect, address, main)
        if "error" not in result:  # connected: what Ray said on the way is the user's to read
            ray_said.replay()
        # Ray's core worker installs its own SIGTERM handler as it connects (a stack dump and an abort):
        # the command's handlers come back, so that SIGTERM stays an interrupt that can be resumed
        for sig, handler in handlers.items():
            if callable(handler) or handler in (signal.SIG_DFL, signal.SIG_IGN):
                signal.signal(sig, handler)
        exc = result.get("error")
        if isinstance(exc, (ConnectionError, ValueError, RuntimeError)) and address not in (None, "local"):
            heard = _grpc_heard(address)
            if heard is not None:  # whatever Ray's error says, the peer speaks no gRPC: no Ray cluster
                raise ConfigError(
                    f"--address: {address!r} answers, but it is no Ray cluster: Ray could not connect (it "
                    f"reported {type(exc).__name__}), and to a gRPC greeting (what Ray's control store "
                    f"speaks) {heard}; is this the address `ray start --head` printed?",
                    key="--address",
                )
        if isinstance(exc, (ConnectionError, ValueError, RuntimeError)):
            if type(exc).__name__ == "AuthenticationError":
                why = (
                    "Ray refused to connect for want of an authentication token: this driver has none for "
                    "a cluster with token authentication (RAY_AUTH_TOKEN_PATH, ~/.ray/auth_token), or the "
                    "cluster runs without (RAY_AUTH_MODE=disabled)"
                )
            else:
                why = "Ray could not connect to it (not a Ray cluster, or one still starting?)"
            where = f"{address!r} answers, but" if address is not None else "a Ray instance started here:"
            raise ConfigError(f"--address: {where} {why} ({_short(exc, 200)})", key="--address")
        if exc is not None:
            raise exc
        self.connected_here = True
        self.gcs_address = _gcs_address(ray)

    def _check_a_node_fits(self) -> None:
        """A task that no node can hold would wait for ever: refused on a local instance (its CPUs
        are all there is), a one-line warning on a cluster (an autoscaler may add a bigger node)."""
        nodes = self.ray.nodes()
        largest = max(
            (nd.get("Resources", {}).get("CPU", 0.0) for nd in nodes if nd.get("Alive")), default=0.0
        )
        if largest >= self.cpus_per_task:
            return
        what = (
            f"--cpus-per-task: expected at most {largest:g} (the most CPUs of a node of the Ray "
            f"{'instance' if self.address is None else 'cluster'}), got {self.cpus_per_task:g}: no task "
            "could start"
        )
        if self.address is None:
            raise ConfigError(what, key="--cpus-per-task")
        print(f"mann-torch sweep: warning: {what} until a node that big joins", file=sys.stderr, flush=True)

    @staticmethod
    def _connect_in_thread(connect, address: str, main: bool):
        """Run ``connect`` in a thread of its own and wait in short steps, so that SIGINT and SIGTERM
        are handled at once and a connection that takes longer than ``RAY_CONNECT_S`` is given up
        on; returns Ray's held stderr (:class:`_RayStderr`)."""
        import signal
        import threading

        thread = threading.Thread(target=connect, name="mann-torch-ray-connect", daemon=True)
        deadline = time.monotonic() + RAY_CONNECT_S
        with _RayStderr(thread) as ray_said:  # Ray's core logs each failed try ("Failed to connect to GCS")
            # a signal that lands while the thread starts is taken once it runs (is_alive), so that
            # the held stderr knows Ray is still trying; the thread inherits the mask: ours take them
            blocked = {signal.SIGINT, signal.SIGTERM}
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, blocked) if main else None
            try:
                thread.start()
            finally:
                if mask is not None:
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            while thread.is_alive():
                thread.join(POLL_S)
                if thread.is_alive() and time.monotonic() > deadline:
                    heard = _grpc_heard(address)
                    raise ConfigError(
                        f"--address: {address!r} answers, but Ray did not connect to it within "
                        f"{RAY_CONNECT_S:g} s"
                        + (
                            " (not a Ray cluster's address, or a cluster that does not answer Ray)"
                            if heard is None
                            else f"; it is no Ray cluster: to a gRPC greeting (what Ray's control store "
                            f"speaks) {heard}"
                        ),
                        key="--address",
                    )
        return ray_said

    def solve(self, plan, todo: list[int]) -> Iterator[tuple[int, dict]]:
        """Submit the groups of ``todo`` (at most two per CPU of the cluster in flight, the next
        as one finishes) and yield ``(group index, result)`` as each arrives (see
        :meth:`~mann_torch.runner.sweep.Backend.solve`)."""
        if not todo:
            return
        ray = self.ray
        self.open()
        base = getattr(plan.points, "base", None)
        if base is None:
            raise ConfigError(
                "--backend: a sweep on Ray needs its source (load it with load_sweep)", key="--backend"
            )
        groups = plan.groups
        attempts = _attempts_dir(plan.context)
        for gi in todo:  # markers an earlier, interrupted run of these groups left
            _count_attempts(attempts, gi + 1)
        watch = _Watch(self.gcs_address)
        base_ref = ray.put(base)
        _pickle_factories_by_value(groups[gi].cfg for gi in todo)
        remote = ray.remote(solve_sweep_group)
        queue = collections.deque(todo)
        # a compiled sweep: the first group alone, then its node's compiled code with every other
        compiled = any(groups[gi].cfg.solver.compile for gi in todo)
        code: dict = {"ref": None, "seeding": compiled}

        def submit() -> None:
            gi = queue.popleft()
            device = str(getattr(groups[gi].cfg, "device", "cpu"))
            opts = dict(
                num_cpus=self.cpus_per_task,
                num_gpus=1 if device.startswith("cuda") else 0,
                max_retries=self.max_retries,
                retry_exceptions=False,
            )
            task = plan.task(gi)
            self.pending[remote.options(**opts).remote(task, base_ref, code["ref"], code["seeding"])] = gi

        self._check_a_node_fits()
        # keep every CPU of the cluster busy, with one task queued behind each, but no more: the
        # tasks of a large sweep are made as they go out, not all at once
        cpus = ray.cluster_resources().get("CPU", 1.0)
        window = max(2, 2 * math.ceil(cpus / self.cpus_per_task))

        def fill() -> None:
            while queue and len(self.pending) < (1 if code["seeding"] else window):
                submit()

        fill()
        while self.pending:
            ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=POLL_S)
            if ready:
                watch.heard()
            else:
                try:
                    watch.check()
                except KeyboardInterrupt:
                    self.lost = True
                    raise
            for ref in ready:
                gi = self.pending.pop(ref)
                tries = _count_attempts(attempts, gi + 1)
                extra = {"attempts": tries} if tries else {}
                if code["seeding"]:  # the first group is back (solved or not): the others go out
                    code["seeding"] = False
                try:
                    metrics, mode, seconds, compiled_code = ray.get(ref)
                    if compiled_code:
                        code["ref"] = ray.put(compiled_code)
                except ray.exceptions.RayTaskError as exc:
                    cause = exc.cause if exc.cause is not None else exc
                    yield gi, {"mode": "not solved", "seconds": 0.0, "error": _short(cause), **extra}
                except ray.exceptions.RayError as exc:  # the worker died more than max_retries times
                    yield (
                        gi,
                        {
                            "mode": "not solved",
                            "seconds": 0.0,
                            "error": f"{type(exc).__name__} after {self.max_retries} retries: {_short(exc)}",
                            **extra,
                        },
                    )
                else:
                    yield gi, {"metrics": metrics, "mode": mode, "seconds": seconds, **extra}
                fill()

    def close(self) -> None:
        """Stop what is still running (after Ctrl-C or SIGTERM) and disconnect, if this backend
        connected.

        A connection of ours ends by ``ray.shutdown()``, which ends the driver's job and with it every
        task the job still owns; the tasks are not cancelled one by one first, because a forced
        cancel that meets the task's own reply aborts the driver inside Ray's core (a failed check
        in its task manager, seen under SIGTERM). A connection the caller made stays up, and its
        pending tasks are cancelled without force."""
        ray = self.ray
        if self.lost:  # nothing to stop on a cluster that is gone, and its shutdown may hang
            self.pending.clear()
            return
        if self.connected_here and ray.is_initialized():
            self.pending.clear()
            ray.shutdown()
            self.connected_here = False
            return
        for ref in list(self.pending):
            with contextlib.suppress(Exception):
                ray.cancel(ref)
        self.pending.clear()


class _RayStderr:
    """Standard error (file descriptor 2, where Ray's C++ core logs, below Python's ``logging``)
    held in a temporary file while Ray connects: a failed connection is the command's one line,
    not Ray's complaints before it. :meth:`replay` writes what was held (after a connection that
    succeeded, its warnings are the user's to read). Python's own ``sys.stderr`` is flushed first,
    so nothing of the command's is held.

    Should the wait end by an exception (SIGINT, SIGTERM, a timeout) once Ray began to connect in
    ``thread``, descriptor 2 stays held, since Ray's core threads (not ``thread``: they outlive it)
    go on logging into it until the process ends, and Python's ``sys.stderr`` moves to the
    terminal's descriptor instead, so the command's one line still reaches the user."""

    def __init__(self, thread=None):
        self.thread = thread

    def __enter__(self):
        import tempfile

        self.held = tempfile.TemporaryFile()
        sys.stderr.flush()
        try:
            self.saved = os.dup(2)
            os.dup2(self.held.fileno(), 2)
        except OSError:  # no descriptor 2 to hold (a closed stderr): nothing to silence
            self.saved = None
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if self.saved is None:
            return
        with contextlib.suppress(ValueError, OSError):
            sys.stderr.flush()
        if exc_type is not None and self.thread is not None and self.thread.ident is not None:
            global _ABANDONED
            _ABANDONED = True
            sys.stderr = os.fdopen(self.saved, "w", buffering=1, errors="backslashreplace")
        else:
            os.dup2(self.saved, 2)
            os.close(self.saved)
        self.saved = None

    def replay(self) -> None:
        self.held.seek(0)
        text = self.held.read().decode(errors="replace")
        self.held.close()
        if text:
            sys.stderr.write(text)
            sys.stderr.flush()


#: Set once a connection was given up on while Ray's core still tries it in its threads.
_ABANDONED = False


def connect_abandoned() -> bool:
    """Whether this process gave up on a connection that Ray's core still pursues: such a process
    should end at once once it has said why (``os._exit``), since Ray's teardown of a connection
    in flight can abort it (SIGABRT) after the command's one line."""
    return _ABANDONED


def _gcs_address(ray) -> str | None:
    """The ``HOST:PORT`` of the connected cluster's control store, or ``None`` where Ray does not say."""
    try:
        address = ray.get_runtime_context().gcs_address
    except Exception:
        return None
    return address if isinstance(address, str) and ":" in address else None


def _no_sigterm_note(record) -> bool:
    """A logging filter: drops Ray's note that it set no SIGTERM handler outside the main thread."""
    return not str(record.msg).startswith("SIGTERM handler is not set")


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

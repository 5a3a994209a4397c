r"""Run directories: creation, atomic writes, the run status, staged output folders, interrupts.

A command that writes results (``run``, ``sweep``, ``reproduce``) writes them into a new
directory it creates under the chosen output folder, and keeps there a small ``status.json``,
rewritten atomically at every step:

.. code-block:: json

    {"status": "running", "command": "run", "started": "...", "updated": "...",
     "done": 2, "total": 6, "message": ""}

``status`` is ``running`` while the command works, then ``complete`` (everything solved and
written), ``failed`` (the command ended, but some controller, sweep point or output failed:
see ``message`` and ``metrics.json``) or ``interrupted`` (SIGINT or SIGTERM; what is in the
directory was complete when written). Files are written to a temporary sibling and renamed
(a reader never sees half a file, and a failed write removes its temporary); folders of many
files (TensorBoard events, figures) are written under a hidden ``.<name>.partial`` folder and
renamed when complete, or removed when the writing fails or is interrupted.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..errors import ConfigError, OutputError
from .config import check_name

__all__ = [
    "STATUSES",
    "Interrupted",
    "RunDir",
    "RunStatus",
    "StatusReport",
    "read_status",
    "HEARTBEAT_S",
    "output_folder",
    "new_run_dir",
    "atomic_open",
    "atomic_write_text",
    "atomic_savez",
    "staged_dir",
]

STATUSES = ("running", "complete", "interrupted", "failed")


#: The exit status of a command interrupted by something other than a signal (a lost Ray cluster):
#: EX_TEMPFAIL, "try again later", which ``--resume`` does.
EXIT_TEMPFAIL = 75


#: The last SIGINT or SIGTERM the CLI turned into :class:`Interrupted` (:func:`signal_received`).
_LAST_SIGNAL: list[int] = []


def signal_received(signum: int | None) -> None:
    """Note ``signum`` as the signal behind the interrupt now raised (``None``: forget it, as a new
    command starts): a library may catch it and raise a plain :class:`KeyboardInterrupt` instead
    (seen on the Ray backend: a SIGTERM read as SIGINT), whose signal :func:`interrupt_signal` then
    gives."""
    _LAST_SIGNAL[:] = [] if signum is None else [signum]


def interrupt_signal(exc: BaseException) -> int:
    """The signal behind the interrupt ``exc``: its own, else the last one noted, else SIGINT."""
    return getattr(exc, "signum", None) or (_LAST_SIGNAL[0] if _LAST_SIGNAL else signal.SIGINT)


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM during a command (the CLI raises it from its signal handlers), or a
    ``reason`` that stops it alike (a Ray cluster that stopped answering).

    A :class:`KeyboardInterrupt`, so code that handles Ctrl-C handles all of them. The run
    directory that was being written re-raises it typed (:meth:`RunDir.interrupt`): ``run_dir``,
    ``summary`` (what was complete when it stopped) and ``resume`` (the command that finishes it,
    or ``None``).
    """

    def __init__(
        self,
        signum: int = signal.SIGINT,
        *,
        reason: str | None = None,
        run_dir: Path | None = None,
        summary: str = "",
        resume: str | None = None,
    ):
        super().__init__(reason or signal.Signals(signum).name)
        self.signum, self.reason = signum, reason
        self.run_dir, self.summary, self.resume = run_dir, summary, resume

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, or :data:`EXIT_TEMPFAIL` for an interrupt with a ``reason``."""
        return EXIT_TEMPFAIL if self.reason else 128 + int(self.signum)

    def line(self) -> str:
        """The one line the CLI prints: the signal, the run directory's state and how to finish it."""
        name = self.reason or signal.Signals(self.signum).name
        if self.run_dir is None:
            return f"mann-torch: interrupted ({name}); nothing was written"
        out = f"mann-torch: interrupted ({name}); {self.run_dir} has status 'interrupted'"
        out += f": {self.summary}" if self.summary else ""
        return out + (f"; finish it with {self.resume}" if self.resume else "")


def _stamp() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


_VARIABLE = re.compile(r"\$(?:\{([^}]*)\}|([A-Za-z_][A-Za-z0-9_]*))")


def output_folder(root: str | Path, *, key: str = "output.dir") -> Path:
    """The output folder ``root`` as the shell would read it: ``~`` and ``~user`` expanded, and
    ``$NAME`` or ``${NAME}`` replaced by the environment variable.

    A config file holds the path as text that no shell has seen, so ``output.dir: "~/runs"`` or
    ``"$HOME/runs"`` would otherwise make a folder literally named ``~`` or ``$HOME`` in the
    working directory, while the user reads it as their home. A variable that is not set is
    refused rather than left in the path (it would make such a folder, or an empty part).

    Raises
    ------
    ConfigError
        Naming ``key`` for an empty path (``--out ""`` would write into the working directory
        unasked: give ``.`` for that), an unset variable or a ``$`` that names none.
    """
    text = os.fspath(root)
    if not text.strip():
        raise ConfigError(
            f"{key}: expected a folder for the run directory, got an empty path {text!r} (write . for the "
            "working directory)",
            key=key,
        )

    def value(m: re.Match) -> str:
        name = m.group(1) if m.group(1) is not None else m.group(2)
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name or ""):
            raise ConfigError(f"{key}: {text!r} has {m.group(0)!r}, which names no variable", key=key)
        if name not in os.environ:
            raise ConfigError(
                f"{key}: {text!r} uses the environment variable ${name}, which is not set", key=key
            )
        return os.environ[name]

    if "$" in _VARIABLE.sub("", text):
        raise ConfigError(f"{key}: {text!r} has a '$' that names no variable", key=key)
    text = _VARIABLE.sub(value, text)
    return Path(os.path.expanduser(text))


def new_run_dir(root: str | Path, name: str, *, key: str = "output.dir") -> Path:
    """Create and return a fresh directory ``root/name-YYYYmmdd-HHMMSS[-k]`` (never an existing one).

    ``root`` is read by :func:`output_folder` (``~`` and ``$NAME`` expanded, an empty path
    refused). ``name`` must be one path component (:func:`~mann_torch.runner.config.check_name`),
    so the directory is always directly inside ``root``.

    Raises
    ------
    ConfigError
        Naming ``key`` when ``root`` is empty, names an unset variable or cannot hold
        directories (a file, ``/dev/null``, a read-only or system folder, a name longer than the
        file system allows), with the system's reason, or ``name`` when it
        is not a plain name.
    """
    check_name(name, "name")
    root = output_folder(root, key=key)
    try:
        if root.exists() and not root.is_dir():  # mkdir says "File exists", which reads as a clash
            raise ConfigError(
                f"{key}: expected a folder to hold the run directory, got {str(root)!r}, which is a file",
                key=key,
            )
        missing = [a for a in [root, *root.parents] if not os.path.lexists(a)]
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError:  # a part further down refused (too long a name): take back the folders made
            for folder in missing:
                with contextlib.suppress(OSError):
                    folder.rmdir()
            raise
        if not root.is_dir():
            raise NotADirectoryError(20, "Not a directory", str(root))
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for k in range(1, 10_000):
            p = root / (f"{name}-{stamp}" + (f"-{k}" if k > 1 else ""))
            try:
                p.mkdir()
            except FileExistsError:
                continue
            if p.resolve().parent != root.resolve():  # pragma: no cover - names are single components
                raise AssertionError(f"run directory {p} escaped {root}")
            return p
    except OSError as exc:
        raise ConfigError(
            f"{key}: could not create a run directory under {str(root)!r} ({exc.strerror or exc})", key=key
        ) from None
    raise ConfigError(f"{key}: could not create a new run directory under {str(root)!r}", key=key)


def _write_error(path: Path, exc: OSError) -> OutputError:
    return OutputError(f"could not write {path}: {exc.strerror or exc}")


@contextmanager
def atomic_open(path: Path) -> Iterator[TextIO]:
    """A text file to write ``path`` through: a temporary sibling, renamed to ``path`` when the
    block ends normally, removed when it raises (what is written in parts, a sweep's tables row by
    row, is seen whole or not at all).

    Raises
    ------
    OutputError
        When the write fails (disk full, ...); the temporary is removed and ``path`` keeps its
        previous content, if any.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as fh:
            yield fh
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _write_error(path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling and a rename (:func:`atomic_open`).

    Raises
    ------
    OutputError
        When the write fails; ``path`` keeps its previous content, if any.
    """
    with atomic_open(path) as fh:
        fh.write(text)


def atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """:func:`numpy.savez_compressed` to ``path`` through a temporary sibling (as
    :func:`atomic_write_text`)."""
    tmp = path.with_name(path.name + ".tmp.npz")
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _write_error(path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def staged_dir(final: Path) -> Iterator[Path]:
    """A hidden folder ``.<name>.partial`` beside ``final`` to write into; renamed to ``final``
    when the block ends normally, removed when it raises (an interrupt included)."""
    tmp = final.with_name(f".{final.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        yield tmp
        os.replace(tmp, final)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _write_error(final, exc) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


#: Seconds between the heartbeats a running command writes into its ``status.json``.
HEARTBEAT_S = 10.0


class RunStatus:
    """The ``status.json`` of a run directory (module docstring), rewritten atomically on every change.

    Besides the status it records the process (``pid``, ``host``) and a ``heartbeat``, the time of
    the last write; while the status is ``running`` a background thread rewrites it every
    ``HEARTBEAT_S`` seconds, so that a run whose process was killed outright (its status left
    ``running``) can be told from one still running (:func:`read_status`).

    Parameters
    ----------
    run_dir: the directory.
    command: ``"run"``, ``"sweep"``, ``"study"`` or ``"reproduce"``.
    total: the units of work (controllers, groups, scenarios) the command has.
    heartbeat: seconds between heartbeats (``None``: none).
    """

    def __init__(self, run_dir: Path, command: str, total: int, *, heartbeat: float | None = HEARTBEAT_S):
        self.path = run_dir / "status.json"
        self.data: dict[str, Any] = {
            "status": "running",
            "command": command,
            "started": _stamp(),
            "updated": _stamp(),
            "done": 0,
            "total": total,
            "message": "",
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "heartbeat": time.time(),
        }
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.write()
        if heartbeat is not None:
            threading.Thread(
                target=self._beat, args=(heartbeat,), daemon=True, name="status-heartbeat"
            ).start()

    @property
    def status(self) -> str:
        return self.data["status"]

    def _beat(self, every: float) -> None:
        while not self._stop.wait(every):
            if self.data["status"] != "running":
                return
            with contextlib.suppress(OutputError):
                self.write()

    def update(self, status: str | None = None, **info: Any) -> None:
        """Set ``status`` (one of :data:`STATUSES`) and any other fields, and rewrite the file."""
        if status is not None:
            if status not in STATUSES:
                raise ValueError(f"status: expected one of {STATUSES}, got {status!r}")
            self.data["status"] = status
        self.data.update(info, updated=_stamp())
        self.write()
        if self.data["status"] != "running":
            self._stop.set()

    def write(self) -> None:
        with self._lock:
            self.data["heartbeat"] = time.time()
            atomic_write_text(self.path, json.dumps(self.data, indent=2) + "\n")

    def try_update(self, status: str | None = None, **info: Any) -> bool:
        """:meth:`update`; a failure to write returns ``False`` instead of raising (the run goes on,
        or is on its way out)."""
        try:
            self.update(status, **info)
        except OutputError:
            return False
        return True

    def close(self) -> None:
        """Stop the heartbeat (the status is left as it is)."""
        self._stop.set()


class RunDir:
    """A run directory and its lifecycle: the status file, atomic and staged writes, the typed interrupt.

    One object for every command that writes results (``run``, ``sweep``, ``study``,
    ``reproduce``): made with :meth:`create` (a new directory) or :meth:`reopen` (a resumed
    one), it writes ``status.json`` (:class:`RunStatus`), files through :meth:`write_text` and
    :meth:`savez` (atomic), folders through :meth:`staged`, records progress and the end
    (:meth:`progress`, :meth:`finish`), and turns an interrupt into an :class:`Interrupted` that
    carries the directory, what was complete and the command that finishes it (:meth:`interrupt`).

    Parameters
    ----------
    path: the directory (existing).
    command: the command writing it.
    total: its units of work.
    resume: the command that finishes it after an interrupt (``None``: it cannot be finished).
    """

    def __init__(self, path: Path, command: str, total: int, *, resume: str | None = None):
        self.path = Path(path)
        self.command, self.resume = command, resume
        self.status = RunStatus(self.path, command, total)

    @classmethod
    def create(
        cls, root: str | Path, name: str, command: str, total: int, *, key: str = "output.dir", resume=None
    ) -> RunDir:
        """A new directory under ``root`` (:func:`new_run_dir`); ``resume`` may name ``{run_dir}``."""
        path = new_run_dir(root, name, key=key)
        return cls(path, command, total, resume=resume.format(run_dir=path) if resume else None)

    @classmethod
    def reopen(cls, path: str | Path, command: str, total: int, *, resume: str | None = None) -> RunDir:
        """An existing directory taken up again (``--resume``); its status says ``running`` again."""
        path = Path(path)
        return cls(path, command, total, resume=resume.format(run_dir=path) if resume else None)

    def write_text(self, name: str, text: str) -> None:
        """:func:`atomic_write_text` to ``name`` in the directory."""
        atomic_write_text(self.path / name, text)

    def savez(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """:func:`atomic_savez` to ``name`` in the directory."""
        atomic_savez(self.path / name, arrays)

    def staged(self, name: str):
        """:func:`staged_dir` for the folder ``name`` in the directory."""
        return staged_dir(self.path / name)

    def progress(self, **info: Any) -> bool:
        """Record progress (``done=...``) in ``status.json``; ``False`` if it could not be written."""
        return self.status.try_update(**info)

    def finish(self, status: str, message: str = "") -> bool:
        """The end: ``complete`` or ``failed``, with a one-line message; ``False`` if not written."""
        return self.status.try_update(status, message=message)

    def interrupt(self, exc: BaseException, summary: str) -> Interrupted:
        """Record the interrupt ``exc`` (status ``interrupted`` with ``summary``) and return the typed
        interrupt to raise in its place."""
        reason = getattr(exc, "reason", None)
        self.status.try_update("interrupted", message=f"{reason}; {summary}" if reason else summary)
        return Interrupted(
            interrupt_signal(exc),
            reason=reason,
            run_dir=self.path,
            summary=summary,
            resume=self.resume,
        )

    def defect(self, exc: BaseException) -> None:
        """Record an unexpected error (status ``failed``): the directory must not stay ``running``."""
        self.status.try_update("failed", message=" ".join(f"{type(exc).__name__}: {exc}".split())[:400])


@dataclass
class StatusReport:
    """What ``status.json`` says, and whether its process still runs (:func:`read_status`)."""

    path: Path
    data: dict
    alive: bool | None  # None: not known (another host, or an old status without pid)
    age_s: float | None  # seconds since the last heartbeat
    stale: bool = False  # its pid exists here, but its heartbeat stopped (hung, or the pid reused)

    @property
    def status(self) -> str:
        """The recorded status; ``killed`` for a ``running`` one whose process is gone, ``stalled``
        for one whose process exists but whose heartbeat stopped."""
        s = self.data.get("status", "?")
        if s == "running" and self.alive is False:
            return "killed"
        return "stalled" if s == "running" and self.stale else s

    def line(self) -> str:
        """One line for ``mann-torch status``."""
        d = self.data
        done = f"{d.get('done', '?')} of {d.get('total', '?')} done"
        head = f"{self.path.parent}: {d.get('command', '?')} {self.status} ({done}"
        if self.age_s is not None:
            head += f", last heartbeat {self.age_s:.0f} s ago"
        if d.get("pid") is not None:
            head += f", pid {d['pid']} on {d.get('host', '?')}"
        head += ")"
        if self.status == "killed":
            head += (
                ": its process is gone without updating its status (killed outright, or its last write "
                "failed: a full disk?); each file written is whole, the run is not complete"
            )
        elif self.status == "stalled":
            head += (
                f": pid {d.get('pid')} exists but has not written for more than {3 * HEARTBEAT_S:g} s "
                "(hung, or the pid is another process's now); the run is not complete"
            )
        msg = d.get("message")
        return head + (f": {msg}" if msg else "")


#: How far ahead of this host's clock a heartbeat may be (another host's clock) before it is damage.
_CLOCK_SKEW_S = 86400.0


def _check_status_fields(path: Path, data: dict) -> None:
    """Refuse a ``status.json`` whose fields are not what :class:`RunStatus` writes (edited by hand,
    or damaged): a bogus status, a pid that is no process id, a heartbeat that is no time."""

    def whole(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    def finite(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    checks = [
        ("status", lambda v: v in STATUSES, f"one of {STATUSES}", True),
        ("command", lambda v: isinstance(v, str), "a string", False),
        ("done", whole, "an integer >= 0", False),
        ("total", whole, "an integer >= 0", False),
        ("message", lambda v: isinstance(v, str), "a string", False),
        ("pid", lambda v: whole(v) and v > 0, "a process id (an integer > 0)", False),
        ("host", lambda v: isinstance(v, str), "a string", False),
        (
            "heartbeat",
            lambda v: finite(v) and 0 <= v <= time.time() + _CLOCK_SKEW_S,
            "a time in seconds since 1970, not after tomorrow",
            False,
        ),
    ]
    for key, ok, expected, required in checks:
        if key not in data or (data[key] is None and not required):
            if required:
                raise ConfigError(f"RUN_DIR: {path} is damaged: it has no {key!r}", key="RUN_DIR")
            continue
        if not ok(data[key]):
            raise ConfigError(
                f"RUN_DIR: {path} is damaged: {key}: expected {expected}, got {data[key]!r}", key="RUN_DIR"
            )


def read_status(run_dir: str | Path) -> StatusReport:
    """Read ``run_dir/status.json`` and tell a run still running from one whose process was killed.

    On the host that wrote it, a ``running`` status whose ``pid`` no longer exists is a killed
    run; elsewhere, a heartbeat older than three heartbeats.

    Raises
    ------
    ConfigError
        Naming ``RUN_DIR`` when there is no readable ``status.json``, or one whose fields are not
        what a run writes (``... is damaged: <field>: expected ..., got ...``).
    """
    path = Path(run_dir) / "status.json"
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ValueError("not a mapping")
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"RUN_DIR: expected a run directory with a readable status.json, got {str(run_dir)!r} "
            f"({getattr(exc, 'strerror', None) or exc})",
            key="RUN_DIR",
        ) from None
    _check_status_fields(path, data)
    beat = data.get("heartbeat")
    age = max(0.0, time.time() - beat) if beat is not None else None  # a clock a little ahead: 0 s
    alive = None
    if data.get("status") == "running":
        pid = data.get("pid")
        if isinstance(pid, int) and data.get("host") == socket.gethostname():
            try:
                os.kill(pid, 0)
                alive = True
            except ProcessLookupError:
                alive = False
            except PermissionError:
                alive = True
        elif age is not None:
            alive = age < 3 * HEARTBEAT_S
    stale = bool(alive) and age is not None and age > 3 * HEARTBEAT_S
    return StatusReport(path, data, alive, age, stale)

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

import json
import os
import re
import shutil
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, OutputError
from .config import check_name

__all__ = [
    "STATUSES",
    "Interrupted",
    "RunStatus",
    "output_folder",
    "new_run_dir",
    "atomic_write_text",
    "atomic_savez",
    "staged_dir",
]

STATUSES = ("running", "complete", "interrupted", "failed")


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM during a command (the CLI raises it from its signal handlers).

    A :class:`KeyboardInterrupt`, so code that handles Ctrl-C handles both. The runner sets
    ``run_dir`` and ``summary`` (what was complete when it stopped) before letting it through.
    """

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.run_dir: Path | None = None
        self.summary = ""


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
        directories (a file, ``/dev/null``, a read-only or system folder), or ``name`` when it
        is not a plain name.
    """
    check_name(name, "name")
    root = output_folder(root, key=key)
    if root.exists() and not root.is_dir():  # mkdir says "File exists", which reads as a clash
        raise ConfigError(
            f"{key}: expected a folder to hold the run directory, got {str(root)!r}, which is a file",
            key=key,
        )
    try:
        root.mkdir(parents=True, exist_ok=True)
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


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary sibling and a rename.

    Raises
    ------
    OutputError
        When the write fails (disk full, ...); the temporary is removed and ``path`` keeps its
        previous content, if any.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _write_error(path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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


class RunStatus:
    """The ``status.json`` of a run directory (module docstring), rewritten atomically on every change.

    Parameters
    ----------
    run_dir: the directory.
    command: ``"run"``, ``"sweep"`` or ``"reproduce"``.
    total: the units of work (controllers, groups, scenarios) the command has.
    """

    def __init__(self, run_dir: Path, command: str, total: int):
        self.path = run_dir / "status.json"
        self.data: dict[str, Any] = {
            "status": "running",
            "command": command,
            "started": _stamp(),
            "updated": _stamp(),
            "done": 0,
            "total": total,
            "message": "",
        }
        self.write()

    @property
    def status(self) -> str:
        return self.data["status"]

    def update(self, status: str | None = None, **info: Any) -> None:
        """Set ``status`` (one of :data:`STATUSES`) and any other fields, and rewrite the file."""
        if status is not None:
            if status not in STATUSES:
                raise ValueError(f"status: expected one of {STATUSES}, got {status!r}")
            self.data["status"] = status
        self.data.update(info, updated=_stamp())
        self.write()

    def write(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=2) + "\n")

    def try_update(self, status: str | None = None, **info: Any) -> bool:
        """:meth:`update`; a failure to write returns ``False`` instead of raising (the run goes on,
        or is on its way out)."""
        try:
            self.update(status, **info)
        except OutputError:
            return False
        return True

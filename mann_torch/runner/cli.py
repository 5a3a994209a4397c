"""The ``mann-torch`` command: ``run``, ``reproduce``, ``sweep``, ``study`` and ``bench``.

Exit status and messages (one line each on stderr, no traceback):

* **2**, ``mann-torch: error: <key>: ...``: the input is wrong -- a bad config, override, file
  or output folder, or a config too big for this machine; ``--backend ray`` without Ray installed
  (the message gives the install command). Nothing is solved or written.
* **1**, one line per failure (``controller 'nn' failed at t = 1.2 s (x[0]): ...``): the run
  ended but something failed; everything solved is written and the run directory's
  ``status.json`` says ``failed``. Also an output that could not be written (disk full), and an
  unexpected error (``--traceback`` shows where).
* **130** (SIGINT, Ctrl-C) and **143** (SIGTERM): interrupted; the files written are complete and
  ``status.json`` says ``interrupted`` with what was finished.
* **141**: stdout was closed before the table was printed (``| head``); the run itself finished.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

from ..errors import ConfigError, OutputError
from .rundir import Interrupted

__all__ = ["main"]


def _common(p: argparse.ArgumentParser, *, out_default: str | None) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a config value (repeatable), e.g. --set constants.K=30",
    )
    p.add_argument(
        "--out", default=out_default, help="output folder for the run directory (default: the config's)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--allow-import",
        dest="allow_import",
        action="append",
        default=[],
        metavar="PACKAGE",
        help="trust PACKAGE (and its submodules) as the module of a plant.factory, besides the config's "
        "folder and the working directory (a factory runs code: see the README)",
    )
    p.add_argument(
        "--max-memory",
        default=None,
        metavar="SIZE",
        help="memory the solves may use, e.g. 8G (default: what the system reports available)",
    )
    p.add_argument("--traceback", action="store_true", help="show the traceback of an unexpected error")


def _positive(kind, *, zero: bool = False):
    """An argparse type: a number of ``kind`` above 0 (or at least 0 with ``zero``)."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if v < 0 or (v == 0 and not zero) or v != v or v == float("inf"):
            raise argparse.ArgumentTypeError(f"expected a number {'>=' if zero else '>'} 0, got {text!r}")
        return v

    return parse


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``mann-torch: error: ...``, status 2), like every other input error."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mann-torch", description="Backstepping MANN adaptive control experiments.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run one YAML experiment config")
    r.add_argument("config", help="path to a YAML config (see configs/)")
    _common(r, out_default=None)
    r.add_argument("--print-config", action="store_true", help="print the resolved config and exit")

    rp = sub.add_parser("reproduce", help="run the paper's three scenarios and write the reproduction tables")
    rp.add_argument(
        "--configs", default="configs", help="folder with scenario1.yaml, scenario2.yaml, scenario3.yaml"
    )
    _common(rp, out_default="runs")

    s = sub.add_parser("sweep", help="run a parameter sweep as batched solves")
    s.add_argument("config", nargs="?", help="a sweep config (see configs/sweeps/); not with --resume")
    _common(s, out_default=None)
    s.add_argument(
        "--resume",
        default=None,
        metavar="RUN_DIR",
        help="finish the interrupted sweep in RUN_DIR: solve the groups it has not finished",
    )
    s.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="where the groups are solved: in this process (default) or as Ray tasks (the [ray] extra)",
    )
    s.add_argument(
        "--address",
        default=None,
        help="with --backend ray: the cluster to use (as `ray start --head` prints it; default: start a "
        "Ray instance on this machine for the sweep)",
    )
    s.add_argument(
        "--cpus-per-task",
        type=_positive(float),
        default=1.0,
        metavar="N",
        help="with --backend ray: CPUs each group's task asks for, and torch's threads in it (default 1)",
    )
    s.add_argument(
        "--max-retries",
        type=_positive(int, zero=True),
        default=3,
        metavar="N",
        help="with --backend ray: how often a group whose worker died is run again (default 3)",
    )

    st = sub.add_parser(
        "study", help="run a study (configs/studies/): a batched sweep, its analysis and a cross-check"
    )
    st.add_argument("config")
    _common(st, out_default=None)

    b = sub.add_parser("bench", help="benchmark torch against the SciPy implementation", add_help=False)
    b.add_argument("bench_args", nargs=argparse.REMAINDER)
    return p


def _options(args) -> dict:
    from .budget import parse_size
    from .experiment import AUTO

    return dict(
        allow_import=tuple(args.allow_import),
        max_memory=AUTO if args.max_memory is None else parse_size(args.max_memory),
    )


def _note(lines) -> None:
    for line in lines:
        print(f"mann-torch: note: {line}", file=sys.stderr)


def _fail(lines) -> None:
    for line in lines:
        print(f"mann-torch: {line}", file=sys.stderr)


def _cmd_run(args) -> int:
    from .config import dump_config, load_config
    from .experiment import run_experiment

    cfg = load_config(args.config, args.overrides)
    if args.print_config:
        sys.stdout.write(dump_config(cfg))
        return 0
    res = run_experiment(
        cfg,
        out_dir=args.out,
        base_dir=Path(args.config).resolve().parent,
        progress=False if args.no_progress else None,
        out_key="--out" if args.out is not None else "output.dir",
        **_options(args),
    )
    _note(res.metrics.get("notes", []))
    sys.stdout.write(res.table)
    print(f"run directory: {res.run_dir} (status: {res.metrics['status']})")
    _fail(res.failures)
    return 0 if res.ok else 1


def _cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    out, ok, notes, failures = reproduce(
        Path(args.configs),
        Path(args.out),
        overrides=args.overrides,
        progress=not args.no_progress,
        **_options(args),
    )
    _note(notes)
    sys.stdout.write(out.read_text())
    print(f"reproduction report: {out} (status: {'complete' if ok else 'failed'})")
    _fail(failures)
    return 0 if ok else 1


def _check_sweep_args(args) -> None:
    """The sweep's arguments that only make sense together (one line naming the argument, exit 2)."""
    if args.resume is None and args.config is None:
        raise ConfigError("config: expected a sweep config, or --resume RUN_DIR", key="config")
    if args.resume is not None:
        given = [
            name
            for name, v in (
                ("config", args.config),
                ("--set", args.overrides),
                ("--out", args.out),
                ("--allow-import", args.allow_import),
            )
            if v
        ]
        if given:
            raise ConfigError(
                f"--resume: finishes the sweep recorded in RUN_DIR as it was started; expected no "
                f"{given[0]}, got {given[0]} too",
                key="--resume",
            )
    if args.backend != "ray":
        for name, given in (
            ("--address", args.address is not None),
            ("--cpus-per-task", args.cpus_per_task != 1.0),
            ("--max-retries", args.max_retries != 3),
        ):
            if given:
                raise ConfigError(f"{name}: needs --backend ray, got --backend {args.backend}", key=name)


def _cmd_sweep(args) -> int:
    from .sweep import run_sweep_cli

    _check_sweep_args(args)

    return run_sweep_cli(args, **_options(args))


def _cmd_study(args) -> int:
    from .study import run_study_cli

    return run_study_cli(args, **_options(args))


def _one_line(exc: BaseException, limit: int = 600) -> str:
    """The message of ``exc`` on one line (YAML's errors span several), cut to ``limit`` characters."""
    s = " ".join(str(exc).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _raise_interrupted(signum, frame):
    raise Interrupted(signum)


def _interrupted_line(exc: KeyboardInterrupt) -> tuple[str, int]:
    signum = getattr(exc, "signum", signal.SIGINT)
    name = signal.Signals(signum).name
    run_dir = getattr(exc, "run_dir", None)
    summary = getattr(exc, "summary", "")
    if run_dir is None:
        where = "nothing was written"
    else:
        where = f"{run_dir} has status 'interrupted'" + (f": {summary}" if summary else "")
    return f"mann-torch: interrupted ({name}); {where}", 128 + int(signum)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "bench":
        from .bench import main as bench_main

        return bench_main(argv[1:])
    args = _parser().parse_args(argv)
    handlers = {}
    if threading.current_thread() is threading.main_thread():  # signals can be caught there only
        handlers = {sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return {
            "run": _cmd_run,
            "reproduce": _cmd_reproduce,
            "sweep": _cmd_sweep,
            "study": _cmd_study,
        }[args.command](args)
    except ConfigError as exc:
        print(f"mann-torch: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        line, code = _interrupted_line(exc)
        print(line, file=sys.stderr)
        return code
    except OutputError as exc:
        print(f"mann-torch: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # stdout closed early (| head): the run's files are written; say nothing more
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except MemoryError:
        if args.traceback:
            raise
        print(
            "mann-torch: error: out of memory; lower constants.N, the batch (max_batch) or the output "
            "points (solver.dt_out), or set --max-memory",
            file=sys.stderr,
        )
        return 1
    except Exception as exc:
        if args.traceback:
            raise
        print(
            f"mann-torch: error: unexpected {type(exc).__name__}: {_one_line(exc, 300)} (a bug? rerun "
            "with --traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)


if __name__ == "__main__":
    raise SystemExit(main())

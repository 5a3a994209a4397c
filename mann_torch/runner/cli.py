"""The ``mann-torch`` command and its subcommands (run, reproduce, sweep, study, status, bench, oracle).

``sweep`` and ``study`` run a plan of batched groups, in this process or on Ray (``--backend ray``),
and finish an interrupted one with ``--resume RUN_DIR``; ``status RUN_DIR`` says what a run
directory's ``status.json`` records and whether the process that wrote it still runs (a run
killed outright leaves ``running`` behind).

Exit status and messages (one line each on stderr, no traceback):

* **2**, ``mann-torch: error: <key>: ...``: the input is wrong -- a bad config, override, file
  or output folder, or a config too big for this machine; ``--backend ray`` without Ray installed
  (the message gives the install command). Nothing is solved or written.
* **1**, one line per failure (``controller 'nn' failed at t = 1.2 s (x[0]): ...``): the run
  ended but something failed; everything solved is written and the run directory's
  ``status.json`` says ``failed``. Also an output that could not be written (disk full), and an
  unexpected error (``--traceback`` shows where).
* **130** (SIGINT, Ctrl-C) and **143** (SIGTERM): interrupted; the files written are complete,
  ``status.json`` says ``interrupted`` with what was finished, and the line gives the command that
  finishes it (``mann-torch sweep --resume RUN_DIR``) where there is one. A signal that lands once
  the outputs are written and the status is final (the table is being printed) changes nothing:
  a note says so and the exit status stays the command's, as ``status.json`` says.
* **75** (EX_TEMPFAIL): a sweep on Ray whose cluster stopped answering (its head node lost):
  interrupted as by a signal, with the same line, status and resume command.
* **141**: stdout was closed before the table was printed (``| head``); the run itself finished.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import signal
import sys
import threading
from pathlib import Path

from ..errors import ConfigError, OutputError
from .rundir import Interrupted, interrupt_signal, signal_received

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
        "--out",
        default=out_default,
        help="output folder for the run directory (default: "
        + (
            f"{out_default}; the configs' output.dir is not used"
            if out_default
            else "the config's output.dir"
        )
        + ")",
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
            what = {"int": "an integer", "float": "a number"}.get(kind.__name__, f"a {kind.__name__}")
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if v < 0 or (v == 0 and not zero) or v != v or v == float("inf"):
            raise argparse.ArgumentTypeError(f"expected a number {'>=' if zero else '>'} 0, got {text!r}")
        return v

    return parse


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``mann-torch: error: ...``, status 2), like every other input error."""

    def error(self, message: str):
        # "argument --X: ..." as every other input error names its culprit: "--X: ..."
        message = re.sub(r"^argument ([^:]+): ", r"\1: ", message)
        self.exit(2, f"mann-torch: error: {message} (see {self.prog} --help)\n")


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
    _plan_options(s, "sweep")

    st = sub.add_parser(
        "study", help="run a study (configs/studies/): a batched sweep, its analysis and a cross-check"
    )
    st.add_argument("config", nargs="?", help="a study config (see configs/studies/); not with --resume")
    _common(st, out_default=None)
    _plan_options(st, "study")

    ss = sub.add_parser("status", help="say what a run directory's status is, and whether its process runs")
    ss.add_argument("run_dir", metavar="RUN_DIR")

    _bench_options(sub.add_parser("bench", help="benchmark torch against the SciPy implementation"))

    o = sub.add_parser("oracle", help="the SciPy oracle alone: NN vs MANN settling times of one scenario")
    o.add_argument("--scenario", type=int, default=1, choices=(1, 2, 3))
    o.add_argument(
        "--seed", type=_integer(0, 2**32 - 1), default=0, help="seed of the uniform [0, 1) initial weights"
    )
    o.add_argument("--rtol", type=_tolerance, default=1e-8, help="relative tolerance, in (0, 1)")
    o.add_argument("--atol", type=_tolerance, default=1e-10, help="absolute tolerance, in (0, 1)")
    return p


def _bench_options(p: argparse.ArgumentParser) -> None:
    """The options of ``mann-torch bench`` (:func:`~mann_torch.runner.bench.run_benchmark`)."""
    p.add_argument(
        "--quick", action="store_true", help="short horizon, small batches, no compilation (smoke test)"
    )
    p.add_argument("--device", default="cpu", help="torch device for the torch runs (default: cpu)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    flag = argparse.BooleanOptionalAction
    p.add_argument("--compile", action=flag, default=None, help="also time the compiled fast path")
    p.add_argument(
        "--batch-compile",
        action=flag,
        default=None,
        help="also solve the batches of 32 plants and more compiled (default: where --compile; "
        "--no-batch-compile: eagerly only)",
    )
    p.add_argument(
        "--repeats", type=_integer(1), default=None, help="repeats per measurement (median reported)"
    )
    p.add_argument(
        "--threads",
        type=_integer(0, os.cpu_count() or 1, "0 (torch's default) to {hi} (this machine's CPUs)"),
        default=1,
        help="torch intra-op threads (default 1; 0: leave torch's default; at most this machine's CPUs)",
    )
    p.add_argument(
        "--horizon",
        type=_positive_seconds,
        default=None,
        help="simulated seconds per run (default 30, quick 2)",
    )
    p.add_argument(
        "--batches", type=_int_list, default=None, help="comma-separated batch sizes, e.g. 1,16,256"
    )
    p.add_argument(
        "--retain-freed-memory",
        action=flag,
        default=True,
        help="tune glibc malloc first, as mann-torch sweep and study do (the default; no: glibc's "
        "defaults, what a library user's own process gets)",
    )
    p.add_argument(
        "--peers",
        type=_peers,
        default=None,
        help="comma-separated peers of section (e) (default all; none: skip it)",
    )
    p.add_argument(
        "--peer-batches",
        type=_int_list,
        default=None,
        help="batch sizes of section (e) (default 16,256,1024,4096; quick 4,32)",
    )
    p.add_argument(
        "--peer-repeats", type=_integer(1), default=None, help="repeats per peer measurement (default 1)"
    )
    p.add_argument(
        "--compile-cache",
        action=flag,
        default=None,
        help="time the compiled first call cold and warm in fresh processes (default: where --compile)",
    )


#: The largest batch the benchmark takes (plants).
MAX_BENCH_BATCH = 2**24


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if any(not 1 <= v <= MAX_BENCH_BATCH for v in values):
        raise argparse.ArgumentTypeError(f"expected integers from 1 to {MAX_BENCH_BATCH:,}, got {text!r}")
    return values


def _integer(lo: int, hi: int | None = None, says: str | None = None):
    """An argparse type: an integer from ``lo`` to ``hi`` (inclusive; ``None``: no bound), refused
    in words (``says``, where ``{hi}`` is the bound) otherwise."""
    says = says or (f"an integer >= {lo}" if hi is None else f"an integer from {lo} to {hi}")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {says.format(hi=hi)}, got {text!r}")
        return value

    return parse


def _real(ok, says: str):
    """An argparse type: a number for which ``ok(value)`` holds (NaN fails every comparison),
    refused as ``expected <says>`` otherwise."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {says}, got {text!r}")
        return value

    return parse


_tolerance = _real(lambda v: 0 < v < 1, "a tolerance between 0 and 1")
_positive_seconds = _real(lambda v: v > 0 and math.isfinite(v), "a positive number of seconds")


def _peers(text: str) -> list[str]:
    from .bench import peer_list

    try:
        return peer_list(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _cmd_bench(args, argv: list[str]) -> int:
    import json

    from .bench import format_table, run_benchmark

    progress = lambda s: print(f"... {s}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        result = run_benchmark(
            quick=args.quick,
            device=args.device,
            compile=args.compile,
            repeats=args.repeats,
            threads=None if args.threads == 0 else args.threads,
            horizon=args.horizon,
            batches=args.batches,
            batch_compile=args.batch_compile,
            retain_freed_memory=args.retain_freed_memory,
            progress=progress,
            peers=args.peers,
            peer_batches=args.peer_batches,
            peer_repeats=args.peer_repeats,
            compile_cache=args.compile_cache,
            command=" ".join(["mann-torch", *argv]),
        )
    except ValueError as exc:
        print(f"mann-torch bench: {exc}", file=sys.stderr, flush=True)
        return 2
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0


def _cmd_oracle(args, argv: list[str]) -> int:
    from ..oracle.scipy_loop import print_comparison

    print_comparison(args.scenario, seed=args.seed, rtol=args.rtol, atol=args.atol)
    return 0


def _plan_options(s: argparse.ArgumentParser, what: str) -> None:
    """The options of the commands that run a plan of groups (``sweep``, ``study``)."""
    s.add_argument(
        "--resume",
        default=None,
        metavar="RUN_DIR",
        help=f"finish the interrupted {what} in RUN_DIR: solve the groups it has not finished",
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
        "Ray instance on this machine)",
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
    _SIGNALS.written()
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
    _SIGNALS.written()
    _note(notes)
    sys.stdout.write(out.read_text())
    print(f"reproduction report: {out} (status: {'complete' if ok else 'failed'})")
    _fail(failures)
    return 0 if ok else 1


def _check_sweep_args(args) -> None:
    """The sweep's arguments that only make sense together (one line naming the argument, exit 2)."""
    if args.resume is None and args.config is None:
        raise ConfigError(f"config: expected a {args.command} config, or --resume RUN_DIR", key="config")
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
                f"--resume: finishes the {args.command} recorded in RUN_DIR as it was started; expected no "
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


def _backend(args):
    """The backend that ``--backend`` names (``local`` by default); a cluster's address is checked
    as it is made (a second or two), before any config is resolved."""
    if args.backend == "ray":
        from .ray_backend import RayBackend

        return RayBackend(
            address=args.address, cpus_per_task=args.cpus_per_task, max_retries=args.max_retries
        )
    from .sweep import LocalBackend

    return LocalBackend(progress=not args.no_progress)


def _cmd_sweep(args) -> int:
    from .allocator import retain_freed_memory
    from .sweep import failure_lines, load_sweep, resume_sweep, run_sweep

    _check_sweep_args(args)
    opts = _options(args)
    backend = _backend(args)
    if args.resume is not None:
        retain_freed_memory()
        res = resume_sweep(
            args.resume, progress=not args.no_progress, max_memory=opts["max_memory"], backend=backend
        )
    else:
        path = Path(args.config)
        sw, points = load_sweep(path, args.overrides)
        retain_freed_memory()  # an application entry point: keep freed memory for the big batched steps
        res = run_sweep(
            sw,
            points,
            out_dir=args.out,
            base_dir=path.resolve().parent,
            progress=not args.no_progress,
            raw_text=path.read_text(),
            backend=backend,
            **opts,
        )
    _SIGNALS.written()
    with open(res.run_dir / "points.md") as fh:
        shutil.copyfileobj(fh, sys.stdout)
    failed = res.failed
    print(
        f"sweep directory: {res.run_dir} ({len(res.points)} points, {res.results} results from "
        f"{res.solves} distinct solves, {len(failed)} failed; status: {'failed' if failed else 'complete'})"
    )
    for line in failure_lines(res.sw, failed):
        print(line, file=sys.stderr)
    return 1 if failed else 0


def _cmd_study(args) -> int:
    from .allocator import retain_freed_memory
    from .study import load_study, resume_study, run_study, study_lines

    _check_sweep_args(args)
    opts = _options(args)
    backend = _backend(args)
    retain_freed_memory()
    if args.resume is not None:
        res = resume_study(
            args.resume, progress=not args.no_progress, max_memory=opts["max_memory"], backend=backend
        )
    else:
        path = Path(args.config)
        spec, sw, points = load_study(path, args.overrides)
        res = run_study(
            spec,
            sw,
            points,
            out_dir=args.out,
            base_dir=path.resolve().parent,
            progress=not args.no_progress,
            raw_text=path.read_text(),
            backend=backend,
            **opts,
        )
    _SIGNALS.written()
    sys.stdout.write((res.run_dir / "study.md").read_text())
    out, err = study_lines(res)
    print(out)
    for line in err:
        print(line, file=sys.stderr)
    return 0 if res.ok else 1


def _cmd_status(args) -> int:
    from .rundir import read_status

    print(read_status(args.run_dir).line())
    return 0


def _one_line(exc: BaseException, limit: int = 600) -> str:
    """The message of ``exc`` on one line (YAML's errors span several), cut to ``limit`` characters."""
    s = " ".join(str(exc).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


class _Signals:
    """SIGINT and SIGTERM while a command works raise :class:`Interrupted`; once its outputs are
    written and its status is final (:meth:`written`), a signal only says so in a note, so that the
    exit status agrees with ``status.json`` (only printing is left to do)."""

    def __init__(self):
        self.done, self.late = False, []
        signal_received(None)  # a new command: no signal yet

    def handler(self, signum, frame):
        if self.done:
            self.late.append(signal.Signals(signum).name)
            return
        signal_received(signum)  # kept: a library may re-raise it as a plain KeyboardInterrupt
        raise Interrupted(signum)

    def written(self) -> None:
        self.done = True


_SIGNALS = _Signals()


def _interrupted_line(exc: KeyboardInterrupt) -> tuple[str, int]:
    if not isinstance(exc, Interrupted):  # a KeyboardInterrupt re-raised plain, or not of our signals
        exc = Interrupted(interrupt_signal(exc))
    return exc.line(), exc.exit_code


def _leave(code: int, entry: bool) -> int:
    """``code``; but a process whose Ray connection was given up on while Ray's core still pursues
    it ends here and now (``os._exit``, its line said): Ray's teardown of that connection can abort
    the interpreter's exit, which would replace the exit status with SIGABRT."""
    backend = sys.modules.get("mann_torch.runner.ray_backend")
    if entry and backend is not None and backend.connect_abandoned():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _measure(args, argv: list[str], entry: bool) -> int:
    """``bench`` or ``oracle``: SIGINT and SIGTERM end it with one line and 130 or 143 (it writes no
    files; its figures print at the end, so an interrupted one prints none)."""
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        stop = _Signals()
        handlers = {sig: signal.signal(sig, stop.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return {"bench": _cmd_bench, "oracle": _cmd_oracle}[args.command](args, argv)
    except KeyboardInterrupt as exc:
        signum = interrupt_signal(exc)
        name = signal.Signals(signum).name
        print(f"mann-torch {args.command}: interrupted ({name}); nothing is printed or kept", file=sys.stderr)
        return _leave(128 + signum, entry)
    finally:
        for sig, h in handlers.items():
            if not entry:
                signal.signal(sig, h)


def main(argv: list[str] | None = None) -> int:
    entry = argv is None  # the process's entry point: it exits when main returns
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    if args.command in ("bench", "oracle"):  # measurements: no run directory, nothing kept when stopped
        return _measure(args, argv, entry)
    global _SIGNALS
    _SIGNALS = _Signals()
    handlers = {}
    if threading.current_thread() is threading.main_thread():  # signals can be caught there only
        handlers = {sig: signal.signal(sig, _SIGNALS.handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = {
            "run": _cmd_run,
            "reproduce": _cmd_reproduce,
            "sweep": _cmd_sweep,
            "study": _cmd_study,
            "status": _cmd_status,
        }[args.command](args)
        for name in _SIGNALS.late:
            print(
                f"mann-torch: note: {name} arrived after the outputs were written and the status made final; "
                "the exit status is the command's",
                file=sys.stderr,
            )
        return code
    except ConfigError as exc:
        print(f"mann-torch: error: {_one_line(exc)}", file=sys.stderr)
        return _leave(2, entry)
    except KeyboardInterrupt as exc:
        line, code = _interrupted_line(exc)
        print(line, file=sys.stderr)
        return _leave(code, entry)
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
        _SIGNALS.written()  # a signal from here on changes nothing: say so, keep the exit status
        for sig, h in handlers.items():
            if not entry:  # called in a process that goes on (a test, a script): its handlers back
                signal.signal(sig, h)


if __name__ == "__main__":
    raise SystemExit(main())

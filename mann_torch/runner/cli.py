"""The ``mann-torch`` command: ``run``, ``reproduce``, ``sweep`` and ``bench``.

A user's mistake (bad config, bad override, missing file) exits with status 2 and one
line on stderr naming the key; a run in which a controller diverged exits with status 1
after writing everything it solved.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ConfigError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mann-torch", description="Backstepping MANN adaptive control experiments."
    )
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run one YAML experiment config")
    r.add_argument("config", help="path to a YAML config (see configs/)")
    r.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a config value (repeatable), e.g. --set constants.K=30",
    )
    r.add_argument("--out", default=None, help="output folder for the run directory (default: output.dir)")
    r.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    rp = sub.add_parser("reproduce", help="run the paper's three scenarios and write the reproduction tables")
    rp.add_argument(
        "--configs", default="configs", help="folder with scenario1.yaml, scenario2.yaml, scenario3.yaml"
    )
    rp.add_argument("--out", default="runs", help="output folder")
    rp.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE")
    rp.add_argument("--no-progress", action="store_true")

    s = sub.add_parser("sweep", help="run a parameter sweep as batched solves")
    s.add_argument("config")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE")
    s.add_argument("--out", default=None)
    s.add_argument("--no-progress", action="store_true")

    b = sub.add_parser("bench", help="benchmark torch against the SciPy implementation", add_help=False)
    b.add_argument("bench_args", nargs=argparse.REMAINDER)
    return p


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
    )
    sys.stdout.write((res.run_dir / "table.md").read_text())
    print(f"run directory: {res.run_dir}")
    for name, m in res.metrics["controllers"].items():
        if m["status"] != "ok":
            print(f"mann-torch: controller {name!r} failed: {m['message']}", file=sys.stderr)
    return 0 if res.ok else 1


def _cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    out = reproduce(
        Path(args.configs), Path(args.out), overrides=args.overrides, progress=not args.no_progress
    )
    sys.stdout.write(out.read_text())
    print(f"reproduction report: {out}")
    return 0


def _cmd_sweep(args) -> int:
    from .sweep import run_sweep_cli

    return run_sweep_cli(args)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "bench":
        from .bench import main as bench_main

        return bench_main(argv[1:])
    args = _parser().parse_args(argv)
    try:
        return {"run": _cmd_run, "reproduce": _cmd_reproduce, "sweep": _cmd_sweep}[args.command](args)
    except ConfigError as exc:
        print(f"mann-torch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mann-torch: interrupted; files already written are complete", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

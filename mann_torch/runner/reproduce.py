"""Reproduce the paper's Section 5: run the three scenario configs and write one report."""

from __future__ import annotations

import contextlib
import signal
from pathlib import Path

from ..errors import ConfigError, OutputError
from ..outputs.report import settling_table
from .config import load_config
from .experiment import AUTO, prepare_experiment, run_experiment
from .rundir import Interrupted, RunDir, atomic_write_text

__all__ = ["reproduce", "SCENARIO_FILES"]

SCENARIO_FILES = ("scenario1.yaml", "scenario2.yaml", "scenario3.yaml")


def reproduce(
    configs: Path,
    out: Path,
    *,
    overrides: list[str] | None = None,
    progress: bool = True,
    allow_import: tuple[str, ...] = (),
    max_memory=AUTO,
) -> tuple[Path, bool, list[str], list[str]]:
    """Run ``configs/scenario{1,2,3}.yaml`` into ``out/reproduction-<stamp>/``.

    ``out`` is the folder for the reproduction's directory (the CLI's default is ``runs``); the
    scenario configs' ``output.dir`` is not used. Each scenario gets its own run directory inside;
    ``reproduction.md`` collects their tables (ours beside the paper's, with every ablation in the
    config) and is rewritten after each scenario, so an interrupted reproduction keeps the
    scenarios it finished. One that does not finish (interrupted, or stopped by an error) opens
    with a banner saying so, naming the scenarios missing and why (:func:`_unfinished_banner`), so
    it never reads as complete. All three configs are checked
    (:func:`~mann_torch.runner.experiment.prepare_experiment`) before any is solved.

    Returns
    -------
    ``(report path, ok, notes, failures)``: ``ok`` is false when a controller or output of any
    scenario failed; ``failures`` has one line each, prefixed with the scenario's name.
    """
    paths = [configs / f for f in SCENARIO_FILES]
    for p in paths:
        if not p.is_file():
            raise ConfigError(
                f"--configs: expected {p} to exist (the paper's scenario configs)", key="configs"
            )
    cfgs = [_load(p, overrides) for p in paths]
    for p, cfg in zip(paths, cfgs):  # everything checkable, before solving any
        prepare_experiment(cfg, base_dir=p.parent, allow_import=allow_import, max_memory=max_memory)
    rd = RunDir.create(out, "reproduction", "reproduce", len(cfgs), key="--out")
    root, status = rd.path, rd.status
    report = root / "reproduction.md"
    parts = ["# Reproduction of the paper's Section 5\n"]
    notes: list[str] = []
    failures: list[str] = []
    try:
        for p, cfg in zip(paths, cfgs):
            res = run_experiment(
                cfg,
                out_dir=root,
                base_dir=p.parent,
                progress=progress,
                allow_import=allow_import,
                max_memory=max_memory,
                out_key="--out",
            )
            notes += [f"{cfg.name}: {n}" for n in res.metrics.get("notes", [])]
            failures += [f"{cfg.name}: {f}" for f in res.failures]
            paper = cfg.paper.settling_times if cfg.paper else None
            parts.append(
                f"## {cfg.name}\n\n{cfg.description}\n\nRun directory: `{res.run_dir.name}` "
                f"(status: {res.metrics['status']})\n\n"
                + settling_table(
                    res.metrics, baseline=cfg.baseline(res.metrics["controllers"]) or "nn", paper=paper
                )
            )
            atomic_write_text(report, "\n".join(parts))
            status.update(done=len(parts) - 1)
    except KeyboardInterrupt as exc:
        done = len(parts) - 1
        summary = f"{done} of {len(cfgs)} scenarios finished (in reproduction.md)"
        if isinstance(exc, Interrupted) and exc.run_dir is not None:
            summary += f"; {exc.run_dir.name}: {exc.summary}"
        name = getattr(exc, "reason", None) or signal.Signals(getattr(exc, "signum", signal.SIGINT)).name
        _write_unfinished(report, parts, cfgs, "interrupted", f"interrupted ({name})", exc)
        raise rd.interrupt(exc, summary) from None
    except Exception as exc:  # an output error or a defect: the directory must not stay "running"
        why = " ".join(f"{type(exc).__name__}: {exc}".split())[:400]
        _write_unfinished(report, parts, cfgs, "failed", f"stopped by an error ({why})", exc)
        rd.defect(exc)
        raise
    ok = not failures
    status.update("complete" if ok else "failed", message="" if ok else f"{len(failures)} failure(s)")
    return report, ok, notes, failures


def _load(path: Path, overrides):
    """:func:`load_config` of one scenario file; its error names the file (three files share keys)."""
    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        raise ConfigError(f"{path.name}: {exc}", key=exc.key) from None


def _unfinished_banner(status: str, cfgs: list, done: int, why: str, exc: BaseException) -> str:
    """The banner of a ``reproduction.md`` that did not finish: its ``status``, how many scenarios
    are in it, and each missing one with why (the one that was running when ``why`` happened,
    with its run directory when known, then those not started)."""
    missing = [cfg.name for cfg in cfgs[done:]]
    head = f"{done} of {len(cfgs)} scenarios finished; " + (
        f"missing: {', '.join(missing)}" if missing else f"{why} before the run's end"
    )
    lines = [f"**Run status: {status}** ({head})\n"]
    if missing:
        line = f"- {missing[0]}: {why} while it ran"
        run_dir = getattr(exc, "run_dir", None)
        if run_dir is not None:
            line += f"; its run directory `{run_dir.name}`"
            line += f": {exc.summary}" if getattr(exc, "summary", "") else ""
        lines.append(line)
        lines += [f"- {name}: not started" for name in missing[1:]]
    return "\n".join(lines) + "\n\nstatus.json has the run's status.\n"


def _write_unfinished(
    report: Path, parts: list[str], cfgs: list, status: str, why: str, exc: BaseException
) -> None:
    """Rewrite ``report`` with the scenarios finished under :func:`_unfinished_banner`; a write that
    fails (a full disk, which may be what stopped the run) leaves the report as it was, and
    ``status.json`` still says the run did not finish."""
    banner = _unfinished_banner(status, cfgs, len(parts) - 1, why, exc)
    with contextlib.suppress(OutputError, OSError):
        atomic_write_text(report, "\n".join([parts[0], banner, *parts[1:]]))

"""Reproduce the paper's Section 5: run the three scenario configs and write one report."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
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

    Each scenario gets its own run directory inside; ``reproduction.md`` collects their tables
    (ours beside the paper's, with every ablation in the config) and is rewritten after each
    scenario, so an interrupted reproduction keeps the scenarios it finished. All three configs
    are checked (:func:`~mann_torch.runner.experiment.prepare_experiment`) before any is solved.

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
    cfgs = [load_config(p, overrides) for p in paths]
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
        raise rd.interrupt(exc, summary) from None
    except Exception as exc:  # an output error or a defect: the directory must not stay "running"
        rd.defect(exc)
        raise
    ok = not failures
    status.update("complete" if ok else "failed", message="" if ok else f"{len(failures)} failure(s)")
    return report, ok, notes, failures

"""Reproduce the paper's Section 5: run the three scenario configs and write one report."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from ..outputs.report import settling_table
from .config import load_config
from .experiment import atomic_write_text, new_run_dir, run_experiment

__all__ = ["reproduce", "SCENARIO_FILES"]

SCENARIO_FILES = ("scenario1.yaml", "scenario2.yaml", "scenario3.yaml")


def reproduce(configs: Path, out: Path, *, overrides: list[str] | None = None, progress: bool = True) -> Path:
    """Run ``configs/scenario{1,2,3}.yaml`` into ``out/reproduction-<stamp>/`` and return the report path.

    Each scenario gets its own run directory inside; ``reproduction.md`` collects their tables
    (ours beside the paper's, with every ablation in the config).
    """
    paths = [configs / f for f in SCENARIO_FILES]
    for p in paths:
        if not p.is_file():
            raise ConfigError(
                f"--configs: expected {p} to exist (the paper's scenario configs)", key="configs"
            )
    cfgs = [load_config(p, overrides) for p in paths]  # validate all before solving any
    root = new_run_dir(out, "reproduction")
    parts = ["# Reproduction of the paper's Section 5\n"]
    for p, cfg in zip(paths, cfgs):
        res = run_experiment(cfg, out_dir=root, base_dir=p.parent, progress=progress)
        paper = cfg.paper.settling_times if cfg.paper else None
        parts.append(
            f"## {cfg.name}\n\n{cfg.description}\n\nRun directory: `{res.run_dir.name}`\n\n"
            + settling_table(res.metrics, baseline="nn", paper=paper)
        )
    report = root / "reproduction.md"
    atomic_write_text(report, "\n".join(parts))
    return report

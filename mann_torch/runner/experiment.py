"""Run a validated config: solve every controller and write a run directory.

The run directory (never an existing one) holds ``config.yaml`` (the resolved config),
``metrics.json``, ``table.md``, ``trajectory_<controller>.npz``, ``tensorboard/`` (one run
per controller) and ``figures/*.png``. JSON and arrays are written to a temporary file and
renamed, so an interrupted run never leaves a half-written ``metrics.json``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SimulationError
from ..outputs.metrics import change_metrics
from ..outputs.report import settling_table
from ..solve.simulate import simulate
from ..solve.trajectory import Trajectory
from .builders import build_loop
from .config import ExperimentConfig, dump_config

__all__ = ["RunResult", "run_experiment", "new_run_dir", "atomic_write_text", "band_of"]


@dataclass
class RunResult:
    """What a run produced: its directory, the metrics mapping and each controller's trajectory."""

    run_dir: Path
    metrics: dict
    trajectories: dict[str, Trajectory] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(m["status"] == "ok" for m in self.metrics["controllers"].values())


def new_run_dir(root: str | Path, name: str) -> Path:
    """Create and return a fresh directory ``root/name-YYYYmmdd-HHMMSS[-k]`` (never an existing one)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for k in range(1, 10_000):
        p = root / (f"{name}-{stamp}" + (f"-{k}" if k > 1 else ""))
        try:
            p.mkdir()
            return p
        except FileExistsError:
            continue
    raise RuntimeError(f"could not create a new run directory under {root}")


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def band_of(cfg: ExperimentConfig, traj: Trajectory) -> float:
    """The absolute settling band: ``band * max|y_d|`` over the horizon if relative, else ``band``."""
    if cfg.settling.relative:
        return float(cfg.settling.band * traj.y_d.abs().max())
    return float(cfg.settling.band)


class _Progress:
    """A tqdm bar over simulated time (off when not on a terminal, or when asked)."""

    def __init__(self, enabled: bool, total: float, desc: str):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=round(total, 6),
                desc=desc,
                unit="s sim",
                disable=None,
                leave=False,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| t = {n:.2f}/{total:g} s [{elapsed}<{remaining}]",
            )
        self.last = 0.0

    def __call__(self, t: float, t_end: float) -> None:
        if self.bar is not None:
            self.bar.update(round(t - self.last, 6))
            self.last = t

    def close(self):
        if self.bar is not None:
            self.bar.close()


def solve_controller(cfg: ExperimentConfig, name: str, loop, x0, *, progress: bool = False):
    """Solve one controller's closed loop; returns ``(trajectory or None, status dict)``."""
    bar = _Progress(progress, cfg.horizon, name)
    try:
        traj = simulate(loop, x0, (0.0, cfg.horizon), progress=bar, **cfg.solver.simulate_kwargs())
        return traj, {"status": "ok"}
    except SimulationError as exc:
        return exc.trajectory, {
            "status": "failed",
            "message": str(exc),
            "t_bad": exc.t_bad,
            "component": exc.component,
        }
    finally:
        bar.close()


def controller_metrics(cfg: ExperimentConfig, traj: Trajectory, status: dict) -> dict:
    m: dict[str, Any] = dict(status)
    if traj is not None and status["status"] == "ok":
        band = band_of(cfg, traj)
        t = traj.t.numpy()
        e1 = traj.e[:, 0].numpy()
        m["changes"] = [c.as_dict() for c in change_metrics(t, e1, traj.change_times, band, cfg.horizon)]
        m["final_abs_error"] = float(abs(e1[-1]))
        m["peak_abs_error"] = float(np.nanmax(np.abs(e1)))
        m["band"] = band
    if traj is not None:
        m["nfe"] = int(traj.nfe)
        m["solve_time_s"] = float(traj.solve_time_s)
    return m


def run_experiment(
    cfg: ExperimentConfig,
    *,
    out_dir: str | Path | None = None,
    base_dir: Path | None = None,
    progress: bool | None = None,
) -> RunResult:
    """Solve every controller of ``cfg`` and write a new run directory under ``out_dir`` (default ``cfg.output.dir``).

    Every controller is built before anything is written, so a bad weights file or plant
    factory fails with a :class:`ConfigError` and no run directory.
    """
    loops = {name: build_loop(cfg, name, base_dir=base_dir) for name in cfg.controllers}
    run_dir = new_run_dir(out_dir if out_dir is not None else cfg.output.dir, cfg.name)
    atomic_write_text(run_dir / "config.yaml", dump_config(cfg))
    progress = cfg.output.progress if progress is None else progress
    trajs: dict[str, Trajectory] = {}
    ctrl_metrics: dict[str, dict] = {}
    change_times: list[float] = []
    band = None
    for name, spec in cfg.controllers.items():
        traj, status = solve_controller(cfg, name, *loops[name], progress=progress)
        m = controller_metrics(cfg, traj, status)
        if spec.label:
            m["label"] = spec.label
        ctrl_metrics[name] = m
        if traj is not None:
            trajs[name] = traj
            change_times = traj.change_times
            band = m.get("band", band)
            if cfg.output.save_trajectory:
                _atomic_savez(run_dir / f"trajectory_{name}.npz", traj.as_numpy())
    metrics = {
        "experiment": cfg.name,
        "horizon": cfg.horizon,
        "change_times": change_times,
        "band": band,
        "controllers": ctrl_metrics,
    }
    if cfg.paper is not None:
        metrics["paper"] = {"settling_times": cfg.paper.settling_times}
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=2))
    paper = cfg.paper.settling_times if cfg.paper else None
    baseline = "nn" if "nn" in ctrl_metrics else next(iter(ctrl_metrics))
    atomic_write_text(
        run_dir / "table.md",
        f"# {cfg.name}\n\n{cfg.description}\n\n" + settling_table(metrics, baseline=baseline, paper=paper),
    )
    ok = {k: v for k, v in trajs.items() if ctrl_metrics[k]["status"] == "ok"}
    if cfg.output.tensorboard and ok:
        from ..outputs.tensorboard import write_tensorboard

        consts = {k: cfg.constants_for(k) for k in ok}
        c_w = {k: consts[k]["c_w"] for k in ok}
        hparams = {k: {"memory": cfg.controllers[k].memory, **consts[k]} for k in ok}
        final = {k: _scalar_metrics(ctrl_metrics[k]) for k in ok}
        write_tensorboard(
            run_dir / "tensorboard",
            ok,
            c_w=c_w,
            hparams=hparams,
            metrics=final,
            max_points=cfg.output.max_points,
        )
    if cfg.output.figures and ok:
        _figures(cfg, ok, run_dir / "figures", change_times, band)
    return RunResult(run_dir, metrics, trajs)


def _scalar_metrics(m: dict) -> dict[str, float | None]:
    out = {"final_abs_error": m["final_abs_error"], "peak_abs_error": m["peak_abs_error"]}
    for c in m["changes"]:  # None (not settled) is written as NaN by write_tensorboard
        out[f"settling_time_{c['index']}"] = c["settling_time"]
    return out


def _figures(cfg: ExperimentConfig, trajs: dict[str, Trajectory], fig_dir: Path, change_times, band) -> None:
    from ..outputs.plots import plot_error_log, plot_memory, plot_response

    fig_dir.mkdir(exist_ok=True)
    plot_response(trajs, change_times, fig_dir / "response.png")
    plot_error_log(trajs, change_times, fig_dir / "error_log.png", band=band)
    if change_times:
        t_mem = change_times[2] if len(change_times) >= 3 else change_times[-1]
        c_ws = {k: cfg.constants_for(k)["c_w"] for k in trajs}
        for name, traj in trajs.items():
            if traj.M_r and traj.M_r[0] is not None and cfg.controllers[name].memory == "dynamic":
                c_w = c_ws[name]
                if c_w > 0:
                    # the paper's bottom rows: q of the controllers without a written memory (c_w = 0, NN)
                    compare = {
                        k: v
                        for k, v in trajs.items()
                        if k != name
                        and (cfg.controllers[k].memory == "off" or c_ws[k] == 0)
                        and v.q
                        and v.q[0] is not None
                    }
                    plot_memory(
                        traj,
                        t_mem,
                        fig_dir / f"memory_{name}.png",
                        c_w=c_w,
                        compare=compare or None,
                        label=name,
                    )

"""Config → modules: the plant, reference, change schedule and controllers of an experiment."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import torch

from ..changes import Change, ChangeSchedule, paper_scenario
from ..closed_loop import ClosedLoop
from ..controller import BacksteppingMANN
from ..errors import ConfigError, MannError
from ..plants import PaperPlant, StrictFeedbackPlant
from ..references import Constant, Reference, Sinusoid, SmoothStep
from .config import ExperimentConfig, ScenarioSpec

__all__ = [
    "build_plant",
    "build_reference",
    "build_changes",
    "build_controller",
    "build_loop",
    "load_weights_file",
]


def _import_factory(factory: str, base_dir: Path | None):
    """Import ``module:function``, looking also in the working directory and the config's folder."""
    mod_name, fn_name = factory.split(":")
    extra = [str(p) for p in (Path.cwd(), base_dir) if p is not None and str(p) not in sys.path]
    sys.path[:0] = extra
    try:
        return getattr(importlib.import_module(mod_name), fn_name)
    finally:
        for p in extra:
            sys.path.remove(p)


def build_plant(cfg: ExperimentConfig, base_dir: Path | None = None) -> StrictFeedbackPlant:
    spec = cfg.plant
    if spec.factory is not None:
        try:
            fn = _import_factory(spec.factory, base_dir)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(
                f"plant.factory: could not import {spec.factory!r} ({exc})", key="plant.factory"
            ) from None
        try:
            plant = fn(**spec.params)
        except MannError as exc:
            raise ConfigError(
                f"plant.factory: {spec.factory}(**plant.params) failed: {exc}", key="plant.factory"
            ) from None
        except TypeError as exc:
            raise ConfigError(
                f"plant.params: {spec.factory} rejected the parameters {spec.params}: {exc}",
                key="plant.params",
            ) from None
        if not isinstance(plant, StrictFeedbackPlant):
            raise ConfigError(
                f"plant.factory: expected {spec.factory} to return a StrictFeedbackPlant, got {type(plant).__name__}",
                key="plant.factory",
            )
        return plant
    allowed = {"n", "a", "b"}
    unknown = set(spec.params) - allowed
    if unknown:
        key = sorted(unknown)[0]
        raise ConfigError(
            f"plant.params.{key}: unknown parameter of the paper plant (expected n, a, b)",
            key=f"plant.params.{key}",
        )
    try:
        return PaperPlant(**spec.params)
    except MannError as exc:
        raise ConfigError(
            f"plant.params: {exc}", key=f"plant.params.{getattr(exc, 'key', '') or ''}".rstrip(".")
        ) from None


def build_reference(cfg: ExperimentConfig) -> Reference:
    r = cfg.reference
    if r.kind == "constant":
        return Constant(r.value)
    if r.kind == "sinusoid":
        return Sinusoid(r.amplitude, r.omega, r.phase, r.offset)
    return SmoothStep(r.start, r.end, r.t0, r.tau)


def build_changes(cfg: ExperimentConfig, n: int) -> ChangeSchedule:
    if isinstance(cfg.changes, ScenarioSpec):
        sched = paper_scenario(cfg.changes.scenario)
    else:
        sched = ChangeSchedule(
            [Change(c.t, c.kind, c.value, tuple(c.components) if c.components else None) for c in cfg.changes]
        )
    for i, c in enumerate(sched.changes):
        if c.components and max(c.components) > n:
            raise ConfigError(
                f"changes.{i}.components: expected indices in 1..{n} (the plant's order), got {list(c.components)}",
                key=f"changes.{i}.components",
            )
    return sched


def load_weights_file(path: str | Path, key: str) -> dict[str, torch.Tensor]:
    """Arrays ``W_hat_k, V_hat_k, mu_k`` from an ``.npz`` file (shapes are checked by the controller)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{key}: expected an existing .npz file, got {str(path)!r} (not found)", key=key)
    try:
        with np.load(p) as data:
            return {name: torch.as_tensor(data[name], dtype=torch.float64) for name in data.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{key}: could not read {str(path)!r} as .npz ({exc})", key=key) from None


def build_controller(
    cfg: ExperimentConfig, name: str, n: int, *, base_dir: Path | None = None
) -> BacksteppingMANN:
    c = cfg.constants_for(name)
    w = cfg.weights_for(name)
    wkey = (
        f"controllers.{name}.initial_weights.file"
        if cfg.controllers[name].initial_weights
        else "initial_weights.file"
    )
    kwargs = dict(
        N=c["N"],
        n_s=c["n_s"],
        memory=cfg.controllers[name].memory,
        K=c["K"],
        k_z=c["k_z"],
        C_w=c["C_w"],
        C_v=c["C_v"],
        kappa=c["kappa"],
        c_w=c["c_w"],
        init=w.scheme,
        init_scale=w.scale,
        mu_init=w.mu_scheme,
        seed=w.seed,
    )
    if w.file is not None:
        path = Path(w.file)
        if not path.is_absolute() and base_dir is not None and not path.exists():
            path = base_dir / path
        kwargs["weights"] = load_weights_file(path, wkey)
    try:
        return BacksteppingMANN(n, **kwargs)
    except MannError as exc:
        key = wkey if w.file else f"controllers.{name}"
        raise ConfigError(f"{key}: {exc}", key=key) from None


def build_loop(
    cfg: ExperimentConfig, name: str, *, base_dir: Path | None = None
) -> tuple[ClosedLoop, torch.Tensor]:
    """The closed loop of controller ``name`` and the initial state ``x0`` ``(n,)``."""
    plant = build_plant(cfg, base_dir)
    n = plant.n
    if cfg.initial_state is not None and len(cfg.initial_state) != n:
        raise ConfigError(
            f"initial_state: expected {n} values (the plant's order), got {len(cfg.initial_state)}",
            key="initial_state",
        )
    x0 = torch.tensor(cfg.initial_state if cfg.initial_state is not None else [0.0] * n, dtype=torch.float64)
    ctrl = build_controller(cfg, name, n, base_dir=base_dir)
    return ClosedLoop(plant, ctrl, build_reference(cfg), build_changes(cfg, n)), x0

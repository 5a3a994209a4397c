"""Config → modules: the plant, reference, change schedule and controllers of an experiment."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch

from ..changes import Change, ChangeSchedule, paper_scenario, regime_cycle
from ..closed_loop import ClosedLoop
from ..controller import BacksteppingMANN
from ..errors import ConfigError, MannError
from ..noise import BandLimitedNoise
from ..plants import PaperPlant, StrictFeedbackPlant
from ..references import Constant, Reference, Sinusoid, SmoothStep
from .config import ExperimentConfig, RegimeSpec, ScenarioSpec
from .imports import call_factory, import_factory

__all__ = [
    "factory_folders",
    "check_plant_at",
    "build_plant",
    "build_reference",
    "build_changes",
    "build_controller",
    "build_noise",
    "build_initial_state",
    "build_device",
    "build_loop",
    "build_loops",
    "load_weights_file",
    "weights_path",
]


def factory_folders(base_dir: Path | None) -> list[Path]:
    """The folders whose modules a config may name as plant factories: the config's own folder
    (``base_dir``) and the working directory (:mod:`mann_torch.runner.imports`)."""
    return [p for p in (base_dir, Path.cwd()) if p is not None]


#: Highest plant order built: the network inputs x_tilde_k hold every earlier network's weights,
#: so the state grows at least as 2^n; past this order it exceeds 2^64 entries.
MAX_ORDER = 64


def build_plant(
    cfg: ExperimentConfig, base_dir: Path | None = None, *, allow_import: tuple[str, ...] = ()
) -> StrictFeedbackPlant:
    """The plant of ``cfg``: the paper's (``plant.name``) or a factory's (``plant.factory``).

    A factory is imported and called under the rules of :mod:`mann_torch.runner.imports`
    (modules from ``base_dir`` or the working directory, plus ``allow_import``).

    Raises
    ------
    ConfigError
        Naming ``plant.factory`` or ``plant.params.<name>``.
    """
    spec = cfg.plant
    if spec.factory is not None:
        fn = import_factory(spec.factory, factory_folders(base_dir), allow_import)
        return call_factory(fn, spec.factory, spec.params)
    allowed = {"n", "a", "b"}
    unknown = set(spec.params) - allowed
    if unknown:
        key = sorted(unknown)[0]
        raise ConfigError(
            f"plant.params.{key}: unknown parameter of the paper plant (expected n, a, b)",
            key=f"plant.params.{key}",
        )
    n = spec.params.get("n", 2)
    if isinstance(n, int) and not isinstance(n, bool) and n > MAX_ORDER:
        raise ConfigError(
            f"plant.params.n: expected an order of at most {MAX_ORDER} (the controller's state grows at "
            f"least as 2^n: x_tilde_k holds every earlier network's weights), got {n}",
            key="plant.params.n",
        )
    for k in ("a", "b"):
        v = spec.params.get(k)
        if isinstance(v, bool) or (v is not None and not isinstance(v, (int, float))):
            raise ConfigError(f"plant.params.{k}: expected a number, got {v!r}", key=f"plant.params.{k}")
    try:
        return PaperPlant(**spec.params)
    except MannError as exc:
        raise ConfigError(
            f"plant.params: {exc}", key=f"plant.params.{getattr(exc, 'key', '') or ''}".rstrip(".")
        ) from None


def check_plant_at(cfg: ExperimentConfig, plant: StrictFeedbackPlant, x0: torch.Tensor) -> None:
    """Probe a factory's plant again with the initial state ``x0`` ``(n,)`` among the probe states
    (:meth:`~mann_torch.StrictFeedbackPlant.check`); a failure names ``plant.factory``."""
    if cfg.plant.factory is None:
        return
    try:
        plant.check(x=x0.unsqueeze(0))
    except MannError as exc:
        raise ConfigError(f"plant.factory: {cfg.plant.factory}: {exc}", key="plant.factory") from None


def build_reference(cfg: ExperimentConfig) -> Reference:
    r = cfg.reference
    if r.kind == "constant":
        return Constant(r.value)
    if r.kind == "sinusoid":
        return Sinusoid(r.amplitude, r.omega, r.phase, r.offset)
    return SmoothStep(r.start, r.end, r.t0, r.tau)


def build_changes(cfg: ExperimentConfig, n: int) -> ChangeSchedule:
    """The change schedule of ``cfg.changes``: a paper scenario, recurring regimes
    (:func:`~mann_torch.changes.regime_cycle` to the horizon) or the explicit list."""
    if isinstance(cfg.changes, ScenarioSpec):
        sched = paper_scenario(cfg.changes.scenario)
    elif isinstance(cfg.changes, RegimeSpec):
        r = cfg.changes
        comps = tuple(r.components) if r.components else None
        if comps and max(comps) > n:
            raise ConfigError(
                f"changes.components: expected indices in 1..{n} (the plant's order), got {list(comps)}",
                key="changes.components",
            )
        width = max((len(lv) for lv in r.regimes if isinstance(lv, list)), default=0)
        if width > n:
            raise ConfigError(
                f"changes.regimes: expected at most {n} values per level (the plant's order), got {width}",
                key="changes.regimes",
            )
        return regime_cycle(r.regimes, r.period, cfg.horizon, kind=r.kind, components=comps, start=r.start)
    else:
        sched = ChangeSchedule(
            [Change(c.t, c.kind, c.value, tuple(c.components) if c.components else None) for c in cfg.changes]
        )
    for i, c in enumerate(sched.changes):
        if c.components and max(c.components) > n:
            raise ConfigError(
                f"changes.{i}.components: expected indices in 1..{n} (the plant's order), got "
                f"{list(c.components)}",
                key=f"changes.{i}.components",
            )
    return sched


def weights_path(file: str, base_dir: Path | None) -> Path:
    """Where a config's ``initial_weights.file`` is read from: as given (absolute, or relative to the
    working directory where it exists there), else relative to the config's folder ``base_dir``."""
    path = Path(file)
    if not path.is_absolute() and base_dir is not None and not path.exists():
        path = base_dir / path
    return path


def load_weights_file(path: str | Path, key: str) -> dict[str, torch.Tensor]:
    """Arrays ``W_hat_k, V_hat_k, mu_k`` from an ``.npz`` file (shapes are checked by the controller).

    The file is read without pickles (``allow_pickle=False``: an ``.npz`` never runs code). Each
    array must be real-valued (integer or floating point) and finite.

    Raises
    ------
    ConfigError
        Naming ``key`` for a missing, unreadable, truncated or non-``.npz`` file, an object,
        string or complex array, or non-finite values (with the first bad index).
    """
    p = Path(path)
    if not p.is_file():
        what = "a directory" if p.is_dir() else "not found"
        raise ConfigError(f"{key}: expected an existing .npz file, got {str(path)!r} ({what})", key=key)
    if not zipfile.is_zipfile(p):
        raise ConfigError(
            f"{key}: {str(path)!r} is not an .npz archive (a zip of named arrays, as numpy.savez writes)",
            key=key,
        )
    out = {}
    try:
        with np.load(p, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ConfigError(
                    f"{key}: expected an .npz archive of named arrays, got a single .npy array in "
                    f"{str(path)!r}",
                    key=key,
                )
            for name in data.files:
                a = data[name]
                if a.dtype == bool or not (
                    np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)
                ):
                    raise ConfigError(
                        f"{key}: array {name!r} in {str(path)!r} has dtype {a.dtype}; expected real numbers",
                        key=key,
                    )
                bad = ~np.isfinite(a)
                if bad.any():
                    where = tuple(int(i) for i in np.argwhere(bad)[0])
                    raise ConfigError(
                        f"{key}: array {name!r} in {str(path)!r} holds non-finite values "
                        f"({a[where]} at index {list(where)})",
                        key=key,
                    )
                out[name] = torch.as_tensor(a, dtype=torch.float64)
    except ConfigError:
        raise
    except Exception as exc:  # truncated zip, pickled object arrays, not an npz at all, I/O errors
        raise ConfigError(
            f"{key}: could not read {str(path)!r} as .npz ({type(exc).__name__}: {exc})", key=key
        ) from None
    return out


def _required_weights(weights: dict, n: int, memory: str, key: str) -> list[str]:
    """Check that ``weights`` gives ``W_hat_k`` and ``V_hat_k`` for every step (the controller
    would draw the missing ones at random); return the notes on what was assumed."""
    missing = [f"{a}_{k}" for k in range(1, n + 1) for a in ("W_hat", "V_hat") if f"{a}_{k}" not in weights]
    if missing:
        raise ConfigError(
            f"{key}: the file lacks {missing} (it has {sorted(weights)}); a weights file gives W_hat_k "
            f"and V_hat_k for every step k = 1..{n}",
            key=key,
        )
    no_mu = [f"mu_{k}" for k in range(1, n + 1) if f"mu_{k}" not in weights]
    if memory == "dynamic" and no_mu:
        return [f"{key}: no {', '.join(no_mu)} in the file: those memories start from mu_scheme"]
    return []


def build_controller(
    cfg: ExperimentConfig, name: str, n: int, *, base_dir: Path | None = None, notes: list | None = None
) -> BacksteppingMANN:
    """Controller ``name`` of ``cfg`` for a plant of order ``n``; what was assumed (a weights file
    without memories) is appended to ``notes``."""
    notes = [] if notes is None else notes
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
        kwargs["weights"] = load_weights_file(weights_path(w.file, base_dir), wkey)
        notes.extend(_required_weights(kwargs["weights"], n, cfg.controllers[name].memory, wkey))
    try:
        return BacksteppingMANN(n, **kwargs)
    except MannError as exc:
        key = wkey if w.file else f"controllers.{name}"
        raise ConfigError(f"{key}: {exc}", key=key) from None


def build_loops(
    cfg: ExperimentConfig,
    names: list[str] | None = None,
    *,
    base_dir: Path | None = None,
    allow_import: tuple[str, ...] = (),
    notes: list | None = None,
    plant: StrictFeedbackPlant | None = None,
) -> dict[str, tuple[ClosedLoop, torch.Tensor]]:
    """The closed loops of controllers ``names`` of ``cfg`` (all by default), each with its initial
    state ``x0`` ``(n,)``: the one way run, sweep and study build loops.

    The controllers share one plant, reference, change schedule and noise (read-only modules), built
    once: ``plant`` when given (already built and probed by the caller), else built here and its
    functions probed at the initial state (:meth:`~mann_torch.StrictFeedbackPlant.check`). What
    was assumed goes to ``notes``. The memory a solve needs is not checked here
    (:func:`~mann_torch.runner.experiment.prepare_experiment` and the sweep do).
    """
    if plant is None:
        plant = build_plant(cfg, base_dir, allow_import=allow_import)
        check_plant_at(cfg, plant, build_initial_state(cfg, plant.n))
    n = plant.n
    x0 = build_initial_state(cfg, n)
    reference, changes, noise = build_reference(cfg), build_changes(cfg, n), build_noise(cfg, n)
    device = build_device(cfg)
    loops = {}
    for name in cfg.controllers if names is None else names:
        ctrl = build_controller(cfg, name, n, base_dir=base_dir, notes=notes)
        loop = ClosedLoop(plant, ctrl, reference, changes, noise=noise)
        loops[name] = (loop.to(device), x0.to(device)) if device.type != "cpu" else (loop, x0.clone())
    return loops


def build_loop(
    cfg: ExperimentConfig,
    name: str,
    *,
    base_dir: Path | None = None,
    allow_import: tuple[str, ...] = (),
    notes: list | None = None,
) -> tuple[ClosedLoop, torch.Tensor]:
    """The closed loop of controller ``name`` and the initial state ``x0`` ``(n,)``
    (:func:`build_loops` of one controller)."""
    return build_loops(cfg, [name], base_dir=base_dir, allow_import=allow_import, notes=notes)[name]


def build_initial_state(cfg: ExperimentConfig, n: int) -> torch.Tensor:
    """``x0`` ``(n,)``: ``cfg.initial_state`` (checked against the plant's order ``n``) or zeros."""
    if cfg.initial_state is not None and len(cfg.initial_state) != n:
        raise ConfigError(
            f"initial_state: expected {n} values (the plant's order), got {len(cfg.initial_state)}",
            key="initial_state",
        )
    return torch.tensor(
        cfg.initial_state if cfg.initial_state is not None else [0.0] * n, dtype=torch.float64
    )


def build_noise(cfg: ExperimentConfig, n: int) -> BandLimitedNoise | None:
    """The measurement noise of ``cfg.noise`` for a plant of order ``n`` (``None`` without)."""
    spec = cfg.noise
    if spec is None:
        return None
    if isinstance(spec.std, list) and len(spec.std) != n:
        raise ConfigError(
            f"noise.std: expected {n} values (the plant's order) or one number, got {len(spec.std)}",
            key="noise.std",
        )
    return BandLimitedNoise(
        spec.std, spec.bandwidth, seed=spec.seed, n_terms=spec.n_terms, spectrum=spec.spectrum, n=n
    )


def build_device(cfg: ExperimentConfig) -> torch.device:
    """``cfg.device`` as a :class:`torch.device`, refused if this machine does not have it."""
    device = torch.device(cfg.device)
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (device.index or 0) >= count:
            raise ConfigError(
                f"device: expected a device this machine has (cpu, or cuda:0..cuda:{count - 1}), "
                f"got {cfg.device!r} ({count} CUDA devices here)"
                if count
                else f"device: expected 'cpu' (this machine has no CUDA device), got {cfg.device!r}",
                key="device",
            )
    elif device.type != "cpu" and not hasattr(torch, device.type):
        raise ConfigError(f"device: expected 'cpu' or 'cuda[:i]', got {cfg.device!r}", key="device")
    elif device.type != "cpu":  # mps, xpu, ...: torch names them, but this build may not support them
        try:
            torch.empty(1, device=device)
        except (RuntimeError, AssertionError, AttributeError):
            raise ConfigError(
                f"device: expected a device this machine's torch supports ('cpu'), got {cfg.device!r} "
                f"(this torch build cannot make a tensor on {device.type!r})",
                key="device",
            ) from None
    return device

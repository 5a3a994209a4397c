"""Experiment configuration: the YAML schema, its loader and ``--set`` overrides.

A config names the plant, the reference, the abrupt changes, the controllers to compare
(each with its own overrides of the design constants), the initial state and weights,
the solver, the horizon, the settling band and the outputs. Keys use the paper's names
(``K``, ``C_w``, ``C_v``, ``kappa``, ``k_z``, ``c_w``, ``N``, ``n_s``). Unknown keys are
errors. Every validation failure becomes a one-line :class:`~mann_torch.ConfigError`
naming the dotted key, what was expected and what was received.
"""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..errors import ConfigError

__all__ = ["ExperimentConfig", "load_config", "parse_config", "apply_overrides", "dump_config", "yaml_load"]


# -- YAML: a safe loader that reads 1e-3 as a float (YAML 1.1 needs a dot: "1.0e-3") ------------
class _Loader(yaml.SafeLoader):
    """SafeLoader with a float resolver that also matches ``1e-3`` (set up below)."""


_FLOAT = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
_Loader.yaml_implicit_resolvers = {
    k: [r for r in v if r[0] != "tag:yaml.org,2002:float"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789."))


def yaml_load(text: str) -> Any:
    """Safe YAML load where ``1e-3`` is a float."""
    return yaml.load(text, Loader=_Loader)


# -- schema -----------------------------------------------------------------------------------
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class PlantSpec(_Strict):
    """``name`` of a built-in plant with ``params``, or ``factory: "module:function"`` returning a StrictFeedbackPlant."""

    name: Literal["paper"] | None = "paper"
    factory: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _one_source(self):
        if self.factory is not None:
            if not re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*", self.factory):
                raise ConfigError(f"expected 'module:function', got {self.factory!r}", key="factory")
            object.__setattr__(self, "name", None)
        return self

    def order(self) -> int | None:
        if self.name == "paper":
            return int(self.params.get("n", 2))
        return None


class ConstantRef(_Strict):
    kind: Literal["constant"] = "constant"
    value: FiniteFloat = 0.1


class SinusoidRef(_Strict):
    kind: Literal["sinusoid"]
    amplitude: FiniteFloat = 0.1
    omega: PositiveFloat = 1.0
    phase: FiniteFloat = 0.0
    offset: FiniteFloat = 0.0


class SmoothStepRef(_Strict):
    kind: Literal["smooth_step"]
    start: FiniteFloat = 0.0
    end: FiniteFloat = 0.1
    t0: FiniteFloat = 5.0
    tau: PositiveFloat = 0.5


ReferenceSpec = Annotated[ConstantRef | SinusoidRef | SmoothStepRef, Field(discriminator="kind")]


class ChangeSpec(_Strict):
    t: NonNegFloat
    kind: Literal["scale", "shift"]
    value: FiniteFloat
    components: list[Annotated[int, Field(ge=1)]] | None = None


class ScenarioSpec(_Strict):
    """One of the paper's scenarios (1, 2, 3) as a preset."""

    scenario: Literal[1, 2, 3]


HiddenUnits = Annotated[
    int, Field(ge=1, le=4096)
]  # bounds shared by Constants and its per-controller overrides
MemorySlots = Annotated[int, Field(ge=1, le=1024)]


class Constants(_Strict):
    """Design constants with the paper's names (Sec. 5 defaults)."""

    K: PositiveFloat = 20.0
    C_w: PositiveFloat = 10.0
    C_v: PositiveFloat = 10.0
    kappa: NonNegFloat = 0.0
    k_z: NonNegFloat = 0.0
    c_w: NonNegFloat = 0.75
    N: HiddenUnits = 6
    n_s: MemorySlots = 1


class WeightsSpec(_Strict):
    """Initial weights: a ``scheme`` with ``seed`` and ``scale``, or an ``.npz`` ``file``
    holding ``W_hat_1, V_hat_1, mu_1, W_hat_2, ...`` in the layouts of DESIGN.md."""

    scheme: Literal["uniform", "normal", "zeros"] = "uniform"
    seed: Annotated[int, Field(ge=0)] = 0
    scale: PositiveFloat = 1.0
    mu_scheme: Literal["uniform", "normal", "zeros"] = "zeros"
    file: str | None = None


class ControllerSpec(_Strict):
    """One controller to compare: a memory mode plus any overrides of the shared constants."""

    memory: Literal["dynamic", "static", "off"] = "dynamic"
    K: PositiveFloat | None = None
    C_w: PositiveFloat | None = None
    C_v: PositiveFloat | None = None
    kappa: NonNegFloat | None = None
    k_z: NonNegFloat | None = None
    c_w: NonNegFloat | None = None
    N: HiddenUnits | None = None
    n_s: MemorySlots | None = None
    initial_weights: WeightsSpec | None = None
    label: str | None = None

    @field_validator("memory", mode="before")
    @classmethod
    def _yaml_off(cls, v):
        # YAML 1.1 reads an unquoted `off` as False
        return "off" if v is False else v


def _default_controllers() -> dict[str, ControllerSpec]:
    return {
        "nn": ControllerSpec(memory="off"),
        "mann": ControllerSpec(memory="dynamic"),
        "mann_cw0": ControllerSpec(memory="dynamic", c_w=0.0),
    }


class SolverSpec(_Strict):
    method: Literal[
        "dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun", "euler", "midpoint", "heun3", "rk4"
    ] = "dopri5"
    rtol: PositiveFloat = 1e-8
    atol: PositiveFloat = 1e-10
    step_size: PositiveFloat | None = None
    dt_out: PositiveFloat = 0.01
    max_segment: PositiveFloat | None = 1.0
    max_abs_state: PositiveFloat = 1e8
    max_nfe: Annotated[int, Field(ge=1)] | None = 100_000
    solver: Literal["torchdiffeq", "fast"] = "torchdiffeq"
    compile: bool = False
    rhs: Literal["auto", "reference", "stacked"] = "auto"

    @model_validator(mode="after")
    def _fixed_needs_step(self):
        if self.solver == "fast" and self.method != "dopri5":
            raise ConfigError(
                f"solver 'fast' implements dopri5 only, got method {self.method!r}", key="method"
            )
        if self.compile and self.solver != "fast":
            raise ConfigError("only solver 'fast' can be compiled; set solver: fast", key="compile")
        if self.method in ("euler", "midpoint", "heun3", "rk4") and self.step_size is None:
            raise ConfigError(
                f"method {self.method!r} is fixed-step and needs step_size > 0, got None", key="step_size"
            )
        return self

    def simulate_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`~mann_torch.simulate` that this section sets (every field)."""
        return dict(
            dt_out=self.dt_out,
            method=self.method,
            rtol=self.rtol,
            atol=self.atol,
            step_size=self.step_size,
            max_segment=self.max_segment,
            max_abs_state=self.max_abs_state,
            max_nfe=self.max_nfe,
            solver=self.solver,
            compile=self.compile,
            rhs=self.rhs,
        )


class SettlingSpec(_Strict):
    """Settling band: ``|e_1| <= band * max|y_d|`` if ``relative`` else ``|e_1| <= band``."""

    band: PositiveFloat = 1e-3
    relative: bool = True


class OutputSpec(_Strict):
    dir: str = "runs"
    tensorboard: bool = True
    figures: bool = True
    save_trajectory: bool = True
    max_points: Annotated[int, Field(ge=2)] = 1000
    progress: bool = True


class PaperValues(_Strict):
    """Values the paper reports, for side-by-side tables: settling times per change (None where not given)."""

    settling_times: dict[str, list[PositiveFloat | None]] = Field(default_factory=dict)


class ExperimentConfig(_Strict):
    """A whole experiment (see the module docstring)."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$")] = "experiment"
    description: str = ""
    plant: PlantSpec = Field(default_factory=PlantSpec)
    reference: ReferenceSpec = Field(default_factory=ConstantRef)
    changes: ScenarioSpec | list[ChangeSpec] = Field(default_factory=list)
    controllers: dict[str, ControllerSpec] = Field(default_factory=_default_controllers)
    constants: Constants = Field(default_factory=Constants)
    initial_state: list[FiniteFloat] | None = None
    initial_weights: WeightsSpec = Field(default_factory=WeightsSpec)
    solver: SolverSpec = Field(default_factory=SolverSpec)
    horizon: PositiveFloat = 30.0
    settling: SettlingSpec = Field(default_factory=SettlingSpec)
    output: OutputSpec = Field(default_factory=OutputSpec)
    paper: PaperValues | None = None

    @field_validator("controllers")
    @classmethod
    def _nonempty(cls, v):
        if not v:
            raise ConfigError("expected at least one controller, got an empty mapping")
        for name in v:
            if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
                raise ConfigError(
                    f"expected a name of letters, digits, '_', '.', '-', got {name!r}", key=name
                )
        return v

    @model_validator(mode="after")
    def _consistent(self):
        if isinstance(self.changes, list):
            for i, c in enumerate(self.changes):
                if not c.t < self.horizon:
                    raise ConfigError(
                        f"expected a change time in [0, horizon = {self.horizon:g}), got {c.t:g}",
                        key=f"changes.{i}.t",
                    )
        n = self.plant.order()
        if n is not None and self.initial_state is not None and len(self.initial_state) != n:
            raise ConfigError(
                f"expected {n} values (the plant's order), got {len(self.initial_state)}", key="initial_state"
            )
        if self.paper is not None:
            unknown = set(self.paper.settling_times) - set(self.controllers)
            if unknown:
                raise ConfigError(
                    f"expected controller names from {sorted(self.controllers)}, got {sorted(unknown)}",
                    key="paper.settling_times",
                )
        return self

    def constants_for(self, name: str) -> dict[str, Any]:
        """The merged constants of controller ``name`` (shared constants, then its overrides)."""
        spec = self.controllers[name]
        merged = self.constants.model_dump()
        for k in merged:
            v = getattr(spec, k)
            if v is not None:
                merged[k] = v
        return merged

    def weights_for(self, name: str) -> WeightsSpec:
        return self.controllers[name].initial_weights or self.initial_weights


# -- loading ----------------------------------------------------------------------------------
def _format_error(exc: ValidationError) -> ConfigError:
    # the deepest error: inside a union (changes: scenario preset | list) it is the branch the input meant
    err = max(exc.errors(), key=lambda e: len(e["loc"]))
    loc = [
        str(p)
        for p in err["loc"]
        if not (
            isinstance(p, str)
            and p in ("ScenarioSpec", "list[ChangeSpec]", "constant", "sinusoid", "smooth_step")
        )
    ]
    key = ".".join(loc) or "<root>"
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    cause = (err.get("ctx") or {}).get("error")
    more = exc.error_count() - 1
    tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
    if isinstance(cause, ConfigError):
        key = ".".join(loc + ([cause.key] if cause.key else [])) or "<root>"
        return ConfigError(f"{key}: {cause}{tail}", key=key)
    got = err.get("input")
    got_s = repr(got)
    if len(got_s) > 80:
        got_s = got_s[:77] + "..."
    if err["type"] == "extra_forbidden":
        return ConfigError(f"{key}: unknown key (not in the schema){tail}", key=key)
    if err["type"] == "missing":
        return ConfigError(f"{key}: required key is missing{tail}", key=key)
    return ConfigError(f"{key}: {msg}, got {got_s}{tail}", key=key)


def parse_config(data: Any) -> ExperimentConfig:
    """Validate a mapping (as loaded from YAML) into an :class:`ExperimentConfig`.

    Raises
    ------
    ConfigError
        One line naming the dotted key, the expectation and the received value.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"<root>: expected a mapping of config keys, got {type(data).__name__}", key="<root>"
        )
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        raise _format_error(exc) from None


def read_config_file(path: str | Path) -> dict:
    """Read a YAML file into a raw mapping (errors name the file)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(
            f"config: expected an existing YAML file, got {str(path)!r} (not found)", key="config"
        )
    try:
        data = yaml_load(p.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(
            f"config: {p} is not valid YAML{where}: {getattr(exc, 'problem', exc)}", key="config"
        ) from None
    return {} if data is None else data


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``key.path=value`` overrides to a raw mapping (values parsed as YAML scalars/lists; no eval).

    Intermediate mappings are created as needed; list entries are addressed by index
    (``changes.0.value=10``).
    """
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set: expected key.path=value, got {item!r}", key=item)
        path, raw = item.split("=", 1)
        keys = path.strip().split(".")
        if not path.strip() or any(not k for k in keys):
            raise ConfigError(f"--set: expected a dotted key like constants.K, got {path!r}", key=path)
        try:
            value = yaml_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            raise ConfigError(f"{path}: could not parse the value {raw!r} as YAML", key=path) from None
        node: Any = data
        for i, k in enumerate(keys):
            last = i == len(keys) - 1
            if isinstance(node, list):
                if not k.isdigit() or int(k) >= len(node):
                    raise ConfigError(
                        f"{'.'.join(keys[: i + 1])}: expected a list index < {len(node)}, got {k!r}",
                        key=".".join(keys[: i + 1]),
                    )
                k = int(k)
                if last:
                    node[k] = value
                else:
                    node = node[k]
                continue
            if not isinstance(node, dict):
                raise ConfigError(
                    f"{'.'.join(keys[:i])}: expected a mapping to set {k!r} in, got {node!r}",
                    key=".".join(keys[:i]),
                )
            if last:
                node[k] = value
            else:
                if node.get(k) is None:
                    node[k] = {}
                node = node[k]
    return data


def load_config(path: str | Path, overrides: list[str] | None = None) -> ExperimentConfig:
    """Read, override and validate a YAML experiment config."""
    return parse_config(apply_overrides(read_config_file(path), overrides or []))


def dump_config(cfg: ExperimentConfig) -> str:
    """The resolved config as YAML (every default spelled out); reloading it gives the same config."""
    data = cfg.model_dump(mode="json")
    data["controllers"] = {
        k: {kk: vv for kk, vv in v.items() if vv is not None} for k, v in data["controllers"].items()
    }
    return yaml.safe_dump(data, sort_keys=False)

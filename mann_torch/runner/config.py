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
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from ..errors import ConfigError
from ..solve.options import (
    ADAPTIVE_METHODS,
    FIXED_METHODS,
    RHS_CHOICES,
    SOLVERS,
    STEP_CONTROLS,
    check_options,
)

__all__ = [
    "ExperimentConfig",
    "StrictModel",
    "load_config",
    "parse_config",
    "read_config_file",
    "apply_overrides",
    "dump_config",
    "yaml_load",
    "format_validation_error",
    "check_name",
    "Name",
    "Number",
    "StrictBool",
    "Text",
]


# -- YAML: a safe loader that reads 1e-3 as a float (YAML 1.1 needs a dot: "1.0e-3") ------------
#: Largest config file read (bytes): a config is a page of keys, a sweep a few lists.
MAX_CONFIG_BYTES = 4 * 2**20
#: Most nodes a YAML document may expand to, every alias counted each time it is used
#: (an alias "bomb" of nine nested lists of nine expands to 9^9 nodes from a few hundred bytes).
MAX_YAML_NODES = 200_000
#: Deepest nesting of mappings and lists in a YAML document or a ``--set`` key.
MAX_YAML_DEPTH = 64
#: Most switches of a recurring-regime schedule (``horizon / changes.period``): each is a change
#: (a restart of the solver and an output time); the paper's 60 s at 5 s is 12.
MAX_REGIME_SWITCHES = 100_000


class YAMLLimitError(yaml.YAMLError):
    """A YAML document too large or too deep once its aliases are expanded (valid YAML, refused)."""


class _Loader(yaml.SafeLoader):
    """SafeLoader with a float resolver that also matches ``1e-3`` (set up below) and that
    refuses duplicate keys in a mapping (YAML would keep the last one silently)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # '<<' merges: explicit keys override merged ones by design
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node)
                except TypeError:  # an unhashable key: the base class reports it
                    continue
                if first is not key_node:
                    raise yaml.constructor.ConstructorError(
                        None,
                        None,
                        f"duplicate key {key!r} (first at line {first.start_mark.line + 1}); "
                        "YAML would keep only the last value",
                        key_node.start_mark,
                    )
        return super().construct_mapping(node, deep=deep)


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


def _check_expansion(root) -> None:
    """Raise :class:`yaml.YAMLError` if the node graph under ``root`` expands to more than
    ``MAX_YAML_NODES`` nodes, nests deeper than ``MAX_YAML_DEPTH`` or holds a recursive alias.

    Aliases are shared nodes in the composed graph, so the expanded size is counted once per
    distinct node (memoised) and never by building the expansion.
    """
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    on_path: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        kids = []
        if isinstance(node, yaml.MappingNode):
            kids = [n for kv in node.value for n in kv]
        elif isinstance(node, yaml.SequenceNode):
            kids = list(node.value)
        if done:
            on_path.discard(key)
            size[key] = 1 + sum(size[id(k)] for k in kids)
            depth[key] = 1 + max((depth[id(k)] for k in kids), default=0)
            if size[key] > MAX_YAML_NODES:
                raise YAMLLimitError(
                    f"the document expands to more than {MAX_YAML_NODES:,} values (aliases counted "
                    f"each time they are used); refusing to build it"
                )
            if depth[key] > MAX_YAML_DEPTH:
                raise YAMLLimitError(f"mappings and lists nest deeper than {MAX_YAML_DEPTH} levels")
            continue
        if key in size:
            continue
        if key in on_path:
            raise YAMLLimitError("a recursive alias (an anchor used inside itself) expands without end")
        on_path.add(key)
        stack.append((node, True))
        stack.extend((k, False) for k in kids if id(k) not in size)


def yaml_load(text: str) -> Any:
    """Safe YAML load where ``1e-3`` is a float, duplicate keys are errors and the expansion of
    aliases is bounded (``MAX_YAML_NODES``, ``MAX_YAML_DEPTH``).

    Raises
    ------
    yaml.YAMLError
        For invalid YAML, a duplicate key, or a document too large or too deep once expanded.
    """
    loader = _Loader(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:
            raise YAMLLimitError(f"mappings and lists nest deeper than {MAX_YAML_DEPTH} levels") from None
        if node is None:
            return None
        _check_expansion(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()


# -- schema -----------------------------------------------------------------------------------
class StrictModel(BaseModel):
    """A config section: unknown keys are errors, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


def _number(v: Any) -> Any:
    # YAML reads `true` and `yes` as booleans and pydantic would take them as 1.0, and a quoted
    # "20" as 20.0: a number in a config is written as a number
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("expected a number (not a boolean or a string)")
    return v


def _boolean(v: Any) -> Any:
    if not isinstance(v, bool):
        raise ValueError("expected true or false")
    return v


def _text(v: Any) -> Any:
    if not isinstance(v, str):
        raise ValueError("expected a string")
    return v


def _seed(v: int) -> int:
    if not 0 <= v < 2**64:
        raise ValueError("expected an integer in [0, 2**64 - 1] (the range of torch.Generator's seeds)")
    return v


Number = BeforeValidator(_number)
PositiveFloat = Annotated[float, Number, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Number, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Number, Field(allow_inf_nan=False)]
StrictBool = Annotated[bool, BeforeValidator(_boolean)]
Text = Annotated[str, BeforeValidator(_text)]
#: Names become parts of file and directory names (run directories, trajectory files, TensorBoard runs).
NAME_PATTERN = r"^[A-Za-z0-9_.-]+$"
MAX_NAME_LENGTH = 100


def _name(v: Any) -> Any:
    if not isinstance(v, str):
        raise ValueError("expected a string")
    if not re.fullmatch(NAME_PATTERN, v) or v in (".", ".."):
        raise ValueError("expected a name of letters, digits, '_', '.', '-' (it becomes part of file names)")
    if len(v) > MAX_NAME_LENGTH:
        raise ValueError(f"expected a name of at most {MAX_NAME_LENGTH} characters, not {len(v)}")
    return v


Name = Annotated[str, BeforeValidator(_name)]


def check_name(name: str, key: str) -> str:
    """``name`` if it can be one part of a path (letters, digits, ``_ . -``, not ``.`` or ``..``, at
    most ``MAX_NAME_LENGTH`` characters), else a :class:`ConfigError` naming ``key``."""
    if not isinstance(name, str) or not re.fullmatch(NAME_PATTERN, name) or name in (".", ".."):
        raise ConfigError(f"{key}: expected a name of letters, digits, '_', '.', '-', got {name!r}", key=key)
    if len(name) > MAX_NAME_LENGTH:
        raise ConfigError(f"{key}: expected at most {MAX_NAME_LENGTH} characters, got {len(name)}", key=key)
    return name


class PlantSpec(StrictModel):
    """``name`` of a built-in plant with ``params``, or ``factory: "module:function"`` returning a
    StrictFeedbackPlant (called under the rules of :mod:`mann_torch.runner.imports`)."""

    #: built-in plant: ``paper``, Sec. 5: ``f_i`` = a(-``x_i``/2 + ``x_i``^2), ``g_i`` = 1 + b ``x_i``^2
    name: Literal["paper"] | None = "paper"
    #: ``module:function`` returning a StrictFeedbackPlant, called with ``params``
    factory: Text | None = None
    #: keyword arguments of the plant (paper plant: order ``n``, ``a``, ``b``)
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _one_source(self):
        if self.factory is not None:
            if not re.fullmatch(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*", self.factory):
                raise ConfigError(f"expected 'module:function', got {self.factory!r}", key="factory")
            if "name" in self.model_fields_set and self.name is not None:
                raise ConfigError(
                    f"expected either plant.name (a built-in plant) or plant.factory, got both: name "
                    f"{self.name!r} and factory {self.factory!r} (set the whole plant section, or "
                    "plant.name=null)",
                    key="factory",
                )
            object.__setattr__(self, "name", None)
        return self

    def order(self) -> int | None:
        n = self.params.get("n", 2)
        if self.name == "paper" and isinstance(n, int) and not isinstance(n, bool):
            if n < 1:  # named here: the checks that use the order would blame their own keys
                raise ConfigError(f"expected an integer >= 1, got {n}", key="plant.params.n")
            return n
        return None  # a factory's plant, or a bad n that the plant itself reports


class ConstantRef(StrictModel):
    #: a constant reference ``y_d``(t) = ``value``
    kind: Literal["constant"] = "constant"
    #: ``y_d`` (the paper's 0.1)
    value: FiniteFloat = 0.1


class SinusoidRef(StrictModel):
    #: ``y_d``(t) = offset + amplitude sin(omega t + phase)
    kind: Literal["sinusoid"]
    #: amplitude of ``y_d``
    amplitude: FiniteFloat = 0.1
    #: angular frequency (rad/s)
    omega: PositiveFloat = 1.0
    #: phase at t = 0 (rad)
    phase: FiniteFloat = 0.0
    #: mean of ``y_d``
    offset: FiniteFloat = 0.0


class SmoothStepRef(StrictModel):
    #: a smooth step of ``y_d`` from ``start`` to ``end``, centred at ``t0``, width ``tau``
    kind: Literal["smooth_step"]
    #: ``y_d`` before the step
    start: FiniteFloat = 0.0
    #: ``y_d`` after the step
    end: FiniteFloat = 0.1
    #: centre of the step (s)
    t0: FiniteFloat = 5.0
    #: width of the step (s)
    tau: PositiveFloat = 0.5


ReferenceSpec = Annotated[ConstantRef | SinusoidRef | SmoothStepRef, Field(discriminator="kind")]


class ChangeSpec(StrictModel):
    #: time of the abrupt change (s), in [0, horizon)
    t: NonNegFloat
    #: ``scale``: ``f_i`` becomes ``value`` ``f_i``; ``shift``: ``f_i`` + ``value``
    kind: Literal["scale", "shift"]
    #: factor (``scale``) or offset (``shift``) applied from ``t`` on
    value: FiniteFloat
    # null: every f_i; an empty list would read as "none" but was taken as "all": refused
    #: the ``f_i`` changed, 1-based (null: every ``f_i``)
    components: Annotated[list[Annotated[int, Number, Field(ge=1)]], Field(min_length=1)] | None = None


class ScenarioSpec(StrictModel):
    """One of the paper's scenarios (1, 2, 3) as a preset."""

    #: the paper's scenario 1, 2 or 3 (Sec. 5): its changes of f
    scenario: Annotated[Literal[1, 2, 3], Number]


#: A regime's level: one number, or one per ``f_i`` (discriminated, so an error names the form meant).
RegimeLevel = Annotated[
    Annotated[list[FiniteFloat], Field(min_length=1, max_length=64), Tag("list[FiniteFloat]")]
    | Annotated[FiniteFloat, Tag("FiniteFloat")],
    Discriminator(lambda v: "list[FiniteFloat]" if isinstance(v, (list, tuple)) else "FiniteFloat"),
]


class RegimeSpec(StrictModel):
    """Recurring regimes (:func:`~mann_torch.changes.regime_cycle`): ``f_eff = level f`` (``scale``)
    or ``f + level`` (``shift``), the levels in turn, switching every ``period`` seconds to the horizon,
    the first switch at ``start`` (default ``period``). A level is a number, or a list of one value
    per ``f_i`` (``[[20, 1], [1, 20]]``: ``f_1`` and ``f_2`` in turn; then without ``components``)."""

    #: the levels taken in turn: a number, or one value per ``f_i``
    regimes: Annotated[list[RegimeLevel], Field(min_length=2, max_length=64)]
    #: time between switches (s)
    period: PositiveFloat
    #: time of the first switch (s); null: ``period``
    start: PositiveFloat | None = None
    #: ``scale``: ``f_eff`` = level f; ``shift``: ``f_eff`` = f + level
    kind: Literal["scale", "shift"] = "scale"
    #: the ``f_i`` the levels apply to, 1-based (null: every ``f_i``)
    components: Annotated[list[Annotated[int, Number, Field(ge=1)]], Field(min_length=1)] | None = None


def _changes_form(v: Any) -> str | None:
    if isinstance(v, (list, tuple)):
        return "list[ChangeSpec]"
    if isinstance(v, dict):
        return "RegimeSpec" if "regimes" in v else "ScenarioSpec"
    if isinstance(v, (ScenarioSpec, RegimeSpec)):
        return type(v).__name__
    return None


#: ``changes``: a paper scenario preset, recurring regimes, or an explicit list of changes.
ChangesSpec = Annotated[
    Annotated[ScenarioSpec, Tag("ScenarioSpec")]
    | Annotated[RegimeSpec, Tag("RegimeSpec")]
    | Annotated[list[ChangeSpec], Tag("list[ChangeSpec]")],
    Discriminator(
        _changes_form,
        custom_error_type="changes_form",
        custom_error_message="expected a list of changes, {scenario: 1|2|3} or {regimes: [...], period: ...}",
    ),
]


class NoiseSpec(StrictModel):
    """Measurement noise on what the controller sees (:class:`~mann_torch.BandLimitedNoise`):
    ``std`` per state component (one number: the same for all), ``bandwidth`` in Hz."""

    #: standard deviation of the noise on each ``x_i`` (one number: the same for all)
    std: Annotated[
        Annotated[list[NonNegFloat], Field(min_length=1), Tag("list[NonNegFloat]")]
        | Annotated[NonNegFloat, Tag("NonNegFloat")],
        Discriminator(lambda v: "list[NonNegFloat]" if isinstance(v, (list, tuple)) else "NonNegFloat"),
    ]
    #: highest frequency of the noise (Hz)
    bandwidth: PositiveFloat
    #: seed of the noise's random frequencies and phases
    seed: Annotated[int, Number, AfterValidator(_seed)] = 0
    #: number of sinusoids summed to form the noise
    n_terms: Annotated[int, Number, Field(ge=1, le=4096)] = 64
    #: flat: frequencies uniform in (0, bandwidth]; log: log-uniform over three decades below it
    spectrum: Literal["flat", "log"] = "flat"


# bounds shared by Constants and its per-controller overrides
HiddenUnits = Annotated[int, Number, Field(ge=1, le=4096)]
MemorySlots = Annotated[int, Number, Field(ge=1, le=1024)]


class Constants(StrictModel):
    """Design constants with the paper's names (Sec. 5 defaults)."""

    #: gain constant K of the gains ``K_k`` (Sec. 4.2)
    K: PositiveFloat = 20.0
    #: learning rate ``C_w`` of the output weights ``W_hat_i`` (eq. nnupdate)
    C_w: PositiveFloat = 10.0
    #: learning rate ``C_v`` of the input weights ``V_hat_i`` (eq. nnupdate)
    C_v: PositiveFloat = 10.0
    #: leakage kappa of the update laws (eq. nnupdate; the theorem's 1/sqrt(K))
    kappa: NonNegFloat = 0.0
    #: gain ``k_z`` on ||``W_hat_k``|| ||``mu_k``|| in ``K_k`` (the theorem's K)
    k_z: NonNegFloat = 0.0
    #: memory write constant ``c_w`` (eq. memorywrite; 0: memory never written with new input)
    c_w: NonNegFloat = 0.75
    #: hidden units N of every step's network
    N: HiddenUnits = 6
    #: memory slots ``n_s`` of every step's memory ``mu_i`` (N x ``n_s``)
    n_s: MemorySlots = 1


class WeightsSpec(StrictModel):
    """Initial weights: a ``scheme`` with ``seed`` and ``scale``, or an ``.npz`` ``file``
    holding ``W_hat_1, V_hat_1, mu_1, W_hat_2, ...`` in the layouts of ``docs/paper.md``."""

    #: initial ``W_hat_i``, ``V_hat_i``: ``uniform`` (scale U[0, 1)), ``normal`` (scale N(0, 1)), ``zeros``
    scheme: Literal["uniform", "normal", "zeros"] = "uniform"
    #: seed of the one generator that draws ``W_hat_1``, ``V_hat_1``, ``mu_1``, ``W_hat_2``, ... in order
    seed: Annotated[int, Number, AfterValidator(_seed)] = 0
    #: factor of the drawn initial weights
    scale: PositiveFloat = 1.0
    #: initial memories ``mu_i``: the same schemes as ``scheme``
    mu_scheme: Literal["uniform", "normal", "zeros"] = "zeros"
    #: ``.npz`` of initial arrays by name (``W_hat_k``, ``V_hat_k``, ``mu_k``); overrides the scheme
    file: Text | None = None


class ControllerSpec(StrictModel):
    """One controller to compare: a memory mode plus any overrides of the shared constants."""

    #: ``dynamic`` (MANN), ``off`` (plain NN) or ``static`` (ablation ``M_r`` = ``c_w`` q)
    memory: Literal["dynamic", "static", "off"] = "dynamic"
    #: this controller's K (null: ``constants.K``)
    K: PositiveFloat | None = None
    #: this controller's ``C_w`` (null: ``constants.C_w``)
    C_w: PositiveFloat | None = None
    #: this controller's ``C_v`` (null: ``constants.C_v``)
    C_v: PositiveFloat | None = None
    #: this controller's kappa (null: ``constants.kappa``)
    kappa: NonNegFloat | None = None
    #: this controller's ``k_z`` (null: ``constants.k_z``)
    k_z: NonNegFloat | None = None
    #: this controller's ``c_w`` (null: ``constants.c_w``)
    c_w: NonNegFloat | None = None
    #: this controller's N (null: ``constants.N``)
    N: HiddenUnits | None = None
    #: this controller's ``n_s`` (null: ``constants.n_s``)
    n_s: MemorySlots | None = None
    #: keys of ``initial_weights`` for this controller (over the shared ones)
    initial_weights: WeightsSpec | None = None
    #: name in tables and figure legends (null: the controller's key)
    label: Text | None = None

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


class SolverSpec(StrictModel):
    """The options of :func:`~mann_torch.simulate` a config sets: the same names, the same choices
    (taken from :mod:`mann_torch.solve.options`, the one registry of methods, solvers and step
    controls) and the same checks (:func:`~mann_torch.solve.options.check_options` runs on them), so
    a config accepts exactly the options ``simulate`` accepts. Only ``record`` (the runner's record
    level), ``progress`` and ``chunking`` are set by the runner, not by the config."""

    #: torchdiffeq method (adaptive or fixed-step)
    method: Literal[ADAPTIVE_METHODS + FIXED_METHODS] = "dopri5"
    #: relative tolerance of the adaptive solver
    rtol: Annotated[float, Number, Field(gt=0, lt=1, allow_inf_nan=False)] = 1e-8
    #: absolute tolerance of the adaptive solver
    atol: PositiveFloat = 1e-10
    #: step (s) of a fixed-step method (required there); a first step for adaptive ones
    step_size: PositiveFloat | None = None
    #: spacing of the recorded output times (s); change times are always added
    dt_out: PositiveFloat = 0.01
    #: longest stretch of output (s) between progress reports and divergence checks
    max_segment: PositiveFloat | None = 1.0
    #: a state entry of larger magnitude counts as diverged
    max_abs_state: PositiveFloat = 1e8
    #: budget of right-hand-side evaluations for one solve (null: no limit)
    max_nfe: Annotated[int, Number, Field(ge=1)] | None = 100_000
    #: wall-clock seconds a solve may take (None: no limit), beside max_nfe: a runaway (noise of a
    #: huge bandwidth or std) stops with what was solved kept
    max_wall_s: PositiveFloat | None = None
    #: ``torchdiffeq`` (the integrator of record) or ``fast`` (the package's dopri5)
    solver: Literal[SOLVERS] = "torchdiffeq"
    #: with ``solver: fast``: compile the solve with torch.compile
    compile: StrictBool = False
    #: right-hand side: ``reference`` (step by step), ``stacked`` or ``auto``
    rhs: Literal[RHS_CHOICES] = "auto"
    #: the fast solver's step control of a batch: ``per_plant`` (each plant its own steps, so a sweep
    #: point's result is its solo run's whatever the grid around it), ``shared`` (one step for the
    #: batch from the RMS error over its plants, cheaper per evaluation), ``per_group`` (the shared
    #: step per group of 256 plants, each group in the cache: faster for big compiled batches of
    #: plants that share the controller's constants), ``auto``: per_plant in a sweep's batched
    #: solves with the fast solver, shared elsewhere
    step_control: Literal[("auto",) + STEP_CONTROLS] = "auto"

    @model_validator(mode="after")
    def _check(self):
        try:  # as a sweep's batched solve would call simulate (auto resolved as there)
            check_options((0.0, 1.0), record="minimal", chunking=None, **self.simulate_kwargs(batched=True))
        except ConfigError as exc:  # the key is added by the section's path (solver.<key>)
            raise ConfigError(str(exc).removeprefix(f"{exc.key}: "), key=exc.key) from None
        if not self.atol < self.max_abs_state:
            raise ConfigError(
                f"expected atol below max_abs_state = {self.max_abs_state:g} (an absolute tolerance as "
                f"large as the divergence bound controls no error), got {self.atol:g}",
                key="atol",
            )
        return self

    def simulate_kwargs(self, *, batched: bool = False) -> dict[str, Any]:
        """The keyword arguments of :func:`~mann_torch.simulate` that this section sets (every field).

        ``batched``: for a sweep's batched solve of distinct points, where ``step_control: auto``
        gives the fast solver a step per plant (else the shared step).
        """
        kw = self.model_dump()
        if kw["step_control"] == "auto":
            kw["step_control"] = "per_plant" if batched and self.solver == "fast" else "shared"
        return kw


class SettlingSpec(StrictModel):
    """Settling band: ``|e_1| <= band * max|y_d|`` if ``relative`` else ``|e_1| <= band``."""

    #: settling band on |``e_1``| (the paper's 1e-3 of ``y_d``: 0.1 %)
    band: PositiveFloat = 1e-3
    #: true: the band is relative to max |``y_d``|; false: absolute
    relative: StrictBool = True


class OutputSpec(StrictModel):
    """What a run writes: the folder, TensorBoard (at most ``tensorboard_points`` points per curve), the
    figures, the trajectories; the table's ``baseline`` (the controller the others' reductions are
    relative to; ``null``: the first controller without memory, else the first) and the change
    whose window the memory figure shows (``memory_figure_change``, 1-based: the paper's Fig. 3
    shows the third; the last change where there are fewer)."""

    #: folder the run directory is made in
    dir: Text = "runs"
    #: write TensorBoard event files
    tensorboard: StrictBool = True
    #: draw the figures
    figures: StrictBool = True
    #: save each controller's trajectory
    save_trajectory: StrictBool = True
    #: most points per TensorBoard curve
    tensorboard_points: Annotated[int, Number, Field(ge=2)] = 1000
    #: show progress while solving
    progress: StrictBool = True
    #: controller the others' reductions are relative to (null: first without memory)
    baseline: Name | None = None
    #: the change (1-based) whose window the memory figure shows
    memory_figure_change: Annotated[int, Number, Field(ge=1)] = 3
    #: file formats of the figures
    figure_formats: Annotated[list[Literal["png", "pdf", "svg"]], Field(min_length=1)] = ["png"]

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        if isinstance(data, dict) and "max_points" in data:
            raise ConfigError(
                "renamed: write output.tensorboard_points (the most points per TensorBoard curve; a "
                "sweep's max_points is the most points its grid may expand to)",
                key="max_points",
            )
        return data


class PaperValues(StrictModel):
    """Values the paper reports, for side-by-side tables: settling times per change (None where not given)."""

    #: per controller, the paper's settling times (s) after each change (null: not given)
    settling_times: dict[str, list[PositiveFloat | None]] = Field(default_factory=dict)


class ExperimentConfig(StrictModel):
    """A whole experiment (see the module docstring)."""

    #: name of the experiment (part of the run directory's name)
    name: Name = "experiment"
    #: one line on what the experiment shows
    description: Text = ""
    #: the strict-feedback plant
    plant: PlantSpec = Field(default_factory=PlantSpec)
    #: the reference ``y_d``(t) (``kind`` picks the form)
    reference: ReferenceSpec = Field(default_factory=ConstantRef)
    #: abrupt changes of f: a scenario preset, recurring regimes or a list
    changes: ChangesSpec = Field(default_factory=list)
    #: measurement noise on what the controllers see (null: none)
    noise: NoiseSpec | None = None
    #: torch device of the solves (``cpu``, ``cuda``, ``cuda:1``)
    device: Text = "cpu"
    #: the controllers compared, by name
    controllers: dict[str, ControllerSpec] = Field(default_factory=_default_controllers)
    #: design constants shared by every controller
    constants: Constants = Field(default_factory=Constants)
    #: x(0), one value per state (null: zeros)
    initial_state: list[FiniteFloat] | None = None
    #: initial weights and memories shared by every controller
    initial_weights: WeightsSpec = Field(default_factory=WeightsSpec)
    #: options of the closed-loop solve
    solver: SolverSpec = Field(default_factory=SolverSpec)
    #: end time of the solve (s), from t = 0
    horizon: PositiveFloat = 30.0
    #: settling band of the settling times
    settling: SettlingSpec = Field(default_factory=SettlingSpec)
    #: what the run writes
    output: OutputSpec = Field(default_factory=OutputSpec)
    #: values the paper reports, shown beside the run's (null: none)
    paper: PaperValues | None = None

    @field_validator("controllers")
    @classmethod
    def _nonempty(cls, v):
        if not v:
            raise ConfigError("expected at least one controller, got an empty mapping")
        name = None
        try:
            for name in v:
                _name(name)
        except ValueError as exc:
            raise ConfigError(f"{exc}, got {_short(name)}") from None
        return v

    @model_validator(mode="after")
    def _consistent(self):
        if not self.solver.dt_out <= self.horizon:
            raise ConfigError(
                f"expected an output spacing of at most the horizon ({self.horizon:g} s), got "
                f"{self.solver.dt_out:g}",
                key="solver.dt_out",
            )
        if isinstance(self.changes, list):
            for i, c in enumerate(self.changes):
                if not c.t < self.horizon:
                    raise ConfigError(
                        f"expected a change time in [0, horizon = {self.horizon:g}), got {c.t:g}",
                        key=f"changes.{i}.t",
                    )
        if isinstance(self.changes, RegimeSpec):
            levels = self.changes.regimes
            flat = [v for lv in levels for v in (lv if isinstance(lv, list) else [lv])]
            if self.changes.kind == "scale" and 0.0 in flat:
                raise ConfigError(
                    f"expected scale levels other than 0 (f would vanish for good), got {levels}",
                    key="changes.regimes",
                )
            lists = [isinstance(lv, list) for lv in levels]
            if any(lists) and (not all(lists) or len({len(lv) for lv in levels}) > 1):
                raise ConfigError(
                    f"expected all numbers or all lists of one length (one value per f_i), got {levels}",
                    key="changes.regimes",
                )
            if any(lists) and self.changes.components is not None:
                raise ConfigError(
                    "expected no components with a level per f_i (the i-th value is f_i's), got "
                    f"{self.changes.components}",
                    key="changes.components",
                )
            if self.changes.start is not None and not self.changes.start < self.horizon:
                raise ConfigError(
                    f"expected a first switch before the horizon ({self.horizon:g} s), got "
                    f"{self.changes.start:g}",
                    key="changes.start",
                )
            if not self.changes.period < self.horizon:
                raise ConfigError(
                    f"expected a period below the horizon ({self.horizon:g} s), got {self.changes.period:g}",
                    key="changes.period",
                )
            if self.horizon / self.changes.period > MAX_REGIME_SWITCHES:
                raise ConfigError(
                    f"expected at most {MAX_REGIME_SWITCHES:,} switches (horizon / period; each is a change "
                    f"the solver restarts at), got {self.horizon:g} / {self.changes.period:g} = "
                    f"{self.horizon / self.changes.period:.3g}; raise changes.period or shorten horizon",
                    key="changes.period",
                )
        try:
            import torch

            torch.device(self.device)
        except (RuntimeError, ValueError):
            raise ConfigError(
                f"expected a torch device such as 'cpu', 'cuda' or 'cuda:1', got {self.device!r}",
                key="device",
            ) from None
        n = self.plant.order()
        if (
            n is not None
            and self.noise is not None
            and isinstance(self.noise.std, list)
            and len(self.noise.std) != n
        ):
            raise ConfigError(
                f"expected {n} values (the plant's order) or one number, got {len(self.noise.std)}",
                key="noise.std",
            )
        if n is not None and self.initial_state is not None and len(self.initial_state) != n:
            raise ConfigError(
                f"expected {n} values (the plant's order), got {len(self.initial_state)}", key="initial_state"
            )
        for spec in self.controllers.values():  # a controller's initial_weights refine the shared ones
            own = spec.initial_weights
            if own is not None and own.model_fields_set != set(WeightsSpec.model_fields):
                merged = self.initial_weights.model_dump()
                if "file" not in own.model_fields_set and own.model_fields_set - {"file"}:
                    merged["file"] = None  # a scheme of its own: not the shared file
                merged.update({k: getattr(own, k) for k in own.model_fields_set})
                object.__setattr__(spec, "initial_weights", WeightsSpec(**merged))
        if self.output.baseline is not None and self.output.baseline not in self.controllers:
            raise ConfigError(
                f"expected one of the controllers {sorted(self.controllers)}, got {self.output.baseline!r}",
                key="output.baseline",
            )
        if self.paper is not None:
            unknown = set(self.paper.settling_times) - set(self.controllers)
            if unknown:
                raise ConfigError(
                    f"expected controller names from {sorted(self.controllers)}, got {sorted(unknown)}",
                    key="paper.settling_times",
                )
        return self

    def baseline(self, ran=None) -> str | None:
        """The controller the tables compare the others with (``output.baseline``; by default the
        first without memory, else the first), among ``ran`` (default: every controller)."""
        names = list(self.controllers) if ran is None else [k for k in self.controllers if k in ran]
        if self.output.baseline in names:
            return self.output.baseline
        plain = [k for k in names if self.controllers[k].memory == "off"]
        return (plain or names or [None])[0]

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
        """Controller ``name``'s initial weights: its own ``initial_weights`` (the keys it sets, over
        the shared section's: merged when the config is validated), else the shared section."""
        return self.controllers[name].initial_weights or self.initial_weights


# -- loading ----------------------------------------------------------------------------------
def format_validation_error(exc: ValidationError) -> ConfigError:
    """A pydantic :class:`~pydantic.ValidationError` as one :class:`ConfigError` line: the deepest
    error's dotted key, what was expected and what came, and how many more problems there are."""
    # the deepest error: inside a union (changes: scenario preset | list) it is the branch the input meant
    err = max(exc.errors(), key=lambda e: len(e["loc"]))
    loc = [
        str(p)
        for p in err["loc"]
        if not (
            isinstance(p, str)
            and p
            in (
                "ScenarioSpec",
                "RegimeSpec",
                "list[ChangeSpec]",
                "list[NonNegFloat]",
                "NonNegFloat",
                "list[FiniteFloat]",
                "FiniteFloat",
                "constant",
                "sinusoid",
                "smooth_step",
            )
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
        raise format_validation_error(exc) from None


def read_config_file(path: str | Path, *, key: str = "config") -> dict:
    """Read a YAML file into a raw mapping.

    Refused, as a one-line :class:`ConfigError` naming the file: a missing or unreadable file,
    one over ``MAX_CONFIG_BYTES``, text that is not UTF-8, invalid YAML (with line and column), a
    duplicate key, a document whose aliases expand past ``MAX_YAML_NODES`` or that nests deeper
    than ``MAX_YAML_DEPTH``, a top level that is not a mapping, and an empty file (which would
    otherwise run the default experiment unasked: write ``{}`` for that).
    """
    p = Path(path)
    if not p.is_file():
        if p.is_dir():
            what = "a directory"
        elif p.exists():
            what = "not a regular file"  # a device, a pipe, a socket: /dev/null exists
        else:
            what = "not found"
        raise ConfigError(f"{key}: expected an existing YAML file, got {str(path)!r} ({what})", key=key)
    try:
        size = p.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(
                f"{key}: {p} has {size:,} bytes, more than a config may ({MAX_CONFIG_BYTES:,})", key=key
            )
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{key}: could not read {p} ({exc.strerror or exc})", key=key) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{key}: {p} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
            "a config is a YAML text file",
            key=key,
        ) from None
    try:
        data = yaml_load(text)
    except yaml.YAMLError as exc:
        if isinstance(exc, YAMLLimitError):
            raise ConfigError(f"{key}: {p}: {exc}", key=key) from None
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{key}: {p} is not valid YAML{where}: {problem}", key=key) from None
    if data is None:
        raise ConfigError(
            f"{key}: {p} is empty (no keys); write {{}} to run the defaults on purpose", key=key
        )
    if not isinstance(data, dict):
        raise ConfigError(
            f"{key}: expected {p} to hold a mapping of config keys, got {type(data).__name__} {data!r:.60}",
            key=key,
        )
    return data


#: Longest ``--set`` key (characters).
MAX_KEY_LENGTH = 500
#: Top-level keys whose values are mappings of user-chosen names: an override may not create an
#: entry there by setting one field of it (a typo would create a new controller).
NAMED_ENTRIES = {("controllers",): "controller"}


def apply_overrides(
    data: dict,
    overrides: list[str],
    *,
    named: dict[tuple[str, ...], str] | None = None,
    flat: frozenset[tuple[str, ...]] = frozenset(),
) -> dict:
    """Apply ``key.path=value`` overrides to a raw mapping (values parsed as YAML scalars/lists; no eval).

    Intermediate mappings are created as needed; list entries are addressed by index
    (``changes.0.value=10``). A path through a controller that the config does not define is
    refused (``controllers.man.K=30`` for ``mann``): a new controller is set whole,
    ``controllers.extra={memory: dynamic, K: 30}``. A config without a ``controllers`` section
    runs the default controllers, so an override of one of them keeps the others.

    ``named``: the sections of user-named entries, by key path (default :data:`NAMED_ENTRIES`;
    a sweep file's are under ``set``).

    ``flat``: the sections whose keys are themselves dotted config keys (a sweep file's ``grid``,
    ``zip`` and ``set``): there the rest of the path is one key, so ``grid.constants.K=[20]`` sets
    the entry ``"constants.K"`` of ``grid``. Where the section already holds a mapping under the
    path's next part (``set: {controllers: {...}}``), the path goes on into it as usual.

    Raises
    ------
    ConfigError
        For a malformed item, a key deeper than ``MAX_YAML_DEPTH`` levels or longer than
        ``MAX_KEY_LENGTH``, a value that is not YAML, or a path that does not fit the data.
    """
    named = NAMED_ENTRIES if named is None else named
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set: expected key.path=value, got {_short(item)}", key="--set")
        path, raw = item.split("=", 1)
        path = path.strip()
        if len(path) > MAX_KEY_LENGTH:
            raise ConfigError(
                f"--set: expected a key of at most {MAX_KEY_LENGTH} characters, got {len(path):,}",
                key="--set",
            )
        keys = path.split(".")
        if not path or any(not k for k in keys):
            raise ConfigError(f"--set: expected a dotted key like constants.K, got {path!r}", key="--set")
        if len(keys) > MAX_YAML_DEPTH:
            raise ConfigError(
                f"--set: expected a key of at most {MAX_YAML_DEPTH} parts, got {len(keys)}", key="--set"
            )
        try:
            value = yaml_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            problem = getattr(exc, "problem", None) or str(exc)
            raise ConfigError(
                f"{path}: could not parse the value {_short(raw)} as YAML ({problem})", key=path
            ) from None
        node: Any = data
        for i, k in enumerate(keys):
            last = i == len(keys) - 1
            here = ".".join(keys[: i + 1])
            if isinstance(node, list):
                if not k.isdigit() or int(k) >= len(node):
                    raise ConfigError(f"{here}: expected a list index < {len(node)}, got {k!r}", key=here)
                k = int(k)
                if last:
                    node[k] = value
                else:
                    node = node[k]
                continue
            if not isinstance(node, dict):
                raise ConfigError(
                    f"{'.'.join(keys[:i])}: expected a mapping to set {k!r} in, got {_short(node)}",
                    key=".".join(keys[:i]),
                )
            if tuple(keys[:i]) in flat and not last and not isinstance(node.get(k), dict):
                node[".".join(keys[i:])] = value  # a dotted key of the section's own
                break
            section = tuple(keys[: i + 1])
            if section == ("controllers",) and section in named and not last and node.get(k) is None:
                node[k] = _default_entries(k)  # the defaults the config runs, made explicit
            if tuple(keys[:i]) in named and not last and k not in node:
                what = named[tuple(keys[:i])]
                has = sorted(node) if node else "none"
                raise ConfigError(
                    f"{here}: no {what} named {k!r} (the config has {has}); to add one, set it whole: "
                    f"--set {here}={{memory: dynamic, ...}}",
                    key=here,
                )
            if last:
                node[k] = value
            else:
                if node.get(k) is None:
                    node[k] = {}
                node = node[k]
    return data


def _default_entries(section: str) -> dict:
    """The raw form of a named-entries section's default (the default controllers)."""
    assert section == "controllers"
    return {k: v.model_dump(exclude_none=True) for k, v in _default_controllers().items()}


def _short(v: Any, limit: int = 80) -> str:
    """``repr(v)``, cut to ``limit`` characters."""
    r = repr(v)
    return r if len(r) <= limit else r[: limit - 3] + "..."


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

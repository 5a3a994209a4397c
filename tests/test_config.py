"""The config module: the YAML loader and its bounds, the schema's strict scalars, ``--set`` overrides."""

import pytest
from helpers import ROOT
from runner_helpers import SCEN1, write

from mann_torch.errors import ConfigError
from mann_torch.runner import config as config_module
from mann_torch.runner.config import (
    apply_overrides,
    dump_config,
    load_config,
    parse_config,
    read_config_file,
    yaml_load,
)

# an alias "bomb": 9 levels of 9 aliases of the level below, 9^9 values from a few hundred bytes
BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi")
)


def test_yaml_scientific_floats():
    assert yaml_load("a: 1e-3\nb: 2E+4\nc: 5\nd: 1.0e-2\ne: .5\nf: -3e2") == {
        "a": 1e-3,
        "b": 2e4,
        "c": 5,
        "d": 1e-2,
        "e": 0.5,
        "f": -300.0,
    }
    cfg = load_config(SCEN1)
    assert isinstance(cfg.solver.rtol, float) and cfg.solver.rtol == 1e-8


def test_resolved_config_round_trips():
    cfg = load_config(SCEN1)
    assert parse_config(yaml_load(dump_config(cfg))) == cfg
    factory = load_config(ROOT / "configs" / "third_order_sinusoid.yaml")
    assert parse_config(yaml_load(dump_config(factory))) == factory  # name: null beside the factory


def test_overrides_set_nested_values():
    data = apply_overrides(
        {"constants": {"K": 20}},
        ["constants.K=30", "solver.rtol=1e-6", "controllers.nn.memory=off", "initial_state=[0.1, 0.0]"],
    )
    assert data["constants"]["K"] == 30 and data["solver"]["rtol"] == 1e-6
    assert data["initial_state"] == [0.1, 0.0]
    cfg = parse_config(data)
    assert cfg.controllers["nn"].memory == "off"  # unquoted YAML `off` (False) accepted as the mode


def test_defaults_are_nn_mann_mann_cw0():
    cfg = parse_config({})
    assert list(cfg.controllers) == ["nn", "mann", "mann_cw0"]
    assert cfg.constants_for("mann_cw0")["c_w"] == 0.0 and cfg.controllers["nn"].memory == "off"


# -- the loader's bounds ---------------------------------------------------------------------
def test_alias_bomb_is_refused_before_it_is_built():
    with pytest.raises(config_module.YAMLLimitError, match="expands to more than 200,000"):
        yaml_load(BOMB + "plant: {params: {junk: *i}}\n")
    assert yaml_load("a: &a [1, 2]\nb: [*a, *a]\n") == {"a": [1, 2], "b": [[1, 2], [1, 2]]}  # aliases work


def test_alias_bound_counts_every_use(monkeypatch):
    """The bound is on the expanded size: each use of an alias counts its whole subtree."""
    monkeypatch.setattr(config_module, "MAX_YAML_NODES", 18)
    # the mapping, keys a and b, the list a (4 nodes) and the list b holding it twice: 1 + 1 + 4 + 1 + 9 = 16
    yaml_load("a: &a [1, 2, 3]\nb: [*a, *a]\n")
    with pytest.raises(config_module.YAMLLimitError):
        yaml_load("a: &a [1, 2, 3]\nb: [*a, *a, *a]\n")  # 20: one more use of the 4 nodes


def test_recursive_anchor_and_deep_nesting_are_refused(tmp_path):
    with pytest.raises(config_module.YAMLLimitError, match="recursive alias"):
        yaml_load("plant: {params: &p {n: 2, self: *p}}\n")
    with pytest.raises(config_module.YAMLLimitError, match="deeper than 64"):
        yaml_load("x: " + "[" * 100 + "]" * 100)
    with pytest.raises(config_module.YAMLLimitError, match="deeper than 64"):
        yaml_load("x: " + "[" * 5000 + "]" * 5000)  # the composer's own recursion, caught
    assert yaml_load("x: " + "[" * 60 + "]" * 60)  # within the bound


@pytest.mark.parametrize(
    "text, line",
    [("name: d\nconstants: {K: 20}\nconstants: {K: 30}\n", 3), ("constants:\n  K: 20\n  K: 30\n", 3)],
)
def test_duplicate_keys_are_refused(text, line, tmp_path):
    p = write(tmp_path, "dup.yaml", text)
    with pytest.raises(ConfigError, match=rf"at line {line}.*duplicate key .* YAML would keep only the last"):
        read_config_file(p)


def test_merge_keys_override_without_being_duplicates():
    data = yaml_load("controllers: {a: &d {memory: dynamic, K: 10}, b: {<<: *d, K: 30}}\n")
    assert data["controllers"]["b"] == {"memory": "dynamic", "K": 30}


@pytest.mark.parametrize(
    "content, match",
    [
        (b"", "is empty"),
        (b"# only a comment\n", "is empty"),
        (b"- a\n- b\n", "mapping of config keys, got list"),
        ("name: caf\xe9\n".encode("latin-1"), r"not UTF-8 text \(byte 0xe9 at offset 9\)"),
        (b"\x89PNG\r\n\x1a\n\x00\x00", "not UTF-8 text"),
        (b"name: a\x00b\n", "not valid YAML.*special characters"),
        (b"name: !!python/object/apply:os.system ['true']\n", "not valid YAML.*constructor"),
    ],
)
def test_unreadable_config_files(content, match, tmp_path):
    p = tmp_path / "c.yaml"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=match) as info:
        read_config_file(p)
    assert info.value.key == "config"  # (multi-line YAML messages are folded by the CLI)


def test_config_files_too_big_or_not_files(tmp_path, monkeypatch):
    monkeypatch.setattr(config_module, "MAX_CONFIG_BYTES", 100)
    p = write(tmp_path, "big.yaml", "description: '" + "x" * 200 + "'\n")
    with pytest.raises(ConfigError, match="more than a config may"):
        read_config_file(p)
    with pytest.raises(ConfigError, match="a directory"):
        read_config_file(tmp_path)
    with pytest.raises(ConfigError, match=r"base: expected an existing YAML file.*not found"):
        read_config_file(tmp_path / "nope.yaml", key="base")


# -- strict scalars ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "override, key, match",
    [
        ("constants.K=true", "constants.K", "expected a number"),
        ("constants.N=true", "constants.N", "expected a number"),
        ("constants.K='20'", "constants.K", "expected a number"),
        ("initial_weights.seed=yes", "initial_weights.seed", "expected a number"),
        ("initial_state=[true, 0]", "initial_state.0", "expected a number"),
        ("changes={scenario: true}", "changes.scenario", "expected a number"),
        ("changes=[{t: 0.1, kind: scale, value: 2, components: [true]}]", "changes.0.components.0", "number"),
        ("output.tensorboard='yes'", "output.tensorboard", "expected true or false"),
        ("solver.compile=1", "solver.compile", "expected true or false"),
        ("solver.method=implicit_adams", "solver.step_size", "is fixed-step and needs step_size"),
        ("solver.step_control=per_plant", "solver.step_control", "needs solver='fast'"),
        ("solver.step_control=each", "solver.step_control", "per_plant"),
        ("settling.relative='false'", "settling.relative", "expected true or false"),
        ("initial_weights.seed=18446744073709551616", "initial_weights.seed", r"\[0, 2\*\*64 - 1\]"),
        ("name=" + "n" * 101, "name", "at most 100 characters"),
        ("name=../../x", "name", "letters, digits"),
        ("controllers={'..': {memory: dynamic}}", "controllers", "letters, digits"),
        ("solver.rtol=1e300", "solver.rtol", "less than 1"),
        ("solver.atol=1e9", "solver.atol", "below max_abs_state"),
        ("solver.dt_out=1", "solver.dt_out", "at most the horizon"),
        ("changes=[{t: 0.1, kind: shift, value: 1, components: []}]", "changes.0.components", "at least 1"),
    ],
)
def test_scalars_of_the_wrong_kind_are_refused(override, key, match):
    data = apply_overrides(read_config_file(SCEN1), ["horizon=0.5", override])
    with pytest.raises(ConfigError, match=match) as info:
        parse_config(data)
    assert str(info.value).startswith(key + ":"), str(info.value)


def test_numbers_and_booleans_of_the_right_kind_pass():
    cfg = parse_config({"constants": {"K": 20, "N": 6.0}, "output": {"tensorboard": False}})
    assert cfg.constants.K == 20.0 and cfg.constants.N == 6 and cfg.output.tensorboard is False
    assert parse_config({"initial_weights": {"seed": 2**64 - 1}}).initial_weights.seed == 2**64 - 1


def test_a_controllers_initial_weights_refine_the_shared_ones():
    """{seed: 3} for one controller keeps the shared scheme and scale (as constants do), and the
    resolved config says so (it round-trips); a scheme of its own drops a shared weights file."""
    cfg = parse_config(
        {
            "initial_weights": {"scheme": "normal", "scale": 0.1},
            "controllers": {"a": {"initial_weights": {"seed": 3}}, "b": {}},
        }
    )
    a, b = cfg.weights_for("a"), cfg.weights_for("b")
    assert (a.scheme, a.scale, a.seed) == ("normal", 0.1, 3) and (b.scheme, b.seed) == ("normal", 0)
    assert parse_config(yaml_load(dump_config(cfg))) == cfg
    cfg = parse_config(
        {"initial_weights": {"file": "w.npz"}, "controllers": {"a": {"initial_weights": {"scheme": "zeros"}}}}
    )
    assert cfg.weights_for("a").file is None and cfg.weights_for("a").scheme == "zeros"


def test_plant_name_and_factory_together_are_refused():
    with pytest.raises(ConfigError, match="got both") as info:
        parse_config({"plant": {"name": "paper", "factory": "m:f"}})
    assert info.value.key == "plant.factory"
    assert parse_config({"plant": {"name": None, "factory": "m:f"}}).plant.factory == "m:f"


# -- overrides ---------------------------------------------------------------------------------
def test_override_through_an_unknown_controller_is_refused():
    data = read_config_file(SCEN1)
    with pytest.raises(ConfigError, match=r"controllers\.man: no controller named 'man'") as info:
        apply_overrides(data, ["controllers.man.K=30"])
    assert info.value.key == "controllers.man"
    new = apply_overrides(data, ["controllers.extra={memory: dynamic, K: 30}"])  # set whole: allowed
    assert parse_config(new).controllers["extra"].K == 30


def test_override_of_a_default_controller_keeps_the_others():
    cfg = parse_config(apply_overrides({"horizon": 1.0}, ["controllers.mann.K=30"]))
    assert list(cfg.controllers) == ["nn", "mann", "mann_cw0"]
    assert cfg.constants_for("mann")["K"] == 30 and cfg.constants_for("mann_cw0")["c_w"] == 0.0


@pytest.mark.parametrize(
    "item, match",
    [
        ("constants.K", "expected key.path=value"),
        ("=3", "expected a dotted key"),
        ("a..b=1", "expected a dotted key"),
        (".".join(["a"] * 300) + "=1", "at most 500 characters"),
        (".".join(["a"] * 65) + "=1", "at most 64 parts"),
        ("plant.params.x=" + "[" * 3000 + "]" * 3000, "deeper than 64"),
        ("plant.params.x=" + BOMB.replace("\n", ", ").join("{}"), "expands to more than"),
        ("constants.K=[1, 2", "could not parse"),
        ("changes.5.t=1", "expected a list index < 0"),
    ],
)
def test_malformed_overrides(item, match):
    with pytest.raises(ConfigError, match=match) as info:
        apply_overrides({"constants": {"K": 20}, "changes": []}, [item])
    assert "\n" not in str(info.value)


# -- measurement noise, recurring regimes, device ------------------------------------------------
@pytest.mark.parametrize(
    "override, key, match",
    [
        ("changes={regimes: [1], period: 2}", "changes.regimes", "at least 2"),
        ("changes={regimes: [1, 0], period: 2}", "changes.regimes", "other than 0"),
        ("changes={regimes: [1, 20], period: 0}", "changes.period", "greater than 0"),
        ("changes={regimes: [1, 20], period: 9}", "changes.period", "below the horizon"),
        ("changes={regimes: [1, 20], period: 1, kind: offset}", "changes.kind", "scale"),
        ("changes={regimes: [1, 20], period: 1, scenario: 1}", "changes.scenario", "unknown key"),
        ("changes={regimes: [1, true], period: 1}", "changes.regimes.1", "expected a number"),
        ("changes=5", "changes", r"\{regimes: \[...\], period: ...\}"),
        ("noise={std: [1e-4, 1e-4]}", "noise.bandwidth", "missing"),
        ("noise={std: [1e-4], bandwidth: 20}", "noise.std", "2 values"),
        ("noise={std: -1, bandwidth: 20}", "noise.std", "greater than or equal to 0"),
        ("noise={std: [1e-4, .nan], bandwidth: 20}", "noise.std.1", "got nan"),
        ("noise={std: 1e-4, bandwidth: 20, seed: -1}", "noise.seed", r"\[0, 2\*\*64 - 1\]"),
        ("noise={std: 1e-4, bandwidth: 20, n_terms: 0}", "noise.n_terms", "greater than or equal to 1"),
        ("noise={std: 1e-4, bandwidth: 20, colour: pink}", "noise.colour", "unknown key"),
        ("device=gpu", "device", "a torch device"),
    ],
)
def test_noise_regimes_and_device_are_checked(override, key, match):
    data = apply_overrides(read_config_file(SCEN1), ["horizon=5", override])
    with pytest.raises(ConfigError, match=match) as info:
        parse_config(data)
    assert str(info.value).startswith(key + ":"), str(info.value)


def test_noise_and_regimes_parse():
    cfg = parse_config(
        {"changes": {"regimes": [1, 20, 5], "period": 2}, "noise": {"std": 1e-4, "bandwidth": 20}}
    )
    assert cfg.changes.regimes == [1.0, 20.0, 5.0] and cfg.changes.kind == "scale"
    assert cfg.noise.std == 1e-4 and cfg.noise.seed == 0 and cfg.noise.n_terms == 64
    assert parse_config(yaml_load(dump_config(cfg))) == cfg


def test_a_regime_period_far_below_the_horizon_is_refused_before_building_the_schedule():
    """A period of 1 ns over 0.3 s is 3e8 switches: building the schedule alone ran for minutes."""
    data = apply_overrides(
        read_config_file(SCEN1), ["horizon=0.3", "changes={regimes: [1, 2], period: 1e-9}"]
    )
    with pytest.raises(ConfigError, match=r"at most 100,000 switches") as info:
        parse_config(data)
    assert info.value.key == "changes.period" and str(info.value).startswith("changes.period:")


def test_the_tables_baseline_is_configuration_not_a_name():
    from mann_torch.runner.config import parse_config

    ctrls = {"mann": {"memory": "dynamic"}, "plain": {"memory": "off"}, "other": {"memory": "off"}}
    cfg = parse_config({"controllers": ctrls})
    assert cfg.baseline() == "plain"  # the first without memory, whatever it is called
    assert cfg.baseline(["mann", "other"]) == "other"  # among the controllers that ran
    assert parse_config({"controllers": ctrls, "output": {"baseline": "mann"}}).baseline() == "mann"
    assert parse_config({"controllers": {"m": {"memory": "dynamic"}}}).baseline() == "m"
    with pytest.raises(ConfigError, match=r"output\.baseline: expected one of the controllers") as info:
        parse_config({"controllers": ctrls, "output": {"baseline": "nn"}})
    assert info.value.key == "output.baseline"
    with pytest.raises(ConfigError, match=r"output\.memory_figure_change"):
        parse_config({"output": {"memory_figure_change": 0}})


#: simulate's parameters that the runner sets, not the config's solver section.
SET_BY_THE_RUNNER = {"loop", "x0", "t_span", "record", "progress", "chunking", "kwargs"}


def test_the_solver_section_takes_exactly_the_options_of_simulate():
    """One source of the solver's options: the section's keys are simulate's (less what the runner
    sets), and its methods, solvers, right-hand sides and step controls are the solve module's lists."""
    import inspect
    import typing

    from mann_torch.runner.config import SolverSpec
    from mann_torch.solve import options
    from mann_torch.solve.simulate import simulate

    assert set(SolverSpec.model_fields) == set(inspect.signature(simulate).parameters) - SET_BY_THE_RUNNER
    keys = ("method", "solver", "rhs", "step_control")
    choices = {k: set(typing.get_args(SolverSpec.model_fields[k].annotation)) for k in keys}
    assert choices == {
        "method": set(options.ADAPTIVE_METHODS + options.FIXED_METHODS),
        "solver": set(options.SOLVERS),
        "rhs": set(options.RHS_CHOICES),
        "step_control": {"auto", *options.STEP_CONTROLS},  # auto: resolved by simulate_kwargs
    }
    cfg = parse_config({"solver": {"method": "explicit_adams", "step_size": 0.01}, "horizon": 1.0})
    assert cfg.solver.simulate_kwargs()["method"] == "explicit_adams"


def test_one_meaning_per_key_name_the_tensorboard_points_are_not_max_points():
    """``max_points`` is a sweep's limit on its grid; the TensorBoard budget is
    ``output.tensorboard_points``, and the old name says where it went."""
    cfg = load_config(SCEN1, ["output.tensorboard_points=200"])
    assert cfg.output.tensorboard_points == 200 and not hasattr(cfg.output, "max_points")
    with pytest.raises(
        ConfigError, match=r"^output\.max_points: renamed: write output\.tensorboard_points"
    ) as info:
        load_config(SCEN1, ["output.max_points=200"])
    assert info.value.key == "output.max_points"

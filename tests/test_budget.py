"""The size estimates made before anything is allocated, and the refusals that name the key to change."""

import pytest
import torch
from runner_helpers import SCEN1

import mann_torch as mt
from mann_torch.errors import ConfigError
from mann_torch.runner.budget import (
    MAX_OUTPUT_POINTS,
    available_memory,
    check_work,
    estimate_solve,
    format_bytes,
    output_points,
    parse_size,
    row_values,
    state_layout,
)
from mann_torch.runner.builders import build_loop
from mann_torch.runner.config import load_config, parse_config
from mann_torch.runner.experiment import prepare_experiment


@pytest.mark.parametrize(
    "text, value", [("8G", 8e9), ("512MB", 512e6), ("2.5GiB", 2.5 * 2**30), ("100k", 1e5), ("4096", 4096)]
)
def test_parse_size(text, value):
    assert parse_size(text) == int(value)


@pytest.mark.parametrize("text", ["lots", "-1G", "0", "8 X"])
def test_parse_size_refuses(text):
    with pytest.raises(ConfigError, match="--max-memory"):
        parse_size(text)


def test_format_bytes():
    assert [format_bytes(v) for v in (512, 1.5e3, 45.7e9, 1.2e14)] == ["512 B", "1.5 kB", "45.7 GB", "120 TB"]


def test_available_memory_is_known_here():
    m = available_memory()
    assert m is None or m > 0


@pytest.mark.parametrize(
    "n, consts", [(1, {}), (2, {}), (3, {"N": 4, "n_s": 2}), (2, {"N": 3}), (2, {"n_s": 3, "N": 5})]
)
@pytest.mark.parametrize("memory", ["dynamic", "static", "off"])
def test_state_layout_is_the_controllers_own(n, consts, memory):
    """The estimate's layout, computed without building, is the layout the controller builds."""
    cfg = parse_config(
        {"plant": {"params": {"n": n}}, "constants": consts, "controllers": {"c": {"memory": memory}}}
    )
    loop, _ = build_loop(cfg, "c")
    assert state_layout(cfg, "c", n) == loop.layout


@pytest.mark.parametrize("record", ["minimal", "default", "full"])
@pytest.mark.parametrize("memory", ["dynamic", "off"])
def test_row_values_bound_what_is_recorded(record, memory):
    """row_values is what a Trajectory holds per plant and output time (an upper bound: a memory-less
    step records no M_r, z), so the signals part of an estimate is never below the recorded arrays."""
    cfg = parse_config({"controllers": {"c": {"memory": memory}}, "horizon": 0.1})
    loop, x0 = build_loop(cfg, "c")
    traj = mt.simulate(loop, x0, (0.0, 0.1), rtol=1e-5, atol=1e-7, record=record)
    recorded = sum(
        v.numel()
        for name in traj._SERIES + traj._LISTS
        for v in (getattr(traj, name) if name in traj._LISTS else [getattr(traj, name)])
        if isinstance(v, torch.Tensor)
    )
    per_row = recorded / len(traj.t)
    expected = row_values(loop.layout, record)
    assert per_row <= expected <= per_row + 2 * (6 + 1 + 1) * loop.n  # at most M_r and z per step over


def test_estimate_grows_with_points_batch_and_state():
    cfg = load_config(SCEN1)
    lay = state_layout(cfg, "mann", 2)
    base = estimate_solve(lay, cfg, 3001, 1, "default")
    assert estimate_solve(lay, cfg, 6002, 1, "default").signals == 2 * base.signals
    assert estimate_solve(lay, cfg, 3001, 4, "default").solver == 4 * base.solver
    big = state_layout(parse_config({"constants": {"N": 64}}), "mann", 2)
    assert estimate_solve(big, cfg, 3001, 1, "default").solver > 50 * base.solver


def test_output_points_and_work_caps():
    cfg = load_config(SCEN1)
    assert output_points(cfg, 3) == 3001 + 1 + 3  # the grid, t_end and the change times (an upper bound)
    tiny = parse_config({"solver": {"dt_out": 1e-6}})
    with pytest.raises(ConfigError, match=r"solver.dt_out: .* 3e\+07 output times, more than 10,000,000"):
        check_work(tiny, output_points(tiny))
    assert output_points(tiny) > MAX_OUTPUT_POINTS
    rk4 = parse_config({"solver": {"method": "rk4", "step_size": 1e-6}})
    with pytest.raises(
        ConfigError, match=r"solver.step_size: rk4 .* 120,000,000 right-hand-side evaluations"
    ):
        check_work(rk4, output_points(rk4))
    check_work(parse_config({"solver": {"method": "rk4", "step_size": 1e-6, "max_nfe": None}}), 3001)
    long = parse_config({"horizon": 1e6, "solver": {"dt_out": 1.0}})  # a million torchdiffeq segments
    with pytest.raises(ConfigError, match=r"solver.max_nfe: .* 1,000,000 torchdiffeq calls") as info:
        check_work(long, output_points(long))
    assert info.value.key == "solver.max_nfe"
    check_work(parse_config({"horizon": 1e6, "solver": {"dt_out": 1.0, "solver": "fast"}}), 10**6)
    tiny_budget = parse_config({"solver": {"max_nfe": 5}})  # the reproduce --set solver.max_nfe=5
    with pytest.raises(ConfigError, match="33 torchdiffeq calls"):
        check_work(tiny_budget, output_points(tiny_budget, 3), 3)


@pytest.mark.parametrize(
    "overrides, key, match",
    [
        (["constants.N=4096"], "constants.N", "a state of 83,963,908 entries for controller 'mann_ns3'"),
        (["controllers={mann: {N: 1024}}"], "controllers.mann.N", "5,258,244"),
        (["plant.params.n=8", "initial_state=null"], "constants.N", "plant order n = 8"),
        (["plant.params.n=300", "initial_state=null"], "plant.params.n", "at most 64"),
        (["solver.dt_out=1e-6"], "solver.dt_out", "more than 10,000,000"),
        (["horizon=1e12"], "solver.dt_out", "output times"),
    ],
)
def test_configs_too_big_are_refused_before_building(overrides, key, match):
    cfg = load_config(SCEN1, ["paper=null", *overrides])
    with pytest.raises(ConfigError, match=match) as info:
        prepare_experiment(cfg, max_memory=2 * 10**9)
    assert info.value.key == key


def test_memory_refusal_says_how_much_and_the_limit():
    cfg = load_config(SCEN1)
    with pytest.raises(ConfigError, match=r"needs about [0-9.]+ [kM]B, more than the 100 kB available"):
        prepare_experiment(cfg, max_memory=10**5)
    prepare_experiment(cfg, max_memory=None)  # no limit


def test_fast_solver_restarts_at_each_change_count_against_max_nfe():
    """changes: {regimes: [1, 2], period: 1e-4} over 5 s is 50,000 changes, each a restart of at least
    7 evaluations: the run crawled 80 s to max_nfe = 100,000 before failing; now refused up front."""
    cfg = parse_config(
        {"horizon": 5, "changes": {"regimes": [1, 2], "period": 1e-4}, "solver": {"solver": "fast"}}
    )
    with pytest.raises(ConfigError, match=r"solver.max_nfe: 49,999 plant changes .* at least 7") as info:
        check_work(cfg, output_points(cfg, 49_999), 49_999)
    assert info.value.key == "solver.max_nfe"
    check_work(cfg.model_copy(update={"solver": cfg.solver.model_copy(update={"max_nfe": None})}), 10, 49_999)
    check_work(cfg, output_points(cfg, 14_000), 14_000)  # 98,000 evaluations at the least: may fit

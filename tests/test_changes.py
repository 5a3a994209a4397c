"""Abrupt-change schedules: the paper's scenarios are cumulative; regime cycles return to their levels."""

import pytest
import torch

import mann_torch as mt
from mann_torch import ConfigError
from mann_torch.changes import regime_cycle, regime_visits


def test_paper_scenarios_are_cumulative():
    ivs = mt.paper_scenario(1).intervals(0.0, 30.0, 2)
    assert [iv.t_start for iv in ivs] == [0.0, 5.0, 10.0, 20.0]
    assert [float(iv.scale[0]) for iv in ivs] == pytest.approx([1.0, 20.0, 40.0, 1.0])
    ivs2 = mt.paper_scenario(2).intervals(0.0, 30.0, 2)
    assert [float(iv.offset[0]) for iv in ivs2] == pytest.approx([0.001, 0.05, 0.1, 0.001])


@pytest.mark.parametrize(
    "levels, kind",
    [([1.0, 20.0], "scale"), ([1.0, 20.0, 0.2], "scale"), ([0.0, 0.05], "shift"), ([3.0, 1.0], "scale")],
)
def test_regime_cycle_returns_to_each_level(levels, kind):
    sched = regime_cycle(levels, 5.0, 60.0, kind=kind)
    ivs = sched.intervals(0.0, 60.0, 2)
    assert [iv.t_start for iv in ivs] == [5.0 * k for k in range(12)]
    field = "scale" if kind == "scale" else "offset"
    got = [float(getattr(iv, field)[0]) for iv in ivs]
    assert got == pytest.approx([levels[k % len(levels)] for k in range(12)], rel=1e-12, abs=1e-15)
    visits = regime_visits(len(sched.change_times(0.0, 60.0)), len(levels))
    assert [r for r, _ in visits] == [(j + 1) % len(levels) for j in range(11)]
    # visit numbers count the stays in a regime: regime 0's first stay is the start
    assert visits[len(levels) - 1] == (0, 1) and visits[0] == (1, 0)


def test_regime_cycle_in_a_solve_and_bad_arguments():
    loop = mt.ClosedLoop(
        mt.paper_plant(), mt.BacksteppingMANN(2), mt.Constant(0.1), regime_cycle([1, 20], 0.5, 2.0)
    )
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 2.0), solver="fast")
    assert tr.change_times == [0.5, 1.0, 1.5]
    for bad, key in (
        (dict(levels=[1.0]), "levels"),
        (dict(levels=[1.0, 0.0]), "levels"),
        (dict(period=0.0), "period"),
        (dict(kind="jump"), "kind"),
    ):
        kw = {"levels": [1.0, 2.0], "period": 1.0, "t_end": 5.0, **bad}
        with pytest.raises(ConfigError) as info:
            regime_cycle(kw.pop("levels"), kw.pop("period"), kw.pop("t_end"), **kw)
        assert info.value.key == key


def test_regime_cycle_with_a_late_first_switch_and_a_level_per_f_i():
    """start: the first switch at 20 s, then every 5 s; levels per f_i scale f_1 and f_2 in turn
    (each switch one window, both components changed at once)."""
    sched = regime_cycle([[20.0, 1.0], [1.0, 20.0]], 5.0, 36.0, start=20.0)
    ivs = sched.intervals(0.0, 36.0, 2)
    assert [iv.t_start for iv in ivs] == [0.0, 20.0, 25.0, 30.0, 35.0]
    want = [[20.0, 1.0], [1.0, 20.0]] * 2 + [[20.0, 1.0]]
    torch.testing.assert_close(torch.stack([iv.scale for iv in ivs]), torch.tensor(want), rtol=1e-12, atol=0)
    # a stay with an unchanged level is still a switch (one window per switch, regimes stay tagged)
    same = regime_cycle([[1.0, 2.0], [1.0, 3.0]], 1.0, 3.5)
    assert same.change_times(0.0, 3.5) == [1.0, 2.0, 3.0]
    scales = [iv.scale.tolist() for iv in same.intervals(0.0, 3.5, 2)][:2]
    assert scales[0] == pytest.approx([1.0, 2.0]) and scales[1] == pytest.approx([1.0, 3.0])
    # a sign flip and an offset are regimes too
    flip = regime_cycle([1.0, -1.0], 5.0, 12.0, start=2.0).intervals(0.0, 12.0, 2)
    assert [float(iv.scale[0]) for iv in flip] == [1.0, -1.0, 1.0]
    for bad, key in (
        (dict(levels=[[1.0, 2.0], 3.0]), "levels"),
        (dict(levels=[[1.0, 2.0], [1.0]]), "levels"),
        (dict(levels=[[1.0, 2.0], [1.0, 3.0]], components=(1,)), "components"),
        (dict(start=0.0), "period"),
    ):
        kw = {"levels": [1.0, 2.0], "period": 1.0, "t_end": 5.0, **bad}
        with pytest.raises(ConfigError) as info:
            regime_cycle(kw.pop("levels"), kw.pop("period"), kw.pop("t_end"), **kw)
        assert info.value.key == key


def test_regime_configs_with_a_first_switch_and_levels_per_f_i():
    from mann_torch.runner.builders import build_changes
    from mann_torch.runner.config import parse_config

    cfg = parse_config({"changes": {"regimes": [[20, 1], [1, 20]], "period": 5, "start": 20}, "horizon": 31})
    assert build_changes(cfg, 2).change_times(0.0, 31.0) == [20.0, 25.0, 30.0]
    for changes, key in (
        ({"regimes": [[20, 1], 3], "period": 5}, "changes.regimes"),
        ({"regimes": [[20, 1], [1, 0]], "period": 5}, "changes.regimes"),
        ({"regimes": [[20, 1], [1, 20]], "period": 5, "components": [1]}, "changes.components"),
        ({"regimes": [1, 20], "period": 5, "start": 40}, "changes.start"),
    ):
        with pytest.raises(ConfigError) as info:
            parse_config({"changes": changes, "horizon": 31})
        assert info.value.key == key, changes
    three = parse_config({"changes": {"regimes": [[2, 1, 1], [1, 2, 1]], "period": 5}})
    with pytest.raises(ConfigError, match="at most 2 values per level"):
        build_changes(three, 2)

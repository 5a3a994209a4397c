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


def test_components_are_normalised_at_construction():
    """One int, numpy ints and arrays of them are 1-based indices, stored as a tuple of ints (an int
    was 'not iterable' at simulate, a numpy int refused)."""
    import numpy as np

    for given, want in ((1, (1,)), (np.int64(2), (2,)), ((np.int64(1),), (1,)), (np.array([1, 2]), (1, 2))):
        c = mt.Change(0.2, "scale", 2.0, given)
        assert c.components == want and all(type(i) is int for i in c.components)
    assert mt.Change(0.2, "scale", 2.0).components is None
    loop = mt.ClosedLoop(
        mt.paper_plant(),
        mt.BacksteppingMANN(2),
        mt.Constant(0.1),
        mt.ChangeSchedule([mt.Change(0.1, "scale", 2.0, 1)]),
    )
    assert mt.simulate(loop, torch.zeros(2), (0.0, 0.3)).change_times == [0.1]


@pytest.mark.parametrize(
    "kw, key, match",
    [
        (dict(components=0), "components", r"an integer >= 1.* got 0"),
        (dict(components=()), "components", r"a non-empty sequence"),
        (dict(components="1"), "components", r"got '1'"),
        (dict(components=True), "components", r"got True"),
        (dict(components=(1.0,)), "components", r"got \(1.0,\)"),
        (dict(components=torch.tensor([1])), "components", r"got tensor"),
        (dict(value="2"), "value", r"expected real numbers, got a string '2'"),
        (dict(value=None), "value", r"expected real numbers, got None"),
        (dict(value=True), "value", r"expected real numbers, got bool"),
        (dict(value=1 + 2j), "value", r"complex numbers"),
        (dict(value=float("nan")), "value", r"expected finite values"),
        (dict(value=torch.tensor([1.0, float("inf")])), "value", r"expected finite values"),
        (dict(value=[1.0, [2.0]]), "value", r"expected real numbers"),
    ],
)
def test_bad_change_arguments_are_refused_at_construction(kw, key, match):
    """Before, these passed Change() and failed in simulate with a raw TypeError or RuntimeError."""
    args = {"t": 0.2, "kind": "scale", "value": 2.0, **kw}
    with pytest.raises(ConfigError, match=r"change\.\w+: .*" + match) as info:
        mt.Change(**args)
    assert info.value.key == key


def test_a_component_beyond_the_plant_order_and_an_integer_dtype_are_named_where_n_is_known():
    sched = mt.ChangeSchedule([mt.Change(0.5, "scale", 2.0, 3)])
    with pytest.raises(
        ConfigError, match=r"1\.\.2 \(the plant has n = 2 functions f_1\.\.f_2\), got \[3\] at t = 0.5"
    ):
        sched.intervals(0.0, 1.0, 2)
    for call in (
        lambda: sched.intervals(0.0, 1.0, 3, dtype=torch.int64),
        lambda: sched.affine_at(0.0, 3, dtype=torch.int64),
    ):
        with pytest.raises(ConfigError, match=r"dtype: expected one of") as info:
            call()
        assert info.value.key == "dtype"

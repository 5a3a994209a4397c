"""experiments/bench_online.py: the speed goals read as ratios, and its quick smoke run.

No figure is checked here (speed goals live in the benchmark, not in tests): the goals' arithmetic
is checked on made-up figures, and ``--quick`` runs every path and table once.
"""

import pytest

from experiments.bench_online import TARGETS, by_size, main, targets


def made_up_result() -> dict:
    floor = dict(field_eval_us=10.0, state_copy_us=2.0, evals_per_step=4)
    return {
        "online": {
            "1": {
                "stacked": {"us_per_plant_step": 50.0},
                "reference": {"us_per_plant_step": 400.0},
                "floor": floor,
            },
            "4096": {
                "compiled": {"us_per_plant_step": 2.0},
                "floor": {**floor, "field_eval_us": 4096.0, "compiled_field_eval_us": 1024.0},
            },
        },
        "envs": {
            "env_rk4": {"us_per_step": 250.0, "plant_steps_per_s": 4000.0},
            "vector": {"num_envs": 1024, "us_per_step": 5120.0, "plant_steps_per_s": 2e5},
        },
    }


def test_goals_are_ratios_of_measured_over_goal_with_the_floors():
    rows = {(r["key"], r["path"]): r for r in targets(made_up_result())}
    assert set(rows) == {
        ("online_b1", "reference"),
        ("online_b1", "stacked"),
        ("online_b4096", "compiled"),
        ("vector_b1024", "vector"),
        ("env_single", "env_rk4"),
    }
    b1 = rows["online_b1", "stacked"]
    assert b1["ratio"] == pytest.approx(0.5) and b1["meets"] and b1["at_goal_batch"]
    assert b1["memory_floor_us_per_plant_step"] == pytest.approx(2.0)
    assert b1["eager_floor_us_per_plant_step"] == pytest.approx(42.0)  # 4 evaluations + the copy
    assert not rows["online_b1", "reference"]["meets"]
    big = rows["online_b4096", "compiled"]
    assert big["ratio"] == pytest.approx(2.0) and not big["meets"] and big["batch"] == 4096
    assert big["eager_floor_us_per_plant_step"] == pytest.approx((4 * 4096 + 2) / 4096)
    assert big["compiled_floor_us_per_plant_step"] == pytest.approx((4 * 1024 + 2) / 4096)
    assert b1["compiled_floor_us_per_plant_step"] is None  # measured only with --compile
    vec = rows["vector_b1024", "vector"]  # 2e5 plant-steps/s is 5 us each, the goal 1e5/s is 10 us
    assert vec["us_per_plant_step"] == pytest.approx(5.0) and vec["ratio"] == pytest.approx(0.5)
    assert vec["memory_floor_us_per_plant_step"] is None
    env = rows["env_single", "env_rk4"]
    assert env["ratio"] == pytest.approx(1.25) and not env["meets"]
    assert [t[4] for t in TARGETS] == [100.0, 1.0, 10.0, 200.0]  # the goals as stated


def test_a_batch_that_is_not_the_goals_is_said_so():
    result = made_up_result()
    result["online"]["64"] = result["online"].pop("4096")
    row = next(r for r in targets(result) if r["key"] == "online_b4096")
    assert row["batch"] == 64 and not row["at_goal_batch"]


def test_quick_run_prints_every_table_and_the_goals(capsys):
    result = main(["--quick"])
    out = capsys.readouterr().out
    assert "OnlineController.step" in out and "Environments" in out and "Speed goals" in out
    assert {r["key"] for r in result["targets"]} == {t[0] for t in TARGETS}
    assert result["quick"] and all(r["ratio"] > 0 for r in result["targets"])


def test_by_size_reads_fixed_cost_slope_and_cheapest_size():
    # 100 us per call and 0.5 us per plant up to 128, then 1 us per added plant
    by = by_size({256: 100 + 64 + 128, 64: 100 + 32, 128: 100 + 64})
    assert list(by["sizes"]) == ["64", "128", "256"]
    assert by["fixed_us_per_call"] == pytest.approx(100.0)
    assert by["sizes"]["64"]["added_us_per_added_plant"] is None
    assert by["sizes"]["128"]["added_us_per_added_plant"] == pytest.approx(0.5)
    assert by["sizes"]["256"]["added_us_per_added_plant"] == pytest.approx(1.0)
    assert by["sizes"]["128"]["us_per_plant_step"] == pytest.approx(164 / 128)
    assert by["cheapest"] == {"batch": 256, "us_per_plant_step": pytest.approx(292 / 256)}
    with pytest.raises(ValueError, match="at least two"):
        by_size({64: 1.0})


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--chunk-sizes", "64,128"], "needs --compile"),
        (["--compile", "--chunk-sizes", "64,x"], "comma-separated integers, got '64,x'"),
        (["--compile", "--chunk-sizes", "64,1024"], "from 32 to 512"),
        (["--compile", "--chunk-sizes", "16,64"], "from 32 to 512"),
        (["--compile", "--chunk-sizes", "64"], "at least two sizes"),
    ],
)
def test_bad_chunk_sizes_are_named_before_anything_runs(argv, says, capsys, monkeypatch):
    import experiments.bench_online as bench

    def ran(*args, **kwargs):
        raise AssertionError("a benchmark ran before the bad option was named")

    monkeypatch.setattr(bench, "bench_online", ran)
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and says in capsys.readouterr().err

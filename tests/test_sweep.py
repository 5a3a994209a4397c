"""Sweeps: points of one structure are one batched solve, equal to solo runs; failures are kept apart."""

import json
import sys
from pathlib import Path

import pytest
import yaml
from helpers import ROOT
from runner_helpers import SCEN1

from mann_torch.errors import ConfigError
from mann_torch.runner.builders import build_loop
from mann_torch.runner.cli import main
from mann_torch.runner.experiment import controller_metrics, solve_controller
from mann_torch.runner.sweep import load_sweep, run_sweep

SOLO_ROUNDING = 1e-11  # same steps, the batch's stages summed in another order: rounding only


def _write(tmp_path, data) -> Path:
    p = tmp_path / "sweep.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_sweep_batches_by_structure_and_matches_solo_runs(tmp_path):
    p = _write(
        tmp_path,
        {
            "name": "t",
            "base": str(ROOT / "configs" / "scenario1.yaml"),
            "set": {
                "horizon": 10.0,
                "controllers": {"nn": {"memory": "off"}, "mann": {"memory": "dynamic"}},
                "solver": {"rtol": 1e-8, "atol": 1e-10, "solver": "fast"},
            },
            "grid": {"constants.c_w": [0.25, 0.75]},
            "zip": {"initial_weights.seed": [0, 1]},
        },
    )
    sw, points = load_sweep(p)
    assert len(points) == 4  # 2 x 2 (grid x zip rows)
    res = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False)
    run_dir, rows = res.run_dir, res.rows
    meta = json.loads((run_dir / "metrics.json").read_text())
    assert [g["size"] for g in meta["groups"]] == [4, 4]  # all NN points in one solve, all MANN in another
    # NN ignores c_w: its 4 points are 2 distinct solves (the seeds); MANN's are 4
    assert sorted(g["solved"] for g in meta["groups"]) == [2, 4]
    nn = {(r["constants.c_w"], r["initial_weights.seed"]): r for r in rows if r["controller"] == "nn"}
    assert (
        nn[(0.25, 0)]["changes"] == nn[(0.75, 0)]["changes"]
        and nn[(0.25, 1)]["changes"] == nn[(0.75, 1)]["changes"]
    )
    assert nn[(0.25, 0)]["changes"] != nn[(0.25, 1)]["changes"]
    assert all(g["mode"] == "batched" for g in meta["groups"])
    for row in rows:
        cfg = points[row["point"]].cfg
        traj, status = solve_controller(cfg, row["controller"], *build_loop(cfg, row["controller"]))
        solo = controller_metrics(cfg, traj, status)
        assert len(row["changes"]) == len(solo["changes"]) > 0
        for ch_b, ch_s in zip(row["changes"], solo["changes"]):
            st_b, st_s = ch_b["settling_time"], ch_s["settling_time"]
            assert st_b is not None and abs(st_b - st_s) < 1e-3, (row["point"], row["controller"], st_b, st_s)
            assert abs(ch_b["peak_abs_error"] - ch_s["peak_abs_error"]) < 1e-6
    csv = (run_dir / "points.csv").read_text().splitlines()
    assert len(csv) == 1 + 8 and "constants.c_w" in csv[0]
    assert (run_dir / "points.md").is_file() and (run_dir / "summary.png").stat().st_size > 1000


def _numbers(m, prefix=""):
    """The numeric leaves of a metrics entry, by path (the solve's own counts and time left out)."""
    if isinstance(m, dict):
        out = {}
        for k, v in m.items():
            if k not in ("nfe", "solve_time_s"):
                out.update(_numbers(v, f"{prefix}.{k}"))
        return out
    if isinstance(m, list):
        return {k: v for i, x in enumerate(m) for k, v in _numbers(x, f"{prefix}[{i}]").items()}
    return {prefix: float(m)} if isinstance(m, (int, float)) and not isinstance(m, bool) else {}


def _distance_from_solo(tmp_path, step_control):
    """The largest relative difference between the cheap point (K = 5) of a sweep over K = 5, 50 and
    its solo run, over its metrics."""
    data = {
        "name": f"k_{step_control}",
        "base": str(SCEN1),
        "set": {
            "horizon": 1.5,
            "controllers": {"mann": {"memory": "dynamic"}},
            "solver": {"rtol": 1e-8, "atol": 1e-10, "solver": "fast"},
        },
        "grid": {"constants.K": [5.0, 50.0]},
    }
    if step_control is not None:
        data["set"]["solver"]["step_control"] = step_control
    tmp_path.mkdir()
    sw, points = load_sweep(_write(tmp_path, data))
    res = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False)
    assert [g["solved"] for g in json.loads((res.run_dir / "metrics.json").read_text())["groups"]] == [2]
    row = next(r for r in res.rows if r["constants.K"] == 5.0)
    cfg = points[row["point"]].cfg
    solo = controller_metrics(cfg, *solve_controller(cfg, "mann", *build_loop(cfg, "mann"), record="minimal"))
    mine, theirs = _numbers(row), _numbers(solo)
    assert set(theirs) <= set(mine) and len(theirs) > 5
    return max(abs(mine[k] - v) / max(abs(v), 1e-6) for k, v in theirs.items())


def test_a_sweep_point_is_its_solo_run_whatever_its_batch_mates(tmp_path):
    """By default (step_control: auto) a sweep's batched solve with the fast solver steps each plant
    on its own: a point's metrics are its solo run's to rounding, though a stiff point (K = 50) shares
    its batch; with the shared step they move with the batch mate (inside the tolerance)."""
    assert _distance_from_solo(tmp_path / "auto", None) <= SOLO_ROUNDING
    assert _distance_from_solo(tmp_path / "shared", "shared") > 100 * SOLO_ROUNDING


def test_step_control_per_plant_needs_the_fast_solver():
    from mann_torch.runner.config import SolverSpec, parse_config

    with pytest.raises(ConfigError, match="needs solver='fast'") as info:
        parse_config({"solver": {"step_control": "per_plant"}})
    assert str(info.value).startswith("solver.step_control:")
    assert parse_config({"solver": {"solver": "fast", "step_control": "per_plant"}}).solver.step_control == (
        "per_plant"
    )
    assert SolverSpec(solver="fast").simulate_kwargs()["step_control"] == "shared"  # a single run
    assert SolverSpec(solver="fast").simulate_kwargs(batched=True)["step_control"] == "per_plant"
    assert SolverSpec().simulate_kwargs(batched=True)["step_control"] == "shared"  # torchdiffeq
    assert SolverSpec(solver="fast", step_control="shared").simulate_kwargs(batched=True)["step_control"] == (
        "shared"
    )


def test_diverging_point_is_reported_without_losing_the_others(tmp_path):
    p = _write(
        tmp_path,
        {
            "name": "fail",
            "set": {
                "plant": {"factory": "experiments.example_plants:cubic_first_order"},
                "controllers": {"nn": {"memory": "off", "K": 1.0}},
                "initial_state": [0.5],
                "horizon": 1.0,
                "changes": [{"t": 0.3, "kind": "scale", "value": 1.0}],
                "solver": {"rtol": 1e-6, "atol": 1e-8, "max_abs_state": 1e6},
                "output": {"tensorboard": False, "figures": False},
            },
            "grid": {"changes.0.value": [2.0, 1e6, 3.0]},
        },
    )
    sw, points = load_sweep(p)
    res = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False)
    run_dir, rows = res.run_dir, res.rows
    status = [r["status"] for r in rows]
    assert status == ["ok", "failed", "ok"]
    assert "diverged" in rows[1]["message"] or "solver failed" in rows[1]["message"]
    assert rows[0]["changes"] and rows[2]["changes"]
    meta = json.loads((run_dir / "metrics.json").read_text())
    assert meta["groups"][0]["mode"].startswith("one by one")


def test_large_groups_are_split_at_max_batch(tmp_path):
    p = _write(
        tmp_path,
        {
            "name": "split",
            "max_batch": 2,
            "set": {
                "controllers": {"mann": {"memory": "dynamic"}},
                "horizon": 0.2,
                "changes": [],
                "solver": {"rtol": 1e-5, "atol": 1e-7},
                "output": {"tensorboard": False, "figures": False},
            },
            "grid": {"constants.K": [10.0, 20.0, 30.0]},
        },
    )
    sw, points = load_sweep(p)
    res = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False)
    run_dir, rows = res.run_dir, res.rows
    meta = json.loads((run_dir / "metrics.json").read_text())
    assert [g["size"] for g in meta["groups"]] == [2, 1]
    assert [r["status"] for r in rows] == ["ok"] * 3


def test_sweep_cli_and_bad_sweep_config(tmp_path, capsys):
    p = _write(tmp_path, {"name": "x", "grid": {"constants.N": [-1]}})
    assert main(["sweep", str(p), "--out", str(tmp_path), "--no-progress"]) == 2
    assert "constants.N" in capsys.readouterr().err
    p = _write(tmp_path, {"name": "x", "zip": {"constants.K": [1, 2], "constants.c_w": [0.1]}})
    assert main(["sweep", str(p), "--out", str(tmp_path)]) == 2
    assert "zip" in capsys.readouterr().err
    p = _write(tmp_path, {"name": "x", "grod": {}})
    assert main(["sweep", str(p), "--out", str(tmp_path)]) == 2
    assert "grod" in capsys.readouterr().err
    assert not list(tmp_path.glob("x-*"))


def test_duplicate_solves_are_merged_before_the_split(tmp_path):
    """NN ignores c_w: its points are one solve even when max_batch would put them in different chunks."""
    p = _write(
        tmp_path,
        {
            "name": "dedup",
            "max_batch": 1,
            "set": {
                "controllers": {"nn": {"memory": "off"}},
                "horizon": 0.2,
                "changes": [],
                "solver": {"rtol": 1e-5, "atol": 1e-7},
                "output": {"tensorboard": False, "figures": False},
            },
            "grid": {"constants.c_w": [0.25, 0.5, 0.75], "initial_weights.seed": [0, 1]},
        },
    )
    sw, points = load_sweep(p)
    res = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False)
    run_dir, rows = res.run_dir, res.rows
    meta = json.loads((run_dir / "metrics.json").read_text())
    assert [(g["size"], g["solved"]) for g in meta["groups"]] == [(3, 1), (3, 1)]  # one chunk per seed
    assert [r["status"] for r in rows] == ["ok"] * 6
    by_seed = {}
    for r in rows:
        by_seed.setdefault(r["initial_weights.seed"], set()).add((r["group"], r["final_abs_error"]))
    assert all(len(v) == 1 for v in by_seed.values()) and len(by_seed) == 2


# -- failure paths -------------------------------------------------------------------------------
def _short_sweep(tmp_path, name="s", **extra):
    data = {
        "name": name,
        "base": str(SCEN1),
        "set": {
            "horizon": 0.3,
            "changes": [],
            "paper": None,
            "controllers": {"mann": {"memory": "dynamic"}},
            "solver": {"rtol": 1e-5, "atol": 1e-7},
            "output": {"tensorboard": False, "figures": False},
        },
        "grid": {"constants.N": [4, 5, 6]},
        **extra,
    }
    return _write(tmp_path, data)


def test_a_sweep_whose_points_fail_exits_1(tmp_path, capsys):
    p = _write(
        tmp_path,
        {
            "name": "fails",
            "set": {
                "plant": {"factory": "experiments.example_plants:cubic_first_order"},
                "controllers": {"nn": {"memory": "off", "K": 1.0}},
                "initial_state": [0.5],
                "horizon": 0.6,
                "changes": [{"t": 0.3, "kind": "scale", "value": 1.0}],
                "solver": {"rtol": 1e-6, "atol": 1e-8, "max_nfe": 400},
                "output": {"tensorboard": False, "figures": False},
            },
            "grid": {"changes.0.value": [1e6, 2e6]},
        },
    )
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("controller 'nn' failed" in ln for ln in err)
    [run_dir] = (tmp_path / "out").iterdir()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "failed"
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "failed"


def test_an_interrupted_sweep_keeps_its_finished_groups(tmp_path):
    """Ctrl-C in the third group (a factory parameter per group; its f raises KeyboardInterrupt once
    solving): the two finished groups' points are in points.csv, the status says interrupted."""
    _write_module(tmp_path)
    p = _write(
        tmp_path,
        {
            "name": "ctrlc",
            "set": {
                "plant": {"factory": "sweep_ctrl_c:make"},
                "controllers": {"nn": {"memory": "off"}},
                "initial_state": [0.0],
                "horizon": 0.3,
                "solver": {"rtol": 1e-5, "atol": 1e-7},
                "output": {"tensorboard": False, "figures": False},
            },
            "grid": {"plant.params.k": [0, 1, 2]},
        },
    )
    sw, points = load_sweep(p)
    with pytest.raises(KeyboardInterrupt) as info:
        run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False)
    run_dir = info.value.run_dir
    assert info.value.summary == "2 of 3 groups finished (2 of 3 results in points.csv)"
    assert info.value.resume == f"mann-torch sweep --resume {run_dir}"
    assert info.value.line().endswith(f"; finish it with mann-torch sweep --resume {run_dir}")
    assert sorted(p.name for p in (run_dir / "groups").iterdir()) == ["000001.json", "000002.json"]
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    assert len((run_dir / "points.csv").read_text().splitlines()) == 1 + 2
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "interrupted"


def _write_module(folder):
    (folder / "sweep_ctrl_c.py").write_text(
        "import mann_torch as mt\n\n\n"
        "def make(k=0):\n"
        "    calls = [0]\n\n"
        "    def f(x):\n"
        "        calls[0] += 1\n"
        "        if k == 2 and calls[0] > 50:\n"
        "            raise KeyboardInterrupt\n"
        "        return -x[..., 0]\n\n"
        "    one = lambda x: 1.0 + 0 * x[..., 0]\n"
        "    return mt.StrictFeedbackPlant([f], [one], [one])\n"
    )


@pytest.mark.parametrize("name", ["../../escaped", "a/b", "/tmp/abs", ".."])
def test_a_sweep_name_cannot_leave_the_output_folder(name, tmp_path, capsys):
    p = _short_sweep(tmp_path, name=name)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "name:" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path.parent / "escaped").exists()


def test_a_typo_in_a_sweeps_controller_is_refused(tmp_path, capsys):
    p = _short_sweep(tmp_path)
    assert main(["sweep", str(p), "--out", str(tmp_path), "--set", "set.controllers.man.K=3"]) == 2
    assert "set.controllers.man: no controller in set.controllers named 'man'" in capsys.readouterr().err
    p = _short_sweep(tmp_path, grid={"controllers.man.K": [1, 2]})
    assert main(["sweep", str(p), "--out", str(tmp_path)]) == 2
    assert "controllers.man: no controller named 'man'" in capsys.readouterr().err


def test_too_many_points_are_refused_before_any_is_resolved(tmp_path, capsys):
    grid = {
        "constants.c_w": list(range(100)),
        "constants.K": list(range(1, 101)),
        "initial_weights.seed": [0, 1],
    }
    p = _short_sweep(tmp_path, grid=grid)
    assert main(["sweep", str(p), "--out", str(tmp_path)]) == 2
    assert "grid: expected at most max_points = 10,000 points, got 20,000" in capsys.readouterr().err


def test_a_batch_too_big_for_memory_names_max_batch(tmp_path):
    p = _short_sweep(tmp_path, grid={"initial_weights.seed": list(range(40))})
    sw, points = load_sweep(p)
    with pytest.raises(ConfigError, match="max_batch") as info:
        run_sweep(sw, points, out_dir=tmp_path / "out", progress=False, max_memory=2_000_000)
    assert info.value.key == "max_batch" and "40 plants" in str(info.value)
    assert not (tmp_path / "out").exists()


def test_a_summary_key_that_is_not_swept_is_refused(tmp_path, capsys):
    p = _short_sweep(tmp_path, summary={"x": "constants.c_w"})
    assert main(["sweep", str(p), "--out", str(tmp_path)]) == 2
    assert (
        "summary.x: expected one of the swept keys ['constants.N'], got 'constants.c_w'"
        in capsys.readouterr().err
    )


@pytest.mark.parametrize(
    "extra, parent, child",
    [
        ({"grid": {"constants.K": [10, 20], "constants": [{"K": 5}]}}, "constants", "constants.K"),
        (
            {"grid": {"initial_state": [[0.0, 0.0]]}, "zip": {"initial_state.0": [1.0, 2.0]}},
            "initial_state",
            "initial_state.0",
        ),
    ],
)
def test_a_swept_key_and_its_swept_parent_are_refused(extra, parent, child, tmp_path, capsys):
    p = _short_sweep(tmp_path, **extra)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert (
        f"{child}: a key and its parent may not both be swept (in grid or zip): {parent!r} and {child!r}"
        in err
    )
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_an_empty_controller_list_is_refused(tmp_path, capsys):
    p = _short_sweep(tmp_path)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--set", "controllers=[]"]) == 2
    assert "controllers: expected at least one controller name, got an empty list" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_an_unknown_controller_in_the_sweeps_list_names_the_key(tmp_path, capsys):
    p = _short_sweep(tmp_path)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--set", "controllers=[mann, bogus]"]) == 2
    assert "controllers: expected controller names from ['mann'], got ['bogus']" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_summary_change_beyond_the_changes_is_refused(tmp_path, capsys):
    changes = [{"t": 0.1, "kind": "scale", "value": 2.0}]  # one change within the horizon
    p = _short_sweep(tmp_path, summary={"change": 2})
    args = ["sweep", str(p), "--out", str(tmp_path / "out"), "--no-progress", "--set"]
    assert main([*args, f"set.changes={json.dumps(changes)}"]) == 2
    assert (
        "summary.change: expected at most 1 (the changes within the horizon), got 2 "
        "(the figure would be empty)" in capsys.readouterr().err
    )
    assert not (tmp_path / "out").exists()
    assert main(args + ["summary.change=1"]) == 0  # no changes at all: no figure, and a note says so
    assert "summary.png not written (no changes within the horizon)" in capsys.readouterr().err
    assert not list((tmp_path / "out").glob("s-*/summary.png"))


def test_the_monte_carlo_study_is_a_million_loops_and_runs_reduced(tmp_path):
    """configs/sweeps/monte_carlo.yaml: 10^6 points under its explicit max_points; the reduced grid of
    its header runs (here with a short horizon)."""
    from mann_torch.runner.sweep import SweepConfig, read_sweep_source

    path = ROOT / "configs" / "sweeps" / "monte_carlo.yaml"
    source = read_sweep_source(path)
    assert SweepConfig.model_validate(source["sweep"]).n_points() == 10**6
    with pytest.raises(ConfigError, match="max_points = 999,999"):
        read_sweep_source(path, ["max_points=999999"])
    reduced = (
        "grid={initial_weights.seed: [0, 1, 2, 3], initial_state.0: [0.0, 0.05], initial_state.1: [0.0], "
        "constants.K: [20, 30], constants.c_w: [0.75]}"
    )
    assert reduced.replace(" ", "") in "".join(path.read_text().replace("#", "").split())
    sw, points = load_sweep(path, [reduced, "set.horizon=0.5", "set.changes=[]"])
    rows = run_sweep(sw, points, out_dir=tmp_path, base_dir=path.parent, progress=False).rows
    assert len(rows) == 16 and all(r["status"] == "ok" for r in rows)


# -- overrides of a sweep file's dotted-key sections, one row per case ---------------------------
SWEEP_OVERRIDES = [
    # (case, --set items, the sweep's grid, its set (the keys given), or the error's text)
    ("grid entry by dotted key", ["grid.constants.K=[20]"], {"constants.N": [4, 5, 6], "constants.K": [20]}),
    ("grid entry replaced", ["grid.constants.N=[4]"], {"constants.N": [4]}),
    ("grid entry of a list index", ["grid.initial_state.0=[0.0, 0.01]"], None),
    ("set entry by dotted key", ["set.constants.C_w=5"], {"set": {"constants.C_w": 5}}),
    (
        "set into its controllers",
        ["set.controllers.mann.K=30"],
        {"set": {"controllers": {"mann": {"K": 30}}}},
    ),
    ("set typo in its controllers", ["set.controllers.man.K=3"], "no controller in set.controllers named"),
    # a grid value JSON has no word for reaches the point as the float it is, not the string 'NaN'
    ("grid value .nan", ["grid.constants.c_w=[.nan, 0.5]"], r"constants.c_w: Input should be .*, got nan$"),
    ("grid value .inf", ["grid.constants.K=[.inf]"], r"constants.K: .*, got inf$"),
    ("grid value -.inf in a list", ["grid.initial_state=[[-.inf, 0.0]]"], r"initial_state.0: .*, got -inf$"),
]


@pytest.mark.parametrize("case, items, expect", SWEEP_OVERRIDES, ids=[c[0] for c in SWEEP_OVERRIDES])
def test_overrides_of_a_sweeps_dotted_key_sections(case, items, expect, tmp_path):
    from mann_torch.runner.sweep import read_sweep_source

    p = _short_sweep(tmp_path)
    if isinstance(expect, str) and expect.endswith("$"):  # refused as each point is resolved
        _, points = load_sweep(p, items)
        with pytest.raises(ConfigError, match=expect) as info:
            list(points)
        assert "'NaN'" not in str(info.value) and "'Infinity'" not in str(info.value)
        return
    if isinstance(expect, str):
        with pytest.raises(ConfigError, match=expect):
            read_sweep_source(p, items)
        return
    sweep = read_sweep_source(p, items)["sweep"]
    if expect is None:
        assert sweep["grid"]["initial_state.0"] == [0.0, 0.01]
    elif "set" in expect:
        for k, v in expect["set"].items():
            assert sweep["set"][k] == v if not isinstance(v, dict) else sweep["set"][k]["mann"]["K"] == 30
    else:
        assert sweep["grid"] == expect


def test_grid_override_by_dotted_key_runs_a_sweep_and_loads_a_study(tmp_path, capsys):
    """``--set grid.constants.K=[20]`` (the study module's own example) for a sweep and a study."""
    from mann_torch.runner.study import load_study

    p = _short_sweep(tmp_path)
    assert (
        main(
            ["sweep", str(p), "--out", str(tmp_path / "o"), "--no-progress", "--set", "grid.constants.K=[20]"]
        )
        == 0
    )
    assert "3 points" in capsys.readouterr().out
    _, sw, points = load_study(
        ROOT / "configs" / "studies" / "pareto_scenario1.yaml",
        ["grid.constants.K=[20]", "study.oracle.point=0"],
    )
    assert sw.grid["constants.K"] == [20] and {p.cfg.constants.K for p in points} == {20.0}


def test_a_sweeps_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = _short_sweep(tmp_path)
    assert main(["sweep", str(p), "--out", "", "--no-progress"]) == 2
    assert "--out: expected a folder" in capsys.readouterr().err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["sweep.yaml"]


def test_a_points_controllers_share_one_plant_built_once(tmp_path):
    """run, sweep and study build loops with one function (builders.build_loops): a point's
    controllers of one group share its plant, so where the group is solved a factory is called once
    per point, not once per (point, controller); the driver calls it once for the memory check to
    know the plant's order and once for the one point it builds and checks (the points differ only
    in their seeds: one structure class)."""
    sys.modules.pop("sweep_counted_plant", None)
    (tmp_path / "sweep_counted_plant.py").write_text(
        "import mann_torch as mt\n\nBUILT = []\n\n\n"
        "def make():\n"
        "    BUILT.append(1)\n"
        "    one = lambda x: 1.0 + 0 * x[..., 0]\n"
        "    return mt.StrictFeedbackPlant([lambda x: -x[..., 0]], [one], [one])\n"
    )
    p = _write(
        tmp_path,
        {
            "name": "counted",
            "set": {
                "plant": {"factory": "sweep_counted_plant:make"},
                "controllers": {"nn": {"memory": "off"}, "nn_8": {"memory": "off", "C_w": 8, "C_v": 8}},
                "initial_state": [0.0],
                "horizon": 0.2,
                "solver": {"rtol": 1e-5, "atol": 1e-7},
                "output": {"tensorboard": False, "figures": False},
            },
            "grid": {"initial_weights.seed": [0, 1, 2]},
        },
    )
    sw, points = load_sweep(p)
    res = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False)
    assert not res.failed and len(res.rows) == 6 and len(res.timing) == 1  # one group of both
    assert len(sys.modules["sweep_counted_plant"].BUILT) == 1 + 1 + len(points)


def test_a_backend_is_one_small_protocol_on_typed_groups(tmp_path):
    """The backends share one Protocol (open, solve, close), and what they are given is the plan:
    typed groups of arrays (each member's point index, controller and rank, the distinct solves,
    where each member's solve is) over the points."""
    import inspect

    from mann_torch.runner.ray_backend import RayBackend
    from mann_torch.runner.sweep import Backend, Group, LocalBackend, Plan

    for cls in (LocalBackend, RayBackend):
        for name in ("open", "solve", "close"):
            assert inspect.signature(getattr(cls, name)).parameters.keys() == (
                inspect.signature(getattr(Backend, name)).parameters.keys()
            ), (cls, name)

    seen = []

    class Recording(LocalBackend):
        def solve(self, plan, todo):
            assert isinstance(plan, Plan)
            seen.extend(plan.groups[gi] for gi in todo)
            yield from super().solve(plan, todo)

    sw, points = load_sweep(_short_sweep(tmp_path))
    run_sweep(sw, points, out_dir=tmp_path / "out", progress=False, backend=Recording(progress=False))
    assert seen and all(isinstance(g, Group) for g in seen)
    members = [m for g in seen for m in g.members]
    assert sorted(members) == sorted((p.index, c) for p in points for c in p.cfg.controllers)
    assert all(len(g.where) == len(g) and max(g.where) < len(g.unique) for g in seen)
    for g in seen:  # a member's rank is its controller's place among its point's
        for p, c, r in zip(g.points, g.controllers, g.ranks):
            assert list(points[p].cfg.controllers)[r] == c


def _solve_fingerprint(loop, x0) -> bytes:
    """A digest of every buffer a solve of ``loop`` from ``x0`` reads (less the constants its memory
    mode leaves unused), its changes and ``x0``: the sweep merged solves by this before it merged
    them by their configs."""
    import hashlib

    import numpy as np
    import torch

    steps = list(loop.controller.steps)
    skip = set()
    for i, st in enumerate(steps):
        if st.memory == "off":
            skip |= {f"controller.steps.{i}.c_w", f"controller.steps.{i}.mu"}
        elif st.memory == "static":
            skip.add(f"controller.steps.{i}.mu")
    if not any(st.memory == "dynamic" for st in steps):
        skip.add("controller.k_z")
    h = hashlib.sha256()

    def add(tag, v):
        a = np.ascontiguousarray(torch.as_tensor(v).detach().cpu().numpy())
        h.update(f"{tag}|{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())

    for name, buf in loop.named_buffers():
        if name not in skip:
            add(name, buf)
    for c in loop.changes.changes:
        add(f"change|{c.t!r}|{c.kind}|{c.components}", c.value)
    add("x0", x0)
    return h.digest()


def _groups_by_every_loop(points, base_dir, max_batch):
    """The grouping as it was when the driver built every loop: the structure key and the solve
    fingerprint read from each (point, controller)'s loop; each group as its members
    ``[point, controller]`` and ``where``."""
    from mann_torch.runner.batching import chunk_solves
    from mann_torch.runner.builders import build_loops
    from mann_torch.runner.plan import structure_key

    by_key = {}
    for p in points:
        for name, (loop, x0) in build_loops(p.cfg, base_dir=base_dir).items():
            by_key.setdefault(structure_key(loop, p.cfg), []).append(
                ([p.index, name], _solve_fingerprint(loop, x0))
            )
    groups = []
    for members in by_key.values():
        first, unique, where = {}, [], []
        for m, fp in members:
            if fp not in first:
                first[fp] = len(unique)
                unique.append(m)
            where.append(first[fp])
        groups += [
            (mine, list(w)) for mine, _, w in chunk_solves([m for m, _ in members], unique, where, max_batch)
        ]
    return groups


def _shrunk_committed(path):
    """A committed sweep or study file as a sweep mapping, each grid key and the zip cut to their
    first two values (every kind of value the file sweeps is kept, at a size a test can build)."""
    raw = yaml.safe_load(path.read_text())
    raw.pop("study", None)
    raw["grid"] = {k: v[:2] for k, v in (raw.get("grid") or {}).items()}
    raw["zip"] = {k: v[:2] for k, v in (raw.get("zip") or {}).items()}
    raw["max_points"] = 10_000
    return raw


COMMITTED = sorted((ROOT / "configs" / "sweeps").glob("*.yaml")) + sorted(
    (ROOT / "configs" / "studies").glob("*.yaml")
)


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_structure_classes_group_the_committed_sweeps_as_every_loops_key_does(path):
    from mann_torch.runner.plan import make_plan, structure_class
    from mann_torch.runner.sweep import sweep_from_mapping

    sw, points = sweep_from_mapping(_shrunk_committed(path), path)
    plan = make_plan(sw, points, base_dir=path.parent)
    old = _groups_by_every_loop(points, path.parent, sw.max_batch)
    assert [plan.members(gi) for gi in range(len(plan.groups))] == [m for m, _ in old]
    assert [list(g.where) for g in plan.groups] == [w for _, w in old]
    classes = {structure_class(p.cfg, c) for p in points for c in p.cfg.controllers}
    assert len(classes) < plan.jobs  # the classes do save builds: the swept values share them


def test_a_structure_class_splits_what_changes_a_loops_shapes_and_only_that():
    from mann_torch.runner.config import parse_config, read_config_file
    from mann_torch.runner.sweep import structure_class

    base = read_config_file(SCEN1)

    def cls(**over):
        data = json.loads(json.dumps(base))
        for k, v in over.items():
            section, field = k.split(".")
            data.setdefault(section, {})[field] = v
        return structure_class(parse_config(data), "mann")

    same = [
        cls(),
        cls(**{"constants.K": 40}),
        cls(**{"constants.c_w": 0.1}),
        cls(**{"initial_weights.seed": 3}),
    ]
    assert len(set(same)) == 1
    for over in ({"constants.N": 12}, {"constants.n_s": 2}, {"solver.rtol": 1e-6}, {"settling.band": 1e-2}):
        assert cls(**over) != cls(), over


def test_a_group_carries_its_points_values_and_its_worker_builds_the_same_results(tmp_path):
    """The driver keeps no loop and a group's task carries no loop: the worker resolves the points
    from the base config and their swept values and builds their loops, and its metrics are the
    in-process backend's."""
    import pickle

    from mann_torch.runner.plan import make_plan, resolve_point
    from mann_torch.runner.sweep import LocalBackend, set_base, solve_group_task, sweep_source

    sw, points = load_sweep(
        _short_sweep(tmp_path, grid={"initial_weights.seed": [0, 1, 2], "constants.c_w": [0.5]}, max_batch=2)
    )
    plan = make_plan(sw, points, base_dir=tmp_path)
    assert b"mann_torch.closed_loop" not in pickle.dumps(plan.groups)  # the driver keeps no loop
    assert [len(g.unique) for g in plan.groups] == [2, 1]
    local = dict(LocalBackend(progress=False).solve(plan, [0, 1]))
    base = set_base(sw, sweep_source(sw)["base"])
    for gi in range(len(plan.groups)):
        task = plan.task(gi)
        assert b"mann_torch.closed_loop" not in pickle.dumps(task)
        metrics, mode, _ = solve_group_task(
            task, lambda _, values: resolve_point(base, values, sw.controllers)
        )
        untimed = [
            [{k: v for k, v in m.items() if k != "solve_time_s"} for m in ms]
            for ms in (metrics, local[gi]["metrics"])
        ]
        assert mode == "batched" and untimed[0] == untimed[1]


def test_a_point_whose_own_seed_may_not_start_is_a_failed_row_and_the_others_solve(tmp_path):
    """The driver checks one point of each class (seed 0 here, whose largest weight is 3.05); seed
    3's normal weights reach 3.34, past solver.max_abs_state = 3.1, so its row fails at the start,
    naming the key, and its group mates are solved as if it were not there."""
    extra = {
        "initial_weights": {"scheme": "normal", "scale": 1.0},
        "solver": {"rtol": 1e-5, "atol": 1e-7, "max_abs_state": 3.1},
    }
    p = _short_sweep(tmp_path, grid={"initial_weights.seed": [0, 1, 3]})
    data = yaml.safe_load(p.read_text())
    data["set"].update(extra)
    p.write_text(yaml.safe_dump(data))
    sw, points = load_sweep(p)
    res = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False)
    by_seed = {r["initial_weights.seed"]: r for r in res.rows}
    assert by_seed[0]["status"] == by_seed[1]["status"] == "ok"
    bad = by_seed[3]
    assert bad["status"] == "failed" and bad["stage"] == "start"
    assert bad["message"].startswith(
        "initial_weights.scale: controller 'mann' starts with a weight of magnitude 3.3"
    )
    assert res.failed == [bad] and res.timing[0]["solved"] == 3
    # the point that may not start is a failed row wherever it is in the grid, never a refusal of
    # the sweep (the driver's check of a class leaves the seeded weights to each point)
    first = run_sweep(
        *load_sweep(_seeds_only(p, [3, 0, 1], tmp_path)), out_dir=tmp_path / "first", progress=False
    )
    assert [r["status"] for r in first.rows] == ["failed", "ok", "ok"] and first.rows[0]["stage"] == "start"
    alone = run_sweep(
        *load_sweep(_seeds_only(p, [0, 1], tmp_path)), out_dir=tmp_path / "alone", progress=False
    )
    for r, s in zip(alone.rows, [by_seed[0], by_seed[1]]):
        assert r["changes"] == s["changes"] and r["final_abs_error"] == s["final_abs_error"]


def _seeds_only(p, seeds, tmp_path):
    data = yaml.safe_load(p.read_text())
    data["grid"] = {"initial_weights.seed": seeds}
    q = tmp_path / "alone.yaml"
    q.write_text(yaml.safe_dump(data))
    return q


def test_a_grid_too_big_for_the_driver_is_refused_before_any_point_is_resolved(tmp_path):
    """10^7 points with max_points raised: the driver's bookkeeping is estimated from the grid's
    size and refused, naming grid, in well under a second (nothing resolved, nothing written)."""
    import time

    from mann_torch.runner.plan import DRIVER_BYTES_PER_JOB

    p = _short_sweep(
        tmp_path,
        grid={"initial_weights.seed": list(range(10_000)), "constants.K": [float(k) for k in range(1, 1001)]},
        max_points=10**8,
    )
    sw, points = load_sweep(p)
    assert len(points) == 10**7
    t0 = time.perf_counter()
    with pytest.raises(
        ConfigError, match=r"^grid: planning the sweep's 10,000,000 \(point, controller\) pairs needs about"
    ) as info:
        run_sweep(
            sw, points, out_dir=tmp_path / "out", progress=False, max_memory=10**7 * DRIVER_BYTES_PER_JOB // 2
        )
    assert time.perf_counter() - t0 < 1.0 and info.value.key == "grid"
    assert not (tmp_path / "out").exists()
    # the points themselves are the grid's (in the file's key order, the last key fastest),
    # resolved only when asked for
    assert list(sw.grid) == ["constants.K", "initial_weights.seed"]
    assert points.values(10**7 - 1) == {"constants.K": 1000.0, "initial_weights.seed": 9_999}
    point = points[1_234_567]
    assert point.cfg.constants.K == 124.0 and point.values["initial_weights.seed"] == 4_567


def test_an_interrupted_resume_derives_its_outputs_from_its_finished_groups_only(tmp_path):
    """A group file --resume found damaged (to be solved again) is no result: interrupted before it
    is solved again, the outputs hold the finished groups' rows alone, the status says
    interrupted, and the typed interrupt comes out (not an error of the damaged file)."""
    from mann_torch.runner.rundir import Interrupted
    from mann_torch.runner.sweep import LocalBackend, resume_sweep

    p = _short_sweep(tmp_path, grid={"initial_weights.seed": [0, 1, 2]}, max_batch=1)
    sw, points = load_sweep(p)
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False).run_dir
    damaged = run_dir / "groups" / "000003.json"
    doc = json.loads(damaged.read_text())
    doc["metrics"] = doc["metrics"][:0]  # a whole JSON file, but not the group's rows
    damaged.write_text(json.dumps(doc))

    class Stops(LocalBackend):
        def solve(self, plan, todo):
            assert todo == [2]
            raise KeyboardInterrupt
            yield

    with pytest.raises(Interrupted) as info:
        resume_sweep(run_dir, progress=False, backend=Stops(progress=False))
    assert "2 of 3 groups finished" in info.value.line()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    rows = (run_dir / "points.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 and all(not r.startswith("2,") for r in rows[1:])
    # the table of an interrupted sweep says that it is one, above its rows
    assert "**Interrupted: the rows of 2 of 3 groups only**" in (run_dir / "points.md").read_text()


def test_the_run_directory_a_worker_is_told_is_absolute(tmp_path, monkeypatch):
    """Workers may run in another folder (a Ray node): the run directory in a group's task, where
    a Ray worker marks each run of the task, is absolute whatever --out was."""
    from pathlib import Path

    from mann_torch.runner.sweep import LocalBackend

    seen = []

    class Recording(LocalBackend):
        def solve(self, plan, todo):
            seen.append(plan.task(todo[0])["run_dir"])
            yield from super().solve(plan, todo)

    p = _short_sweep(tmp_path, grid={"constants.N": [4]})
    monkeypatch.chdir(tmp_path)
    sw, points = load_sweep(p)
    res = run_sweep(sw, points, out_dir="relative-out", progress=False, backend=Recording(progress=False))
    assert Path(seen[0]).is_absolute() and Path(seen[0]) == (tmp_path / res.run_dir).resolve()


def test_a_sweep_whose_results_would_not_fit_the_disk_is_refused_before_any_point(tmp_path, monkeypatch):
    """The store's size is estimated from the grid (STORE_BYTES_PER_ROW per result) against the
    space free under the output folder, before any point is resolved or anything written."""
    import shutil
    from collections import namedtuple

    from mann_torch.runner import plan as plan_module

    p = _short_sweep(tmp_path, grid={"initial_weights.seed": list(range(100))})
    sw, points = load_sweep(p)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(
        shutil, "disk_usage", lambda path: usage(10**9, 10**9, 50 * plan_module.STORE_BYTES_PER_ROW)
    )
    from mann_torch.runner import sweep as sweep_module

    def planned(*args, **kwargs):
        raise AssertionError("the points were planned before the disk was checked")

    monkeypatch.setattr(sweep_module, "make_plan", planned)
    with pytest.raises(
        ConfigError, match=r"^grid: the sweep's 100 results need about .* on disk .* free under"
    ) as info:
        run_sweep(sw, points, out_dir=tmp_path / "out" / "deeper", progress=False)
    assert info.value.key == "grid" and str(tmp_path) in str(info.value)
    assert not (tmp_path / "out").exists()

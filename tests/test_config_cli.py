"""Config schema, overrides and the CLI: bad input exits 2 with a one-line message naming the key."""

import json

import numpy as np
import pytest
import yaml
from helpers import ROOT

from mann_torch.runner.cli import main
from mann_torch.runner.config import apply_overrides, dump_config, load_config, parse_config, yaml_load

SCEN1 = ROOT / "configs" / "scenario1.yaml"
FAST = [
    "--set",
    "horizon=0.3",
    "--set",
    "output.tensorboard=false",
    "--set",
    "output.figures=false",
    "--set",
    "solver.rtol=1e-5",
    "--set",
    "solver.atol=1e-7",
    "--set",
    "changes=[]",
    "--no-progress",
]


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


BAD = [
    (["--set", "constants.Q=1"], "constants.Q"),  # unknown key
    (["--set", "foo=1"], "foo"),  # unknown top-level key
    (["--set", "constants.N=-3"], "constants.N"),  # negative N
    (["--set", "constants.N=2.5"], "constants.N"),  # wrong type
    (["--set", "constants.K=abc"], "constants.K"),  # wrong type
    (["--set", "constants.K=0"], "constants.K"),  # K must be > 0
    (["--set", "constants.kappa=-1"], "constants.kappa"),  # negative kappa
    (["--set", "controllers={}"], "controllers"),  # empty controller list
    (["--set", "controllers.nn.memory=sometimes"], "controllers.nn.memory"),
    (["--set", "changes=[{t: 40, kind: scale, value: 2}]"], "changes.0.t"),  # change outside the horizon
    (["--set", "changes=[{t: 1, kind: multiply, value: 2}]"], "changes.0.kind"),
    (["--set", "changes={scenario: 4}"], "changes"),
    (["--set", "reference.kind=sawtooth"], "reference"),
    (["--set", "solver.method=rk45"], "solver.method"),
    (["--set", "solver.method=rk4"], "solver.step_size"),  # fixed step needs a step size
    (["--set", "solver.rtol=-1"], "solver.rtol"),
    (["--set", "horizon=0"], "horizon"),
    (["--set", "initial_state=[0, 0, 0]"], "initial_state"),
    (["--set", "initial_weights.scheme=gaussian"], "initial_weights.scheme"),
    (["--set", "initial_weights.file=/nonexistent/w.npz"], "initial_weights.file"),  # missing file
    (["--set", "plant.factory=nocolon"], "plant.factory"),
    (["--set", "plant={factory: 'no_such_module:f'}"], "plant.factory"),
    (["--set", "plant.factory=no_such_module:f"], "plant.factory"),  # both name (paper) and factory
    (["--set", "plant.params.c=1"], "plant.params.c"),
    (["--set", "constants.K"], "constants.K"),  # malformed override
    (["--set", "=3"], "--set"),  # malformed override
    (["--set", "paper.settling_times.mlp=[1.0]"], "paper.settling_times"),
    (["--set", "name=has space"], "name"),
]


@pytest.mark.parametrize("args, key", BAD, ids=[b[1] + "-" + str(i) for i, b in enumerate(BAD)])
def test_bad_config_exits_2_naming_the_key(args, key, tmp_path, capsys):
    rc = main(["run", str(SCEN1), "--out", str(tmp_path)] + FAST + args)
    err = capsys.readouterr().err
    assert rc == 2
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert key in lines[0], lines[0]
    assert not list(tmp_path.iterdir()), "a failed config must not create a run directory"


def test_missing_config_file(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err


def test_invalid_yaml(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text("constants: {K: [1, 2\n")
    assert main(["run", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not valid YAML" in err and len(err.strip().splitlines()) == 1


def test_weights_file_with_wrong_shape(tmp_path, capsys):
    w = tmp_path / "w.npz"
    np.savez(w, W_hat_1=np.zeros(7), V_hat_1=np.zeros((5, 6)), W_hat_2=np.zeros(7), V_hat_2=np.zeros((37, 6)))
    rc = main(
        ["run", str(SCEN1), "--out", str(tmp_path / "o")] + FAST + ["--set", f"initial_weights.file={w}"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "initial_weights.file" in err and "(5, 6)" in err


def test_print_config(capsys):
    assert main(["run", str(SCEN1), "--print-config", "--set", "constants.K=25"]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    assert out["constants"]["K"] == 25 and out["controllers"]["mann_cw0"]["c_w"] == 0


def test_run_writes_a_new_directory_every_time(tmp_path, capsys):
    for _ in range(2):
        assert main(["run", str(SCEN1), "--out", str(tmp_path)] + FAST) == 0
    dirs = sorted(tmp_path.iterdir())
    assert len(dirs) == 2 and dirs[0] != dirs[1]
    for d in dirs:
        m = json.loads((d / "metrics.json").read_text())
        assert set(m["controllers"]) == set(load_config(SCEN1).controllers)
        assert (d / "config.yaml").is_file() and (d / "table.md").is_file()
        assert not list(d.glob("*.tmp*"))
    # the resolved config reproduces the run's config
    cfg = load_config(dirs[0] / "config.yaml")
    assert cfg.horizon == 0.3


def test_weights_npz_round_trip(tmp_path):
    """Weights written by one run load back through initial_weights.file and give the same trajectory."""
    import mann_torch as mt
    from mann_torch.runner.builders import build_loop

    cfg = load_config(SCEN1, ["horizon=0.2", "changes=[]"])
    loop, x0 = build_loop(cfg, "mann")
    w = {k: v.numpy() for k, v in loop.controller.weights_dict().items()}
    np.savez(tmp_path / "w.npz", **w)
    cfg2 = load_config(
        SCEN1,
        [
            "horizon=0.2",
            "changes=[]",
            f"initial_weights.file={tmp_path / 'w.npz'}",
            "initial_weights.seed=99",
        ],
    )
    loop2, _ = build_loop(cfg2, "mann")
    a = mt.simulate(loop, x0, (0, 0.2), rtol=1e-6, atol=1e-8)
    b = mt.simulate(loop2, x0, (0, 0.2), rtol=1e-6, atol=1e-8)
    assert (a.x - b.x).abs().max() == 0

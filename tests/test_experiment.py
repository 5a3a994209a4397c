"""End to end: the paper's claim, a smoke run of every config, metrics.json layout, reproduce."""

import json

import pytest
from helpers import ROOT

from mann_torch.changes import paper_scenario
from mann_torch.runner.cli import main
from mann_torch.runner.config import ScenarioSpec, load_config
from mann_torch.runner.experiment import run_experiment

CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


def _config_change_times(cfg) -> list[float]:
    """The distinct change times the config defines strictly inside (0, horizon)."""
    if isinstance(cfg.changes, ScenarioSpec):
        ts = [c.t for c in paper_scenario(cfg.changes.scenario).changes]
    else:
        ts = [c.t for c in cfg.changes]
    return sorted({float(t) for t in ts if 0 < t < cfg.horizon})


def test_paper_claim_scenario1(tmp_path):
    """Paper constants, scenario 1: MANN settles >= 20% faster than NN after the 2nd and 3rd change;
    c_w = 0 is within 10% of NN."""
    cfg = load_config(
        ROOT / "configs" / "scenario1.yaml",
        [
            "controllers={nn: {memory: 'off'}, mann: {memory: dynamic}, mann_cw0: {memory: dynamic, c_w: 0}}",
            "output.tensorboard=false",
            "output.figures=false",
            "output.save_trajectory=false",
            "output.progress=false",
        ],
    )
    res = run_experiment(cfg, out_dir=tmp_path)
    m = res.metrics["controllers"]
    for i in (1, 2):  # 2nd and 3rd change
        nn, mann, cw0 = (m[k]["changes"][i]["settling_time"] for k in ("nn", "mann", "mann_cw0"))
        assert None not in (nn, mann, cw0)
        assert mann <= 0.8 * nn, f"change {i + 1}: MANN {mann:.2f} s vs NN {nn:.2f} s"
        assert abs(cw0 - nn) <= 0.1 * nn, f"change {i + 1}: c_w = 0 {cw0:.2f} s vs NN {nn:.2f} s"


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_every_config_runs_shortened(path, tmp_path):
    cfg = load_config(
        path,
        [
            "horizon=6",
            "solver.rtol=1e-5",
            "solver.atol=1e-7",
            "output.progress=false",
            "output.max_points=200",
        ],
    )
    res = run_experiment(cfg, out_dir=tmp_path, base_dir=path.parent)
    assert res.ok, res.metrics
    d = res.run_dir
    m = json.loads((d / "metrics.json").read_text())
    assert m["controllers"] and set(m["controllers"]) == set(cfg.controllers)
    expected = _config_change_times(cfg)
    assert expected, "every config has a change inside the shortened horizon"
    assert m["change_times"] == pytest.approx(expected)
    for name, cm in m["controllers"].items():
        assert cm["status"] == "ok"
        assert len(cm["changes"]) == len(expected)  # one entry per change inside the horizon
        assert [ch["t"] for ch in cm["changes"]] == pytest.approx(expected)
        for ch in cm["changes"]:
            assert {"t", "settling_time", "peak_abs_error"} <= set(ch)
    assert (d / "table.md").read_text().startswith("# ")
    assert list((d / "tensorboard").iterdir())
    assert (d / "figures" / "response.png").stat().st_size > 1000


def test_reproduce_command(tmp_path, capsys):
    rc = main(
        [
            "reproduce",
            "--configs",
            str(ROOT / "configs"),
            "--out",
            str(tmp_path),
            "--no-progress",
            "--set",
            "horizon=6",
            "--set",
            "solver.rtol=1e-5",
            "--set",
            "solver.atol=1e-7",
            "--set",
            "output.tensorboard=false",
            "--set",
            "output.figures=false",
            "--set",
            "controllers={nn: {memory: 'off'}, mann: {memory: dynamic}}",
        ]
    )
    assert rc == 0
    [root] = list(tmp_path.iterdir())
    report = (root / "reproduction.md").read_text()
    assert report.count("## scenario") == 3
    assert len([p for p in root.iterdir() if p.is_dir()]) == 3

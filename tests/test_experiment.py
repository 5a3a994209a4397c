"""End to end: the paper's claim, a smoke run of every config, metrics.json layout, reproduce."""

import json
import time

import numpy as np
import pytest
from helpers import ROOT
from runner_helpers import QUIET, SCEN1, SHORT, write

from mann_torch.changes import paper_scenario
from mann_torch.errors import ConfigError
from mann_torch.runner.cli import main
from mann_torch.runner.config import ScenarioSpec, load_config
from mann_torch.runner.experiment import prepare_experiment, run_experiment, scalar_metrics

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


# scenario 1 in the default suite; the others (the 3rd order also in test_scenarios) with -m slow
@pytest.mark.parametrize(
    "path",
    [p if p.stem == "scenario1" else pytest.param(p, marks=pytest.mark.slow) for p in CONFIGS],
    ids=[p.stem for p in CONFIGS],
)
def test_every_config_runs_shortened(path, tmp_path):
    cfg = load_config(
        path,
        [
            "horizon=6",
            "solver.solver=fast",  # end to end through the runner; torchdiffeq: test_paper_claim_scenario1
            "solver.rtol=1e-5",
            "solver.atol=1e-7",
            "output.progress=false",
            "output.tensorboard_points=200",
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
    for cm in m["controllers"].values():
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


# -- failure paths -------------------------------------------------------------------------------
CUBIC = (
    "name: cubic\nplant: {factory: 'experiments.example_plants:cubic_first_order'}\n"
    "initial_state: [0.0]\nhorizon: 1.0\ncontrollers: {nn: {memory: 'off'}, mann: {memory: dynamic}}\n"
    "solver: {rtol: 1.0e-6, atol: 1.0e-8, max_nfe: 600}\n"
)


def _cubic(tmp_path, changes="[{t: 0.3, kind: scale, value: 1000}]", extra=QUIET):
    return load_config(write(tmp_path, "cubic.yaml", CUBIC + f"changes: {changes}\n" + extra))


def test_a_run_whose_every_controller_fails_keeps_what_was_solved(tmp_path):
    """The windows solved whole keep their metrics, the partial trajectories are written under their
    own names with complete = False, the table marks the failures, the status says failed."""
    cfg = _cubic(tmp_path, changes="[{t: 0.2, kind: scale, value: 1.0}, {t: 0.3, kind: scale, value: 1000}]")
    res = run_experiment(cfg, out_dir=tmp_path / "out")
    assert not res.ok and res.metrics["status"] == "failed"
    d = res.run_dir
    assert json.loads((d / "status.json").read_text())["status"] == "failed"
    for name in ("nn", "mann"):
        m = res.metrics["controllers"][name]
        assert m["status"] == "failed" and m["t_reached"] >= 0.3 - 1e-12
        first, second = m["changes"]
        assert not first.get("incomplete") and first["t_next"] == 0.3  # [0.2, 0.3) solved whole
        assert second["incomplete"] and second["settling_time"] is None
        with np.load(d / f"trajectory_{name}.partial.npz") as npz:
            assert not bool(npz["complete"]) and float(npz["t"][-1]) == m["t_reached"]
        assert m["trajectory_file"] == f"trajectory_{name}.partial.npz"
        assert not res.trajectories[name].complete
    assert not list(d.glob(f"trajectory_{name}.npz"))
    table = (d / "table.md").read_text()
    assert "**Run status: failed** (2 of 2 controllers ran, 2 failed)" in table
    assert "| nn | not settled | failed in [0.3, 1] s | – | – |" in table and len(res.failures) == 2


def test_a_complete_run_says_so_everywhere(tmp_path):
    cfg = load_config(SCEN1, SHORT + ["controllers={mann: {memory: dynamic}}"])
    res = run_experiment(cfg, out_dir=tmp_path)
    assert res.ok and res.metrics["status"] == "complete" and res.failures == []
    assert json.loads((res.run_dir / "status.json").read_text())["status"] == "complete"
    with np.load(res.run_dir / "trajectory_mann.npz") as npz:
        assert bool(npz["complete"])


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["reference.value=0"], "settling.relative"),
        (["reference={kind: sinusoid, amplitude: 0, offset: 0}"], "settling.relative"),
        (["reference={kind: sinusoid, omega: 1e200}"], "reference"),
        (["initial_state=[1e9, 0]"], "initial_state"),
        (["solver.max_abs_state=1e-3", "solver.atol=1e-9"], "initial_weights.scale"),
    ],
)
def test_what_would_fail_after_solving_is_refused_before(overrides, key, tmp_path):
    cfg = load_config(SCEN1, SHORT + overrides)
    with pytest.raises(ConfigError) as info:
        run_experiment(cfg, out_dir=tmp_path / "out")
    assert info.value.key == key
    assert not (tmp_path / "out").exists()
    ok = load_config(SCEN1, SHORT + ["reference.value=0", "settling.relative=false", "settling.band=1e-4"])
    assert prepare_experiment(ok).band == 1e-4  # an absolute band needs no reference


def test_a_failure_after_the_solve_keeps_the_trajectory(tmp_path, monkeypatch):
    import mann_torch.runner.experiment as experiment

    def broken(*args, **kwargs):
        raise ValueError("metrics went wrong")

    monkeypatch.setattr(experiment, "change_metrics", broken)
    cfg = load_config(
        SCEN1, SHORT + ["controllers={mann: {memory: dynamic}}", "changes=[{t: 0.1, kind: scale, value: 2}]"]
    )
    res = run_experiment(cfg, out_dir=tmp_path)
    m = res.metrics["controllers"]["mann"]
    assert (m["status"], m["stage"]) == ("failed", "metrics") and "metrics went wrong" in m["message"]
    assert (res.run_dir / "trajectory_mann.npz").is_file() and res.trajectories["mann"].complete


def test_a_tensorboard_failure_is_recorded_and_leaves_no_partial_folder(tmp_path, monkeypatch):
    import mann_torch.outputs.tensorboard as tensorboard

    def half_written(log_dir, *args, **kwargs):
        (log_dir / "events.out.tfevents.half").write_text("x")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(tensorboard, "write_tensorboard", half_written)
    cfg = load_config(
        SCEN1, SHORT + ["output.tensorboard=true", "output.figures=true", "controllers={mann: {}}"]
    )
    res = run_experiment(cfg, out_dir=tmp_path)
    assert res.metrics["status"] == "failed" and "No space left" in res.metrics["output_errors"][0]
    names = {p.name for p in res.run_dir.iterdir()}
    assert "tensorboard" not in names and not [n for n in names if "partial" in n]
    assert (res.run_dir / "figures" / "response.png").is_file()  # the figures still came


def _interrupting_plant(folder, after):
    """A local factory whose f raises KeyboardInterrupt (Ctrl-C) from its ``after``-th call on."""
    return write(
        folder,
        "ctrl_c_plant.py",
        f"""
        import mann_torch as mt

        def make(k=0):
            calls = [0]

            def f(x):
                calls[0] += 1
                if k >= 2 and calls[0] > {after}:
                    raise KeyboardInterrupt
                return -x[..., 0]

            one = lambda x: 1.0 + 0 * x[..., 0]
            return mt.StrictFeedbackPlant([f], [one], [one])
        """,
    )


def test_an_interrupted_run_keeps_the_finished_controllers(tmp_path):
    _interrupting_plant(tmp_path, after=100)
    cfg = load_config(
        write(
            tmp_path,
            "c.yaml",
            "name: c\nplant: {factory: 'ctrl_c_plant:make', params: {k: 2}}\ninitial_state: [0.0]\n"
            "horizon: 0.5\ncontrollers: {nn: {memory: 'off'}, mann: {memory: dynamic}}\n" + QUIET,
        )
    )
    with pytest.raises(KeyboardInterrupt) as info:
        run_experiment(cfg, out_dir=tmp_path / "out", base_dir=tmp_path)
    run_dir = info.value.run_dir
    assert info.value.summary == "0 of 2 controllers finished (none)"  # nn's solve was interrupted
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "interrupted"
    assert not [p for p in run_dir.iterdir() if ".tmp" in p.name]


def test_an_interrupt_after_a_solve_keeps_that_controller(tmp_path, monkeypatch):
    """An interrupt between a controller's solve and its metrics (its trajectory file written, say)
    still records it: the one line, metrics.json and the trajectory agree that it finished."""
    import mann_torch.runner.experiment as experiment

    real, calls = experiment.controller_metrics, []

    def interrupted_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(experiment, "controller_metrics", interrupted_once)
    cfg = load_config(SCEN1, SHORT + ["controllers={nn: {memory: 'off'}, mann: {}}"])
    with pytest.raises(KeyboardInterrupt) as info:
        run_experiment(cfg, out_dir=tmp_path)
    d = info.value.run_dir
    assert info.value.summary == "1 of 2 controllers finished (nn)"
    metrics = json.loads((d / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and list(metrics["controllers"]) == ["nn"]
    assert (d / "trajectory_nn.npz").is_file() and not (d / "trajectory_mann.npz").exists()


def test_an_interrupt_while_tensorboard_writes_leaves_no_event_files(tmp_path, monkeypatch):
    import mann_torch.outputs.tensorboard as tensorboard

    def interrupted(log_dir, *args, **kwargs):
        (log_dir / "mann").mkdir()
        (log_dir / "mann" / "events.out.tfevents.truncated").write_text("x")
        raise KeyboardInterrupt

    monkeypatch.setattr(tensorboard, "write_tensorboard", interrupted)
    cfg = load_config(SCEN1, SHORT + ["output.tensorboard=true", "controllers={mann: {}}"])
    with pytest.raises(KeyboardInterrupt) as info:
        run_experiment(cfg, out_dir=tmp_path)
    d = info.value.run_dir
    assert json.loads((d / "metrics.json").read_text())["status"] == "interrupted"
    assert not list(d.rglob("events.out.tfevents*")) and not [p for p in d.iterdir() if "partial" in p.name]


def test_a_preset_past_the_horizon_is_noted(tmp_path):
    cfg = load_config(SCEN1, SHORT + ["changes={scenario: 1}", "horizon=6", "controllers={mann: {}}"])
    notes = prepare_experiment(cfg).notes
    assert notes == [
        "changes: scenario 1's changes at t = 10, 20 s lie at or past the horizon (6 s) and are not applied"
    ]


def test_effort_noise_and_regimes_reach_the_outputs(tmp_path):
    """A recurring-regime run with sensor noise: every change window is tagged with its regime and
    visit, the effort and drift metrics are in metrics.json and table.md; std 0 is the noise-free run."""
    base = [o for o in SHORT if not o.startswith(("horizon", "changes"))] + [
        "horizon=1.2",
        "changes={regimes: [1, 3, 2], period: 0.3}",
        "controllers={nn: {memory: 'off'}, mann: {memory: dynamic}}",
    ]
    res = run_experiment(
        load_config(SCEN1, base + ["noise={std: 1e-3, bandwidth: 20, seed: 3}"]), out_dir=tmp_path
    )
    m = res.metrics["controllers"]["mann"]
    assert [(c["t"], c["regime"], c["level"], c["visit"]) for c in m["changes"]] == [
        (0.3, 1, 3.0, 1),
        (0.6, 2, 2.0, 1),
        (0.9, 0, 1.0, 2),
    ]
    tr = res.trajectories["mann"]
    u = tr.u.numpy()
    assert m["peak_abs_u"] == pytest.approx(np.abs(u).max()) and 0 < m["rms_u"] <= m["peak_abs_u"]
    assert m["total_variation_u"] == pytest.approx(np.abs(np.diff(u)).sum())
    w = tr.W_hat_norm.numpy()
    assert m["W_hat_norm_drift"] == pytest.approx(list(w[-1] - w[0]))
    assert m["changes"][0]["peak_abs_u"] == pytest.approx(
        np.abs(u[(tr.t.numpy() >= 0.3 - 1e-9) & (tr.t.numpy() < 0.6 - 1e-9)]).max()
    )
    tb = scalar_metrics(m, 1.2)
    assert tb["settling_time_s/change_1_at_0.3s"] == m["changes"][0]["settling_time"]
    assert tb["final_abs_e_1/at_1.2s"] == m["final_abs_error"] and tb["rms_u/whole_run"] == m["rms_u"]
    assert tb["W_hat_norm_drift/step_2_whole_run"] == m["W_hat_norm_drift"][1]
    table = (res.run_dir / "table.md").read_text()
    assert "## Control effort and weight drift" in table and "## Recurring regimes" in table
    assert "| mann | 0 (1) | – | " in table
    quiet = run_experiment(
        load_config(SCEN1, base + ["noise={std: 0, bandwidth: 20}"]), out_dir=tmp_path / "q"
    )
    clean = run_experiment(load_config(SCEN1, base), out_dir=tmp_path / "c")
    assert np.array_equal(quiet.trajectories["mann"].x.numpy(), clean.trajectories["mann"].x.numpy())
    assert not np.array_equal(tr.x.numpy(), clean.trajectories["mann"].x.numpy())


def test_a_device_this_machine_lacks_is_refused_before_solving(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    cfg = load_config(SCEN1, SHORT + ["device=cuda"])
    with pytest.raises(ConfigError, match="no CUDA device") as info:
        run_experiment(cfg, out_dir=tmp_path / "out")
    assert info.value.key == "device" and not (tmp_path / "out").exists()


def test_solver_max_wall_s_stops_a_runaway_noise_solve_keeping_what_was_solved(tmp_path):
    """Noise of bandwidth 1e6 Hz crawled ~50 s to max_nfe on a 0.3 s horizon, with no way to bound its
    time from a config: solver.max_wall_s (the library's budget) is now a config key."""
    cfg = load_config(
        SCEN1,
        [
            "horizon=0.3",
            "changes=[]",
            "paper=null",
            "output.tensorboard=false",
            "output.figures=false",
            "solver.solver=fast",
            "solver.max_wall_s=0.5",
            "controllers={mann: {memory: dynamic}}",
            "noise={std: 1.0e-3, bandwidth: 1.0e6}",
        ],
    )
    start = time.monotonic()
    res = run_experiment(cfg, out_dir=tmp_path / "out", progress=False)
    assert time.monotonic() - start < 30
    assert not res.ok and res.metrics["status"] == "failed"
    [line] = res.failures
    assert "max_wall_s=0.5" in line, line
    assert (res.run_dir / "trajectory_mann.partial.npz").is_file()


def test_reproduce_names_the_scenario_file_of_a_bad_key(tmp_path, capsys):
    """Three files share the keys: the error says which one has the bad key."""
    import shutil

    configs = tmp_path / "configs"
    shutil.copytree(ROOT / "configs", configs)
    path = configs / "scenario3.yaml"
    path.write_text(path.read_text() + "\nbogus: 1\n")
    assert main(["reproduce", "--configs", str(configs), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scenario3.yaml: bogus: unknown key" in err[0], err
    assert not (tmp_path / "out").exists()

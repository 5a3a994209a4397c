"""The Markdown tables: failed controllers keep their rows, marked, and are listed one line each."""

import json

import pytest

from mann_torch.outputs.report import criteria_table, failure_lines, settling_table


def _ok(*settling):
    changes = [
        {"index": i + 1, "settling_time": s, "peak_abs_error": 0.01, "final_abs_error": 1e-5}
        for i, s in enumerate(settling)
    ]
    return {"status": "ok", "changes": changes, "final_abs_error": 1e-5}


def test_failures_are_marked_in_the_table_and_listed():
    metrics = {
        "change_times": [5.0, 10.0, 20.0],
        "band": 1e-4,
        "controllers": {
            "nn": _ok(3.0, 3.5, 3.6),
            "mann": {
                "status": "failed",
                "message": "the state diverged: x[0] is inf first at t = 12.3 s",
                "t_bad": 12.3,
                "component": "x[0]",
                "changes": [
                    {"index": 1, "settling_time": 2.0, "peak_abs_error": 0.01, "final_abs_error": 1e-5},
                    {"index": 2, "settling_time": None, "incomplete": True, "peak_abs_error": 5.0},
                    {"index": 3, "settling_time": None, "incomplete": True, "peak_abs_error": None},
                ],
            },
            "mann_cw0": {"status": "failed", "message": "RuntimeError: boom", "t_interval": [0.0, 1.0]},
        },
    }
    table = settling_table(metrics)
    assert "| mann | 2.00 | failed at t = 12.3 s | – | – | – |" in table
    assert "| mann_cw0 | failed in [0, 1] s | – | – | – | – |" in table
    assert "| nn | 3.00 | 3.50 | 3.60 |" in table
    assert failure_lines(metrics) == [
        "controller 'mann' failed at t = 12.3 s (x[0]): the state diverged: x[0] is inf first at t = 12.3 s",
        "controller 'mann_cw0' failed in [0, 1] s: RuntimeError: boom",
    ]
    assert table.rstrip().endswith("- controller 'mann_cw0' failed in [0, 1] s: RuntimeError: boom")


def test_a_label_with_a_bar_stays_in_its_cell():
    metrics = {"change_times": [1.0], "band": 1e-4, "controllers": {"nn": {**_ok(1.0), "label": "a | b"}}}
    assert "| nn (a \\| b) | 1.00 |" in settling_table(metrics)


def test_a_table_with_every_controller_failed_and_no_band():
    """The issue's crash: band None (nothing solved) formatted with :.3g."""
    metrics = {
        "change_times": [],
        "band": None,
        "controllers": {
            "nn": {"status": "failed", "message": "x"},
            "mann": {"status": "failed", "message": "y"},
        },
        "output_errors": ["tensorboard: OutputError: could not write"],
        "notes": ["changes: scenario 1's changes at t = 10, 20 s lie past the horizon"],
    }
    table = settling_table(metrics)
    assert "band |e_1| <= not known" in table
    assert "| nn | failed | – |" in table and "| mann | failed | – |" in table
    assert "- output failed: tensorboard: OutputError: could not write" in table
    assert "Notes:" in table and "past the horizon" in table


def test_criteria_table_one_row_per_controller_and_change():
    change = {
        "index": 1,
        "t": 5.0,
        "settling_time": 2.0,
        "peak_abs_error": 0.01,
        "final_abs_error": 1e-5,
        "iae": 1.234e-3,
        "ise": 5.6e-7,
        "itae": 7.0e-4,
        "step_info_rise_time": 0.0,
        "step_info_settling_time": None,
        "step_info_overshoot": 3.25,
        "step_info_undershoot": 0.0,
    }
    second = {**change, "index": 2, "t": 10.0, "step_info_rise_time": None, "step_info_overshoot": None}
    metrics = {
        "controllers": {
            "mann": {"status": "ok", "changes": [change, second]},
            "nn": {"status": "failed", "changes": [change]},  # not finished: no row
            "old": {"status": "ok", "changes": [{"index": 1, "t": 5.0, "settling_time": 1.0}]},  # none
        }
    }
    table = criteria_table(metrics)
    assert "| mann | 1 (t = 5 s) | 0.00123 | 5.6e-07 | 0.0007 | 0.00 | not settled | 3.25 | 0 |" in table
    assert "| mann | 2 (t = 10 s) | 0.00123 | 5.6e-07 | 0.0007 | – | – | – | 0 |" in table  # no rise: no step
    assert "| nn |" not in table and "| old |" not in table
    assert "2 % of |y_d|" in table
    assert criteria_table({"controllers": {"old": metrics["controllers"]["old"]}}) == ""


def test_criteria_reach_metrics_json_the_table_and_tensorboard(tmp_path):
    """Through the runner: a short run with two changes writes IAE, ISE, ITAE and the step_info
    metrics per change to metrics.json, table.md and the TensorBoard run metrics; the settling
    times are the project's own."""
    from runner_helpers import SCEN1, SHORT
    from tensorboard.backend.event_processing.plugin_event_accumulator import EventAccumulator

    from mann_torch.outputs.metrics import integral_criteria, step_info
    from mann_torch.runner.config import load_config
    from mann_torch.runner.experiment import run_experiment

    over = [o for o in SHORT if not o.startswith(("horizon", "changes", "output.tensorboard"))]
    over += [
        "horizon=0.9",
        "changes=[{t: 0.3, kind: scale, value: 20}, {t: 0.6, kind: scale, value: 0.05}]",
        "controllers={nn: {memory: 'off'}, mann: {memory: dynamic}}",
        "output.progress=false",
    ]
    res = run_experiment(load_config(SCEN1, over), out_dir=tmp_path)
    doc = json.loads((res.run_dir / "metrics.json").read_text())
    tr = res.trajectories["mann"]
    t, e = tr.t.numpy(), tr.e[:, 0].numpy()
    w = (t >= 0.6 - 1e-9) & (t <= 0.9 + 1e-9)
    second = doc["controllers"]["mann"]["changes"][1]
    assert second["iae"] == pytest.approx(integral_criteria(t[w], e[w]).iae, rel=1e-12)
    for key in ("ise", "itae", "step_info_rise_time", "step_info_settling_time", "step_info_overshoot"):
        assert key in second
    by_hand = step_info(t[w], tr.y.numpy()[w], y_final=float(tr.y_d[w][-1]))
    assert (second["step_info_rise_time"], second["step_info_overshoot"]) == (
        by_hand.rise_time,
        by_hand.overshoot,
    )
    startup = doc["controllers"]["mann"]["startup"]  # the start-up window: the step from y(0) = 0 to y_d
    assert "step_info_rise_time" in startup and startup["iae"] > 0
    table = (res.run_dir / "table.md").read_text()
    assert "## Integral criteria and step response per change" in table
    assert "| mann | 2 (t = 0.6 s) | " in table
    ea = EventAccumulator(str(res.run_dir / "tensorboard" / "mann"), size_guidance={"tensors": 0})
    ea.Reload()
    tags = set(ea.Tags()["tensors"])
    assert {"iae_e_1/change_2_at_0.6s", "step_info_settling_time_s/change_1_at_0.3s"} <= tags
    assert "step_info_overshoot_percent/change_1_at_0.3s" in tags

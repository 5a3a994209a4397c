"""The Markdown tables: failed controllers keep their rows, marked, and are listed one line each."""

from mann_torch.outputs.report import failure_lines, settling_table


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

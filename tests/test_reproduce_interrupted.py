"""An interrupted or failed ``reproduce``: reproduction.md keeps the scenarios it finished and says,
in a banner, that it is incomplete, which scenarios are missing and why."""

import json

import pytest
from helpers import ROOT
from runner_helpers import SHORT

import mann_torch.runner.experiment as experiment
import mann_torch.runner.reproduce as reproduce_mod
from mann_torch.runner.reproduce import reproduce

FAST = SHORT + ["controllers={nn: {memory: 'off'}}", "output.save_trajectory=false"]


def _interrupt_call(monkeypatch, module, name, call, exc):
    """Make ``module.name`` raise ``exc`` on its ``call``-th call (1-based), as Ctrl-C would."""
    real, calls = getattr(module, name), []

    def wrapped(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, wrapped)


def test_an_interrupted_reproduction_says_which_scenarios_are_missing(tmp_path, monkeypatch):
    # one controller per scenario: its metrics' second call is scenario 2's, inside its run
    _interrupt_call(monkeypatch, experiment, "controller_metrics", 2, KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt) as info:
        reproduce(ROOT / "configs", tmp_path, overrides=FAST, progress=False)
    root = info.value.run_dir
    assert json.loads((root / "status.json").read_text())["status"] == "interrupted"
    text = (root / "reproduction.md").read_text()
    assert "## scenario1" in text and "## scenario2" not in text  # what it solved is kept
    assert "**Run status: interrupted** (1 of 3 scenarios finished; missing: scenario2, scenario3)" in text
    [s2] = [p for p in root.iterdir() if p.name.startswith("scenario2")]
    assert (
        f"- scenario2: interrupted (SIGINT) while it ran; its run directory `{s2.name}`: "
        "1 of 1 controllers finished (nn)"  # the interrupt came after its solve in text
    )
    assert "- scenario3: not started" in text
    assert text.index("**Run status: interrupted**") < text.index("## scenario1")  # seen first
    assert not [p for p in root.iterdir() if ".tmp" in p.name]


def test_an_interrupt_in_the_first_scenario_still_writes_the_banner(tmp_path, monkeypatch):
    _interrupt_call(monkeypatch, experiment, "controller_metrics", 1, KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt) as info:
        reproduce(ROOT / "configs", tmp_path, overrides=FAST, progress=False)
    text = (info.value.run_dir / "reproduction.md").read_text()
    assert (
        "**Run status: interrupted** (0 of 3 scenarios finished; missing: scenario1, scenario2, scenario3)"
        in text
    )
    assert "## scenario" not in text


def test_a_reproduction_stopped_by_an_error_says_so(tmp_path, monkeypatch):
    _interrupt_call(monkeypatch, reproduce_mod, "run_experiment", 3, RuntimeError("boom"))
    with pytest.raises(RuntimeError, match="boom"):
        reproduce(ROOT / "configs", tmp_path, overrides=FAST, progress=False)
    [root] = list(tmp_path.iterdir())
    assert json.loads((root / "status.json").read_text())["status"] == "failed"
    text = (root / "reproduction.md").read_text()
    assert "**Run status: failed** (2 of 3 scenarios finished; missing: scenario3)" in text
    assert "- scenario3: stopped by an error (RuntimeError: boom) while it ran" in text
    assert text.count("## scenario") == 2


def test_a_finished_reproduction_has_no_banner(tmp_path):
    report, ok, _, _ = reproduce(ROOT / "configs", tmp_path, overrides=FAST, progress=False)
    text = report.read_text()
    assert ok and text.count("## scenario") == 3 and "Run status" not in text

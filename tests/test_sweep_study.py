"""A study is its sweep's plan with an analysis on top: it resumes, and runs on any backend."""

import csv
import json

import pytest
from runner_helpers import assert_same_points
from test_study import _study

from mann_torch.errors import ConfigError
from mann_torch.runner.cli import main
from mann_torch.runner.rundir import Interrupted
from mann_torch.runner.study import load_study, resume_study, run_study
from mann_torch.runner.sweep import LocalBackend


class StopAfter(LocalBackend):
    """The in-process backend, interrupted (as Ctrl-C would) after ``groups`` groups."""

    def __init__(self, groups: int):
        super().__init__(progress=False)
        self.groups = groups

    def solve(self, todo, *args):
        for k, item in enumerate(super().solve(todo, *args)):
            yield item
            if k + 1 >= self.groups:
                raise KeyboardInterrupt


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_an_interrupted_study_resumes_to_the_uninterrupted_study(tmp_path, capsys):
    cfg = _study(tmp_path)
    spec, sw, points = load_study(cfg)
    whole = run_study(spec, sw, points, out_dir=tmp_path / "whole", base_dir=cfg.parent, progress=False)
    with pytest.raises(Interrupted) as info:
        run_study(spec, sw, points, out_dir=tmp_path / "cut", base_dir=cfg.parent, backend=StopAfter(1))
    run_dir = info.value.run_dir
    assert info.value.resume == f"mann-torch study --resume {run_dir}"
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and status["command"] == "study"
    assert not (run_dir / "study.md").exists()

    assert main(["study", "--resume", str(run_dir), "--no-progress"]) == 0
    capsys.readouterr()
    assert_same_points(whole.run_dir, run_dir)
    assert _rows(whole.run_dir / "study.csv") == _rows(run_dir / "study.csv")
    timing = "solves/s"  # the one line of study.md that depends on the machine
    md = [ln for ln in (run_dir / "study.md").read_text().splitlines() if timing not in ln]
    assert md == [ln for ln in (whole.run_dir / "study.md").read_text().splitlines() if timing not in ln]
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "complete" and status["command"] == "study"


def test_resume_of_a_finished_study_analyses_it_again(tmp_path):
    cfg = _study(tmp_path)
    spec, sw, points = load_study(cfg)
    first = run_study(spec, sw, points, out_dir=tmp_path / "out", base_dir=cfg.parent, progress=False)
    again = resume_study(first.run_dir, progress=False)
    assert again.ok and again.summary["solves"] == first.summary["solves"]
    assert again.summary["oracle"] == first.summary["oracle"]


def test_study_resume_refuses_a_sweeps_directory(tmp_path):
    from test_sweep_resume import _sweep

    from mann_torch.runner.sweep import load_sweep, run_sweep

    p = _sweep(tmp_path, groups=1, horizon=0.3)
    sw, points = load_sweep(p)
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    with pytest.raises(ConfigError, match="holds no study"):
        resume_study(run_dir)

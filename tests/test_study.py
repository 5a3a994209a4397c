"""Studies: a sweep, its analysis and a cross-check from one file (mann_torch.runner.study)."""

import csv
import json

import pytest
from helpers import ROOT
from runner_helpers import write

from mann_torch.errors import ConfigError
from mann_torch.runner.cli import main
from mann_torch.runner.study import load_study, render_study_dir

STUDY = """\
name: tiny
base: {base}
study:
  kind: {kind}
  change: 1
  seed_key: initial_weights.seed
  oracle: {{point: 1, controller: mann}}
set:
  controllers: {{nn: {{memory: "off"}}, mann: {{memory: dynamic}}}}
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
  solver.rtol: 1.0e-7
  solver.atol: 1.0e-9
  horizon: 1.0
  paper: null
  changes: {changes}
grid:
  constants.K: [10, 20]
  initial_weights.seed: [0, 1]
"""
STEP = "[{t: 0.3, kind: scale, value: 20}]"


def _study(tmp_path, kind="pareto", changes=STEP, **edits):
    text = STUDY.format(base=ROOT / "configs" / "scenario1.yaml", kind=kind, changes=changes)
    for old, new in edits.items():
        text = text.replace(old, new)
    return write(tmp_path, "study.yaml", text)


def test_a_pareto_study_writes_its_tables_figures_and_cross_check(tmp_path, capsys):
    path = _study(tmp_path)
    assert main(["study", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    run = next((tmp_path / "out").iterdir())
    for f in (
        "points.csv",
        "study.md",
        "study.csv",
        "study.json",
        "pareto_peak_abs_du.png",
        "pareto_transient_energy_u.png",
        "pareto_startup_peak_abs_du.png",
    ):
        assert (run / f).is_file(), f
    summary = json.loads((run / "study.json").read_text())
    assert summary["solves"] == 8 and summary["solves_per_s"] > 0 and summary["failed"] == 0
    chk = summary["oracle"]
    assert chk["by"] == "oracle" and chk["ok"] and chk["max_abs_e1_diff"] < 1e-6
    assert chk["point"] == 1 and chk["controller"] == "mann"
    md = (run / "study.md").read_text()
    assert "solves/s" in md and "independent NumPy/SciPy oracle" in md and "agrees" in md
    assert "### Fronts: settling time against peak abs(u - u_ss), change 1" in md
    assert "### Fronts: settling time against energy of u - u_ss, the start-up" in md
    rows = list(csv.DictReader((run / "study.csv").open()))
    assert {r["family"] for r in rows} == {"nn", "mann"} and len(rows) == 8
    assert render_study_dir(run) == md  # the tables come from study.csv and study.json alone
    out = capsys.readouterr().out
    assert "cross-check agrees" in out


def test_regime_and_noise_studies(tmp_path):
    reg = _study(
        tmp_path / "r",
        kind="regimes",
        changes="{regimes: [1, 20], period: 0.2}",
        **{"horizon: 1.0": "horizon: 0.6"},
    )
    spec, _, points = load_study(reg)
    assert spec.kind == "regimes" and len(points) == 4
    assert main(["study", str(reg), "--out", str(tmp_path / "r" / "out"), "--no-progress"]) == 0
    run = next((tmp_path / "r" / "out").iterdir())
    md = run.joinpath("study.md").read_text()
    assert "| mann | 10 | 1 (20.0) |" in md and "visit 2" in md and "recall" in md
    assert render_study_dir(run) == md
    noisy = _study(
        tmp_path / "n",
        kind="noise",
        changes="[]\n  noise: {std: 1.0e-3, bandwidth: 5}",
        **{
            "initial_weights.seed: [0, 1]": "noise.seed: [0, 1]",
            "seed_key: initial_weights.seed": "seed_key: noise.seed",
        },
    )
    assert main(["study", str(noisy), "--out", str(tmp_path / "n" / "out"), "--no-progress"]) == 0
    run = next((tmp_path / "n" / "out").iterdir())
    rows = list(csv.DictReader((run / "study.csv").open()))
    assert len(rows) == 8 and all(
        float(r["steady_rms_error"]) > 0 for r in rows
    )  # 2 families x 2 K x 2 seeds
    assert render_study_dir(run) == run.joinpath("study.md").read_text()


@pytest.mark.parametrize(
    "edits, key",
    [
        ({"kind: pareto": "kind: frontier"}, "study.kind"),
        ({"seed_key: initial_weights.seed": "seed_key: noise.seed"}, "study.seed_key"),
        ({"point: 1,": "point: 4,"}, "study.oracle.point"),
        ({"controller: mann}": "controller: mlp}"}, "study.oracle.controller"),
        ({"change: 1": "change: 2"}, "study.change"),
        ({"change: 1": "change: 0"}, "study.change"),
        ({"  oracle:": "  colour: red\n  oracle:"}, "study.colour"),
    ],
)
def test_bad_study_sections_are_refused_naming_the_key(edits, key, tmp_path, capsys):
    path = _study(tmp_path, **edits)
    with pytest.raises(ConfigError) as info:
        load_study(path)
    assert info.value.key == key, str(info.value)
    assert main(["study", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert capsys.readouterr().err.startswith(f"mann-torch: error: {key}")
    assert not (tmp_path / "out").exists()


def test_a_study_without_a_study_section_or_with_regimes_missing(tmp_path):
    path = _study(tmp_path)
    text = path.read_text()
    write(tmp_path, "plain.yaml", text[: text.index("study:")] + text[text.index("set:") :])
    with pytest.raises(ConfigError, match="study: expected a mapping"):
        load_study(tmp_path / "plain.yaml")
    with pytest.raises(ConfigError, match="recurring-regime schedule") as info:
        load_study(_study(tmp_path / "k", kind="regimes"))
    assert info.value.key == "study.kind"


def test_every_shipped_study_config_loads():
    for path in sorted((ROOT / "configs" / "studies").glob("*.yaml")):
        spec, _, points = load_study(path)
        assert points and spec.oracle.point < len(points), path.name


def test_study_kinds_that_cannot_answer_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="no change inside the horizon") as info:
        load_study(_study(tmp_path / "p", changes="[]"))
    assert info.value.key == "study.kind"
    with pytest.raises(ConfigError, match="needs measurement noise") as info:
        load_study(_study(tmp_path / "n", kind="noise"))
    assert info.value.key == "study.kind"


def test_a_study_with_failed_points_says_so_and_its_status_is_the_studys(tmp_path, capsys):
    ok = _study(tmp_path / "ok")
    assert main(["study", str(ok), "--out", str(tmp_path / "ok" / "out"), "--no-progress"]) == 0
    status = json.loads(next((tmp_path / "ok" / "out").iterdir()).joinpath("status.json").read_text())
    assert status["status"] == "complete" and status["command"] == "study"
    capsys.readouterr()
    bad = _study(tmp_path / "bad", **{"  horizon: 1.0": "  horizon: 1.0\n  constants.c_w: 1.0e300"})
    assert main(["study", str(bad), "--out", str(tmp_path / "bad" / "out"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "controller 'mann' failed" in err and "cross-check" in err
    run = next((tmp_path / "bad" / "out").iterdir())
    assert json.loads((run / "status.json").read_text())["status"] == "failed"
    assert (run / "study.md").is_file()  # the NN's analysis is written all the same


def test_an_interrupted_study_says_to_run_the_study_again(tmp_path, monkeypatch, capsys):
    import mann_torch.runner.study as study

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "status.json").write_text(json.dumps({"status": "interrupted", "command": "sweep"}))

    def interrupted(*args, **kwargs):
        exc = KeyboardInterrupt()
        exc.run_dir, exc.summary = (
            run_dir,
            f"1 of 2 groups finished; finish it with mann-torch sweep --resume {run_dir}",
        )
        raise exc

    monkeypatch.setattr(study, "run_sweep", interrupted)
    assert main(["study", str(_study(tmp_path)), "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert "run mann-torch study again" in err and "sweep --resume" not in err
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and status["command"] == "study"

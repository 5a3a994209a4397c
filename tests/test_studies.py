"""Study analyses on rows with known answers (mann_torch.outputs.studies), and the round trip of
study.csv that lets committed tables be rendered again (mann_torch.runner.study)."""

import math
from pathlib import Path

import pytest

from mann_torch.outputs.studies import ANALYSES
from mann_torch.runner.study import StudySpec, read_study_csv, render_study, render_study_dir

extract, render, _ = ANALYSES["equivalent_gain"]
KEYS = ["constants.K", "initial_weights.seed", "constants.c_w", "constants.C_w", "constants.C_v"]
NN_GAINS = [4.0, 5.66, 8.0, 11.3, 16.0, 22.6, 32.0]
A = 30.0  # the NN settles in A / g: a power law, which log-log interpolation reproduces exactly


def _row(point, name, memory, K, seed, c_w, C, T, *, gamma=None, startup_T=1.0):
    window = {
        "settling_time": T,
        "peak_abs_du": 0.5 * C,
        "transient_energy_u": 0.1 * C,
        "hidden_share": [0.6, 0.9],
        "gain_factor": [gamma or 1.0, (gamma or 1.0) + 0.1],
    }
    return {
        "point": point,
        "controller": name,
        "constants.K": K,
        "initial_weights.seed": seed,
        "constants.c_w": c_w,
        "constants.C_w": C,
        "constants.C_v": C,
        "status": "ok",
        "memory": memory,
        "constants": {"K": K, "C_w": C if memory != "off" else None, "C_v": C, "c_w": c_w, "N": 6},
        "changes": [dict(window), dict(window)],
        "startup": dict(window, settling_time=startup_T),
    }


def _rows(gamma_true, gamma_measured, C_mem=(5.0, 10.0), seeds=(0, 1, 2, 3)):
    """Per seed and K, an NN curve T = A / g and memory points that settle as the NN at gamma_true C."""
    rows, point = [], 0
    for seed in seeds:
        for K in (10.0, 20.0):
            for C in C_mem:
                for g in NN_GAINS:
                    r = _row(point, f"nn_{g:g}", "off", K, seed, 0.75, C, A / g)
                    r["constants"]["C_w"] = r["constants"]["C_v"] = g
                    r["changes"][1]["peak_abs_du"] = 0.5 * g
                    rows.append(r)
                rows.append(
                    _row(
                        point, "mann", "dynamic", K, seed, 0.75, C, A / (gamma_true * C), gamma=gamma_measured
                    )
                )
                point += 1
    return rows


SPEC = StudySpec(kind="equivalent_gain", change=2, seed_key="initial_weights.seed")


def test_the_equivalent_gain_is_found_on_the_nn_curve_and_checked_against_the_prediction():
    flat = extract(SPEC, KEYS, _rows(1.5, 1.5))
    mem = [f for f in flat if f["row"] == "memory"]
    assert len(mem) == 16 and {f["family"] for f in mem} == {"mann"}
    for f in mem:
        assert f["change_gamma_eq"] == pytest.approx(1.5, rel=1e-12)
        assert f["change_gamma_w_1"] == 1.5 and f["change_rho"] == pytest.approx(0.75)
        assert f["change_settling_time_ratio_w_1"] == pytest.approx(1.0, rel=1e-12)
        # 1 + c_w = 1.75: the NN there settles in A / (1.75 C), so the memory is 1.75 / 1.5 slower
        assert f["change_settling_time_ratio_naive"] == pytest.approx(1.75 / 1.5, rel=1e-12)
        assert f["change_peak_abs_du_ratio_w_1"] == pytest.approx(1 / 1.5, rel=1e-12)  # 0.5 C over 0.5 g
        assert f["change_nn_monotone"] is True and f["change_gamma_eq_censored"] is None
    text = "\n".join(render(SPEC, KEYS, flat))
    assert "1.000 [1.000, 1.000] (n = 16): equivalent" in text  # at gamma_1
    assert "1.167 [1.167, 1.167] (n = 16): different" in text  # at 1 + c_w
    baseline = [f for f in flat if f["row"] == "baseline"]
    assert len(baseline) == 4 * 2 * len(
        NN_GAINS
    )  # one per seed, K and gain: c_w and the memory's C do not count
    assert all(f["loo_error"] is None or abs(f["loo_error"]) < 1e-12 for f in baseline)


def test_a_wrong_prediction_is_not_equivalent_and_points_beyond_the_grid_are_censored():
    flat = extract(SPEC, KEYS, _rows(1.5, 1.2))  # the run's factor under-predicts by 20%
    text = "\n".join(render(SPEC, KEYS, flat))
    assert "): different" in text.split("gamma = gamma_1")[1].splitlines()[2]
    # a memory point faster than the NN's largest gain: censored "below", no gamma_eq
    rows = _rows(1.5, 1.5, C_mem=(30.0,))
    flat = extract(SPEC, KEYS, rows)
    mem = [f for f in flat if f["row"] == "memory"]
    assert all(f["change_gamma_eq"] is None and f["change_gamma_eq_censored"] == "below" for f in mem)
    assert "0 of 8" in "\n".join(render(SPEC, KEYS, flat))


def test_study_csv_round_trips_so_the_tables_render_again_identically(tmp_path):
    from mann_torch.runner.study import _csv

    flat = extract(SPEC, KEYS, _rows(1.5, 1.45))
    meta = {"name": "t", "points": 16, "results": 128, "failed": 0, "solves": 64, "seconds": 2.0, "groups": 2}
    meta.update(threads=1, oracle=None)
    (tmp_path / "study.csv").write_text(_csv(flat))
    back = read_study_csv(tmp_path / "study.csv")
    for a, b in zip(flat, back):
        assert {k: v for k, v in a.items() if v is not None} == {k: v for k, v in b.items() if v is not None}
    assert render_study(SPEC, KEYS, back, meta) == render_study(SPEC, KEYS, flat, meta)
    assert not math.isnan(back[0]["change_gamma_eq"])


def test_a_sweep_over_regime_levels_tags_each_point_with_its_own_levels(tmp_path):
    """Points whose schedules differ only in their levels share one batched group, which measures its
    members with its first point's config: each row's levels must still be its own."""
    from helpers import ROOT
    from runner_helpers import write

    from mann_torch.runner.sweep import load_sweep, run_sweep

    path = write(
        tmp_path,
        "s.yaml",
        f"""base: {ROOT / "configs" / "scenario1.yaml"}
set:
  controllers: {{mann: {{memory: dynamic}}}}
  horizon: 0.5
  paper: null
  output.tensorboard: false
  output.figures: false
  solver.solver: fast
grid:
  changes:
    - {{regimes: [1, 2], period: 0.2}}
    - {{regimes: [1, 5], period: 0.2}}
""",
    )
    sw, points = load_sweep(path)
    rows = run_sweep(sw, points, out_dir=tmp_path / "out", progress=False).rows
    assert {r["group"] for r in rows} == {1}  # one batched group
    levels = [[c["level"] for c in r["changes"]] for r in sorted(rows, key=lambda r: r["point"])]
    assert levels == [[2.0, 1.0], [5.0, 1.0]]


def test_the_noise_study_pairs_each_memory_drift_with_the_nn_of_the_same_draw():
    n_extract, n_render, _ = ANALYSES["noise"]
    spec = StudySpec(kind="noise", seed_key="noise.seed")
    keys = ["constants.kappa", "noise.seed"]
    rows = []
    for kappa in (0.0, 1.0):
        for seed in range(6):
            nn_slope = 1e-3 * (seed + 1)  # spreads across draws: only the pairing sees the offset
            for name, memory, offset in (("nn", "off", 0.0), ("mann", "dynamic", 2e-4 if kappa == 0 else 0)):
                rows.append(
                    {
                        "point": seed,
                        "controller": name,
                        "memory": memory,
                        "swept": {"constants.kappa": kappa, "noise.seed": seed},
                        "status": "ok",
                        "steady_rms_error": 1e-3,
                        "late_total_variation_u_per_s": 1.0,
                        "W_hat_norm_late_slope": [0.0, nn_slope + offset],
                    }
                )
    text = "\n".join(n_render(spec, keys, n_extract(spec, keys, rows)))
    paired = [line for line in text.splitlines() if line.startswith("| mann |")][-2:]
    assert paired[0].startswith("| mann | 0.0 |") and "0.0002 [0.0002, 0.0002]" in paired[0]
    assert paired[1].startswith("| mann | 1.0 |") and "| 0 [0, 0] |" in paired[1]


COMMITTED = sorted(
    p.parent for p in (Path(__file__).resolve().parent.parent / "docs" / "studies").glob("*/study.json")
)


@pytest.mark.parametrize("study_dir", COMMITTED, ids=[d.name for d in COMMITTED])
def test_each_committed_study_page_is_what_its_committed_outputs_render(study_dir):
    """docs/studies/<name>/study.md equals the tables rendered again from its study.json and
    study.csv, so no table there can be edited by hand or drift from the rows it summarises."""
    assert (study_dir / "study.md").read_text() == render_study_dir(study_dir)


def test_the_committed_studies_include_the_three_the_answer_rests_on():
    assert {d.name for d in COMMITTED} >= {"equivalent_gain", "regimes", "noise"}


def test_a_settling_curve_that_rises_again_is_crossed_twice():
    from mann_torch.outputs.studies import _crossings

    u_shaped = [6.0, 2.8, 1.0, 0.58, 0.70, 1.8]  # the NN's settling time over its gains
    assert _crossings(u_shaped, 0.75) == 2  # on the falling branch and on the rising one
    assert _crossings(u_shaped, 3.0) == 1
    assert _crossings(u_shaped, 0.5) == 0
    assert _crossings([3.0, 2.0, 1.0], 2.0) == 1  # a grid point itself counts once


def test_the_answer_accounts_for_every_memory_point_and_labels_its_levels():
    """experiments/render_studies.py's answer (README, docs/index.md, docs/studies/index.md) from the
    committed studies: the unmatched memory points split into outside the NN's gains and not settled,
    summing to the whole; the points outside the margin split by their curve's crossings; the
    start-up ratio names its subset; no interval of another level goes unmarked."""
    import re
    from pathlib import Path

    from experiments import render_studies

    studies = Path(__file__).resolve().parents[1] / "docs" / "studies"
    text = render_studies.answer(studies)
    m = re.search(r"(\d+) of (\d+) matched: (\d+) outside the NN's range of gains, (\d+) not settled", text)
    assert m, text
    matched, total, outside_range, unsettled = map(int, m.groups())
    assert matched + outside_range + unsettled == total
    m = re.search(r"of the (\d+) outside, (\d+) are on a curve crossed once and (\d+) on one", text)
    assert m and int(m[1]) == int(m[2]) + int(m[3]) and int(m[3]) > 0, text
    m = re.search(r"over the (\d+) of its (\d+) points that settle in the start-up window", text)
    assert m and int(m[1]) < int(m[2]), text
    # the naive ratio's 90% interval carries its level (the sentence's others are 95%)
    assert re.search(r"against the NN at \(1 \+ c_w\) C_w it is [+-][\d.]+% \[[^\]]+\] \(90%\)", text), text
    assert "no settling times to compare" in render_studies.index(studies)  # the noise study's check

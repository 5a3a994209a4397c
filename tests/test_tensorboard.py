"""write_tensorboard: runs, tags, subsampling, the custom-scalars layout and hparams, read back
with TensorBoard's own event reader."""

import math
import os
import re
from dataclasses import replace

import numpy as np
import pytest
import torch
from helpers import short_run
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.custom_scalar import layout_pb2
from tensorboard.plugins.custom_scalar import metadata as cs_metadata
from tensorboard.plugins.hparams import plugin_data_pb2

import mann_torch as mt
from mann_torch.outputs.tensorboard import _subsample, write_tensorboard

C_W = 0.75
MAX_POINTS = 50
T_CHANGE = 1.0
FLOAT32_RTOL = 1e-6  # scalars are stored as float32 simple values
N_HIDDEN = 6


def _traj(memory="dynamic", c_w=C_W, T=2.0):
    return short_run(memory, c_w, ((T_CHANGE, 20.0),), T)


@pytest.fixture(scope="module")
def trajs():
    return {"nn": _traj("off"), "mann": _traj(), "mann_cw0": _traj(c_w=0.0)}


@pytest.fixture(scope="module")
def written(trajs, tmp_path_factory):
    """Two controllers written once; returns (log_dir, run_dirs, accumulators)."""
    log_dir = tmp_path_factory.mktemp("tb")
    two = {k: trajs[k] for k in ("nn", "mann")}
    runs = write_tensorboard(
        log_dir,
        two,
        c_w={"nn": C_W, "mann": C_W},
        hparams={
            "nn": {"memory": "off", "constants": {"K": 20.0, "N": 6}},
            "mann": {"memory": "dynamic", "constants": {"K": 20.0, "N": 6}, "init": [0, 1]},
        },
        metrics={"mann": {"settling_time_1": 0.42, "settling_time_2": None}},
        max_points=MAX_POINTS,
    )
    return log_dir, runs, {name: _load(d) for name, d in runs.items()}


def _load(run_dir) -> EventAccumulator:
    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "tensors": 0, "histograms": 0})
    ea.Reload()
    return ea


def _layout(ea: EventAccumulator) -> list:
    events = ea.Tensors(cs_metadata.CONFIG_SUMMARY_TAG)
    layouts = []
    for ev in events:
        layout = layout_pb2.Layout()
        layout.ParseFromString(ev.tensor_proto.string_val[0])
        layouts.append(layout)
    return layouts


def _charts(layout) -> dict:
    """``{category title: {chart title: [regexes]}}``."""
    return {c.title: {ch.title: list(ch.multiline.tag) for ch in c.chart} for c in layout.category}


def _step_value(ea, tag):
    return {e.step: e.value for e in ea.Scalars(tag)}


# -- runs and tags ---------------------------------------------------------------------------------
def test_one_run_dir_per_controller(written):
    log_dir, runs, _ = written
    assert set(runs) == {"nn", "mann"}
    assert sorted(os.listdir(log_dir)) == ["mann", "nn"]  # no extra hparams run
    for name, d in runs.items():
        assert os.path.dirname(d) == str(log_dir) and os.path.basename(d) == name
        files = os.listdir(d)
        assert len(files) == 1 and files[0].startswith("events.out.tfevents"), files


def test_scalar_tags(written):
    _, _, ea = written
    base = {
        "t",
        "y",
        "y_d",
        "u",
        "e/e_1",
        "e/e_2",
        "K/K_1",
        "K/K_2",
        "norms/W_hat_1",
        "norms/W_hat_2",
        "norms/V_hat_1",
        "norms/V_hat_2",
    }
    q_tags = {f"memory/q_{i}_{j}" for i in (1, 2) for j in range(1, N_HIDDEN + 1)}
    m_tags = {f"memory/M_r_{i}_{j}_over_c_w" for i in (1, 2) for j in range(1, N_HIDDEN + 1)}
    mann = set(ea["mann"].Tags()["scalars"])
    nn = set(ea["nn"].Tags()["scalars"])
    assert base | q_tags | m_tags | {"norms/mu_1", "norms/mu_2"} <= mann
    assert base | q_tags <= nn
    assert not {t for t in nn if t.startswith("memory/M_r") or t.startswith("norms/mu")}  # memory off


def test_points_subsampled_with_first_last_and_change_brackets(written, trajs):
    _, _, ea = written
    T = len(trajs["mann"].t)
    assert T > MAX_POINTS
    i_change = int(torch.searchsorted(trajs["mann"].t, torch.tensor(T_CHANGE)))
    for run in ea.values():
        tags = [tag for tag in run.Tags()["scalars"] if not tag.startswith("metrics/")]
        assert tags
        for tag in tags:
            steps = [e.step for e in run.Scalars(tag)]
            assert len(steps) <= MAX_POINTS, tag
            assert steps == sorted(set(steps)), tag
            assert steps[0] == 0 and steps[-1] == T - 1, tag
            assert {i_change - 1, i_change} <= set(steps), tag


def test_step_is_output_index_and_t_is_simulated_time(written, trajs):
    _, _, ea = written
    t = trajs["mann"].t.numpy()
    events = ea["mann"].Scalars("t")
    steps = np.array([e.step for e in events])
    np.testing.assert_allclose([e.value for e in events], t[steps], rtol=FLOAT32_RTOL, atol=1e-7)
    wall = np.array([e.wall_time for e in events])
    np.testing.assert_allclose(wall - wall[0], t[steps] - t[0], atol=1e-3)  # Relative axis = sim. time


def test_all_points_when_short(trajs, tmp_path):
    runs = write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=10_000)
    ea = _load(runs["mann"])
    assert len(ea.Scalars("y")) == len(trajs["mann"].t)
    np.testing.assert_allclose(
        [e.value for e in ea.Scalars("y")], trajs["mann"].y.numpy(), rtol=FLOAT32_RTOL, atol=1e-9
    )


def test_subsample_budget():
    t = np.linspace(0.0, 30.0, 3001)
    idx = _subsample(t, [5.0, 10.0, 20.0], 1000)
    assert len(idx) <= 1000 and idx[0] == 0 and idx[-1] == 3000
    assert {499, 500, 999, 1000, 1999, 2000} <= set(idx.tolist())
    assert np.all(np.diff(idx) > 0)
    assert _subsample(t, [5.0, 10.0], 2).tolist() == [0, 3000]
    assert len(_subsample(t, [], 7)) == 7


# -- custom scalars ----------------------------------------------------------------------------
def test_custom_scalars_layout_once_per_writer_with_chart_per_unit(written):
    _, _, ea = written
    layouts = {name: _layout(run) for name, run in ea.items()}
    for name, ls in layouts.items():
        assert len(ls) == 1, name
    assert layouts["nn"][0] == layouts["mann"][0]  # identical, so TensorBoard's merge keeps one copy
    charts = _charts(layouts["mann"][0])
    mann_tags = ea["mann"].Tags()["scalars"]
    for i in (1, 2):
        cat = charts[f"memory: step {i}"]
        assert len(cat) == N_HIDDEN
        for j in range(1, N_HIDDEN + 1):
            q_tag, m_tag = f"memory/q_{i}_{j}", f"memory/M_r_{i}_{j}_over_c_w"
            title = f"q_{i}({j}) and M_{i},r({j})/c_w"
            regexes = cat[title]
            matched = [t for t in mann_tags if any(re.search(r, t) for r in regexes)]
            assert sorted(matched) == sorted([q_tag, m_tag]), (title, matched)
    assert charts["tracking"]["y and y_d"] == ["^y$", "^y_d$"]


def test_layout_regexes_are_anchored():
    """Charts match tags by regex search: q_1_1 must not also pick up q_1_10."""
    tr = _traj(T=0.05)
    tr = replace(tr, q=[torch.rand(len(tr.t), 12), None], M_r=[torch.rand(len(tr.t), 12), None])
    from mann_torch.outputs.tensorboard import _layout as layout_of

    charts = layout_of({"a": tr}, {"a": C_W})["memory: step 1"]
    regexes = charts["q_1(1) and M_1,r(1)/c_w"][1]
    tags = [f"memory/q_1_{j}" for j in range(1, 13)] + [f"memory/M_r_1_{j}_over_c_w" for j in range(1, 13)]
    assert [t for t in tags if any(re.search(r, t) for r in regexes)] == [
        "memory/q_1_1",
        "memory/M_r_1_1_over_c_w",
    ]


def test_M_r_over_c_w_values(written, trajs):
    _, _, ea = written
    tr = trajs["mann"]
    for i in (1, 2):
        M = tr.M_r[i - 1].numpy()
        q = tr.q[i - 1].numpy()
        for j in (1, 2, 3, 6):
            got = _step_value(ea["mann"], f"memory/M_r_{i}_{j}_over_c_w")
            steps = np.array(sorted(got))
            np.testing.assert_allclose([got[s] for s in steps], M[steps, j - 1] / C_W, rtol=FLOAT32_RTOL)
            got_q = _step_value(ea["mann"], f"memory/q_{i}_{j}")
            np.testing.assert_allclose([got_q[s] for s in steps], q[steps, j - 1], rtol=FLOAT32_RTOL)


def test_c_w_zero_logs_raw_M_r_and_says_so(trajs, tmp_path):
    runs = write_tensorboard(tmp_path, trajs, c_w={"nn": C_W, "mann": C_W, "mann_cw0": 0.0}, max_points=20)
    ea = _load(runs["mann_cw0"])
    tags = set(ea.Tags()["scalars"])
    assert "memory/M_r_1_2" in tags and "memory/M_r_1_2_over_c_w" not in tags
    got = _step_value(ea, "memory/M_r_1_2")
    steps = np.array(sorted(got))
    np.testing.assert_allclose(
        [got[s] for s in steps], trajs["mann_cw0"].M_r[0].numpy()[steps, 1], rtol=FLOAT32_RTOL, atol=1e-12
    )
    layouts = [_layout(_load(d))[0] for d in runs.values()]
    assert all(lay == layouts[0] for lay in layouts)
    raw = _charts(layouts[0])["memory (raw M_r, c_w = 0): step 1"]
    (title,) = [k for k in raw if "M_1,r(2)" in k]
    assert "raw" in title and "mann_cw0" in title
    assert "^memory/M_r_1_2$" in raw[title]


# -- histograms and hparams --------------------------------------------------------------------
def test_histograms_of_hidden_layer(written, trajs, tmp_path):
    _, _, ea = written
    assert set(ea["mann"].Tags()["histograms"]) == {"hidden/q_1", "hidden/q_2"}
    hist = ea["mann"].Histograms("hidden/q_1")
    assert 2 <= len(hist) <= MAX_POINTS
    assert hist[-1].step == len(trajs["mann"].t) - 1
    assert hist[0].histogram_value.num == N_HIDDEN
    runs = write_tensorboard(
        tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=40, histogram_every=10
    )
    assert len(_load(runs["mann"]).Histograms("hidden/q_2")) == 5  # logged points 0, 10, 20, 30 and the last


def test_hparams_and_metrics(written):
    _, _, ea = written
    content = ea["mann"].PluginTagToContent("hparams")
    assert set(content) == {
        "_hparams_/experiment",
        "_hparams_/session_start_info",
        "_hparams_/session_end_info",
    }
    start = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/session_start_info"]
    ).session_start_info
    hp = start.hparams
    assert hp["controller"].string_value == "mann"
    assert hp["memory"].string_value == "dynamic"
    assert hp["c_w"].number_value == C_W
    assert hp["constants.K"].number_value == 20.0 and hp["constants.N"].number_value == 6
    assert hp["init"].string_value == "[0, 1]"
    exp = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    assert {m.name.tag for m in exp.metric_infos} == {"metrics/settling_time_1", "metrics/settling_time_2"}
    assert {h.name for h in exp.hparam_infos} >= {"controller", "memory", "c_w", "constants.K", "init"}
    (ev,) = ea["mann"].Scalars("metrics/settling_time_1")
    assert ev.value == pytest.approx(0.42, rel=FLOAT32_RTOL)
    (ev,) = ea["mann"].Scalars("metrics/settling_time_2")
    assert math.isnan(ev.value)  # None ("not settled") is logged as NaN
    nn_start = plugin_data_pb2.HParamsPluginData.FromString(
        ea["nn"].PluginTagToContent("hparams")["_hparams_/session_start_info"]
    ).session_start_info
    assert nn_start.hparams["memory"].string_value == "off"


# -- argument checking -------------------------------------------------------------------------
def _batched(tr):
    return replace(tr, u=tr.u[:, None])


@pytest.mark.parametrize(
    "change, arg",
    [
        (dict(c_w={}), "c_w"),
        (dict(c_w={"mann": C_W, "other": 1.0}), "c_w"),
        (dict(c_w={"mann": -1.0}), "c_w"),
        (dict(c_w={"mann": float("nan")}), "c_w"),
        (dict(c_w=0.75), "c_w"),
        (dict(max_points=1), "max_points"),
        (dict(max_points=10.0), "max_points"),
        (dict(histogram_every=0), "histogram_every"),
        (dict(hparams={"other": {}}), "hparams"),
        (dict(hparams={"mann": {"x": object()}}), "hparams"),
        (dict(hparams={"mann": 3}), "hparams"),
        (dict(metrics={"mann": {"x": "fast"}}), "metrics"),
        (dict(trajectories={}), "trajectories"),
        (dict(trajectories={"mann": "not a trajectory"}), "trajectories"),
        (dict(trajectories={"a/b": None}), "trajectories"),
        (dict(trajectories="batched"), "trajectories"),
        (dict(log_dir=""), "log_dir"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(trajs, tmp_path, change, arg):
    kw = dict(log_dir=tmp_path, trajectories={"mann": trajs["mann"]}, c_w={"mann": C_W})
    kw.update(change)
    if kw["trajectories"] == "batched":
        kw["trajectories"] = {"mann": _batched(trajs["mann"])}
    with pytest.raises(ValueError, match=arg) as info:
        write_tensorboard(kw.pop("log_dir"), kw.pop("trajectories"), **kw)
    assert isinstance(info.value, mt.ConfigError) and info.value.key == arg


def test_existing_run_is_refused(trajs, tmp_path):
    write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=5)
    with pytest.raises(ValueError, match="log_dir.*already holds"):
        write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=5)


def test_unknown_keyword_rejected(trajs, tmp_path):
    with pytest.raises(TypeError):
        write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_point=5)


def test_partial_trajectory_with_nan_is_written(trajs, tmp_path):
    tr = trajs["mann"]
    q = tr.q[0].clone()
    q[-5:] = float("nan")
    bad = replace(tr, q=[q, tr.q[1]], complete=False)
    runs = write_tensorboard(tmp_path, {"mann": bad}, c_w={"mann": C_W}, max_points=30)
    ea = _load(runs["mann"])
    assert math.isnan(ea.Scalars("memory/q_1_1")[-1].value)
    assert ea.Histograms("hidden/q_1")[-1].step < len(tr.t) - 1  # no histogram of NaN
    assert ea.Histograms("hidden/q_2")[-1].step == len(tr.t) - 1

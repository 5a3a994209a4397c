"""write_tensorboard: runs, tags, the millisecond time axis, the custom-scalars layout, hparams and
metrics, read back with TensorBoard's own event reader and, at the end, through a TensorBoard server."""

import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections import namedtuple
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import short_run
from tensorboard.backend.event_processing.plugin_event_accumulator import EventAccumulator
from tensorboard.plugins.custom_scalar import layout_pb2
from tensorboard.plugins.custom_scalar import metadata as cs_metadata
from tensorboard.plugins.hparams import plugin_data_pb2
from tensorboard.util.tensor_util import make_ndarray

import mann_torch as mt
from mann_torch.outputs.tensorboard import (
    GROUPS,
    ZOOM_AFTER_S,
    ZOOM_BEFORE_S,
    _subsample,
    change_windows,
    write_tensorboard,
)
from mann_torch.outputs.tensorboard import _layout as layout_of

C_W = 0.75
MAX_POINTS = 50
T_CHANGE = 1.0
FLOAT32_RTOL = 1e-6  # scalars are stored as float32
N_HIDDEN = 6
SERVER_START_S = 60.0  # most seconds to wait for a TensorBoard server to answer with the data
SETTLE = "settling_time_s/change_1_at_1s"
PEAK = "peak_abs_e_1/change_1_at_1s"


def _traj(memory="dynamic", c_w=C_W, T=2.0):
    return short_run(memory, c_w, ((T_CHANGE, 20.0),), T)


@pytest.fixture(scope="module")
def trajs():
    return {
        "nn": _traj("off"),
        "mann": _traj(),
        "mann_cw0": _traj(c_w=0.0),
        "mann_static": _traj("static"),
    }


CW_ALL = {"nn": C_W, "mann": C_W, "mann_cw0": 0.0, "mann_static": C_W}
MEMORY_ALL = {"nn": "off", "mann": "dynamic", "mann_cw0": "dynamic", "mann_static": "static"}
MEMORY_ALL_3 = {k: MEMORY_ALL[k] for k in ("nn", "mann", "mann_cw0")}


@pytest.fixture(scope="module")
def written(trajs, tmp_path_factory):
    """Two controllers written once; returns (log_dir, run_dirs, accumulators)."""
    log_dir = tmp_path_factory.mktemp("tb")
    two = {k: trajs[k] for k in ("nn", "mann")}
    consts = {"K": 20.0, "N": 6, "n_s": 1}
    runs = write_tensorboard(
        log_dir,
        two,
        c_w={"nn": C_W, "mann": C_W},
        memory={"nn": "off", "mann": "dynamic"},
        hparams={
            "nn": {"memory": "off", **consts, "C_w": 17.5},
            "mann": {"memory": "dynamic", **consts, "C_w": 10.0, "init": [0, 1]},
        },
        metrics={"mann": {SETTLE: 0.42, PEAK: None}},
        max_points=MAX_POINTS,
    )
    return log_dir, runs, {name: _load(d) for name, d in runs.items()}


class _Run:
    """One run read back with the event reader of TensorBoard's server (scalars stored as tensors)."""

    def __init__(self, run_dir):
        self._ea = EventAccumulator(str(run_dir), size_guidance={"tensors": 0})
        self._ea.Reload()

    def Tags(self) -> dict:
        return {"scalars": self._plugin_tags("scalars"), "histograms": self._plugin_tags("histograms")}

    def _plugin_tags(self, plugin: str) -> list:
        try:
            return sorted(self._ea.PluginTagToContent(plugin))
        except KeyError:  # no tag of that plugin
            return []

    def Scalars(self, tag) -> list:
        return [
            _Point(e.step, float(make_ndarray(e.tensor_proto)), e.wall_time) for e in self._ea.Tensors(tag)
        ]

    def Histograms(self, tag) -> list:
        """``(step, num)``: the number of values in each histogram."""
        return [_Histogram(e.step, make_ndarray(e.tensor_proto)[:, 2].sum()) for e in self._ea.Tensors(tag)]

    def __getattr__(self, name):  # SummaryMetadata, PluginTagToContent, Tensors
        return getattr(self._ea, name)


_Point = namedtuple("_Point", "step value wall_time")
_Histogram = namedtuple("_Histogram", "step num")


def _load(run_dir) -> _Run:
    return _Run(run_dir)


def _layout(ea: _Run) -> list:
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


def _ms(t) -> np.ndarray:
    return np.round(1000 * np.asarray(t)).astype(int)


def _memory_tag(name, i, j, window=None):
    """The tag of one memory chart, the same in the controller's two memory sub-runs."""
    if window is None:
        return f"2_memory/{name}/step_{i}_unit_{j}"
    return f"3_memory_at_changes/{name}/{window}/step_{i}_unit_{j}"


def _memory_tags(name, windows=("change_1_at_1s",)):
    return {
        _memory_tag(name, i, j, w) for i in (1, 2) for j in range(1, N_HIDDEN + 1) for w in (None, *windows)
    }


def _session_start(ea):
    content = ea.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    return plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info


def _experiment(ea):
    content = ea.PluginTagToContent("hparams")["_hparams_/experiment"]
    return plugin_data_pb2.HParamsPluginData.FromString(content).experiment


# -- runs and tags ---------------------------------------------------------------------------------
def test_one_run_per_controller_and_two_memory_sub_runs(written):
    """The controller's own run, and for a dynamic memory the sub-runs q and M_r_over_c_w, which
    TensorBoard colours apart: the run list is the memory charts' legend."""
    log_dir, runs, _ = written
    assert set(runs) == {"nn", "mann"}
    assert sorted(os.listdir(log_dir)) == ["mann", "nn"]  # no extra hparams run
    for name, d in runs.items():
        assert os.path.dirname(d) == str(log_dir) and os.path.basename(d) == name
        files = sorted(f for f in os.listdir(d) if os.path.isfile(os.path.join(d, f)))
        assert len(files) == 1 and files[0].startswith("events.out.tfevents"), files
    assert sorted(f for f in os.listdir(runs["mann"]) if os.path.isdir(os.path.join(runs["mann"], f))) == [
        "M_r_over_c_w",
        "q",
    ]
    assert [f for f in os.listdir(runs["nn"]) if os.path.isdir(os.path.join(runs["nn"], f))] == []


TRACKING = {"1_tracking/y", "1_tracking/y_d", "1_tracking/e_1", "1_tracking/e_2"}
ZOOMED = {t.replace("1_tracking/", "4_tracking_at_changes/change_1_at_1s/") for t in TRACKING}
BASE_TAGS = (
    TRACKING
    | ZOOMED
    | {
        "9_time/t",
        "5_input/u",
        "6_gains/K_1",
        "6_gains/K_2",
        "6_gains/K_1_minus_final",
        "6_gains/K_2_minus_final",
        "7_norms/W_hat_1",
        "7_norms/W_hat_2",
        "7_norms/V_hat_1",
        "7_norms/V_hat_2",
    }
)
HIDDEN_TAGS = {f"8_hidden_layer/q_{i}_{j}" for i in (1, 2) for j in range(1, N_HIDDEN + 1)}


def test_scalar_tags(written):
    _, runs, ea = written
    mann = set(ea["mann"].Tags()["scalars"])
    nn = set(ea["nn"].Tags()["scalars"])
    assert mann == BASE_TAGS | HIDDEN_TAGS | {"7_norms/mu_1", "7_norms/mu_2", SETTLE, PEAK}
    assert nn == BASE_TAGS | HIDDEN_TAGS  # memory off: no memory, no mu norm, no metrics given
    for sub in ("q", "M_r_over_c_w"):  # the memory charts' two curves: the same tags in two runs
        assert set(_load(os.path.join(runs["mann"], sub)).Tags()["scalars"]) == _memory_tags("mann")


def test_groups_sort_in_reading_order():
    """TensorBoard sorts groups by name (upper case first) and opens the Scalars dashboard's first
    three: tracking, memory and its zoomed views, then the input, gains, norms, hidden layer."""
    names = list(GROUPS.values())
    assert names == sorted(names) and names[:3] == ["1_tracking", "2_memory", "3_memory_at_changes"]
    assert all(n[0].isdigit() for n in names)  # digits sort before the metrics' group names


def test_gain_minus_its_final_value(written, trajs):
    _, _, ea = written
    K = trajs["mann"].K.numpy()[:, 1]
    got = _step_value(ea["mann"], "6_gains/K_2_minus_final")
    k = np.searchsorted(_ms(trajs["mann"].t.numpy()), sorted(got))
    np.testing.assert_allclose([got[s] for s in sorted(got)], K[k] - K[-1], rtol=FLOAT32_RTOL, atol=1e-9)
    assert (
        f"K_2(T) = {K[-1]:.6g}" in ea["mann"].SummaryMetadata("6_gains/K_2_minus_final").summary_description
    )


def test_static_memory_has_no_memory_tags_and_modes_are_inferred(trajs, tmp_path):
    runs = write_tensorboard(tmp_path, trajs, c_w=CW_ALL, max_points=20)  # memory=None: inferred
    ea = {name: _load(d) for name, d in runs.items()}
    assert {
        name: _session_start(run).hparams["memory"].string_value for name, run in ea.items()
    } == MEMORY_ALL
    static = set(ea["mann_static"].Tags()["scalars"])
    assert static == BASE_TAGS | HIDDEN_TAGS  # M_r / c_w of a static memory is q: nothing to overlay
    subs = sorted(d for d in os.listdir(runs["mann_cw0"]) if os.path.isdir(os.path.join(runs["mann_cw0"], d)))
    assert subs == ["M_r_raw", "q"]  # c_w = 0: the raw read
    assert set(_load(os.path.join(runs["mann_cw0"], "M_r_raw")).Tags()["scalars"]) == _memory_tags("mann_cw0")
    assert not [
        d for d in os.listdir(runs["mann_static"]) if os.path.isdir(os.path.join(runs["mann_static"], d))
    ]


def test_explicit_memory_mode_decides_the_charts(trajs, tmp_path):
    runs = write_tensorboard(
        tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, memory={"mann": "static"}, max_points=20
    )
    ea = _load(runs["mann"])
    assert not [t for t in ea.Tags()["scalars"] if "memory" in t or t.startswith("7_norms/mu")]
    assert [c.title for c in _layout(ea)[0].category] == ["tracking", "tracking, zoomed on each change"]
    assert not os.path.isdir(os.path.join(runs["mann"], "q"))


# -- time axis -------------------------------------------------------------------------------------
def test_step_is_simulated_milliseconds(written, trajs):
    _, _, ea = written
    t = trajs["mann"].t.numpy()
    events = ea["mann"].Scalars("9_time/t")
    steps = np.array([e.step for e in events])
    t_logged = np.array([e.value for e in events])
    np.testing.assert_allclose(t_logged, steps / 1000, atol=1e-9 + FLOAT32_RTOL * t.max())
    assert set(steps) <= set(_ms(t))
    wall = np.array([e.wall_time for e in events])
    np.testing.assert_allclose(wall - wall[0], steps / 1000 - t[0], atol=1e-3)  # Relative axis = sim. time


def test_points_subsampled_with_first_last_and_change_brackets(written, trajs):
    _, _, ea = written
    t = trajs["mann"].t.numpy()
    assert len(t) > MAX_POINTS
    i_change = int(np.searchsorted(t, T_CHANGE))
    for run in ea.values():
        tags = [tag for tag in run.Tags()["scalars"] if tag not in (SETTLE, PEAK) and "at_changes" not in tag]
        assert tags
        for tag in tags:
            steps = [e.step for e in run.Scalars(tag)]
            assert len(steps) <= MAX_POINTS, tag
            assert steps == sorted(set(steps)), tag
            assert steps[0] == _ms(t[0]) and steps[-1] == _ms(t[-1]), tag
            assert set(_ms(t[[i_change - 1, i_change]])) <= set(steps), tag


def test_grid_finer_than_a_millisecond_is_thinned(trajs, tmp_path):
    tr = trajs["mann"]
    fine = replace(tr, t=tr.t / 40, change_times=[T_CHANGE / 40])  # 0.25 ms output spacing
    runs = write_tensorboard(tmp_path, {"mann": fine}, c_w={"mann": C_W}, max_points=10_000)
    events = _load(runs["mann"]).Scalars("1_tracking/y")
    steps = [e.step for e in events]
    first_of_each_ms = np.unique(_ms(fine.t.numpy()), return_index=True)[1]
    assert steps == sorted(set(steps)) == list(_ms(fine.t.numpy())[first_of_each_ms])
    np.testing.assert_allclose(
        [e.value for e in events], tr.y.numpy()[first_of_each_ms], rtol=FLOAT32_RTOL, atol=1e-9
    )


def test_all_points_when_short(trajs, tmp_path):
    runs = write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=10_000)
    ea = _load(runs["mann"])
    assert len(ea.Scalars("1_tracking/y")) == len(trajs["mann"].t)
    np.testing.assert_allclose(
        [e.value for e in ea.Scalars("1_tracking/y")], trajs["mann"].y.numpy(), rtol=FLOAT32_RTOL, atol=1e-9
    )


def test_subsample_budget():
    t = np.linspace(0.0, 30.0, 3001)
    idx = _subsample(t, [5.0, 10.0, 20.0], 1000)
    assert len(idx) <= 1000 and idx[0] == 0 and idx[-1] == 3000
    assert {499, 500, 999, 1000, 1999, 2000} <= set(idx.tolist())
    assert np.all(np.diff(idx) > 0)
    assert _subsample(t, [5.0, 10.0], 2).tolist() == [0, 3000]
    assert len(_subsample(t, [], 7)) == 7


def test_every_tag_describes_itself_and_the_time_axis(written):
    _, runs, ea = written
    subs = [_load(os.path.join(runs["mann"], sub)) for sub in ("q", "M_r_over_c_w")]
    for run in [*ea.values(), *subs]:
        for tag in run.Tags()["scalars"]:
            desc = run.SummaryMetadata(tag).summary_description
            assert "simulated time in ms" in desc, (tag, desc)
    assert (
        "`q_1(2)` of NN 1 (computes x_2,d)"
        in ea["mann"].SummaryMetadata("8_hidden_layer/q_1_2").summary_description
    )
    desc = subs[1].SummaryMetadata(_memory_tag("mann", 2, 3)).summary_description
    assert "Memory read `M_2,r(3) / c_w` of NN 2 (computes u)" in desc
    desc = subs[0].SummaryMetadata(_memory_tag("mann", 2, 3, "change_1_at_1s")).summary_description
    assert "`q_2(3)`" in desc and "zoomed on change 1 at t = 1 s" in desc


# -- custom scalars ----------------------------------------------------------------------------
MEMORY_1 = "memory of NN 1 (computes x_2,d), mann (runs mann/q and mann/M_r_over_c_w)"
MEMORY_2 = "memory of NN 2 (computes u), mann (runs mann/q and mann/M_r_over_c_w)"
WINDOW_1 = "change 1 at t = 1 s, t in [0.5, 2] s"


def test_change_windows():
    ws = change_windows([5.0, 10.0, 20.0, 0.0, 40.0], 0.0, 30.0)  # changes at the ends: no window
    assert [(w.index, w.t, w.start, w.end) for w in ws] == [
        (1, 5.0, 5.0 - ZOOM_BEFORE_S, min(5.0 + ZOOM_AFTER_S, 10.0)),  # cut at the next change
        (2, 10.0, 10.0 - ZOOM_BEFORE_S, min(10.0 + ZOOM_AFTER_S, 20.0)),
        (3, 20.0, 20.0 - ZOOM_BEFORE_S, 20.0 + ZOOM_AFTER_S),
    ]
    assert change_windows([1.0, 3.0], 0.0, 2.0)[0].end == 2.0  # cut at the horizon
    assert change_windows([1.0, 1.5], 0.0, 9.0)[0].end == 1.5  # and at the next change
    assert ws[1].name == "change_2_at_10s"  # as the run metrics name a change


def test_layout_memory_charts_beside_their_zoomed_views(written):
    """Categories: tracking, tracking zoomed on each change, then per step the whole run's memory
    charts and one zoomed category per change; each memory chart selects one tag, written in the two
    memory sub-runs of one controller (so: two curves of two colours)."""
    _, runs, ea = written
    layouts = {name: _layout(run) for name, run in ea.items()}
    for name, ls in layouts.items():
        assert len(ls) == 1, name
    assert layouts["nn"][0] == layouts["mann"][0]  # identical, so TensorBoard's merge keeps one copy
    lay = layouts["mann"][0]
    charts = _charts(lay)
    zoomed_1 = f"memory of NN 1 (computes x_2,d), mann, zoomed on {WINDOW_1}"
    assert list(charts) == [
        "tracking",
        "tracking, zoomed on each change",
        MEMORY_1,
        zoomed_1,
        MEMORY_2,
        f"memory of NN 2 (computes u), mann, zoomed on {WINDOW_1}",
    ]
    assert [c.closed for c in lay.category] == [False] * 6  # the first MANN's zoomed views start open
    assert not [c for c in charts if "step" in c.lower()]  # TensorBoard's axis is "Step"
    assert all(title.endswith("vs t [ms]") for cat in charts.values() for title in cat)
    assert charts["tracking"]["y and y_d vs t [ms]"] == ["^1_tracking/y$", "^1_tracking/y_d$"]
    assert charts["tracking, zoomed on each change"][f"e_1 = y - y_d, {WINDOW_1} vs t [ms]"] == [
        "^4_tracking_at_changes/change_1_at_1s/e_1$"
    ]
    tags = {name: run.Tags()["scalars"] for name, run in ea.items()}
    for sub in ("q", "M_r_over_c_w"):
        tags[f"mann/{sub}"] = _load(os.path.join(runs["mann"], sub)).Tags()["scalars"]
    for i, cat, w in ((1, MEMORY_1, None), (2, MEMORY_2, None), (1, zoomed_1, "change_1_at_1s")):
        assert len(charts[cat]) == N_HIDDEN
        for j in range(1, N_HIDDEN + 1):
            less = "" if w is None else f" less q_{i}({j}) at 0.5 s, {WINDOW_1}"
            regexes = charts[cat][f"mann: q_{i}({j}) and M_{i},r({j})/c_w{less} vs t [ms]"]
            matched = {
                (run, t) for run, ts in tags.items() for t in ts if any(re.search(r, t) for r in regexes)
            }
            tag = _memory_tag("mann", i, j, w)
            assert matched == {("mann/q", tag), ("mann/M_r_over_c_w", tag)}


def test_layout_regexes_are_anchored():
    """Charts match tags by regex search: unit 1 must not also pick up unit 10 (nor mann_x's tags)."""
    tr = _traj(T=0.05)
    tr = replace(tr, q=[torch.rand(len(tr.t), 12), None], M_r=[torch.rand(len(tr.t), 12), None])
    trs = {"mann": tr, "mann_x": tr}
    layout = layout_of(trs, {"mann": "dynamic", "mann_x": "dynamic"}, {"mann": C_W, "mann_x": C_W})
    cats = _charts(layout)
    assert [c.title for c in layout.category if c.closed] == []  # no change: no zoomed views
    regexes = cats["memory of NN 1 (computes x_2,d), mann (runs mann/q and mann/M_r_over_c_w)"][
        "mann: q_1(1) and M_1,r(1)/c_w vs t [ms]"
    ]
    tags = [_memory_tag(c, 1, j) for c in trs for j in range(1, 13)]
    assert [t for t in tags if any(re.search(r, t) for r in regexes)] == ["2_memory/mann/step_1_unit_1"]


def test_zoomed_views_of_later_controllers_start_closed(trajs):
    modes = {"mann": "dynamic", "mann_b": "dynamic"}
    lay = layout_of(
        {"mann": trajs["mann"], "mann_b": trajs["mann"]},
        modes,
        {"mann": C_W, "mann_b": C_W},
        change_windows([T_CHANGE], 0.0, 2.0),
    )
    closed = {c.title: c.closed for c in lay.category}
    assert closed[f"memory of NN 1 (computes x_2,d), mann, zoomed on {WINDOW_1}"] is False
    assert closed[f"memory of NN 1 (computes x_2,d), mann_b, zoomed on {WINDOW_1}"] is True
    assert closed["memory of NN 1 (computes x_2,d), mann_b (runs mann_b/q and mann_b/M_r_over_c_w)"] is False


def test_M_r_over_c_w_values(written, trajs):
    _, runs, ea = written
    tr = trajs["mann"]
    ms = _ms(tr.t.numpy())
    sub_q, sub_m = (_load(os.path.join(runs["mann"], sub)) for sub in ("q", "M_r_over_c_w"))
    for i in (1, 2):
        M = tr.M_r[i - 1].numpy()
        q = tr.q[i - 1].numpy()
        for j in (1, 2, 3, 6):
            got = _step_value(sub_m, _memory_tag("mann", i, j))
            k = np.searchsorted(ms, sorted(got))
            np.testing.assert_allclose([got[s] for s in sorted(got)], M[k, j - 1] / C_W, rtol=FLOAT32_RTOL)
            for run, tag in ((sub_q, _memory_tag("mann", i, j)), (ea["mann"], f"8_hidden_layer/q_{i}_{j}")):
                got_q = _step_value(run, tag)
                np.testing.assert_allclose([got_q[s] for s in sorted(got)], q[k, j - 1], rtol=FLOAT32_RTOL)


def test_zoomed_memory_curves_less_q_at_the_window_start(written, trajs):
    """Both curves of a zoomed memory chart less the same value, q at the window's start: their
    distance stays, and the axis gets distinct ticks (TensorBoard prints three digits)."""
    _, runs, _ = written
    tr = trajs["mann"]
    t = tr.t.numpy()
    k0 = int(np.searchsorted(t, T_CHANGE - ZOOM_BEFORE_S - 1e-9))
    q, M = tr.q[0].numpy()[:, 1], tr.M_r[0].numpy()[:, 1] / C_W
    tag = _memory_tag("mann", 1, 2, "change_1_at_1s")
    for sub, v in (("q", q), ("M_r_over_c_w", M)):
        got = _step_value(_load(os.path.join(runs["mann"], sub)), tag)
        k = np.searchsorted(_ms(t), sorted(got))
        np.testing.assert_allclose([got[s] for s in sorted(got)], v[k] - q[k0], rtol=1e-5, atol=1e-7)
    desc = _load(os.path.join(runs["mann"], "q")).SummaryMetadata(tag).summary_description
    assert f"less {q[k0]:.6g} (`q_1(2)` at t = 0.5 s)" in desc


def test_zoomed_tags_hold_the_window_only(written, trajs):
    """A zoomed view's points are those of its window, all of them (the budget is per window)."""
    _, runs, ea = written
    t = trajs["mann"].t.numpy()
    inside = _ms(t[(t >= T_CHANGE - ZOOM_BEFORE_S - 1e-9) & (t <= 2.0 + 1e-9)])
    for run, tag in (
        (ea["mann"], "4_tracking_at_changes/change_1_at_1s/y"),
        (_load(os.path.join(runs["mann"], "M_r_over_c_w")), _memory_tag("mann", 1, 2, "change_1_at_1s")),
    ):
        steps = [e.step for e in run.Scalars(tag)]
        assert steps[0] == inside[0] and steps[-1] == inside[-1] and len(steps) <= MAX_POINTS
        assert set(steps) <= set(inside)
    assert write_tensorboard.__kwdefaults__["zoom"] is True


def test_no_zoomed_views_when_asked(trajs, tmp_path):
    runs = write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=20, zoom=False)
    ea = _load(runs["mann"])
    assert not [t for t in ea.Tags()["scalars"] if "at_changes" in t]
    assert "zoomed" not in " ".join(c.title for c in _layout(ea)[0].category)


def test_c_w_zero_logs_raw_M_r_apart(trajs, tmp_path):
    runs = write_tensorboard(tmp_path, trajs, c_w=CW_ALL, memory=MEMORY_ALL, max_points=20)
    raw = _load(os.path.join(runs["mann_cw0"], "M_r_raw"))
    got = _step_value(raw, _memory_tag("mann_cw0", 1, 2))
    k = np.searchsorted(_ms(trajs["mann_cw0"].t.numpy()), sorted(got))
    np.testing.assert_allclose(
        [got[s] for s in sorted(got)], trajs["mann_cw0"].M_r[0].numpy()[k, 1], rtol=FLOAT32_RTOL, atol=1e-12
    )
    layouts = [_layout(_load(d))[0] for d in runs.values()]
    assert all(lay == layouts[0] for lay in layouts)
    charts = _charts(layouts[0])
    assert [c for c in charts if "zoomed" not in c] == [
        "tracking",
        MEMORY_1,
        MEMORY_2,
        "raw memory read of NN 1 (computes x_2,d), mann_cw0, c_w = 0 (runs mann_cw0/q and mann_cw0/M_r_raw)",
        "raw memory read of NN 2 (computes u), mann_cw0, c_w = 0 (runs mann_cw0/q and mann_cw0/M_r_raw)",
    ]
    cat = charts[
        "raw memory read of NN 1 (computes x_2,d), mann_cw0, c_w = 0 (runs mann_cw0/q and mann_cw0/M_r_raw)"
    ]
    (title,) = [k for k in cat if "M_1,r(2)" in k]
    assert title.startswith("mann_cw0: ") and "raw" in title and title.endswith("vs t [ms]")
    assert cat[title] == ["^2_memory/mann_cw0/step_1_unit_2$"]


# -- histograms, hparams and metrics ----------------------------------------------------------------
def test_histograms_are_opt_in(written, trajs, tmp_path):
    _, _, ea = written
    assert ea["mann"].Tags()["histograms"] == []
    runs = write_tensorboard(
        tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=40, histogram_every=10
    )
    run = _load(runs["mann"])
    assert set(run.Tags()["histograms"]) == {"8_hidden_layer/q_1", "8_hidden_layer/q_2"}
    hist = run.Histograms("8_hidden_layer/q_2")
    assert len(hist) == 5  # logged points 0, 10, 20, 30 and the last
    assert hist[-1].step == _ms(trajs["mann"].t[-1]) and hist[0].num == N_HIDDEN


def test_hparams_only_those_that_differ_and_the_first_five_ticked(written):
    _, _, ea = written
    hp = _session_start(ea["mann"]).hparams
    assert set(hp) == {"controller", "memory", "C_w", "init"}  # K, N, n_s and c_w are shared
    assert hp["controller"].string_value == "mann" and hp["memory"].string_value == "dynamic"
    assert hp["C_w"].number_value == 10.0 and hp["init"].string_value == "[0, 1]"
    assert set(_session_start(ea["nn"]).hparams) == {"controller", "memory", "C_w"}
    exp = _experiment(ea["mann"])
    assert exp == _experiment(ea["nn"])
    # the dashboard names the runs in its first column: controller need not be ticked
    assert {(h.name, h.differs) for h in exp.hparam_infos} == {
        ("controller", False),
        ("memory", True),
        ("C_w", True),
        ("init", True),
    }
    assert [m.name.tag for m in exp.metric_infos] == [SETTLE, PEAK]


def test_c_w_is_ticked_before_the_others(trajs, tmp_path):
    """Six differing hyperparameters, TensorBoard ticks five: memory, c_w and n_s are among them."""
    names = ("nn", "mann", "mann_cw0")
    hp = {
        name: {"n_s": 3 if name == "mann" else 1, "K": 20.0 + k, "C_v": k, "C_w": -k, "a": k, "b": k}
        for k, name in enumerate(names)
    }
    runs = write_tensorboard(
        tmp_path,
        {k: trajs[k] for k in names},
        c_w={k: CW_ALL[k] for k in names},
        memory=MEMORY_ALL_3,
        hparams=hp,
        max_points=10,
    )
    ticked = {h.name for h in _experiment(_load(runs["mann"])).hparam_infos if h.differs}
    assert ticked == {"memory", "c_w", "n_s", "C_v", "C_w"}  # then by name; K, a, b and controller not


def test_metrics_logged_under_the_names_given(written, trajs):
    _, _, ea = written
    (ev,) = ea["mann"].Scalars(SETTLE)
    assert ev.value == pytest.approx(0.42, rel=FLOAT32_RTOL) and ev.step == _ms(trajs["mann"].t[-1])
    (ev,) = ea["mann"].Scalars(PEAK)
    assert math.isnan(ev.value)  # None ("not settled") is logged as NaN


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
        (dict(memory={"mann": "dynamc"}), "memory"),
        (dict(memory={}), "memory"),
        (dict(memory={"mann": "dynamic", "other": "off"}), "memory"),
        (dict(memory="dynamic"), "memory"),
        (dict(max_points=1), "max_points"),
        (dict(max_points=10.0), "max_points"),
        (dict(histogram_every=0), "histogram_every"),
        (dict(zoom="yes"), "zoom"),
        (dict(hparams={"other": {}}), "hparams"),
        (dict(hparams={"mann": {"x": object()}}), "hparams"),
        (dict(hparams={"mann": 3}), "hparams"),
        (dict(metrics={"mann": {"x": "fast"}}), "metrics"),
        (dict(metrics={"mann": {"x": {"nested": 1.0}}}), "metrics"),
        (dict(metrics={"mann": {"1_tracking/y": 1.0}}), "metrics"),  # the run's output curve
        (dict(metrics={"mann": {"": 1.0}}), "metrics"),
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
    with pytest.raises(ValueError, match=r"log_dir.*already holds"):
        write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_points=5)


def test_unknown_keyword_rejected(trajs, tmp_path):
    with pytest.raises(TypeError):
        write_tensorboard(tmp_path, {"mann": trajs["mann"]}, c_w={"mann": C_W}, max_point=5)


def test_partial_trajectory_with_nan_is_written(trajs, tmp_path):
    tr = trajs["mann"]
    q = tr.q[0].clone()
    q[-5:] = float("nan")
    bad = replace(tr, q=[q, tr.q[1]], complete=False)
    runs = write_tensorboard(tmp_path, {"mann": bad}, c_w={"mann": C_W}, max_points=30, histogram_every=1)
    ea = _load(runs["mann"])
    assert math.isnan(_load(os.path.join(runs["mann"], "q")).Scalars(_memory_tag("mann", 1, 1))[-1].value)
    assert ea.Histograms("8_hidden_layer/q_1")[-1].step < _ms(tr.t[-1])  # no histogram of NaN
    assert ea.Histograms("8_hidden_layer/q_2")[-1].step == _ms(tr.t[-1])


# -- through a TensorBoard server ------------------------------------------------------------------
def _tensorboard_binary() -> str | None:
    beside = Path(sys.executable).with_name("tensorboard")  # the test environment's own script
    return str(beside) if beside.exists() else shutil.which("tensorboard")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get_json(url: str):
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.load(response)


@pytest.fixture(scope="module")
def server(trajs, tmp_path_factory):
    """A TensorBoard server on 127.0.0.1 over one call's runs; yields (base URL, run dirs)."""
    binary = _tensorboard_binary()
    if binary is None:
        pytest.skip("the tensorboard command is not installed (it comes with the tensorboard package)")
    log_dir = tmp_path_factory.mktemp("tb_server")
    runs = write_tensorboard(
        log_dir, trajs, c_w=CW_ALL, memory=MEMORY_ALL, metrics={"mann": {SETTLE: 0.5}}, max_points=30
    )
    port = _free_port()
    out = open(log_dir / "server.log", "wb")  # noqa: SIM115 (closed after the server stops)
    proc = subprocess.Popen(
        [
            binary,
            "--logdir",
            str(log_dir),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--reload_interval",
            "1",
        ],
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + SERVER_START_S
        while True:
            try:
                tags = _get_json(f"{base}/data/plugin/scalars/tags")
                if set(runs) <= set(tags) and "mann_cw0/M_r_raw" in tags and SETTLE in tags["mann"]:
                    break
            except (urllib.error.URLError, ConnectionError, json.JSONDecodeError):
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(
                    f"TensorBoard did not serve the runs: {(log_dir / 'server.log').read_text()[-2000:]}"
                )
            time.sleep(0.2)
        yield base, runs
    finally:
        proc.terminate()  # this server's own process id, nothing found by name
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        out.close()


def test_server_custom_scalars_layout(server):
    base, _ = server
    layout = _get_json(f"{base}/data/plugin/custom_scalars/layout")
    titles = [c["title"] for c in layout["category"] if "zoomed" not in c["title"]]
    assert titles == [
        "tracking",
        MEMORY_1,
        MEMORY_2,
        "raw memory read of NN 1 (computes x_2,d), mann_cw0, c_w = 0 (runs mann_cw0/q and mann_cw0/M_r_raw)",
        "raw memory read of NN 2 (computes u), mann_cw0, c_w = 0 (runs mann_cw0/q and mann_cw0/M_r_raw)",
    ]  # one copy of the four runs' layouts; no chart of nn or mann_static
    chart = layout["category"][2]["chart"][2]
    assert chart["title"] == "mann: q_1(3) and M_1,r(3)/c_w vs t [ms]"
    assert chart["multiline"]["tag"] == ["^2_memory/mann/step_1_unit_3$"]


def test_server_runs_tags_descriptions_and_steps(server, trajs):
    """The memory sub-runs are runs of their own (TensorBoard colours them apart)."""
    base, _ = server
    tags = _get_json(f"{base}/data/plugin/scalars/tags")  # {run: {tag: {displayName, description}}}
    assert set(tags) == {*MEMORY_ALL, "mann/q", "mann/M_r_over_c_w", "mann_cw0/q", "mann_cw0/M_r_raw"}
    assert set(tags["mann/q"]) == set(tags["mann/M_r_over_c_w"]) == _memory_tags("mann")
    assert not [t for name in MEMORY_ALL for t in tags[name] if "memory" in t]
    assert all(set(tags[name]) >= HIDDEN_TAGS for name in MEMORY_ALL)
    assert all(
        "simulated time in ms" in d["description"] for run_tags in tags.values() for d in run_tags.values()
    )
    tag = _memory_tag("mann", 1, 1)
    points = _get_json(f"{base}/data/plugin/scalars/scalars?run=mann/M_r_over_c_w&tag={tag}")
    assert points[0][1] == 0 and points[-1][1] == _ms(trajs["mann"].t[-1])  # [wall time, step, value]


@pytest.mark.slow
def test_browser_draws_the_custom_scalars_dashboard(server, tmp_path):
    """Headless Chromium renders the dashboard over the server's runs: an image of the size asked
    for, with the colours of several runs in it (not a blank or an error page)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium is not installed (Debian: apt-get install chromium)")
    from matplotlib.image import imread

    base, _ = server
    shot = tmp_path / "custom_scalars.png"
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
    ]
    subprocess.run(
        [
            chromium,
            *flags,
            f"--user-data-dir={tmp_path / 'profile'}",
            "--window-size=1400,1600",
            "--virtual-time-budget=30000",
            f"--screenshot={shot}",
            f"{base}/#custom_scalars&_smoothingWeight=0",
        ],
        check=True,
        capture_output=True,
        timeout=180,
    )
    img = imread(shot)
    assert img.shape[:2] == (1600, 1400)
    rgb = np.round(img[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    saturated = rgb[(rgb.max(axis=1).astype(int) - rgb.min(axis=1)) > 80]  # coloured pixels, not grey
    assert len(np.unique(saturated // 32, axis=0)) >= 6  # the orange bar and several run colours

"""plots: each figure is written as a real image of the expected size; bad arguments raise."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers import short_run
from matplotlib import rc_context
from matplotlib.image import imread

from mann_torch.outputs.plots import _default_windows, plot_error_log, plot_memory, plot_response

C_W = 0.75
CHANGES = (0.5, 1.0, 1.5)
DPI = 120
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _traj(memory="dynamic", c_w=C_W, T=2.0):
    return short_run(memory, c_w, ((CHANGES[0], 20.0), (CHANGES[1], 2.0), (CHANGES[2], 1 / 40)), T)


@pytest.fixture(scope="module")
def trajs():
    return {"nn": _traj("off"), "mann": _traj(), "mann_cw0": _traj(c_w=0.0)}


def _check_png(path, width_in, height_in):
    path = Path(path)
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    img = imread(path)
    h, w = img.shape[:2]
    assert (w, h) == (round(width_in * DPI), round(height_in * DPI))
    assert np.asarray(img).std() > 0.01  # not a blank canvas


def test_plot_response_default_windows(trajs, tmp_path):
    out = plot_response(trajs, trajs["mann"].change_times, tmp_path / "sub" / "response.png")
    assert out == tmp_path / "sub" / "response.png"
    _check_png(out, 2 * 6.0, 4.6)  # two panels: around the first two changes, around the last


def test_plot_response_explicit_windows_and_default_change_times(trajs, tmp_path):
    out = plot_response(
        {"mann": trajs["mann"]}, None, str(tmp_path / "r.png"), windows=[(0, 2), (0.4, 0.8), (1.4, 2)]
    )
    _check_png(out, 3 * 6.0, 4.6)


def test_default_windows_follow_the_paper():
    assert _default_windows([5.0, 10.0, 20.0], 0.0, 30.0) == [(4.0, 18.0), (19.0, 28.0)]
    assert _default_windows([5.0, 10.0], 0.0, 30.0) == [(4.0, 18.0)]
    assert _default_windows([5.0], 0.0, 10.0) == [(4.0, 10.0)]
    assert _default_windows([], 0.0, 30.0) == [(0.0, 30.0)]
    assert _default_windows([0.0, 40.0], 0.0, 30.0) == [(0.0, 30.0)]  # changes at the ends are not windows


def test_plot_memory_with_comparison_rows(trajs, tmp_path):
    out = plot_memory(
        trajs["mann"],
        CHANGES[2],
        tmp_path / "memory.png",
        c_w=C_W,
        compare={"c_w = 0": trajs["mann_cw0"], "NN": trajs["nn"]},
        window=0.4,
    )
    _check_png(out, 2 * 5.5, 2 * 3.6)  # one row holds every compared controller's q


def test_plot_memory_options(trajs, tmp_path):
    out = plot_memory(
        trajs["mann_cw0"],
        CHANGES[1],
        tmp_path / "m.png",
        c_w=0.0,
        step=2,
        units=(1, 4, 6),
        window=(0.2, 0.3),
        label="MANN-w",
    )
    _check_png(out, 3 * 5.5, 3.6)


def test_plot_error_log(trajs, tmp_path):
    _check_png(plot_error_log(trajs, trajs["mann"].change_times, tmp_path / "e.png"), 10.0, 4.8)
    _check_png(plot_error_log(trajs, [], tmp_path / "e2.png", band=1e-4), 10.0, 4.8)


# -- argument checking -------------------------------------------------------------------------
def _batched(tr):
    return replace(tr, u=tr.u[:, None])


@pytest.mark.parametrize(
    "kw, arg",
    [
        (dict(trajectories={}), "trajectories"),
        (dict(trajectories={"mann": 1}), "trajectories"),
        (dict(trajectories="batched"), "trajectories"),
        (dict(change_times=[1.0, float("nan")]), "change_times"),
        (dict(change_times=3.0), "change_times"),
        (dict(path="response.unknownformat"), "path"),
        (dict(path=3), "path"),
        (dict(windows=[(2.0, 1.0)]), "windows"),
        (dict(windows=[(5.0, 6.0)]), "windows"),
        (dict(windows=[]), "windows"),
        (dict(windows=[1.0]), "windows"),
        (dict(labels={"other": "x"}), "labels"),
        (dict(labels={"mann": ""}), "labels"),
        (dict(labels=["MANN"]), "labels"),
        (dict(extra_formats="pdf"), "extra_formats"),
        (dict(extra_formats=["docx"]), "extra_formats"),
        (dict(inset="yes"), "inset"),
    ],
)
def test_plot_response_bad_arguments(trajs, tmp_path, kw, arg):
    args = dict(trajectories={"mann": trajs["mann"]}, change_times=list(CHANGES), path=tmp_path / "x.png")
    args.update(kw)
    if args["trajectories"] == "batched":
        args["trajectories"] = {"mann": _batched(trajs["mann"])}
    if isinstance(args["path"], str):
        args["path"] = tmp_path / args["path"]
    with pytest.raises(ValueError, match=arg):
        plot_response(args.pop("trajectories"), args.pop("change_times"), args.pop("path"), **args)
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "kw, arg",
    [
        (dict(trajectory="nn"), "trajectory"),  # no memory
        (dict(trajectory="batched"), "trajectory"),
        (dict(c_w=-0.1), "c_w"),
        (dict(step=3), "step"),
        (dict(step=0), "step"),
        (dict(units=(0,)), "units"),
        (dict(units=(7,)), "units"),
        (dict(units=()), "units"),
        (dict(units=(2.0,)), "units"),
        (dict(t_change=5.0), "t_change"),
        (dict(window=-1.0), "window"),
        (dict(window=(0.0, 0.0)), "window"),
        (dict(window=(1.0, 2.0, 3.0)), "window"),
        (dict(compare={"x": "not a trajectory"}), "compare"),
        (dict(compare=[1]), "compare"),
    ],
)
def test_plot_memory_bad_arguments(trajs, tmp_path, kw, arg):
    args = dict(trajectory=trajs["mann"], t_change=CHANGES[2], c_w=C_W)
    args.update(kw)
    if isinstance(args["trajectory"], str):
        args["trajectory"] = trajs["nn"] if args["trajectory"] == "nn" else _batched(trajs["mann"])
    with pytest.raises(ValueError, match=arg):
        plot_memory(args.pop("trajectory"), args.pop("t_change"), tmp_path / "x.png", **args)


@pytest.mark.parametrize("band", [0.0, -1e-4, float("inf"), "small"])
def test_plot_error_log_bad_band(trajs, tmp_path, band):
    with pytest.raises(ValueError, match="band"):
        plot_error_log(trajs, list(CHANGES), tmp_path / "x.png", band=band)


def test_unknown_keywords_rejected(trajs, tmp_path):
    with pytest.raises(TypeError):
        plot_response(trajs, [], tmp_path / "a.png", window=[(0, 1)])
    with pytest.raises(TypeError):
        plot_memory(trajs["mann"], 1.0, tmp_path / "b.png", c_w=C_W, unit=(2,))
    with pytest.raises(TypeError):
        plot_error_log(trajs, [], tmp_path / "c.png", bands=1e-4)


# -- labels, formats and the runner's figures ----------------------------------------------------------
def _svg_text(path) -> str:
    return Path(path).read_text()


def test_labels_not_keys_in_the_legends(trajs, tmp_path):
    """With text kept as text in SVG, the legend holds the labels given, not the keys."""
    labels = {"nn": "NN", "mann": "MANN", "mann_cw0": "MANN-w (c_w = 0)"}
    with rc_context({"svg.fonttype": "none"}):
        svg = _svg_text(plot_response(trajs, list(CHANGES), tmp_path / "r.svg", labels=labels))
        err = _svg_text(plot_error_log(trajs, list(CHANGES), tmp_path / "e.svg", labels={"mann": "MANN"}))
        mem = _svg_text(
            plot_memory(trajs["mann"], CHANGES[2], tmp_path / "m.svg", c_w=C_W, compare={"NN": trajs["nn"]})
        )
    assert "MANN-w (c_w = 0)" in svg and ">mann_cw0<" not in svg
    assert "MANN" in err and ">nn<" in err  # a controller without a label keeps its key
    assert "without a written memory" in mem


def test_inset_zooms_on_the_first_change_of_each_panel(trajs, tmp_path):
    with rc_context({"svg.fonttype": "none"}):
        with_inset = _svg_text(plot_response(trajs, list(CHANGES), tmp_path / "a.svg"))
        without = _svg_text(plot_response(trajs, list(CHANGES), tmp_path / "b.svg", inset=False))
    # the inset's axes are an extra axes group per panel with a change (two panels here)
    assert with_inset.count('id="axes_') == without.count('id="axes_') + 2


def test_extra_formats_are_saved_beside(trajs, tmp_path):
    out = plot_error_log(trajs, list(CHANGES), tmp_path / "e.png", extra_formats=("pdf", "svg"))
    assert out == tmp_path / "e.png" and out.read_bytes()[:8] == PNG_MAGIC
    assert (tmp_path / "e.pdf").read_bytes()[:5] == b"%PDF-"
    assert "<svg" in (tmp_path / "e.svg").read_text()[:2000]
    plot_memory(trajs["mann"], CHANGES[2], tmp_path / "m.pdf", c_w=C_W, extra_formats=["svg"])
    assert (tmp_path / "m.pdf").is_file() and (tmp_path / "m.svg").is_file()


def test_the_runner_writes_figures_in_the_formats_asked(tmp_path):
    from runner_helpers import SCEN1, SHORT

    from mann_torch.errors import ConfigError
    from mann_torch.runner.config import load_config
    from mann_torch.runner.experiment import run_experiment

    over = [o for o in SHORT if not o.startswith(("horizon", "changes", "output.figures"))] + [
        "horizon=0.6",
        "changes=[{t: 0.3, kind: scale, value: 20}]",
        "controllers={nn: {memory: 'off', label: NN}, mann: {memory: dynamic, label: MANN}}",
        "output.figure_formats=[pdf, svg]",
        "output.progress=false",
    ]
    res = run_experiment(load_config(SCEN1, over), out_dir=tmp_path)
    names = sorted(p.name for p in (res.run_dir / "figures").iterdir())
    assert names == [f"{f}.{x}" for f in ("error_log", "memory_mann", "response") for x in ("pdf", "svg")]
    assert load_config(SCEN1).output.figure_formats == ["png"]
    with pytest.raises(ConfigError, match=r"output\.figure_formats"):
        load_config(SCEN1, ["output.figure_formats=[jpeg]"])

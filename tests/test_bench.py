"""Smoke test of ``mann-torch bench --quick``: it runs and reports the documented fields (no timings)."""

import json
import math
import time

import pytest
import torch

from experiments import render_bench
from mann_torch.runner import bench, cli
from mann_torch.solve.dopri5 import dopri5
from mann_torch.solve.stacked import StackedField

QUICK = ["--quick", "--json", "--no-retain-freed-memory"]  # the test process's malloc left as it is


def test_quick_json_has_the_documented_fields(capsys):
    status = _bench([*QUICK, "--horizon", "0.5", "--batches", "1,4,32", "--peer-batches", "3"])
    assert status == 0
    out = json.loads(capsys.readouterr().out)
    solo = out["solo"]
    for key in ("torch_s", "scipy_s", "ratio", "ratio_no_compile", "nfe", "us_per_eval", "scipy_nfe"):
        assert isinstance(solo[key], (int, float)) and solo[key] > 0, key
    # SciPy end to end (its solve and its signals at the output times), as torch's totals are
    assert 0 < solo["scipy_solve_s"] < solo["scipy_s"] and solo["scipy_outputs_s"] > 0
    assert (
        abs(solo["scipy_s"] - solo["scipy_solve_s"] - solo["scipy_outputs_s"]) < 1e-9
    )  # one repeat in --quick
    fast = solo["variants"]["fast"]
    assert abs(fast["ratio_to_scipy"] - fast["solve_s"] / solo["scipy_s"]) < 1e-12
    assert abs(fast["integrate_ratio_to_scipy"] - fast["integrate_s"] / solo["scipy_solve_s"]) < 1e-12
    assert set(solo["variants"]) == {"torchdiffeq", "fast"}  # --quick does not compile
    assert solo["variants"]["fast"]["max_abs_e1_minus_scipy"] < 1e-6  # same weights, same answer
    for name, v in solo["variants"].items():  # every run records signals, so its recording time is > 0
        assert 0 < v["integrate_s"] < v["solve_s"], name
    assert [row["B"] for row in out["batch"]] == [1, 4, 32]
    # the layout simulate used (eager fast solver: batch-last from B = 32)
    assert [row["path"] for row in out["batch"]] == ["stacked", "stacked", "stacked, batch-last"]
    for row in out["batch"]:
        for key in ("total_s", "per_run_s", "us_per_plant_eval", "integrate_s"):
            assert row[key] > 0, key
        assert row["peak_memory_bytes"] > 0  # on CPU: the process's resident memory
        assert 0 <= row["memory_increase_bytes"] <= row["peak_memory_bytes"]
        assert row["integrate_s"] < row["total_s"]  # the recording's (positive) time taken out
        assert "compile_or_load_s" not in row  # eager: no first call reported
        assert abs(row["speedup_vs_scipy_loop"] - solo["scipy_s"] / row["per_run_s"]) < 1e-9
        assert (
            abs(
                row["speedup_vs_scipy_loop_integrate"]
                - solo["scipy_solve_s"] / (row["integrate_s"] / row["B"])
            )
            < 1e-9
        )
    assert out["machine"]["malloc_retains_freed_memory"] is False  # --no-retain-freed-memory
    assert out["scaling"]["points"] and math.isfinite(out["scaling"]["exponent"])
    assert out["compile"] == {"enabled": False}
    assert out["meta"]["command"].startswith("mann-torch bench --quick") and out["meta"]["date"]
    for probe in ("probe_start", "probe_end"):  # the quietness evidence the record carries
        assert out["meta"][probe]["state_copy_us"] > 0, probe
    assert "targets" not in out  # the targets live with the benchmark's documentation
    peers = out["peers"]
    assert set(peers["kinds"]) == {"homogeneous", "heterogeneous"}
    for kind in peers["kinds"].values():
        assert [row["peer"] for row in kind["rows"]] == peers["peers"] and kind["scipy_per_plant_s"] > 0
    assert (
        "batch_compiled" not in out and out["settings"]["batch_compile"] is False
    )  # --quick: nothing compiled
    table = bench.format_table(out)
    assert "(a) one 0.5 s scenario-1 MANN run" in table and "(c) cost per evaluation" in table
    assert "(e) peers on the same stacked right-hand side" in table
    assert "quietness (quiet_probe), start / end: one 4096-plant state copy" in table
    page = render_bench.render(out, "quick")
    assert "mann-torch bench --quick" in page and "| target | measured | limit | met |" in page
    start, end = (round(out["meta"][p]["state_copy_us"]) for p in ("probe_start", "probe_end"))
    assert f"one copy of a 4096-plant state {start} / {end} µs" in page


def test_the_probe_line_reads_both_probes():
    """The quietness line: both copy times, and a dash where the OS has no load average."""
    meta = {"command": "mann-torch bench", "date": "2026-12-24"}
    assert render_bench._probe(
        {
            **meta,
            "probe_start": {"state_copy_us": 150.4, "load_average_1min": None},
            "probe_end": {"state_copy_us": 160.0, "load_average_1min": 1.0},
        }
    ) == ("one copy of a 4096-plant state 150 / 160 µs, load average – / 1.00")


def test_peak_memory_sees_a_block_freed_before_the_end():
    # the kernel's high-water mark (or the sampler) catches 200 MB touched and freed inside the block
    size = 200 * 2**20
    with bench._PeakRSS(torch.device("cpu")) as mem:
        big = torch.ones(size // 8, dtype=torch.float64)
        if mem.method.startswith("sampled"):  # no /proc/self/clear_refs: give the sampler time to see it
            time.sleep(0.2)
        del big
    assert mem.method in ("VmHWM", "sampled every 50 ms")
    assert mem.peak - mem.base >= 0.9 * size


def _bench(argv):
    """``mann-torch bench ARGV`` (its arguments are parsed in cli.py, as every command's are)."""
    return cli.main(["bench", *argv])


def _bench_args(argv):
    return cli._parser().parse_args(["bench", *argv])


def test_bad_arguments_exit_nonzero(capsys):
    with pytest.raises(SystemExit) as info:
        _bench(["--quick", "--no-such-option"])
    assert info.value.code == 2
    assert _bench([*QUICK, "--device", "no-such-device"]) == 2
    assert "no-such-device" in capsys.readouterr().err
    for bad in (
        ["--peers", "scipy,fast"],
        ["--peers", "fast,fast"],
        ["--peer-batches", "0"],
        ["--batches", "a"],
    ):
        with pytest.raises(SystemExit) as info:
            _bench([*QUICK, *bad])
        assert info.value.code == 2, bad
    assert "unknown peer(s) ['scipy']" in capsys.readouterr().err
    assert _bench_args([]).retain_freed_memory is True  # as mann-torch sweep and study do
    assert _bench_args(["--no-retain-freed-memory"]).retain_freed_memory is False
    assert _bench_args(["--peers", "none"]).peers == []


def test_batch_compile_flag_and_the_compiled_rows(monkeypatch, capsys):
    """``--batch-compile`` adds ``batch_compiled`` (B >= 32 only) beside the eager rows; here with
    torch.compile replaced by the function itself, so only the bench's plumbing is exercised."""
    from mann_torch.solve import dopri5

    assert _bench_args([]).batch_compile is None  # follows --compile
    assert _bench_args(["--batch-compile"]).batch_compile is True
    assert _bench_args(["--no-batch-compile"]).batch_compile is False
    monkeypatch.setattr(
        dopri5, "compiled", lambda fn, dynamic=None, fullgraph=False: fn
    )  # the public hook every compile goes through
    monkeypatch.setattr(dopri5, "STEP_GROUP", 16)  # batches above it: also a step per group of plants
    monkeypatch.setattr(bench, "STEP_GROUP", 16)
    args = [*QUICK, "--batch-compile", "--horizon", "0.3", "--batches", "1,32", "--peers", "none"]
    assert _bench(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert [row["B"] for row in out["batch"]] == [1, 32]
    (row,) = out["batch_compiled"]
    assert row["B"] == 32 and row["path"] == "stacked, compiled, batch-last"
    assert row["first_call_s"] > 0 and row["compile_or_load_s"] >= 0
    assert out["compile"]["batch_compile_or_load_s"] == {"32": row["compile_or_load_s"]}
    assert out["settings"]["batch_compile"] is True
    (group,) = out["batch_compiled_per_group"]
    assert group["B"] == 32 and group["path"] == "stacked, compiled, batch-last, per group"
    table = bench.format_table(out)
    assert "eager, then compiled, then compiled per group" in table and "batch-last, per group" in table


def test_targets_read_the_eager_and_the_compiled_batches_and_the_peers():
    """The targets (experiments/render_bench.py, not the package) as measured ratios against limits."""

    def row(B, per_run, us, speedup):
        return {
            "B": B,
            "per_run_s": per_run,
            "integrate_s": per_run * B * 0.8,
            "us_per_plant_eval": us,
            "us_per_plant_eval_integrate": us * 0.8,
            "speedup_vs_scipy_loop": speedup,
            "speedup_vs_scipy_loop_integrate": speedup * 1.25,
        }

    def peer(B, name, per_plant, own=None):
        return {"B": B, "peer": name, "per_plant_s": per_plant} | (
            {} if own is None else {"own_plant_evaluations": own}
        )

    solo = {
        "ratio": 0.7,
        "torch_path": "fast_compiled",
        "ratio_no_compile": 2.0,
        "variants": {"fast": {"integrate_ratio_to_scipy": 2.1}},
    }
    r = {
        "solo": solo,
        "scaling": {"exponent": 0.5},
        "batch": [row(1024, 0.011, 2.2, 50.0), row(4096, 0.01, 2.1, 55.0)],
        "batch_compiled": [row(1024, 0.009, 1.8, 70.0), row(4096, 0.009, 1.4, 75.0)],
        "batch_compiled_per_group": [row(1024, 0.008, 1.6, 80.0)],
        "peers": {
            "kinds": {
                "homogeneous": {
                    "scipy_per_plant_s": 2.0,
                    "rows": [peer(16, "fast", 1.0), peer(16, "fast_per_plant", 1.5, 1000)],
                },
                "heterogeneous": {
                    "scipy_per_plant_s": 2.8,
                    "rows": [
                        peer(16, "fast", 1.5),
                        peer(16, "fast_per_plant", 1.1, 1450),
                        peer(16, "torchode", 1.2),
                    ],
                },
            }
        },
    }
    got = {what: (value, met) for what, value, _, _, met in render_bench.targets(r)}
    assert got["B = 1024 eager, speed-up over the SciPy loop (end to end)"] == (50.0, False)
    assert got["B = 1024 compiled, speed-up over the SciPy loop (end to end)"] == (70.0, True)
    assert got["B = 4096 eager, µs per plant-evaluation (end to end)"][1] is False
    assert got["B = 4096 compiled, µs per plant-evaluation (end to end)"] == (1.4, True)
    assert got["B = 1024 compiled, per group, speed-up over the SciPy loop (end to end)"] == (80.0, True)
    assert "B = 4096 compiled, per group, µs per plant-evaluation (end to end)" not in got
    # ours: the faster of the shared and the per-plant step on each batch
    assert got["B = 16: heterogeneous / homogeneous, s per plant (ours)"] == pytest.approx((1.1, True))
    assert got["B = 16: heterogeneous, ours / torchode, s per plant"] == pytest.approx((1.1 / 1.2, True))
    ref = "heterogeneous / homogeneous, s per plant, the SciPy loop (reference)"
    assert got[ref] == pytest.approx((1.4, None))  # no target: the plants' own work
    own = "B = 16: heterogeneous / homogeneous, the plants' own evaluations (reference)"
    assert got[own] == pytest.approx((1.45, None))
    assert "| – | – |" in render_bench.render_targets(r)
    assert got["solo compiled, x SciPy (end to end)"] == (0.7, True)
    assert got["cost against state size, fitted exponent"] == (0.5, True)


def test_peers_agree_and_torchode_is_optional():
    """Section (e): every peer integrates the same batch to the tolerance; torchode where installed
    (else left out, saying why)."""
    torch.set_num_threads(1)
    out = bench.bench_peers([3], 0.2, 1, torch.device("cpu"))
    have = bench.torchode_available() is None
    assert out["peers"] == [p for p in bench.PEERS if have or p != "torchode"]
    assert out["torchode"] == ("installed" if have else bench.torchode_available())
    for kind in out["kinds"].values():
        for row in kind["rows"]:
            assert row["max_abs_diff_vs_first"] < 1e-6, row  # to the tolerance of one another
            assert row["nfe"] > 0 and row["plant_evaluations"] >= row["nfe"]
            if row["peer"] == "fast_per_plant":  # the plants' own steps: no more than evaluated
                assert 0 < row["own_plant_evaluations"] <= row["plant_evaluations"]
            else:
                assert "own_plant_evaluations" not in row
    # each plant's own evaluations in the batch are those of its solve alone (one interval: exact)
    cpu = torch.device("cpu")
    loop = bench._peer_loop("heterogeneous", 3, cpu)
    _, _, pe, own = bench._integrate("fast_per_plant", loop, 0.2, cpu)
    assert own.shape == (3,) and int(own.sum()) <= pe
    y = loop.initial_state(torch.zeros(2, dtype=torch.float64))
    iv = loop.changes.intervals(0.0, 0.2, 2, dtype=y.dtype)[0]
    field = StackedField(loop, iv.scale, iv.offset, (3,))
    t = torch.tensor([iv.t_start, iv.t_end], dtype=y.dtype)
    for i in range(3):
        alone = dopri5(field.select(torch.tensor([i])), y[i : i + 1], t, rtol=bench.RTOL, atol=bench.ATOL)
        assert int(own[i]) == alone.nfe
    # index: those plants of the batch, the same plants
    y_all, *_ = bench._integrate("fast_per_plant", loop, 0.2, cpu)
    y_two, _, _, own_two = bench._integrate("fast_per_plant", loop, 0.2, cpu, index=[2, 0])
    torch.testing.assert_close(y_two, y_all[[2, 0]], rtol=1e-10, atol=1e-12)
    assert own_two.tolist() == own[[2, 0]].tolist()
    with pytest.raises(ValueError, match="index: only for our peers"):
        bench._integrate("torchdiffeq", loop, 0.2, cpu, index=[0])


def test_torchode_peer_runs_the_stacked_field():
    pytest.importorskip(
        "torchode", reason="torchode is the optional [bench] extra: pip install 'mann_torch[bench]'"
    )
    torch.set_num_threads(1)
    loop = bench._peer_loop("heterogeneous", 4, torch.device("cpu"))
    y_ode, nfe, pe, _ = bench._integrate("torchode", loop, 0.2, torch.device("cpu"))
    y_ours, *_ = bench._integrate("fast_per_plant", loop, 0.2, torch.device("cpu"))
    assert y_ode.shape == (4, loop.state_size) and pe == 4 * nfe
    assert (y_ode - y_ours).abs().max() < 1e-6


def test_the_performance_page_is_its_bench_outputs_rendered():
    """docs/performance.md: each figures section is experiments/render_bench.py's rendering of the
    committed bench output it names (``--page`` leaves the page as it is), and the page carries no
    issue numbers or commit hashes."""
    import re

    from helpers import ROOT

    page = (ROOT / "docs" / "performance.md").read_text()
    files = [m.group("file") for m in render_bench._SECTION.finditer(page)]
    assert files == ["docs/bench/cpu.json", "docs/bench/cpu-glibc.json", "docs/bench/cpu-peers4096.json"]
    assert render_bench.render_page(page, ROOT) == page
    assert not re.search(r"\bissue\s*\d+", page, re.I)
    assert not re.search(r"\b[0-9a-f]{7,40}\b", page)


def test_bench_ab_passes_on_the_options_the_other_commit_defines(tmp_path):
    """experiments/bench_ab.py drops the options a commit's bench does not define, as that bench's
    own ``--help`` lists them: a ``--no-X`` only where its ``--X`` flag has one."""
    from helpers import ROOT

    from experiments.bench_ab import _known

    extra = ["--no-compile", "--horizon", "2", "--peers", "none", "--no-compile-cache", "--bogus", "3"]
    assert _known(ROOT, extra) == extra[:-2]
    old = tmp_path / "mann_torch" / "runner"
    old.mkdir(parents=True)
    (tmp_path / "mann_torch" / "__init__.py").write_text("")
    (old / "__init__.py").write_text("")
    (old / "bench.py").write_text(
        "import argparse\n"
        "p = argparse.ArgumentParser()\n"
        'p.add_argument("--horizon")\n'
        'p.add_argument("--compile", action="store_true")\n'
        "p.parse_args()\n"
    )
    assert _known(tmp_path, extra + ["--compile"]) == ["--horizon", "2", "--compile"]

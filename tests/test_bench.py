"""Smoke test of ``mann-torch bench --quick``: it runs and reports the documented fields (no timings)."""

import json
import math
import time

import pytest
import torch

from mann_torch.runner import bench


def test_quick_json_has_the_documented_fields(capsys):
    status = bench.main(["--quick", "--json", "--horizon", "0.5", "--batches", "1,4,32"])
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
    assert out["machine"]["malloc_retains_freed_memory"] is False  # not asked for
    assert out["scaling"]["points"] and math.isfinite(out["scaling"]["exponent"])
    assert out["compile"] == {"enabled": False}
    assert (
        "batch_compiled" not in out and out["settings"]["batch_compile"] is False
    )  # --quick: nothing compiled
    table = bench.format_table(out)
    assert "(a) one 0.5 s scenario-1 MANN run" in table and "(c) cost per evaluation" in table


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


def test_bad_arguments_exit_nonzero(capsys):
    with pytest.raises(SystemExit) as info:
        bench.main(["--quick", "--no-such-option"])
    assert info.value.code == 2
    assert bench.main(["--quick", "--device", "no-such-device"]) == 2
    assert "no-such-device" in capsys.readouterr().err


def test_batch_compile_flag_and_the_compiled_rows(monkeypatch, capsys):
    """``--batch-compile`` adds ``batch_compiled`` (B >= 32 only) beside the eager rows; here with
    torch.compile replaced by the function itself, so only the bench's plumbing is exercised."""
    from mann_torch.solve import dopri5

    p = bench._parser()
    assert p.parse_args([]).batch_compile is None  # follows --compile
    assert p.parse_args(["--batch-compile"]).batch_compile is True
    assert p.parse_args(["--no-batch-compile"]).batch_compile is False
    monkeypatch.setattr(
        dopri5, "compiled", lambda fn, dynamic=None: fn
    )  # the public hook every compile goes through
    assert bench.main(["--quick", "--json", "--batch-compile", "--horizon", "0.3", "--batches", "1,32"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [row["B"] for row in out["batch"]] == [1, 32]
    (row,) = out["batch_compiled"]
    assert row["B"] == 32 and row["path"] == "stacked, compiled, batch-last"
    assert row["first_call_s"] > 0 and row["compile_or_load_s"] >= 0
    assert out["compile"]["batch_compile_or_load_s"] == {"32": row["compile_or_load_s"]}
    assert out["settings"]["batch_compile"] is True
    table = bench.format_table(out)
    assert "eager, then compiled" in table and "stacked, compiled, batch-last" in table


def test_targets_read_the_eager_and_the_compiled_batches():
    def row(B, per_run, us):
        return {
            "B": B,
            "per_run_s": per_run,
            "integrate_s": per_run * B * 0.8,
            "us_per_plant_eval": us,
            "us_per_plant_eval_integrate": us * 0.8,
        }

    solo = {
        "ratio": 0.7,
        "torch_path": "fast_compiled",
        "ratio_no_compile": 2.0,
        "scipy_s": 0.3,
        "scipy_solve_s": 0.28,
        "variants": {"fast": {"integrate_ratio_to_scipy": 2.1}},
    }
    r = {
        "solo": solo,
        "scaling": {"exponent": 0.5},
        "batch": [row(1024, 0.011, 2.2), row(4096, 0.01, 2.1)],
        "batch_compiled": [row(1024, 0.009, 1.8), row(4096, 0.009, 1.9)],
    }
    t = bench._targets(r)
    assert (
        t["B1024_per_run<=scipy/30"] is False and t["B1024_compiled_per_run<=scipy/30"] is True
    )  # 0.3 / 30 = 0.01
    assert t["B4096_us_per_plant_eval<=2"] is False and t["B4096_compiled_us_per_plant_eval<=2"] is True
    assert t["solo_ratio<=1.0"] is True and t["scaling_exponent<=1"] is True

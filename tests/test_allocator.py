"""mann_torch.runner.allocator changes the whole process, so it is exercised in a child process."""

import platform
import subprocess
import sys


def test_allocator_tuning_runs_in_a_fresh_process():
    code = (
        "from mann_torch.runner.allocator import retain_freed_memory as r; import torch; ok = r(); "
        "x = torch.ones(8_000_000); del x; print(ok, float(torch.ones(3).sum()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    accepted = "True" if platform.libc_ver()[0] == "glibc" else "False"  # mallopt exists on glibc only
    assert out.stdout.split() == [accepted, "3.0"]


def test_the_batch_commands_keep_freed_memory_and_a_single_run_does_not(tmp_path, monkeypatch):
    """The tuning is the default of the commands that run big batches (sweep, study and their
    resumes), made before they solve; a single run and the library leave glibc as it is."""
    import yaml
    from helpers import ROOT
    from runner_helpers import FAST

    from mann_torch.runner import allocator
    from mann_torch.runner.cli import main

    calls = []
    monkeypatch.setattr(allocator, "retain_freed_memory", lambda: calls.append(1) or True)
    p = tmp_path / "sweep.yaml"
    p.write_text(
        yaml.safe_dump(
            {
                "base": str(ROOT / "configs" / "scenario1.yaml"),
                "set": {
                    "horizon": 0.2,
                    "controllers": {"nn": {"memory": "off"}},
                    "changes": [],
                    "paper": None,
                },
                "grid": {"constants.K": [10.0]},
            }
        )
    )
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--no-progress"]) == 0 and calls == [1]
    assert main(["sweep", "--resume", str(tmp_path / "none"), "--no-progress"]) == 2 and calls == [1, 1]
    assert main(["study", str(tmp_path / "none.yaml"), "--no-progress"]) == 2 and calls == [1, 1, 1]
    assert main(["run", str(ROOT / "configs" / "scenario1.yaml"), "--out", str(tmp_path), *FAST]) == 0
    assert calls == [1, 1, 1]

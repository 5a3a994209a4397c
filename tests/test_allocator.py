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

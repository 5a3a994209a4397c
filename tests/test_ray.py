"""Sweeps on a local Ray cluster (127.0.0.1, 2 CPUs): the in-process outputs; a killed worker costs nothing.

The cluster is started once for the module with ``ray start --head`` in its own temporary folder,
and stopped by the process ids that folder names (never ``ray stop``, which stops every cluster of
the machine).
"""

import contextlib
import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from helpers import ROOT
from runner_helpers import SCEN1, assert_same_points

from mann_torch.runner.sweep import load_sweep, run_sweep

pytest.importorskip("ray")
pytestmark = pytest.mark.ray

#: The proctitle of a Ray worker while it runs a group.
TASK_TITLE = b"ray::solve_sweep_group"


def _processes() -> dict[int, tuple[int, bytes]]:
    """``{pid: (parent pid, command line)}`` of this machine's processes (from /proc)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(d.name)] = (ppid, cmd)
    return out


def _cluster_pids(temp_dir: str) -> set[int]:
    """The processes of the cluster whose temporary folder is ``temp_dir``, and their descendants."""
    procs = _processes()
    mine = {pid for pid, (_, cmd) in procs.items() if temp_dir.encode() in cmd}
    grew = True
    while grew:
        more = {pid for pid, (ppid, _) in procs.items() if ppid in mine} - mine
        mine |= more
        grew = bool(more)
    return mine


def _signal(pids, sig) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _started_cluster():
    """A 2-CPU Ray head on 127.0.0.1 with its own temporary folder and token: yields its address
    and the folder (whose process ids stop it, never ``ray stop``)."""
    if not Path("/proc").is_dir():
        pytest.skip("finding the cluster's processes needs /proc")
    temp_dir = tempfile.mkdtemp(prefix="mtray-", dir="/tmp")  # short: Ray's socket paths have a limit
    port = _free_port()
    ray_cli = Path(sys.executable).with_name("ray")
    # Ray >= 2.61 starts local clusters with token authentication: the head and every driver (they
    # inherit os.environ) read this cluster's own token; older Rays ignore the variable
    token = Path(temp_dir) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    saved = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    cmd = [
        str(ray_cli),
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        f"--port={port}",
        "--num-cpus=2",
        "--include-dashboard=false",
        f"--temp-dir={temp_dir}",
        "--disable-usage-stats",
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    try:
        assert res.returncode == 0, res.stdout + res.stderr
        yield f"127.0.0.1:{port}", temp_dir
    finally:
        _stop(temp_dir, signal.SIGTERM)
        shutil.rmtree(temp_dir, ignore_errors=True)
        if saved is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = saved


def _stop(temp_dir: str, sig) -> None:
    """Stop the cluster of ``temp_dir`` by its process ids: ``sig``, then SIGKILL after 5 s."""
    pids = _cluster_pids(temp_dir)
    _signal(pids, sig)
    end = time.monotonic() + 5
    while time.monotonic() < end and _cluster_pids(temp_dir) & pids:
        time.sleep(0.2)
    _signal(_cluster_pids(temp_dir) & pids, signal.SIGKILL)


@pytest.fixture(scope="module")
def cluster():
    """The address of a 2-CPU Ray head on 127.0.0.1 (stopped, by its own pids, after the module)."""
    with _started_cluster() as (address, _):
        yield address


def _sweep(folder: Path, *, horizon: float, seeds: int) -> Path:
    """NN and MANN over ``seeds`` weight seeds, in groups of 2 solves."""
    p = folder / f"ray_{horizon:g}.yaml"
    data = {
        "name": "on_ray",
        "base": str(SCEN1),
        "max_batch": 2,
        "set": {
            "horizon": horizon,
            "changes": [{"t": horizon / 2, "kind": "scale", "value": 5.0}],
            "controllers": {"nn": {"memory": "off"}, "mann": {"memory": "dynamic"}},
            "solver": {"solver": "fast", "rtol": 1e-6, "atol": 1e-8},
            "output": {"tensorboard": False, "figures": False},
        },
        "grid": {"initial_weights.seed": list(range(seeds))},
    }
    p.write_text(yaml.safe_dump(data))
    return p


def _in_process(cfg: Path, out: Path) -> Path:
    sw, points = load_sweep(cfg)
    run_dir = run_sweep(sw, points, out_dir=out, base_dir=cfg.parent, progress=False).run_dir
    return run_dir


def _on_ray(cfg: Path, out: Path, address: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = ["sweep", cfg, "--out", out, "--no-progress", "--backend", "ray", "--address", address]
    return subprocess.Popen(
        [sys.executable, "-m", "mann_torch.runner.cli", *map(str, args)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _cli(*args, env: dict | None = None) -> subprocess.CompletedProcess:
    """``mann-torch ARGS`` run to its end (within 300 s) from the repository, output captured."""
    env = dict(os.environ if env is None else env, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    return subprocess.run(
        [sys.executable, "-m", "mann_torch.runner.cli", *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _run_dir(out: Path) -> Path:
    [run_dir] = out.iterdir()
    return run_dir


def test_a_sweep_on_ray_writes_the_in_process_outputs(cluster, tmp_path):
    cfg = _sweep(tmp_path, horizon=1.0, seeds=2)
    local = _in_process(cfg, tmp_path / "local")
    proc = _on_ray(cfg, tmp_path / "ray", cluster)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    remote = _run_dir(tmp_path / "ray")
    assert json.loads((remote / "status.json").read_text())["status"] == "complete"
    assert_same_points(local, remote)
    assert (remote / "points.md").read_text() == (local / "points.md").read_text()
    meta_l = json.loads((local / "metrics.json").read_text())
    meta_r = json.loads((remote / "metrics.json").read_text())
    assert [(g["group"], g["size"], g["solved"], g["mode"]) for g in meta_r["groups"]] == [
        (g["group"], g["size"], g["solved"], g["mode"]) for g in meta_l["groups"]
    ]
    assert len(list((remote / "groups").glob("*.json"))) == len(meta_l["groups"]) == 2


def test_a_worker_killed_in_a_task_loses_no_point_and_counts_none_twice(cluster, tmp_path):
    """SIGKILL to the first worker seen running a group (after it has run for a while): Ray reruns
    that task, and the sweep's rows are the in-process run's, each once."""
    cfg = _sweep(tmp_path, horizon=6.0, seeds=4)
    local = _in_process(cfg, tmp_path / "local")
    proc = _on_ray(cfg, tmp_path / "ray", cluster)
    killed, seen = None, {}
    end = time.monotonic() + 240
    while killed is None and time.monotonic() < end and proc.poll() is None:
        now = time.monotonic()
        # the workers whose task has begun: its attempt marker (group-host-pid-ns) is written, so the
        # kill cannot land in the task's start-up, before the marker the driver counts retries by
        begun = {m.name.rsplit("-", 2)[1] for m in (tmp_path / "ray").glob("**/.attempts/*")}
        for pid, (_, cmd) in _processes().items():
            if cmd.startswith(TASK_TITLE) and str(pid) in begun:
                seen.setdefault(pid, now)
                if now - seen[pid] > 0.3:  # in the middle of its task, not at its start
                    os.kill(pid, signal.SIGKILL)
                    killed = pid
                    break
        time.sleep(0.05)
    _, err = proc.communicate(timeout=300)
    assert killed is not None, "no worker was seen running a group"
    assert proc.returncode == 0, err
    remote = _run_dir(tmp_path / "ray")
    assert json.loads((remote / "status.json").read_text())["status"] == "complete"
    assert_same_points(local, remote)
    meta = json.loads((remote / "metrics.json").read_text())
    assert sorted(g["group"] for g in meta["groups"]) == [1, 2, 3, 4]
    assert len(meta["points"]) == 8
    # the retry is recorded: the killed group ran twice, the others once
    assert sorted(g["attempts"] for g in meta["groups"]) == [1, 1, 1, 2], meta["groups"]


def test_a_diverging_point_on_ray_is_a_failed_row_as_in_process(cluster, tmp_path):
    """A plant factory of the working directory (pickled by value), whose middle point diverges: the
    batched solve fails in the worker, which builds the points again and solves them one by one; the
    rows and their reasons are the in-process sweep's (the point's own failure is not retried)."""
    p = tmp_path / "diverge.yaml"
    data = {
        "name": "diverge",
        "set": {
            "plant": {"factory": "experiments.example_plants:cubic_first_order"},
            "controllers": {"nn": {"memory": "off", "K": 1.0}},
            "initial_state": [0.5],
            "horizon": 1.0,
            "changes": [{"t": 0.3, "kind": "scale", "value": 1.0}],
            "solver": {"rtol": 1e-6, "atol": 1e-8, "max_abs_state": 1e6},
            "output": {"tensorboard": False, "figures": False},
        },
        "grid": {"changes.0.value": [2.0, 1e6, 3.0]},
    }
    p.write_text(yaml.safe_dump(data))
    local = _in_process(p, tmp_path / "local")
    proc = _on_ray(p, tmp_path / "ray", cluster)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err  # a point failed
    remote = _run_dir(tmp_path / "ray")
    assert json.loads((remote / "status.json").read_text())["status"] == "failed"
    assert_same_points(local, remote)
    rows_l = json.loads((local / "metrics.json").read_text())["points"]
    rows_r = json.loads((remote / "metrics.json").read_text())["points"]
    assert [r["status"] for r in rows_r] == ["ok", "failed", "ok"]
    assert [r.get("message") for r in rows_r] == [r.get("message") for r in rows_l]
    meta = json.loads((remote / "metrics.json").read_text())
    assert meta["groups"][0]["mode"].startswith("one by one")


def test_sigterm_during_a_ray_sweep_is_an_interrupt_that_resumes(cluster, tmp_path):
    """The batch scheduler's signal: exit 143 with one line naming the resume command, status
    interrupted (not Ray's stack dump); --resume on Ray then gives the in-process outputs."""
    cfg = _sweep(tmp_path, horizon=2.0, seeds=8)
    whole = _in_process(cfg, tmp_path / "whole")
    out = tmp_path / "ray"
    proc = _on_ray(cfg, out, cluster)
    try:
        end = time.monotonic() + 240
        while time.monotonic() < end and not list(out.glob("*/groups/*.json")):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    run_dir = _run_dir(out)
    ours = [ln for ln in err.splitlines() if ln.startswith("mann-torch")]
    assert proc.returncode == 143, err
    assert len(ours) == 1 and f"finish it with mann-torch sweep --resume {run_dir}" in ours[0], err
    assert json.loads((run_dir / "status.json").read_text())["status"] == "interrupted"
    res = _cli("sweep", "--resume", run_dir, "--no-progress", "--backend", "ray", "--address", cluster)
    assert res.returncode == 0, res.stderr
    assert_same_points(whole, run_dir)


def test_a_study_on_ray_writes_the_in_process_study(cluster, tmp_path):
    from test_study import _study

    from mann_torch.runner.ray_backend import RayBackend
    from mann_torch.runner.study import load_study, run_study

    cfg = _study(tmp_path)
    spec, sw, points = load_study(cfg)
    local = run_study(spec, sw, points, out_dir=tmp_path / "local", base_dir=cfg.parent, progress=False)
    backend = RayBackend(address=cluster)
    on_ray = run_study(spec, sw, points, out_dir=tmp_path / "ray", base_dir=cfg.parent, backend=backend)
    assert on_ray.ok and local.ok
    assert_same_points(local.run_dir, on_ray.run_dir)
    from runner_helpers import SWEEP_RTOL

    from mann_torch.runner.study import read_study_csv

    a, b = read_study_csv(local.run_dir / "study.csv"), read_study_csv(on_ray.run_dir / "study.csv")
    assert len(a) == len(b) and [r.keys() for r in a] == [r.keys() for r in b]
    for ra, rb in zip(a, b):  # equal to rounding: the tasks run 1 torch thread, this process may not
        for k, v in ra.items():
            assert v == (pytest.approx(rb[k], rel=SWEEP_RTOL) if isinstance(v, float) else rb[k]), k


def test_a_lost_head_node_is_an_interrupt_that_resumes(tmp_path):
    """The head node killed outright mid-sweep (its own cluster): exit 75 within LOST_S and a few
    polls, one line naming the lost cluster and the resume command, status interrupted with the
    finished groups kept; --resume in this process then gives the in-process outputs."""
    from mann_torch.runner.ray_backend import LOST_S

    cfg = _sweep(tmp_path, horizon=2.0, seeds=8)
    whole = _in_process(cfg, tmp_path / "whole")
    out = tmp_path / "ray"
    with _started_cluster() as (address, temp_dir):
        proc = _on_ray(cfg, out, address)
        try:
            end = time.monotonic() + 240
            while time.monotonic() < end and not list(out.glob("*/groups/*.json")):
                assert proc.poll() is None, proc.communicate()
                time.sleep(0.05)
            _stop(temp_dir, signal.SIGKILL)
            t0 = time.monotonic()
            _, err = proc.communicate(timeout=LOST_S + 45)
            waited = time.monotonic() - t0
        finally:
            proc.kill()
    run_dir = _run_dir(out)
    ours = [ln for ln in err.splitlines() if ln.startswith("mann-torch")]
    assert proc.returncode == 75, err
    port = address.rsplit(":", 1)[1]  # the control store's host is the node's address Ray chose
    assert len(ours) == 1 and re.search(rf"the Ray cluster at \S+:{port} stopped answering", ours[0]), err
    assert f"finish it with mann-torch sweep --resume {run_dir}" in ours[0], err
    assert waited < LOST_S + 30, waited
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and "stopped answering" in status["message"]
    assert list((run_dir / "groups").glob("*.json"))
    res = _cli("sweep", "--resume", run_dir, "--no-progress")
    assert res.returncode == 0, res.stderr
    assert_same_points(whole, run_dir)


def test_a_sweep_on_a_ray_instance_it_starts_itself_completes(tmp_path):
    """``--backend ray`` without ``--address`` starts a Ray instance for the sweep: its processes
    live through the sweep (they are started from the command's own thread, not a connect thread
    whose end would take them down) and the outputs are the in-process ones."""
    cfg = _sweep(tmp_path, horizon=0.5, seeds=2)
    local = _in_process(cfg, tmp_path / "local")
    env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_TOKEN_PATH"}  # its own instance
    res = _cli("sweep", cfg, "--out", tmp_path / "ray", "--no-progress", "--backend", "ray", env=env)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    remote = _run_dir(tmp_path / "ray")
    assert json.loads((remote / "status.json").read_text())["status"] == "complete"
    assert_same_points(local, remote)

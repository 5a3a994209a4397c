"""Resumable sweeps: groups written as they finish, --resume solves only the rest; the sweep's CLI options."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from helpers import ROOT
from runner_helpers import SCEN1, assert_same_points, error_lines, run_cli

from mann_torch.errors import ConfigError
from mann_torch.runner.sweep import LocalBackend, load_sweep, resume_sweep, run_sweep


def _sweep(folder: Path, *, groups: int = 6, horizon: float = 1.0) -> Path:
    """A sweep of ``groups`` single-solve groups (one MANN loop per seed, max_batch 1)."""
    p = folder / "resumable.yaml"
    data = {
        "name": "resumable",
        "base": str(SCEN1),
        "max_batch": 1,
        "set": {
            "horizon": horizon,
            "changes": [{"t": horizon / 2, "kind": "scale", "value": 5.0}],
            "controllers": {"mann": {"memory": "dynamic"}},
            "solver": {"solver": "fast", "rtol": 1e-6, "atol": 1e-8},
            "output": {"tensorboard": False, "figures": False},
        },
        "grid": {"initial_weights.seed": list(range(groups))},
    }
    p.write_text(yaml.safe_dump(data))
    return p


def _popen_sweep(args, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-m", "mann_torch.runner.cli", "sweep", *map(str, args)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _wait_for_groups(out: Path, count: int, proc: subprocess.Popen, timeout: float = 120) -> Path:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        dirs = list(out.glob("*/groups"))
        if dirs and len(list(dirs[0].glob("*.json"))) >= count:
            return dirs[0].parent
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError(f"no {count} groups written in {timeout} s")


def test_sigint_then_resume_gives_the_uninterrupted_outputs(tmp_path):
    cfg = _sweep(tmp_path)
    sw, points = load_sweep(cfg)
    whole = run_sweep(sw, points, out_dir=tmp_path / "whole", base_dir=tmp_path, progress=False).run_dir

    proc = _popen_sweep([cfg, "--out", tmp_path / "cut", "--no-progress"])
    run_dir = _wait_for_groups(tmp_path / "cut", 2, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "interrupted" and status["done"] < 6, status
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "interrupted"
    assert not (run_dir / "summary.png").exists()
    before = {p.name: (p.stat().st_mtime_ns, p.read_text()) for p in (run_dir / "groups").glob("*.json")}
    assert 2 <= len(before) < 6

    res = run_cli(["sweep", "--resume", run_dir, "--no-progress"], timeout=300)
    assert res.returncode == 0, res.stderr
    assert json.loads((run_dir / "status.json").read_text())["status"] == "complete"
    after = {p.name: (p.stat().st_mtime_ns, p.read_text()) for p in (run_dir / "groups").glob("*.json")}
    assert len(after) == 6
    assert all(after[name] == before[name] for name in before), "a finished group was solved again"
    assert_same_points(whole, run_dir)
    assert (run_dir / "points.md").read_text() == (whole / "points.md").read_text()
    meta_w = json.loads((whole / "metrics.json").read_text())
    meta_r = json.loads((run_dir / "metrics.json").read_text())
    assert [g["group"] for g in meta_r["groups"]] == [g["group"] for g in meta_w["groups"]]
    for a, b in zip(meta_w["points"], meta_r["points"]):
        assert a["changes"] == b["changes"] and a["final_abs_error"] == b["final_abs_error"]


def test_resume_of_a_finished_sweep_solves_nothing_and_rewrites_the_same(tmp_path):
    sw, points = load_sweep(_sweep(tmp_path, groups=2, horizon=0.3))
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    csv_text = (run_dir / "points.csv").read_text()
    (run_dir / "groups" / "000002.json").unlink()  # as if the sweep had stopped before the last group
    res2 = resume_sweep(run_dir, progress=False)
    again, rows2, timing = res2.run_dir, res2.rows, res2.timing
    assert again == run_dir and (run_dir / "points.csv").read_text() == csv_text
    assert [r["status"] for r in rows2] == ["ok", "ok"] and len(timing) == 2


def test_resume_refuses_what_it_cannot_finish(tmp_path, capsys):
    with pytest.raises(ConfigError, match="--resume: expected a sweep's run directory"):
        resume_sweep(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match=r"resume\.json"):
        resume_sweep(tmp_path)
    sw, points = load_sweep(_sweep(tmp_path, groups=2, horizon=0.3))
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    record = json.loads((run_dir / "resume.json").read_text())
    record["plan"] = record["plan"][:1]
    (run_dir / "resume.json").write_text(json.dumps(record))
    with pytest.raises(ConfigError, match="not those recorded") as info:
        resume_sweep(run_dir, progress=False)
    assert info.value.key == "--resume"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["sweep"], "config: expected a sweep config, or --resume RUN_DIR"),
        (["sweep", "c.yaml", "--resume", "d"], "--resume: finishes the sweep recorded in RUN_DIR"),
        (["sweep", "--resume", "d", "--set", "horizon=1"], "expected no --set, got --set too"),
        (["sweep", "c.yaml", "--address", "127.0.0.1:1"], "--address: needs --backend ray"),
        (["sweep", "c.yaml", "--max-retries", "5"], "--max-retries: needs --backend ray"),
        (["sweep", "c.yaml", "--backend", "dask"], "mann-torch: error: --backend: invalid choice"),
        (
            ["sweep", "c.yaml", "--cpus-per-task", "0"],
            "mann-torch: error: --cpus-per-task: expected a number > 0",
        ),
        (
            ["sweep", "c.yaml", "--max-retries", "x"],
            "mann-torch: error: --max-retries: expected an integer, got 'x'",
        ),
        (["sweep", "--resume", "/nonexistent/run"], "--resume: expected a sweep's run directory"),
    ],
)
def test_bad_sweep_arguments_exit_2_naming_the_argument(args, message, capsys):
    from mann_torch.runner.cli import main

    try:
        code = main(args)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err


def test_backend_ray_without_ray_exits_2_with_the_install_command(tmp_path):
    """A ``ray`` that cannot be imported (a package in front of the path that raises ImportError)."""
    fake = tmp_path / "noray" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError(\"No module named 'ray'\")\n")
    cfg = _sweep(tmp_path, groups=1, horizon=0.3)
    env = dict(os.environ, PYTHONPATH=f"{fake.parent}{os.pathsep}{ROOT}")
    res = subprocess.run(
        [sys.executable, "-m", "mann_torch.runner.cli", "sweep", str(cfg), "--backend", "ray"]
        + ["--out", str(tmp_path / "out")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("mann-torch: error: --backend: ray is not installed")
    assert "pip install -e '.[ray]'" in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("damage", "what"),
    [
        (lambda r: r.pop("source"), "source"),
        (lambda r: r.pop("plan"), "plan"),
        (lambda r: r.update(allow_import=None), "allow_import"),
        (lambda r: r.update(base_dir=3), "base_dir"),
    ],
)
def test_resume_of_a_damaged_resume_json_names_resume(tmp_path, damage, what):
    """A resume.json of format 1 missing a key raised KeyError (exit 1, 'unexpected ... a bug?')."""
    sw, points = load_sweep(_sweep(tmp_path, groups=1, horizon=0.3))
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    record = json.loads((run_dir / "resume.json").read_text())
    damage(record)
    (run_dir / "resume.json").write_text(json.dumps(record))
    with pytest.raises(ConfigError, match=f"without a valid '{what}'") as info:
        resume_sweep(run_dir, progress=False)
    assert info.value.key == "--resume"


@pytest.mark.parametrize("text", ["[1, 2]", '{"members": null, "metrics": 5}', "null", '"x"'])
def test_resume_solves_again_a_group_file_of_another_shape(tmp_path, text):
    """A groups/<k>.json holding valid JSON of another shape (a list, metrics not a list) raised
    AttributeError/TypeError; it is damaged like an unreadable one, so its group is solved again."""
    sw, points = load_sweep(_sweep(tmp_path, groups=2, horizon=0.3))
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    csv_text = (run_dir / "points.csv").read_text()
    (run_dir / "groups" / "000001.json").write_text(text)
    rows = resume_sweep(run_dir, progress=False).rows
    assert [r["status"] for r in rows] == ["ok", "ok"] and (run_dir / "points.csv").read_text() == csv_text
    assert json.loads((run_dir / "groups" / "000001.json").read_text())["members"]


def test_cpus_per_task_inf_is_refused(capsys):
    from mann_torch.runner.cli import main

    with pytest.raises(SystemExit) as info:
        main(["sweep", "c.yaml", "--backend", "ray", "--cpus-per-task", "inf"])
    assert info.value.code == 2
    assert "mann-torch: error: --cpus-per-task: expected a number > 0, got 'inf'" in capsys.readouterr().err


def test_failure_lines_one_per_failed_result_then_a_count():
    """The lines ``sweep`` prints per failed result, shared with ``study`` (which printed none)."""
    from types import SimpleNamespace

    from mann_torch.runner.sweep import failure_lines

    sw = SimpleNamespace(grid={"constants.K": [1, 2]}, zip={})
    rows = [
        {
            "point": i,
            "controller": "mann",
            "constants.K": i,
            "status": "ok" if i == 0 else "failed",
            "message": f"boom {i}",
        }
        for i in range(4)
    ]
    lines = failure_lines(sw, rows, limit=2)
    assert lines == [
        "mann-torch: point 1 (constants.K=1) controller 'mann' failed: boom 1",
        "mann-torch: point 2 (constants.K=2) controller 'mann' failed: boom 2",
        "mann-torch: ... and 1 more failures (see points.csv)",
    ]
    assert failure_lines(sw, rows[:1]) == []


# -- the Ray connection: checked before anything is resolved or written, one row per case ---------
ADDRESS_ATTACK = [
    # (--address, what the one line says); "auto" is left out: it would find any cluster of this machine
    ("127.0.0.1:1", "nothing listens at 127.0.0.1:1"),
    ("ray://127.0.0.1:1", "nothing listens at 127.0.0.1:1"),
    ("not a host", "expected HOST:PORT"),
    ("", "expected HOST:PORT"),
    (":6379", "expected HOST:PORT"),
    ("127.0.0.1", "expected HOST:PORT"),
    ("http://127.0.0.1:1", "expected HOST:PORT"),
    ("127.0.0.1:99999", "expected a port in 1..65535"),
    ("nohost.invalid:6379", "could not resolve the host 'nohost.invalid'"),
]


@pytest.mark.parametrize("address, says", ADDRESS_ATTACK, ids=[a or "empty" for a, _ in ADDRESS_ATTACK])
def test_a_bad_ray_address_exits_2_with_one_line_and_writes_nothing(address, says, tmp_path, capsys):
    pytest.importorskip("ray")
    from mann_torch.runner.cli import main

    cfg = _sweep(tmp_path, groups=1, horizon=0.3)
    rc = main(["sweep", str(cfg), "--out", str(tmp_path / "out"), "--backend", "ray", "--address", address])
    err = error_lines(capsys.readouterr().err)
    assert rc == 2 and len(err) == 1 and err[0].startswith("mann-torch: error: --address: "), err
    assert says in err[0] and "token" not in err[0], err
    assert not (tmp_path / "out").exists()


def test_a_bad_address_on_resume_leaves_the_interrupted_sweep_resumable(tmp_path, capsys):
    pytest.importorskip("ray")
    from mann_torch.runner.cli import main

    cfg = _sweep(tmp_path, groups=2, horizon=0.3)
    sw, points = load_sweep(cfg)
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=cfg.parent, progress=False).run_dir
    status = json.loads((run_dir / "status.json").read_text())
    status.update(status="interrupted", done=1)  # as an interrupt after the first group leaves it
    (run_dir / "status.json").write_text(json.dumps(status))
    (run_dir / "groups" / "000002.json").unlink()
    before = (run_dir / "status.json").read_bytes()
    argv = ["sweep", "--resume", str(run_dir), "--backend", "ray", "--address", "127.0.0.1:1"]
    assert main(argv) == 2
    assert "--address: nothing listens" in capsys.readouterr().err
    assert (run_dir / "status.json").read_bytes() == before
    assert main(["sweep", "--resume", str(run_dir), "--no-progress"]) == 0  # and it still resumes
    assert json.loads((run_dir / "status.json").read_text())["status"] == "complete"


def _not_ray(tmp_path):
    """A port that accepts connections and never answers (no Ray cluster's)."""
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    return s


@pytest.mark.ray
def test_sigterm_while_ray_connects_is_an_interrupt_and_writes_nothing(tmp_path):
    """With token authentication off, Ray waits for a control store that never answers; SIGTERM
    then ends the command as an interrupt (143, one line), with no run directory."""
    pytest.importorskip("ray")
    cfg = _sweep(tmp_path, groups=1, horizon=0.3)
    with _not_ray(tmp_path) as sock:
        port = sock.getsockname()[1]
        env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_AUTH_MODE="disabled")
        args = ["sweep", cfg, "--out", tmp_path / "out", "--backend", "ray", "--address", f"127.0.0.1:{port}"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "mann_torch.runner.cli", *map(str, args)],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            time.sleep(6)  # Ray is connecting by now (its complaints are held: no line to wait for);
            assert proc.poll() is None  # sooner, the signal is the same interrupt before connecting
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
    assert proc.returncode == 143 and error_lines(err) == [
        "mann-torch: interrupted (SIGTERM); nothing was written"
    ], err
    assert not (tmp_path / "out").exists()


@pytest.mark.ray
@pytest.mark.slow  # Ray's own connection attempt runs its course (about 35 s) before ours ends it
def test_an_address_that_answers_but_is_no_ray_cluster_exits_2(tmp_path):
    pytest.importorskip("ray")
    cfg = _sweep(tmp_path, groups=1, horizon=0.3)
    with _not_ray(tmp_path) as sock:
        port = sock.getsockname()[1]
        args = ["--out", tmp_path / "out", "--backend", "ray", "--address", f"127.0.0.1:{port}"]
        res = run_cli(["sweep", cfg, *args], timeout=120, env={"RAY_AUTH_MODE": "disabled"})
    lines = error_lines(res.stderr)  # one line: Ray's own "Failed to connect to GCS" lines are held
    assert res.returncode == 2 and len(lines) == 1 and "did not connect to it within" in lines[0], res.stderr
    assert "it is no Ray cluster: to a gRPC greeting" in lines[0] and "sent nothing back" in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.ray
def test_a_listener_that_is_no_ray_cluster_is_not_called_an_authentication_problem(tmp_path):
    """With token authentication on (Ray's default) and no token here, Ray reports an
    authentication error for any peer; the line says what was tried and what answered instead."""
    pytest.importorskip("ray")
    cfg = _sweep(tmp_path, groups=1, horizon=0.3)
    home = tmp_path / "home"  # no ~/.ray/auth_token of this machine's
    with _not_ray(tmp_path) as sock:
        port = sock.getsockname()[1]
        args = ["--out", tmp_path / "out", "--backend", "ray", "--address", f"127.0.0.1:{port}"]
        res = run_cli(["sweep", cfg, *args], timeout=120, env={"HOME": str(home), "RAY_AUTH_MODE": "token"})
    lines = error_lines(res.stderr)
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert f"'127.0.0.1:{port}' answers, but it is no Ray cluster: Ray could not connect" in lines[0]
    assert "to a gRPC greeting (what Ray's control store speaks) it sent nothing back" in lines[0]
    assert "token" not in lines[0]
    assert not (tmp_path / "out").exists()


def _cut(run_dir: Path, keep: int) -> None:
    """Make ``run_dir`` an interrupted sweep with its first ``keep`` groups finished."""
    status = json.loads((run_dir / "status.json").read_text())
    status.update(status="interrupted", done=keep)
    (run_dir / "status.json").write_text(json.dumps(status))
    for p in sorted((run_dir / "groups").iterdir())[keep:]:
        p.unlink()


def test_resume_refuses_a_weights_file_changed_since_the_start(tmp_path):
    import numpy as np

    from mann_torch.runner.builders import build_controller
    from mann_torch.runner.config import load_config

    cfg = load_config(SCEN1)
    weights = {k: v.numpy() for k, v in build_controller(cfg, "mann", 2).weights_dict().items()}
    np.savez(tmp_path / "w.npz", **weights)
    p = _sweep(tmp_path, groups=2, horizon=0.3)
    data = yaml.safe_load(p.read_text())
    data["set"]["initial_weights"] = {"file": "w.npz"}
    data["grid"] = {"constants.K": [10.0, 20.0]}
    p.write_text(yaml.safe_dump(data))
    sw, points = load_sweep(p)
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    assert "initial_weights.file w.npz" in json.loads((run_dir / "resume.json").read_text())["inputs"]
    _cut(run_dir, 1)
    before = (run_dir / "status.json").read_bytes()
    np.savez(tmp_path / "w.npz", **{k: 0.5 * v for k, v in weights.items()})
    with pytest.raises(ConfigError, match=r"--resume: initial_weights.file w.npz differs from the one"):
        resume_sweep(run_dir, progress=False)
    assert (run_dir / "status.json").read_bytes() == before  # still the interrupted sweep it was
    np.savez(tmp_path / "w.npz", **weights)  # restored: it resumes
    assert not resume_sweep(run_dir, progress=False).failed


def test_a_finished_groups_rows_carry_their_values_and_an_edited_grid_is_refused(tmp_path):
    """A finished group's file records the swept values it was solved at; a resume.json whose grid
    gives its members other values now (edited by hand) is refused naming the key, the point and
    both values, and the directory is left as it was (its rows are never relabelled)."""
    p = _sweep(tmp_path, groups=2, horizon=0.3)
    sw, points = load_sweep(p)
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    group = json.loads((run_dir / "groups" / "000001.json").read_text())
    assert group["values"] == [{"initial_weights.seed": 0}]
    _cut(run_dir, 1)
    record = json.loads((run_dir / "resume.json").read_text())
    record["source"]["sweep"]["grid"]["initial_weights.seed"] = [5, 1]  # same plan, another seed first
    (run_dir / "resume.json").write_text(json.dumps(record))
    before = (run_dir / "status.json").read_bytes()
    with pytest.raises(
        ConfigError,
        match=r"--resume: initial_weights.seed of point 0 is 5 in .*resume.json but 0 in groups/000001.json "
        r"\(finished group 1, 'mann'\): one of them was edited since the group was solved",
    ) as info:
        resume_sweep(run_dir, progress=False)
    assert info.value.key == "--resume"
    assert (run_dir / "status.json").read_bytes() == before
    assert json.loads((run_dir / "groups" / "000001.json").read_text()) == group
    record["source"]["sweep"]["grid"]["initial_weights.seed"] = [0, 5]  # only the unfinished group's
    (run_dir / "resume.json").write_text(json.dumps(record))
    res = resume_sweep(run_dir, progress=False)
    assert [r["initial_weights.seed"] for r in res.rows] == [0, 5]


@pytest.mark.parametrize("store", ["json", "parquet"])
def test_the_store_holds_each_group_once_and_resume_reads_it(store, tmp_path):
    """Each finished group is one file of rows (its swept values and metrics), readable as one
    dataset; an interrupted sweep resumes from it to the uninterrupted outputs, in either format."""
    if store == "parquet":
        pytest.importorskip("pyarrow", reason="the parquet store is the [store] extra")
    p = _sweep(tmp_path, groups=3, horizon=0.3)
    data = yaml.safe_load(p.read_text())
    data["store"] = store
    p.write_text(yaml.safe_dump(data))
    sw, points = load_sweep(p)
    whole = run_sweep(sw, points, out_dir=tmp_path / "whole", base_dir=tmp_path, progress=False).run_dir
    cut = run_sweep(sw, points, out_dir=tmp_path / "cut", base_dir=tmp_path, progress=False).run_dir
    files = sorted((cut / "groups").iterdir())
    assert [f.name for f in files] == [f"00000{k}.{store}" for k in (1, 2, 3)]
    if store == "parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(cut / "groups").to_pydict()  # the groups as one dataset
        assert sorted(table["point"]) == [0, 1, 2] and set(table["status"]) == {"ok"}
        seeds = dict(zip(table["point"], table["initial_weights.seed"]))
        assert [json.loads(seeds[k]) for k in range(3)] == [0, 1, 2]
    _cut(cut, 1)
    assert not resume_sweep(cut, progress=False).failed
    assert_same_points(whole, cut)


def test_a_parquet_store_without_pyarrow_is_refused_before_anything_is_written(tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("pyarrow") is not None:
        pytest.skip("pyarrow is installed: the refusal cannot happen here")
    from mann_torch.runner.cli import main

    p = _sweep(tmp_path, groups=1, horizon=0.3)
    assert main(["sweep", str(p), "--out", str(tmp_path / "out"), "--set", "store=parquet"]) == 2
    assert "store: parquet needs pyarrow" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


class _Watching(LocalBackend):
    """The in-process backend, noting which of the sweep's summaries exist each time the driver has
    taken a group from it."""

    def __init__(self, out: Path):
        super().__init__(progress=False)
        self.out, self.seen = out, []

    def solve(self, todo, *args):
        for item in super().solve(todo, *args):
            yield item
            self.seen.append(sorted(p.name for p in self.out.glob("*/*") if p.name in SUMMARIES))


SUMMARIES = ("points.csv", "points.md", "metrics.json")


def test_no_summary_is_rewritten_per_group_they_are_derived_at_the_end(tmp_path):
    """The store's group files are the only writes per group (with status.json): points.csv,
    points.md and metrics.json are derived once from the groups when the sweep ends."""
    sw, points = load_sweep(_sweep(tmp_path, groups=3, horizon=0.3))
    backend = _Watching(tmp_path / "out")
    res = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False, backend=backend)
    assert backend.seen == [[], [], []]
    assert all((res.run_dir / name).is_file() for name in SUMMARIES)
    assert len(json.loads((res.run_dir / "metrics.json").read_text())["points"]) == 3


@pytest.mark.parametrize("age_s, refused", [(0, True), (3600, False)])
def test_resume_refuses_a_sweep_still_beating_on_another_host(age_s, refused, tmp_path):
    """A status 'running' whose heartbeat is fresh, written on another host (whose .lock this host
    may not see), is refused naming --resume and left as it was; a stale one resumes."""
    sw, points = load_sweep(_sweep(tmp_path, groups=2, horizon=0.3))
    run_dir = run_sweep(sw, points, out_dir=tmp_path / "out", base_dir=tmp_path, progress=False).run_dir
    _cut(run_dir, 1)
    status = json.loads((run_dir / "status.json").read_text())
    status.update(status="running", host="another-host.invalid", heartbeat=time.time() - age_s)
    (run_dir / "status.json").write_text(json.dumps(status))
    if refused:
        with pytest.raises(ConfigError, match=r"--resume: .* may still be running on another host") as info:
            resume_sweep(run_dir, progress=False)
        assert "another-host.invalid" in str(info.value) and info.value.key == "--resume"
        assert json.loads((run_dir / "status.json").read_text()) == status
    else:
        assert not resume_sweep(run_dir, progress=False).failed
        assert json.loads((run_dir / "status.json").read_text())["status"] == "complete"

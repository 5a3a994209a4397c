"""The ``mann-torch`` command: exit status 2 and one line naming the key for bad input, 1 for failures
during a run, 130/143 for SIGINT/SIGTERM; always one line per problem, never a traceback."""

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from helpers import ROOT
from runner_helpers import FAST, QUIET, SCEN1, error_lines, run_cli, write

from mann_torch.runner.cli import main
from mann_torch.runner.config import load_config

BAD = [
    (["--set", "constants.Q=1"], "constants.Q"),  # unknown key
    (["--set", "foo=1"], "foo"),  # unknown top-level key
    (["--set", "constants.N=-3"], "constants.N"),  # negative N
    (["--set", "constants.N=2.5"], "constants.N"),  # wrong type
    (["--set", "constants.K=abc"], "constants.K"),  # wrong type
    (["--set", "constants.K=0"], "constants.K"),  # K must be > 0
    (["--set", "constants.kappa=-1"], "constants.kappa"),  # negative kappa
    (["--set", "controllers={}"], "controllers"),  # empty controller list
    (["--set", "controllers.nn.memory=sometimes"], "controllers.nn.memory"),
    (["--set", "changes=[{t: 40, kind: scale, value: 2}]"], "changes.0.t"),  # change outside the horizon
    (["--set", "changes=[{t: 1, kind: multiply, value: 2}]"], "changes.0.kind"),
    (["--set", "changes={scenario: 4}"], "changes"),
    (["--set", "reference.kind=sawtooth"], "reference"),
    (["--set", "solver.method=rk45"], "solver.method"),
    (["--set", "solver.method=rk4"], "solver.step_size"),  # fixed step needs a step size
    (["--set", "solver.rtol=-1"], "solver.rtol"),
    (["--set", "horizon=0"], "horizon"),
    (["--set", "initial_state=[0, 0, 0]"], "initial_state"),
    (["--set", "initial_weights.scheme=gaussian"], "initial_weights.scheme"),
    (["--set", "initial_weights.file=/nonexistent/w.npz"], "initial_weights.file"),  # missing file
    (["--set", "plant.factory=nocolon"], "plant.factory"),
    (["--set", "plant={factory: 'no_such_module:f'}"], "plant.factory"),
    (["--set", "plant.factory=no_such_module:f"], "plant.factory"),  # both name (paper) and factory
    (["--set", "plant.params.c=1"], "plant.params.c"),
    (["--set", "plant.params.n=0"], "plant.params.n: expected an integer >= 1, got 0"),  # not initial_state
    (["--set", "constants.K"], "constants.K"),  # malformed override
    (["--set", "=3"], "--set"),  # malformed override
    (["--set", "paper.settling_times.mlp=[1.0]"], "paper.settling_times"),
    (["--set", "name=has space"], "name"),
    (["--set", "solver.dt_out=1e-300"], "solver.dt_out: horizon / dt_out = 0.3 / 1e-300 gives 3e+299 output"),
    (
        ["--set", "solver.dt_out=1e-320"],
        "solver.dt_out: horizon / dt_out = 0.3 / 9.99989e-321 gives more than",
    ),
    (["--set", "solver.method=rk4", "--set", "solver.step_size=1e-320"], "solver.step_size: rk4 with step"),
]


@pytest.mark.parametrize("args, key", BAD, ids=[b[1] + "-" + str(i) for i, b in enumerate(BAD)])
def test_bad_config_exits_2_naming_the_key(args, key, tmp_path, capsys):
    rc = main(["run", str(SCEN1), "--out", str(tmp_path)] + FAST + args)
    err = capsys.readouterr().err
    assert rc == 2
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert key in lines[0], lines[0]
    assert not re.search(r"\d[\d,]{24}", lines[0]), "a number too long to read"
    assert not list(tmp_path.iterdir()), "a failed config must not create a run directory"


@pytest.mark.parametrize(
    "given, why",
    [("nope.yaml", "(not found)"), (".", "(a directory)"), ("/dev/null", "(not a regular file)")],
)
def test_a_config_path_that_is_no_yaml_file(given, why, tmp_path, capsys):
    """The reason says what the path is: /dev/null exists (it is no regular file), not 'not found'."""
    path = given if given.startswith("/") else str(tmp_path / given)
    assert main(["run", path]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert lines == [f"mann-torch: error: config: expected an existing YAML file, got {path!r} {why}"], lines


def test_invalid_yaml(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text("constants: {K: [1, 2\n")
    assert main(["run", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not valid YAML" in err and len(err.strip().splitlines()) == 1


def test_weights_file_with_wrong_shape(tmp_path, capsys):
    w = tmp_path / "w.npz"
    np.savez(w, W_hat_1=np.zeros(7), V_hat_1=np.zeros((5, 6)), W_hat_2=np.zeros(7), V_hat_2=np.zeros((37, 6)))
    rc = main(
        ["run", str(SCEN1), "--out", str(tmp_path / "o")] + FAST + ["--set", f"initial_weights.file={w}"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "initial_weights.file" in err and "(5, 6)" in err


def test_print_config(capsys):
    assert main(["run", str(SCEN1), "--print-config", "--set", "constants.K=25"]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    assert out["constants"]["K"] == 25 and out["controllers"]["mann_cw0"]["c_w"] == 0


def test_run_writes_a_new_directory_every_time(tmp_path, capsys):
    for _ in range(2):
        assert main(["run", str(SCEN1), "--out", str(tmp_path)] + FAST) == 0
    dirs = sorted(tmp_path.iterdir())
    assert len(dirs) == 2 and dirs[0] != dirs[1]
    for d in dirs:
        m = json.loads((d / "metrics.json").read_text())
        assert set(m["controllers"]) == set(load_config(SCEN1).controllers)
        assert (d / "config.yaml").is_file() and (d / "table.md").is_file()
        assert not list(d.glob("*.tmp*"))
    # the resolved config reproduces the run's config
    cfg = load_config(dirs[0] / "config.yaml")
    assert cfg.horizon == 0.3


# -- bad input of every kind: exit 2, one line, nothing written ---------------------------------
def _files(folder):
    return sorted(p.name for p in folder.rglob("*")) if folder.exists() else []


BAD_FILES = [
    ("empty.yaml", b"", "is empty"),
    ("latin1.yaml", "name: caf\xe9\n".encode("latin-1"), "not UTF-8"),
    ("nul.yaml", b"name: a\x00b\n", "special characters"),  # YAML's message spans lines: folded
    ("deep.yaml", b"x: " + b"[" * 5000 + b"]" * 5000, "deeper than 64"),
    ("dup.yaml", b"constants: {K: 20}\nconstants: {K: 30}\n", "duplicate key"),
]


@pytest.mark.parametrize("name, content, match", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_config_files_exit_2_with_one_line(name, content, match, tmp_path, capsys):
    p = tmp_path / name
    p.write_bytes(content)
    assert main(["run", str(p), "--out", str(tmp_path / "out")]) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and match in lines[0], lines
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "out, why",
    [("afile", "which is a file"), ("afile/sub", "Not a directory"), ("/dev/null", "which is a file")],
)
def test_out_that_cannot_hold_a_run_directory(out, why, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    target = out if out.startswith("/") else str(tmp_path / out)
    assert main(["run", str(SCEN1), "--out", target] + FAST) == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith("mann-torch: error: --out:") and why in lines[0], lines


def test_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as info:
        main(["run", str(SCEN1), "--bogus"])
    assert info.value.code == 2
    lines = error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "unrecognized arguments: --bogus" in lines[0]


@pytest.mark.parametrize("size, ok", [("8G", True), ("512MB", True), ("2.5GiB", True), ("lots", False)])
def test_max_memory_option(size, ok, tmp_path, capsys):
    rc = main(["run", str(SCEN1), "--out", str(tmp_path), "--max-memory", size, "--print-config"] + FAST)
    if ok:
        assert rc == 0  # parsed; --print-config stops before solving
    else:
        # parsed only when the run starts: make it start
        assert main(["run", str(SCEN1), "--out", str(tmp_path), "--max-memory", size] + FAST) == 2
        assert "--max-memory: expected a size" in capsys.readouterr().err


def test_too_big_for_the_memory_limit_exits_2_naming_the_key(tmp_path, capsys):
    assert main(["run", str(SCEN1), "--out", str(tmp_path), "--max-memory", "100k"] + FAST) == 2
    line = error_lines(capsys.readouterr().err)[-1]
    assert "constants.N: solving 6 controller(s) needs about" in line and "more than the 100 kB" in line
    assert not list(tmp_path.iterdir())


# -- failures during a run: exit 1, one line each, everything written -----------------------------
def test_all_controllers_failing_exit_1_with_one_line_each(tmp_path, capsys):
    """The issue's case: no controller survives a x1000 change of a cubic plant: no traceback, a
    table with the failures marked, the partial trajectories (up to the change) kept, status failed."""
    cfg = write(
        tmp_path,
        "cubic.yaml",
        "name: cubic\nplant: {factory: 'experiments.example_plants:cubic_first_order'}\n"
        "changes: [{t: 0.3, kind: scale, value: 1000}]\ninitial_state: [0.0]\nhorizon: 1.0\n"
        "controllers: {nn: {memory: 'off'}, mann: {memory: dynamic}}\n"
        "solver: {rtol: 1.0e-6, atol: 1.0e-8, max_nfe: 600}\n" + QUIET,  # the budget stops the runaway
    )
    rc = main(
        ["run", str(cfg), "--out", str(tmp_path / "out"), "--no-progress", "--allow-import", "experiments"]
    )
    captured = capsys.readouterr()
    assert rc == 1
    lines = error_lines(captured.err)
    assert [ln.split("'")[1] for ln in lines] == ["nn", "mann"], lines
    assert all(ln.startswith("mann-torch: controller '") and " failed " in ln for ln in lines)
    [run_dir] = (tmp_path / "out").iterdir()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "failed"
    table = (run_dir / "table.md").read_text()
    assert "| nn | failed" in table and "| mann | failed" in table and "Failures:" in table
    assert table in captured.out
    assert sorted(p.name for p in run_dir.glob("trajectory_*")) == [
        "trajectory_mann.partial.npz",
        "trajectory_nn.partial.npz",
    ]


# -- the realistic tests: the command in a subprocess ------------------------------------------
LONG = FAST + ["--set", "horizon=1.5"]  # six controllers of about a second each


def _wait_for(predicate, proc, timeout=60.0):
    end = time.time() + timeout
    while time.time() < end and proc.poll() is None:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize(
    "sig, code", [(signal.SIGTERM, 143), pytest.param(signal.SIGINT, 130, marks=pytest.mark.slow)]
)
def test_signal_during_a_run_keeps_the_finished_controllers(sig, code, tmp_path):
    """SIGTERM is handled as SIGINT: the controllers finished are written, status.json says
    interrupted, one line says what was finished, the exit status is 128 + the signal."""
    out = tmp_path / "out"
    args = ["run", SCEN1, "--out", out, *LONG]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "mann_torch.runner.cli", *map(str, args)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert _wait_for(lambda: any(out.rglob("trajectory_nn.npz")), proc), (
            "the first controller never finished"
        )
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code
    lines = error_lines(err)
    assert len(lines) == 1 and "interrupted" in lines[0] and "controllers finished (nn" in lines[0], lines
    [run_dir] = out.iterdir()
    status = json.loads((run_dir / "status.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert status["status"] == metrics["status"] == "interrupted"
    assert metrics["controllers"]["nn"]["status"] == "ok" and "mann_ns3" not in metrics["controllers"]
    assert not [p for p in run_dir.rglob("*") if ".tmp" in p.name or ".partial" in p.name]


@pytest.mark.slow  # a third subprocess (a few seconds of start-up): the default suite keeps two
def test_a_closed_stdout_is_no_error(tmp_path):
    """``mann-torch run ... | head -1``: the reader is gone before the table is printed: exit 141
    (128 + SIGPIPE) without a message; the run directory is complete."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "mann_torch.runner.cli", "run", str(SCEN1), "--out", str(tmp_path), *FAST]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141 and error_lines(err) == []
    [run_dir] = tmp_path.iterdir()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "complete"


# -- the attack on output names and folders, one row per case (rerun it as it stands) -------------
TWO = "controllers={{{a}: {{memory: 'off'}}, {b}: {{memory: 'off'}}}}"
#: ``out``: the ``--out`` given (``TMP``: a fresh folder; ``None``: none, the config's output.dir)
TMP = object()
OUTPUT_ATTACK = [
    # (case, out, extra run arguments, exit status, what the one line names)
    ("a and a.partial", TMP, ["--set", TWO.format(a="a", b="a.partial")], 2, "controllers.a.partial"),
    ("names equal but for case", TMP, ["--set", TWO.format(a="nn", b="NN")], 2, "controllers.NN"),
    (
        "a name that is another's temporary",
        TMP,
        ["--set", TWO.format(a="a", b="a.npz.tmp")],
        2,
        "controllers.a",
    ),
    ("a.partial alone is fine", TMP, ["--set", "controllers={a.partial: {memory: 'off'}}"], 0, None),
    ("output.dir empty", None, ["--set", "output.dir=''"], 2, "output.dir: expected a folder"),
    ("output.dir blank", None, ["--set", "output.dir='  '"], 2, "output.dir: expected a folder"),
    ("--out empty", "", [], 2, "--out: expected a folder"),
    ("an unset variable", "$MANN_TORCH_UNSET_X/x", [], 2, "$MANN_TORCH_UNSET_X, which is not set"),
    ("a $ naming no variable", "runs/$/x", [], 2, "names no variable"),
    ("${} naming no variable", "runs/${}/x", [], 2, "names no variable"),
    ("a 300-character name", "d" * 300, [], 2, "error: --out: could not create a run directory under 'ddd"),
    ("a 300-character name below", "runs/" + "d" * 300 + "/x", [], 2, "d/x' (File name too long)"),
]


@pytest.mark.parametrize("case, out, args, code, named", OUTPUT_ATTACK, ids=[c[0] for c in OUTPUT_ATTACK])
def test_output_names_and_folders_attack(case, out, args, code, named, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a case that wrote into the working directory would show here
    monkeypatch.delenv("MANN_TORCH_UNSET_X", raising=False)
    given = [] if out is None else ["--out", str(tmp_path / "out") if out is TMP else out]
    rc = main(["run", str(SCEN1), *FAST, *given, *args])
    err = error_lines(capsys.readouterr().err)
    assert rc == code, err
    if code == 2:
        assert len(err) == 1 and named in err[0], err
        assert sorted(os.listdir(tmp_path)) == [], "a refused run wrote something"


@pytest.mark.parametrize("given", ["~/x", "$HOME/x", "${HOME}/x"])
def test_home_and_variables_in_the_output_folder_are_expanded(given, tmp_path, monkeypatch, capsys):
    """``~`` and ``$NAME`` mean what a shell would make of them, never a folder named ``~`` or ``$HOME``."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(SCEN1), *FAST, "--set", f"output.dir={given}"]) == 0
    out = capsys.readouterr().out
    [run_dir] = (tmp_path / "home" / "x").iterdir()
    assert f"run directory: {run_dir}" in out
    assert sorted(os.listdir(tmp_path)) == ["home"]


@pytest.mark.parametrize("folder", ["out", "out: a colon"])
def test_a_failed_write_solves_on_and_names_every_unwritten_file(folder, tmp_path):
    """Each trajectory is too big for the file-size limit: every controller is still solved and in
    metrics.json, and each trajectory not written has its own line (exit 1, status failed). The
    files are named from what failed, not read back from the message (whose path may hold ': ')."""

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (12_000, 12_000))

    out = tmp_path / folder
    res = run_cli(["run", SCEN1, "--out", out, *FAST], preexec_fn=small_files)
    names = list(load_config(SCEN1).controllers)
    assert res.returncode == 1, res.stderr
    lines = error_lines(res.stderr)
    assert all("could not write" in ln for ln in lines), lines
    assert [n for n in names if not any(f"trajectory_{n}.npz" in ln for ln in lines)] == []
    others = [ln for ln in lines if "trajectory_" not in ln]  # metrics.json may not fit either
    assert len(lines) == len(names) + len(others) and all("metrics.json" in ln for ln in others), lines
    [run_dir] = out.iterdir()
    assert all(f"| {n} (" in res.stdout for n in names)  # every controller solved, in the printed table
    if not others:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert list(metrics["controllers"]) == names
        assert all(m["status"] == "ok" for m in metrics["controllers"].values())
    status = json.loads((run_dir / "status.json").read_text())
    assert status["status"] == "failed" and f"{len(lines)} output(s) not written" in status["message"]
    named = status["message"].split(" output(s) not written: ", 1)[1].split(", ")
    assert sorted(named) == sorted([f"trajectory_{n}.npz" for n in names] + ["metrics.json"] * len(others))
    assert not [p.name for p in run_dir.iterdir() if ".tmp" in p.name]


# -- the attack on ``mann-torch status``: a status.json edited by hand, one row per case ----------
STATUS_ATTACK = [
    # (case, fields replaced in a fresh status.json (None: the field removed), exit status, the line says)
    ("status bogus", {"status": "bogus"}, 2, "status.json is damaged: status: expected one of"),
    ("status missing", {"status": None}, 2, "status.json is damaged: it has no 'status'"),
    ("pid a string", {"pid": "x"}, 2, "is damaged: pid: expected a process id (an integer > 0), got 'x'"),
    ("pid a boolean", {"pid": True}, 2, "is damaged: pid: expected a process id"),
    ("pid negative", {"pid": -1}, 2, "is damaged: pid: expected a process id"),
    ("heartbeat far ahead", {"heartbeat": 1e20}, 2, "is damaged: heartbeat: expected a time"),
    ("heartbeat NaN", {"heartbeat": float("nan")}, 2, "is damaged: heartbeat: expected a time in seconds"),
    ("heartbeat a string", {"heartbeat": "now"}, 2, "is damaged: heartbeat: expected a time"),
    ("done negative", {"done": -3}, 2, "is damaged: done: expected an integer >= 0, got -3"),
    ("total a float", {"total": 2.5}, 2, "is damaged: total: expected an integer >= 0, got 2.5"),
    ("message a list", {"message": [1]}, 2, "is damaged: message: expected a string"),
    ("a clock a minute ahead", {"heartbeat": "AHEAD"}, 0, "last heartbeat 0 s ago"),
    ("no pid (an older status)", {"pid": None}, 0, "sweep running (0 of 2 done"),
]


@pytest.mark.parametrize("case, edit, code, says", STATUS_ATTACK, ids=[c[0] for c in STATUS_ATTACK])
def test_status_of_a_hand_edited_status_json(case, edit, code, says, tmp_path, capsys):
    """A field that is not what a run writes is named (exit 2, one line), never printed as it is."""
    from mann_torch.runner.rundir import RunStatus

    data = dict(RunStatus(tmp_path, "sweep", 2, heartbeat=None).data)
    for key, value in edit.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = time.time() + 60 if value == "AHEAD" else value
    (tmp_path / "status.json").write_text(json.dumps(data))
    rc = main(["status", str(tmp_path)])
    captured = capsys.readouterr()
    lines = error_lines(captured.err if code else captured.out)
    assert rc == code and len(lines) == 1 and says in lines[0], lines
    if code:
        assert lines[0].startswith("mann-torch: error: RUN_DIR: "), lines


def test_a_signal_once_the_outputs_are_written_keeps_the_exit_status(tmp_path, capsys, monkeypatch):
    """SIGTERM landing as a finished run prints its table: the run directory is complete, so the
    exit status stays 0 (as status.json says) and a note says the signal came late; before, it was
    143 with 'interrupted ... nothing was written' (or, after the handlers were restored, no line)."""
    import mann_torch.runner.cli as cli

    note = cli._note

    def note_then_signal(lines):
        os.kill(os.getpid(), signal.SIGTERM)  # delivered at the next bytecode, in the printing
        note(lines)

    monkeypatch.setattr(cli, "_note", note_then_signal)
    assert main(["run", str(SCEN1), "--out", str(tmp_path), *FAST]) == 0
    captured = capsys.readouterr()
    assert error_lines(captured.err) == [
        "mann-torch: note: SIGTERM arrived after the outputs were written and the status made final; "
        "the exit status is the command's"
    ]
    [run_dir] = tmp_path.iterdir()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "complete"
    assert "run directory:" in captured.out
    assert signal.getsignal(signal.SIGTERM) != cli._SIGNALS.handler  # restored in a test process


@pytest.mark.parametrize(
    "argv, option",
    [
        (["oracle", "--rtol", "nan"], "--rtol"),  # SciPy would never return
        (["oracle", "--rtol", "inf"], "--rtol"),
        (["oracle", "--rtol", "0"], "--rtol"),  # SciPy would clamp it and the header lie
        (["oracle", "--atol", "-1"], "--atol"),
        (["oracle", "--seed", "-1"], "--seed"),
        (["oracle", "--scenario", "4"], "--scenario"),
        (["bench", "--threads", "-1"], "--threads"),
        (["bench", "--threads", "100000"], "--threads"),
        (["bench", "--threads", "99999999999999999999"], "--threads"),
        (["bench", "--batches", "99999999999999999999"], "--batches"),
    ],
)
def test_a_bad_option_of_oracle_or_bench_is_one_line_before_any_work(argv, option, capsys):
    """Options are checked where they are parsed: exit 2, one line naming the option, no work."""
    from mann_torch.runner.cli import main

    with pytest.raises(SystemExit) as info:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1 and option in err[0] and "Traceback" not in err[0]


@pytest.mark.parametrize("device", ["meta", "mps", "xla"])
def test_bench_refuses_a_device_it_does_not_measure_before_it_runs(device, capsys):
    from mann_torch.runner.cli import main

    assert main(["bench", "--quick", "--device", device]) == 2
    err = capsys.readouterr().err
    assert f"--device {device}: expected cpu or cuda" in err and "..." not in err.split("--device")[0]


def test_bench_refuses_a_horizon_beyond_the_output_cap_before_it_runs(capsys):
    """--horizon 1e9 allocated 745 GiB and died with numpy's traceback; 1e6 ran for minutes."""
    from mann_torch.runner.cli import main

    assert main(["bench", "--quick", "--horizon", "1e9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--horizon 1e+09: expected at most 100000 s" in err[0]


@pytest.mark.parametrize("command", ["bench", "oracle"])
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_measurement_says_so_in_one_line(command, signum, monkeypatch, capsys):
    """bench and oracle under Ctrl-C printed KeyboardInterrupt's traceback, and under SIGTERM ended
    143 without a word: one line each, 130 or 143."""
    from mann_torch.runner import cli

    def stopped(args, argv):
        signal.raise_signal(signum)  # through the handler the command runs under

    monkeypatch.setattr(cli, "_cmd_bench" if command == "bench" else "_cmd_oracle", stopped)
    assert cli.main([command]) == 128 + signum
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"mann-torch {command}: interrupted ({signal.Signals(signum).name}); nothing is printed or kept"
    ]


def test_a_signal_re_raised_as_a_plain_keyboard_interrupt_keeps_its_name(monkeypatch, capsys):
    """A library that catches the handler's interrupt and raises a plain KeyboardInterrupt (a Ray
    sweep under SIGTERM read 'SIGINT', exit 130): the signal noted by the handler is reported."""
    from mann_torch.runner import cli

    def cmd(args):
        try:
            signal.raise_signal(signal.SIGTERM)
        except KeyboardInterrupt:
            raise KeyboardInterrupt from None  # as such a library does

    monkeypatch.setattr(cli, "_cmd_status", cmd)
    assert cli.main(["status", "."]) == 143
    assert "interrupted (SIGTERM)" in capsys.readouterr().err
    monkeypatch.setattr(cli, "_cmd_status", lambda args: (_ for _ in ()).throw(KeyboardInterrupt()))
    assert cli.main(["status", "."]) == 130  # a new command forgets the last one's signal

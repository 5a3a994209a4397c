"""Run directories: fresh and inside the output folder, atomic writes that leave no temporaries,
staged folders, the status file."""

import json
import os
import socket
import time

import numpy as np
import pytest

from mann_torch.errors import ConfigError, OutputError
from mann_torch.runner.rundir import RunStatus, atomic_savez, atomic_write_text, new_run_dir, staged_dir


def test_new_run_dir_is_fresh_and_directly_inside(tmp_path):
    a, b = new_run_dir(tmp_path, "x"), new_run_dir(tmp_path, "x")
    assert a != b and a.parent == b.parent == tmp_path


@pytest.mark.parametrize("name", ["../../x", "a/b", "/tmp/abs", "..", ".", "n" * 101, ""])
def test_a_name_can_never_leave_the_output_folder(name, tmp_path):
    with pytest.raises(ConfigError, match="name"):
        new_run_dir(tmp_path / "out", name)
    assert not (tmp_path / "x").exists() and not list(tmp_path.rglob("*abs*"))


def test_output_folders_that_cannot_hold_directories(tmp_path):
    (tmp_path / "afile").write_text("x")
    for root, why in (
        (tmp_path / "afile", "which is a file"),
        (tmp_path / "afile" / "sub", "Not a directory"),
    ):
        with pytest.raises(ConfigError, match=why) as info:
            new_run_dir(root, "x", key="--out")
        assert info.value.key == "--out"


def test_a_failed_write_leaves_no_temporary_and_the_old_file(tmp_path):
    target = tmp_path / "metrics.json"
    atomic_write_text(target, "old")
    with pytest.raises(TypeError):
        atomic_write_text(target, 3)  # fails inside the write
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    with pytest.raises(OutputError, match="could not write"):
        atomic_write_text(tmp_path / "missing" / "f.txt", "x")  # an OSError becomes OutputError

    class Unreadable:
        def __array__(self, *args, **kwargs):
            raise RuntimeError("the array went away mid-write")

    with pytest.raises(RuntimeError, match="mid-write"):
        atomic_savez(tmp_path / "t.npz", {"a": np.zeros(3), "b": Unreadable()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_staged_dir_appears_whole_or_not_at_all(tmp_path):
    with staged_dir(tmp_path / "tensorboard") as d:
        (d / "events").write_text("x")
        assert not (tmp_path / "tensorboard").exists()
    assert (tmp_path / "tensorboard" / "events").read_text() == "x"
    with pytest.raises(KeyboardInterrupt), staged_dir(tmp_path / "figures") as d:
        (d / "half.png").write_text("x")
        raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tensorboard"]


def test_status_file(tmp_path):
    st = RunStatus(tmp_path, "run", 3)
    data = json.loads((tmp_path / "status.json").read_text())
    assert data["status"] == "running" and data["total"] == 3 and data["done"] == 0
    st.update(done=2)
    st.update("interrupted", message="2 of 3")
    data = json.loads((tmp_path / "status.json").read_text())
    assert (data["status"], data["done"], data["message"]) == ("interrupted", 2, "2 of 3")
    with pytest.raises(ValueError, match="status"):
        st.update("finished")


def test_the_status_records_its_process_and_a_heartbeat(tmp_path):
    import time

    st = RunStatus(tmp_path, "sweep", 2, heartbeat=0.05)
    first = json.loads((tmp_path / "status.json").read_text())
    assert first["pid"] == os.getpid() and first["host"] == socket.gethostname()
    time.sleep(0.5)
    beat = json.loads((tmp_path / "status.json").read_text())["heartbeat"]
    assert beat > first["heartbeat"]  # rewritten while running
    st.update("complete")
    done = json.loads((tmp_path / "status.json").read_text())["heartbeat"]
    time.sleep(0.3)
    assert json.loads((tmp_path / "status.json").read_text())["heartbeat"] == done  # and no more


@pytest.mark.parametrize(
    "edit, says",
    [
        ({}, "sweep running"),
        ({"pid": 2**22 + 12345}, "sweep killed"),  # no such process on this host
        ({"status": "interrupted", "message": "1 of 2 groups finished"}, "sweep interrupted"),
        ({"host": "elsewhere", "heartbeat": 0.0}, "sweep killed"),  # another host, heartbeat long stale
        ({"host": "elsewhere"}, "sweep running"),  # another host, fresh heartbeat
        # this host, a live pid (this test's), a heartbeat 40 h old: hung, or the pid reused
        ({"pid": os.getpid(), "heartbeat": time.time() - 146_604}, "sweep stalled"),
    ],
)
def test_status_tells_a_killed_run_from_a_running_one(edit, says, tmp_path, capsys):
    from mann_torch.runner.cli import main
    from mann_torch.runner.rundir import read_status

    st = RunStatus(tmp_path, "sweep", 2, heartbeat=None)
    data = dict(st.data, **edit)
    (tmp_path / "status.json").write_text(json.dumps(data))
    assert says in read_status(tmp_path).line()
    assert main(["status", str(tmp_path)]) == 0
    assert says in capsys.readouterr().out


def test_status_of_a_folder_without_one_exits_2(tmp_path, capsys):
    from mann_torch.runner.cli import main

    assert main(["status", str(tmp_path)]) == 2
    assert "RUN_DIR: expected a run directory with a readable status.json" in capsys.readouterr().err

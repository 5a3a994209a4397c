"""The Ray backend's compiled-code hand-off, against a stand-in for Ray (no cluster: the default suite).

A compiled sweep sends its first group alone; that worker's compiled code (the inductor cache as
bytes) goes with every later task, which loads it before solving, so that workers on fresh nodes do
not each compile cold. The sweeps on a real cluster are in ``test_ray.py`` (``-m ray``).
"""

import sys
import time
import types

import pytest

from mann_torch.errors import ConfigError
from mann_torch.runner import ray_backend, sweep


class _Ref:
    def __init__(self, value):
        self.value = value


class _FakeRay(types.ModuleType):
    """Enough of Ray for RayBackend.solve: tasks run when submitted, refs resolve at the top level
    (as Ray resolves a task's top-level arguments), one result at a time comes back."""

    def __init__(self, worker):
        super().__init__("ray")
        self.worker, self.calls, self.in_flight = worker, [], []
        self.exceptions = types.SimpleNamespace(RayTaskError=type("E1", (Exception,), {}), RayError=OSError)

    def is_initialized(self):
        return True

    def put(self, value):
        return _Ref(value)

    def cluster_resources(self):
        return {"CPU": 4.0}

    def nodes(self):
        return [{"Alive": True, "Resources": {"CPU": 4.0}}, {"Alive": False, "Resources": {"CPU": 64.0}}]

    def remote(self, fn):
        fake = self

        class Remote:
            def options(self, **opts):
                return self

            def remote(self, *args):
                args = [a.value if isinstance(a, _Ref) else a for a in args]
                fake.calls.append({"args": args, "in_flight": len(fake.in_flight)})
                ref = _Ref(fake.worker(*args))
                fake.in_flight.append(ref)
                return ref

        return Remote()

    def wait(self, refs, num_returns, timeout):
        first = refs[0]
        self.in_flight.remove(first)
        return [first], refs[1:]

    def get(self, ref):
        if isinstance(ref.value, Exception):  # what the task raised
            raise ref.value
        return ref.value


def _plan(n, compile):
    """A plan of ``n`` one-member groups whose tasks are stand-ins (the worker here ignores them)."""
    cfg = types.SimpleNamespace(
        solver=types.SimpleNamespace(compile=compile), plant=types.SimpleNamespace(factory=None)
    )
    group = types.SimpleNamespace(cfg=cfg)
    return types.SimpleNamespace(
        groups=[group] * n,
        points=types.SimpleNamespace(base={}),
        task=lambda gi: {"group": gi + 1},
        context={},
    )


def _backend(fake):
    backend = object.__new__(ray_backend.RayBackend)
    backend.ray, backend.cpus_per_task, backend.max_retries = fake, 1, 0
    backend.pending, backend.connected_here = {}, True
    backend.gcs_address, backend.lost, backend.address = None, False, None
    return backend


@pytest.fixture
def fake_sweep(monkeypatch):
    monkeypatch.setattr(ray_backend, "_pickle_factories_by_value", lambda cfgs: None)


@pytest.mark.parametrize("compile", [True, False])
def test_a_compiled_sweeps_first_group_sends_its_compiled_code_to_the_others(compile, fake_sweep):
    def worker(task, base, compiled_code, send_compiled):
        return [], "batched", 0.0, (b"compiled graphs" if send_compiled else None)

    fake = _FakeRay(worker)
    out = list(_backend(fake).solve(_plan(5, compile), list(range(5))))
    assert [gi for gi, _ in out] == list(range(5)) and all(r["mode"] == "batched" for _, r in out)
    sent = [(c["args"][2], c["args"][3]) for c in fake.calls]
    if compile:  # the first alone, asked for its code; every later one gets it and is asked for none
        assert fake.calls[0]["in_flight"] == 0 and fake.calls[1]["in_flight"] == 0
        assert sent == [(None, True)] + [(b"compiled graphs", False)] * 4
        assert max(c["in_flight"] for c in fake.calls) > 1  # then the window fills again
    else:
        assert sent == [(None, False)] * 5 and max(c["in_flight"] for c in fake.calls) > 1


def test_a_failed_first_group_lets_the_others_go_without_compiled_code(fake_sweep):
    calls = []

    def worker(task, base, compiled_code, send_compiled):
        calls.append((compiled_code, send_compiled))
        if len(calls) == 1:
            error = fake.exceptions.RayTaskError("the worker's failure")
            error.cause = None
            return error
        return [], "batched", 0.0, None

    fake = _FakeRay(worker)
    out = dict(_backend(fake).solve(_plan(3, True), [0, 1, 2]))
    assert out[0]["mode"] == "not solved" and out[1]["mode"] == out[2]["mode"] == "batched"
    assert calls == [(None, True), (None, False), (None, False)]


def test_the_worker_loads_the_code_it_is_sent_and_sends_its_own(tmp_path, monkeypatch):
    """solve_sweep_group: the compiled code it is given unpacked into this node's inductor cache
    before the solve; its own cache returned where asked."""
    from mann_torch.solve import dopri5

    seen = {}
    monkeypatch.setitem(
        sys.modules,
        "ray",
        types.SimpleNamespace(
            get_runtime_context=lambda: types.SimpleNamespace(get_assigned_resources=lambda: {"CPU": 1.0})
        ),
    )

    def solve(task, resolve):
        seen["files"] = sorted(p.name for p in (tmp_path / "node").rglob("*") if p.is_file())
        return [{"m": 1}], "batched", 0.5

    monkeypatch.setattr(sweep, "solve_group_task", solve)
    src = tmp_path / "first"
    (src / "fxgraph").mkdir(parents=True)
    (src / "fxgraph" / "graph").write_bytes(b"compiled")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(src))
    blob = dopri5.compile_cache()
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "node"))
    task = {"cwd": str(tmp_path)}
    metrics, mode, seconds, back = ray_backend.solve_sweep_group(task, {}, blob, False)
    assert seen["files"] == ["graph"] and (metrics, mode, seconds, back) == ([{"m": 1}], "batched", 0.5, None)
    *_, back = ray_backend.solve_sweep_group(task, {}, None, True)
    assert back and dopri5.load_compile_cache(back)


# -- the connection check's pieces that need no Ray: the gRPC greeting, Ray's stderr held ---------
def _peer(answer):
    """A local listener that answers each connection with ``answer`` (bytes; ``None``: never a
    word; ``b""``: closes at once); returns ``(host, port)`` and the socket to close."""
    import socket
    import threading

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(4)

    def serve():
        while True:
            try:
                conn, _ = sock.accept()
            except OSError:
                return
            if answer is None:
                continue  # kept open, silent
            conn.recv(64)
            conn.sendall(answer)
            conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return sock.getsockname(), sock


SETTINGS = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"  # an empty HTTP/2 SETTINGS frame, as a gRPC server sends


@pytest.mark.parametrize(
    "answer, heard",
    [
        (SETTINGS, None),  # a gRPC server (Ray's control store, checked against a real one by hand)
        (None, "it sent nothing back within 0.3 s"),  # a silent listener
        (b"", "it closed the connection without a word"),
        (b"HTTP/1.1 400 Bad Request\r\n\r\n", "it sent b'HTTP/1.1 400 Bad Request'"),
        (b"-ERR unknown command\r\n", "it sent b'-ERR unknown command\\r\\n'"),  # a Redis
    ],
    ids=["grpc", "silent", "closes", "http1", "redis"],
)
def test_grpc_answer_tells_a_ray_cluster_from_another_listener(answer, heard):
    """Without a token, Ray calls any peer an authentication problem; what the peer answers to a
    gRPC greeting tells a Ray cluster (which speaks gRPC) from something else listening there."""
    (host, port), sock = _peer(answer)
    with sock:
        assert ray_backend.grpc_answer(host, port, timeout=0.3) == heard


def test_ray_stderr_is_held_while_connecting_and_replayed_on_success(capfd):
    """Ray's C++ core writes to file descriptor 2, below Python's logging: held while Ray connects
    (a failed connection is the command's one line), written out after one that succeeded."""
    import os

    with ray_backend._RayStderr() as held:
        os.write(2, b"[W rpc_client.h:153] Failed to connect to GCS\n")
    assert capfd.readouterr().err == ""
    held.replay()
    assert capfd.readouterr().err == "[W rpc_client.h:153] Failed to connect to GCS\n"


# -- a lost cluster and the retries, against the stand-in --------------------------------------
def test_a_cluster_that_stops_answering_interrupts_the_sweep_with_its_reason(monkeypatch, fake_sweep):
    """No result for longer than LOST_S while the control store's port refuses connections: the
    backend raises the command's interrupt (resumable), naming the address, instead of waiting on
    until Ray ends the process with no word of ours."""
    from mann_torch.runner.rundir import EXIT_TEMPFAIL, Interrupted

    monkeypatch.setattr(ray_backend, "WATCH_S", 0.0)
    monkeypatch.setattr(ray_backend, "LOST_S", 0.2)
    fake = _FakeRay(lambda *args: ([], "batched", 0.0, None))
    fake.wait = lambda refs, num_returns, timeout: (time.sleep(0.02), ([], refs))[1]  # nothing comes back
    backend = _backend(fake)
    backend.gcs_address = f"127.0.0.1:{_closed_port()}"
    with pytest.raises(Interrupted) as info:
        list(backend.solve(_plan(2, False), [0, 1]))
    exc = info.value
    assert exc.reason.startswith(f"the Ray cluster at {backend.gcs_address} stopped answering for 0.2 s")
    assert exc.exit_code == EXIT_TEMPFAIL and backend.lost
    assert exc.line().startswith(f"mann-torch: interrupted ({exc.reason}); nothing was written")


def test_an_answering_cluster_is_waited_on(monkeypatch, fake_sweep):
    """The watch counts only a silence: while the port answers, a slow group is waited for."""
    import socket

    monkeypatch.setattr(ray_backend, "WATCH_S", 0.0)
    monkeypatch.setattr(ray_backend, "LOST_S", 0.05)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(16)
        waits = []

        def wait(refs, num_returns, timeout):
            waits.append(1)
            if len(waits) < 10:
                time.sleep(0.02)
                return [], refs
            return _FakeRay.wait(fake, refs, num_returns, timeout)

        fake = _FakeRay(lambda *args: ([], "batched", 0.0, None))
        fake.wait = wait
        backend = _backend(fake)
        backend.gcs_address = f"127.0.0.1:{server.getsockname()[1]}"
        out = list(backend.solve(_plan(1, False), [0]))
    assert [gi for gi, _ in out] == [0] and len(waits) >= 10


def test_each_run_of_a_task_is_counted_as_an_attempt(tmp_path, monkeypatch, fake_sweep):
    """A worker marks each run of a task in the run directory; the driver reports the count with
    the group's result (2: one retry) and removes the marks."""

    def worker(task, base, compiled_code, send_compiled):
        for _ in range(2 if task["group"] == 1 else 1):  # group 1: its first worker died, Ray ran it again
            ray_backend._mark_attempt(task)
        return [], "batched", 0.0, None

    plan = _plan(2, False)
    plan.context = {"run_dir": str(tmp_path)}
    plan.task = lambda gi: {"group": gi + 1, "run_dir": str(tmp_path)}
    (tmp_path / ".attempts").mkdir()
    (tmp_path / ".attempts" / "2-old-1-1").write_text("")  # left by an earlier, interrupted run
    out = dict(_backend(_FakeRay(worker)).solve(plan, [0, 1]))
    assert out[0]["attempts"] == 2 and out[1]["attempts"] == 1
    assert list((tmp_path / ".attempts").iterdir()) == []


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_result_is_an_answer_and_an_ipv6_address_is_probed(monkeypatch):
    """The watch's silence is reset by a result as by a probe that connects, and the control
    store's address may be IPv6 (``[::1]:PORT``, as Ray writes it)."""
    import socket

    monkeypatch.setattr(ray_backend, "WATCH_S", 0.0)
    monkeypatch.setattr(ray_backend, "LOST_S", 0.05)
    watch = ray_backend._Watch(f"127.0.0.1:{_closed_port()}")
    watch.check()  # silence starts
    time.sleep(0.06)
    watch.heard()  # a result came back: the cluster answers
    watch.check()  # a new silence, not one of 0.06 s
    assert watch.lost_since is not None
    if not socket.has_ipv6:
        return
    try:
        server = socket.socket(socket.AF_INET6)
        server.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback on this machine")
    with server:
        server.listen(4)
        watch = ray_backend._Watch(f"[::1]:{server.getsockname()[1]}")
        for _ in range(3):
            watch.check()
            time.sleep(0.03)
        assert watch.lost_since is None


def test_a_task_no_node_can_hold_is_refused_before_any_is_sent(fake_sweep, capsys):
    """--cpus-per-task 999 on a 2-CPU local instance waited for ever with no word: refused on a local
    instance (a dead node's CPUs do not count), a warning on a cluster, before any task goes out."""
    fake = _FakeRay(lambda task, base, code, seeding: {"group": task["group"]})
    backend = _backend(fake)
    backend.cpus_per_task = 8
    with pytest.raises(ConfigError, match=r"--cpus-per-task: expected at most 4 \(the most CPUs of a node"):
        backend._check_a_node_fits()
    backend.address = "10.0.0.1:6379"
    backend._check_a_node_fits()
    assert "warning: --cpus-per-task: expected at most 4" in capsys.readouterr().err
    backend.cpus_per_task = 4
    backend._check_a_node_fits()

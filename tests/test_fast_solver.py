"""The fast Dormand--Prince path (mann_torch.solve.dopri5, simulate(solver="fast")) against torchdiffeq."""

import importlib
import math

import pytest
import torch
from helpers import paper_loop, three_scenarios_batched
from torchdiffeq import odeint

import mann_torch as mt
from mann_torch import ConfigError, SimulationError
from mann_torch import network as net
from mann_torch.closed_loop import IntervalField
from mann_torch.solve.dopri5 import dopri5

SIM = importlib.import_module("mann_torch.solve.simulate")  # the module (mann_torch.simulate is the function)

STEP_FOR_STEP_TOL = 1e-12  # same steps, stages summed in another order: rounding only
SCENARIO_TOL = 1e-7  # long runs with abrupt changes: differences grow to the solver-tolerance scale
X_TOL = 5e-7  # x over 30 s at rtol 1e-8: each solve is 1e-7 to 2.2e-7 from an rtol 1e-12 one
SIGNAL_TOL = 1e-6  # relative to a signal's peak, 12 s at rtol 1e-8: both paths are 1e-10 to 5.4e-7 from an rtol 1e-12 solve
RTOL, ATOL = 1e-8, 1e-10


class _Counted(torch.nn.Module):
    def __init__(self, f):
        super().__init__()
        self.f, self.calls = f, 0

    def forward(self, t, y):
        self.calls += 1
        return self.f(t, y)


def _paper_field(batch=()):
    loop = (
        paper_loop(1, "mann")
        if not batch
        else mt.ClosedLoop(
            mt.paper_plant(),
            mt.BacksteppingMANN(2, seed=3, batch_shape=batch),
            mt.Constant(0.1),
            mt.paper_scenario(1),
        )
    )
    iv = loop.changes.intervals(0.0, 30.0, 2)[0]
    return loop, IntervalField(loop, iv.scale, iv.offset)


@pytest.mark.parametrize("batch", [(), (4,)])
def test_dopri5_takes_torchdiffeqs_steps(batch):
    loop, field = _paper_field(batch)
    y0 = loop.initial_state(torch.zeros(2))
    t = torch.linspace(0.0, 1.0, 41)
    counted = _Counted(field)
    ref = odeint(counted, y0, t, rtol=RTOL, atol=ATOL, method="dopri5")
    sol = dopri5(field, y0, t, rtol=RTOL, atol=ATOL)
    assert sol.nfe == counted.calls
    assert sol.y.shape == ref.shape == (41,) + batch + (loop.state_size,)
    assert (sol.y - ref).abs().max() < STEP_FOR_STEP_TOL
    assert sol.n_rejected > 0  # the start of the run exercises the rejection branch


def test_dopri5_with_a_first_step_and_float32():
    def f(t, y):
        return torch.stack([y[..., 1], -y[..., 0] - 0.1 * y[..., 1] + torch.sin(t) + 0 * y[..., 0]], -1)

    for dtype, tol in ((torch.float64, 1e-13), (torch.float32, 1e-5)):
        y0 = torch.tensor([[1.0, 0.0], [0.5, -0.3]], dtype=dtype)
        t = torch.linspace(0.0, 3.0, 7, dtype=dtype)
        ref = odeint(f, y0, t, rtol=1e-6, atol=1e-8, method="dopri5", options={"first_step": 0.05})
        sol = dopri5(f, y0, t, rtol=1e-6, atol=1e-8, first_step=0.05)
        assert sol.y.dtype == dtype
        assert (sol.y - ref).abs().max() < tol


def test_dopri5_linear_system_closed_form():
    """y' = A y for a batch of A: the global error stays at the tolerance scale."""
    A = torch.tensor([[[0.0, 1.0], [-4.0, -0.2]], [[-1.0, 0.0], [0.0, -3.0]]])
    y0 = torch.tensor([[1.0, 0.0], [2.0, -1.0]])
    t = torch.linspace(0.0, 2.0, 21)
    sol = dopri5(lambda t, y: (A @ y.unsqueeze(-1)).squeeze(-1), y0, t, rtol=1e-10, atol=1e-12)
    exact = torch.stack([(torch.linalg.matrix_exp(A * tk) @ y0.unsqueeze(-1)).squeeze(-1) for tk in t])
    assert (sol.y - exact).abs().max() < 1e-8


def test_simulate_fast_reproduces_torchdiffeq_scenario1():
    """The whole 30 s paper scenario 1 (three changes): fast solver vs torchdiffeq.

    Over 30 s with three abrupt changes, rounding differences (stages summed in another
    order, the stacked right-hand side) change the step sequence, and the two solutions
    differ by about their own global error. So: e_1 agrees to SCENARIO_TOL, and both paths
    are as close to a tight-tolerance solve (rtol 1e-12) as each other, within X_TOL.
    """
    # the fast solver streams each interval without restarts; torchdiffeq does the same with max_segment=None
    ref = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 30.0), record="minimal", max_segment=None)
    fast = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 30.0), record="minimal", solver="fast")
    tight = mt.simulate(
        paper_loop(1, "mann"),
        torch.zeros(2),
        (0.0, 30.0),
        record="minimal",
        solver="fast",
        rtol=1e-12,
        atol=1e-14,
    )
    assert fast.solver["rhs"] == "stacked" and ref.solver["rhs"] == "reference"
    for tr in (ref, fast):  # the recording's share of the wall time is reported apart
        assert 0.0 < tr.record_time_s < tr.solve_time_s
    assert abs(fast.nfe - ref.nfe) <= 0.02 * ref.nfe
    assert (fast.e[:, 0] - ref.e[:, 0]).abs().max() < SCENARIO_TOL
    err_ref, err_fast = (ref.x - tight.x).abs().max(), (fast.x - tight.x).abs().max()
    assert err_ref < X_TOL and err_fast < X_TOL
    assert (fast.x - ref.x).abs().max() < X_TOL
    assert fast.solver["solver"] == "fast" and ref.solver["solver"] == "torchdiffeq"


@pytest.mark.parametrize("record", ["default", "full"])
def test_simulate_fast_batched_through_changes(record):
    """Three scenarios as one batch across the changes at t = 5 and 10, every recorded signal.

    12 segments share one reused output buffer, so a recorded signal that aliased it would
    hold the last segment's values and fail here.
    """
    kw = dict(record=record, dt_out=0.05)
    ref = mt.simulate(paper_loop(three_scenarios_batched(), "mann"), torch.zeros(2), (0.0, 12.0), **kw)
    fast = mt.simulate(
        paper_loop(three_scenarios_batched(), "mann"), torch.zeros(2), (0.0, 12.0), solver="fast", **kw
    )
    tight = mt.simulate(
        paper_loop(three_scenarios_batched(), "mann"),
        torch.zeros(2),
        (0.0, 12.0),
        solver="fast",
        rtol=1e-12,
        atol=1e-14,
        **kw,
    )
    assert fast.batch_shape == (3,)
    # the two paths take different steps (the fast one carries its step size across segments):
    # each is within X_TOL of a tight solve, and so of the other
    for name in ("x", "e", "u", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm", "final_state"):
        a, b, c = getattr(fast, name), getattr(ref, name), getattr(tight, name)
        tol = SIGNAL_TOL * float(c.abs().max())
        assert (a - c).abs().max() < tol and (b - c).abs().max() < tol and (a - b).abs().max() < tol, name
    for k in range(2):
        assert (fast.q[k] - ref.q[k]).abs().max() < X_TOL
    if record == "full":
        assert (fast.state - ref.state).abs().max() < X_TOL
        assert (fast.V_hat[1] - ref.V_hat[1]).abs().max() < X_TOL


def test_fast_solver_divergence_keeps_the_partial_trajectory():
    plant = mt.StrictFeedbackPlant(
        [lambda x: x[..., 0] ** 3 + 1.0], [lambda x: 1 + 0 * x[..., 0]], [lambda x: 1 + 0 * x[..., 0]]
    )
    loop = mt.ClosedLoop(
        plant,
        mt.BacksteppingMANN(1, K=1.0, memory="off"),
        mt.Constant(0.1),
        mt.ChangeSchedule([mt.Change(0.3, "scale", 1e6)]),
    )
    with pytest.raises(SimulationError) as info:
        mt.simulate(loop, torch.tensor([0.5]), (0.0, 2.0), max_abs_state=1e6, solver="fast")
    traj = info.value.trajectory
    assert traj is not None and not traj.complete
    assert float(traj.t[-1]) >= 0.3 - 1e-12 and torch.isfinite(traj.x).all()
    # the signals are the rows recorded before the divergence, not the whole preallocated horizon
    assert traj.x.shape[0] == traj.u.shape[0] == traj.e.shape[0] == len(traj.t) < 201
    assert torch.equal(traj.final_state[..., :1], traj.x[-1])  # the state at the last time recorded


def test_hot_path_uses_the_checked_sigma_prime(monkeypatch):
    """A wrong sigma' in network.py changes the batch-last right-hand side that the fast solver
    integrates from B = 32 (the reference and the batch-first stacked field: test_network_autograd,
    test_stacked)."""
    from mann_torch.solve.dopri5 import uses_batch_last
    from mann_torch.solve.stacked import StackedField

    loop, _ = _paper_field((32,))
    iv = loop.changes.intervals(0.0, 30.0, 2)[0]
    y = loop.initial_state(torch.zeros(2)) + 0.01
    field = StackedField(loop, iv.scale, iv.offset, y.shape[:-1])
    assert uses_batch_last(field, y.shape)
    y_T, t = y.reshape(32, -1).t().contiguous(), torch.tensor(0.0)
    ref = field.batch_last(t, y_T)
    monkeypatch.setattr(net, "sigma_prime_diag", lambda q: q + q**2)
    assert (field.batch_last(t, y_T) - ref).abs().max() > 1e-6


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(solver="scipy"), "solver"),
        (dict(solver="fast", method="rk4", step_size=0.01), "method"),
        (dict(compile=True), "compile"),
        (dict(solver="fast", compile="yes"), "compile"),
    ],
)
def test_bad_solver_options(kwargs, key):
    loop = paper_loop(1, "mann")
    with pytest.raises(ConfigError) as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 0.1), **kwargs)
    assert info.value.key == key


def test_dopri5_bad_inputs():
    f = lambda t, y: -y  # noqa: E731
    with pytest.raises(ValueError, match="increasing"):
        dopri5(f, torch.ones(2), torch.tensor([0.0, 1.0, 0.5]))
    with pytest.raises(ValueError, match="differentiable"):
        dopri5(f, torch.ones(2, requires_grad=True), torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="out must be"):
        dopri5(f, torch.ones(2), torch.tensor([0.0, 1.0]), out=torch.empty(3, 2))
    with pytest.raises(RuntimeError, match="non-finite"):
        dopri5(lambda t, y: y * float("nan"), torch.ones(2), torch.tensor([0.0, 1.0]), first_step=0.1)
    sol = dopri5(f, torch.ones(2), torch.tensor([0.0, 1.0]))
    assert math.isclose(float(sol.y[-1, 0]), math.exp(-1.0), rel_tol=1e-6)


def test_allocator_tuning_runs_in_a_fresh_process():
    """mann_torch.runner.allocator changes the whole process, so it is exercised in a child process."""
    import subprocess
    import sys

    code = (
        "from mann_torch.runner.allocator import retain_freed_memory as r; import torch; ok = r(); "
        "x = torch.ones(8_000_000); del x; print(ok, float(torch.ones(3).sum()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    import platform

    assert out.returncode == 0, out.stderr
    accepted = "True" if platform.libc_ver()[0] == "glibc" else "False"  # mallopt exists on glibc only
    assert out.stdout.split() == [accepted, "3.0"]


@pytest.mark.slow
def test_compiled_step_reproduces_eager_and_torchdiffeq():
    """compile=True (one torch.compile'd graph per step; compiling takes tens of seconds cold)."""
    loop = mt.ClosedLoop(
        mt.paper_plant(1),
        mt.BacksteppingMANN(1, N=2, batch_shape=(2,)),
        mt.Constant(0.1),
        mt.ChangeSchedule([mt.Change(0.5, "scale", 20.0)]),
    )
    comp = mt.simulate(loop, torch.zeros(1), (0.0, 1.0), solver="fast", compile=True)
    eager = mt.simulate(loop, torch.zeros(1), (0.0, 1.0), solver="fast")
    ref = mt.simulate(loop, torch.zeros(1), (0.0, 1.0))
    assert comp.nfe == eager.nfe == ref.nfe
    assert (comp.x - eager.x).abs().max() < STEP_FOR_STEP_TOL
    assert (comp.x - ref.x).abs().max() < STEP_FOR_STEP_TOL


def _compiled_batch_loop(B):
    return mt.ClosedLoop(
        mt.paper_plant(),
        mt.BacksteppingMANN(2, seed=1, batch_shape=(B,)),
        mt.Constant(0.1),
        mt.ChangeSchedule([mt.Change(0.5, "scale", 20.0)]),
    )


def _assert_compiled_matches_eager(comp, eager):
    assert comp.solver["rhs"] == eager.solver["rhs"] == "stacked"
    assert comp.solver["layout"] == eager.solver["layout"] == "batch-last"
    assert abs(comp.nfe - eager.nfe) <= 12
    assert (comp.x - eager.x).abs().max() < 1e-9
    assert (comp.final_state - eager.final_state).abs().max() < 1e-8
    for name in ("e", "u", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm"):
        assert (getattr(comp, name) - getattr(eager, name)).abs().max() < 1e-7, name
    for a, b in zip(comp.q + comp.M_r, eager.q + eager.M_r):
        assert (a - b).abs().max() < 1e-7


def test_compiled_batch_last_plumbing_without_the_compiler(monkeypatch):
    """simulate(compile=True) from 32 plants with torch.compile replaced by the function itself
    (and is_compiling() true): the solver calls the "compiled" field for every stage (into the
    stage rows; f0 and the initial step without out), the field takes its compile forms, and the
    recorder's full chunks (8 output times here) go through the "compiled" recorder; against the
    eager solve. The compiler itself runs in the slow test below."""
    from mann_torch.solve import dopri5 as solvers
    from mann_torch.solve import stacked

    B = 40
    loop = _compiled_batch_loop(B)
    eager = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), solver="fast", record="default")
    seen = []

    def fake_compiled(fn, dynamic=None):
        seen.append(fn.__name__)
        return fn

    monkeypatch.setattr(solvers, "compiled", fake_compiled)
    monkeypatch.setattr(stacked, "compiled", fake_compiled)
    monkeypatch.setattr(SIM, "_RECORD_POINTS", 8 * B)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    comp = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), solver="fast", compile=True, record="default")
    assert "_call_out" in seen and "_record_columns" in seen and "_step_functional" not in seen
    _assert_compiled_matches_eager(comp, eager)


@pytest.mark.slow
def test_compiled_batch_last_step_reproduces_eager(monkeypatch):
    """compile=True on a batch in the batch-last layout: eager steps around the compiled stacked
    field (taken by rhs="auto") and recorder (full chunks of 8 output times here), against the
    eager solve; below 32 plants the reference field in one compiled graph per step."""
    from mann_torch.solve import stacked
    from mann_torch.solve.dopri5 import _BATCH_LAST_MIN

    B = _BATCH_LAST_MIN
    loop = _compiled_batch_loop(B)
    eager = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), solver="fast", rhs="stacked", record="default")
    seen, real = [], stacked.compiled
    monkeypatch.setattr(
        stacked, "compiled", lambda fn, dynamic=None: seen.append(fn.__name__) or real(fn, dynamic)
    )
    monkeypatch.setattr(SIM, "_RECORD_POINTS", 8 * B)
    comp = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), solver="fast", compile=True, record="default")
    assert "_record_columns" in seen  # the compiled recorder ran
    _assert_compiled_matches_eager(comp, eager)
    small = mt.ClosedLoop(
        mt.paper_plant(), mt.BacksteppingMANN(2, seed=1, batch_shape=(2,)), mt.Constant(0.1)
    )
    assert (
        mt.simulate(small, torch.zeros(2), (0.0, 0.1), solver="fast", compile=True).solver["rhs"]
        == "reference"
    )


def test_dopri5_field_protocol_out_and_time_invariant():
    """``accepts_out``: each stage is written into the stage row; ``time_invariant``: one time per step."""
    A = torch.tensor([[0.0, 1.0], [-4.0, -0.2]])

    class Field:
        accepts_out = True
        time_invariant = False

        def __init__(self):
            self.outs, self.times = 0, []

        def __call__(self, t, y, out=None):
            self.times.append(float(t))
            if out is None:
                return y @ A.T
            self.outs += 1
            return torch.mv(A, y, out=out)

    t = torch.linspace(0.0, 2.0, 11)
    y0 = torch.tensor([1.0, 0.0])
    plain = dopri5(lambda tt, y: y @ A.T, y0, t, rtol=1e-9, atol=1e-11)
    for invariant in (False, True):
        f = Field()
        f.time_invariant = invariant
        sol = dopri5(f, y0, t, rtol=1e-9, atol=1e-11)
        assert f.outs == 6 * (sol.n_accepted + sol.n_rejected)  # every stage written in place
        assert (sol.y - plain.y).abs().max() < 1e-14  # a time-invariant field gives the same solution
        stage_times = f.times[2:]  # after f(t0) and the initial-step probe: six per step
        distinct = [len(set(stage_times[i : i + 6])) for i in range(0, len(stage_times), 6)]
        assert all(d == 1 for d in distinct) if invariant else all(d > 1 for d in distinct)


def test_plant_functions_match_the_methods():
    """PlantFunctions: PaperPlant's closures compute what its methods compute; a plain plant has no closed form."""
    from helpers import third_order_plant

    plant = mt.paper_plant(3, a=torch.tensor([0.1, 0.2]), b=torch.tensor([0.1, 0.3]))
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, generator=gen)
    u, e, xd = (torch.randn(2, generator=gen) for _ in range(3))
    scale, offset = torch.tensor([2.0, 1.0, 0.5]), torch.tensor([0.1, 0.0, -0.2])
    fns = plant.functions()
    assert torch.equal(fns.g_bar(x), plant.g_bar(x))
    assert torch.equal(fns.xdot(x, u, scale, offset), plant.xdot(x, u, scale, offset))
    assert torch.equal(fns.xdot(x, u, scale, offset, g_bar=plant.g_bar(x)), plant.xdot(x, u, scale, offset))
    assert torch.equal(fns.theta_integral(x, 2, e, xd), plant.g_bar_theta_integral(x, 2, e, xd))
    # the closed form against quadrature of theta g_bar(theta e + x_d) on [0, 1]
    theta = torch.linspace(0.0, 1.0, 20001)
    quad = torch.trapezoid(theta[:, None] * (1 + plant.b * (theta[:, None] * e + xd) ** 2), theta, dim=0)
    assert (fns.theta_integral(x, 2, e, xd) - quad).abs().max() < 1e-8
    general = third_order_plant()
    g = general.functions()
    assert g.theta_integral is None and g.g_bar == general.g_bar and g.xdot == general.xdot


def test_dopri5_evaluation_budget():
    """max_nfe counts every evaluation (the first ones too) and stops before a step that would exceed it."""
    from mann_torch.solve.dopri5 import BudgetExceeded

    calls = []
    f = lambda t, y: calls.append(1) or -y  # noqa: E731
    y0, t = torch.ones(3), torch.linspace(0.0, 10.0, 11)
    full = dopri5(f, y0, t, rtol=1e-10, atol=1e-12)
    assert full.nfe == len(calls) > 40
    for budget in (1, 7, 40):
        calls.clear()
        with pytest.raises(BudgetExceeded) as info:
            dopri5(f, y0, t, rtol=1e-10, atol=1e-12, max_nfe=budget)
        assert info.value.nfe == len(calls) <= budget and budget - 6 <= info.value.nfe
    assert dopri5(f, y0, t, rtol=1e-10, atol=1e-12, max_nfe=full.nfe).nfe == full.nfe


@pytest.mark.parametrize("batch, chunk", [((), 1), ((), 4), ((40,), 3), ((40,), 64)])
def test_dopri5_streams_the_rows_of_a_full_solve(batch, chunk):
    """With emit, the chunks are the rows of the solve that keeps them all (same steps), in order,
    with their peaks; the batch-last layout (B = 40 with a batch_last field) included."""
    A = torch.tensor([[0.0, 1.0, 0.0], [-4.0, -0.3, 0.5], [0.1, 0.0, -1.0]])

    class Field:
        def __call__(self, t, y):
            return y @ A.T + torch.sin(t)

        def batch_last(self, t, yT, out=None):  # (D, B) columns
            return torch.add(A @ yT, torch.sin(t), out=out)

    y0 = torch.randn(batch + (3,), generator=torch.Generator().manual_seed(0))
    t = torch.linspace(0.0, 3.0, 23)
    full = dopri5(Field(), y0, t, rtol=1e-9, atol=1e-11)
    got, starts = [], []

    def emit(j, rows, peak):
        assert rows.shape[1:] == y0.shape and len(rows) == len(peak) <= chunk
        starts.append(j)
        got.append(rows.clone())
        assert torch.equal(peak, rows.reshape(len(rows), -1).abs().amax(1))

    sol = dopri5(Field(), y0, t, rtol=1e-9, atol=1e-11, emit=emit, chunk=chunk)
    Y = torch.cat(got)
    assert starts == list(range(0, len(t), chunk)) and len(Y) == len(t)
    assert (sol.nfe, sol.n_accepted, sol.n_rejected) == (full.nfe, full.n_accepted, full.n_rejected)
    assert (Y - full.y).abs().max() <= 1e-13 * full.y.abs().max()
    assert torch.equal(sol.y[-1], got[-1][-1]) and not sol.stopped


def test_dopri5_emit_stops_and_flushes_before_a_failure():
    from mann_torch.solve.dopri5 import BudgetExceeded

    f = lambda t, y: -y  # noqa: E731
    y0, t = torch.ones(2), torch.linspace(0.0, 10.0, 101)
    seen = []
    sol = dopri5(f, y0, t, emit=lambda j, rows, peak: seen.append(j) or j >= 20, chunk=10)
    assert sol.stopped and seen == [0, 10, 20] and sol.nfe < dopri5(f, y0, t).nfe
    assert sol.nfe == 2 + 6 * (sol.n_accepted + sol.n_rejected)  # the steps are counted once
    # a stop asked for at the last chunk stops nothing
    assert not dopri5(f, y0, t, emit=lambda j, rows, peak: j >= 100, chunk=10).stopped
    # a budget that runs out mid-solve: the rows solved before it still reach emit
    seen.clear()
    with pytest.raises(BudgetExceeded):
        dopri5(f, y0, t, max_nfe=30, emit=lambda j, rows, peak: seen.append((j, len(rows))), chunk=10)
    assert seen == [(0, 5)]  # half a chunk: handed over when the budget ran out, not lost
    with pytest.raises(ValueError, match="chunk"):
        dopri5(f, y0, t, emit=lambda *a: None, chunk=0)
    with pytest.raises(ValueError, match="out must be"):  # with emit, out holds chunk rows
        dopri5(f, y0, t, emit=lambda *a: None, chunk=10, out=torch.empty(101, 2))


def _runaway_loop(nan_above=None):
    """x' = 20 x + u: runs away from the controller's weak gain (an optional NaN above a level)."""
    f = (
        (lambda x: 20 * x[..., 0])
        if nan_above is None
        else (
            lambda x: torch.where(
                x[..., 0] > nan_above, torch.full_like(x[..., 0], float("nan")), 20 * x[..., 0]
            )
        )
    )
    plant = mt.StrictFeedbackPlant([f], [lambda x: 1 + 0 * x[..., 0]], [lambda x: 1 + 0 * x[..., 0]])
    return mt.ClosedLoop(plant, mt.BacksteppingMANN(1, K=0.1, memory="off"), mt.Constant(0.1))


@pytest.mark.parametrize("max_segment", [1.0, 0.01])
def test_fast_solver_divergence_final_state_is_the_last_good_row(max_segment):
    # max_segment = dt_out: one-row chunks, so the bad row is the first of its chunk
    with pytest.raises(SimulationError) as info:
        mt.simulate(
            _runaway_loop(),
            torch.tensor([0.5]),
            (0.0, 2.0),
            max_abs_state=1e3,
            solver="fast",
            max_segment=max_segment,
        )
    traj = info.value.trajectory
    assert float(traj.x[-1, 0]) <= 1e3 and torch.equal(traj.final_state[..., :1], traj.x[-1])


@pytest.mark.parametrize("batch", [(), (40,)])
def test_fast_solver_stages_small_chunks_for_the_recorder(monkeypatch, batch):
    """Chunks of fewer than _RECORD_POINTS plant-times are checked as they come (one progress report
    each) and recorded together: one recorder call for the interval instead of one per chunk, with
    the same steps and, to rounding, the same signals as recording chunk by chunk."""
    calls, real = [], SIM._record

    def counted(loop, t, Y, *args, **kwargs):
        calls.append(len(t))
        return real(loop, t, Y, *args, **kwargs)

    monkeypatch.setattr(SIM, "_record", counted)
    loop = paper_loop(
        1, "mann", batch_shape=batch
    )  # 40 plants: the batch-last layout, 2,000-plant-time chunks
    kw = dict(solver="fast", max_segment=0.5, record="default")

    def run():
        reports = []
        traj = mt.simulate(
            loop, torch.zeros(2), (0.0, 3.0), progress=lambda t, t_end: reports.append(t), **kw
        )
        return traj, reports

    staged, reports = run()
    # one interval: 301 rows in one call (40 plants: 204 rows hold 8,192 plant-times); 7 chunks of <= 50 rows
    assert calls == ([301] if not batch else [200, 101]) and len(reports) == 7
    calls[:] = []
    monkeypatch.setattr(SIM, "_RECORD_POINTS", 1)  # every chunk already holds that many: no staging
    direct, reports = run()
    assert calls == [50] * 6 + [1] and len(reports) == 7
    assert staged.solver["layout"] == ("batch-last" if batch else "batch-first")
    assert staged.nfe == direct.nfe and torch.equal(staged.x, direct.x) and torch.equal(staged.t, direct.t)
    for name in ("e", "u", "K", "h_hat", "V_hat_norm"):
        a, b = getattr(staged, name), getattr(direct, name)
        assert (a - b).abs().max() <= 1e-12 * max(1.0, float(b.abs().max())), name
    assert all((a - b).abs().max() < 1e-12 for a, b in zip(staged.q, direct.q))


def test_fast_solver_staging_across_intervals_and_recorder_errors(monkeypatch):
    """40 plants (batch-last) through a change: each interval's staged rows are recorded before the
    next interval's, in time order, the row at the change once (the same times, states and signals
    as chunk-by-chunk recording); a recorder error raised in the drain at an interval's end keeps
    its type."""
    changes = mt.ChangeSchedule([mt.Change(1.0, "scale", 2.0), mt.Change(1.0, "shift", 0.05)])
    loop = paper_loop(changes, "mann", batch_shape=(40,))
    kw = dict(solver="fast", max_segment=0.25, record="minimal")
    staged = mt.simulate(loop, torch.zeros(2), (0.0, 2.0), **kw)
    with monkeypatch.context() as m:
        m.setattr(SIM, "_RECORD_POINTS", 1)
        direct = mt.simulate(loop, torch.zeros(2), (0.0, 2.0), **kw)
    assert staged.solver["layout"] == "batch-last" and staged.change_times == [1.0]
    assert torch.equal(staged.t, direct.t) and torch.equal(staged.x, direct.x)
    assert (staged.e - direct.e).abs().max() < 1e-12 and (staged.u - direct.u).abs().max() < 1e-9

    def broken(*args, **kwargs):
        raise ValueError("recorder bug")

    monkeypatch.setattr(SIM, "_record_chunk", broken)
    with pytest.raises(
        ValueError, match="recorder bug"
    ):  # the only recorder call: the first interval's drain
        mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 2.0), solver="fast")


def test_fast_solver_stops_a_divergence_within_max_segment():
    """The divergence check runs on each chunk of at most max_segment of output, with or without
    progress reports: a runaway over a 10 s horizon stops about 1 s after it passes max_abs_state,
    not at the horizon (7,622 evaluations when the whole interval was one chunk)."""
    nfe = []
    for progress in (None, lambda t, t_end: None):
        with pytest.raises(SimulationError) as info:
            mt.simulate(
                _runaway_loop(),
                torch.tensor([0.5]),
                (0.0, 10.0),
                max_abs_state=1e3,
                solver="fast",
                progress=progress,
            )
        nfe.append(info.value.trajectory.nfe)
        assert info.value.t_bad < 1.0
    assert nfe[0] == nfe[1] < 2000


def test_fast_solver_failure_keeps_the_evaluation_count_and_other_errors_their_type(monkeypatch):
    with pytest.raises(
        SimulationError, match="solver failed"
    ) as info:  # a NaN derivative: non-finite error estimate
        mt.simulate(_runaway_loop(nan_above=50.0), torch.tensor([0.5]), (0.0, 2.0), solver="fast")
    assert info.value.trajectory.nfe > 50  # the failed interval's evaluations are counted

    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        if len(calls) > 1:
            raise ValueError("recorder bug")
        return real(*args, **kwargs)

    real = SIM._record_chunk
    monkeypatch.setattr(SIM, "_record_chunk", broken)
    with pytest.raises(ValueError, match="recorder bug"):  # not turned into a solver failure
        mt.simulate(_runaway_loop(), torch.tensor([0.0]), (0.0, 2.0), solver="fast", max_abs_state=1e12)


@pytest.mark.parametrize("staged", [True, False])
def test_divergence_check_bound_is_exact_about_entries(staged, monkeypatch):
    """The recorded norms only bound the entries: a max_abs_state between the largest entry (< 1)
    and the largest norm (V_hat's, about 8) stops nothing; a runaway stops at the first row with
    an entry above it, as the exact search finds it -- for staged chunks (checked as they come) and
    for chunks recorded at once (checked by the recorded bound, then searched)."""
    if not staged:
        monkeypatch.setattr(SIM, "_RECORD_POINTS", 1)
    kw = dict(solver="fast", record="full")
    full = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 1.0), **kw)
    assert full.state.abs().max() < 2.0 < float(full.V_hat_norm.max())
    same = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 1.0), max_abs_state=2.0, **kw)
    assert torch.equal(same.state, full.state)
    free = mt.simulate(_runaway_loop(), torch.tensor([0.5]), (0.0, 1.0), max_abs_state=1e300, **kw)
    first = int(torch.nonzero((free.state.abs() > 1e3).reshape(len(free.t), -1).any(1))[0])
    assert 1 < first < len(free.t) - 1
    with pytest.raises(SimulationError) as info:
        mt.simulate(_runaway_loop(), torch.tensor([0.5]), (0.0, 1.0), max_abs_state=1e3, **kw)
    part = info.value.trajectory
    assert len(part.t) == first and info.value.t_bad == pytest.approx(float(free.t[first]))
    assert torch.equal(part.state, free.state[:first])


def test_dopri5_without_peaks():
    f = lambda t, y: -y  # noqa: E731
    y0, t = torch.ones(3), torch.linspace(0.0, 2.0, 11)
    ref = dopri5(f, y0, t)
    sol = dopri5(f, y0, t, peaks=False)
    assert sol.peak is None and torch.equal(sol.y, ref.y)
    seen = []
    dopri5(f, y0, t, peaks=False, emit=lambda j, rows, peak: seen.append(peak), chunk=4)
    assert seen == [None, None, None]

"""simulate(): options, the two drivers against each other, batched against looped, and the failure paths."""

import numpy as np
import pytest
import torch
from conftest import BATCH_FIXED_TOL
from helpers import PAPER, paper_loop, three_scenarios_batched

import mann_torch as mt
from mann_torch import ConfigError, ShapeError, SimulationError

SCENARIO_TOL = 1e-7  # long runs with abrupt changes: differences grow to the solver-tolerance scale
X_TOL = 5e-7  # x over 12-30 s at rtol 1e-8: each solve is 1e-7 to 2.2e-7 from an rtol 1e-12 one
SIGNAL_TOL = 1e-6  # relative to a signal's peak, 12 s at rtol 1e-8
SOLVERS = ["torchdiffeq", "fast"]


# -- options --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(tol=1e-3), "tol"),
        (dict(method="rk45"), "method"),
        (dict(method="rk4"), "step_size"),
        (dict(method="rk4", step_size=-1.0), "step_size"),
        (dict(t_span=(1.0, 0.0)), "t_span"),
        (dict(t_span=(0.0, float("inf"))), "t_span"),
        (dict(t_span="soon"), "t_span"),
        (dict(record="everything"), "record"),
        (dict(dt_out=0.0), "dt_out"),
        (dict(dt_out="0.1"), "dt_out"),
        (dict(max_segment=-1.0), "max_segment"),
        (dict(rtol=0.0), "rtol"),
        (dict(atol=float("nan")), "atol"),
        (dict(max_abs_state=0.0), "max_abs_state"),
        (dict(max_nfe=0), "max_nfe"),
        (dict(max_nfe=1.5), "max_nfe"),
        (dict(max_wall_s=-1.0), "max_wall_s"),
        (dict(solver="scipy"), "solver"),
        (dict(solver="fast", method="rk4", step_size=0.01), "method"),
        (dict(compile=True), "compile"),
        (dict(solver="fast", compile="yes"), "compile"),
        (dict(rhs="fused"), "rhs"),
        (dict(chunking={"record_points": 8}), "chunking"),
    ],
)
def test_bad_options_name_the_option(kwargs, key):
    loop = paper_loop(1, "mann")
    args = (kwargs.pop("t_span"),) if "t_span" in kwargs else ((0.0, 0.1),)
    with pytest.raises(ConfigError, match=key) as info:
        mt.simulate(loop, torch.zeros(2), *args, **kwargs)
    assert info.value.key == key


def test_bad_chunking_and_loop():
    for bad in (dict(record_points=0), dict(chunk_bytes=1.5), dict(stage_bytes=True)):
        with pytest.raises(ConfigError, match="chunking"):
            mt.Chunking(**bad)
    with pytest.raises(ConfigError, match="loop: expected a ClosedLoop"):
        mt.simulate("loop", torch.zeros(2))
    with pytest.raises(ShapeError, match=r"x0: expected shape \(\*batch, 2\), got \(3,\)"):
        mt.simulate(paper_loop(1), torch.zeros(3))


def test_closed_loop_order_mismatch_and_batch_shapes():
    with pytest.raises(ConfigError, match="order n = 2"):
        mt.ClosedLoop(mt.paper_plant(2), mt.BacksteppingMANN(3), mt.Constant(0.1))
    ctrl = mt.BacksteppingMANN(2, batch_shape=(3,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(torch.tensor([0.1, 0.2])))
    with pytest.raises(ShapeError, match="batch shapes do not broadcast"):
        loop.initial_state(torch.zeros(2))


# -- the two drivers ------------------------------------------------------------------------
def test_fast_reproduces_torchdiffeq_through_two_changes():
    """12 s of paper scenario 1 (changes at 5 and 10 s): fast solver vs torchdiffeq.

    Rounding differences (stages summed in another order, the stacked right-hand side) change the
    step sequence across the changes, and the two solutions differ by about their own global error.
    So: e_1 agrees to SCENARIO_TOL, and both are as close to a tight-tolerance solve as each other.
    """
    kw = dict(record="minimal")
    ref = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 12.0), max_segment=None, **kw)
    fast = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 12.0), solver="fast", **kw)
    tight = mt.simulate(
        paper_loop(1, "mann"), torch.zeros(2), (0.0, 12.0), solver="fast", rtol=1e-12, atol=1e-14, **kw
    )
    assert fast.solver["rhs"] == "stacked" and ref.solver["rhs"] == "reference"
    assert fast.solver["solver"] == "fast" and ref.solver["solver"] == "torchdiffeq"
    for tr in (ref, fast):  # the recording's share of the wall time is reported apart
        assert 0.0 < tr.record_time_s < tr.solve_time_s
    assert abs(fast.nfe - ref.nfe) <= 0.02 * ref.nfe
    assert (fast.e[:, 0] - ref.e[:, 0]).abs().max() < SCENARIO_TOL
    assert (ref.x - tight.x).abs().max() < X_TOL and (fast.x - tight.x).abs().max() < X_TOL


def test_fast_batched_through_changes():
    """Three scenarios as one batch across the changes at t = 5 and 10, every recorded signal.

    The fast solver's chunks share one reused output buffer, so a recorded signal that aliased it
    would hold the last chunk's values and fail here.
    """
    kw = dict(record="full", dt_out=0.05)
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
    for name in ("x", "e", "u", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm", "final_state"):
        a, b, c = getattr(fast, name), getattr(ref, name), getattr(tight, name)
        tol = SIGNAL_TOL * float(c.abs().max())
        assert (a - c).abs().max() < tol and (b - c).abs().max() < tol and (a - b).abs().max() < tol, name
    for k in range(2):
        assert (fast.q[k] - ref.q[k]).abs().max() < X_TOL
    assert (fast.state - ref.state).abs().max() < X_TOL
    assert (fast.V_hat[1] - ref.V_hat[1]).abs().max() < X_TOL


# -- batched equals looped; order; continuing a solve; dtype ----------------------------------
B = 3


def _batched_loop(memory="dynamic"):
    K, c_w = torch.tensor([15.0, 20.0, 25.0]), torch.tensor([0.75, 0.0, 0.5])
    ctrl = mt.BacksteppingMANN(2, **{**PAPER, "K": K, "c_w": c_w}, memory=memory, seed=1, batch_shape=(B,))
    changes = mt.ChangeSchedule([mt.Change(0.5, "scale", torch.tensor([20.0, 5.0, 2.0]))])
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(torch.tensor([0.1, 0.2, -0.1])), changes), ctrl


def _solo_loop(b, batched_ctrl, memory="dynamic"):
    w = {k: v[b] for k, v in batched_ctrl.weights_dict().items()}
    ctrl = mt.BacksteppingMANN(
        2, **{**PAPER, "K": [15.0, 20.0, 25.0][b], "c_w": [0.75, 0.0, 0.5][b]}, memory=memory, weights=w
    )
    changes = mt.ChangeSchedule([mt.Change(0.5, "scale", [20.0, 5.0, 2.0][b])])
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant([0.1, 0.2, -0.1][b]), changes)


@pytest.mark.slow  # batched == looped for dopri5 stays in the default suite
def test_batched_equals_looped_fixed_step():
    loop, ctrl = _batched_loop()
    x0 = torch.tensor([[0.0, 0.0], [0.05, -0.1], [0.1, 0.2]])
    kw = dict(method="rk4", step_size=2e-3, dt_out=0.01)
    tr = mt.simulate(loop, x0, (0.0, 0.6), **kw)
    for b in range(B):
        solo = mt.simulate(_solo_loop(b, ctrl), x0[b], (0.0, 0.6), **kw)
        assert (tr.x[:, b] - solo.x).abs().max() < BATCH_FIXED_TOL, b
        assert (tr.final_state[b] - solo.final_state).abs().max() < BATCH_FIXED_TOL
        assert (tr.u[:, b] - solo.u).abs().max() < BATCH_FIXED_TOL * 1e3  # u is K-amplified


@pytest.mark.parametrize("solver", SOLVERS)
def test_batched_equals_looped_dopri5_to_tolerance(solver):
    loop, ctrl = _batched_loop()
    kw = dict(rtol=1e-9, atol=1e-11, solver=solver)
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 0.7), **kw)
    for b in range(B):  # different (shared vs own) step sizes: agreement to the solver's tolerance scale
        solo = mt.simulate(_solo_loop(b, ctrl), torch.zeros(2), (0.0, 0.7), **kw)
        assert (tr.x[:, b] - solo.x).abs().max() < 1e-6


def _fitted_order(method, T, steps):
    """Slope of log |y_h - y_{h/2}| against log h (Richardson: no reference solution needed)."""

    def final(h):
        return mt.simulate(
            paper_loop(1, "mann"),
            torch.zeros(2),
            (0.0, T),
            method=method,
            step_size=h,
            dt_out=T,
            max_segment=None,
        ).final_state

    hs = [T / k for k in steps]
    ys = [final(h) for h in hs] + [final(hs[-1] / 2)]
    diffs = np.array([float((ys[i] - ys[i + 1]).abs().max()) for i in range(len(hs))])
    return np.polyfit(np.log(hs), np.log(diffs), 1)[0], diffs


@pytest.mark.slow  # the Euler order test stays in the default suite
def test_rk4_convergence_order():
    order, diffs = _fitted_order("rk4", 0.2, [128, 256, 512])
    assert 3.7 < order < 4.3, f"fitted order {order:.2f}, differences {diffs}"


def test_euler_convergence_order():
    order, diffs = _fitted_order("euler", 0.1, [256, 512, 1024])
    assert 0.9 < order < 1.1, f"fitted order {order:.2f}, differences {diffs}"


def test_continue_learning_from_final_state():
    """Two solves [0, 1] + [1, 2] with load_state in between equal one solve over [0, 2] (fixed step)."""
    kw = dict(method="rk4", step_size=2e-3, dt_out=0.1)
    full = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 1.0), **kw)
    loop = paper_loop(1, "mann")
    first = mt.simulate(loop, torch.zeros(2), (0.0, 0.5), **kw)
    loop.load_state(first.final_state)
    second = mt.simulate(loop, first.final_state[:2], (0.5, 1.0), **kw)
    assert (second.final_state - full.final_state).abs().max() < 1e-12
    W0 = paper_loop(1, "mann").controller.steps[0].W_hat  # the buffers hold the learned weights
    assert (loop.controller.steps[0].W_hat - W0).abs().max() > 1e-3


@pytest.mark.parametrize("solver", SOLVERS)
def test_float32_and_dtype_follow_inputs(solver):
    ctrl = mt.BacksteppingMANN(2, **PAPER, dtype=torch.float32)
    loop = mt.ClosedLoop(mt.paper_plant(dtype=torch.float32), ctrl, mt.Constant(0.1, dtype=torch.float32))
    tr = mt.simulate(
        loop, torch.zeros(2, dtype=torch.float32), (0.0, 0.5), rtol=1e-5, atol=1e-7, solver=solver
    )
    assert (
        tr.x.dtype == torch.float32 and tr.u.dtype == torch.float32 and tr.final_state.dtype == torch.float32
    )
    loop64 = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, **PAPER), mt.Constant(0.1)).double()
    assert loop64.initial_state(torch.zeros(2)).dtype == torch.float64
    assert mt.BacksteppingMANN(2).steps[0].W_hat.dtype == torch.float64  # the default


# -- failures ---------------------------------------------------------------------------------
def _runaway_loop(nan_above=None, gain=20.0):
    """x' = gain x + u: runs away from the controller's weak gain (an optional NaN above a level)."""

    def f(x):
        if nan_above is None:
            return gain * x[..., 0]
        return torch.where(x[..., 0] > nan_above, torch.full_like(x[..., 0], float("nan")), gain * x[..., 0])

    one = lambda x: 1 + 0 * x[..., 0]  # noqa: E731
    plant = mt.StrictFeedbackPlant([f], [one], [one])
    return mt.ClosedLoop(plant, mt.BacksteppingMANN(1, K=0.1, memory="off"), mt.Constant(0.1))


@pytest.mark.parametrize("solver", SOLVERS)
def test_divergence_names_time_and_component_and_keeps_the_partial_trajectory(solver):
    with pytest.raises(SimulationError, match=r"diverged: x\[0\] is .* first at t = ") as info:
        mt.simulate(_runaway_loop(), torch.tensor([0.5]), (0.0, 2.0), max_abs_state=1e3, solver=solver)
    err, traj = info.value, info.value.trajectory
    assert err.component == "x[0]" and 0.0 < err.t_bad < 2.0
    assert traj is not None and not traj.complete and torch.isfinite(traj.x).all()
    assert traj.x.shape[0] == traj.u.shape[0] == len(traj.t) and float(traj.t[-1]) < err.t_bad
    # the state at the last time recorded (the last good row), within the bound
    assert float(traj.x[-1, 0]) <= 1e3 and torch.equal(traj.final_state[..., :1], traj.x[-1])


def test_divergence_names_the_batch_element():
    loop = mt.ClosedLoop(
        _runaway_loop().plant,
        mt.BacksteppingMANN(1, K=torch.tensor([30.0, 0.1, 30.0]), memory="off"),
        mt.Constant(0.1),
    )
    with pytest.raises(SimulationError, match=r"x\[0\] of batch element \(1,\)"):
        mt.simulate(loop, torch.tensor([0.5]), (0.0, 2.0), max_abs_state=1e3, solver="fast")


@pytest.mark.parametrize("max_segment", [1.0, 0.01])
def test_fast_divergence_final_state_is_the_last_good_row(max_segment):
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


def test_fast_stops_a_divergence_within_max_segment():
    """The divergence check runs on each chunk of at most max_segment of output, with or without
    progress reports: a runaway over a 10 s horizon stops about 1 s after it passes max_abs_state."""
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


def test_initial_state_out_of_bounds():
    with pytest.raises(SimulationError, match=r"initial state .* at x\[1\]$") as info:
        mt.simulate(paper_loop(1), torch.tensor([0.0, float("nan")]), (0.0, 1.0))
    assert info.value.t_bad == 0.0 and info.value.trajectory is None
    # in a batch: the first bad entry's plant is named too
    x0 = torch.zeros(2, 20, 2)
    x0[1, 17, 0] = float("nan")
    x0[1, 18, 1] = float("inf")
    ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(2, 20))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1))
    with pytest.raises(SimulationError, match=r"initial state .* at x\[0\] of batch element \(1, 17\)$"):
        mt.simulate(loop, x0, (0.0, 1.0))


@pytest.mark.parametrize("solver", SOLVERS)
def test_non_finite_derivative_names_time_and_component(solver):
    """The plant returns NaN once x_1 passes 50: both solvers name the derivative's component, the
    time of the failing stage and the last time the state was finite (not torchdiffeq's 'underflow
    in dt' or a bare 'non-finite error estimate')."""
    with pytest.raises(SimulationError, match=r"derivative of x\[0\] became non-finite at t = ") as info:
        mt.simulate(_runaway_loop(nan_above=50.0), torch.tensor([0.5]), (0.0, 2.0), solver=solver)
    err, traj = info.value, info.value.trajectory
    assert err.component == "x[0]" and err.t_interval[0] <= err.t_bad <= err.t_interval[1]
    assert traj.nfe > 50 and float(traj.x[-1, 0]) <= 50.0  # the failed interval's evaluations are counted


class _Sinc(mt.Reference):
    """``y_d = 0.1 sin(t) / t``, written as a user would: 0/0 at t = 0."""

    def derivatives(self, t, order):
        t = torch.as_tensor(t, dtype=torch.float64)
        y = 0.1 * torch.sin(t) / t
        return torch.stack([y] + [0 * y] * order, -1)


@pytest.mark.parametrize("solver", SOLVERS)
def test_a_derivative_nan_at_the_start_is_named_at_the_start(solver):
    """torchdiffeq's later evaluations of a failed start are at t = nan: the report is the segment's
    first evaluation (u, so x[1]'s derivative, at t = 0), as the fast solver's."""
    loop = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2), _Sinc())
    with pytest.raises(SimulationError, match=r"derivative of x\[1\] became non-finite at t = 0 s") as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 0.5), solver=solver)
    assert info.value.t_bad == 0.0 and info.value.component == "x[1]"


@pytest.mark.parametrize("solver", SOLVERS)
def test_evaluation_budget_stops_a_crawling_solve(solver):
    """max_nfe turns a solve that would crawl on into a SimulationError that keeps what was solved."""
    loop = paper_loop(1)
    with pytest.raises(SimulationError, match="max_nfe") as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 5.0), max_nfe=400, solver=solver, max_segment=0.1)
    traj = info.value.trajectory
    assert traj is not None and not traj.complete and float(traj.t[-1]) > 0
    assert info.value.t_interval[0] == float(traj.t[-1])  # the failure is placed after the last row kept
    assert 400 - 6 <= traj.nfe <= 400  # every evaluation counted, the budget never exceeded
    # many short segments (each starts with its own f0): the budget still holds
    with pytest.raises(SimulationError, match="max_nfe") as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 1.0), max_nfe=150, solver=solver, max_segment=0.01)
    assert 150 - 6 <= info.value.trajectory.nfe <= 150


@pytest.mark.parametrize("solver", SOLVERS)
def test_wall_clock_budget_stops_a_runaway(solver):
    """A x1e6 change makes the solver crawl (steps of 1e-7 s): max_wall_s stops it within the budget."""
    changes = mt.ChangeSchedule([mt.Change(0.2, "scale", 1e6)])
    loop = paper_loop(changes)
    with pytest.raises(SimulationError, match="max_wall_s=2") as info:
        mt.simulate(
            loop, torch.zeros(2), (0.0, 2.0), solver=solver, max_wall_s=2.0, max_nfe=None, max_abs_state=1e300
        )
    traj = info.value.trajectory
    assert traj is not None and float(traj.t[-1]) >= 0.2 - 1e-12 and traj.solve_time_s < 10.0


@pytest.mark.parametrize("solver", SOLVERS)
def test_recorder_and_progress_errors_keep_their_type(solver):
    """An error raised by the user's progress callback or by a reference on the recorder's inputs is
    not turned into a solver failure."""

    def broken(t, t_end):
        raise KeyError("progress bug")

    with pytest.raises(KeyError, match="progress bug"):
        mt.simulate(paper_loop(1), torch.zeros(2), (0.0, 1.0), solver=solver, progress=broken)

    class OnlySolverTimes(mt.Constant):
        time_invariant = False

        def derivatives(self, t, order):
            if isinstance(t, torch.Tensor) and t.dim() > 0 and t.numel() > 1:  # the recorder's output times
                raise ValueError("recorder bug")
            return super().derivatives(t, order)

    loop = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2), OnlySolverTimes(0.1))
    with pytest.raises(ValueError, match="recorder bug"):
        mt.simulate(loop, torch.zeros(2), (0.0, 1.0), solver=solver)


def test_divergence_raises_with_partial_trajectory():
    """f_1 = x^3 jumps by 1e6 at t = 0.3: the state blows up; what was solved before is kept."""
    plant = mt.StrictFeedbackPlant(
        [lambda x: x[..., 0] ** 3 + 1.0], [lambda x: 1 + 0 * x[..., 0]], [lambda x: 1 + 0 * x[..., 0]]
    )
    ctrl = mt.BacksteppingMANN(1, K=1.0, memory="off")
    changes = mt.ChangeSchedule([mt.Change(0.3, "scale", 1e6)])
    loop = mt.ClosedLoop(plant, ctrl, mt.Constant(0.1), changes)
    with pytest.raises(SimulationError) as info:
        mt.simulate(loop, torch.tensor([0.5]), (0.0, 2.0), max_abs_state=1e6)
    err = info.value
    traj = err.trajectory
    assert traj is not None and not traj.complete
    assert float(traj.t[-1]) >= 0.3 - 1e-12  # everything up to the change is kept
    if err.t_bad is not None:
        assert err.t_bad > float(traj.t[-1])
        assert err.component == "x[0]"
    else:
        assert err.t_interval[0] >= 0.3 - 1e-12
    assert torch.isfinite(traj.x).all()


def test_nonfinite_state_names_time_and_component():
    """A plant that returns NaN after t = 0.5 (a change to +inf * 0) is caught at the first bad output."""
    plant = mt.paper_plant(1)
    ctrl = mt.BacksteppingMANN(1, memory="off")
    changes = mt.ChangeSchedule([mt.Change(0.5, "shift", 1e12)])
    loop = mt.ClosedLoop(plant, ctrl, mt.Constant(0.1), changes)
    with pytest.raises(SimulationError, match=r"x\[0\]|solver failed") as info:
        mt.simulate(loop, torch.zeros(1), (0.0, 1.0), method="rk4", step_size=0.01, max_abs_state=1e3)
    assert info.value.t_bad is not None and 0.5 < info.value.t_bad <= 1.0
    assert info.value.component == "x[0]"
    assert float(info.value.trajectory.t[-1]) < info.value.t_bad


def _small_groups(monkeypatch, size=16):
    """``STEP_GROUP`` at ``size`` plants, where the solver and ``simulate`` read it."""
    from mann_torch.solve import dopri5, simulate

    monkeypatch.setattr(dopri5, "STEP_GROUP", size)
    monkeypatch.setattr(simulate, "STEP_GROUP", size)


def test_a_step_per_group_through_simulate_and_its_config_error(monkeypatch):
    """``step_control="per_group"`` at 40 plants in groups of at most 16: the recorded signals within
    the tolerance of the shared step's, recorded as the step control used; plants whose gains differ
    cannot be cut into groups: a ConfigError naming step_control before anything is solved."""
    _small_groups(monkeypatch)
    ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(40,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), mt.paper_scenario(1))
    kw = dict(solver="fast", record="minimal", rtol=1e-8, atol=1e-10)
    grouped = mt.simulate(loop, torch.zeros(2), (0.0, 6.0), step_control="per_group", **kw)
    shared = mt.simulate(loop, torch.zeros(2), (0.0, 6.0), **kw)
    assert grouped.solver["step_control"] == "per_group" and grouped.e.shape == shared.e.shape
    gap = float((grouped.e - shared.e).abs().max())
    assert 0.0 < gap < 1e-6  # other steps, the same solution to the tolerance
    K = torch.linspace(5.0, 50.0, 40, dtype=torch.float64)
    mixed = mt.ClosedLoop(
        mt.paper_plant(), mt.BacksteppingMANN(2, seed=0, K=K, batch_shape=(40,)), mt.Constant(0.1)
    )
    with pytest.raises(ConfigError, match="per_plant") as info:
        mt.simulate(mixed, torch.zeros(2), (0.0, 1.0), step_control="per_group", **kw)
    assert info.value.key == "step_control"


@pytest.mark.slow
def test_a_step_per_group_compiled_for_real_gives_the_eager_solution(monkeypatch):
    """compile=True with a step per group (groups of 13, 13 and 14 plants, each one graph of its
    width, compiled for real): the eager per-group trajectory to rounding."""
    _small_groups(monkeypatch)
    ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(40,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Sinusoid(0.1, 1.0), mt.paper_scenario(1))
    kw = dict(solver="fast", record="minimal", step_control="per_group")
    comp = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), compile=True, **kw)
    eager = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), **kw)
    assert comp.nfe == eager.nfe
    assert float((comp.e - eager.e).abs().max()) <= 1e-12 * float(eager.e.abs().max())


def test_select_takes_batch_elements_and_names_the_batch_for_a_bad_index():
    batched = mt.simulate(paper_loop(1), torch.zeros(3, 2), (0.0, 0.05))
    one = batched.select(1)
    assert one.batch_shape == () and torch.equal(one.x, batched.x[:, 1])
    assert batched.select(-1).batch_shape == () and batched.select(slice(0, 2)).batch_shape == (2,)
    with pytest.raises(
        IndexError, match=r"select: index 3 of batch dimension 0 is out of range for the batch shape \(3,\)"
    ):
        batched.select(3)
    solo = mt.simulate(paper_loop(1), torch.zeros(2), (0.0, 0.05))
    with pytest.raises(
        IndexError, match=r"select: expected at most 0 indices \(the batch shape \(\)\), got 1"
    ):
        solo.select(0)

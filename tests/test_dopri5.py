"""The fast Dormand--Prince solver (mann_torch.solve.dopri5) against torchdiffeq and closed forms."""

import itertools
import math
import time

import pytest
import torch
from helpers import ROOT, paper_loop
from torchdiffeq import odeint

import mann_torch as mt
from mann_torch.closed_loop import IntervalField
from mann_torch.solve.dopri5 import BATCH_LAST_MIN, BudgetExceeded, NonFiniteStep, dopri5, uses_batch_last

STEP_FOR_STEP_TOL = 1e-12  # same steps, stages summed in another order: rounding only
RTOL, ATOL = 1e-8, 1e-10


class _Counted(torch.nn.Module):
    def __init__(self, f):
        super().__init__()
        self.f, self.calls = f, 0

    def forward(self, t, y):
        self.calls += 1
        return self.f(t, y)


def _paper_field(batch=()):
    loop = paper_loop(1, "mann") if not batch else paper_loop(1, "mann", seed=3, batch_shape=batch)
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
    assert sol.y.shape == ref.shape == (41, *batch, loop.state_size)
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


def test_dopri5_error_follows_the_tolerance():
    """A 5th-order method with error control: the global error of y' = -y + sin t falls with the
    tolerance, by at least a factor of 30 over 3 decades (tolerance proportionality)."""

    def f(t, y):
        return -y + torch.sin(t)

    t = torch.linspace(0.0, 5.0, 11)
    exact = 0.5 * (torch.sin(t) - torch.cos(t)) + 1.5 * torch.exp(-t)
    errs = [
        float((dopri5(f, torch.ones(1), t, rtol=tol, atol=tol).y[:, 0] - exact).abs().max())
        for tol in (1e-5, 1e-8)
    ]
    assert errs[1] < errs[0] / 30 and errs[1] < 1e-7


def test_dopri5_bad_inputs():
    f = lambda t, y: -y  # noqa: E731
    with pytest.raises(ValueError, match="increasing"):
        dopri5(f, torch.ones(2), torch.tensor([0.0, 1.0, 0.5]))
    with pytest.raises(ValueError, match="differentiable"):
        dopri5(f, torch.ones(2, requires_grad=True), torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="out must be"):
        dopri5(f, torch.ones(2), torch.tensor([0.0, 1.0]), out=torch.empty(3, 2))
    sol = dopri5(f, torch.ones(2), torch.tensor([0.0, 1.0]))
    assert math.isclose(float(sol.y[-1, 0]), math.exp(-1.0), rel_tol=1e-6)


@pytest.mark.parametrize("batch", [(), (3,), (40,)])
def test_dopri5_names_the_first_non_finite_stage_entry(batch):
    """A derivative that turns NaN in one component (of one batch element) past a time: the failure
    names that component, that batch element and a stage time within the failing step -- in the
    batch-first and the batch-last layouts."""

    class Field:
        def __call__(self, t, y):
            out = -0.1 * y
            if float(t) > 0.37:
                out = out.clone()
                out.view(-1, 4)[-1, 2] = float("nan")  # the last batch element's component 2
            return out

        def batch_last(self, t, yT, out=None):  # (D, B) columns
            res = self(t, yT.t()).t()
            return res if out is None else out.copy_(res)

    y0 = torch.ones((*batch, 4))
    with pytest.raises(NonFiniteStep) as info:
        dopri5(Field(), y0, torch.linspace(0.0, 1.0, 11), first_step=0.05)
    exc = info.value
    B = math.prod(batch)
    assert exc.what == "derivative" and exc.component == 2 and exc.batch_index == B - 1
    assert exc.t_step <= 0.37 < exc.t < 1.0 and exc.nfe > 2
    assert uses_batch_last(Field(), y0.shape) == (B >= BATCH_LAST_MIN)  # both layouts are exercised


def test_dopri5_evaluation_budget():
    """max_nfe counts every evaluation (the first ones too) and stops before a step that would exceed it."""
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
        assert info.value.kind == "nfe"
    assert dopri5(f, y0, t, rtol=1e-10, atol=1e-12, max_nfe=full.nfe).nfe == full.nfe


def test_dopri5_wall_clock_deadline():
    """A deadline stops the solve before the next step once it has passed; one in the future stops nothing."""

    def slow(t, y):
        time.sleep(0.002)
        return -y

    y0, t = torch.ones(2), torch.linspace(0.0, 50.0, 11)
    start = time.perf_counter()
    with pytest.raises(BudgetExceeded) as info:
        dopri5(slow, y0, t, rtol=1e-10, atol=1e-12, deadline=start + 0.05)
    assert info.value.kind == "wall" and 0.05 <= time.perf_counter() - start < 1.0
    assert dopri5(lambda tt, y: -y, y0, t, deadline=time.perf_counter() + 60).y.shape == (11, 2)


@pytest.mark.parametrize("batch, chunk", [((), 1), ((), 4), ((40,), 3), ((40,), 64)])
def test_dopri5_streams_the_rows_of_a_full_solve(batch, chunk):
    """With emit, the chunks are the rows of the solve that keeps them all (same steps), in order;
    the batch-last layout (B = 40 with a batch_last field) included."""
    A = torch.tensor([[0.0, 1.0, 0.0], [-4.0, -0.3, 0.5], [0.1, 0.0, -1.0]])

    class Field:
        def __call__(self, t, y):
            return y @ A.T + torch.sin(t)

        def batch_last(self, t, yT, out=None):  # (D, B) columns
            return torch.add(A @ yT, torch.sin(t), out=out)

    y0 = torch.randn((*batch, 3), generator=torch.Generator().manual_seed(0))
    t = torch.linspace(0.0, 3.0, 23)
    full = dopri5(Field(), y0, t, rtol=1e-9, atol=1e-11)
    got, starts = [], []

    def emit(j, rows):
        assert rows.shape[1:] == y0.shape and len(rows) <= chunk
        starts.append(j)
        got.append(rows.clone())

    sol = dopri5(Field(), y0, t, rtol=1e-9, atol=1e-11, emit=emit, chunk=chunk)
    Y = torch.cat(got)
    assert starts == list(range(0, len(t), chunk)) and len(Y) == len(t)
    assert (sol.nfe, sol.n_accepted, sol.n_rejected) == (full.nfe, full.n_accepted, full.n_rejected)
    assert (Y - full.y).abs().max() <= 1e-13 * full.y.abs().max()
    assert torch.equal(sol.y[-1], got[-1][-1]) and not sol.stopped


def test_dopri5_emit_stops_and_flushes_before_a_failure():
    f = lambda t, y: -y  # noqa: E731
    y0, t = torch.ones(2), torch.linspace(0.0, 10.0, 101)
    seen = []
    sol = dopri5(f, y0, t, emit=lambda j, rows: seen.append(j) or j >= 20, chunk=10)
    assert sol.stopped and seen == [0, 10, 20] and sol.nfe < dopri5(f, y0, t).nfe
    assert sol.nfe == 2 + 6 * (sol.n_accepted + sol.n_rejected)  # the steps are counted once
    # a stop asked for at the last chunk stops nothing
    assert not dopri5(f, y0, t, emit=lambda j, rows: j >= 100, chunk=10).stopped
    # a budget that runs out mid-solve: the rows solved before it still reach emit
    seen.clear()
    with pytest.raises(BudgetExceeded):
        dopri5(f, y0, t, max_nfe=30, emit=lambda j, rows: seen.append((j, len(rows))), chunk=10)
    assert seen == [(0, 5)]  # half a chunk: handed over when the budget ran out, not lost
    # an error raised inside emit is not followed by another call of emit
    calls = []

    def broken(j, rows):
        calls.append(j)
        raise ValueError("emit bug")

    with pytest.raises(ValueError, match="emit bug"):
        dopri5(f, y0, t, emit=broken, chunk=10)
    assert calls == [0]
    with pytest.raises(ValueError, match="chunk"):
        dopri5(f, y0, t, emit=lambda *a: None, chunk=0)
    with pytest.raises(ValueError, match="out must be"):  # with emit, out holds chunk rows
        dopri5(f, y0, t, emit=lambda *a: None, chunk=10, out=torch.empty(101, 2))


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


@pytest.mark.slow
def test_compiled_step_reproduces_eager_and_torchdiffeq():
    """compile=True below 32 plants: one torch.compile'd graph per step, against eager and torchdiffeq."""
    loop = mt.ClosedLoop(
        mt.paper_plant(1),
        mt.BacksteppingMANN(1, N=2, batch_shape=(2,)),
        mt.Constant(0.1),
        mt.ChangeSchedule([mt.Change(0.5, "scale", 20.0)]),
    )
    comp = mt.simulate(loop, torch.zeros(1), (0.0, 1.0), solver="fast", compile=True)
    eager = mt.simulate(loop, torch.zeros(1), (0.0, 1.0), solver="fast")
    ref = mt.simulate(loop, torch.zeros(1), (0.0, 1.0))
    assert comp.solver["rhs"] == "stacked" and comp.solver["layout"] == "batch-first"
    assert comp.nfe == eager.nfe == ref.nfe
    assert (comp.x - eager.x).abs().max() < STEP_FOR_STEP_TOL
    assert (comp.x - ref.x).abs().max() < STEP_FOR_STEP_TOL


def test_dopri5_a_non_finite_or_overflowing_first_derivative_is_named():
    """A first derivative of 1e300 (constants.c_w = 1e300) made the step-size selection divide by
    zero: 'the solver failed (ZeroDivisionError: float division by zero)', no component. A non-finite
    one is now a NonFiniteStep naming its entry; a finite one too large to step says so."""
    t = torch.linspace(0.0, 1.0, 3)
    y0 = torch.zeros(3)

    def f(t, y):
        out = torch.zeros_like(y)
        out[1] = math.inf
        return out

    with pytest.raises(NonFiniteStep) as info:
        dopri5(f, y0, t)
    assert info.value.what == "derivative" and info.value.component == 1 and info.value.t == 0.0
    with pytest.raises(RuntimeError, match="step size underflow at t = 0: the derivative is too large"):
        dopri5(lambda t, y: torch.full_like(y, 1e300), torch.ones(3), t)


def test_simulate_names_the_component_whose_first_derivative_overflows():
    from mann_torch.runner.builders import build_loop
    from mann_torch.runner.config import load_config

    sets = ["horizon=0.3", "changes=[]", "paper=null", "controllers={mann: {memory: dynamic}}"]
    cfg = load_config(ROOT / "configs" / "scenario1.yaml", [*sets, "constants.c_w=1e300"])
    loop, x0 = build_loop(cfg, "mann")
    with pytest.raises(mt.SimulationError) as info:
        mt.simulate(loop, x0, (0.0, 0.3), solver="fast")
    assert "ZeroDivisionError" not in str(info.value), str(info.value)


# ------------------------------------------------------------------ a step per plant
def _gain_loops(B, *, N=2, reference=None, noise=False, changes=None):
    """B unbatched closed loops whose gains differ (so their solo solves take different steps)."""
    from mann_torch.noise import BandLimitedNoise

    loops = []
    for b in range(B):
        ctrl = mt.BacksteppingMANN(
            2, N=N, n_s=1, K=5.0 + 3.0 * (b % 16), C_w=(5.0, 10.0, 20.0, 40.0)[b % 4], seed=b
        )
        noise_b = BandLimitedNoise(1e-4, 5.0, seed=b, n=2, n_terms=4) if noise else None
        loops.append(
            mt.ClosedLoop(
                mt.paper_plant(2),
                ctrl,
                reference or mt.Constant(0.1),
                changes or mt.paper_scenario(1),
                noise=noise_b,
            )
        )
    return loops


def _solo_and_batch(loops, t, solo_every=1, **kw):
    """The per-plant solve of the loops stacked, and every ``solo_every``-th loop's solo dopri5 solve
    (shared step), as ``(index, solution)``."""
    from mann_torch.runner.batching import stack_loops
    from mann_torch.solve.stacked import StackedField

    torch.set_num_threads(1)  # small products: no threads to wait for on a busy machine (restored after)

    def field(loop, batch):
        iv = loop.changes.intervals(0.0, float(t[-1]), 2)[0]
        return StackedField(loop, iv.scale, iv.offset, batch)

    x0 = torch.zeros(2)
    batched, bx = stack_loops(loops, [x0] * len(loops))
    y0 = batched.initial_state(bx)
    f = field(batched, y0.shape[:-1])
    sol = dopri5(f, y0, t, rtol=RTOL, atol=ATOL, step_control="per_plant", **kw)
    solos = [
        (b, dopri5(field(lp, ()), lp.initial_state(x0), t, rtol=RTOL, atol=ATOL))
        for b, lp in enumerate(loops)
        if b % solo_every == 0
    ]
    return f, sol, solos


@pytest.mark.parametrize("B, chunk", [(3, None), (40, 5), (70, 3)])
def test_per_plant_steps_give_each_plant_its_solo_solve(B, chunk):
    """step_control="per_plant": each plant's rows and its own step counts are those of its solve
    alone (the shared step's depend on the batch mates) -- batch-first (3), batch-last (40) and
    batch-last with the waiting plants left out (70), the output streamed in small chunks."""
    t = torch.linspace(0.0, 0.15, 16)
    rows = []
    kw = {} if chunk is None else dict(emit=lambda j, r: rows.append(r.clone()), chunk=chunk)
    f, sol, solos = _solo_and_batch(_gain_loops(B), t, solo_every=max(1, B // 6), **kw)
    Y = sol.y if chunk is None else torch.cat(rows)
    assert Y.shape == (len(t), B, f.D)
    own = sol.plant_own_evaluations
    assert sol.nfe == int(own.max()) or chunk is not None  # a chunk may wait for its slowest plant
    for b, solo in solos:
        assert int(own[b]) == solo.nfe, b
        assert (Y[:, b] - solo.y).abs().max() <= STEP_FOR_STEP_TOL * solo.y.abs().max(), b
    shared = dopri5(f, sol.y[0] if chunk is None else rows[0][0], t, rtol=RTOL, atol=ATOL)
    assert any((shared.y[:, b] - solo.y).abs().max() > 1e-12 for b, solo in solos)
    if B >= 64:  # the plants that waited were left out of some evaluations
        assert sol.plant_evaluations < sol.nfe * B


def test_per_plant_steps_with_a_time_varying_reference_and_noise():
    """Per-plant times reach the reference and the noise: a sinusoidal reference and each plant's own
    noise draw (noise differs per plant: every plant is evaluated, the waiting ones with a zero step)."""
    loops = _gain_loops(34, reference=mt.Sinusoid(0.1, 2.0), noise=True)[::11]  # 4 plants, batch-first
    t = torch.linspace(0.0, 0.1, 11)
    f, sol, solos = _solo_and_batch(loops, t)
    assert not f.selectable and not f.time_invariant
    for b, solo in solos:
        assert (sol.y[:, b] - solo.y).abs().max() <= STEP_FOR_STEP_TOL * solo.y.abs().max(), b


def test_per_plant_steps_of_an_unbatched_state_and_a_two_dim_batch():
    A = torch.tensor([[[0.0, 1.0], [-4.0, -0.2]], [[-1.0, 0.0], [0.0, -3.0]], [[0.0, 2.0], [-9.0, -1.0]]])
    A = torch.stack([A, 2 * A])  # (2, 3, 2, 2): six linear systems
    y0 = torch.tensor([1.0, -0.5]).expand(2, 3, 2)
    t = torch.linspace(0.0, 2.0, 21)
    f = lambda t, y: (A @ y.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    sol = dopri5(f, y0, t, rtol=1e-10, atol=1e-12, step_control="per_plant")
    exact = torch.stack([(torch.linalg.matrix_exp(A * tk) @ y0.unsqueeze(-1)).squeeze(-1) for tk in t])
    assert sol.y.shape == (21, 2, 3, 2) and (sol.y - exact).abs().max() < 1e-8
    assert sol.plant_accepted.shape == (2, 3)
    for i in range(2):
        for k in range(3):
            alone = dopri5(lambda t, y, M=A[i, k]: M @ y, y0[i, k], t, rtol=1e-10, atol=1e-12)
            assert (sol.y[:, i, k] - alone.y).abs().max() < STEP_FOR_STEP_TOL
            assert int(sol.plant_own_evaluations[i, k]) == alone.nfe
    one = dopri5(lambda t, y: A[0, 0] @ y, y0[0, 0], t, step_control="per_plant")  # unbatched: as shared
    plain = dopri5(lambda t, y: A[0, 0] @ y, y0[0, 0], t)
    assert torch.equal(one.y, plain.y) and one.plant_accepted is None and one.plant_own_evaluations is None


def test_per_plant_failures_name_the_plant_and_bad_options_are_refused():
    class Field:
        def __call__(self, t, y):
            out = -0.1 * y
            if float(t.max()) > 0.37:
                out = out.clone()
                out[2, 1] = float("nan")  # plant 2, component 1
            return out

    with pytest.raises(NonFiniteStep) as info:
        dopri5(
            Field(), torch.ones(4, 3), torch.linspace(0.0, 1.0, 11), first_step=0.05, step_control="per_plant"
        )
    assert info.value.batch_index == 2 and info.value.component == 1 and info.value.what == "derivative"
    assert "plant 2" in str(info.value)
    with pytest.raises(ValueError, match="step_control"):
        dopri5(lambda t, y: -y, torch.ones(2, 2), torch.tensor([0.0, 1.0]), step_control="each")
    loop = paper_loop(1, "mann", seed=0)
    with pytest.raises(mt.ConfigError, match="step_control"):
        mt.simulate(loop, torch.zeros(2), (0.0, 0.1), step_control="each")
    with pytest.raises(mt.ConfigError, match="solver='fast'"):
        mt.simulate(loop, torch.zeros(2), (0.0, 0.1), step_control="per_plant")
    with pytest.raises(BudgetExceeded):
        dopri5(
            lambda t, y: -y,
            torch.ones(3, 2),
            torch.linspace(0.0, 5.0, 6),
            max_nfe=20,
            step_control="per_plant",
        )


def test_simulate_per_plant_equals_each_plants_solo_run():
    """simulate(step_control="per_plant") over change times: each point of a heterogeneous batch is its
    solo run, to rounding (the recorded signals too)."""
    from mann_torch.runner.batching import stack_loops

    torch.set_num_threads(1)
    loops = _gain_loops(40, changes=mt.ChangeSchedule([mt.Change(0.1, "scale", 20.0)]))[::13]  # 4 plants
    kw = dict(solver="fast", record="minimal", max_segment=0.05)
    batched, x0 = stack_loops(loops, [torch.zeros(2)] * len(loops))
    tr = mt.simulate(batched, x0, (0.0, 0.2), step_control="per_plant", **kw)
    assert tr.solver["step_control"] == "per_plant"
    for b, lp in enumerate(loops):
        solo = mt.simulate(lp, torch.zeros(2), (0.0, 0.2), **kw)
        assert (tr.e[:, b] - solo.e).abs().max() <= 1e-11 * solo.e.abs().max().clamp_min(1e-3), b


@pytest.mark.parametrize("B", [3, 40])
def test_per_plant_steps_around_the_compiled_field(B, monkeypatch):
    """compile=True with a step per plant: the field compiled (here: torch.compile replaced by the
    function itself, the public hook every compile goes through), the steps eager and the whole
    batch evaluated -- the same solution as eagerly."""
    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "compiled", lambda fn, dynamic=None, fullgraph=False: fn)
    t = torch.linspace(0.0, 0.1, 11)
    f, eager, _ = _solo_and_batch(_gain_loops(B), t, solo_every=B)
    comp = dopri5(f, eager.y[0], t, rtol=RTOL, atol=ATOL, step_control="per_plant", compile=True)
    assert (comp.y - eager.y).abs().max() <= STEP_FOR_STEP_TOL * eager.y.abs().max()
    assert torch.equal(comp.plant_accepted, eager.plant_accepted)
    assert comp.plant_evaluations == comp.nfe * B  # nobody left out: the compiled graph has one shape


def test_compile_cache_travels_to_another_cache_dir(tmp_path, monkeypatch):
    """compile_cache / load_compile_cache: one node's inductor cache files, as bytes, unpacked into
    another node's (empty) cache dir; files there already are kept; a path out of the dir is refused."""
    import io
    import tarfile

    from mann_torch.solve import dopri5 as d5

    src, dst = tmp_path / "a", tmp_path / "b"
    (src / "fxgraph" / "x").mkdir(parents=True)
    (src / "fxgraph" / "x" / "graph").write_bytes(b"compiled")
    (src / "locks").mkdir()
    (src / "locks" / "l").write_bytes(b"")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(src))
    blob = d5.compile_cache()
    assert blob
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(dst))
    assert d5.compile_cache() is None and not d5.load_compile_cache(None)
    (dst / "fxgraph" / "x").mkdir(parents=True)
    assert d5.load_compile_cache(blob)
    assert (dst / "fxgraph" / "x" / "graph").read_bytes() == b"compiled" and not (dst / "locks").exists()
    (dst / "fxgraph" / "x" / "graph").write_bytes(b"mine")
    d5.load_compile_cache(blob)
    assert (dst / "fxgraph" / "x" / "graph").read_bytes() == b"mine"  # kept
    bad = io.BytesIO()
    with tarfile.open(fileobj=bad, mode="w:gz") as tar:
        info = tarfile.TarInfo("../escape")
        tar.addfile(info, io.BytesIO(b""))
    with pytest.raises(ValueError, match="not a cache file"):
        d5.load_compile_cache(bad.getvalue())


class _CutField:
    """``y' = A y + sin(t) b`` per plant (``D = 4``) on ``(D, W)`` columns, a field the compiled
    batch-last step may cut into chunks (``chunks``, as ``StackedField.chunks``); with ``bad``, a
    plant whose component 2 is above 10 past ``t = 0.37`` gets a NaN there."""

    cut = True
    A = torch.tensor(
        [[-1.0, 0.5, 0, 0], [-0.5, -1.0, 0, 0], [0, 0.3, -2.0, 0], [0.1, 0, 0, -0.5]], dtype=torch.float64
    )
    b = torch.tensor([[0.0], [1.0], [0.0], [0.2]], dtype=torch.float64)

    def __init__(self, bad: bool = False, B: int = 0):
        self.bad, self.selected, self.B = bad, [], B

    def __call__(self, t, y):
        return self.batch_last(t, y.reshape(-1, 4).t()).t().reshape(y.shape)

    def batch_last(self, t, yT, out=None):
        res = self.A @ yT + torch.sin(t) * self.b
        if self.bad:
            hit = (yT > 10.0) & (t > 0.37) & (torch.arange(4)[:, None] == 2)
            res = torch.where(hit, float("nan"), res)
        return res if out is None else out.copy_(res)

    def chunks(self, width, balanced=False):
        if not self.cut:
            return None
        B, fields = self.B, {}
        count = -(-B // width)
        bounds = [B * i // count for i in range(count + 1)] if balanced else [*range(0, B, width), B]
        for a, b in itertools.pairwise(bounds):
            if b - a not in fields:
                self.selected.append(b - a)
                fields[b - a] = _CutField(self.bad)
        return [(a, b, fields[b - a]) for a, b in itertools.pairwise(bounds)]


def _chunked(monkeypatch, width):
    """torch.compile replaced by the function itself (the public hook every compile goes through),
    chunks of ``width`` columns, and a count of the chunk graphs' calls."""
    from mann_torch.solve import dopri5 as d5

    calls = []
    step = d5._step_columns
    monkeypatch.setattr(d5, "compiled", lambda fn, dynamic=None, fullgraph=False: fn)
    monkeypatch.setattr(d5, "STEP_CHUNK", width)
    monkeypatch.setattr(d5, "_step_columns", lambda *a: calls.append(a[3].shape[1]) or step(*a))
    return calls


@pytest.mark.parametrize("B", [40, 70])
def test_compiled_batch_last_steps_in_chunks_give_the_eager_solution(B, monkeypatch):
    """compile=True in the batch-last layout: each step one graph per chunk of columns, each writing
    its y1, dense-output coefficients and K_7; the same steps, dense output and solution as eagerly."""
    t = torch.linspace(0.0, 2.0, 41, dtype=torch.float64)  # output times inside most steps: dense output
    y0 = torch.linspace(-1.0, 1.0, 4 * B, dtype=torch.float64).reshape(B, 4)
    kw = dict(rtol=RTOL, atol=ATOL, first_step=0.5)  # too big a first step: rejected steps too
    eager = dopri5(_CutField(B=B), y0, t, **kw)
    calls = _chunked(monkeypatch, 16)
    field = _CutField(B=B)
    comp = dopri5(field, y0, t, compile=True, **kw)
    widths = [16] * (B // 16) + [B % 16]
    steps = comp.n_accepted + comp.n_rejected
    assert field.selected == [16, B % 16]  # one chunk field per width
    assert calls == widths * steps and eager.n_rejected > 0  # every step, rejected ones too, in chunks
    assert (comp.nfe, comp.n_accepted, comp.n_rejected) == (eager.nfe, eager.n_accepted, eager.n_rejected)
    assert (comp.y - eager.y).abs().max() <= STEP_FOR_STEP_TOL * eager.y.abs().max()


def test_compiled_chunks_name_a_non_finite_entry_and_leave_uncut_fields_whole(monkeypatch):
    """A NaN in one plant's derivative, in the second chunk: the failure names its component and
    plant, as eagerly. A field that cannot be cut (``chunks`` gives None) is solved whole."""
    B, t = 40, torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    y0 = torch.ones(B, 4, dtype=torch.float64)
    y0[21, 2] = 50.0
    calls = _chunked(monkeypatch, 16)
    with pytest.raises(NonFiniteStep) as info:
        dopri5(_CutField(bad=True, B=B), y0, t, first_step=0.05, compile=True)
    exc = info.value
    assert calls and exc.what == "derivative" and exc.component == 2 and exc.batch_index == 21
    assert exc.t_step <= 0.37 < exc.t < 1.0
    calls.clear()
    whole = _CutField(B=B)
    whole.cut = False
    comp = dopri5(whole, y0, t, rtol=RTOL, atol=ATOL, compile=True)
    eager = dopri5(_CutField(B=B), y0, t, rtol=RTOL, atol=ATOL)
    assert calls == [] and whole.selected == [] and (comp.y - eager.y).abs().max() <= STEP_FOR_STEP_TOL


def _paper_columns(B, K=20.0):
    """The paper's closed loop (sinusoidal reference) at ``B`` plants with seeded weights, as a
    ``StackedField`` and its initial state."""
    from mann_torch.solve.stacked import StackedField

    ctrl = mt.BacksteppingMANN(2, seed=0, K=K, batch_shape=(B,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Sinusoid(0.1, 1.0))
    ones = torch.ones(2, dtype=torch.float64)
    return StackedField(loop, ones, ones * 0, (B,)), loop.initial_state(torch.zeros(2))


def _streamed(**kw):
    """``dopri5`` with ``emit``: the blocks it handed on, ``[(j, rows)]``, and the solution."""
    got = []
    try:
        sol = dopri5(emit=lambda j, rows: got.append((j, rows.clone())) and False, **kw)
    except NonFiniteStep as exc:
        return got, exc
    return got, sol


@pytest.mark.parametrize("chunk", [None, 1, 4, 64])
def test_a_step_per_group_is_each_groups_solve_alone(chunk, monkeypatch):
    """step_control='per_group' at 40 plants in groups of at most 16 (13, 13 and 14 plants): each
    group's rows are its own shared-step solve alone, to rounding, whether kept whole or streamed
    in blocks of any size (one row; steps that span several blocks), in time order; the counts are
    the groups' own."""
    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_GROUP", 16)
    field, y0 = _paper_columns(40)
    t = torch.linspace(0.0, 0.2, 41, dtype=torch.float64)
    parts = field.chunks(16, balanced=True)
    assert [(a, b) for a, b, _ in parts] == [(0, 13), (13, 26), (26, 40)]
    alone = [dopri5(f, y0[a:b], t, rtol=RTOL, atol=ATOL) for a, b, f in parts]
    ref = torch.cat([s.y for s in alone], 1)
    kw = dict(func=field, y0=y0, t=t, rtol=RTOL, atol=ATOL, step_control="per_group")
    if chunk is None:
        sol = dopri5(**kw)
        rows = sol.y
    else:
        got, sol = _streamed(chunk=chunk, **kw)
        assert [j for j, _ in got] == list(itertools.accumulate([0] + [len(r) for _, r in got[:-1]]))
        rows = torch.cat([r for _, r in got])
        assert len(got) > (1 if chunk == 64 else 20)
    assert rows.shape == ref.shape
    assert (rows - ref).abs().max() <= 1e-13 * ref.abs().max()
    assert (sol.y[-1] - ref[-1]).abs().max() <= 1e-13 * ref.abs().max()
    assert sol.nfe == max(s.nfe for s in alone)
    assert sol.plant_evaluations == sum(s.nfe * (b - a) for s, (a, b, _) in zip(alone, parts, strict=True))
    own = torch.cat([torch.full((b - a,), s.n_accepted) for s, (a, b, _) in zip(alone, parts, strict=True)])
    assert torch.equal(sol.plant_accepted, own)
    # the shared step of the whole batch is another solve: its rows differ beyond rounding
    shared = dopri5(field, y0, t, rtol=RTOL, atol=ATOL)
    assert (shared.y - ref).abs().max() > 1e-12 * ref.abs().max()


def test_a_step_per_group_compiled_steps_as_eagerly_and_a_small_batch_is_one_group(monkeypatch):
    """Compiled (torch.compile replaced by the function itself), each group steps as one chunk of
    its width, with the eager per-group solution; a batch of at most STEP_GROUP plants is one
    group, the shared step's solve."""
    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_GROUP", 16)
    field, y0 = _paper_columns(40)
    t = torch.linspace(0.0, 0.2, 21, dtype=torch.float64)
    kw = dict(rtol=RTOL, atol=ATOL, step_control="per_group")
    eager = dopri5(field, y0, t, **kw)
    calls = _chunked(monkeypatch, 16)
    comp = dopri5(field, y0, t, compile=True, **kw)
    assert set(calls) == {13, 14}
    assert (comp.y - eager.y).abs().max() <= STEP_FOR_STEP_TOL * eager.y.abs().max()
    assert torch.equal(comp.plant_accepted, eager.plant_accepted)
    small, y_small = _paper_columns(16)
    one = dopri5(small, y_small, t, **kw)
    assert torch.equal(one.y, dopri5(small, y_small, t, rtol=RTOL, atol=ATOL).y)


def test_a_step_per_group_failure_keeps_every_plants_rows_and_names_the_plant(monkeypatch):
    """A NaN in plant 21's derivative (the second of three groups): the error names plant 21 of the
    whole batch, and ``emit`` got the rows up to the failure for every plant, the groups' own."""
    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_GROUP", 16)
    B, t = 40, torch.linspace(0.0, 1.0, 101, dtype=torch.float64)
    y0 = torch.ones(B, 4, dtype=torch.float64)
    y0[21, 2] = 50.0
    field = _CutField(bad=True, B=B)
    got, exc = _streamed(func=field, y0=y0, t=t, first_step=0.05, chunk=8, step_control="per_group")
    assert isinstance(exc, NonFiniteStep)
    assert exc.what == "derivative" and exc.component == 2 and exc.batch_index == 21
    rows = torch.cat([r for _, r in got])
    assert float(t[len(rows) - 1]) <= exc.t_step < float(t[len(rows)])  # every row to the failed step
    assert len(rows) > 30
    for a, b, f in field.chunks(16, balanced=True):
        sub, out = _streamed(func=f, y0=y0[a:b], t=t, first_step=0.05, chunk=8)
        mine = torch.cat([r for _, r in sub])
        assert (isinstance(out, NonFiniteStep) and out.batch_index == 21 - a) == (a <= 21 < b)
        assert len(mine) >= len(rows)
        assert (rows[:, a:b] - mine[: len(rows)]).abs().max() <= 1e-13 * mine.abs().max()


class _NaNAfter:
    """``y' = A y + sin(t) b`` per plant (``D = 4``, as :class:`_CutField`) on ``(D, W)`` columns whose
    plant ``p`` (of the whole batch) gets a NaN in component 2 past ``t = bad[p]``; cut into groups
    of plants that keep their own times."""

    def __init__(self, B, bad, first=0):
        self.B, self.bad, self.first = B, bad, first

    def __call__(self, t, y):
        return self.batch_last(t, y.reshape(-1, 4).t()).t().reshape(y.shape)

    def batch_last(self, t, yT, out=None):
        res = _CutField.A @ yT + torch.sin(t) * _CutField.b
        for plant, t_bad in self.bad.items():
            col = plant - self.first
            if 0 <= col < yT.shape[1] and float(t) > t_bad:
                res = res.clone()
                res[2, col] = float("nan")
        return res if out is None else out.copy_(res)

    def chunks(self, width, balanced=False):
        count = -(-self.B // width)
        bounds = [self.B * i // count for i in range(count + 1)]
        return [(a, b, _NaNAfter(b - a, self.bad, self.first + a)) for a, b in itertools.pairwise(bounds)]


@pytest.mark.parametrize("chunk", [None, 64])
def test_a_step_per_group_reports_the_batchs_first_failure_in_time(chunk, monkeypatch):
    """Plant 3 (first group) fails later than plant 21 (second group), which the groups' turns meet
    first: the error is plant 21's, and the rows handed on end before its failed step, as the
    shared step's solve reports its first failure; likewise plant 30's early failure in the last
    group, solved whole without emit after the first group's late one."""
    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_GROUP", 16)
    B, t = 40, torch.linspace(0.0, 1.0, 101, dtype=torch.float64)
    y0 = torch.linspace(-1.0, 1.0, 4 * B, dtype=torch.float64).reshape(B, 4)
    bad = {3: 0.55, 21: 0.40} if chunk else {3: 0.9, 30: 0.05}
    field = _NaNAfter(B, bad)
    if chunk is None:
        with pytest.raises(NonFiniteStep) as info:
            dopri5(field, y0, t, step_control="per_group")
        exc = info.value
    else:
        got, exc = _streamed(func=field, y0=y0, t=t, chunk=chunk, step_control="per_group")
        rows = torch.cat([r for _, r in got])
        assert float(t[len(rows) - 1]) <= exc.t_step < float(t[len(rows)])
    assert isinstance(exc, NonFiniteStep) and exc.component == 2
    early = min(bad, key=bad.get)
    assert exc.batch_index == early and exc.t_step <= bad[early] < exc.t


def test_a_step_per_group_emits_own_error_carries_nfe_and_the_batchs_failure(monkeypatch):
    """An error of emit's own: with the evaluations made (``nfe``), as from the shared step; raised
    while emit gets the rows before a failure, its context is the batch's first failure (plant 30,
    not plant 20, which the groups' turns meet first), named in the whole batch."""
    import sys

    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_GROUP", 16)
    B, t = 40, torch.linspace(0.0, 1.0, 101, dtype=torch.float64)
    y0 = torch.linspace(-1.0, 1.0, 4 * B, dtype=torch.float64).reshape(B, 4)

    def late(j, rows):
        if j >= 16:
            raise ValueError("emit failed")

    with pytest.raises(ValueError) as info:
        dopri5(_NaNAfter(B, {}), y0, t, emit=late, chunk=8, step_control="per_group")
    assert info.value.nfe > 0

    def in_failure(j, rows):
        if sys.exc_info()[0] is not None:
            raise ValueError("emit failed while handed the rows before a failure")

    with pytest.raises(ValueError) as info:
        dopri5(_NaNAfter(B, {20: 0.55, 30: 0.40}), y0, t, emit=in_failure, chunk=64, step_control="per_group")
    cause = info.value.__context__
    assert isinstance(cause, NonFiniteStep) and cause.batch_index == 30 and cause.t_step <= 0.40


def test_a_step_per_group_enters_the_guard_stance_once_every_group_has_settled(monkeypatch):
    """Compiled steps (a wrapper standing for torch.compile, so that the steps are not the eager
    function): each group settles once, the stance is entered after the last, is off while emit
    runs, and is the process's own again after the solve."""
    from torch._dynamo import eval_frame

    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_GROUP", 16)
    monkeypatch.setattr(d5, "compiled", lambda fn, dynamic=None, fullgraph=False: lambda *a, **k: fn(*a, **k))
    settled, inside = [], []
    settle = d5._Stance.settle
    monkeypatch.setattr(d5._Stance, "settle", lambda self, c: settled.append((c, self.on)) or settle(self, c))
    field, y0 = _paper_columns(40)
    before = eval_frame._stance
    d5.dopri5(
        field,
        y0,
        torch.linspace(0.0, 0.1, 11, dtype=torch.float64),
        compile=True,
        step_control="per_group",
        chunk=4,
        emit=lambda j, rows: inside.append(eval_frame._stance.skip_guard_eval_unsafe) and False,
    )
    assert settled == [(True, False)] * 3  # three groups, the stance off until the last settled
    assert inside and not any(inside) and eval_frame._stance == before


def test_a_step_per_group_needs_a_field_that_can_be_cut():
    """Plants whose gains differ cannot be cut into groups of one graph: a clear error that points
    to the step per plant."""
    K = torch.linspace(5.0, 50.0, 300, dtype=torch.float64)
    field, y0 = _paper_columns(300, K=K)
    with pytest.raises(ValueError, match=r"per_group.*per_plant"):
        dopri5(field, y0, torch.linspace(0.0, 0.1, 3, dtype=torch.float64), step_control="per_group")


@pytest.mark.slow
def test_compiled_batch_last_chunks_reproduce_eager(monkeypatch):
    """compile=True at 40 plants in chunks of 32 and 8 (two graphs, compiled for real): the paper's
    closed loop, the same steps and trajectory as eagerly."""
    from mann_torch.solve import dopri5 as d5

    monkeypatch.setattr(d5, "STEP_CHUNK", 32)
    widths = []
    chunks = d5._column_chunks
    monkeypatch.setattr(d5, "_column_chunks", lambda f, y: widths.append(chunks(f, y)) or widths[-1])
    ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(40,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Sinusoid(0.1, 1.0), mt.paper_scenario(1))
    kw = dict(solver="fast", record="minimal")
    comp = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), compile=True, **kw)
    eager = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), **kw)
    assert widths and all([b - a for a, b, _ in c] == [32, 8] for c in widths)  # each interval's solve
    assert comp.solver["layout"] == "batch-last" and comp.nfe == eager.nfe
    assert (comp.e - eager.e).abs().max() < STEP_FOR_STEP_TOL


@pytest.mark.parametrize("B", [33, 41])
def test_compiled_chunks_of_a_stacked_field_give_its_eager_solution(B, monkeypatch):
    """The paper's closed loop as a StackedField, cut by StackedField.chunks into chunks of 16 and a
    remainder of 1 or 9 plants (the one-plant and few-columns formulations, on strided columns):
    the same steps and solution as the whole batch's eager solve."""
    from mann_torch.solve.stacked import StackedField

    ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(B,))
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Sinusoid(0.1, 1.0))
    y0 = loop.initial_state(torch.zeros(2))
    ones = torch.ones(2, dtype=torch.float64)
    t = torch.linspace(0.0, 0.2, 11, dtype=torch.float64)
    eager = dopri5(StackedField(loop, ones, ones * 0, (B,)), y0, t, rtol=RTOL, atol=ATOL)
    calls = _chunked(monkeypatch, 16)
    field = StackedField(loop, ones, ones * 0, (B,), traceable=True)
    assert [b - a for a, b, _ in field.chunks(16)] == [16, 16, B - 32]
    comp = dopri5(field, y0, t, rtol=RTOL, atol=ATOL, compile=True)
    assert calls and set(calls) == {16, B - 32}
    assert (comp.nfe, comp.n_accepted, comp.n_rejected) == (eager.nfe, eager.n_accepted, eager.n_rejected)
    assert (comp.y - eager.y).abs().max() <= STEP_FOR_STEP_TOL * eager.y.abs().max()
    # not cut: gains that differ per plant, or measurement noise
    K = torch.linspace(5.0, 50.0, B, dtype=torch.float64)
    per_plant = mt.ClosedLoop(
        mt.paper_plant(), mt.BacksteppingMANN(2, seed=0, K=K, batch_shape=(B,)), mt.Constant(0.1)
    )
    assert StackedField(per_plant, ones, ones * 0, (B,), traceable=True).chunks(16) is None
    from mann_torch.noise import BandLimitedNoise

    noisy = mt.ClosedLoop(
        mt.paper_plant(), ctrl, mt.Constant(0.1), noise=BandLimitedNoise(1e-4, 5.0, seed=0, n=2)
    )
    assert StackedField(noisy, ones, ones * 0, (B,), traceable=True).chunks(16) is None


@pytest.mark.slow
def test_compiled_chunks_past_dynamos_recompile_limit_step_uncompiled(monkeypatch):
    """Once dynamo's recompile limit is reached (here 1 entry), a chunked solve that needs a graph
    of its own steps uncompiled, with its guards, instead of running another solve's graph: the
    same steps and trajectory as eagerly, for each of two batch sizes."""
    import torch._dynamo

    from mann_torch.solve import dopri5 as d5

    hits = []
    hit = d5._hit_recompile_limit
    monkeypatch.setattr(d5, "_hit_recompile_limit", lambda exc: hits.append(hit(exc)) or hits[-1])
    with torch._dynamo.config.patch(recompile_limit=1):  # (monkeypatch would delete it on undo)
        for B in (40, 48):
            ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(B,))
            loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1))
            kw = dict(solver="fast", record="minimal")
            comp = mt.simulate(loop, torch.zeros(2), (0.0, 0.5), compile=True, **kw)
            eager = mt.simulate(loop, torch.zeros(2), (0.0, 0.5), **kw)
            assert comp.nfe == eager.nfe and (comp.e - eager.e).abs().max() < STEP_FOR_STEP_TOL, B
    assert True in hits


@pytest.mark.slow
def test_compiled_whole_steps_past_dynamos_recompile_limit_are_the_solves_own(monkeypatch):
    """Below 32 plants each compiled step is one graph. At dynamo's recompile limit (here 1 graph)
    a second solve of the same shape but another tolerance and other gains steps uncompiled, not
    with the first solve's graph (its tolerance baked in, which ``skip_guard_eval_unsafe`` alone
    cannot tell apart): the eager solve's steps and trajectory."""
    import torch._dynamo

    from mann_torch.solve import dopri5 as d5

    hits = []
    hit = d5._hit_recompile_limit
    monkeypatch.setattr(d5, "_hit_recompile_limit", lambda exc: hits.append(hit(exc)) or hits[-1])
    kw = dict(solver="fast", record="minimal")
    with torch._dynamo.config.patch(recompile_limit=1):
        for C_w, rtol in ((10.0, 1e-8), (40.0, 1e-6)):
            ctrl = mt.BacksteppingMANN(2, seed=0, C_w=C_w, C_v=C_w)
            loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1))
            comp = mt.simulate(loop, torch.zeros(2), (0.0, 0.3), compile=True, rtol=rtol, **kw)
            eager = mt.simulate(loop, torch.zeros(2), (0.0, 0.3), rtol=rtol, **kw)
            assert comp.nfe == eager.nfe, (C_w, rtol)
            assert (comp.e - eager.e).abs().max() < STEP_FOR_STEP_TOL, (C_w, rtol)
    assert True in hits  # the second solve reached the limit


def test_guarded_call_falls_back_only_where_the_compiler_cannot():
    """``guarded_call``: the compiled result where it ran; the eager one, without a word of ours, at
    dynamo's recompile limit; for a whole-graph function also at a graph break, with a warning that
    names it; a user's own error (and a graph break of a function not compiled whole) propagates."""
    from torch._dynamo.exc import FailOnRecompileLimitHit, Unsupported

    from mann_torch.solve.dopri5 import guarded_call

    def raising(exc):
        def fn(v):
            raise exc

        return fn

    assert guarded_call(lambda v: v + 1, lambda v: -v, 1) == (2, True)
    assert guarded_call(raising(FailOnRecompileLimitHit("limit")), lambda v: -v, 1) == (-1, False)
    with pytest.warns(UserWarning, match=r"cannot be compiled as one graph \(Unsupported: data-dependent"):
        assert guarded_call(
            raising(Unsupported("data-dependent branch")), lambda v: -v, 1, whole_graph=True
        ) == (
            -1,
            False,
        )
    with pytest.raises(Unsupported):
        guarded_call(raising(Unsupported("data-dependent branch")), lambda v: -v, 1)
    with pytest.raises(FloatingPointError):
        guarded_call(raising(FloatingPointError("the user's")), lambda v: -v, 1, whole_graph=True)
    with torch.compiler.set_stance("force_eager"):  # the caller's stance: no graph runs, none is claimed
        assert guarded_call(lambda v: v + 1, lambda v: -v, 1) == (-1, False)


@pytest.mark.slow
def test_compiled_chunks_of_a_plant_with_a_graph_break_step_uncompiled():
    """A user's plant that branches on a tensor's value cannot be one graph: the chunked compiled
    solve warns and steps uncompiled, with the eager solve's steps and trajectory (it used to fail
    as a solver error)."""
    from mann_torch.plants import PaperPlant, PlantFunctions

    class CheckedPlant(PaperPlant):
        def functions(self):
            f = super().functions()

            def xdot(x, u, f_scale=None, f_offset=None, g_bar=None):
                if bool((x.abs() > 1e6).any()):  # a user's own check: a graph break
                    raise FloatingPointError("the plant left its domain")
                return f.xdot(x, u, f_scale, f_offset, g_bar)

            return PlantFunctions(f.g_bar, xdot, f.theta_integral)

    ctrl = mt.BacksteppingMANN(2, seed=0, batch_shape=(33,))
    loop = mt.ClosedLoop(CheckedPlant(2), ctrl, mt.Constant(0.1))
    kw = dict(solver="fast", record="minimal")
    with pytest.warns(UserWarning, match=r"cannot be compiled as one graph"):
        comp = mt.simulate(loop, torch.zeros(2), (0.0, 0.3), compile=True, **kw)
    eager = mt.simulate(loop, torch.zeros(2), (0.0, 0.3), **kw)
    assert comp.nfe == eager.nfe and (comp.e - eager.e).abs().max() < STEP_FOR_STEP_TOL


@pytest.mark.slow
def test_compiled_whole_steps_of_a_plant_that_branches_step_uncompiled():
    """Below 32 plants a compiled step is one graph or none: a plant whose derivative branches on a
    tensor's value (halved once x_1 passes 0.02) warns and steps uncompiled, taking the branch the
    eager solve takes, instead of a graph break whose skipped guards keep the first branch traced."""
    from mann_torch.plants import PaperPlant, PlantFunctions

    class BranchingPlant(PaperPlant):
        def functions(self):
            f = super().functions()

            def xdot(x, u, f_scale=None, f_offset=None, g_bar=None):
                out = f.xdot(x, u, f_scale, f_offset, g_bar)
                return out * 0.5 if bool((x[..., 0] > 0.02).any()) else out

            return PlantFunctions(f.g_bar, xdot, f.theta_integral)

    loop = mt.ClosedLoop(BranchingPlant(2), mt.BacksteppingMANN(2, seed=0), mt.Constant(0.1))
    kw = dict(solver="fast", record="minimal")
    with pytest.warns(UserWarning, match=r"cannot be compiled as one graph"):
        comp = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), compile=True, **kw)
    eager = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), **kw)
    # the uncompiled whole-step formula against the eager steps' over 800 evaluations: rounding
    # (a kept first branch differs by 2.5e-2, with other steps)
    assert comp.nfe == eager.nfe and (comp.e - eager.e).abs().max() < 1e-9

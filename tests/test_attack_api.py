"""The attack on the library's own calls, as a table that can be rerun.

Each row is a call a hostile or careless user might make to ``simulate``, ``ClosedLoop``, a
``Change`` or a module's constructor. Each must be refused up front -- before any work or
allocation -- with the package's error naming the argument: no hang, no failed multi-terabyte
allocation, no matmul message from deep inside a solve, no silent cast. The attacks on the
``OnlineController`` and on the environments are tables of their own (``tests/test_online.py``,
``tests/test_envs.py``).
"""

import math
import signal

import numpy as np
import pytest
import torch

import mann_torch as mt

REFUSE_WITHIN_S = 10  # a refusal up front takes milliseconds; a hang is stopped here


@pytest.fixture(autouse=True)
def refuse_quickly():
    """Stop a call that starts working instead of refusing (the failure the table guards against)."""

    def stop(signum, frame):
        raise TimeoutError(f"not refused within {REFUSE_WITHIN_S} s: the call started working")

    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(REFUSE_WITHIN_S)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def loop(**kw):
    return mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, seed=0), mt.Constant(0.1), **kw)


X0 = (0.0, 0.0)

# id, call, error, message
ATTACKS = [
    # -- modules built on the meta device (their constants cannot be checked) or converted on their own
    (
        "controller-built-on-meta",
        lambda: mt.BacksteppingMANN(2, device="meta"),
        mt.ConfigError,
        r"device: a constant on the meta device has no values to check \(K\)",
    ),
    (
        "simulate-a-controller-converted-after-the-loop",
        lambda: mt.simulate((lambda lp: (lp.controller.float(), lp)[1])(loop()), X0, (0.0, 0.1)),
        mt.ConfigError,
        r"plant: expected torch.float32 on cpu \(the controller's K\), got a as torch.float64",
    ),
    # -- simulate: a batch of no plants (torchdiffeq's recorder and the fast solver failed inside)
    (
        "simulate-x0-of-no-plants",
        lambda: mt.simulate(loop(), torch.zeros(0, 2), (0.0, 0.1)),
        mt.ConfigError,
        r"x0: expected a batch of at least one plant, got batch shape \(0,\)",
    ),
    (
        "simulate-modules-of-no-plants-fast",
        lambda: mt.simulate(
            mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, batch_shape=(0,)), mt.Constant(0.1)),
            X0,
            (0.0, 0.1),
            solver="fast",
        ),
        mt.ConfigError,
        r"batch_shape: expected a batch of at least one plant, got batch shape \(0,\)",
    ),
    # -- simulate: work that cannot be done, refused before it starts
    (
        "simulate-span-1e9",
        lambda: mt.simulate(loop(), X0, (0.0, 1e9)),
        mt.ConfigError,
        r"dt_out: \(t_end - t_start\) / dt_out = 1e\+09 / 0.01 gives 1e\+11 output times, "
        r"more than 10,000,000",
    ),
    (
        "simulate-span-1e9-fast",
        lambda: mt.simulate(loop(), X0, (0.0, 1e9), solver="fast"),
        mt.ConfigError,
        r"dt_out: .* output times, more than",
    ),
    (
        "simulate-dt_out-1e-12",
        lambda: mt.simulate(loop(), X0, (0.0, 1.0), dt_out=1e-12),
        mt.ConfigError,
        r"dt_out: .* gives 1e\+12 output times",
    ),
    (
        "simulate-rk4-step-1e-12",
        lambda: mt.simulate(loop(), X0, (0.0, 1.0), method="rk4", step_size=1e-12),
        mt.ConfigError,
        r"step_size: rk4 with step 1e-12 over 1 s takes 4e\+12 right-hand-side evaluations, more than "
        r"max_nfe=100,000",
    ),
    (
        "simulate-rk4-step-1e-12-no-budget",
        lambda: mt.simulate(loop(), X0, (0.0, 1.0), method="rk4", step_size=1e-12, max_nfe=None),
        mt.ConfigError,
        r"step_size: rk4 with step 1e-12 over 1 s takes 1e\+12 steps, more than 1e\+09",
    ),
    (
        "simulate-euler-over-budget",
        lambda: mt.simulate(loop(), X0, (0.0, 1.0), method="euler", step_size=1e-6, max_nfe=1000),
        mt.ConfigError,
        r"step_size: euler .* 1e\+06 right-hand-side evaluations, more than max_nfe=1,000",
    ),
    (
        "simulate-batch-beyond-memory",
        lambda: mt.simulate(loop(), torch.zeros(1, 2).expand(10**12, 2), (0.0, 0.1)),
        mt.ConfigError,
        r"x0: a solve of 1,000,000,000,000 plants with 274 state entries each .* GB of this machine's memory",
    ),
    (
        "simulate-x0-complex",
        lambda: mt.simulate(loop(), (0.1 + 1j, 0.0), (0.0, 0.1)),
        mt.ConfigError,
        r"x0: expected real numbers, got complex numbers \(the imaginary part would be lost\)",
    ),
    (
        "simulate-x0-complex-tensor",
        lambda: mt.simulate(loop(), torch.tensor([0.1 + 1j, 0.0]), (0.0, 0.1)),
        mt.ConfigError,
        r"x0: expected real numbers, got complex",
    ),
    ("simulate-x0-None", lambda: mt.simulate(loop(), None, (0.0, 0.1)), mt.ConfigError, r"x0: .* got None"),
    (
        "simulate-x0-string",
        lambda: mt.simulate(loop(), "0, 0", (0.0, 0.1)),
        mt.ConfigError,
        r"x0: expected real numbers, got a string '0, 0'",
    ),
    (
        "simulate-x0-bool",
        lambda: mt.simulate(loop(), torch.tensor([True, False]), (0.0, 0.1)),
        mt.ConfigError,
        r"x0: expected real numbers, got bool",
    ),
    (
        "simulate-x0-meta",
        lambda: mt.simulate(loop(), torch.zeros(2, device="meta"), (0.0, 0.1)),
        mt.ConfigError,
        r"x0: expected values, got a tensor on the meta device",
    ),
    # -- ClosedLoop: modules that do not agree, refused when it is built (not inside the solve)
    (
        "closed-loop-float-controller-float64-plant",
        lambda: mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, seed=0).float(), mt.Constant(0.1)),
        mt.ConfigError,
        r"plant: expected torch.float32 on cpu \(the controller's K\), got a as torch.float64 .* convert "
        r"the ClosedLoop as a whole",
    ),
    (
        "closed-loop-float-reference",
        lambda: mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, seed=0), mt.Constant(0.1).float()),
        mt.ConfigError,
        r"reference: expected torch.float64 on cpu \(the controller's K\), got value as torch.float32",
    ),
    (
        "closed-loop-float-noise",
        lambda: loop(noise=mt.BandLimitedNoise(1e-3, 50.0, n=2, seed=0).float()),
        mt.ConfigError,
        r"noise: expected torch.float64 on cpu \(the controller's K\), got std as torch.float32",
    ),
    (
        "closed-loop-meta-controller",
        lambda: mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2).to("meta"), mt.Constant(0.1)),
        mt.ConfigError,
        r"controller: expected a controller with values, got one on the meta device",
    ),
    # -- Change: a time that is never reached is not a change
    (
        "change-t-nan",
        lambda: mt.Change(math.nan, "scale", 2.0),
        mt.ConfigError,
        r"change.t: expected a finite",
    ),
    (
        "change-t-inf",
        lambda: mt.Change(math.inf, "shift", 0.1),
        mt.ConfigError,
        r"change.t: expected a finite",
    ),
    ("change-t--inf", lambda: mt.Change(-math.inf, "scale", 2.0), mt.ConfigError, r"got -inf"),
    # -- the modules' constructors: sizes that cannot be allocated
    (
        "controller-N-1e9",
        lambda: mt.BacksteppingMANN(2, N=10**9),
        mt.ConfigError,
        r"N: a controller of order n = 2 with N = 1000000000 hidden units .* GB of this machine's memory",
    ),
    (
        "controller-n-40",
        lambda: mt.BacksteppingMANN(40),
        mt.ConfigError,
        r"N: a controller of order n = 40 .* weights and memories per plant",
    ),
    (
        "controller-batch-1e12",
        lambda: mt.BacksteppingMANN(2, batch_shape=(10**12,)),
        mt.ConfigError,
        r"batch_shape: a controller of order n = 2 .* batch \(1000000000000,\)",
    ),
    (
        "controller-seed-2**64",
        lambda: mt.BacksteppingMANN(2, seed=2**64),
        mt.ConfigError,
        r"seed: expected an integer in \[0, 2\*\*64 - 1\]",
    ),
    (
        "controller-seed-1.5",
        lambda: mt.BacksteppingMANN(2, seed=1.5),
        mt.ConfigError,
        r"seed: expected an integer",
    ),
    ("controller-seed--1", lambda: mt.BacksteppingMANN(2, seed=-1), mt.ConfigError, r"seed: .* got -1"),
    (
        "controller-dtype-int64",
        lambda: mt.BacksteppingMANN(2, dtype=torch.int64),
        mt.ConfigError,
        r"dtype: expected one of \['torch.float32', 'torch.float64'\], got torch.int64",
    ),
    (
        "controller-dtype-float16",
        lambda: mt.BacksteppingMANN(2, dtype=torch.float16),
        mt.ConfigError,
        r"dtype: .* got torch.float16",
    ),
    (
        "controller-batch_shape-negative",
        lambda: mt.BacksteppingMANN(2, batch_shape=(-1,)),
        mt.ConfigError,
        r"batch_shape: expected a tuple of integers >= 0, got \(-1,\)",
    ),
    (
        "controller-batch_shape-int",
        lambda: mt.BacksteppingMANN(2, batch_shape=5),
        mt.ConfigError,
        r"batch_shape: expected a tuple of integers >= 0, got 5",
    ),
    (
        "schedule-of-one-change",
        lambda: mt.ChangeSchedule(mt.Change(0.1, "scale", 2.0)),
        mt.ConfigError,
        r"changes: expected a list of Change, got one Change",
    ),
    (
        "schedule-of-tuples",
        lambda: mt.ChangeSchedule([(0.1, "scale", 2.0)]),
        mt.ConfigError,
        r"changes: expected a list of Change, got an entry tuple",
    ),
    (
        "simulate-t_span-string",
        lambda: mt.simulate(loop(), X0, "01"),
        mt.ConfigError,
        r"t_span: expected \(t_start, t_end\), two numbers, got '01'",
    ),
    (
        "simulate-t_span-bool",
        lambda: mt.simulate(loop(), X0, (0, True)),
        mt.ConfigError,
        r"t_span: expected .* got \(0, True\)",
    ),
    (
        "simulate-progress-not-callable",
        lambda: mt.simulate(loop(), X0, (0.0, 0.05), progress=5),
        mt.ConfigError,
        r"progress: expected None or a callable progress\(t_reached, t_end\), got 5",
    ),
    (
        "controller-device-tpu",
        lambda: mt.BacksteppingMANN(2, device="tpu"),
        mt.ConfigError,
        r"device: expected a torch device such as 'cpu' or 'cuda', got 'tpu'",
    ),
    (
        "controller-quadrature_order-1e9",
        lambda: mt.BacksteppingMANN(2, quadrature_order=10**9),
        mt.ConfigError,
        r"quadrature_order: expected at most 512 nodes",
    ),
    (
        "noise-n_terms-1e12",
        lambda: mt.BandLimitedNoise(1e-3, 50.0, n=2, n_terms=10**12),
        mt.ConfigError,
        r"n_terms: 1,000,000,000,000 terms for 2 components .* GB of this machine's memory",
    ),
    (
        "noise-batch-1e12",
        lambda: mt.BandLimitedNoise(1e-3, 50.0, n=2, batch_shape=(10**12,)),
        mt.ConfigError,
        r"batch_shape: 64 terms for 2 components and batch \(1000000000000,\) need about",
    ),
    # -- constants that cannot broadcast against batch_shape: refused at construction, not in the solve
    (
        "controller-K-not-broadcasting",
        lambda: mt.BacksteppingMANN(2, K=torch.full((3,), 20.0), batch_shape=(2,)),
        mt.ConfigError,
        r"K: expected a shape that broadcasts against batch_shape \(2,\), got \(3,\)",
    ),
    (
        "controller-k_z-not-broadcasting",
        lambda: mt.BacksteppingMANN(2, k_z=torch.zeros(3), batch_shape=(2,)),
        mt.ConfigError,
        r"k_z: expected a shape that broadcasts against batch_shape \(2,\)",
    ),
    (
        "controller-C_w-not-broadcasting",
        lambda: mt.BacksteppingMANN(2, C_w=torch.full((3,), 10.0), batch_shape=(2,)),
        mt.ConfigError,
        r"C_w: expected a shape that broadcasts against batch_shape \(2,\), got \(3,\)",
    ),
    (
        "noise-seed-2**64",
        lambda: mt.BandLimitedNoise(1e-3, 50.0, n=2, seed=2**64),
        mt.ConfigError,
        r"seed: expected an integer in \[0, 2\*\*64 - 1\] \(the range of torch.Generator's seeds\)",
    ),
    (
        "noise-seed-1.5",
        lambda: mt.BandLimitedNoise(1e-3, 50.0, n=2, seed=1.5),
        mt.ConfigError,
        r"seed: expected an integer in \[0, 2\*\*64 - 1\] .* got 1.5",
    ),
]


def cost(**kw):
    from mann_torch import tuning

    kw = {"x0": X0, "t_span": (0.0, 0.05), **kw}
    return tuning.tracking_cost(loop(), kw.pop("x0"), kw.pop("t_span"), **kw)


# the gradient tuning's cost: id, call, error, message
COST_ATTACKS = [
    (
        "adjoint-segments-of-1e9-s",
        lambda: cost(t_span=(0.0, 1e9), adjoint=True),
        mt.ConfigError,
        r"max_nfe: the solve is 20,000,000,000 torchdiffeq calls",
    ),
    (
        "forward-budget",
        lambda: cost(t_span=(0.0, 1.0), max_nfe=50),
        mt.SimulationError,
        r"tracking_cost: the solve needed more than max_nfe=50 right-hand-side evaluations",
    ),
    (
        "wall-budget",
        lambda: cost(t_span=(0.0, 1.0), max_wall_s=1e-9),
        mt.SimulationError,
        r"needed more than max_wall_s of wall-clock time",
    ),
    (
        "integrand-wrong-shape",
        lambda: cost(integrand=lambda t, c: torch.zeros(5)),
        mt.ConfigError,
        r"integrand: expected a tensor of shape \(\) \(\*batch,\), got \(5,\) at t = 0 s",
    ),
    (
        "integrand-nan",
        lambda: cost(integrand=lambda t, c: torch.tensor(math.nan)),
        mt.ConfigError,
        r"integrand: expected finite values, got nan",
    ),
    (
        "integrand-not-a-tensor",
        lambda: cost(integrand=lambda t, c: 1.0),
        mt.ConfigError,
        r"integrand: expected a tensor .* got float",
    ),
    (
        "t_span-string",
        lambda: cost(t_span="01"),
        mt.ConfigError,
        r"t_span: expected \(t_start, t_end\), two numbers",
    ),
    (
        "t_span-bool",
        lambda: cost(t_span=(0, True)),
        mt.ConfigError,
        r"t_span: expected .* two numbers, got \(0, True\)",
    ),
    ("method-adams", lambda: cost(method="adams"), mt.ConfigError, r"method: expected one of .* got 'adams'"),
    (
        "options-unknown-key",
        lambda: cost(options={"bogus": 1}),
        mt.ConfigError,
        r"options: unknown key\(s\) \['bogus'\] for method 'dopri5'",
    ),
    (
        "options-fixed-key-for-adaptive",
        lambda: cost(options={"step_size": 1e-3}),
        mt.ConfigError,
        r"options: unknown key\(s\) \['step_size'\] for method 'dopri5'",
    ),
    (
        "options-not-a-dict",
        lambda: cost(options=[1]),
        mt.ConfigError,
        r"options: expected a dict or None, got list",
    ),
    (
        "rk4-step-1e-12",
        lambda: cost(method="rk4", options={"step_size": 1e-12}),
        mt.ConfigError,
        r"options.step_size: rk4 with step 1e-12 over 0.05 s takes 2e\+11 right-hand-side evaluations",
    ),
    (
        "rk4-step-1e-12-no-budget",
        lambda: cost(method="rk4", options={"step_size": 1e-12}, max_nfe=None),
        mt.ConfigError,
        r"options.step_size: rk4 .* takes 5e\+10 steps, more than 1e\+09",
    ),
    ("rtol-negative", lambda: cost(rtol=-1), mt.ConfigError, r"rtol: expected a finite number > 0, got -1"),
    ("max_nfe-0", lambda: cost(max_nfe=0), mt.ConfigError, r"max_nfe: expected an integer >= 1, got 0"),
    (
        "adjoint_params-floats",
        lambda: cost(adjoint=True, adjoint_params=(1.0,)),
        mt.ConfigError,
        r"adjoint_params: expected tensors, got \['float'\]",
    ),
]


@pytest.mark.parametrize(
    ("call", "error", "match"), [r[1:] for r in COST_ATTACKS], ids=[r[0] for r in COST_ATTACKS]
)
def test_attack_on_the_tuning_cost_is_refused_by_name(call, error, match):
    with pytest.raises(error, match=match):
        call()


# id, build: on a machine without CUDA each must say so by name (torch asserts "not compiled with
# CUDA"); where CUDA is present, an index past the devices
CUDA_BUILDS = [
    ("controller", lambda d: mt.BacksteppingMANN(2, device=d)),
    ("plant", lambda d: mt.paper_plant(2, device=d)),
    ("reference", lambda d: mt.Constant(0.1, device=d)),
    ("noise", lambda d: mt.BandLimitedNoise(1e-3, 50.0, n=2, device=d)),
]


@pytest.mark.parametrize("device", ["cuda", "cuda:7", "torch.device-cuda:99"])
@pytest.mark.parametrize("build", [b for _, b in CUDA_BUILDS], ids=[i for i, _ in CUDA_BUILDS])
def test_attack_a_cuda_device_that_is_not_here_is_refused_by_name(build, device):
    if device.startswith("torch.device"):
        device = torch.device(device.split("-")[1])
    index = torch.device(device).index
    if torch.cuda.is_available() and (index is None or index < torch.cuda.device_count()):
        pytest.skip(f"{device} exists on this machine")
    match = r"device: expected a CUDA device index below" if torch.cuda.is_available() else "no CUDA device"
    with pytest.raises(mt.ConfigError, match=match):
        build(device)


@pytest.mark.parametrize(("call", "error", "match"), [r[1:] for r in ATTACKS], ids=[r[0] for r in ATTACKS])
def test_attack_is_refused_up_front_by_name(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_what_the_checks_let_through_still_solves():
    """The up-front checks refuse only what cannot be done: a float32 loop built as a whole, a
    fixed-step solve within its budget, a change at a finite time (a NumPy integer too), a
    batch shape given as a ``torch.Size`` and ``t_span`` as an array still solve."""
    assert mt.Change(np.int64(3), "scale", 2.0).t == 3
    assert mt.BacksteppingMANN(2, batch_shape=torch.Size([3])).batch_shape() == (3,)
    assert mt.simulate(loop(), X0, np.array([0.0, 0.05])).complete
    loop32 = loop(changes=mt.ChangeSchedule([mt.Change(0.05, "scale", 2.0)])).float()
    tr = mt.simulate(loop32, torch.zeros(2, dtype=torch.float32), (0.0, 0.1), rtol=1e-5, atol=1e-7)
    assert tr.x.dtype == torch.float32 and tr.complete
    tr = mt.simulate(loop(), X0, (0.0, 0.1), method="rk4", step_size=1e-3, max_nfe=400)
    assert tr.complete and tr.nfe <= 400


def test_the_cli_and_simulate_share_one_output_time_cap():
    """The runner's config check and simulate's are one cap, one count and one message."""
    from mann_torch.runner import budget
    from mann_torch.solve import options

    assert budget.MAX_OUTPUT_POINTS is options.MAX_OUTPUT_TIMES
    with pytest.raises(
        mt.ConfigError, match=r"solver.dt_out: horizon / dt_out = 1e\+09 / 0.01 gives 1e\+11 output"
    ):
        options.check_output_count(
            options.output_count(1e9, 0.01),
            1e9,
            0.01,
            key="solver.dt_out",
            span_name="horizon",
            shorten="horizon",
        )

"""Gradients of a closed-loop cost with respect to the design constants (``mann_torch.tuning``).

The cost is ``J = int e_1^2 dt`` over the window after an abrupt change; its gradient in
``K, C_w, C_v, c_w, kappa`` through ``odeint`` (backpropagation) and ``odeint_adjoint`` against
central finite differences of the same solve (the perturbed constants as one batched solve).
"""

import numpy as np
import pytest
import torch
from helpers import PAPER

import mann_torch as mt
from mann_torch.tuning import (
    DESIGN_CONSTANTS,
    design_constants,
    set_design_constants,
    squared_error,
    tracking_cost,
)

NAMES = ("K", "C_w", "C_v", "c_w", "kappa")
BASE = dict(K=20.0, C_w=10.0, C_v=10.0, c_w=0.75, kappa=0.05)  # kappa > 0: central differences stay >= 0
FD_REL_STEP = 1e-4
GRAD_FD_RTOL = 1e-6  # measured 2e-8 at rtol 1e-8; the solves' tolerance over the step, with margin
ADJOINT_RTOL = 1e-6
COST_RTOL = 1e-6


@pytest.fixture(autouse=True)
def one_thread():
    """Small problems: one intra-op thread (a loaded machine makes torch's parallel regions on tiny
    tensors, e.g. a batched softmax, take milliseconds); the conftest restores the count."""
    torch.set_num_threads(1)


def loop_with(constants, memory="dynamic", change_t=0.05, seed=0):
    ctrl = mt.BacksteppingMANN(2, seed=seed, **{**PAPER, "memory": memory})
    set_design_constants(ctrl, **constants)
    changes = mt.ChangeSchedule([mt.Change(change_t, "scale", 20.0)])
    return mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1), changes)


def central_differences(t_span, window, tol):
    """dJ/d(constant) for each of NAMES by central differences, as one batch of 2 * 5 solves."""
    steps = {k: FD_REL_STEP * max(1.0, abs(v)) for k, v in BASE.items()}
    batched = {}
    for i, name in enumerate(NAMES):
        v = torch.full((2 * len(NAMES),), BASE[name])
        v[2 * i] += steps[name]
        v[2 * i + 1] -= steps[name]
        batched[name] = v
    with torch.no_grad():
        J = tracking_cost(
            loop_with(batched, change_t=t_span[1] / 2), torch.zeros(2), t_span, window=window, **tol
        )
    return torch.stack([(J[2 * i] - J[2 * i + 1]) / (2 * steps[n]) for i, n in enumerate(NAMES)])


def gradient(t_span, window, tol, adjoint):
    params = {k: torch.tensor(v, requires_grad=True) for k, v in BASE.items()}
    loop = loop_with(params, change_t=t_span[1] / 2)
    J = tracking_cost(loop, torch.zeros(2), t_span, window=window, adjoint=adjoint, **tol)
    return J, torch.stack(torch.autograd.grad(J, [params[n] for n in NAMES]))


SHORT = dict(t_span=(0.0, 0.1), window=(0.05, 0.1), tol=dict(rtol=1e-8, atol=1e-10))


def test_cost_is_the_integral_of_the_squared_error():
    """J against the trapezoid of simulate()'s e_1 on a fine grid: the gradients are of the right thing."""
    loop = loop_with(BASE)
    J = tracking_cost(loop, torch.zeros(2), (0.0, 0.1), window=(0.05, 0.1), rtol=1e-10, atol=1e-12)
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 0.1), dt_out=1e-4, rtol=1e-10, atol=1e-12)
    m = tr.t >= 0.05
    want = np.trapezoid(tr.e[m, 0].numpy() ** 2, tr.t[m].numpy())
    assert J.item() > 0
    assert J.item() == pytest.approx(want, rel=COST_RTOL)
    whole = tracking_cost(loop, torch.zeros(2), (0.0, 0.1), rtol=1e-10, atol=1e-12)
    assert whole.item() > J.item()  # the window really restricts the integral


def test_gradient_matches_central_differences():
    _, g = gradient(**SHORT, adjoint=False)
    fd = central_differences(**SHORT)
    assert (g.abs() > 0).all(), g
    torch.testing.assert_close(g, fd, rtol=GRAD_FD_RTOL, atol=0)


def test_adjoint_matches_backpropagation():
    J_direct, g_direct = gradient(**SHORT, adjoint=False)
    J_adjoint, g_adjoint = gradient(**SHORT, adjoint=True)
    torch.testing.assert_close(J_adjoint, J_direct, rtol=1e-12, atol=0)
    torch.testing.assert_close(g_adjoint, g_direct, rtol=ADJOINT_RTOL, atol=0)


def test_closed_loop_contracts_at_about_13_per_second():
    """docs/gradients.md's reason for the adjoint's segments: along the paper's scenario 1 at these
    constants the closed loop's Jacobian has eigenvalues with real parts down to about -13 /s (a
    backwards solve expands at that rate), before and after its changes."""
    loop = mt.ClosedLoop(
        mt.paper_plant(), mt.BacksteppingMANN(2, seed=0, **PAPER), mt.Constant(0.1), mt.paper_scenario(1)
    )
    times = (1.0, 5.02, 5.9)
    tr = mt.simulate(loop, torch.zeros(2), (0.0, 6.0), dt_out=0.01, record="full")
    intervals = list(loop.changes.intervals(0.0, 6.0, loop.n, dtype=torch.float64))
    lowest = []
    for t in times:
        i = int(torch.argmin((tr.t - t).abs()))
        iv = next(v for v in intervals if v.t_start <= tr.t[i] < v.t_end)
        J = torch.autograd.functional.jacobian(
            lambda y, t_i=tr.t[i], iv=iv: loop.state_dot(t_i, y, iv.scale, iv.offset), tr.state[i]
        )
        lowest.append(float(torch.linalg.eigvals(J).real.min()))
    assert all(-15.0 < v < -11.0 for v in lowest), lowest


@pytest.mark.slow
def test_gradients_over_half_a_second():
    case = dict(t_span=(0.0, 0.5), window=(0.25, 0.5), tol=dict(rtol=1e-10, atol=1e-12))
    fd = central_differences(**case)
    for adjoint in (False, True):
        _, g = gradient(**case, adjoint=adjoint)
        torch.testing.assert_close(g, fd, rtol=GRAD_FD_RTOL, atol=0)


def test_gradient_through_a_computed_constant_and_x0():
    """A constant computed from a parameter (C_w = exp(log C_w)) and the initial state are differentiable:
    dJ/dlog C_w = C_w dJ/dC_w, and dJ/dx0 against central differences."""
    log_C_w = torch.tensor(np.log(BASE["C_w"]), requires_grad=True)
    x0 = torch.tensor([0.01, -0.02], requires_grad=True)
    loop = loop_with({**BASE, "C_w": log_C_w.exp()})
    window = dict(window=(0.05, 0.1), **SHORT["tol"])
    J = tracking_cost(loop, x0, (0.0, 0.1), **window)
    g_log, g_x0 = torch.autograd.grad(J, [log_C_w, x0])

    params = {k: torch.tensor(v, requires_grad=True) for k, v in BASE.items()}
    J_C = tracking_cost(loop_with(params), x0.detach(), (0.0, 0.1), **window)
    (g_C,) = torch.autograd.grad(J_C, [params["C_w"]])
    assert g_log.item() == pytest.approx(BASE["C_w"] * g_C.item(), rel=1e-7)

    h = 1e-5
    x0_fd = x0.detach() + torch.tensor([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
    with torch.no_grad():
        J_fd = tracking_cost(loop_with(BASE), x0_fd, (0.0, 0.1), **window)
    fd = torch.stack([(J_fd[0] - J_fd[1]) / (2 * h), (J_fd[2] - J_fd[3]) / (2 * h)])
    assert (g_x0.abs() > 0).all()
    # relative to the larger component (the smaller, dJ/dx0_2, is 10x smaller)
    torch.testing.assert_close(g_x0, fd, rtol=0, atol=GRAD_FD_RTOL * g_x0.abs().max().item())


def test_set_design_constants_reaches_every_step():
    ctrl = mt.BacksteppingMANN(3, seed=0)
    c_w = torch.tensor(0.5, requires_grad=True)
    set_design_constants(ctrl, K=torch.tensor([15.0, 25.0]), c_w=c_w, kappa=0.1)
    assert all(st.c_w is c_w for st in ctrl.steps)
    assert all(float(st.kappa) == 0.1 for st in ctrl.steps)
    consts = design_constants(ctrl)
    assert set(consts) == set(DESIGN_CONSTANTS) and consts["K"].tolist() == [15.0, 25.0]
    with pytest.raises(mt.ConfigError, match=r"set_design_constants: unknown constant\(s\) \['C_x'\]"):
        set_design_constants(ctrl, C_x=1.0)
    with pytest.raises(mt.ConfigError, match=r"C_w: expected a value > 0"):
        set_design_constants(ctrl, C_w=torch.tensor(-1.0))
    with pytest.raises(mt.ConfigError, match=r"kappa: expected a value >= 0"):
        set_design_constants(ctrl, kappa=-0.1)
    assert float(ctrl.steps[0].C_w) == 10.0  # a rejected call assigns nothing


def test_options_are_checked():
    loop = loop_with(BASE)
    with pytest.raises(mt.ConfigError, match=r"tracking_cost: unknown keyword argument\(s\): step"):
        tracking_cost(loop, torch.zeros(2), (0.0, 0.1), step=1)
    with pytest.raises(mt.ConfigError, match=r"window: expected t_start <= t_a < t_b <= t_end"):
        tracking_cost(loop, torch.zeros(2), (0.0, 0.1), window=(0.05, 0.2))
    with pytest.raises(mt.ConfigError, match=r"t_span: expected finite t_end > t_start"):
        tracking_cost(loop, torch.zeros(2), (0.1, 0.1))
    with pytest.raises(mt.ConfigError, match="adjoint_segment: expected a duration > 0 or None, got 0"):
        tracking_cost(loop, torch.zeros(2), (0.0, 0.1), adjoint=True, adjoint_segment=0)
    with pytest.raises(mt.ConfigError, match="integrand: expected a callable"):
        tracking_cost(loop, torch.zeros(2), (0.0, 0.1), integrand=2.0)
    assert squared_error(
        torch.tensor(0.0), loop.evaluate(torch.tensor(0.0), loop.initial_state(torch.zeros(2))).control
    ) == pytest.approx(0.01)


def test_a_fixed_step_method_needs_a_step_size():
    """As simulate refuses rk4 without step_size: torchdiffeq would quietly take one step per piece
    (11-17 % off here). With options={"step_size": h} (or a grid_constructor) it agrees with dopri5."""
    loop = loop_with(BASE)
    for method in ("rk4", "euler"):
        for options in (None, {}, {"step_size": None}):
            with pytest.raises(
                mt.ConfigError, match=rf"options.step_size: method '{method}' is fixed-step"
            ) as info:
                tracking_cost(loop, torch.zeros(2), (0.0, 0.1), method=method, options=options)
            assert info.value.key == "options.step_size"
    with pytest.raises(mt.ConfigError, match="either step_size or grid_constructor, got both"):
        tracking_cost(
            loop, torch.zeros(2), (0.0, 0.1), method="rk4", options={"step_size": 1e-3, "grid_constructor": 1}
        )
    J = tracking_cost(loop, torch.zeros(2), (0.0, 0.1), rtol=1e-10, atol=1e-12)
    J_rk4 = tracking_cost(loop, torch.zeros(2), (0.0, 0.1), method="rk4", options={"step_size": 1e-4})
    assert J_rk4.item() == pytest.approx(J.item(), rel=1e-6)


def _nan_above(level):
    """A plant function that is 0 below ``x_1 = level`` and NaN above it."""
    return lambda x: torch.where(x[..., 0] > level, torch.full_like(x[..., 0], float("nan")), 0 * x[..., 0])


@pytest.mark.parametrize("adjoint", [False, True])
def test_a_non_finite_solution_is_a_simulation_error_naming_the_piece(adjoint):
    """A derivative gone NaN mid-solve makes torchdiffeq fail with a bare 'AssertionError: underflow
    in dt'; tracking_cost names the piece between changes (with adjoint=True, the adjoint segment),
    the component and the stage time."""
    one = lambda x: 1 + 0 * x[..., 0]  # noqa: E731
    plant = mt.StrictFeedbackPlant(
        f=[_nan_above(-0.05), lambda x: 0 * x[..., 0]], g=[one] * 2, g_bar=[one] * 2, check=False
    )
    changes = mt.ChangeSchedule([mt.Change(0.02, "scale", 1.0)])
    loop = mt.ClosedLoop(plant, mt.BacksteppingMANN(2, seed=0), mt.Constant(0.1), changes)
    with pytest.raises(
        mt.SimulationError, match=r"tracking_cost: the derivative of x\[0\] became non-fin"
    ) as info:
        tracking_cost(loop, torch.tensor([-0.2, 0.0]), (0.0, 0.5), adjoint=adjoint)
    err = info.value
    a, b = err.t_interval  # the adjoint's calls are segments of at most adjoint_segment = 0.05 s
    assert (a, b) == (0.02, 0.068 if adjoint else 0.5) and a < err.t_bad < b and err.component == "x[0]"
    assert f"in [{a:g}, {b:g}] s" in str(err) and "AssertionError: underflow in dt" in str(err)


def test_a_non_finite_integrand_or_initial_state_is_named():
    loop = loop_with(BASE)
    late_nan = lambda t, c: torch.where(t > 0.07, torch.nan, 1.0) + 0 * c.e[..., 0]  # noqa: E731
    with pytest.raises(mt.SimulationError, match=r"the derivative of J \(the integrand\) became") as info:
        tracking_cost(loop, torch.zeros(2), (0.0, 0.1), integrand=late_nan)
    assert info.value.t_interval == (0.05, 0.1) and 0.07 < info.value.t_bad <= 0.1
    # a fixed step notices nothing: the state at the piece's end is checked
    with pytest.raises(
        mt.SimulationError, match=r"non-finite in \[0.05, 0.1\] s \(J \(the cost\) at t = 0.1 s"
    ):
        tracking_cost(
            loop, torch.zeros(2), (0.0, 0.1), integrand=late_nan, method="rk4", options={"step_size": 1e-3}
        )
    x0 = torch.zeros(3, 2)
    x0[1, 1] = float("nan")
    with pytest.raises(
        mt.SimulationError, match=r"the initial state is not finite at x\[1\] of batch element \(1,\)"
    ) as info:
        tracking_cost(loop, x0, (0.0, 0.1))  # not blamed on the integrand
    assert info.value.component == "x[1]" and info.value.t_bad == 0.0


def test_an_empty_batch_costs_an_empty_tensor():
    """No plants: nothing to integrate (as OnlineController.step returns an empty u), J of shape (0,)
    still in the graph, so an optimisation step on it leaves zero gradients."""
    K = torch.tensor(20.0, requires_grad=True)
    J = tracking_cost(loop_with({**BASE, "K": K}), torch.zeros(0, 2), (0.0, 0.1), window=(0.05, 0.1))
    assert J.shape == (0,)
    J.sum().backward()
    assert K.grad == 0.0
    empty = mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2, batch_shape=(0,)), mt.Constant(0.1))
    assert tracking_cost(empty, torch.zeros(2), (0.0, 0.1), adjoint=True).shape == (0,)

r"""Gradients of a closed-loop cost with respect to the design constants, through torchdiffeq.

The weights ``W_hat``, ``V_hat`` and memories ``mu`` are *not* trained here: they evolve by the
paper's Lyapunov laws inside the solve, as always. What this module differentiates is a cost of
the whole closed-loop solve,

.. math::
    J(\vartheta) = \int_{t_a}^{t_b} \ell(t, x(t), \hat Z(t), \mu(t))\, dt, \qquad
    \ell = e_1^2 \text{ by default},

with respect to the design constants :math:`\vartheta` among ``K, k_z, C_w, C_v, kappa, c_w``
(or the initial state, or a plant's or reference's tensor parameters), for *offline tuning* of
those constants: the paper fixes them by hand (Sec. 5); here they can be chosen by
``torch.optim`` on a simulated scenario, then fixed for the run. ``J`` is integrated as one
more state of the closed loop, piecewise between abrupt changes and the window's ends (no
solver step crosses a change), with either

* ``adjoint=False``: ``torchdiffeq.odeint`` and backpropagation through the solver's steps
  (memory grows with the number of steps), or
* ``adjoint=True``: ``torchdiffeq.odeint_adjoint``, the continuous adjoint solved backwards
  (memory independent of the steps; the gradient is accurate to the adjoint solve's tolerance).

Make a constant differentiable by building the modules with a tensor that requires grad
(``BacksteppingMANN(2, c_w=torch.tensor(0.75, requires_grad=True))``) or by assigning one with
:func:`set_design_constants` (also for values computed from other tensors, e.g. ``exp`` of a
log-parameter). See ``docs/gradients.md``.
"""

from __future__ import annotations

import itertools
import math
import numbers
import time
from collections.abc import Callable

import torch
from torch import Tensor, nn
from torchdiffeq import odeint, odeint_adjoint

from ._util import (
    ADAPTIVE_METHODS,
    FIXED_METHODS,
    as_tensor,
    check_fixed_steps,
    check_int,
    check_t_span,
    first_non_finite,
    reject_unknown,
)
from .closed_loop import ClosedLoop
from .controller import BacksteppingMANN, ControlEval
from .errors import ConfigError, MannError, SimulationError
from .layer import MemoryAugmentedLayer

__all__ = [
    "DESIGN_CONSTANTS",
    "design_constants",
    "set_design_constants",
    "squared_error",
    "tracking_cost",
]

#: The tunable design constants and their sign constraints: ``K``, ``k_z`` live on the controller,
#: the others on every network step (:class:`~mann_torch.MemoryAugmentedLayer`).
DESIGN_CONSTANTS = {
    "K": "positive",
    "k_z": "nonnegative",
    "C_w": "positive",
    "C_v": "positive",
    "kappa": "nonnegative",
    "c_w": "nonnegative",
}
_CONTROLLER_LEVEL = ("K", "k_z")

Integrand = Callable[[Tensor, ControlEval], Tensor]


def _layers(controller: BacksteppingMANN) -> list[MemoryAugmentedLayer]:
    return [st for st in controller.steps if isinstance(st, MemoryAugmentedLayer)]


def design_constants(controller: BacksteppingMANN) -> dict[str, Tensor]:
    """The controller's current design constants by name (the tensors themselves, not copies).

    ``C_w, C_v, kappa, c_w`` are read from the first network step (:func:`set_design_constants`
    gives every step the same value).
    """
    if not isinstance(controller, BacksteppingMANN):
        raise ConfigError(
            f"controller: expected a BacksteppingMANN, got {type(controller).__name__}", key="controller"
        )
    out = {"K": controller.K, "k_z": controller.k_z}
    layers = _layers(controller)
    if layers:
        out.update({name: getattr(layers[0], name) for name in ("C_w", "C_v", "kappa", "c_w")})
    return out


def set_design_constants(controller: BacksteppingMANN, **values) -> None:
    r"""Assign design constants to the controller's buffers, keeping their autograd graph.

    ``K`` and ``k_z`` go to the controller, ``C_w``, ``C_v``, ``kappa``, ``c_w`` to every network
    step. A value may be a number or a tensor broadcasting against ``(*batch,)``; a tensor that
    requires grad (a leaf, or computed from one) stays connected, so a cost computed by
    :func:`tracking_cost` afterwards differentiates through it. Converted to the controller's
    dtype and device. This mutates the modules (outside any solve), like building them anew.

    Raises
    ------
    ConfigError
        For an unknown name, a non-finite value or one violating the constant's sign
        (:data:`DESIGN_CONSTANTS`).
    """
    if not isinstance(controller, BacksteppingMANN):
        raise ConfigError(
            f"controller: expected a BacksteppingMANN, got {type(controller).__name__}", key="controller"
        )
    unknown = set(values) - set(DESIGN_CONSTANTS)
    if unknown:
        raise ConfigError(
            f"set_design_constants: unknown constant(s) {sorted(unknown)}; expected some of "
            f"{list(DESIGN_CONSTANTS)}",
            key=sorted(unknown)[0],
        )
    kw = dict(dtype=controller.K.dtype, device=controller.K.device)
    checked = {}
    for name, value in values.items():
        sign = DESIGN_CONSTANTS[name]
        checked[name] = as_tensor(
            value, name, positive=sign == "positive", nonnegative=sign == "nonnegative", **kw
        )
    for name, value in checked.items():
        targets = [controller] if name in _CONTROLLER_LEVEL else _layers(controller)
        for module in targets:
            setattr(module, name, value)


def squared_error(t: Tensor, control: ControlEval) -> Tensor:
    """The default integrand ``e_1^2`` ``(*batch,)`` (``e_1 = x_1 - y_d``)."""
    e_1 = control.e[..., 0]
    return e_1 * e_1


#: Right-hand-side evaluations a torchdiffeq call makes at the least (its initial step selection
#: and one stage), for the up-front check of ``max_nfe``.
SEGMENT_EVALUATIONS = 3


class _OverBudget(Exception):
    """The forward solve ran past ``max_nfe`` evaluations or ``max_wall_s`` seconds."""


class _Budget:
    """The forward solve's evaluations and wall clock (outside the math)."""

    def __init__(self, max_nfe: int | None, max_wall_s: float | None):
        self.max_nfe, self.nfe, self.forward = max_nfe, 0, True
        self.deadline = None if max_wall_s is None else time.perf_counter() + max_wall_s

    def spend(self) -> None:
        if not self.forward:
            return
        self.nfe += 1
        if self.max_nfe is not None and self.nfe > self.max_nfe:
            raise _OverBudget(f"more than max_nfe={self.max_nfe:,} right-hand-side evaluations")
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise _OverBudget("more than max_wall_s of wall-clock time")


def _broadcasts(shape, to) -> bool:
    try:
        return torch.broadcast_shapes(shape, to) == torch.Size(to)
    except RuntimeError:
        return False


class _CostField(nn.Module):
    """``d/dt [state, J] = [state_dot, l(t, control)]`` with one piece's ``f`` map (pure math).

    Outside the window (``integrand=None``) the cost's derivative is zero and only the closed
    loop's ``state_dot`` is evaluated. ``last`` keeps the last call's ``(t, y, dy/dt)`` (references,
    outside the math) to name what went non-finite when the solver fails.
    """

    def __init__(
        self, loop: ClosedLoop, scale: Tensor, offset: Tensor, integrand: Integrand | None, budget: _Budget
    ):
        super().__init__()
        self.loop, self.scale, self.offset, self.integrand = loop, scale, offset, integrand
        self.budget = budget
        self.last: tuple[Tensor, Tensor, Tensor] | None = None

    def forward(self, t: Tensor, y: Tensor) -> Tensor:
        self.budget.spend()
        state = y[..., :-1]
        if self.integrand is None:
            state_dot = self.loop.state_dot(t, state, self.scale, self.offset)
            out = torch.cat([state_dot, state_dot.new_zeros(state_dot.shape[:-1] + (1,))], -1)
        else:
            ev = self.loop.evaluate(t, state, self.scale, self.offset)
            cost_dot = self.integrand(t, ev.control).expand(state.shape[:-1])
            out = torch.cat([ev.state_dot, cost_dot.unsqueeze(-1)], -1)
        self.last = (t, y, out)
        return out


#: The ``options`` keys torchdiffeq reads for each kind of method (it only warns about others).
_ADAPTIVE_OPTIONS = (
    "dfactor",
    "first_step",
    "ifactor",
    "jump_t",
    "max_num_steps",
    "norm",
    "safety",
    "step_t",
)
_FIXED_OPTIONS = ("grid_constructor", "interp", "perturb", "step_size")


def _check_solver_options(options, method: str, span: float, max_nfe: int | None) -> dict | None:
    """torchdiffeq's ``options`` for ``method``: ``None`` or a dict of keys it reads; a fixed step
    checked for its work as simulate's is (:func:`~mann_torch._util.check_fixed_steps`).

    A fixed-step method needs ``step_size`` (or its own ``grid_constructor``), as in simulate:
    without either torchdiffeq quietly takes one step per piece between changes and window ends.
    """
    if options is not None and not isinstance(options, dict):
        raise ConfigError(f"options: expected a dict or None, got {type(options).__name__}", key="options")
    given = {k: v for k, v in (options or {}).items() if v is not None}
    if method in FIXED_METHODS and not {"step_size", "grid_constructor"} & set(given):
        raise ConfigError(
            f"options.step_size: method {method!r} is fixed-step and needs options={{'step_size': h}} "
            "with h > 0, got None",
            key="options.step_size",
        )
    if options is None:
        return None
    known = _FIXED_OPTIONS if method in FIXED_METHODS else _ADAPTIVE_OPTIONS
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ConfigError(
            f"options: unknown key(s) {unknown} for method {method!r}; expected some of {list(known)}",
            key=f"options.{unknown[0]}",
        )
    step = options.get("step_size")
    if step is not None:
        if isinstance(step, bool) or not isinstance(step, numbers.Real) or not 0 < step < math.inf:
            raise ConfigError(
                f"options.step_size: expected a finite number > 0, got {step!r}", key="options.step_size"
            )
        check_fixed_steps(method, float(step), span, max_nfe, name="options.step_size")
        if options.get("grid_constructor") is not None:  # else torchdiffeq's ValueError mid-solve
            raise ConfigError(
                "options.grid_constructor: expected either step_size or grid_constructor, got both",
                key="options.grid_constructor",
            )
    return options


def _subdivide(cuts: list[float], longest: float) -> list[float]:
    """``cuts`` with each gap split into equal parts of at most ``longest``."""
    out = [cuts[0]]
    for a, b in itertools.pairwise(cuts):
        parts = max(1, math.ceil((b - a) / longest - 1e-9))
        out += [a + (b - a) * i / parts for i in range(1, parts)] + [b]
    return out


def _where_non_finite(loop: ClosedLoop, found, batch: tuple) -> tuple[str, str]:
    """``(name, " of batch element (i, ...)")`` of a :func:`~mann_torch._util.first_non_finite`
    finding in ``[state, J]`` rows (the last column is the cost ``J``, its derivative the integrand)."""
    _, what, component, flat = found
    if component == loop.state_size:
        name = "J (the integrand)" if what == "derivative" else "J (the cost)"
    else:
        name = loop.component_name(component)
    if not batch:
        return name, ""
    index = tuple(int(v) for v in torch.unravel_index(torch.tensor(flat), batch))
    return name, f" of batch element {index}"


def _solver_failed(
    loop: ClosedLoop, field: _CostField, exc: Exception, a: float, b: float
) -> SimulationError:
    """The :class:`SimulationError` for torchdiffeq's failure in the piece ``[a, b]`` (its bare
    ``AssertionError: underflow in dt`` when the solution goes non-finite), naming the first
    non-finite entry of the last evaluation where there is one."""
    what = f"{type(exc).__name__}: {exc}"
    found = None
    if field.last is not None:
        t, y, f = field.last
        found = first_non_finite(float(t), [("derivative", f), ("state", y)])
    if found is None:
        return SimulationError(
            f"tracking_cost: the solver failed in [{a:g}, {b:g}] s ({what})", t_interval=(a, b)
        )
    name, where = _where_non_finite(loop, found, tuple(field.last[1].shape[:-1]))
    kind = "the derivative of" if found[1] == "derivative" else "the state"
    return SimulationError(
        f"tracking_cost: {kind} {name}{where} became non-finite at t = {found[0]:g} s (in a solver "
        f"stage) in [{a:g}, {b:g}] s, and the solver failed ({what})",
        t_bad=found[0],
        component=name,
        t_interval=(a, b),
    )


def _differentiable_tensors(loop: ClosedLoop) -> tuple[Tensor, ...]:
    """Every buffer or parameter of the loop's modules that requires grad (deduplicated)."""
    seen, out = set(), []
    for t in list(loop.buffers()) + list(loop.parameters()):
        if t.requires_grad and id(t) not in seen:
            seen.add(id(t))
            out.append(t)
    return tuple(out)


def tracking_cost(
    loop: ClosedLoop,
    x0,
    t_span: tuple[float, float],
    *,
    window: tuple[float, float] | None = None,
    integrand: Integrand | None = None,
    adjoint: bool = False,
    method: str = "dopri5",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    options: dict | None = None,
    adjoint_params: tuple[Tensor, ...] | None = None,
    adjoint_segment: float | None = 0.05,
    max_nfe: int | None = 100_000,
    max_wall_s: float | None = None,
    **kwargs,
) -> Tensor:
    r"""The cost :math:`J = \int_{t_a}^{t_b} \ell(t, \cdot)\,dt` of one closed-loop solve, differentiable.

    Parameters
    ----------
    loop:
        The :class:`~mann_torch.ClosedLoop`; its controller's buffers give the initial weights
        and the (possibly grad-requiring) design constants.
    x0:
        Initial plant state ``(*batch, n)`` (a tensor requiring grad makes ``J`` differentiable in it).
    t_span:
        ``(t_start, t_end)`` of the solve (s).
    window:
        ``(t_a, t_b)`` inside ``t_span`` over which the integrand is integrated (default: all of it).
    integrand:
        ``l(t, control) -> (*batch,)`` from the :class:`~mann_torch.controller.ControlEval` at
        ``t`` (``e``, ``x_d``, ``K``, ``h_hat``, ``u``, per-step signals); default
        :func:`squared_error`, ``e_1^2``.
    adjoint:
        ``False``: backpropagate through ``torchdiffeq.odeint``; ``True``: ``odeint_adjoint``.
    method, rtol, atol, options:
        torchdiffeq's solver, tolerances and options (also used for the adjoint solve); a fixed-step
        method (``rk4``, ``euler``, ...) needs ``options={"step_size": h}`` (or a ``grid_constructor``).
    adjoint_params:
        For ``adjoint=True``: the tensors to differentiate with respect to; default: every buffer
        or parameter of the loop's modules that requires grad.

    adjoint_segment:
        For ``adjoint=True``: the longest stretch (s) solved by one ``odeint_adjoint`` call. The
        adjoint solve reconstructs the state backwards in time from the end of each call; the
        closed loop contracts fast (Jacobian eigenvalues of order -30 /s for the paper's study),
        so backwards it expands and a long call loses the state (the solver underflows its step).
        Short calls start each reconstruction from a stored state (checkpoints); ``None``: one
        call per piece between changes and window ends.
    max_nfe:
        Budget of right-hand-side evaluations of the forward solve (as ``simulate``'s: a 30 s paper
        scenario needs about 5,000; ``None``: no limit); past it
        the solve stops with a :class:`SimulationError` instead of crawling through a stiff or
        runaway transient. A solve whose pieces (at least ``SEGMENT_EVALUATIONS`` evaluations
        each) cannot fit is refused before it starts.
    max_wall_s:
        Wall-clock budget (s) of the forward solve (``None``: no limit).

    Returns
    -------
    J: ``(*batch,)``. A batch of no plants (``x0`` of shape ``(0, n)``, say) is not solved: ``J`` is
    empty, as :meth:`~mann_torch.OnlineController.step` returns an empty ``u``, and still connected
    to the differentiable tensors (``J.sum().backward()`` leaves zero gradients).

    Raises
    ------
    ConfigError
        For a bad option or window, or an unknown keyword; for a fixed-step ``method`` (``rk4``,
        ``euler``, ...) without ``options={"step_size": h}``, as ``simulate`` refuses one without
        ``step_size`` (torchdiffeq would take one step per piece).
    SimulationError
        If the initial state is not finite (``t_bad``, ``component``), if the solution becomes
        non-finite, if the solver fails (torchdiffeq's ``AssertionError: underflow in dt``, its usual
        symptom of a non-finite derivative) or if a budget is spent. The message and ``t_interval``
        name the torchdiffeq call that failed (the piece between changes and window ends, or with
        ``adjoint=True`` the ``adjoint_segment`` in it) and, where the last evaluation
        shows one, the first non-finite state component (``"x[1]"``, ``"V_hat_2[3, 0]"``, or ``"J
        (the integrand)"``) and the stage time (``t_bad``, ``component``).
    """
    reject_unknown(kwargs, "tracking_cost")
    if not isinstance(loop, ClosedLoop):
        raise ConfigError(f"loop: expected a ClosedLoop, got {type(loop).__name__}", key="loop")
    t0, t1 = check_t_span(t_span)
    if window is None:
        ta, tb = t0, t1
    else:
        try:
            ta, tb = (float(v) for v in window)
        except (TypeError, ValueError):
            raise ConfigError(f"window: expected (t_a, t_b), got {window!r}", key="window") from None
        if not t0 <= ta < tb <= t1:
            raise ConfigError(
                f"window: expected t_start <= t_a < t_b <= t_end = ({t0:g}, {t1:g}), got {window!r}",
                key="window",
            )
    if not isinstance(adjoint, bool):
        raise ConfigError(f"adjoint: expected True or False, got {adjoint!r}", key="adjoint")
    if adjoint_segment is not None and not (
        isinstance(adjoint_segment, (int, float))
        and not isinstance(adjoint_segment, bool)
        and adjoint_segment > 0
    ):
        raise ConfigError(
            f"adjoint_segment: expected a duration > 0 or None, got {adjoint_segment!r}",
            key="adjoint_segment",
        )
    integrand = squared_error if integrand is None else integrand
    if not callable(integrand):
        raise ConfigError(f"integrand: expected a callable l(t, control), got {integrand!r}", key="integrand")
    for name, v in (("rtol", rtol), ("atol", atol)) + ((("max_wall_s", max_wall_s),) if max_wall_s else ()):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
            raise ConfigError(f"{name}: expected a finite number > 0, got {v!r}", key=name)
    if max_wall_s is not None and max_wall_s == 0:
        raise ConfigError("max_wall_s: expected a finite number > 0, got 0", key="max_wall_s")
    if max_nfe is not None:
        check_int(max_nfe, "max_nfe", minimum=1)
    if method not in ADAPTIVE_METHODS + FIXED_METHODS:
        raise ConfigError(
            f"method: expected one of {ADAPTIVE_METHODS + FIXED_METHODS}, got {method!r}", key="method"
        )
    options = _check_solver_options(options, method, t1 - t0, max_nfe)
    if adjoint_params is not None and not all(isinstance(p, Tensor) for p in adjoint_params):
        raise ConfigError(
            f"adjoint_params: expected tensors, got {[type(p).__name__ for p in adjoint_params]}",
            key="adjoint_params",
        )

    state = loop.initial_state(x0)
    kw = dict(dtype=state.dtype, device=state.device)
    y = torch.cat([state, state.new_zeros(state.shape[:-1] + (1,))], -1)
    if y.numel() == 0:  # no plants: nothing to integrate; J stays in the graph (zero gradients)
        J = y[..., -1]
        for p in _differentiable_tensors(loop) + tuple(adjoint_params or ()):
            J = J + 0 * p.sum()
        return J
    bad = first_non_finite(t0, [("state", state)])
    if bad is not None:  # else blamed on the integrand below, or torchdiffeq's underflow
        name, where = _where_non_finite(loop, bad, tuple(state.shape[:-1]))
        raise SimulationError(
            f"tracking_cost: the initial state is not finite at {name}{where} (t = {t0:g} s)",
            t_bad=t0,
            component=name,
        )
    cuts = sorted({t0, t1, ta, tb, *loop.changes.change_times(t0, t1)})
    calls = len(cuts) - 1
    if adjoint and adjoint_segment is not None:  # counted before the checkpoints are listed
        calls = sum(max(1, math.ceil((b - a) / adjoint_segment - 1e-9)) for a, b in itertools.pairwise(cuts))
    if max_nfe is not None and calls * SEGMENT_EVALUATIONS > max_nfe:
        raise ConfigError(
            f"max_nfe: the solve is {calls:,} torchdiffeq calls (pieces between changes, window "
            f"ends{' and adjoint segments' if adjoint else ''}) of at least {SEGMENT_EVALUATIONS} "
            f"evaluations each, more than max_nfe={max_nfe:,}; shorten t_span or raise max_nfe",
            key="max_nfe",
        )
    if adjoint and adjoint_segment is not None:  # checkpoints: the backward state reconstruction stays short
        cuts = _subdivide(cuts, adjoint_segment)
    # the integrand checked once up front (torchcde style), none in the hot path
    ev = loop.evaluate(torch.tensor(t0, **kw), state, *loop.changes.affine_at(t0, loop.n, **kw))
    cost0 = integrand(torch.tensor(t0, **kw), ev.control)
    if not isinstance(cost0, Tensor) or not _broadcasts(cost0.shape, state.shape[:-1]):
        got = tuple(cost0.shape) if isinstance(cost0, Tensor) else type(cost0).__name__
        raise ConfigError(
            f"integrand: expected a tensor of shape {tuple(state.shape[:-1])} (*batch,), got {got} at "
            f"t = {t0:g} s",
            key="integrand",
        )
    if not bool(torch.isfinite(cost0).all()):
        raise ConfigError(
            f"integrand: expected finite values, got {cost0.tolist()} at t = {t0:g} s", key="integrand"
        )
    if adjoint:
        params = _differentiable_tensors(loop) if adjoint_params is None else tuple(adjoint_params)
    solver_kw = dict(method=method, rtol=rtol, atol=atol, options=options)
    budget = _Budget(max_nfe, max_wall_s)
    for a, b in itertools.pairwise(cuts):
        scale, offset = loop.changes.affine_at(a, loop.n, **kw)
        field = _CostField(loop, scale, offset, integrand if ta <= a and b <= tb else None, budget)
        ts = torch.tensor([a, b], **kw)
        try:
            if adjoint:
                y = odeint_adjoint(field, y, ts, adjoint_params=params, **solver_kw)[-1]
            else:
                y = odeint(field, y, ts, **solver_kw)[-1]
        except _OverBudget as exc:
            raise SimulationError(
                f"tracking_cost: the solve needed {exc}; it stopped in [{a:g}, {b:g}] s (stiff or runaway?)",
                t_interval=(a, b),
            ) from None
        except MannError:  # a plant's PlantError, say: already named
            raise
        except (AssertionError, RuntimeError, OverflowError) as exc:  # torchdiffeq's underflow in dt
            raise _solver_failed(loop, field, exc, a, b) from None
        bad = first_non_finite(b, [("state", y)])
        if bad is not None:  # a fixed step does not notice: the state at the piece's end
            name, where = _where_non_finite(loop, bad, tuple(y.shape[:-1]))
            raise SimulationError(
                f"tracking_cost: the closed loop became non-finite in [{a:g}, {b:g}] s ({name}{where} at "
                f"t = {b:g} s)",
                t_bad=b,
                component=name,
                t_interval=(a, b),
            )
    budget.forward = False  # the adjoint's backward solve (when J.backward() runs) is not counted
    return y[..., -1]

r"""``OnlineController``: the backstepping (MA)NN controller as a sampled-data component.

For use inside someone else's loop (a simulator of their own, a real plant sampled at 1 kHz):
at each sample time ``t_k`` the measured state ``x_k`` comes in and the control ``u_k`` goes
out; between samples the controller's own state -- the weights ``Z = [Z_1, ..., Z_n]`` and the
memories ``mu`` -- evolves by the paper's laws with the measurement held (zero-order hold):

.. math::
    u_k = u(t_k, x_k, \theta(t_k)) \quad\text{(eqs. x2d, xk1d, u)}, \qquad
    \dot\theta(t) = F(t, x_k, \theta(t)), \; t \in [t_k, t_k + \Delta t]
    \quad\text{(eqs. nnupdate, memorywrite)}

with ``theta = [Z | mu]`` and ``F`` the controller's part of the closed loop's right-hand side
(:meth:`~mann_torch.BacksteppingMANN.evaluate`'s ``W_hat_dot``, ``V_hat_dot``, ``mu_dot``).
The reference ``y_d(t)`` is known, so it is evaluated at ``t`` inside the interval; only the
measurement is held. The interval is integrated by torchdiffeq: fixed-step RK4 with ``substeps``
steps (default) or adaptive dopri5 -- never an Euler step.

The plant the controller is given supplies only the known bounds ``g_bar`` (and their
theta-integral in the gain, Assumption 1); its ``f`` and ``g`` are never evaluated. As the sample
period shrinks the sampled loop converges to the continuous-time closed loop of
:class:`~mann_torch.ClosedLoop` (first order in the period: the zero-order hold; see
``docs/online.md`` for the measured figures).
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from ._util import check_int, check_shape, reject_unknown
from .controller import BacksteppingMANN, ControlEval
from .errors import ConfigError, ShapeError, SimulationError
from .plants import StrictFeedbackPlant
from .references import Reference

__all__ = ["OnlineController", "ONLINE_METHODS"]

#: torchdiffeq methods the controller's state may be advanced with (fixed-step RK4 or adaptive dopri5).
ONLINE_METHODS = ("rk4", "dopri5")


class _HeldField(nn.Module):
    """``d theta / dt`` over one sample interval with the measurement ``x`` held (pure).

    ``theta = [Z | mu]`` ``(*batch, D - n)``; the closed loop's state is ``[x | theta]``.
    """

    def __init__(self, online: OnlineController, x: Tensor, g_bar: Tensor):
        super().__init__()
        self.online, self.x, self.g_bar = online, x, g_bar

    def forward(self, t: Tensor, theta: Tensor) -> Tensor:
        return self.online.controller.weights_dot(
            self.online._control(t, self.x, theta, self.g_bar, True).steps, theta
        )


class OnlineController(nn.Module):
    r"""A :class:`~mann_torch.BacksteppingMANN` for sampled-data use: ``u = online.step(x, t, dt)``.

    Parameters
    ----------
    controller:
        The controller; its buffers (constants, initial weights and memories) are the initial
        state and are never modified (:meth:`reset` returns to them).
    plant:
        A :class:`~mann_torch.StrictFeedbackPlant` of the same order, read only for the known
        bounds ``g_bar`` (and the gain's theta-integral): the controller does not know ``f``, ``g``.
    reference:
        ``y_d(t)`` with derivatives to order n (the same :class:`~mann_torch.Reference` objects
        as for :class:`~mann_torch.ClosedLoop`).
    method:
        ``"rk4"`` (default): ``substeps`` fixed RK4 steps per sample interval (torchdiffeq's
        ``rk4``); ``"dopri5"``: torchdiffeq's adaptive dopri5 at ``rtol``, ``atol``.
    substeps:
        RK4 steps per sample interval (``method="rk4"``).
    rtol, atol:
        Tolerances of ``method="dopri5"``.

    Attributes
    ----------
    theta: ``(*batch, D - n)`` -- the controller's current state ``[Z | mu]`` in the layout of
        :class:`~mann_torch.layout.StateLayout` (``controller.layout``) without the ``x`` block.
        Before the first :meth:`step` its batch shape is the modules' own; the first step
        broadcasts it against the measurement's, and later steps keep that batch.
    t: 0-dim -- the time the state has reached (``nan`` before the first step).

    Notes
    -----
    ``state_dict()`` holds ``theta``, ``t`` and the wrapped modules' buffers; ``load_state_dict``
    into an ``OnlineController`` built the same way restores it, whatever the batch shape.
    The module follows ``.to(device)`` / ``.double()`` like any other; measurements are converted
    to its dtype and device and ``u`` is returned in them.
    """

    def __init__(
        self,
        controller: BacksteppingMANN,
        plant: StrictFeedbackPlant,
        reference: Reference,
        *,
        method: str = "rk4",
        substeps: int = 1,
        rtol: float = 1e-9,
        atol: float = 1e-11,
        **kwargs,
    ):
        super().__init__()
        reject_unknown(kwargs, "OnlineController")
        if not isinstance(controller, BacksteppingMANN):
            raise ConfigError(
                f"controller: expected a BacksteppingMANN, got {type(controller).__name__}", key="controller"
            )
        if not isinstance(plant, StrictFeedbackPlant):
            raise ConfigError(
                f"plant: expected a StrictFeedbackPlant (for its bounds g_bar), got {type(plant).__name__}",
                key="plant",
            )
        if not isinstance(reference, Reference):
            raise ConfigError(
                f"reference: expected a Reference, got {type(reference).__name__}", key="reference"
            )
        if plant.n != controller.n:
            raise ConfigError(
                f"plant: expected order n = {controller.n} (the controller's), got n = {plant.n}", key="plant"
            )
        if method not in ONLINE_METHODS:
            raise ConfigError(f"method: expected one of {ONLINE_METHODS}, got {method!r}", key="method")
        for name, tol in (("rtol", rtol), ("atol", atol)):
            if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not tol > 0:
                raise ConfigError(f"{name}: expected a number > 0, got {tol!r}", key=name)
        self.controller, self.plant, self.reference = controller, plant, reference
        self.n = controller.n
        self.layout = controller.layout
        self.method = method
        self.substeps = check_int(substeps, "substeps", minimum=1)
        self.rtol, self.atol = float(rtol), float(atol)
        K = controller.K
        self.register_buffer("theta", controller.flat_weights(self._module_batch()).clone())
        self.register_buffer("t", torch.full((), math.nan, dtype=K.dtype, device=K.device))

    # -- state ---------------------------------------------------------------------------
    def _module_batch(self) -> torch.Size:
        return torch.broadcast_shapes(
            self.controller.batch_shape(), self.plant.batch_shape(), self.reference.batch_shape()
        )

    @property
    def started(self) -> bool:
        """Whether :meth:`step` has run since construction or the last :meth:`reset`."""
        return not bool(torch.isnan(self.t))

    @property
    def batch_shape(self) -> torch.Size:
        """Batch shape of the controller's state ``theta``."""
        return self.theta.shape[:-1]

    def reset(self) -> None:
        """Return to the controller's initial weights and memories (its buffers) and forget the batch."""
        self.theta = self.controller.flat_weights(self._module_batch()).clone()
        self.t = torch.full_like(self.t, math.nan)

    def weights(self) -> dict[str, Tensor]:
        """The current weights and memories by interchange name: ``W_hat_k`` ``(*batch, N + 1)``,
        ``V_hat_k`` ``(*batch, m_k + 1, N)``, ``mu_k`` ``(*batch, N, n_s)`` (copies)."""
        state = torch.cat([self.theta.new_zeros(self.batch_shape + (self.n,)), self.theta], -1)
        out = {}
        for st in self.layout.steps:
            if not st.has_weights:
                continue
            out[f"W_hat_{st.k}"] = self.layout.W_hat(state, st.k).clone()
            out[f"V_hat_{st.k}"] = self.layout.V_hat(state, st.k).clone()
            mu = self.layout.mu_of(state, st.k)
            if mu is not None:
                out[f"mu_{st.k}"] = mu.clone()
        return out

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors):
        # theta's batch shape is whatever the saved controller had reached: take the saved shape
        theta = state_dict.get(prefix + "theta")
        if isinstance(theta, Tensor):
            if theta.dim() < 1 or theta.shape[-1] != self.theta.shape[-1]:
                want = self.theta.shape[-1]
                errors.append(f"theta: expected shape (*batch, {want}), got {tuple(theta.shape)}")
                return
            self.theta = self.theta.new_empty(theta.shape)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing, unexpected, errors)

    # -- inputs --------------------------------------------------------------------------
    def _time(self, value, name: str) -> float:
        if isinstance(value, Tensor):
            if value.numel() != 1:
                raise ConfigError(
                    f"{name}: expected a number, got a tensor of shape {tuple(value.shape)}", key=name
                )
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ConfigError(f"{name}: expected a finite number, got {value!r}", key=name)
        return float(value)

    def _measurement(self, x) -> Tensor:
        """``x`` as a tensor ``(*batch, n)`` in the module's dtype and device, checked."""
        x = torch.as_tensor(x, dtype=self.theta.dtype, device=self.theta.device)
        check_shape(x, (self.n,), "x")
        bad = ~torch.isfinite(x)
        if bad.any():
            first = tuple(int(i) for i in bad.nonzero()[0])
            raise ConfigError(
                f"x: expected a finite measurement, got {x[first].item()} at x[{', '.join(map(str, first))}]"
                f" (x of shape {tuple(x.shape)}); the controller's state is unchanged",
                key="x",
            )
        batch = x.shape[:-1]
        try:
            joint = torch.broadcast_shapes(batch, self.batch_shape)
        except RuntimeError:
            joint = None
        if joint is None or (self.started and joint != self.batch_shape):
            raise ShapeError(
                f"x: expected shape (*batch, {self.n}) with a batch that broadcasts to "
                f"{tuple(self.batch_shape)} (the controller's batch"
                + (" since its first step; reset() starts a new one" if self.started else "")
                + f"), got {tuple(x.shape)}"
            )
        return x.expand(joint + (self.n,))

    # -- the control law and the laws ----------------------------------------------------
    def _control(self, t: Tensor, x: Tensor, theta: Tensor, g_bar: Tensor, with_derivatives: bool):
        state = torch.cat([x, theta.expand(x.shape[:-1] + theta.shape[-1:])], -1)
        y_d = self.reference.derivatives(t, self.n)
        want = x.shape[:-1] + (self.n + 1,)
        if y_d.shape != want:
            y_d = y_d.expand(want)
        return self.controller.evaluate(t, state, y_d, self.plant, g_bar, with_derivatives)

    def evaluate(self, x, t) -> ControlEval:
        """The control signals for measurement ``x`` ``(*batch, n)`` at time ``t`` with the current
        state, without advancing it (:meth:`~mann_torch.BacksteppingMANN.evaluate`).

        Raises
        ------
        ShapeError, ConfigError
            As :meth:`step`.
        """
        x = self._measurement(x)
        t_ = torch.tensor(self._time(t, "t"), dtype=x.dtype, device=x.device)
        return self._control(t_, x, self.theta, self.plant.g_bar(x), False)

    @torch.no_grad()
    def step(self, x, t, dt) -> Tensor:
        r"""The control for the measurement ``x`` at ``t``, and the state advanced to ``t + dt``.

        ``u`` is eq. u at ``(t, x, theta(t))``; then ``theta`` follows eqs. nnupdate and
        memorywrite over ``[t, t + dt]`` with ``x`` held (module docstring).

        Parameters
        ----------
        x:
            Measured state ``(*batch, n)`` (a tensor or array-like); ``(n,)`` for one plant.
        t:
            Sample time (s), not earlier than the time the state has reached (:attr:`t`).
        dt:
            Sample period (s) over which ``u`` is held, ``> 0``.

        Returns
        -------
        u: ``(*batch,)``

        Raises
        ------
        ShapeError
            If ``x`` is not ``(*batch, n)`` or its batch does not broadcast to the controller's.
        ConfigError
            If ``x`` is not finite, or ``t`` / ``dt`` are not valid times.
        SimulationError
            If the integrated state is not finite.
        In every case the controller's state is left as it was.

        Runs without autograd (a sampled-data loop of many steps would otherwise grow one graph);
        for gradients through a closed loop see :mod:`mann_torch.tuning`.
        """
        x = self._measurement(x)
        t0 = self._time(t, "t")
        h = self._time(dt, "dt")
        if not h > 0:
            raise ConfigError(f"dt: expected a sample period > 0, got {dt!r}", key="dt")
        if self.started and t0 < float(self.t) - 1e-9 * max(1.0, abs(t0)):
            raise ConfigError(
                f"t: expected t >= {float(self.t):.12g} (the time the controller's state has reached; "
                f"reset() starts again), got {t0!r}",
                key="t",
            )
        g_bar = self.plant.g_bar(x)
        theta0 = self.theta.expand(x.shape[:-1] + self.theta.shape[-1:])
        ts = torch.tensor([t0, t0 + h], dtype=x.dtype, device=x.device)
        u = self._control(ts[0], x, theta0, g_bar, False).u
        field = _HeldField(self, x, g_bar)
        if self.method == "rk4":
            grid = torch.linspace(t0, t0 + h, self.substeps + 1, dtype=x.dtype, device=x.device)
            options = dict(grid_constructor=lambda f, y0, t: grid)
            theta1 = odeint(field, theta0, ts, method="rk4", options=options)[-1]
        else:
            theta1 = odeint(field, theta0, ts, method="dopri5", rtol=self.rtol, atol=self.atol)[-1]
        bad = ~torch.isfinite(theta1)
        if bad.any():
            idx = tuple(int(i) for i in bad.nonzero()[0])
            name = self.layout.component_name(self.n + idx[-1])
            raise SimulationError(
                f"OnlineController.step: the controller's state became non-finite over "
                f"[{t0:g}, {t0 + h:g}] s (first: {name} at batch index {idx[:-1]}); state unchanged",
                t_bad=t0 + h,
                component=name,
                t_interval=(t0, t0 + h),
            )
        if not torch.isfinite(u).all():
            raise SimulationError(
                f"OnlineController.step: non-finite control u at t = {t0:g} s; state unchanged",
                t_bad=t0,
                component="u",
            )
        self.theta = theta1.contiguous()
        self.t = torch.tensor(t0 + h, dtype=self.t.dtype, device=self.t.device)
        return u

    def forward(self, x, t, dt) -> Tensor:
        """:meth:`step`."""
        return self.step(x, t, dt)

    def extra_repr(self) -> str:
        return f"n={self.n}, method={self.method!r}, substeps={self.substeps}"

r"""``ClosedLoop``: plant + controller + reference as one ODE right-hand side.

The state is one flat tensor ``(*batch, D)`` laid out as

``[x (n) | Z = W_hat_1, vec V_hat_1, ..., W_hat_n, vec V_hat_n (n_Z) | vec mu_1, ..., vec mu_n (n_mu)]``

(``vec`` is row-major; memories only for ``memory="dynamic"``), described by
:class:`~mann_torch.layout.StateLayout` (``loop.layout``). ``forward(t, state)`` returns
``d state / dt`` and mutates nothing; it is the only thing torchdiffeq sees.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._util import check_shape, real_tensor
from .changes import ChangeSchedule
from .controller import BacksteppingMANN, ControlEval
from .errors import ConfigError, ShapeError
from .noise import BandLimitedNoise
from .plants import StrictFeedbackPlant
from .references import Reference, check_derivatives

__all__ = ["ClosedLoop", "LoopEval", "check_same_dtype_and_device"]


class LoopEval(NamedTuple):
    """The controller's signals plus the plant derivative and the full state derivative."""

    control: ControlEval
    x_dot: Tensor
    state_dot: Tensor


class ClosedLoop(nn.Module):
    """The closed loop of a strict-feedback plant under :class:`BacksteppingMANN`.

    Parameters
    ----------
    plant: the :class:`StrictFeedbackPlant` (order n).
    controller: a :class:`BacksteppingMANN` of the same order.
    reference: ``y_d(t)`` with derivatives to order n.
    changes: abrupt changes of ``f`` (default: none).
    noise: measurement noise ``n(t)`` (:class:`~mann_torch.noise.BandLimitedNoise`, default none):
        the controller sees ``x + n(t)`` -- its network inputs, errors, gains and ``g_bar`` -- and
        the plant evolves with the true ``x``.
    """

    def __init__(
        self,
        plant: StrictFeedbackPlant,
        controller: BacksteppingMANN,
        reference: Reference,
        changes: ChangeSchedule | None = None,
        noise: BandLimitedNoise | None = None,
    ):
        super().__init__()
        if not isinstance(plant, StrictFeedbackPlant):
            raise ConfigError(
                f"plant: expected a StrictFeedbackPlant, got {type(plant).__name__}", key="plant"
            )
        if not isinstance(controller, BacksteppingMANN):
            raise ConfigError(
                f"controller: expected a BacksteppingMANN, got {type(controller).__name__}", key="controller"
            )
        if not isinstance(reference, Reference):
            raise ConfigError(
                f"reference: expected a Reference, got {type(reference).__name__}", key="reference"
            )
        if plant.n != controller.n:
            raise ConfigError(
                f"controller: expected order n = {plant.n} (the plant's), got n = {controller.n}",
                key="controller",
            )
        changes = ChangeSchedule() if changes is None else changes
        if not isinstance(changes, ChangeSchedule):
            raise ConfigError(
                f"changes: expected a ChangeSchedule, got {type(changes).__name__}", key="changes"
            )
        if noise is not None and not isinstance(noise, BandLimitedNoise):
            raise ConfigError(
                f"noise: expected a BandLimitedNoise or None, got {type(noise).__name__}", key="noise"
            )
        if noise is not None and noise.n != plant.n:
            raise ConfigError(
                f"noise: expected n = {plant.n} components (the plant's order), got {noise.n}", key="noise"
            )
        self.plant, self.controller, self.reference, self.changes = plant, controller, reference, changes
        self.noise = noise
        self.check_dtype_and_device()
        # a reference of the user's own is asked once for its shape: a wrong one is named here
        K = controller.K
        check_derivatives(
            reference.derivatives(torch.zeros((), dtype=K.dtype, device=K.device), plant.n),
            plant.n,
            type(reference).__name__,
        )
        self.n = plant.n
        self.layout = controller.layout
        self.state_size = self.layout.D

    def check_dtype_and_device(self) -> None:
        """A :class:`ConfigError` unless the plant, reference and noise are in the controller's dtype
        and on its device (:func:`check_same_dtype_and_device`): checked when the loop is built and
        again by each solve, since a part may be converted on its own later (``loop.controller.float()``)."""
        modules = dict(controller=self.controller, plant=self.plant, reference=self.reference)
        if self.noise is not None:
            modules["noise"] = self.noise
        check_same_dtype_and_device(modules, whole="ClosedLoop")

    # -- state -------------------------------------------------------------------------
    def batch_shape(self, x0: Tensor | None = None) -> torch.Size:
        """The broadcast batch shape of the modules' parameters (and of ``x0``)."""
        shapes = {
            "plant": self.plant.batch_shape(),
            "controller": self.controller.batch_shape(),
            "reference": self.reference.batch_shape(),
            "changes": self.changes.batch_shape(),
        }
        if self.noise is not None:
            shapes["noise"] = self.noise.batch_shape()
        if x0 is not None:
            shapes["x0"] = x0.shape[:-1]
        try:
            return torch.broadcast_shapes(*shapes.values())
        except RuntimeError as exc:
            listed = ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items())
            raise ShapeError(f"batch shapes do not broadcast: {listed}") from exc

    def initial_state(self, x0) -> Tensor:
        """The flat initial state ``(*batch, D)`` from ``x0`` ``(*batch, n)`` and the modules' buffers.

        Raises
        ------
        ConfigError
            For an ``x0`` that is not real numbers (``None``, a string, complex or bool values).
        ShapeError
            For an ``x0`` whose last dimension is not ``n``.
        """
        x0 = real_tensor(x0, "x0", dtype=self.controller.K.dtype, device=self.controller.K.device)
        check_shape(x0, (self.n,), "x0")
        batch = self.batch_shape(x0)
        return torch.cat([x0.expand(*batch, self.n), self.controller.flat_weights(batch)], dim=-1)

    def split(self, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x, Z, mu)`` views of a flat state (:meth:`StateLayout.split`)."""
        return self.layout.split(state)

    def load_state(self, state: Tensor) -> None:
        """Set the controller's buffers to the weights and memories in ``state`` ``(*batch, D)``."""
        check_shape(state, (self.state_size,), "state")
        self.controller.load_state(state)

    def component_name(self, index: int) -> str:
        """Human name of flat state entry ``index`` (0-based), e.g. ``"x[1]"`` or ``"V_hat_2[3, 0]"``."""
        return self.layout.component_name(index)

    # -- dynamics ----------------------------------------------------------------------
    def evaluate(
        self,
        t: Tensor,
        state: Tensor,
        f_scale: Tensor | None = None,
        f_offset: Tensor | None = None,
        with_derivatives: bool = True,
    ) -> LoopEval:
        """Everything the closed loop computes at ``(t, state)`` for a given ``f`` map.

        ``t`` is 0-dim, or ``(T, 1, .., 1)`` with ``state`` ``(T, *batch, D)`` for output times.
        """
        x = state[..., : self.n]
        seen = self.measured(t, state)
        y_d, g_bar = self._reference_and_bounds(t, seen[..., : self.n])
        ctrl = self.controller.evaluate(t, seen, y_d, self.plant, g_bar, with_derivatives)
        x_dot = self.plant.xdot(x, ctrl.u, f_scale, f_offset, g_bar=g_bar if self.noise is None else None)
        if not with_derivatives:
            return LoopEval(ctrl, x_dot, None)
        return LoopEval(
            ctrl, x_dot, torch.cat([x_dot, self.controller.weights_dot(ctrl.steps, x_dot)], dim=-1)
        )

    def state_dot(
        self, t: Tensor, state: Tensor, f_scale: Tensor | None = None, f_offset: Tensor | None = None
    ) -> Tensor:
        """``d state / dt`` ``(*batch, D)`` for a given ``f`` map: :meth:`evaluate` without the signals.

        This is the right-hand side the solvers call; it mutates nothing.
        """
        x = state[..., : self.n]
        seen = self.measured(t, state)
        y_d, g_bar = self._reference_and_bounds(t, seen[..., : self.n])
        *_, u, steps = self.controller.signals(t, seen, y_d, self.plant, g_bar, True)
        x_dot = self.plant.xdot(x, u, f_scale, f_offset, g_bar=g_bar if self.noise is None else None)
        return torch.cat([x_dot, self.controller.weights_dot(steps, x_dot)], dim=-1)

    def measured(self, t: Tensor, state: Tensor) -> Tensor:
        """The state as the controller sees it: ``x + n(t)`` in place of ``x`` (without noise: ``state``).

        ``t`` 0-dim with ``state`` ``(*batch, D)``, or ``(T, 1, .., 1)`` with ``(T, *batch, D)``.
        """
        if self.noise is None:
            return state
        x = state[..., : self.n]
        x_seen = x + self.noise(t).expand(x.shape)
        return torch.cat([x_seen, state[..., self.n :]], dim=-1)

    def _reference_and_bounds(self, t, x):
        y_d = self.reference.derivatives(t, self.n)
        want = x.shape[:-1] + (self.n + 1,)
        if y_d.shape != want:
            y_d = y_d.expand(want)
        return y_d, self.plant.g_bar(x)

    def forward(self, t: Tensor, state: Tensor) -> Tensor:
        """``d state / dt`` at ``(t, state)``, with the ``f`` map in force at ``t`` (right-continuous).

        :func:`~mann_torch.simulate` instead integrates each interval between changes
        separately, with that interval's map (never stepping across a change).
        """
        scale, offset = self.changes.affine_at(float(t), self.n, dtype=state.dtype, device=state.device)
        return self.state_dot(t, state, scale, offset)


def check_same_dtype_and_device(modules: dict[str, nn.Module], *, whole: str) -> None:
    """Every floating buffer of ``modules`` (the first is the controller) in the controller's dtype
    and on its device, and not on the meta device: else a solve would fail deep inside with a
    matmul message. ``whole`` names the module that converts them together."""
    K = modules["controller"].K
    if K.device.type == "meta":
        raise ConfigError(
            "controller: expected a controller with values, got one on the meta device", key="controller"
        )
    for name, module in modules.items():
        for bname, b in module.named_buffers():
            if (b.is_floating_point() and b.dtype != K.dtype) or b.device != K.device:
                raise ConfigError(
                    f"{name}: expected {K.dtype} on {K.device} (the controller's K), got {bname} as "
                    f"{b.dtype} on {b.device}; build them with the same dtype and device, or convert the "
                    f"{whole} as a whole (.to(...), .float(), .double())",
                    key=name,
                )


class IntervalField(nn.Module):
    """The closed loop's right-hand side with one interval's ``f`` map fixed (pure)."""

    def __init__(self, loop: ClosedLoop, scale: Tensor, offset: Tensor):
        super().__init__()
        self.loop, self.scale, self.offset = loop, scale, offset

    def forward(self, t: Tensor, state: Tensor) -> Tensor:
        return self.loop.state_dot(t, state, self.scale, self.offset)

r"""Reference signals ``y_d(t)`` with exact derivatives to any order.

The step-k network input ``x_tilde_k`` needs ``y_d, y_d', ..., y_d^(k)`` (eq. xk1d), so a
reference supplies derivatives up to the plant order n. Parameters may be tensors that
broadcast against the batch shape ``(*batch,)``.
"""

from __future__ import annotations

import abc
import math

import numpy as np
import torch
from torch import Tensor, nn

from ._util import DEFAULT_DTYPE, as_tensor, check_float_dtype, check_int
from .errors import ConfigError, ShapeError

__all__ = ["Reference", "Constant", "Sinusoid", "SmoothStep"]


def check_derivatives(out, order: int, name: str = "reference") -> Tensor:
    """``out``, what a reference's :meth:`Reference.derivatives` returned for ``order``, if it is a
    tensor with a last dimension of ``order + 1`` (the values ``y_d .. y_d^(order)``); else a
    :class:`ShapeError` naming the reference, so that a subclass that returns ``order`` values (or a
    number) is named here, not in a broadcast or an index error of the code that consumes it."""
    if not isinstance(out, Tensor):
        raise ShapeError(
            f"{name}.derivatives(t, {order}): expected a tensor of shape (*batch, {order + 1}), got "
            f"{type(out).__name__}"
        )
    if out.dim() == 0 or out.shape[-1] != order + 1:
        raise ShapeError(
            f"{name}.derivatives(t, {order}): expected shape (*batch, {order + 1}) (y_d and its "
            f"derivatives up to order {order}), got {tuple(out.shape)}"
        )
    return out


class Reference(nn.Module, abc.ABC):
    """Base class: subclasses implement :meth:`derivatives`.

    ``time_invariant``: ``True`` if :meth:`derivatives` does not depend on ``t`` (solvers
    may then evaluate it once per solve); subclasses that are constant may set it.
    """

    time_invariant: bool = False

    @abc.abstractmethod
    def derivatives(self, t: Tensor, order: int) -> Tensor:
        r"""``[y_d(t), y_d'(t), ..., y_d^{(order)}(t)]``.

        Parameters
        ----------
        t: a tensor that broadcasts against the parameters' batch shape (a 0-dim
            time, or ``(T, 1, ..., 1)`` for many output times).
        order: highest derivative, ``>= 0``.

        Returns
        -------
        ``(*broadcast(t, params), order + 1)``
        """

    def forward(self, t: Tensor) -> Tensor:
        """``y_d(t)``; a :class:`ShapeError` names the class if :meth:`derivatives` gives a wrong shape."""
        return check_derivatives(self.derivatives(t, 0), 0, type(self).__name__)[..., 0]

    def batch_shape(self) -> torch.Size:
        return (
            torch.broadcast_shapes(*[b.shape for b in self.buffers()])
            if list(self.buffers())
            else torch.Size()
        )


class Constant(Reference):
    """``y_d(t) = value`` (the paper's ``y_d = 0.1``)."""

    time_invariant = True

    def __init__(self, value=0.1, *, dtype=DEFAULT_DTYPE, device=None):
        super().__init__()
        dtype = check_float_dtype(dtype)
        self.register_buffer("value", as_tensor(value, "value", dtype=dtype, device=device))

    def derivatives(self, t: Tensor, order: int) -> Tensor:
        v = self.value
        out = torch.cat([v.unsqueeze(-1), v.new_zeros(v.shape + (order,))], dim=-1)
        t_shape = t.shape if isinstance(t, Tensor) else torch.Size()
        if len(t_shape) == 0:
            return out
        return out.expand(torch.broadcast_shapes(t_shape, v.shape) + (order + 1,))

    def extra_repr(self) -> str:
        return f"value={self.value.tolist()}"


class Sinusoid(Reference):
    r"""``y_d(t) = offset + amplitude * sin(omega t + phase)``.

    Derivatives: ``y_d^{(k)} = A omega^k sin(omega t + phase + k pi/2)``.
    """

    def __init__(self, amplitude=0.1, omega=1.0, phase=0.0, offset=0.0, *, dtype=DEFAULT_DTYPE, device=None):
        super().__init__()
        kw = dict(dtype=check_float_dtype(dtype), device=device)
        self.register_buffer("amplitude", as_tensor(amplitude, "amplitude", **kw))
        self.register_buffer("omega", as_tensor(omega, "omega", **kw))
        self.register_buffer("phase", as_tensor(phase, "phase", **kw))
        self.register_buffer("offset", as_tensor(offset, "offset", **kw))

    def derivatives(self, t: Tensor, order: int) -> Tensor:
        t = torch.as_tensor(t, dtype=self.omega.dtype, device=self.omega.device)
        k = torch.arange(order + 1, dtype=t.dtype, device=t.device)
        arg = (self.omega * t + self.phase).unsqueeze(-1) + k * (math.pi / 2)
        scale = self.amplitude.unsqueeze(-1) * self.omega.unsqueeze(-1) ** k
        out = scale * torch.sin(arg)
        return torch.cat([out[..., :1] + self.offset.unsqueeze(-1), out[..., 1:]], dim=-1)


def _logistic_derivative_polys(order: int) -> list[np.ndarray]:
    """Coefficients (ascending) of P_k with d^k/du^k sigma(u) = P_k(sigma(u)).

    P_0(s) = s and P_{k+1}(s) = P_k'(s) s (1 - s).
    """
    polys = [np.array([0.0, 1.0])]
    s_one_minus_s = np.array([0.0, 1.0, -1.0])
    for _ in range(order):
        der = np.polynomial.polynomial.polyder(polys[-1])
        polys.append(np.polynomial.polynomial.polymul(der, s_one_minus_s))
    return polys


class SmoothStep(Reference):
    r"""A C^\infty step from ``start`` to ``end`` centred at ``t0`` with width ``tau``:

    .. math:: y_d(t) = \mathrm{start} + (\mathrm{end} - \mathrm{start})\,\sigma((t - t_0)/\tau)

    Derivatives are exact: :math:`d^k\sigma/du^k = P_k(\sigma)` with polynomials
    ``P_0 = s``, ``P_{k+1} = P_k'(s)\, s(1-s)``.
    """

    def __init__(self, start=0.0, end=0.1, t0=5.0, tau=0.5, *, dtype=DEFAULT_DTYPE, device=None):
        super().__init__()
        kw = dict(dtype=check_float_dtype(dtype), device=device)
        self.register_buffer("start", as_tensor(start, "start", **kw))
        self.register_buffer("end", as_tensor(end, "end", **kw))
        self.register_buffer("t0", as_tensor(t0, "t0", **kw))
        self.register_buffer("tau", as_tensor(tau, "tau", positive=True, **kw))

    def derivatives(self, t: Tensor, order: int) -> Tensor:
        order = check_int(order, "order", minimum=0)
        t = torch.as_tensor(t, dtype=self.tau.dtype, device=self.tau.device)
        s = torch.sigmoid((t - self.t0) / self.tau)
        outs = []
        for k, coeffs in enumerate(_logistic_derivative_polys(order)):
            p = torch.zeros_like(s)
            for c in coeffs[::-1]:  # Horner
                p = p * s + float(c)
            outs.append((self.end - self.start) * p / self.tau**k)
        outs[0] = outs[0] + self.start
        return torch.stack(outs, dim=-1)


def check_reference(ref) -> None:
    if not isinstance(ref, Reference):
        raise ConfigError(
            f"reference: expected a mann_torch Reference, got {type(ref).__name__}", key="reference"
        )

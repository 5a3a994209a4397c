r"""Strict-feedback plants (eq. strictfeedsys).

.. math::
    \dot x_i = f_i(x_1..x_i) + g_i(x_1..x_i)\, x_{i+1}, \quad i < n, \qquad
    \dot x_n = f_n(x) + g_n(x)\, u, \qquad y = x_1,

with known bounds ``g_bar_i >= |g_i| > g_{i,0} > 0`` (Assumption 1).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._util import DEFAULT_DTYPE, as_tensor, check_float_dtype, col
from .errors import ConfigError, PlantError, ShapeError

__all__ = ["StrictFeedbackPlant", "PaperPlant", "PlantFunctions", "paper_plant"]

PlantFn = Callable[[Tensor], Tensor]


class PlantFunctions(NamedTuple):
    """A plant's functions for one solve (:meth:`StrictFeedbackPlant.functions`)."""

    g_bar: Callable  # x (*b, n) -> (*b, n)
    xdot: Callable  # (x, u, f_scale=None, f_offset=None, g_bar=None) -> (*b, n)
    theta_integral: (
        Callable | None
    )  # (x, k, e_k, x_kd) -> (*b,), or None: the controller decides (quadrature)


class StrictFeedbackPlant(nn.Module):
    r"""An n-th order strict-feedback plant built from three sequences of n callables.

    Parameters
    ----------
    f, g, g_bar:
        Sequences of n callables. Each takes the batched state ``x`` of shape
        ``(*batch, n)`` and returns ``(*batch,)``; the i-th (1-based) may use only
        ``x[..., :i]``. Callables must broadcast over any leading dims (the
        controller evaluates ``g_bar`` on an extra leading quadrature dim).
    check:
        Probe the callables once at construction with random float64 states: output
        shape, finiteness, strict-feedback structure and ``g_bar_i >= |g_i| > 0``.

    Raises
    ------
    ConfigError
        If the sequences differ in length, an entry is not callable, or a probe fails.
    """

    def __init__(
        self, f: Sequence[PlantFn], g: Sequence[PlantFn], g_bar: Sequence[PlantFn], *, check: bool = True
    ):
        super().__init__()
        for name, seq in (("f", f), ("g", g), ("g_bar", g_bar)):
            if isinstance(seq, (str, bytes)) or not hasattr(seq, "__len__"):
                raise ConfigError(
                    f"{name}: expected a sequence of n callables, got {type(seq).__name__}", key=name
                )
            for i, fn in enumerate(seq):
                if not callable(fn):
                    raise ConfigError(
                        f"{name}[{i}]: expected a callable x -> (*batch,), got {type(fn).__name__}", key=name
                    )
        if not (len(f) == len(g) == len(g_bar)) or len(f) == 0:
            raise ConfigError(
                "f, g, g_bar: expected three sequences of the same length n >= 1, got lengths "
                f"{len(f)}, {len(g)}, {len(g_bar)}",
                key="f",
            )
        self._f, self._g, self._g_bar = list(f), list(g), list(g_bar)
        self.n = len(f)
        if check:
            self.check()

    # -- evaluation --------------------------------------------------------------------
    def _stack(self, name: str, fns: list, x: Tensor) -> Tensor:
        """``[fn(x) for fn in fns]`` stacked on a last dim; a function that raises, or returns what
        cannot be stacked, is named in a :class:`PlantError` (the solve reports it)."""
        outs = []
        try:
            for fn in fns:
                outs.append(fn(x))  # noqa: PERF401 - len(outs) names the function that raised
        except Exception as exc:
            i = len(outs)
            raise PlantError(
                f"plant function {name}[{i}] ({_describe(fns[i])}) raised {type(exc).__name__}: {exc}",
                function=f"{name}[{i}]",
            ) from exc
        try:
            return torch.stack(outs, dim=-1)
        except (TypeError, RuntimeError) as exc:
            shapes = [tuple(o.shape) if isinstance(o, Tensor) else type(o).__name__ for o in outs]
            raise PlantError(
                f"plant functions {name}: expected tensors of shape (*batch,) = {tuple(x.shape[:-1])} "
                f"for x of shape {tuple(x.shape)}, got {shapes} ({exc})",
                function=name,
            ) from exc

    def f(self, x: Tensor) -> Tensor:
        """``[f_1(x), ..., f_n(x)]``: ``(*b, n) -> (*b, n)``."""
        return self._stack("f", self._f, x)

    def g(self, x: Tensor) -> Tensor:
        """``[g_1(x), ..., g_n(x)]``: ``(*b, n) -> (*b, n)``."""
        return self._stack("g", self._g, x)

    def g_bar(self, x: Tensor) -> Tensor:
        """``[g_bar_1(x), ..., g_bar_n(x)]``: ``(*b, n) -> (*b, n)``."""
        return self._stack("g_bar", self._g_bar, x)

    def g_bar_k(self, x: Tensor, k: int) -> Tensor:
        """``g_bar_k(x)`` for one 1-based step ``k``: ``(*b, n) -> (*b,)``."""
        fn = self._g_bar[k - 1]
        try:
            return fn(x)
        except Exception as exc:
            raise PlantError(
                f"plant function g_bar[{k - 1}] ({_describe(fn)}) raised {type(exc).__name__}: {exc}",
                function=f"g_bar[{k - 1}]",
            ) from exc

    def g_bar_theta_integral(self, x: Tensor, k: int, e_k: Tensor, x_kd: Tensor) -> Tensor | None:
        r"""The closed form of :math:`\int_0^1 \theta \bar g_k(x_{1..k-1}, \theta e_k + x_{k,d}) d\theta`.

        Known only for some plants.

        Returns ``None`` (the controller then uses Gauss--Legendre quadrature).
        """
        return None

    def functions(self) -> PlantFunctions:
        """``g_bar``, ``xdot`` and a closed-form theta-integral as plain callables, for the fast
        right-hand side (:class:`~mann_torch.solve.stacked.StackedField`), which asks once per interval.

        Here: the bound methods, and ``theta_integral=None`` (the controller's
        :meth:`~mann_torch.BacksteppingMANN.theta_integral` then decides: this plant's
        :meth:`g_bar_theta_integral` if it returns a value, else quadrature). A plant may return
        closures over its current parameters instead (no module attribute lookups per call;
        valid until the parameters are replaced), as :class:`PaperPlant` does.
        """
        return PlantFunctions(self.g_bar, self.xdot, None)

    def xdot(
        self,
        x: Tensor,
        u: Tensor,
        f_scale: Tensor | None = None,
        f_offset: Tensor | None = None,
        g_bar: Tensor | None = None,
    ) -> Tensor:
        r"""Plant right-hand side with the abrupt-change affine map ``f -> f_scale * f + f_offset``.

        Parameters
        ----------
        x: ``(*b, n)``;  u: ``(*b,)``;  f_scale, f_offset: ``(*b, n)`` or broadcastable.
        g_bar: ``g_bar(x)`` if the caller has it already; a plant whose ``g`` is its
            ``g_bar`` (the paper's) uses it instead of evaluating ``g`` again. Ignored here.
        """
        return self._xdot(x, u, self.f(x), self.g(x), f_scale, f_offset)

    @staticmethod
    def _xdot(x, u, f, g, f_scale, f_offset):
        if f_scale is not None and f_offset is not None:
            f = torch.addcmul(f_offset, f, f_scale)
        elif f_scale is not None:
            f = f * f_scale
        elif f_offset is not None:
            f = f + f_offset
        drive = torch.stack(x.unbind(-1)[1:] + (u,), dim=-1)  # [x_2, .., x_n, u]
        return torch.addcmul(f, g, drive)

    def batch_shape(self) -> torch.Size:
        """Batch shape of the plant's own parameters (``()`` for callables)."""
        return torch.Size()

    # -- validation --------------------------------------------------------------------
    def check(self, n_probe: int = 64, seed: int = 0, *, x: Tensor | None = None) -> None:
        """Probe the callables once (see the class docstring); raises :class:`ConfigError`.

        The probe batch holds ``n_probe`` random states (standard normal, a quarter of them
        scaled by 3), the zero state and the rows of ``x`` ``(k, n)`` if given (the runner adds
        the initial state). For every function: the output is a float tensor of the input's
        dtype and of shape ``(*batch,)`` -- for a batch ``(B,)``, a batch ``(2, B/2)`` and each
        single state ``(n,)`` alone, with equal values (a function that reduces over the batch, or
        broadcasts a constant, fails here rather than in a batched solve); finite; the input is
        left unchanged; the i-th uses only ``x_1..x_i``. Then ``g_i > 0`` (Assumption 1 with the
        control direction the laws assume) and ``g_bar_i >= g_i`` on every probe state.

        A plant with a batch shape of its own (:meth:`batch_shape`: a subclass with a batched
        tensor parameter) could not take a probe batch ``(B,)``, which need not broadcast against
        it; each probe state is then given to every plant of that batch: the batch above is
        ``(B, *batch_shape)`` (``(2, B/2, *batch_shape)``, and ``batch_shape`` for one state).
        """
        gen = torch.Generator().manual_seed(seed)
        probe = torch.randn(n_probe, self.n, generator=gen, dtype=DEFAULT_DTYPE)
        probe[: n_probe // 4] *= 3.0
        rows = [probe, torch.zeros(1, self.n, dtype=DEFAULT_DTYPE)]
        if x is not None:
            rows.append(torch.as_tensor(x, dtype=DEFAULT_DTYPE).reshape(-1, self.n))
        states = torch.cat(rows)
        if states.shape[0] % 2:
            states = torch.cat([states, states[:1]])
        B, own = states.shape[0], tuple(self.batch_shape())
        # (B, *own, n): every probe state for every plant of the plant's own batch (as is for own = ())
        x = states.reshape((B,) + (1,) * len(own) + (self.n,)).expand((B, *own, self.n)).clone()
        shifted = x.clone()
        values = {}
        for name, seq in (("f", self._f), ("g", self._g), ("g_bar", self._g_bar)):
            outs = []
            for i, fn in enumerate(seq):
                label = f"{name}[{i}]"
                out = self._probe(fn, label, x, (B, *own))
                if not torch.isfinite(out).all():
                    idx = tuple(int(k) for k in torch.nonzero(~torch.isfinite(out))[0])
                    raise ConfigError(
                        f"{label}: returned {float(out[idx]):g} at the probe state x = "
                        f"{states[idx[0]].tolist()}{_of_batch(idx[1:], own)}",
                        key=name,
                    )
                grid = self._probe(fn, label, x.reshape(2, B // 2, *own, self.n), (2, B // 2, *own))
                if not torch.allclose(grid.reshape(out.shape), out, rtol=1e-12, atol=1e-12, equal_nan=True):
                    raise ConfigError(
                        f"{label}: the value for a batch of shape {(2, B // 2, *own)} differs from the batch "
                        f"{(B, *own)} of the same states: each state's value must depend on that state alone",
                        key=name,
                    )
                for j in range(min(B, 8)):
                    solo = self._probe(fn, label, x[j].clone(), own)
                    if not torch.allclose(solo, out[j], rtol=1e-12, atol=1e-12):
                        raise ConfigError(
                            f"{label}: the value for the state x = {states[j].tolist()} alone "
                            f"({_values(solo)}) differs from its value in a batch ({_values(out[j])}): the "
                            "function mixes the states of a batch (a reduction such as mean or sum over it?)",
                            key=name,
                        )
                if i + 1 < self.n:
                    shifted[..., i + 1 :] = (
                        x[..., i + 1 :]
                        + 1.0
                        + torch.rand((B, *own, self.n - i - 1), generator=gen, dtype=x.dtype)
                    )
                    moved = self._probe(fn, label, shifted, (B, *own)).clone()  # may be a view of shifted
                    shifted[..., i + 1 :] = x[..., i + 1 :]
                    if not torch.allclose(moved, out):
                        raise ConfigError(
                            f"{name}[{i}] depends on x[..., {i + 1}:]: a strict-feedback plant's i-th "
                            f"function may use only x_1..x_{i + 1} (x[..., :{i + 1}])",
                            key=name,
                        )
                outs.append(out)
            values[name] = torch.stack(outs, -1)
        g, g_bar = values["g"], values["g_bar"]
        for name, v in (("g", g), ("g_bar", g_bar)):
            if not (v > 0).all():
                idx = tuple(int(k) for k in torch.nonzero(~(v > 0))[0])
                i = idx[-1]
                raise ConfigError(
                    f"{name}[{i}]: expected {name}_{i + 1} > 0 (Assumption 1: g_bar_i >= g_i > g_i0 > 0, the "
                    f"control direction the laws assume), got {float(v[idx]):g} at the probe state "
                    f"x = {states[idx[0]].tolist()}{_of_batch(idx[1:-1], own)}",
                    key=name,
                )
        if not (g_bar >= g * (1 - 1e-12)).all():
            idx = tuple(int(k) for k in torch.nonzero(~(g_bar >= g * (1 - 1e-12)))[0])
            i = idx[-1]
            raise ConfigError(
                f"g_bar[{i}]: expected g_bar_i >= |g_i| (Assumption 1), violated on a probe state: "
                f"g_bar = {float(g_bar[idx]):g} < g = {float(g[idx]):g} at x = {states[idx[0]].tolist()}"
                f"{_of_batch(idx[1:-1], own)}",
                key="g_bar",
            )

    @staticmethod
    def _probe(fn, label: str, x: Tensor, batch: tuple) -> Tensor:
        """``fn(x)`` checked: it does not raise, leaves ``x`` unchanged and returns a tensor of
        ``x``'s dtype and shape ``batch``."""
        before = x.clone()
        try:
            out = fn(x)
        except Exception as exc:
            raise ConfigError(
                f"{label} failed on a state of shape {tuple(x.shape)}: {type(exc).__name__}: {exc}",
                key=label.split("[")[0],
            ) from exc
        if not torch.equal(x, before):
            raise ConfigError(
                f"{label}: modified its input x in place (it must return a new tensor and leave the "
                "state alone)",
                key=label.split("[")[0],
            )
        if not isinstance(out, Tensor):
            raise ConfigError(
                f"{label}: expected a torch.Tensor of shape (*batch,), got {type(out).__module__}."
                f"{type(out).__name__} (compute with torch on x, e.g. 1.0 + 0 * x[..., 0] for a constant)",
                key=label.split("[")[0],
            )
        if out.dtype != x.dtype:
            raise ConfigError(
                f"{label}: expected the dtype of x ({x.dtype}), got {out.dtype} (a tensor created inside "
                "the function without dtype=x.dtype?)",
                key=label.split("[")[0],
            )
        if tuple(out.shape) != batch:
            raise ShapeError(
                f"{label}: expected output shape (*batch,) = {batch} for x of shape "
                f"{tuple(x.shape)}, got {tuple(out.shape)}"
            )
        return out


def _of_batch(index: tuple, own: tuple) -> str:
    """`` for the plant (i, ..) of its batch (*own)``, the plant of a batched plant a probe failed for
    (nothing for an unbatched plant)."""
    return f" for the plant {index} of its batch {own}" if own else ""


def _values(v: Tensor) -> str:
    """One value as a number, several (a batched plant's) as a list, for messages."""
    return f"{float(v):g}" if v.numel() == 1 else str(v.tolist())


def _describe(fn) -> str:
    """``module:qualname`` of a callable, for messages."""
    return f"{getattr(fn, '__module__', '?')}:{getattr(fn, '__qualname__', type(fn).__name__)}"


class PaperPlant(StrictFeedbackPlant):
    r"""The paper's example plant (Sec. 5), generalised to order n.

    .. math:: f_i = a(-\tfrac12 x_i + x_i^2), \qquad g_i = \bar g_i = 1 + b\, x_i^2

    with ``a = b = 0.1`` in the paper (n = 2). ``a`` and ``b`` may be tensors that
    broadcast against ``(*batch,)``. Vectorised, and with the closed-form theta-integral
    of the gain.
    """

    def __init__(self, n: int = 2, a=0.1, b=0.1, *, dtype=DEFAULT_DTYPE, device=None):
        nn.Module.__init__(self)
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"n: expected an integer >= 1, got {n!r}", key="n")
        self.n = n
        dtype = check_float_dtype(dtype)
        self.register_buffer("a", as_tensor(a, "a", dtype=dtype, device=device))
        self.register_buffer("b", as_tensor(b, "b", nonnegative=True, dtype=dtype, device=device))
        # the constants of f, g and the theta-integral as 0-dim tensors: no ones_like in the hot path,
        # and fewer scalar arguments (alpha=, value=) for the bindings to convert on every call
        for name, v in (("_one", 1.0), ("_half", 0.5), ("_neg_half", -0.5), ("_eight_thirds", 8.0 / 3.0)):
            self.register_buffer(name, torch.full((), v, dtype=dtype, device=device), persistent=False)
        # the per-component callables (the base class's probe and g_bar_k use them) as partials of
        # module-level functions, so that the plant pickles (vectorised and subprocess environments)
        self._f = [functools.partial(_paper_f_i, self, i) for i in range(n)]
        self._g = [functools.partial(_paper_g_i, self, i) for i in range(n)]
        self._g_bar = self._g

    def f(self, x: Tensor) -> Tensor:
        return _paper_f(x, x * x, col(self.a), self._neg_half)

    def g(self, x: Tensor) -> Tensor:
        return _paper_g(x * x, col(self.b), self._one)

    def g_bar(self, x: Tensor) -> Tensor:
        return self.g(x)

    def xdot(
        self,
        x: Tensor,
        u: Tensor,
        f_scale: Tensor | None = None,
        f_offset: Tensor | None = None,
        g_bar: Tensor | None = None,
    ) -> Tensor:
        """As :meth:`StrictFeedbackPlant.xdot`; ``g = g_bar`` here, so a given ``g_bar`` is used as ``g``."""
        return _paper_xdot(x, u, f_scale, f_offset, g_bar, col(self.a), col(self.b), self._consts())

    def g_bar_theta_integral(self, x, k, e_k, x_kd):
        r"""The closed form of the gain's theta-integral for ``g_bar = 1 + b x^2``.

        .. math:: \int_0^1\theta(1 + b(\theta e + x_d)^2)d\theta = \tfrac12 + b(e^2/4 + 2 e x_d/3 + x_d^2/2)
        """
        return _paper_theta(e_k, x_kd, self.b * 0.5, self._consts())

    def functions(self) -> PlantFunctions:
        """Closures over the current ``a``, ``b`` (see :meth:`StrictFeedbackPlant.functions`)."""
        a, b, half_b, consts = col(self.a), col(self.b), self.b * 0.5, self._consts()
        one = consts.one

        def g_bar(x):
            return _paper_g(x * x, b, one)

        def xdot(x, u, f_scale=None, f_offset=None, g_bar=None):
            return _paper_xdot(x, u, f_scale, f_offset, g_bar, a, b, consts)

        def theta_integral(x, k, e_k, x_kd):
            return _paper_theta(e_k, x_kd, half_b, consts)

        return PlantFunctions(g_bar, xdot, theta_integral)

    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.a.shape, self.b.shape)

    def _consts(self) -> _PaperConstants:
        return _PaperConstants(self._one, self._half, self._neg_half, self._eight_thirds)

    def extra_repr(self) -> str:
        return f"n={self.n}"


class _PaperConstants(NamedTuple):
    """The numbers in :class:`PaperPlant`'s functions, as 0-dim tensors of its dtype and device."""

    one: Tensor
    half: Tensor
    neg_half: Tensor
    eight_thirds: Tensor


def _paper_f_i(plant: PaperPlant, i: int, x: Tensor) -> Tensor:
    """``f_{i+1}(x) = a (-x_{i+1}/2 + x_{i+1}^2)`` of one component (0-based ``i``)."""
    return plant.a * (-0.5 * x[..., i] + x[..., i] ** 2)


def _paper_g_i(plant: PaperPlant, i: int, x: Tensor) -> Tensor:
    """``g_{i+1}(x) = 1 + b x_{i+1}^2`` of one component (0-based ``i``)."""
    return 1.0 + plant.b * x[..., i] ** 2


def _paper_f(x: Tensor, xx: Tensor, a: Tensor, neg_half: Tensor) -> Tensor:
    """``a (x^2 - x/2)`` from ``x`` and ``xx = x^2``."""
    return torch.addcmul(xx, x, neg_half) * a


def _paper_g(xx: Tensor, b: Tensor, one: Tensor) -> Tensor:
    """``1 + b x^2`` from ``xx = x^2``."""
    return torch.addcmul(one, xx, b)


def _paper_xdot(x, u, f_scale, f_offset, g_bar, a, b, c: _PaperConstants) -> Tensor:
    """The plant's ``xdot`` with ``g = g_bar`` (computed unless given)."""
    xx = x * x
    g = _paper_g(xx, b, c.one) if g_bar is None else g_bar
    return StrictFeedbackPlant._xdot(x, u, _paper_f(x, xx, a, c.neg_half), g, f_scale, f_offset)


def _paper_theta(e_k: Tensor, x_kd: Tensor, half_b: Tensor, c: _PaperConstants) -> Tensor:
    """``1/2 + b (e^2/4 + 2 e x_d/3 + x_d^2/2)``, as ``1/2 + (b/2) (x_d^2 + e (e + 8 x_d/3) / 2)`` from
    ``half_b = b/2`` (four ops)."""
    twice = torch.addcmul(x_kd * x_kd, torch.addcmul(e_k, x_kd, c.eight_thirds), e_k, value=0.5)
    return torch.addcmul(c.half, twice, half_b)


def paper_plant(n: int = 2, **kwargs) -> PaperPlant:
    """The paper's Sec. 5 example plant (see :class:`PaperPlant`)."""
    return PaperPlant(n, **kwargs)

r"""``BacksteppingMANN``: the backstepping (MA)NN adaptive controller for order n (Sec. 4.2).

For k = 1..n, with ``x_{1,d} = y_d`` and ``e_k = x_k - x_{k,d}``:

.. math::
    x_{k+1,d} = \frac{1}{\bar g_k}\left(-K_k e_k - \bar g_{k-1} e_{k-1} - \hat h_k(\tilde x_k)\right)
    \quad\text{(eqs. x2d, xk1d; no } \bar g_0 e_0 \text{ term at } k = 1\text{)}

    u = x_{n+1,d} \quad\text{(eq. u)}

    K_k = K\left(1 + \int_0^1 \theta \bar g_k(x_{1..k-1}, \theta e_k + x_{k,d}) d\theta\right)
        + K\left(\|x_{k,e}\hat W_k^T\hat\sigma_k'\|_F^2 + \|\hat\sigma_k'\hat V_k^T x_{k,e}\|^2\right)
        + k_z \|\hat W_k\|_F \|\mu_k\|_F

    \tilde x_k = [x_1..x_k,\; y_d, \dot y_d, .., y_d^{(k)},\; \hat Z_1, .., \hat Z_{k-1}],
    \quad \hat Z_j = [\hat W_j; \mathrm{vec}_\text{row-major}(\hat V_j)]

NN, MANN and MANN with ``c_w = 0`` are configurations of this one module (``memory``
and ``c_w``), with identical gains.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from ._util import (
    DEFAULT_DTYPE,
    as_tensor,
    check_broadcasts,
    check_float_dtype,
    check_int,
    check_seed,
    physical_memory,
)
from .errors import ConfigError, ShapeError
from .layer import KnownFunction, MemoryAugmentedLayer
from .layout import StateLayout

__all__ = ["BacksteppingMANN", "ControlEval", "input_sizes"]


def input_sizes(n: int, N: Sequence[int]) -> list[int]:
    """Network input sizes ``m_k`` for steps k = 1..n (eq. xk1d).

    ``m_k = k + (k + 1) + sum_{j<k} (N_j + 1 + (m_j + 1) N_j)``, with ``N_j = 0`` for a step
    whose ``h_j`` is known (no weights). The paper's plant with N = 6: ``[3, 36]``.
    """
    m: list[int] = []
    z = 0
    for k in range(1, n + 1):
        m.append(k + (k + 1) + z)
        Nk = N[k - 1]
        z += (Nk + 1 + (m[-1] + 1) * Nk) if Nk else 0
    return m


def _check_size(n: int, m: Sequence[int], N: Sequence[int], n_s: int, batch_shape, dtype) -> None:
    """Refuse, before any buffer is allocated, weights and memories that cannot fit in memory (the
    state grows with ``N`` and at least as ``2^n``: every network's input holds the earlier ones')."""
    D = StateLayout.build(n, [(mk, Nk, n_s) for mk, Nk in zip(m, N)]).D
    try:
        plants = math.prod(int(b) for b in batch_shape)
    except (TypeError, ValueError):  # a bad batch_shape is named by the layers' own check
        return
    itemsize = dtype.itemsize if isinstance(dtype, torch.dtype) else 8
    need = 2 * (D - n) * max(plants, 1) * itemsize
    limit = physical_memory()
    if limit is not None and need > limit:
        key = "batch_shape" if need // max(plants, 1) <= limit else "N"
        raise ConfigError(
            f"{key}: a controller of order n = {n} with N = {max(N)} hidden units per step and batch "
            f"{tuple(batch_shape)} has {D - n:.3g} weights and memories per plant and needs about "
            f"{need / 1e9:.3g} GB to build, more than the {limit / 1e9:.3g} GB of this machine's memory",
            key=key,
        )


class ControlEval(NamedTuple):
    """The controller's signals at one time (all batched ``(*b, ...)``).

    e, x_d, K, h_hat: ``(*b, n)`` (``x_d[..., 0] = y_d``); u: ``(*b,)``;
    steps: one :class:`~mann_torch.layer.StepEval` per network step (``None`` for known steps).
    """

    e: Tensor
    x_d: Tensor
    K: Tensor
    h_hat: Tensor
    u: Tensor
    steps: list


#: The most Gauss--Legendre nodes of the gain's theta-integral (the nodes are the eigenvalues of
#: an order x order matrix).
MAX_QUADRATURE_ORDER = 512


@functools.lru_cache(maxsize=16)
def _gauss_legendre_01(order: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Gauss-Legendre nodes and weights on [0, 1] (cached: every controller of a sweep asks)."""
    theta, w = np.polynomial.legendre.leggauss(order)
    return tuple((theta + 1) / 2), tuple(w / 2)


class BacksteppingMANN(nn.Module):
    r"""Backstepping NN / MANN adaptive controller for an n-th order strict-feedback plant.

    Parameters
    ----------
    n:
        Plant order.
    N, n_s:
        Hidden units and memory slots of every step's network.
    memory:
        ``"dynamic"`` (MANN), ``"off"`` (plain NN) or ``"static"`` (ablation ``M_r = c_w q``).
    K, k_z:
        Gain constants (scalars or tensors broadcasting against ``(*batch,)``).
    C_w, C_v, kappa, c_w:
        Passed to every :class:`~mann_torch.MemoryAugmentedLayer`.
    init, init_scale, mu_init, seed:
        Initial weights (see :class:`~mann_torch.MemoryAugmentedLayer`); one
        ``torch.Generator(seed)`` draws ``W_hat_1, V_hat_1, mu_1, W_hat_2, ...`` in order.
    weights:
        Explicit initial arrays by name: ``W_hat_k`` ``(*batch, N+1)``, ``V_hat_k``
        ``(*batch, m_k+1, N)``, ``mu_k`` ``(*batch, N, n_s)`` (the ``.npz`` interchange
        format); overrides ``init`` for the steps it names.
    batch_shape:
        Batch shape of randomly drawn weights (independent draws).
    known_h:
        ``{k: h(t, x_tilde)}``: replace step k's network by a known function (e.g. the ideal
        ``h_k`` of Lemma 1). Such a step has no weights and contributes no ``Z_k``.
    quadrature_order:
        Gauss--Legendre nodes for the theta-integral of the gain, used when the plant has
        no closed form (exact for ``g_bar`` polynomial of degree ``<= 2 order - 2`` in x_k); at
        most ``MAX_QUADRATURE_ORDER``.
    """

    def __init__(
        self,
        n: int,
        *,
        N: int = 6,
        n_s: int = 1,
        memory: str = "dynamic",
        K=20.0,
        k_z=0.0,
        C_w=10.0,
        C_v=10.0,
        kappa=0.0,
        c_w=0.75,
        init: str = "uniform",
        init_scale: float = 1.0,
        mu_init: str = "zeros",
        seed: int = 0,
        weights: Mapping[str, Tensor] | None = None,
        batch_shape: tuple[int, ...] = (),
        known_h: Mapping[int, Callable] | None = None,
        quadrature_order: int = 8,
        dtype: torch.dtype = DEFAULT_DTYPE,
        device=None,
    ):
        super().__init__()
        self.n = check_int(n, "n", minimum=1)
        check_int(N, "N", minimum=1)
        check_int(n_s, "n_s", minimum=1)
        check_float_dtype(dtype)
        check_seed(seed)
        if not isinstance(batch_shape, (tuple, list, torch.Size)) or not all(
            isinstance(b, numbers.Integral) and not isinstance(b, bool) and b >= 0 for b in batch_shape
        ):
            raise ConfigError(
                f"batch_shape: expected a tuple of integers >= 0, got {batch_shape!r}", key="batch_shape"
            )
        known_h = dict(known_h or {})
        for k in known_h:
            if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= n:
                raise ConfigError(f"known_h: expected step indices in 1..{n}, got {k!r}", key="known_h")
        weights = dict(weights or {})
        allowed = {f"{a}_{k}" for k in range(1, n + 1) for a in ("W_hat", "V_hat", "mu")}
        unknown = set(weights) - allowed
        if unknown:
            raise ConfigError(
                f"weights: unknown array name(s) {sorted(unknown)}; expected names like W_hat_1, V_hat_1, "
                f"mu_1 for steps 1..{n}",
                key="weights",
            )
        self.memory = memory
        self.quadrature_order = check_int(quadrature_order, "quadrature_order", minimum=1)
        if self.quadrature_order > MAX_QUADRATURE_ORDER:
            raise ConfigError(
                f"quadrature_order: expected at most {MAX_QUADRATURE_ORDER} nodes (their computation grows "
                f"as the cube of the order, and float64 gains nothing far below it), got {quadrature_order}",
                key="quadrature_order",
            )
        kw = dict(dtype=dtype, device=device)
        self.register_buffer("K", as_tensor(K, "K", positive=True, **kw))
        self.register_buffer("k_z", as_tensor(k_z, "k_z", nonnegative=True, **kw))
        check_broadcasts(self.K, batch_shape, "K")
        check_broadcasts(self.k_z, batch_shape, "k_z")
        theta, w = _gauss_legendre_01(self.quadrature_order)
        self.register_buffer("_theta", torch.tensor(theta, **kw), persistent=False)
        self.register_buffer("_theta_w", torch.tensor(w, **kw), persistent=False)

        Ns = [0 if k in known_h else N for k in range(1, n + 1)]
        self.m = input_sizes(n, Ns)
        _check_size(n, self.m, Ns, n_s if memory == "dynamic" else 0, batch_shape, dtype)
        gen = torch.Generator(device=device if device is not None else "cpu").manual_seed(int(seed))
        steps = []
        for k in range(1, n + 1):
            if k in known_h:
                steps.append(KnownFunction(known_h[k], self.m[k - 1]))
                continue
            explicit = {a: weights[f"{a}_{k}"] for a in ("W_hat", "V_hat", "mu") if f"{a}_{k}" in weights}
            if explicit and ("W_hat" not in explicit or "V_hat" not in explicit):
                raise ConfigError(
                    f"weights: step {k} needs both W_hat_{k} and V_hat_{k} (mu_{k} is optional)",
                    key=f"weights.W_hat_{k}",
                )
            steps.append(
                MemoryAugmentedLayer(
                    self.m[k - 1],
                    N,
                    n_s,
                    memory=memory,
                    C_w=C_w,
                    C_v=C_v,
                    kappa=kappa,
                    c_w=c_w,
                    init=explicit or init,
                    init_scale=init_scale,
                    mu_init=mu_init,
                    generator=gen,
                    batch_shape=batch_shape,
                    **kw,
                )
            )
        self.steps = nn.ModuleList(steps)
        self.layout = StateLayout.build(
            n, [(st.m, st.N, st.n_s if st.has_memory_state else 0) for st in self.steps]
        )
        self.batch_shape()  # gains and constants that do not broadcast together: refused here

    # -- state <-> buffers -------------------------------------------------------------
    @property
    def n_Z(self) -> int:
        """Entries of ``Z = [Z_1, ..., Z_n]`` in the state."""
        return self.layout.Z.stop - self.layout.Z.start

    @property
    def n_mu(self) -> int:
        """Entries of the memories in the state."""
        return self.layout.mu.stop - self.layout.mu.start

    def batch_shape(self) -> torch.Size:
        """The joint batch shape of the gains, constants and weights; a :class:`ShapeError` naming
        each one's shape where they do not broadcast together."""
        shapes = {"K": self.K.shape, "k_z": self.k_z.shape}
        for k, st in enumerate(self.steps, start=1):
            if isinstance(st, MemoryAugmentedLayer):
                for name, shape in (
                    ("W_hat", st.W_hat.shape[:-1]),
                    ("V_hat", st.V_hat.shape[:-2]),
                    ("mu", st.mu.shape[:-2]),
                    ("C_w", st.C_w.shape),
                    ("C_v", st.C_v.shape),
                    ("kappa", st.kappa.shape),
                    ("c_w", st.c_w.shape),
                ):
                    shapes[f"{name} of step {k}"] = shape
        try:
            return torch.broadcast_shapes(*shapes.values())
        except RuntimeError:
            listed = ", ".join(f"{name} {tuple(shape)}" for name, shape in shapes.items() if len(shape))
            raise ShapeError(
                f"BacksteppingMANN: expected gains, constants and weights whose batch shapes broadcast "
                f"together, got {listed}"
            ) from None

    def flat_weights(self, batch_shape) -> Tensor:
        """The buffers as the controller's part of the state, ``[Z | mu]`` ``(*batch, n_Z + n_mu)``."""
        zs, mus = [], []
        for st in self.steps:
            if isinstance(st, MemoryAugmentedLayer):
                zs += [st.W_hat.expand(*batch_shape, -1), st.V_hat.expand(*batch_shape, -1, -1).flatten(-2)]
                if st.has_memory_state:
                    mus.append(st.mu.expand(*batch_shape, -1, -1).flatten(-2))
        parts = zs + mus
        return torch.cat(parts, -1) if parts else self.K.new_zeros(tuple(batch_shape) + (0,))

    def unflatten(self, state: Tensor, k: int):
        """``(W_hat_k, V_hat_k, mu_k)`` views of a flat closed-loop state ``(*b, D)`` (1-based step k;
        ``mu_k`` is ``None`` without memory state)."""
        lay = self.layout
        return lay.W_hat(state, k), lay.V_hat(state, k), lay.mu_of(state, k)

    @torch.no_grad()
    def load_state(self, state: Tensor) -> None:
        """Set the buffers to the weights and memories of a (final) closed-loop state ``(*b, D)``,
        so that learning continues in a later solve."""
        for k, st in enumerate(self.steps, start=1):
            if isinstance(st, MemoryAugmentedLayer):
                W, V, M = self.unflatten(state, k)
                st.W_hat = W.clone()
                st.V_hat = V.clone()
                if M is not None:
                    st.mu = M.clone()

    def weights_dot(self, steps, like: Tensor) -> Tensor:
        """The controller's part of ``d state / dt``, ``[Z_dot | mu_dot]`` ``(*b, n_Z + n_mu)``, in the
        layout's order, from the steps' derivatives (:class:`~mann_torch.layer.StepEval` per step, ``None``
        for a known ``h_k``) -- eqs. nnupdate and memorywrite.

        ``like`` ``(*b, any)`` gives the batch shape, dtype and device of the empty result when every
        ``h_k`` is known (no weights: ``(*b, 0)``)."""
        zs, mus = [], []
        for ev in steps:
            if ev is None:
                continue
            zs += [ev.W_hat_dot, ev.V_hat_dot.flatten(-2)]
            if ev.mu_dot is not None:
                mus.append(ev.mu_dot.flatten(-2))
        if not zs:
            return like.new_zeros((*like.shape[:-1], 0))
        return torch.cat(zs + mus, dim=-1)

    def weights_dict(self) -> dict[str, Tensor]:
        """Current buffers by interchange name (``W_hat_k``, ``V_hat_k``, ``mu_k``)."""
        out = {}
        for k, st in enumerate(self.steps, start=1):
            if isinstance(st, MemoryAugmentedLayer):
                out[f"W_hat_{k}"], out[f"V_hat_{k}"], out[f"mu_{k}"] = st.W_hat, st.V_hat, st.mu
        return out

    # -- the control law ---------------------------------------------------------------
    def theta_integral(self, plant, x: Tensor, k: int, e_k: Tensor, x_kd: Tensor) -> Tensor:
        r""":math:`\int_0^1 \theta \bar g_k(x_{1..k-1}, \theta e_k + x_{k,d}) d\theta`, ``(*b,)``.

        The plant's closed form if it has one, else Gauss--Legendre quadrature on [0, 1].
        """
        closed = plant.g_bar_theta_integral(x, k, e_k, x_kd)
        if closed is not None:
            return closed
        shape = (-1,) + (1,) * e_k.dim()
        theta = self._theta.view(shape)
        xq = x.unsqueeze(0).expand((self.quadrature_order,) + x.shape).clone()
        xq[..., k - 1] = theta * e_k + x_kd
        vals = plant.g_bar_k(xq, k)
        return (self._theta_w.view(shape) * theta * vals).sum(0)

    def evaluate(
        self,
        t: Tensor,
        state: Tensor,
        y_d: Tensor,
        plant,
        g_bar: Tensor | None = None,
        with_derivatives: bool = True,
    ) -> ControlEval:
        """All control signals (and each network's derivatives) at time ``t``.

        Parameters
        ----------
        t: time (0-dim, or broadcastable ``(T, 1, ..)`` for output evaluation);
        state: ``(*b, D)`` -- the closed loop's flat state (:attr:`layout`: ``x``, weights, memories);
        y_d: ``(*b, n+1)`` -- ``y_d`` and its derivatives;
        plant: supplies ``g_bar`` (and its theta-integral);
        g_bar: ``(*b, n)`` precomputed ``plant.g_bar(x)`` (optional).
        """
        es, xds, Ks, hs, u, evals = self.signals(t, state, y_d, plant, g_bar, with_derivatives)
        stack = lambda seq: torch.stack(torch.broadcast_tensors(*seq), dim=-1)  # noqa: E731
        return ControlEval(stack(es), stack(xds), stack(Ks), stack(hs), u, evals)

    def signals(
        self,
        t: Tensor,
        state: Tensor,
        y_d: Tensor,
        plant,
        g_bar: Tensor | None = None,
        with_derivatives: bool = True,
    ):
        """The backstepping recursion of :meth:`evaluate`, unstacked (the right-hand side's hot path).

        Returns
        -------
        ``(e, x_d, K, h_hat, u, steps)``: lists of n tensors ``(*b,)`` each (``x_d[0] = y_d``),
        the input ``u`` ``(*b,)`` and one :class:`~mann_torch.layer.StepEval` (or ``None``) per step.
        """
        x = state[..., self.layout.x]
        if g_bar is None:
            g_bar = plant.g_bar(x)
        xs = x.unbind(-1)
        gs = g_bar.unbind(-1)
        K = self.K
        x_kd = y_d[..., 0]
        e_prev = None
        es, xds, Ks, hs, evals = [], [], [], [], []
        for k, st in enumerate(self.steps, start=1):
            e_k = xs[k - 1] - x_kd
            Z_before = self.layout.steps[k - 1].Z_before
            parts = [x[..., :k], y_d[..., : k + 1]]
            if Z_before.stop > Z_before.start:
                parts.append(state[..., Z_before])
            x_tilde = torch.cat(parts, dim=-1)
            I_k = self.theta_integral(plant, x, k, e_k, x_kd)
            if isinstance(st, KnownFunction):
                h_k = st.h(t, x_tilde)
                if not isinstance(h_k, Tensor) or h_k.shape != x_tilde.shape[:-1]:
                    got = tuple(h_k.shape) if isinstance(h_k, Tensor) else type(h_k).__name__
                    raise ShapeError(
                        f"known_h[{k}]: expected h(t, x_tilde) of shape {tuple(x_tilde.shape[:-1])} (the "
                        f"batch of x_tilde {tuple(x_tilde.shape)}), got {got}"
                    )
                K_k = (I_k + 1.0) * K
                ev = None
            else:
                W, V, M = self.unflatten(state, k)
                ev = st.evaluate(x_tilde, W, V, M, e_k if with_derivatives else None)
                h_k = ev.h_hat
                K_k = (I_k + ev.gain_norms + 1.0) * K
                if M is not None:
                    norms = torch.linalg.vector_norm(W, dim=-1) * torch.linalg.vector_norm(M, dim=(-2, -1))
                    K_k = torch.addcmul(K_k, self.k_z, norms)
            # x_{k+1,d} = (-K_k e_k - gbar_{k-1} e_{k-1} - h_k) / gbar_k   (eqs. x2d, xk1d, u)
            v = torch.addcmul(h_k, K_k, e_k)
            if e_prev is not None:
                v = torch.addcmul(v, gs[k - 2], e_prev)
            es.append(e_k)
            xds.append(x_kd)
            Ks.append(K_k)
            hs.append(h_k)
            evals.append(ev)
            x_kd = (v / gs[k - 1]).neg()
            e_prev = e_k
        return es, xds, Ks, hs, x_kd, evals

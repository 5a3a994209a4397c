r"""``MemoryAugmentedLayer``: one backstepping step's network with its working memory.

The weights ``W_hat``, ``V_hat`` and the memory ``mu`` are *ODE state*, not
``nn.Parameter``\ s: the module holds their current values as buffers (so
``state_dict()``, ``.to()`` and ``.double()`` work) and computes, for a given state,
the network outputs (eqs. nnoutput, memoryread) and the time derivatives given by the
paper's Lyapunov laws (eqs. nnupdate, memorywrite). Integration is torchdiffeq's job.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import Tensor, nn

from . import memory as _memory
from . import network as _net
from ._util import DEFAULT_DTYPE, as_tensor, check_broadcasts, check_int, check_shape, col
from .errors import ConfigError, ShapeError

__all__ = ["MemoryAugmentedLayer", "KnownFunction", "StepEval", "MEMORY_MODES", "INIT_SCHEMES"]

MEMORY_MODES = ("dynamic", "static", "off")
INIT_SCHEMES = ("zeros", "normal", "uniform")


class StepEval(NamedTuple):
    """Everything one step computes for a batch of inputs (all ``(*b, ...)``).

    ``x_e (m+1)``, ``s, q, d, M_r (N)``, ``z (n_s)`` or ``None``, ``h_hat ()``,
    ``gain_norms ()``, and the derivatives ``W_hat_dot (N+1)``, ``V_hat_dot (m+1, N)``,
    ``mu_dot (N, n_s)`` (``None`` where the state is absent or no error was given).
    """

    x_e: Tensor
    s: Tensor
    q: Tensor
    d: Tensor
    z: Tensor | None
    M_r: Tensor | None
    h_hat: Tensor
    gain_norms: Tensor
    W_hat_dot: Tensor | None
    V_hat_dot: Tensor | None
    mu_dot: Tensor | None


class MemoryAugmentedLayer(nn.Module):
    r"""Two-layer sigmoid network with an external working memory (paper Sec. 3.2, 4).

    .. math::
        q = a = \sigma(\hat V^T x_e), \quad z = \mathrm{softmax}(\mu^T q), \quad M_r = \mu z,

        \hat h = \hat W^T(\hat\sigma + [M_r; 0])

        \dot{\hat W} = C_w((\hat\sigma - \hat\sigma'\hat V^T x_e)e - \kappa\hat W), \quad
        \dot{\hat V} = C_v(x_e e \hat W^T\hat\sigma' - \kappa \hat V), \quad
        \dot\mu_j = z_j(-\mu_j + c_w a + \hat W_{1:N} e)

    Parameters
    ----------
    m:
        Input size (length of ``x_tilde``).
    N:
        Hidden units.
    n_s:
        Memory slots (columns of ``mu``).
    memory:
        ``"dynamic"`` -- the paper's MANN; ``"off"`` -- the plain NN controller (no read
        term, no memory state); ``"static"`` -- an ablation: the memory replaced by its
        steady state ``M_r = c_w q`` (no memory state).
    C_w, C_v, kappa, c_w:
        Learning rates, sigma-modification and write constant; scalars or tensors that
        broadcast against the batch shape ``(*batch,)``. ``c_w = 0`` is the paper's
        "MANN-w" ablation.
    init:
        Initial ``W_hat``/``V_hat``: ``"zeros"``, ``"normal"`` (``init_scale * N(0,1)``),
        ``"uniform"`` (``init_scale * U[0,1)``), or a mapping with tensors ``W_hat``
        ``(*batch, N+1)``, ``V_hat`` ``(*batch, m+1, N)`` and optionally ``mu``
        ``(*batch, N, n_s)``.
    mu_init:
        Initial memory: ``"zeros"`` (default; the paper gives none, ``docs/paper.md``) or any of the
        schemes above.
    generator:
        A ``torch.Generator`` for the random schemes (reproducible draws).
    batch_shape:
        Leading batch shape of the drawn weights (one independent draw per element).
    """

    def __init__(
        self,
        m: int,
        N: int,
        n_s: int = 1,
        *,
        memory: str = "dynamic",
        C_w=10.0,
        C_v=10.0,
        kappa=0.0,
        c_w=0.75,
        init: str | Mapping[str, Tensor] = "uniform",
        init_scale: float = 1.0,
        mu_init: str = "zeros",
        generator: torch.Generator | None = None,
        batch_shape: tuple[int, ...] = (),
        dtype: torch.dtype = DEFAULT_DTYPE,
        device=None,
    ):
        super().__init__()
        self.m = check_int(m, "m", minimum=1)
        self.N = check_int(N, "N", minimum=1)
        self.n_s = check_int(n_s, "n_s", minimum=1)
        if memory not in MEMORY_MODES:
            raise ConfigError(f"memory: expected one of {MEMORY_MODES}, got {memory!r}", key="memory")
        self.memory = memory
        kw = dict(dtype=dtype, device=device)
        self.register_buffer("C_w", as_tensor(C_w, "C_w", positive=True, **kw))
        self.register_buffer("C_v", as_tensor(C_v, "C_v", positive=True, **kw))
        self.register_buffer("kappa", as_tensor(kappa, "kappa", nonnegative=True, **kw))
        self.register_buffer("c_w", as_tensor(c_w, "c_w", nonnegative=True, **kw))
        for name in ("C_w", "C_v", "kappa", "c_w"):
            check_broadcasts(getattr(self, name), tuple(batch_shape), name)
        W, V, mu = self._initial_weights(
            init, init_scale, mu_init, generator, tuple(batch_shape), dtype, device
        )
        self.register_buffer("W_hat", W)
        self.register_buffer("V_hat", V)
        self.register_buffer("mu", mu)

    # -- sizes -----------------------------------------------------------------------
    @property
    def has_memory_state(self) -> bool:
        """Whether ``mu`` is ODE state (only for ``memory="dynamic"``)."""
        return self.memory == "dynamic"

    @property
    def state_sizes(self) -> tuple[int, int, int]:
        """Flat sizes of ``(W_hat, V_hat, mu)`` in the ODE state."""
        return self.N + 1, (self.m + 1) * self.N, self.N * self.n_s if self.has_memory_state else 0

    def extra_repr(self) -> str:
        return f"m={self.m}, N={self.N}, n_s={self.n_s}, memory={self.memory!r}"

    # -- initialisation ----------------------------------------------------------------
    def _draw(self, scheme, shape, scale, generator, dtype, device, name):
        """``shape`` drawn by ``scheme``: in float64 on the generator's device, then cast, so that a
        seed gives the same weights (to the target's rounding) in every dtype and on every device."""
        if scheme == "zeros":
            return torch.zeros(shape, dtype=dtype, device=device)
        if scheme in ("normal", "uniform"):
            on = generator.device if generator is not None else torch.device("cpu")
            draw = torch.randn if scheme == "normal" else torch.rand
            w = draw(shape, generator=generator, dtype=torch.float64, device=on)
            return (scale * w).to(dtype=dtype or torch.get_default_dtype(), device=device)
        raise ConfigError(
            f"{name}: expected one of {INIT_SCHEMES} or explicit tensors, got {scheme!r}", key=name
        )

    def _initial_weights(self, init, scale, mu_init, generator, batch_shape, dtype, device):
        N, m, n_s = self.N, self.m, self.n_s
        shapes = {"W_hat": (N + 1,), "V_hat": (m + 1, N), "mu": (N, n_s)}
        if isinstance(init, Mapping):
            unknown = set(init) - set(shapes)
            if unknown:
                raise ConfigError(
                    f"init: unknown array name(s) {sorted(unknown)}; expected W_hat, V_hat, mu", key="init"
                )
            out = []
            for name, tail in shapes.items():
                if name not in init:
                    if name == "mu":
                        out.append(
                            self._draw(
                                mu_init, batch_shape + tail, scale, generator, dtype, device, "mu_init"
                            )
                        )
                        continue
                    raise ConfigError(
                        f"init: missing array {name!r} of shape (*batch, {', '.join(map(str, tail))})",
                        key="init",
                    )
                t = torch.as_tensor(init[name], dtype=dtype, device=device)
                check_shape(t, tail, f"init[{name!r}]")
                out.append(t.clone())
            return tuple(out)
        if not isinstance(init, str):
            raise ConfigError(
                f"init: expected one of {INIT_SCHEMES} or a mapping of tensors, got {type(init).__name__}",
                key="init",
            )
        W = self._draw(init, batch_shape + shapes["W_hat"], scale, generator, dtype, device, "init")
        V = self._draw(init, batch_shape + shapes["V_hat"], scale, generator, dtype, device, "init")
        mu = self._draw(mu_init, batch_shape + shapes["mu"], scale, generator, dtype, device, "mu_init")
        return W, V, mu

    # -- the math ----------------------------------------------------------------------
    def evaluate(
        self, x_tilde: Tensor, W_hat: Tensor, V_hat: Tensor, mu: Tensor | None, e: Tensor | None = None
    ) -> StepEval:
        """Outputs and (if ``e`` is given) time derivatives for explicit state tensors.

        Parameters
        ----------
        x_tilde: ``(*b, m)``;  W_hat: ``(*b, N+1)``;  V_hat: ``(*b, m+1, N)``;
        mu: ``(*b, N, n_s)`` (ignored unless ``memory="dynamic"``);  e: ``(*b,)`` -- this step's error.

        This is the hot path: shapes are not checked here (see :meth:`forward`).
        """
        x_e = _net.augment(x_tilde)
        s = _net.pre_activation(V_hat, x_e)
        q = torch.sigmoid(s)
        d = _net.sigma_prime_diag(q)
        z = None
        if self.memory == "dynamic":
            z, M_r = _memory.memory_read(mu, q)
        elif self.memory == "static":
            M_r = col(self.c_w) * q
        else:
            M_r = None
        h_hat = _net.nn_output(W_hat, q, M_r)
        Wd, ds = W_hat[..., :-1] * d, d * s  # shared by the gain and the laws
        gain = _net.gain_norms(x_e, W_hat, d, s, Wd=Wd, ds=ds)
        W_dot = V_dot = mu_dot = None
        if e is not None:
            W_dot = _net.W_hat_dot(W_hat, q, d, s, e, self.C_w, self.kappa, ds=ds)
            V_dot = _net.V_hat_dot(V_hat, x_e, W_hat, d, e, self.C_v, self.kappa, Wd=Wd)
            if self.memory == "dynamic":
                mu_dot = _memory.memory_write(mu, z, q, W_hat, e, self.c_w)
        return StepEval(x_e, s, q, d, z, M_r, h_hat, gain, W_dot, V_dot, mu_dot)

    def _state_or_buffers(self, x_tilde, W_hat, V_hat, mu):
        check_shape(x_tilde, (self.m,), "x_tilde")
        W_hat = self.W_hat if W_hat is None else W_hat
        V_hat = self.V_hat if V_hat is None else V_hat
        mu = self.mu if mu is None else mu
        check_shape(W_hat, (self.N + 1,), "W_hat")
        check_shape(V_hat, (self.m + 1, self.N), "V_hat")
        check_shape(mu, (self.N, self.n_s), "mu")
        return W_hat, V_hat, mu

    def forward(
        self,
        x_tilde: Tensor,
        W_hat: Tensor | None = None,
        V_hat: Tensor | None = None,
        mu: Tensor | None = None,
    ) -> StepEval:
        """Network outputs for a batch of inputs (eqs. nnoutput, memoryread).

        Uses the module's buffers for any state not given. Returns a :class:`StepEval`
        without derivatives; ``sigma_hat``/``sigma_hat_prime`` follow from ``q`` via
        :func:`mann_torch.network.sigma_hat` and :func:`~mann_torch.network.sigma_hat_prime`.

        Raises
        ------
        ShapeError
            If a tensor's trailing shape is not the documented one.
        """
        W_hat, V_hat, mu = self._state_or_buffers(x_tilde, W_hat, V_hat, mu)
        return self.evaluate(x_tilde, W_hat, V_hat, mu)

    def derivatives(
        self,
        x_tilde: Tensor,
        e: Tensor,
        W_hat: Tensor | None = None,
        V_hat: Tensor | None = None,
        mu: Tensor | None = None,
    ):
        """``(W_hat_dot, V_hat_dot, mu_dot)`` for error ``e`` ``(*b,)`` (eqs. nnupdate, memorywrite).

        ``mu_dot`` is ``None`` unless ``memory="dynamic"``.
        """
        W_hat, V_hat, mu = self._state_or_buffers(x_tilde, W_hat, V_hat, mu)
        if not isinstance(e, Tensor):
            raise ShapeError(f"e: expected a tensor of shape (*batch,), got {type(e).__name__}")
        ev = self.evaluate(x_tilde, W_hat, V_hat, mu, e)
        return ev.W_hat_dot, ev.V_hat_dot, ev.mu_dot


class KnownFunction(nn.Module):
    r"""A backstepping step whose ``h_k`` is known exactly (no network, no weights).

    Used for checks and comparisons, e.g. the ideal controller ``u*`` of Lemma 1.

    Parameters
    ----------
    h:
        Callable ``h(t, x_tilde) -> (*b,)`` with ``x_tilde`` the step's input
        ``(*b, m)`` (eq. xk1d's ordering, with no weights of known steps in it).
    m:
        Input size.
    """

    memory = "off"
    has_memory_state = False
    N = 0
    n_s = 0

    def __init__(self, h, m: int):
        super().__init__()
        if not callable(h):
            raise ConfigError(f"h: expected a callable h(t, x_tilde), got {type(h).__name__}", key="h")
        self.h = h
        self.m = check_int(m, "m", minimum=1)

    @property
    def state_sizes(self) -> tuple[int, int, int]:
        return 0, 0, 0

    def extra_repr(self) -> str:
        return f"m={self.m}, h={getattr(self.h, '__name__', repr(self.h))}"

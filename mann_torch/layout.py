r"""Where everything sits in the flat ODE state of a closed loop.

The state of a :class:`~mann_torch.ClosedLoop` is one tensor ``(*batch, D)``:

.. code-block:: text

    [ x (n) | Z_1, ..., Z_n | vec mu_1, ..., vec mu_n ]
    Z_k = [ W_hat_k (N + 1) | vec V_hat_k ((m_k + 1) N) ]

``vec`` is row-major: entry ``(r, c)`` of ``V_hat_k`` ``(m_k + 1, N)`` is at
``V_hat.start + r N + c`` and entry ``(i, j)`` of ``mu_k`` ``(N, n_s)`` at ``mu.start + i n_s + j``.
A step whose ``h_k`` is known has no weights; memories are state only for ``memory="dynamic"``.
``Z_1, ..., Z_{k-1}`` is one contiguous slice (:attr:`StepLayout.Z_before`), the tail of the
network input ``x_tilde_k`` (eq. xk1d).

:class:`StateLayout` is the one description of this layout: the controller, the closed loop,
the fast right-hand side's gathers, the recorder and the error messages (:meth:`component_name`)
all read it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from torch import Tensor

__all__ = ["StepLayout", "StateLayout"]


@dataclass(frozen=True)
class StepLayout:
    """The slices of backstepping step ``k``'s weights and memory in the flat state.

    Attributes
    ----------
    k: 1-based step index.
    m: input size ``m_k`` (length of ``x_tilde_k``).
    N: hidden units (0 for a step with a known ``h_k``).
    n_s: memory slots held as state (0 unless ``memory="dynamic"``).
    W_hat: ``N + 1`` entries (the output bias last).
    V_hat: ``(m + 1) N`` entries, row-major ``(m + 1, N)`` (the hidden bias as the last row).
    mu: ``N n_s`` entries, row-major ``(N, n_s)``; ``None`` without memory state.
    Z_before: ``Z_1, ..., Z_{k-1}``, the earlier steps' weights (an empty slice for k = 1).
    """

    k: int
    m: int
    N: int
    n_s: int
    W_hat: slice
    V_hat: slice
    mu: slice | None
    Z_before: slice

    @property
    def has_weights(self) -> bool:
        return self.N > 0

    def V_hat_index(self, r: int, c: int) -> int:
        """Flat state index of ``V_hat_k[r, c]`` (0-based ``r < m + 1``, ``c < N``)."""
        return self.V_hat.start + r * self.N + c

    def mu_index(self, i: int, j: int) -> int:
        """Flat state index of ``mu_k[i, j]`` (0-based ``i < N``, ``j < n_s``)."""
        if self.mu is None:
            raise ValueError(f"step {self.k} has no memory state")
        return self.mu.start + i * self.n_s + j


@dataclass(frozen=True)
class StateLayout:
    """The flat state ``[x | Z | mu]`` of an n-th order closed loop (module docstring).

    Attributes
    ----------
    n: plant order.
    D: state size.
    x, Z, mu: the three blocks as slices.
    steps: one :class:`StepLayout` per backstepping step, in order.
    """

    n: int
    D: int
    x: slice
    Z: slice
    mu: slice
    steps: tuple[StepLayout, ...]

    @classmethod
    def build(cls, n: int, sizes: Sequence[tuple[int, int, int]]) -> StateLayout:
        """The layout for ``n`` steps of sizes ``(m_k, N_k, n_s_k)`` (``N_k = 0``: no weights,
        ``n_s_k = 0``: no memory state)."""
        if len(sizes) != n:
            raise ValueError(f"StateLayout: expected {n} step sizes, got {len(sizes)}")
        z = n
        blocks = []
        for m, N, _ in sizes:
            nW, nV = (N + 1, (m + 1) * N) if N else (0, 0)
            blocks.append((slice(z, z + nW), slice(z + nW, z + nW + nV)))
            z += nW + nV
        mu = z
        steps = []
        for k, ((m, N, n_s), (W, V)) in enumerate(zip(sizes, blocks), start=1):
            mu_k = slice(mu, mu + N * n_s) if N and n_s else None
            mu += N * n_s if mu_k is not None else 0
            steps.append(StepLayout(k, m, N, n_s if mu_k is not None else 0, W, V, mu_k, slice(n, W.start)))
        return cls(n, mu, slice(0, n), slice(n, z), slice(z, mu), tuple(steps))

    # -- views of a state ------------------------------------------------------------
    def split(self, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x, Z, mu)`` views of ``state`` ``(*b, D)``."""
        return state[..., self.x], state[..., self.Z], state[..., self.mu]

    def W_hat(self, state: Tensor, k: int) -> Tensor:
        """``W_hat_k`` ``(*b, N + 1)``, a view of ``state`` ``(*b, D)``."""
        return state[..., self.steps[k - 1].W_hat]

    def V_hat(self, state: Tensor, k: int) -> Tensor:
        """``V_hat_k`` ``(*b, m_k + 1, N)``, a view of ``state`` ``(*b, D)``."""
        st = self.steps[k - 1]
        return state[..., st.V_hat].unflatten(-1, (st.m + 1, st.N))

    def mu_of(self, state: Tensor, k: int) -> Tensor | None:
        """``mu_k`` ``(*b, N, n_s)``, a view of ``state`` ``(*b, D)``; ``None`` without memory state."""
        st = self.steps[k - 1]
        return None if st.mu is None else state[..., st.mu].unflatten(-1, (st.N, st.n_s))

    # -- names -------------------------------------------------------------------------
    def component_name(self, index: int) -> str:
        """The name of state entry ``index`` (0-based): ``"x[1]"``, ``"V_hat_2[3, 0]"``, ``"mu_1[4, 0]"``.

        Indices outside ``[0, D)`` are named ``"state[i]"``.
        """
        if not 0 <= index < self.D:
            return f"state[{index}]"
        if index < self.n:
            return f"x[{index}]"
        for st in self.steps:
            if st.W_hat.start <= index < st.W_hat.stop:
                return f"W_hat_{st.k}[{index - st.W_hat.start}]"
            if st.V_hat.start <= index < st.V_hat.stop:
                r, c = divmod(index - st.V_hat.start, st.N)
                return f"V_hat_{st.k}[{r}, {c}]"
            if st.mu is not None and st.mu.start <= index < st.mu.stop:
                i, j = divmod(index - st.mu.start, st.n_s)
                return f"mu_{st.k}[{i}, {j}]"
        raise AssertionError(f"StateLayout: index {index} is in no block")  # the blocks tile [0, D)

r"""``StackedField``: the closed loop's right-hand side with the n steps' networks stacked.

The reference right-hand side (:meth:`ClosedLoop.state_dot`) goes step by step in the
order of the paper's equations and costs ~150 small kernels for the paper's 2nd-order
example. At small batches each kernel costs a fixed 1--2 microseconds of dispatch, so the
count is the cost. This module computes the same derivative with the work that does not
depend on the recursion done once for all n steps:

1. **gather** -- one ``index_select`` copies every step's ``W_hat_k``, ``V_hat_k`` (zero-padded
   to ``(P, N)``, ``P = m_n + 1``), ``mu_k`` and input ``x_e,k = [x_tilde_k; 1]``
   (zero-padded to ``P``) out of ``[state | y_d | 1 | 0]``, one row per (plant, step) pair. The inputs ``x_tilde_k``
   (eq. xk1d) hold only the state and the reference, never an earlier step's output, so
   the n networks can all be evaluated before the recursion. The L = (batch size) x n
   (plant, step) pairs are the batch of ``bmm``\ s: ``(L, 1, P) @ (L, P, N)`` and so on;
2. **networks** -- eqs. nnoutput and memoryread and the gain norms of eqs. x2d/xk1d for all
   steps at once; the zero padding adds exact zeros to every sum;
3. **recursion** -- the backstepping recursion (eqs. x2d, xk1d, u), the only sequential
   part: a few operations on ``(*batch,)`` tensors per step;
4. **laws** -- eqs. nnupdate and memorywrite for all steps at once, one row per pair;
5. **scatter** -- one ``index_select`` puts ``[x_dot | laws]`` back in the state layout of
   :class:`~mann_torch.ClosedLoop` (into the solver's stage row, with ``out``).

With one memory slot (``n_s = 1``, the paper's) the read needs no softmax: the softmax
of a single logit is exactly 1, so ``z = 1`` and ``M_r = mu``. Constants are 0-dim tensors (a
Python float is wrapped anew by every kernel) and the plant's functions are closures for the
solve (:meth:`~mann_torch.StrictFeedbackPlant.functions`). 65 kernels for the paper's example,
against 149 (88 against ~300 microseconds at B = 1 on the benchmark machine).

Big batches are a different regime: each kernel then works on long vectors and the cost is
memory traffic, and the stacked form's zero padding (step 1's ``V_hat`` is padded from
4 x 6 to 37 x 6 for the paper's example) and batch-first rows of length N = 6 waste it.
:meth:`StackedField.batch_last` evaluates the ``(D, B)`` transpose of the state instead --
plants innermost, each step's weights as row slices, no padding: per step only ``x_e`` and
``V^T x_e`` (their sizes differ), the rest of the networks and the laws on ``(n, N, B)`` tensors
for all steps at once, the recursion step by step -- and :func:`~mann_torch.solvers.dopri5` solves batches of 32 and more in that
layout (measured crossover on the benchmark machine); :func:`record_signals` records in it.

The formulas are those of :mod:`mann_torch.network` and :mod:`mann_torch.memory` (``sigma'``
is :func:`mann_torch.network.sigma_prime_diag`, the autograd-checked one); only their
arrangement differs, so results agree with the reference to rounding (tested for every
memory mode, orders 1--4, batched and per-step constants). The constants (``K``, ``k_z``,
``C_w``, ``C_v``, ``kappa``, ``c_w``, a time-invariant reference) are read when the field
is built, once per solve; a ``kappa`` or ``k_z`` that is zero drops its terms. The
``solver="fast"`` path of :func:`~mann_torch.simulate` uses this field (compiled, from 32
plants: under ``torch.compile`` the weight rows are gathered, the result is one
concatenation in state order and the recorder's sums are plain ones).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from .. import network as _net
from ..layer import MemoryAugmentedLayer
from .dopri5 import compiled

__all__ = ["StackedField", "stackable", "record_signals"]


def stackable(loop) -> str | None:
    """``None`` if :class:`StackedField` can evaluate ``loop``, else the reason it cannot."""
    steps = list(loop.controller.steps)
    if not all(isinstance(st, MemoryAugmentedLayer) for st in steps):
        return "a step has a known h_k (known_h)"
    if len({(st.N, st.n_s, st.memory) for st in steps}) != 1:
        return "the steps differ in N, n_s or memory"
    return None


class StackedField:
    r"""``d state / dt`` of a :class:`~mann_torch.ClosedLoop` on one interval, steps stacked.

    Computes what :class:`~mann_torch.closed_loop.IntervalField` computes -- same state
    layout, same equations -- with the steps' networks evaluated together (module docstring).
    A plain callable ``field(t, state)``, pure like the reference.

    Parameters
    ----------
    loop: the closed loop; every step a :class:`~mann_torch.MemoryAugmentedLayer` with the
        same ``N``, ``n_s`` and memory mode (see :func:`stackable`).
    scale, offset: the interval's ``f`` map (``(*batch, n)`` or broadcastable).
    batch_shape: the batch shape of the states it will be called with.

    Raises
    ------
    ValueError
        If the loop's structure cannot be stacked (the reason is named).
    """

    def __init__(self, loop, scale: Tensor, offset: Tensor, batch_shape=()):
        why = stackable(loop)
        if why is not None:
            raise ValueError(f"StackedField: cannot stack this controller: {why}")
        ctrl, plant, ref = loop.controller, loop.plant, loop.reference
        steps = list(ctrl.steps)
        n, N, n_s = loop.n, steps[0].N, steps[0].n_s
        b = tuple(batch_shape)
        B = math.prod(b)
        self.n, self.N, self.n_s, self.b, self.B, self.L = n, N, n_s, b, B, B * n
        self.memory = steps[0].memory
        self.P = ctrl.m[-1] + 1
        self.D = D = loop.state_size
        self.solo = b == ()
        self.scale, self.offset = scale, offset
        fns = plant.functions()
        self._g_bar, self._xdot, self._derivatives = fns.g_bar, fns.xdot, ref.derivatives
        # the theta-integral of the gain: the plant's closed form, else the controller's choice (quadrature)
        self._theta = fns.theta_integral or (
            lambda x, k, e_k, x_kd: ctrl.theta_integral(plant, x, k, e_k, x_kd)
        )
        dtype, device = ctrl.K.dtype, ctrl.K.device
        self._build_indices(ctrl, steps, D, device)

        # the reference: once per solve if it does not depend on t (both layouts)
        self._pad = torch.tensor([1.0, 0.0], dtype=dtype, device=device)
        self._tail = self._y_d0 = self._tail_T = None
        if ref.time_invariant:
            y_d = ref.derivatives(torch.zeros((), dtype=dtype, device=device), n)
            self._tail, self._y_d0 = self._reference_tail(y_d)
            self._tail_T = self._reference_tail_T(y_d)

        # constants: a 0-dim tensor where every (plant, step) shares one number (a Python float
        # would be wrapped into a tensor by every kernel that takes it), else (L, 1, 1) rows
        self.time_invariant = (
            ref.time_invariant
        )  # the derivative does not depend on t (the solver may reuse t)
        self.K = self._plant_constant(ctrl.K)
        self._K_t = (
            ctrl.K.detach().clone() if isinstance(self.K, float) else None
        )  # K as a 0-dim tensor (one kernel for K (1 + gain))
        self._neg_K_rows = -self._rows([ctrl.K] * n)
        self.k_z = None if self.memory != "dynamic" or _is_zero(ctrl.k_z) else self._rows([ctrl.k_z] * n)
        self._k_z_plant = self._plant_constant(ctrl.k_z)
        self.c_w = self._rows([st.c_w for st in steps])
        self._one_plus_c_w = 1.0 + self.c_w
        # per law entry of a (plant, step) row [W_hat_{1:N} | w_b | V_hat]: C_w (N + 1 times), then C_v
        self._C_WV = self._law_row(self._rows([st.C_w for st in steps]), self._rows([st.C_v for st in steps]))
        self._ones_L = torch.ones((self.L, 1, 1), dtype=dtype, device=device)
        # the same for the weight decay kappa C (None: kappa = 0 for every step, the terms are dropped)
        self._kappa_WV = None
        if not all(_is_zero(st.kappa) for st in steps):
            self._kappa_WV = self._law_row(
                self._rows([st.C_w * st.kappa for st in steps]),
                self._rows([st.C_v * st.kappa for st in steps]),
            )

        # the batch-last layout: each step's slices of the state rows, and per-step constants
        # (floats, or (1, B) rows: its kernels run over whole rows of plants, so the wrapping of a
        # Python float is negligible there)
        z0, mu0 = n, n + ctrl.n_Z
        self._init_batch_last(ctrl, steps, z0, mu0)
        self._steps_T = []
        for k, st in enumerate(steps, start=1):
            a, bV, c = _z_slices(ctrl)[k - 1]
            decay = not _is_zero(st.kappa)
            self._steps_T.append(
                _StepT(
                    W=(z0 + a, z0 + bV),
                    V=(z0 + bV, z0 + c),
                    m=st.m,
                    z_end=a,
                    kappa_W=self._row_T(st.C_w * st.kappa, True) if decay else None,
                    kappa_V=self._row_T(st.C_v * st.kappa, True) if decay else None,
                )
            )
        rows = [n] + [r for st in self._steps_T for r in (*st.W, *st.V)] + [mu0]
        if rows[::2] != rows[1::2]:  # _laws_cat's order: x, then W_k and V_k step by step, then mu
            raise AssertionError(
                f"StackedField: state rows {rows}, expected x, W_k, V_k, .., mu back to back"
            )

    # -- construction helpers ----------------------------------------------------------
    def _init_batch_last(self, ctrl, steps, z0: int, mu0: int) -> None:
        """Row maps and stacked constants of the batch-last layout, whose networks run on
        ``(n, N, *cols)`` tensors for all steps at once."""
        n, N, n_s = self.n, self.N, self.n_s
        w_starts = [z0 + _z_slices(ctrl)[k][0] for k in range(n)]
        gaps = {b - a for a, b in zip(w_starts, w_starts[1:])}
        # the steps' W_hat rows evenly spaced (always for n <= 2): strided views, else gathered copies
        self._W_gap = (gaps.pop() if gaps else 0) if len(gaps) <= 1 else None
        self._W_start = w_starts[0]
        kw = dict(dtype=torch.long, device=self._gather.device)
        self._W_index = torch.tensor([w + i for w in w_starts for i in range(N)], **kw)
        self._Wb_index = torch.tensor([w + N for w in w_starts], **kw)
        if self.memory == "dynamic":
            starts = [mu0 + _mu_starts(ctrl)[k] for k in range(n)]
            if starts != [mu0 + k * N * n_s for k in range(n)]:
                raise AssertionError(
                    f"StackedField: memories at {starts}, expected consecutive blocks of {N * n_s}"
                )
        self._mu0 = mu0
        self._C_w_T = self._stack_T([st.C_w for st in steps])
        self._C_v_T = self._stack_T([st.C_v for st in steps])
        self._c_w_T = self._stack_T([st.c_w for st in steps])
        # C_v e is C_w e when both are one number (the paper's C_w = C_v = 10)
        self._C_v_is_C_w = (
            isinstance(self._C_w_T, float) and isinstance(self._C_v_T, float) and self._C_v_T == self._C_w_T
        )

    def _stack_T(self, values: list[Tensor]):
        """Per-step constants ``(*cb,)`` as one float (all steps, all plants one number) or ``(n, 1, B)`` rows:
        :meth:`_rows` transposed to the batch-last layout."""
        r = self._rows(values)
        return (
            float(r) if r.dim() == 0 else r.view(self.B, self.n).t().reshape(self.n, 1, self.B).contiguous()
        )

    def _build_indices(self, ctrl, steps, D: int, device) -> None:
        n, N, n_s, P = self.n, self.N, self.n_s, self.P
        one, zero = D + n + 1, D + n + 2  # positions in the gather source [state | y_d | 1 | 0]
        z0, mu0 = n, n + ctrl.n_Z
        dynamic = self.memory == "dynamic"
        # gather: one row per (plant, step) pair, [Wn (N) | Wb | V (P N) | M (N n_s) | MT (n_s N) | x_e (P)]
        rows = []
        for k, st in enumerate(steps, start=1):
            a, bV, _ = _z_slices(ctrl)[k - 1]
            Wn = [z0 + a + i for i in range(N)]
            V = [z0 + bV + r * N + c if r <= st.m else zero for r in range(P) for c in range(N)]
            M, MT = [], []
            if dynamic:
                m0 = mu0 + _mu_starts(ctrl)[k - 1]
                MT = [m0 + i * n_s + j for j in range(n_s) for i in range(N)]
                if n_s > 1:  # one slot: mu (N, 1) and its transpose are the same entries, gathered once (MT)
                    M = [m0 + i * n_s + j for i in range(N) for j in range(n_s)]
            # x_tilde_k = [x_1..x_k, y_d..y_d^(k), Z_1..Z_{k-1}] (eq. xk1d), then the bias input
            xe = list(range(k)) + [D + j for j in range(k + 1)] + [z0 + j for j in range(a)] + [one]
            if len(xe) != st.m + 1:
                raise AssertionError(
                    f"StackedField: step {k} input of size {len(xe) - 1}, expected m_{k} = {st.m}"
                )
            pieces = [Wn, [z0 + a + N], V, M, MT, xe + [zero] * (P - len(xe))]
            rows += [i for p in pieces for i in p]
        self.sizes = [len(p) for p in pieces]
        kw = dict(dtype=torch.long, device=device)
        self._gather = torch.tensor(rows, **kw)

        # scatter: where each state entry sits in [x_dot | laws of (plant, step) pairs], each pair's
        # laws a row [Wn_dot (N) | Wb_dot | V_dot (P N) | muT_dot (n_s N, dynamic memory)]
        R = N + 1 + P * N + (n_s * N if dynamic else 0)
        where = list(range(n)) + [0] * (D - n)
        for k, st in enumerate(steps, start=1):
            a, bV, _ = _z_slices(ctrl)[k - 1]
            base = n + (k - 1) * R
            for i in range(N):
                where[z0 + a + i] = base + i
            where[z0 + a + N] = base + N
            for r in range(st.m + 1):
                for c in range(N):
                    where[z0 + bV + r * N + c] = base + N + 1 + r * N + c
            if dynamic:
                m0 = mu0 + _mu_starts(ctrl)[k - 1]
                for i in range(N):
                    for j in range(n_s):
                        where[m0 + i * n_s + j] = base + N + 1 + P * N + j * N + i
        self._scatter = torch.tensor(where, **kw)

    def _reference_tail(self, y_d: Tensor):
        """``[y_d, .., y_d^(n), 1, 0]`` per plant (``(B, n+3)``, or ``(n+3,)`` solo) and ``y_d`` ``(*b,)``."""
        y_d = y_d.expand(self.b + (self.n + 1,))
        if self.solo:
            return torch.cat([y_d, self._pad]), y_d[..., 0]
        return torch.cat([y_d.reshape(self.B, -1), self._pad.expand(self.B, 2)], dim=1), y_d[..., 0]

    def _reference_tail_T(self, y_d: Tensor) -> Tensor:
        """``[y_d, .., y_d^(n), 1, 0]`` as rows ``(n+3, B)``: the transpose of :meth:`_reference_tail`'s."""
        return self._reference_tail(y_d)[0].reshape(self.B, -1).t().contiguous()

    def _row_T(self, c: Tensor, tensor: bool = False):
        """One step's constant ``(*cb,)`` as a float (0-dim; a tensor if ``tensor``) or a ``(1, B)`` row."""
        if c.dim() == 0:
            return c.clone() if tensor else float(c)
        return c.expand(self.b).reshape(1, self.B).clone()

    def _law_row(self, c_W: Tensor, c_V: Tensor) -> Tensor:
        """``[c_W] * (N + 1) + [c_V] * (P N)`` per (plant, step): ``(N + 1 + P N,)`` or ``(L, 1, N + 1 + P N)``."""
        W, V = self.N + 1, self.P * self.N
        if c_W.dim() == 0 and c_V.dim() == 0:
            return torch.cat([c_W.expand(W), c_V.expand(V)])
        c_W, c_V = (c.expand(self.L, 1, 1) for c in (c_W, c_V))
        return torch.cat([c_W.expand(self.L, 1, W), c_V.expand(self.L, 1, V)], dim=-1)

    def _plant_constant(self, c: Tensor):
        return float(c) if c.dim() == 0 else c

    def _rows(self, values: list[Tensor]) -> Tensor:
        """Per-step constants ``(*cb,)`` as one 0-dim tensor (all one number) or ``(L, 1, 1)`` rows."""
        if all(v.dim() == 0 for v in values) and len({float(v) for v in values}) == 1:
            return values[0].clone()
        stacked = torch.stack(torch.broadcast_tensors(*values), dim=-1)  # (*cb, n)
        return stacked.expand(self.b + (self.n,)).reshape(self.L, 1, 1).clone()

    # -- the right-hand side -----------------------------------------------------------
    accepts_out = True  # __call__(t, state, out=...) writes the derivative into ``out`` (dopri5's stage rows)

    def __call__(self, t: Tensor, state: Tensor, out: Tensor | None = None) -> Tensor:
        """``d state / dt`` ``(*batch, D)``; ``out``: a tensor of that shape to write it into."""
        n, N, P, L, b = self.n, self.N, self.P, self.L, self.b
        if self._tail is not None:
            tail, y_d0 = self._tail, self._y_d0
        else:
            tail, y_d0 = self._reference_tail(self._derivatives(t, n))
        src = (
            torch.cat([state, tail]) if self.solo else torch.cat([state.reshape(self.B, self.D), tail], dim=1)
        )
        W_row, Wb, V, M, MT, x_row = (
            torch.index_select(src, -1, self._gather).view(L, 1, -1).split_with_sizes(self.sizes, -1)
        )
        W_col, x_col = W_row.mT, x_row.mT
        V = V.view(L, P, N)

        # networks of all steps (eqs. nnoutput, memoryread), rows (L, 1, .)
        s = torch.bmm(x_row, V)
        q = torch.sigmoid(s)
        d = _net.sigma_prime_diag(q)
        if self.memory == "dynamic" and self.n_s == 1:
            # one slot: z = softmax of a single logit = 1 exactly, M_r = mu (eq. memoryread)
            M = MT
            z = None
            hidden = q + MT
        elif self.memory == "dynamic":
            M, MT = M.view(L, N, self.n_s), MT.view(L, self.n_s, N)
            z = torch.softmax(torch.bmm(q, M), dim=-1)  # (L, 1, n_s)
            hidden = torch.baddbmm(q, z, MT)  # q + M_r
        elif self.memory == "static":
            hidden = q * self._one_plus_c_w  # q + M_r with M_r = c_w q
        else:
            hidden = q
        # the recursion below runs on negated h and K, so that x_{k+1,d} = -v / g_bar is one division
        neg_h = torch.baddbmm(
            Wb, hidden, W_col, beta=-1.0, alpha=-1.0
        )  # -(W^T (sigma_hat + [M_r; 0])), (L, 1, 1)
        Wd = W_row * d
        ds = d * s
        # x_e (W d)^T, (L, 1, P N): the V law's direction, and the first gain norm
        XW = torch.bmm(x_col, Wd).view(L, 1, P * N)
        # ||x_e W^T sigma'||_F^2 + ||sigma' V^T x_e||^2 (eqs. x2d, xk1d), (L, 1, 1)
        gain = torch.baddbmm(torch.bmm(XW, XW.mT), ds, ds.mT)
        neg_Kg = torch.addcmul(self._neg_K_rows, gain, self._neg_K_rows)  # -K (1 + norms)
        if self.k_z is not None:
            W_norm = torch.sqrt(torch.baddbmm(Wb * Wb, W_row, W_col))
            neg_Kg = neg_Kg - self.k_z * W_norm * torch.linalg.vector_norm(M, dim=(-2, -1), keepdim=True)

        # the backstepping recursion (eqs. x2d, xk1d, u), on (*b,) tensors
        x = state[..., :n]
        g_bar = self._g_bar(x)
        if self.solo:
            r = torch.cat([x, g_bar, neg_h.view(-1), neg_Kg.view(-1)]).unbind(0)  # one unbind for all four
            xs, gs, hs, Kgs = r[:n], r[n : 2 * n], r[2 * n : 3 * n], r[3 * n :]
        else:
            gs, xs = g_bar.unbind(-1), x.unbind(-1)
            hs, Kgs = neg_h.view(b + (n,)).unbind(-1), neg_Kg.view(b + (n,)).unbind(-1)
        x_kd, es = y_d0, []
        for k in range(n):
            e_k = xs[k] - x_kd
            I_k = self._theta(x, k + 1, e_k, x_kd)
            neg_K_k = (
                torch.add(Kgs[k], I_k, alpha=-self.K)
                if isinstance(self.K, float)
                else torch.addcmul(Kgs[k], I_k, self.K, value=-1.0)
            )
            neg_v = torch.addcmul(hs[k], neg_K_k, e_k)  # -(h_k + K_k e_k ..)
            if k:
                neg_v = torch.addcmul(neg_v, gs[k - 1], es[-1], value=-1.0)  # .. + g_bar_{k-1} e_{k-1})
            es.append(e_k)
            x_kd = neg_v / gs[k]
        x_dot = self._xdot(x, x_kd, self.scale, self.offset, g_bar=g_bar)
        e = torch.stack(es, dim=-1).view(L, 1, 1)

        # the laws of all steps (eqs. nnupdate, memorywrite), rows (L, 1, .):
        # [W_dot | V_dot] = e [C_w (sigma_hat - sigma' s) | C_w | C_v x_e (W d)^T] (- kappa C [W | V])
        WV_dot = torch.cat([q - ds, self._ones_L, XW], dim=-1) * (e * self._C_WV)
        if self._kappa_WV is not None:
            WV_dot = torch.addcmul(
                WV_dot, torch.cat([W_row, Wb, V.view(L, 1, P * N)], dim=-1), self._kappa_WV, value=-1.0
            )
        parts = [WV_dot]
        if self.memory == "dynamic":
            target = torch.addcmul(q * self.c_w, W_row, e)  # c_w a + W_hat_{1:N} e
            # mu_j' = z_j (target - mu_j), (L, n_s, N)
            parts.append(target - MT if z is None else ((target - MT) * z.mT).view(L, 1, self.n_s * N))
        laws = torch.cat(parts, dim=-1)  # (L, 1, R)
        if self.solo:
            return torch.index_select(torch.cat([x_dot, laws.view(-1)]), 0, self._scatter, out=out)
        src = torch.cat([x_dot.expand(b + (n,)).reshape(self.B, n), laws.view(self.B, -1)], dim=1)
        return torch.index_select(
            src, 1, self._scatter, out=None if out is None else out.view(self.B, self.D)
        ).view(b + (self.D,))

    def batch_last(self, t: Tensor, state_T: Tensor, out: Tensor | None = None) -> Tensor:
        r"""The same derivative in the batch-last layout: ``state_T`` ``(D, B)`` -> ``(D, B)``.

        ``out``: a ``(D, B)`` tensor to write the result into (not aliasing ``state_T``);
        default a new one.

        ``state_T[:, i]`` is batch element ``i`` (row-major over the batch shape). Every tensor
        is ``(., B)`` with the plants innermost: each step's weights are row slices (views) of
        the state, each kernel runs over long contiguous rows (vectorised over plants), there
        is no padding, the steps' networks and laws run together on ``(n, N, B)`` tensors
        (strided views of the state and of the result where the steps' rows are evenly
        spaced, as for n <= 2; gathered copies otherwise), and each law writes straight into its
        rows of the result (``out`` or a new tensor; compiled, one concatenation copied into
        ``out`` if given: :meth:`_laws_cat`). The plant and the recursion see batch-first
        *views* ``(*batch, n)``. The layout for big batches.
        """
        return self._columns(t, state_T, out, None)

    def _columns(self, t: Tensor, state_T: Tensor, out: Tensor | None, rec: dict | None):
        """:meth:`batch_last`; with ``rec`` (a dict of lists) the recorded signals instead of the laws.

        ``state_T`` is ``(D, *cols)`` with ``prod(cols) = B`` (the solver's ``(D, B)``, or the
        recorder's ``(D, T, *batch)`` view of the output rows). Three passes: the networks of
        all steps (per step only ``x_e`` and ``V^T x_e``, the rest on ``(n, N, *cols)`` tensors
        for all steps at once: fewer, longer kernels), the recursion step by step, and the laws
        (again for all steps at once, except ``V``'s, whose sizes differ).
        """
        n, N, n_s, B, b = self.n, self.N, self.n_s, self.B, self.b
        cols = tuple(state_T.shape[1:])
        if self._tail_T is not None:
            tail, x_kd = self._tail_T, self._y_d0
        else:
            y_d = self._derivatives(t, n)
            tail, x_kd = self._reference_tail_T(y_d), y_d.expand(b + (n + 1,))[..., 0]
        tail = tail.view((n + 3,) + cols)
        ones = tail[n + 1 : n + 2]
        x = state_T[:n].movedim(0, -1).reshape(b + (n,))
        g_bar = self._g_bar(x)
        gs, xs = g_bar.unbind(-1), x.unbind(-1)
        if rec is None and not torch.compiler.is_compiling():
            out = torch.empty_like(state_T) if out is None else out
        one_slot = self.memory == "dynamic" and n_s == 1
        bc = (n, 1) + cols  # a stacked constant's or e's shape against (n, N, *cols)

        # 1. networks (eqs. nnoutput, memoryread): V^T x_e and x_e^T x_e step by step, into (n, ...)
        W, Wb = self._W_rows(state_T, cols)
        if rec is None:  # the solver's (D, B) columns: W's dims lie in their own order
            s, xx = state_T.new_empty((n, N) + cols), state_T.new_empty((n,) + cols)
        else:  # the recorder's (D, T, *b) view has T outermost in memory: lay s out like W, so that
            s, xx = _empty_like_layout(W), _empty_like_layout(Wb)  # the kernels below see one layout
        x_cols, V_sq = [], []
        for k, st in enumerate(self._steps_T):
            v0, v1 = st.V
            V = state_T[v0:v1].view((st.m + 1, N) + cols)
            # x_e = [x_1..x_k, y_d..y_d^(k), Z_1..Z_{k-1}, 1] (eq. xk1d), (m+1, *cols)
            parts = [state_T[: k + 1], tail[: k + 2], state_T[n : n + st.z_end], ones]
            if rec is None:  # V^T x_e in blocks of rows; x_e^T x_e in one product and sum
                x_e = torch.cat(parts)
                x_cols.append(x_e.unsqueeze(1))
                _row_sums((x_cols[-1], V), out=(s[k],))
                torch.sum(x_e * x_e, 0, out=xx[k])
            elif torch.compiler.is_compiling():  # the recorder, compiled: plain sums, fused by the compiler
                x_e = torch.cat(parts)
                s[k] = (x_e.unsqueeze(1) * V).sum(0)
                xx[k] = (x_e * x_e).sum(0)
                V_sq.append((V * V).sum(0))
            else:  # the recorder: and the squares of V for its norm, in the same pass over V
                V_sq.append(
                    _input_sums([r for p in parts for r in p.unbind(0)], V.unbind(0), out=(s[k], xx[k]))
                )
        q = torch.sigmoid(s)
        d = _net.sigma_prime_diag(q)
        z = M = None
        if one_slot:
            # one slot: z = softmax of a single logit = 1 exactly, M_r = mu (eq. memoryread)
            M = M_r = state_T[self._mu0 : self._mu0 + n * N].view((n, N) + cols)
            hidden = q + M_r
        elif self.memory == "dynamic":
            M = state_T[self._mu0 : self._mu0 + n * N * n_s].view((n, N, n_s) + cols)
            z = torch.softmax((q.unsqueeze(2) * M).sum(1), dim=1)  # (n, n_s, *cols)
            M_r = (M * z.unsqueeze(1)).sum(2)
            hidden = q + M_r
        elif self.memory == "static":
            M_r = q * self._const(self._c_w_T, bc)
            hidden = q + M_r
        else:
            M_r, hidden = None, q
        h = (W * hidden).sum(1) + Wb  # (n, *cols) (eq. nnoutput)
        Wd = W * d
        ds = d * s
        # ||x_e W^T sigma'||_F^2 + ||sigma' V^T x_e||^2 = sum_i (x_e^T x_e (W d)_i^2 + (d s)_i^2)
        gain = torch.addcmul(ds * ds, Wd * Wd, xx.unsqueeze(1)).sum(1)
        norms = self.k_z is not None or rec is not None
        if norms:  # the weight and memory norms, for the k_z term or the record
            W_norm = torch.sqrt((W * W).sum(1) + Wb * Wb)
            mu_norm = None
            if self.memory == "dynamic":
                mu_norm = torch.sqrt((M * M).sum(1) if one_slot else (M * M).sum((1, 2)))

        # 2. the backstepping recursion (eqs. x2d, xk1d, u), on (*b,) tensors; K (1 + gain) and -g_bar
        # for all steps at once (x_{k+1,d} = v / -g_bar_k: one kernel per step)
        KG = None if self._K_t is None else torch.add(self._K_t, gain, alpha=self.K)
        neg_gs = torch.neg(g_bar).unbind(-1)
        es, e_prev = [], None
        for k in range(n):
            e_k = xs[k] - x_kd
            h_k = h[k].view(b)
            theta = self._theta(x, k + 1, e_k, x_kd)
            K_k = (
                (theta + gain[k].view(b) + 1.0) * self.K
                if KG is None
                else torch.add(KG[k].view(b), theta, alpha=self.K)
            )
            if norms:
                W_norm_k = W_norm[k].view(b)
                mu_norm_k = torch.zeros_like(h_k) if mu_norm is None else mu_norm[k].view(b)
            if self.k_z is not None:
                K_k = K_k + self._k_z_plant * (W_norm_k * mu_norm_k)
            v = torch.addcmul(h_k, K_k, e_k)
            if e_prev is not None:
                v = torch.addcmul(v, gs[k - 1], e_prev)
            if rec is not None:
                z_k = torch.ones_like(h_k).unsqueeze(0) if one_slot else (None if z is None else z[k])
                for key, val in (
                    ("e", e_k),
                    ("x_d", x_kd),
                    ("K", K_k),
                    ("h_hat", h_k),
                    ("q", q[k]),
                    ("M_r", None if M_r is None else M_r[k]),
                    ("z", z_k),
                    ("W_hat_norm", W_norm_k),
                    ("V_hat_norm", torch.sqrt(V_sq[k].sum(0)).view(b)),
                    ("mu_norm", mu_norm_k),
                ):
                    rec[key].append(val)
            x_kd = v / neg_gs[k]
            es.append(e_k)
            e_prev = e_k
        if rec is not None:
            rec["u"] = x_kd
            return rec

        # 3. the laws (eqs. nnupdate, memorywrite), written into their rows of out
        e = torch.stack(es).view(bc)
        Ce = e * self._const(self._C_w_T, bc)
        Cv_e = Ce if self._C_v_is_C_w else e * self._const(self._C_v_T, bc)
        w = Wd * Cv_e  # (n, N, *cols): x_e (W d)^T e C_v = x_e w^T
        if torch.compiler.is_compiling():
            res = self._laws_cat(
                x, x_kd, g_bar, q, ds, Ce, w, x_cols, e, W, M, z, one_slot, state_T, cols, bc
            )
            return res if out is None else out.copy_(res)
        W_out = self._W_view(out, (n, N) + cols)
        if W_out is not None:
            torch.mul(q - ds, Ce, out=W_out)
            self._W_view(out, (n,) + cols, bias=True).copy_(Ce.view((n,) + cols))
        else:
            W_dot = (q - ds) * Ce
        for k, st in enumerate(self._steps_T):
            (w0, w1), (v0, v1) = st.W, st.V
            if W_out is None:
                out[w0 : w1 - 1] = W_dot[k]
                out[w1 - 1] = Ce[k, 0]
            V_dot = out[v0:v1].view((st.m + 1, N) + cols)
            torch.mul(x_cols[k], w[k].unsqueeze(0), out=V_dot)
            if st.kappa_W is not None:
                out[w0:w1].sub_(state_T[w0:w1] * st.kappa_W)
                V_dot.sub_(state_T[v0:v1].view((st.m + 1, N) + cols) * st.kappa_V)
        if self.memory == "dynamic":
            target = self._write_target(q, W, e, bc)
            if one_slot:
                torch.sub(target, M, out=out[self._mu0 : self._mu0 + n * N].view((n, N) + cols))
            else:
                torch.mul(
                    target.unsqueeze(2) - M,
                    z.unsqueeze(1),
                    out=out[self._mu0 : self._mu0 + n * N * n_s].view((n, N, n_s) + cols),
                )
        out[:n] = self._x_dot_T(x, x_kd, g_bar)
        return out

    def _x_dot_T(self, x: Tensor, u: Tensor, g_bar: Tensor) -> Tensor:
        """The plant's rows of the result, ``(n, B)``, from the batch-first ``x`` and input ``u``."""
        return (
            self._xdot(x, u, self.scale, self.offset, g_bar=g_bar)
            .expand(self.b + (self.n,))
            .reshape(self.B, self.n)
            .t()
        )

    def _write_target(self, q: Tensor, W: Tensor, e: Tensor, bc: tuple) -> Tensor:
        """What the memory write pulls ``mu`` towards: ``c_w q + W_hat_{1:N} e`` (eq. memorywrite), ``(n, N, *cols)``."""
        return torch.addcmul(q * self._const(self._c_w_T, bc), W, e)

    def _laws_cat(
        self, x, x_kd, g_bar, q, ds, Ce, w, x_cols, e, W, M, z, one_slot, state_T, cols, bc
    ) -> Tensor:
        """The result of :meth:`batch_last` as one concatenation of its rows in state order
        (``[x | W_1 | V_1 | .. | W_n | V_n | mu]``, checked in ``__init__``), for ``torch.compile``:
        compiled, the eager path's writes into rows of ``out`` became one pointwise kernel that
        evaluated every piece per entry (573 us at B = 1024 on the benchmark machine; the
        concatenation's kernel: 226 us)."""
        N = self.N
        pieces = [self._x_dot_T(x, x_kd, g_bar)]
        W_dot = (q - ds) * Ce
        for k, st in enumerate(self._steps_T):
            (w0, w1), (v0, v1) = st.W, st.V
            Wk, V_dot = torch.cat([W_dot[k], Ce[k]]), x_cols[k] * w[k].unsqueeze(0)
            if st.kappa_W is not None:
                Wk = Wk - state_T[w0:w1] * st.kappa_W
                V_dot = V_dot - state_T[v0:v1].view((st.m + 1, N) + cols) * st.kappa_V
            pieces += [Wk, V_dot.reshape((v1 - v0,) + cols)]
        if self.memory == "dynamic":
            target = self._write_target(q, W, e, bc)
            mu_dot = target - M if one_slot else (target.unsqueeze(2) - M) * z.unsqueeze(1)
            pieces.append(mu_dot.reshape((-1,) + cols))
        return torch.cat(pieces)

    @staticmethod
    def _const(c, shape):
        """A stacked constant (float, or ``(n, 1, B)`` rows) against ``(n, ., *cols)``."""
        return c if isinstance(c, float) else c.view(shape)

    def _W_view(self, X: Tensor, shape: tuple, bias: bool = False):
        """The steps' ``W_hat_{1:N}`` rows (or, ``bias``, their ``w_b`` rows) of ``X`` ``(D, *cols)`` as one
        strided view ``shape``, or ``None`` where the steps' rows are not evenly spaced or when
        compiling (``storage_offset()`` breaks dynamo's graph: gathered rows instead)."""
        if self._W_gap is None or torch.compiler.is_compiling():
            return None
        s0 = X.stride(0)
        row_strides = (self._W_gap * s0,) if bias else (self._W_gap * s0, s0)
        start = self._W_start + (self.N if bias else 0)
        return X.as_strided(shape, row_strides + X.stride()[1:], X.storage_offset() + start * s0)

    def _W_rows(self, state_T: Tensor, cols: tuple) -> tuple[Tensor, Tensor]:
        """``W_hat_{1:N}`` ``(n, N, *cols)`` and ``w_b`` ``(n, *cols)`` of all steps (views where possible)."""
        n, N = self.n, self.N
        W = self._W_view(state_T, (n, N) + cols)
        if W is not None:
            return W, self._W_view(state_T, (n,) + cols, bias=True)
        W = state_T.index_select(0, self._W_index).view((n, N) + cols)
        return W, state_T.index_select(0, self._Wb_index).view((n,) + cols)


_SIGNALS = ("e", "x_d", "K", "h_hat", "q", "M_r", "z", "W_hat_norm", "V_hat_norm", "mu_norm")


def record_signals(
    loop,
    scale: Tensor,
    offset: Tensor,
    t: Tensor,
    Y: Tensor,
    cache: dict,
    per_step: bool = True,
    compile: bool = False,
) -> dict:
    """The controller's signals at output times ``t`` ``(T,)`` of states ``Y`` ``(T, *batch, D)``, in
    the batch-last layout: ``x_d, e, K, h_hat`` ``(T, *batch, n)``, ``u`` ``(T, *batch)``, the
    per-step lists ``q, M_r, z`` (entries ``None`` unless ``per_step``), and the weight and memory
    norms ``(T, *batch, n)`` (computed here, on rows of plants, rather than from batch-first states).

    ``cache`` keeps the fields built for each chunk shape (one solve's worth). ``compile``: the
    signals from one compiled graph (``torch.compile``) per chunk shape.
    """
    T, b = Y.shape[0], tuple(Y.shape[1:-1])
    key = (T,) + b
    if key not in cache:
        cache[key] = StackedField(loop, scale, offset, key)
    field = cache[key]
    S = Y.movedim(-1, 0)  # (D, T, *b): a view of the solver's batch-last rows (plants innermost)
    if S.stride(-1) != 1:
        S = S.contiguous()  # batch-first rows (small batches): plants innermost first
    tt = t.view((T,) + (1,) * len(b))
    rec = (compiled(_record_columns, dynamic=False) if compile else _record_columns)(field, tt, S)
    shaped = lambda v: v.movedim(0, -1).contiguous()  # (r, T, *b) -> (T, *b, r)  # noqa: E731
    out = {"u": rec["u"].expand(key).clone()}
    for name in ("e", "x_d", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm"):
        out[name] = torch.stack([v.expand(key) for v in rec[name]], dim=-1)
    for name in ("q", "M_r", "z"):
        out[name] = [None if v is None or not per_step else shaped(v) for v in rec[name]]
    return out


def _record_columns(field: StackedField, t: Tensor, S: Tensor) -> dict:
    """The recorded signals of ``field`` at times ``t`` of the columns ``S`` ``(D, T, *b)`` (lists per name)."""
    return field._columns(t, S, None, {name: [] for name in _SIGNALS})


class _StepT(NamedTuple):
    """One step in the batch-last layout: state row ranges and constants."""

    W: tuple
    V: tuple
    m: int
    z_end: int
    kappa_W: object
    kappa_V: object


_GRAIN = (
    32768  # entries from which an ATen elementwise kernel is split across threads (at::internal::GRAIN_SIZE)
)
_BLOCK_BYTES = 400 * 1024  # bytes of accumulator per thread for the blocked row sums (kept in L2)
_MAX_BLOCK = (
    8  # the cache rule's cap on rows per block (with several threads the grain rule may ask for more)
)


def _block_rows(row_entries: int, itemsize: int, R: int) -> int:
    """Rows per block for :func:`_row_sums` over rows of ``row_entries`` entries (``R`` rows).

    As many rows as keep the accumulator within ``_BLOCK_BYTES`` per thread (at most
    ``_MAX_BLOCK``), and with several threads at least enough that each kernel has ``_GRAIN``
    entries (else it runs on one thread). ``R`` (one plain product and sum) when compiling.
    """
    if torch.compiler.is_compiling():  # a compiled graph fuses the products into the sums itself
        return R
    threads = torch.get_num_threads()
    g = min(_MAX_BLOCK, max(1, _BLOCK_BYTES * threads // max(row_entries * itemsize, 1)))
    if threads > 1:
        g = max(g, -(-_GRAIN // max(row_entries, 1)))
    return min(g, R)


def _row_sums(*pairs: tuple[Tensor, Tensor], out: tuple[Tensor, ...] | None = None) -> list[Tensor]:
    """``[(a * b).sum(0) for (a, b) in pairs]`` (into ``out``'s tensors if given), the operands ``(R, .., *cols)`` (broadcasting the
    middle dims) sharing ``R``: accumulated a block of rows at a time, all pairs in one pass.

    Each product's ``(R, .., *cols)`` temporary does not stay in cache at big batches; a
    ``(g, .., *cols)`` accumulator does, and with ``g`` rows per kernel the products with ``V``
    have at least ``_GRAIN`` entries, so ATen splits them across threads (into at most
    ``numel / _GRAIN`` pieces: both cores of the benchmark machine; the last, shorter block may
    still run on one). ``b`` of the first pair sets ``R`` and the
    block size (:func:`_block_rows`); the rows of every operand must number ``R``. On the
    benchmark machine (2 cores),
    V^T x_e of the paper's 2nd step (37 x 6 rows) took 112 against 155 us at B = 1024 and
    310 against 520 us at B = 4096 with 2 threads, 151 against 211 and 555 against 954 us with
    one (the solve: 4--6% less per evaluation).
    """
    R = pairs[0][1].shape[0]
    big = max(b[0].numel() for _, b in pairs)
    g = _block_rows(big, pairs[0][1].element_size(), R)
    accs = [a[:g] * b[:g] for a, b in pairs]
    for r in range(g, R, g):
        e = min(g, R - r)
        for acc, (a, b) in zip(accs, pairs):
            acc[:e].addcmul_(a[r : r + e], b[r : r + e])
    if out is None:
        return [acc.sum(0) for acc in accs]
    return [torch.sum(acc, 0, out=o) for acc, o in zip(accs, out)]


def _input_sums(x_rows: list[Tensor], V_rows: tuple[Tensor, ...], out: tuple[Tensor, Tensor]) -> Tensor:
    """The recorder's ``V^T x_e`` and ``x_e^T x_e`` (into ``out``) and ``sum_r V[r]^2`` (returned) from
    the rows of ``x_e`` ``(*cols)`` and of ``V`` ``(N, *cols)``, one row at a time: ``x_e`` is not concatenated, and each row of
    ``V`` serves both of its sums while it is in cache. The recorder's rows (8192 plant-times)
    are long enough for :func:`_row_sums` to take them one or two at a time, and there this
    form is faster (0.44 against 0.67 us per plant and output time at B = 1024 and 2 threads
    on the benchmark machine, 0.65 against 0.84 with one, against sums of products over
    concatenated rows; blocks of rows over the concatenation measured 0.60 and 0.72).
    """
    x0, V0 = x_rows[0], V_rows[0]
    sq = V0 * V0
    acc, xx = torch.mul(x0, V0, out=out[0]), torch.mul(x0, x0, out=out[1])
    for ra, rb in zip(x_rows[1:], V_rows[1:]):
        acc.addcmul_(ra, rb)
        xx.addcmul_(ra, ra)
        sq.addcmul_(rb, rb)
    return sq


def _empty_like_layout(ref: Tensor) -> Tensor:
    """An uninitialised dense tensor of ``ref``'s shape whose dims lie in memory in the order of ``ref``'s strides."""
    order = sorted(range(ref.dim()), key=lambda i: -ref.stride(i))
    strides, step = [0] * ref.dim(), 1
    for i in reversed(order):
        strides[i] = step
        step *= ref.shape[i]
    return ref.new_empty_strided(tuple(ref.shape), tuple(strides))


def _is_zero(c) -> bool:
    return bool((torch.as_tensor(c) == 0).all())


def _z_slices(ctrl) -> list[tuple[int, int, int]]:
    """Each step's ``(W_hat start, V_hat start, V_hat stop)`` relative to ``Z`` (from ``ctrl.layout``)."""
    z0 = ctrl.layout.Z.start
    return [(st.W_hat.start - z0, st.V_hat.start - z0, st.V_hat.stop - z0) for st in ctrl.layout.steps]


def _mu_starts(ctrl) -> list[int]:
    """Each step's memory start relative to the memory block."""
    mu0 = ctrl.layout.mu.start
    return [(st.mu.start - mu0) if st.mu is not None else 0 for st in ctrl.layout.steps]

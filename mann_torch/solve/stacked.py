r"""``StackedField``: the closed loop's right-hand side with the n steps' networks evaluated together.

The reference right-hand side (:meth:`ClosedLoop.state_dot`) goes step by step in the order of
the paper's equations. This module computes the same derivative -- same state layout
(:class:`~mann_torch.layout.StateLayout`), same equations -- rearranged for speed. It is the one
fast formulation: the fast solver's eager and compiled paths and the recorder all run
:meth:`StackedField._evaluate`.

The arrangement:

* **columns** -- the state is read as columns ``S`` ``(D, *cols)``: ``(D, B)`` for a batch of B
  plants (a transposed view of a batch-first ``(*batch, D)`` state, or the fast solver's own
  batch-last rows), ``(D, T, B)`` for the recorder's output times, ``(D,)`` itself (``cols = ()``)
  for an unbatched state. Every tensor keeps the plants innermost, so each kernel runs over whole
  rows of plants.
* **networks of all steps at once** -- the network inputs ``x_tilde_k`` (eq. xk1d) hold only the
  state and the reference, never an earlier step's output, so every step's network is evaluated
  before the recursion: ``V_hat^T x_e`` per step, then eqs. queryvec, memoryread, nnoutput and
  the gain norms of eqs. x2d/xk1d on ``(n, N, *cols)`` tensors for all steps together.
* **the recursion** (eqs. x2d, xk1d, u) -- the only sequential part, a few kernels per step.
* **the laws** (eqs. nnupdate, memorywrite) -- for all steps at once, except ``V_hat``'s.

How the columns are read and the result written is a *strategy*, a small object chosen once per
column shape (the solver's when the field is built), around the one set of equations in
:meth:`StackedField._evaluate` -- it reads the inputs (``inputs``), sums ``h`` and the gain norms
(``neg_h``, ``gain``) and writes the result (``finish``):

* :class:`_Gathered` -- *few columns* (small batches; dispatch-bound): one ``index_select``
  gathers, step by step, ``[W_hat | w_b | V_hat^T | mu | x_e]`` (the input zero-padded to the
  longest, ``P = m_n + 1`` rows) from ``[S; y_d, .., y_d^(n); 1; 0]``, so that one split gives
  every step's pieces and ``V_hat^T x_e`` is one product for all steps; the laws of ``[W_hat |
  w_b | V_hat^T]`` are one product of their directions ``[sigma_hat - sigma' V_hat^T x_e | 1 |
  (W d) x_e^T]`` with ``C e``, whose squares also give the gain norms; one ``index_select`` puts
  the results back in state order. :class:`_OnePlant`, the same for one plant: an unbatched state
  ``(D,)`` is read as it is (the plant and the recursion see its ``(n,)`` rows, the gathered
  networks are ``(n, ., 1)``), its gather and result are ``(D,)`` vectors, its sums batched
  matrix products;
* :class:`_RowViews` -- *many columns* (memory-bound): each step's weights are row views of ``S``
  (no padding), the sums run in blocks of rows (:func:`row_sums`), and each law is written into
  its rows of the result; :class:`_Traceable` (``traceable=True``, for ``torch.compile``) gathers
  the weight rows and concatenates the results in state order instead;
* :class:`_Recorded` (and :class:`_TracedRecorded`) -- the recorder's: the row sums with
  ``||V_hat||_F^2``, and the controller's signals as the result.

The memory mode is another such object (:class:`_OneSlot`, :class:`_Slots`, :class:`_Static`,
:class:`_NoMemory`): with one slot (``n_s = 1``, the paper's) the read needs no softmax: the
softmax of a single logit is exactly 1, so ``z = 1`` and ``M_r = mu``. The hand-coded
:math:`\sigma'` is :func:`mann_torch.network.sigma_prime_diag`, the autograd-checked one. The
constants (``K``, ``k_z``, ``C_w``, ``C_v``, ``kappa``, ``c_w``, a time-invariant reference) are
read once, when the field is built; a ``kappa`` or ``k_z`` that is zero drops its terms. What one
column shape needs (its strategy, the shapes of its views, the reference rows and the constants
against its columns) is a :class:`_Plan`, made once for the solver's shape when the field is built
and per call for the recorder's. :meth:`StackedField.select` makes the field of some of the
batch's plants (the fast solver's per-plant steps leave the plants that wait out). Results agree
with the reference to rounding (tested for every memory mode, orders 1--4, batched and per-step
constants, every strategy). Measurements: ``docs/performance.md``.
"""

from __future__ import annotations

import copy
import itertools
import math
from typing import NamedTuple

import torch
from torch import Tensor

from .. import network as _net
from ..layer import MemoryAugmentedLayer

__all__ = ["StackedField", "stackable", "row_sums", "block_rows", "GATHER_BELOW"]

#: Column counts below which the columns are gathered (the crossover of the two strategies, module docstring)
GATHER_BELOW = 32


def stackable(loop) -> str | None:
    """``None`` if :class:`StackedField` can evaluate ``loop``, else the reason it cannot."""
    steps = list(loop.controller.steps)
    if not all(isinstance(st, MemoryAugmentedLayer) for st in steps):
        return "a step has a known h_k (known_h)"
    if len({(st.N, st.n_s, st.memory) for st in steps}) != 1:
        return "the steps differ in N, n_s or memory"
    return None


class _Inputs(NamedTuple):
    """The networks' inputs of all steps, as read from the columns (``(n, ...)`` first)."""

    W: Tensor  # W_hat_{1:N}, (n, N, *cols)
    Wb: Tensor  # w_b, the output bias, (n, *cols) (one plant, gathered: (n, 1, 1), for a batched product)
    M: Tensor | None  # mu, (n, N, n_s, *cols) or (n, N, *cols) for one slot
    s: Tensor  # V_hat^T x_e, (n, N, *cols)
    xx: Tensor | None  # x_e^T x_e, (n, 1, *cols) (gathered: None, the gain is summed from the law's terms)
    x_e: list | Tensor  # per step (m_k + 1, *cols); gathered: zero-padded (n, P, *cols)
    WV: Tensor | None  # gathered, for the kappa term: [W_hat | w_b | V_hat^T] per step, (n, R, *cols)
    V_sq: Tensor | None  # ||V_hat||_F^2, (n, *cols), for the recorder


class StackedField:
    r"""``d state / dt`` of a :class:`~mann_torch.ClosedLoop` on one interval, the steps stacked.

    Computes what :class:`~mann_torch.closed_loop.IntervalField` computes (module docstring).
    A plain callable, pure like the reference. The loop's constants and the parameters below are
    read when the field is built (a field is made per solve interval); later changes to them, or
    to the field's attributes, are not seen.

    Parameters
    ----------
    loop:
        The closed loop; every step a :class:`~mann_torch.MemoryAugmentedLayer` with the same
        ``N``, ``n_s`` and memory mode (:func:`stackable`).
    scale, offset:
        The interval's ``f`` map (``(*batch, n)`` or broadcastable).
    batch_shape:
        The batch shape ``(*batch,)`` of the states it will be called with.
    traceable:
        Many columns in the forms ``torch.compile`` traces into one graph: gathered weight rows,
        plain sums, results concatenated in state order (module docstring). Same values.
    block_rows:
        Rows per block of the sums over ``V_hat`` with many columns (:func:`row_sums`); ``None``:
        chosen from the row length and the thread count (:func:`block_rows`).
    gather_below:
        Column counts below which the columns are gathered (module docstring); ``0``: never,
        a huge number: always. The results are the same either way.

    Raises
    ------
    ValueError
        If the loop's structure cannot be stacked (the reason is named).
    """

    #: ``__call__(t, state, out=...)`` writes the derivative into ``out`` (the solver's stage rows)
    accepts_out = True

    def __init__(
        self,
        loop,
        scale: Tensor,
        offset: Tensor,
        batch_shape=(),
        *,
        traceable: bool = False,
        block_rows: int | None = None,
        gather_below: int = GATHER_BELOW,
    ):
        why = stackable(loop)
        if why is not None:
            raise ValueError(f"StackedField: cannot stack this controller: {why}")
        ctrl, plant, ref = loop.controller, loop.plant, loop.reference
        steps = list(ctrl.steps)
        self.n, self.N, self.n_s, self.memory = loop.n, steps[0].N, steps[0].n_s, steps[0].memory
        n, memory = self.n, self.memory
        self.b = tuple(batch_shape)
        self.B = B = math.prod(self.b)
        # the plants' own shape inside the formulation: (B,) stands for a batch of at most one dim
        self._plants = self.b if len(self.b) > 1 else (B,)
        self.layout = loop.layout
        self.D = self.layout.D
        self.traceable, self.block_rows, self.gather_below = bool(traceable), block_rows, int(gather_below)
        self.scale, self.offset = scale, offset
        self.one_slot = memory == "dynamic" and self.n_s == 1
        # the memory mode's read and write (eqs. memoryread, memorywrite), chosen once
        self._memory = (
            (_OneSlot if self.one_slot else _Slots)
            if memory == "dynamic"
            else _Static
            if memory == "static"
            else _NoMemory
        )
        self.noise = loop.noise  # the controller sees x + n(t); the plant the true x
        fns = plant.functions()
        self._g_bar, self._xdot, self._derivatives = fns.g_bar, fns.xdot, ref.derivatives
        # the gain's theta-integral: the plant's closed form, else the controller's choice (quadrature)
        self._theta = fns.theta_integral or (
            lambda x, k, e_k, x_kd: ctrl.theta_integral(plant, x, k, e_k, x_kd)
        )
        dtype, device = ctrl.K.dtype, ctrl.K.device
        self._index(device)

        # the reference: once per solve if it does not depend on t
        # the derivative does not depend on t (the solver may reuse t): a constant reference, no noise
        self.time_invariant = ref.time_invariant and loop.noise is None
        self._pad = torch.tensor([1.0, 0.0], dtype=dtype, device=device)
        self._reference_constant = ref.time_invariant  # then the plans hold its rows

        # constants: Python floats where every plant and step shares one number, else per plant (B,)
        # or per step and plant (n, 1, B) tensors (the plans shape them against their columns)
        def per_plant(c: Tensor):
            return float(c) if c.dim() == 0 else c.expand(self.b).reshape(B).clone()

        def per_step(values: list[Tensor]):
            if all(v.dim() == 0 for v in values) and len({float(v) for v in values}) == 1:
                return float(values[0])
            rows = torch.stack([v.expand(self.b).reshape(B) for v in torch.broadcast_tensors(*values)])
            return rows.view(n, 1, B).clone()

        self.K = per_plant(ctrl.K)
        self._neg_K_t = -(ctrl.K.detach() if isinstance(self.K, float) else self.K)  # -K, for addcmul
        self.k_z = None if memory != "dynamic" or bool((ctrl.k_z == 0).all()) else per_plant(ctrl.k_z)
        self.C_w = per_step([st.C_w for st in steps])
        self.C_v = per_step([st.C_v for st in steps])
        self.c_w = per_step([st.c_w for st in steps])
        decay = not all(bool((st.kappa == 0).all()) for st in steps)
        self.kappa_C_w = per_step([st.C_w * st.kappa for st in steps]) if decay else None
        self.kappa_C_v = per_step([st.C_v * st.kappa for st in steps]) if decay else None
        self._C_v_is_C_w = (
            isinstance(self.C_w, float) and isinstance(self.C_v, float) and self.C_v == self.C_w
        )  # then C_v e is C_w e
        # the batch can be cut to some of its plants (select) where only the controller's constants and
        # the f map differ between them: the plant, reference and noise are shared by the batch
        self._shared_modules = bool(self.b) and ref.batch_shape() == () and loop.noise is None
        self._fns, self._selectable = fns, None
        # the plants differ only in their initial state and weights: no constant, no f map differs
        self.uniform = _uniform(
            [self.K, self.k_z, self.C_w, self.C_v, self.c_w, self.kappa_C_w, self.kappa_C_v]
        ) and all(_same_rows(v, self.b, n) for v in (scale, offset))
        self._solver_plan = self._solver(B)

    def _solver(self, B: int) -> _Plan:
        """The solver's plan for ``B`` plants: columns ``(D,)`` for an unbatched state, else ``(D, B)``."""
        self._solver_shape = (self.D,) + ((B,) if self.b else ())
        return self._plan(self._solver_shape, record=False)

    @property
    def selectable(self) -> bool:
        """Whether :meth:`select` can cut the batch: the plant's functions, the reference and the noise
        are shared by the plants (probed once, on first use)."""
        if self._selectable is None:
            self._selectable = self._shared_modules and _follows_x(
                self._fns, self.n, self.B + 1, self._pad.dtype, self._pad.device
            )
        return self._selectable

    def select(self, index: Tensor, gather_below: int | None = None) -> StackedField:
        """The field of some plants of the batch alone: batch shape ``(W,)`` for flat batch indices
        ``index`` ``(W,)`` (the fast solver's per-plant steps evaluate only the plants still
        stepping). Only where :attr:`selectable` (the plant, reference and noise are shared by the
        batch); the same values as the whole batch's field in those columns. ``gather_below``: the
        new field's (default: this one's)."""
        if not self.selectable:
            raise ValueError("StackedField.select: the plant, reference or noise differ between plants")
        index = index.to(self._pad.device)
        W = int(index.numel())
        new = copy.copy(self)
        new.b, new.B, new._plants = (W,), W, (W,)
        if gather_below is not None:
            new.gather_below = int(gather_below)

        def take(c):  # a per-plant (B,) or per-step (n, 1, B) constant, or a float / None
            return c if c is None or isinstance(c, float) else c.index_select(-1, index)

        for name in ("K", "k_z", "C_w", "C_v", "c_w", "kappa_C_w", "kappa_C_v"):
            setattr(new, name, take(getattr(self, name)))
        new._neg_K_t = self._neg_K_t if self._neg_K_t.dim() == 0 else take(self._neg_K_t)
        for name in ("scale", "offset"):
            v = getattr(self, name)
            if v.dim() > 1:  # (*batch, n) or broadcastable: the rows of the plants taken
                v = v.expand(self.b + (self.n,)).reshape(self.B, self.n).index_select(0, index)
            setattr(new, name, v)
        new._solver_plan = new._solver(W)
        return new

    def chunks(self, width: int, balanced: bool = False) -> list[tuple[int, int, StackedField]] | None:
        """The batch cut into chunks of at most ``width`` plants: ``(a, b, field)`` per chunk, ``field``
        that of ``b - a`` plants (:meth:`select`), one per width, so that a compiled caller builds one
        graph per width; traceable, in the many-columns formulation (gathering the columns suits the
        eager evaluation of few plants, not a fused graph). ``balanced``: as few chunks, of sizes
        that differ by at most one plant (else ``width`` each and a remainder). ``None`` where the
        plants' constants or f maps differ (:attr:`uniform`: a chunk's field would hold its own) or
        the batch cannot be cut (:attr:`selectable`)."""
        if not (self.uniform and self.selectable):
            return None
        count = -(-self.B // width)
        bounds = (
            [self.B * i // count for i in range(count + 1)]
            if balanced
            else [min(a, self.B) for a in range(0, self.B + width, width)][: count + 1]
        )
        fields: dict[int, StackedField] = {}
        out = []
        for a, b in itertools.pairwise(bounds):
            w = b - a
            if w not in fields:
                index = torch.arange(w, device=self._pad.device)
                fields[w] = self.select(index, gather_below=0 if self.traceable else None)
            out.append((a, a + w, fields[w]))
        return out

    def _index(self, device) -> None:
        """Row maps of the state (from the layout): strided views or gathers of the weight rows, and
        the gather and scatter of the few-columns strategy."""
        n, N, n_s, lay = self.n, self.N, self.n_s, self.layout
        blocks = [lay.x] + [r for st in lay.steps for r in (st.W_hat, st.V_hat)] + [lay.mu]
        if any(a.stop != b.start for a, b in itertools.pairwise(blocks)) or lay.mu.stop != lay.D:
            raise AssertionError(
                f"StackedField: state blocks {blocks} are not x, W_k, V_k, .., mu back to back"
            )
        self._mu0 = lay.mu.start
        if self.memory == "dynamic" and [st.mu.start for st in lay.steps] != [
            self._mu0 + k * N * n_s for k in range(n)
        ]:
            raise AssertionError("StackedField: the memories are not consecutive blocks of N n_s entries")
        w_starts = [st.W_hat.start for st in lay.steps]
        gaps = {b - a for a, b in itertools.pairwise(w_starts)}
        # the steps' W_hat rows evenly spaced (always for n <= 2): one strided view of all, else gathered
        self._W_gap = (gaps.pop() if gaps else 0) if len(gaps) <= 1 else None
        self._W_start = w_starts[0]
        kw = dict(dtype=torch.long, device=device)
        self._W_index = torch.tensor([w + i for w in w_starts for i in range(N)], **kw)
        self._Wb_index = torch.tensor([w + N for w in w_starts], **kw)

        # few columns: gather from [S; y_d..y_d^(n); 1; 0] each step's [W (N) | w_b | V^T (N P) |
        # mu (N n_s) | x_e (P)], the inputs zero-padded to P = m_n + 1 rows; the laws come out as
        # [W | w_b | V^T] per step
        D = lay.D
        one, zero = D + n + 1, D + n + 2
        self.P = P = lay.steps[-1].m + 1
        n_mu = N * n_s if self.memory == "dynamic" else 0
        self._gather_sizes = [N, 1, N * P, n_mu, P]
        gather = []
        for k, st in enumerate(lay.steps, start=1):
            # x_tilde_k = [x_1..x_k, y_d..y_d^(k), Z_1..Z_{k-1}] (eq. xk1d), then the bias input
            rows = (
                list(range(k))
                + [D + j for j in range(k + 1)]
                + list(range(st.Z_before.start, st.Z_before.stop))
            )
            if len(rows) != st.m:
                raise AssertionError(
                    f"StackedField: step {k} input of size {len(rows)}, expected m_{k} = {st.m}"
                )
            gather += list(range(st.W_hat.start, st.W_hat.stop))  # W_hat_{1:N}, w_b
            gather += [st.V_hat_index(r, c) if r <= st.m else zero for c in range(N) for r in range(P)]
            gather += [st.mu_index(i, j) for i in range(N) for j in range(n_s)] if n_mu else []
            gather += rows + [one] + [zero] * (P - st.m - 1)
        self._gather = torch.tensor(gather, **kw)
        # the results [x_dot (n) | per step W_dot, w_b_dot, V_dot^T (n R) | mu_dot (n N n_s)] in state order
        self.R = R = N + 1 + N * P
        where = list(range(n)) + [0] * (D - n)
        for k, st in enumerate(lay.steps):
            for i in range(N + 1):
                where[st.W_hat.start + i] = n + k * R + i
            for r in range(st.m + 1):
                for c in range(N):
                    where[st.V_hat_index(r, c)] = n + k * R + N + 1 + c * P + r
            for i in range(N if n_mu else 0):
                for j in range(n_s):
                    where[st.mu_index(i, j)] = n + n * R + (k * N + i) * n_s + j
        self._scatter = torch.tensor(where, **kw)

    # -- the four ways in ---------------------------------------------------------------
    def __call__(self, t: Tensor, state: Tensor, out: Tensor | None = None) -> Tensor:
        """``d state / dt`` ``(*batch, D)`` of a batch-first state; ``out``: a tensor of that shape to
        write it into."""
        if out is not None:
            self._evaluate(t, self._read(state, False), self._read(out, False))
            return out
        return self._shaped(self._evaluate(t, self._read(state, False), None), state, False)

    def _columns(self, state: Tensor) -> Tensor:
        """The ``(D, B)`` columns of a batch-first state ``(*batch, D)`` with a batch dim, a view."""
        return (state if state.dim() == 2 else state.reshape(self.B, self.D)).t()

    def _read(self, state: Tensor, columns: bool) -> Tensor:
        """What :meth:`_evaluate` reads of ``state``: ``(D, B)`` columns as they are (``columns``),
        one unbatched plant ``(D,)`` as it is (module docstring), else the batch-first state's columns."""
        return state if columns or state.dim() == 1 else self._columns(state)

    def _shaped(self, res: Tensor, state: Tensor, columns: bool) -> Tensor:
        """:meth:`_evaluate`'s derivative in the layout of ``state``."""
        if columns:
            return res if res.dim() == 2 else res.view(state.shape)
        return res if state.dim() == 1 else res.t().reshape(state.shape)

    def batch_last(self, t: Tensor, state_T: Tensor, out: Tensor | None = None) -> Tensor:
        r"""The derivative of ``state_T`` ``(D, B)`` (column ``i``: batch element ``i``, row-major over
        the batch shape), as ``(D, B)``; ``out``: a ``(D, B)`` tensor (not aliasing ``state_T``) to
        write it into. The fast solver's layout for big batches."""
        res = self._evaluate(t, state_T, out)
        return out if out is not None else self._shaped(res, state_T, True)

    def with_u(self, t: Tensor, state: Tensor, columns: bool) -> tuple[Tensor, Tensor]:
        """``(d state / dt, u)`` from one evaluation: the derivative as :meth:`batch_last` gives it
        (``columns``) or as :meth:`__call__` does, and the control ``u`` (eq. u) ``(*batch,)`` that
        evaluation formed on the way (what :meth:`signals` records, without a second evaluation)."""
        res, u = self._evaluate(t, self._read(state, columns), None, with_u=True)
        return self._shaped(res, state, columns), u.reshape(self.b)

    def signals(self, t: Tensor, Y: Tensor, per_step: bool = True) -> dict:
        """The controller's signals at output times ``t`` ``(T,)`` of states ``Y`` ``(T, *batch, D)``.

        Returns ``x_d, e, K, h_hat, W_hat_norm, V_hat_norm, mu_norm`` ``(T, *batch, n)``, ``u``
        ``(T, *batch)`` and the per-step lists ``q, M_r`` ``(T, *batch, N)`` and ``z``
        ``(T, *batch, n_s)`` (``None`` where the memory mode has no such signal; every entry
        ``None`` unless ``per_step``).
        """
        T = Y.shape[0]
        S = Y.reshape(T, self.B, self.D).permute(2, 0, 1)  # (D, T, B): a view of the solver's rows
        if S.stride(-1) != 1:  # batch-first rows: plants innermost first
            S = S.contiguous()
        rec = self._evaluate(t.view(T, *[1] * len(self.b)), S, None, record=True)
        key = (T, *self.b)
        out = {}
        for name, v in rec.items():
            if isinstance(v, list):  # per step (r, T, B) -> (T, *batch, r)
                out[name] = [
                    None if p is None or not per_step else p.movedim(0, -1).reshape(key + (-1,)) for p in v
                ]
            elif name == "u":
                out[name] = v.reshape(key)
            else:  # (n, T, B) -> (T, *batch, n)
                out[name] = v.movedim(0, -1).reshape(key + (self.n,))
        return out

    # -- the formulation ----------------------------------------------------------------
    def _evaluate(self, t: Tensor, S: Tensor, out: Tensor | None, record: bool = False, with_u: bool = False):
        """The derivative of the columns ``S`` ``(D, *lead, B)`` (into ``out`` if given), with
        ``with_u`` paired with the control ``u`` ``(*lead, *batch)``, or with ``record`` the recorded
        signals (``t`` then broadcasts against ``(*lead, *batch)``).

        The equations, in the paper's order; how the columns are read and the result written is the
        plan's strategy (``p.how``), and the memory mode's read and write are ``self._memory``'s."""
        n = self.n
        p = self._solver_plan if not record and S.shape == self._solver_shape else self._plan(S.shape, record)
        how, cols, pb, c = p.how, p.cols, p.pb, p.c
        tail, y_d = self._reference(t, cols) if p.tail is None else (p.tail, p.y_d)
        # the plant's x, and the x the controller sees (x + n(t) with measurement noise), (n, *cols)
        x = x_seen = S[:n]
        if self.noise is not None:
            noise = self._noise_rows(t, cols[:-1])
            x_seen = x + (noise.view(n) if not cols else noise)
        x_pb = _plants_first(x_seen, cols, pb)
        g_bar = self._g_bar(x_pb)

        # 1. the networks of all steps (eqs. queryvec, memoryread, nnoutput), (n, N, *cols)
        inp = how.inputs(S, x_seen, tail)
        q = torch.sigmoid(inp.s)
        d = _net.sigma_prime_diag(q)
        z, M_r = self._memory.read(q, inp.M, c)
        hidden = q if M_r is None else q + M_r
        # -h (the recursion below runs on -h and -K (1 + norms): x_{k+1,d} = -v / g_bar is one division)
        neg_h = how.neg_h(inp, hidden)  # (n, *cols)
        Wd, ds = inp.W * d, d * inp.s
        # the gain norms ||x_e W^T sigma'||_F^2 + ||sigma' V^T x_e||^2 (eqs. x2d, xk1d), (n, *cols)
        gain, XW = how.gain(inp, Wd, ds)
        W_norm = mu_norm = None
        if self.k_z is not None or record:
            W, Wb = inp.W, inp.Wb
            W_norm = torch.sqrt(((W * W).sum(1) + (Wb * Wb).view(-1, *p.net_cols)).view(neg_h.shape))
            mu_norm = self._memory.norm(inp.M, neg_h.shape)

        # 2. the backstepping recursion (eqs. x2d, xk1d, u), on the plants' shape (*lead, *batch)
        neg_Kg = torch.addcmul(self._neg_K_t, gain, self._neg_K_t)  # -K (1 + norms), (n, *cols)
        if self.k_z is not None:  # - k_z ||W_hat||_F ||mu||_F
            neg_Kg = neg_Kg - (W_norm * mu_norm) * self.k_z
        # x, -h, -K (1 + norms) and g_bar of every step as (*lead, *batch) tensors, from one concatenation
        r = torch.cat([x_seen, neg_h, neg_Kg, _rows_first(g_bar, cols, pb)])
        r = (r if p.flat else r.view((4 * n,) + pb)).unbind(0)
        xs, neg_hs, neg_Kgs, gs = r[:n], r[n : 2 * n], r[2 * n : 3 * n], r[3 * n :]
        x_kd, es, x_ds, neg_Ks = y_d, [], [], []
        for k in range(n):
            e_k = xs[k] - x_kd
            theta = self._theta(x_pb, k + 1, e_k, x_kd)
            neg_K_k = torch.addcmul(neg_Kgs[k], theta, c.neg_K)
            v = torch.addcmul(neg_hs[k], neg_K_k, e_k)  # -(K_k e_k + g_bar_{k-1} e_{k-1} + h_k)
            if k:
                v = torch.addcmul(v, gs[k - 1], es[-1], value=-1.0)
            es.append(e_k)
            x_ds.append(x_kd)
            neg_Ks.append(neg_K_k)
            x_kd = v / gs[k]  # x_{k+1,d}, and u after the last step
        u = x_kd

        # 3. the laws of all steps (eqs. nnupdate, memorywrite) and the plant, in state order -- or,
        # recording, the signals
        v = _Step(inp, q, ds, Wd, XW, z, M_r, neg_h, W_norm, mu_norm, es, x_ds, neg_Ks, u, x, x_pb, g_bar)
        return (how.finish(v, S, out), u.expand(pb)) if with_u else how.finish(v, S, out)

    def _x_dot(self, v: _Step, p: _Plan) -> Tensor:
        """The plant's ``x_dot`` (eq. of the strict-feedback plant) as rows ``(n, *cols)``."""
        if self.noise is None:  # g = g_bar(x) computed once where the plant's g is its bound
            x_dot = self._xdot(v.x_pb, v.u, self.scale, self.offset, g_bar=v.g_bar)  # (*lead, *batch, n)
        else:  # the plant evolves with the true x
            x_dot = self._xdot(_plants_first(v.x, p.cols, p.pb), v.u, self.scale, self.offset)
        return _rows_first(x_dot, p.cols, p.pb)

    def _plan(self, shape: torch.Size | tuple, record: bool) -> _Plan:
        """How :meth:`_evaluate` reads columns of ``shape`` ``(D, *cols)`` (the solver's made once, at
        construction; the recorder's per call): the shapes, the constants, the reference rows and
        the strategy (chosen here, once per plan)."""
        n, cols = self.n, tuple(shape[1:])
        pb = cols[:-1] + self._plants if cols else ()
        gathered = not record and math.prod(cols) < self.gather_below
        net_cols = (1,) if gathered and not cols else cols  # an unbatched state's networks: one column
        one = gathered and net_cols == (1,)
        tail = y_d = None
        if self._reference_constant:  # its rows once, at any time
            tail, y_d = self._reference(self._pad.new_zeros(()), cols)
        p = _Plan(
            cols=cols,
            pb=pb,
            flat=pb == cols,
            net_cols=net_cols,
            c=self._constants(len(net_cols), gathered),
            tail=tail,
            y_d=y_d,
            rows=(n,) + cols,
            XW=(n, self.N * self.P) + net_cols,
            e=(n, 1) + net_cols,
            parts=(-1,) if net_cols == (1,) else (-1,) + cols,
            ones=self._pad[:1].expand((n, 1) + net_cols).clone() if gathered else None,
            how=None,
        )
        if record:
            how = _TracedRecorded if self.traceable else _Recorded
        elif gathered:
            how = _OnePlant if one else _Gathered
        else:
            how = _Traceable if self.traceable else _RowViews
        return p._replace(how=how(self, p))

    def _constants(self, ncols: int, gathered: bool) -> _Consts:
        """The constants shaped against ``(n, ., *cols)`` for ``ncols`` column dims. ``gathered``: for
        the few-columns strategy, with the ones shared by every plant and step as 0-dim tensors (a
        Python float operand is converted on every call, which that dispatch-bound strategy feels)
        and the per-entry constants of its ``[W_hat | w_b | V_hat^T]`` laws; else floats, and no
        per-entry constants."""
        kw = dict(dtype=self._pad.dtype, device=self._pad.device)

        def scalar(v):  # a constant already against the columns: a float may become a 0-dim tensor
            return torch.scalar_tensor(v, **kw) if gathered and isinstance(v, float) else v

        def at(v, k=None):  # a per-step constant against the columns (step k's for an index k)
            return scalar(v) if isinstance(v, float) else _at(v, ncols, k)

        kC_w, kC_v = self.kappa_C_w, self.kappa_C_v
        decay = kC_w is not None  # then kC_v is not None either
        return _Consts(
            neg_K=self._neg_K_t if self._neg_K_t.dim() == 0 else self._neg_K_t.view(self.b),
            C_w=at(self.C_w),
            C_v=at(self.C_v),
            c_w=at(self.c_w),
            kappa_C_w=at(kC_w) if decay else None,
            kappa_C_w_b=scalar(kC_w if isinstance(kC_w, float) else _at(kC_w, ncols).squeeze(1))
            if decay
            else None,
            C_WV=scalar(self._per_entry(self.C_w, self.C_v, ncols)) if gathered else None,
            kappa_C_WV=scalar(self._per_entry(kC_w, kC_v, ncols)) if gathered and decay else None,
            kappa_C_v_step=[at(kC_v, k) for k in range(self.n)] if decay else None,
        )

    def _per_entry(self, a, b, ncols: int):
        """Per-step constants ``a`` (for ``W_hat``, ``w_b``) and ``b`` (for ``V_hat``), each a float or
        ``(n, 1, B)``, as one constant against the gathered ``(n, R, *cols)``: a float if both are one."""
        if isinstance(a, float) and isinstance(b, float) and a == b:
            return a
        a, b = (
            torch.as_tensor(v, dtype=self._pad.dtype, device=self._pad.device).view(
                -1, 1, 1 if isinstance(v, float) else self.B
            )
            for v in (a, b)
        )
        a, b = torch.broadcast_tensors(a, b)
        return _at(torch.cat([a.expand(-1, self.N + 1, -1), b.expand(-1, self.R - self.N - 1, -1)], 1), ncols)

    # -- the reference and the noise as rows ------------------------------------------------
    def _noise_rows(self, t: Tensor, lead: tuple) -> Tensor:
        """The measurement noise ``n(t)`` as rows ``(n, *lead, B)``."""
        v = self.noise(t).expand(lead + self.b + (self.n,))
        return v.reshape(lead + (self.B, self.n)).movedim(-1, 0)

    def _reference(self, t: Tensor, cols: tuple) -> tuple[Tensor, Tensor]:
        """``[y_d, .., y_d^(n), 1, 0]`` as rows against the columns, ``(n + 3, *cols)``, and ``y_d`` in
        the plants' shape (``(n + 3,)`` and ``()`` for an unbatched state, ``cols = ()``)."""
        lead = cols[:-1]
        y = self._derivatives(t, self.n).expand(lead + self.b + (self.n + 1,))
        rows = y.reshape(lead + (self.B, self.n + 1)).movedim(-1, 0)
        pad = self._pad.view((2,) + (1,) * (len(lead) + 1)).expand((2,) + lead + (self.B,))
        tail, y_d = torch.cat([rows, pad]), y.reshape(lead + self._plants + (self.n + 1,))[..., 0]
        return (tail.view(-1), y_d.view(())) if not cols else (tail, y_d)


class _Consts(NamedTuple):
    """The constants of one field against ``(n, ., *cols)`` tensors of a given column rank.

    Each is a float or, for the gathered strategy, a 0-dim tensor where every plant and step
    shares one number, else a per-step (and per-plant) tensor shaped against the columns; ``None``
    where its term is dropped (no kappa) or the strategy does not use it.
    """

    neg_K: Tensor  # -K, 0-dim or (*batch,) for the recursion
    C_w: object  # against (n, N, *cols)
    C_v: object
    c_w: object
    kappa_C_w: object  # against (n, N, *cols)
    kappa_C_w_b: object  # against (n, *cols)
    C_WV: object  # gathered: C_w on the W_hat and w_b entries, C_v on V_hat's, against (n, R, *cols)
    kappa_C_WV: object  # gathered: kappa C_w and kappa C_v so
    kappa_C_v_step: list | None  # step k's against (m_k + 1, N, *cols)


class _Plan(NamedTuple):
    """How :meth:`StackedField._evaluate` reads columns of one shape ``(D, *cols)``.

    The shapes of its views are passed to them unpacked (``view(*shape)``: the binding parses
    separate ints faster than one tuple, which the dispatch-bound one-plant evaluation feels).
    """

    cols: tuple  # () for an unbatched state (D,)
    pb: tuple  # the plants' shape (*lead, *batch): the plant and the recursion
    flat: bool  # pb == cols: a batch of at most one dim, the (*cols) tensors in the plants' shape
    net_cols: tuple  # the networks' columns: (1,) for an unbatched state gathered
    c: _Consts
    tail: Tensor | None  # a time-invariant reference's [y_d, .., y_d^(n), 1, 0] against the columns
    y_d: Tensor | None  # and its y_d in the plants' shape
    rows: tuple  # (n, *cols)
    XW: tuple  # (n, N P, *net_cols)
    e: tuple  # (n, 1, *net_cols)
    parts: tuple  # the results before the scatter: (-1,) for one plant, else (-1, *cols)
    ones: Tensor | None  # gathered: the w_b law's direction, ones (n, 1, *net_cols)
    how: _Strategy | None  # how the columns are read and the result written


class _Step(NamedTuple):
    """One evaluation's quantities that the laws (or the recorded signals) are made of."""

    inp: _Inputs
    q: Tensor  # (n, N, *cols): sigma(V^T x_e), the query and write vector
    ds: Tensor  # sigma' V^T x_e
    Wd: Tensor  # W_hat_{1:N} sigma'
    XW: Tensor | None  # gathered: (W d) x_e^T, (n, N P, *net_cols)
    z: Tensor | None  # the memory's read weights (several slots)
    M_r: Tensor | None  # the memory read
    neg_h: Tensor  # -h_hat, (n, *cols)
    W_norm: Tensor | None  # ||W_hat||_F (k_z, or recording)
    mu_norm: Tensor | None  # ||mu||_F
    es: list  # e_k per step, each (*lead, *batch)
    x_ds: list  # x_{k,d}
    neg_Ks: list  # -K_k
    u: Tensor  # the plant input, (*lead, *batch)
    x: Tensor  # the plant's x, (n, *cols)
    x_pb: Tensor  # the x the controller sees, in the plants' shape
    g_bar: Tensor  # g_bar(x_pb)


# ------------------------------------------------------------- the memory modes
class _OneSlot:
    """``n_s = 1`` (the paper's): the softmax of one logit is exactly 1, so ``z = 1`` and ``M_r = mu``
    (eq. memoryread); ``mu' = c_w a + W_hat_{1:N} e - mu`` (eq. memorywrite)."""

    @staticmethod
    def read(q, M, c):
        return None, M

    @staticmethod
    def write(q, W, e, M, z, c, dest):
        return _into(dest, torch.sub, torch.addcmul(q * c.c_w, W, e), M)

    @staticmethod
    def norm(M, shape):
        return torch.sqrt((M * M).sum(1).view(shape))

    @staticmethod
    def weights(z, like, n):
        return [torch.ones_like(like[0]).unsqueeze(0)] * n


class _Slots(_OneSlot):
    """``n_s`` slots: ``z = softmax(mu^T q)``, ``M_r = mu z`` (eq. memoryread); ``mu_j' = z_j (c_w a +
    W_hat_{1:N} e - mu_j)`` (eq. memorywrite)."""

    @staticmethod
    def read(q, M, c):
        z = torch.softmax((q.unsqueeze(2) * M).sum(1), dim=1)  # (n, n_s, *cols)
        return z, (M * z.unsqueeze(1)).sum(2)

    @staticmethod
    def write(q, W, e, M, z, c, dest):
        target = torch.addcmul(q * c.c_w, W, e)
        return _into(dest, torch.mul, target.unsqueeze(2) - M, z.unsqueeze(1))

    @staticmethod
    def norm(M, shape):
        return torch.sqrt((M * M).sum((1, 2)).view(shape))

    @staticmethod
    def weights(z, like, n):
        return list(z.unbind(0))


class _Static:
    """The ablation ``M_r = c_w q`` (no memory state)."""

    @staticmethod
    def read(q, M, c):
        return None, q * c.c_w

    @staticmethod
    def write(q, W, e, M, z, c, dest):
        return None

    @staticmethod
    def norm(M, shape):
        return None

    @staticmethod
    def weights(z, like, n):
        return [None] * n


class _NoMemory(_Static):
    """The plain network: no memory read."""

    @staticmethod
    def read(q, M, c):
        return None, None


# ----------------------------------------------------------------- the strategies
class _Strategy:
    """How one plan's columns are read (``inputs``), ``h`` and the gain norms summed, and the result
    written (``finish``), around the one set of equations in :meth:`StackedField._evaluate`."""

    def __init__(self, f: StackedField, p: _Plan):
        self.f, self.p = f, p

    def neg_h(self, inp: _Inputs, hidden: Tensor) -> Tensor:
        """``-h_hat = -(W_hat_{1:N}^T hidden + w_b)`` (eq. nnoutput), ``(n, *cols)``."""
        return torch.linalg.vecdot(inp.W, hidden, dim=1).add_(inp.Wb).neg_()


class _Gathered(_Strategy):
    """Few columns (small batches; dispatch-bound): one ``index_select`` gathers, step by step,
    ``[W_hat | w_b | V_hat^T | mu | x_e]`` (the input zero-padded to ``P`` rows), so that one split
    gives every step's pieces and ``V_hat^T x_e`` is one product for all steps; the laws of
    ``[W_hat | w_b | V_hat^T]`` are one product of their directions with ``C e``, whose squares
    also give the gain norms; one ``index_select`` puts the results in state order."""

    def source(self, S: Tensor, x_seen: Tensor, tail: Tensor) -> Tensor:
        """``[S; y_d, .., y_d^(n); 1; 0]`` (the ``x`` rows the controller's) to gather from."""
        f = self.f
        return torch.cat([S, tail]) if f.noise is None else torch.cat([x_seen, S[f.n :], tail])

    def split(self, G: Tensor, cols: tuple):
        f = self.f
        W, Wb, V_T, M, x_e = G.split_with_sizes(f._gather_sizes, 1)
        if f.memory != "dynamic":
            M = None
        elif not f.one_slot:
            M = M.view((f.n, f.N, f.n_s) + cols)
        return W, Wb, V_T, M, x_e

    def inputs(self, S: Tensor, x_seen: Tensor, tail: Tensor) -> _Inputs:
        f, cols = self.f, self.p.net_cols
        G = self.source(S, x_seen, tail).index_select(0, f._gather).view(f.n, -1, *cols)
        W, Wb, V_T, M, x_e = self.split(G, cols)
        s = (V_T.view((f.n, f.N, f.P) + cols) * x_e.unsqueeze(1)).sum(2)
        WV = G[:, : f.R] if f.kappa_C_w is not None else None
        return _Inputs(W, Wb.squeeze(1), M, s, None, x_e, WV, None)

    def gain(self, inp: _Inputs, Wd: Tensor, ds: Tensor):
        """From ``(W d) x_e^T``, ``V_hat``'s law's direction (transposed) ``(n, N P, *cols)``."""
        XW = (Wd.unsqueeze(2) * inp.x_e.unsqueeze(1)).view(*self.p.XW)
        terms = torch.cat([XW, ds], 1)
        return (terms * terms).sum(1), XW

    def finish(self, v: _Step, S: Tensor, out: Tensor | None) -> Tensor:
        """``[W_dot | w_b_dot | V_dot] = e [C_w (sigma_hat - sigma' V^T x_e) | C_w | C_v x_e (W d)^T]
        - kappa [C_w W_hat | C_w w_b | C_v V_hat]`` (eq. nnupdate) per step in one tensor ``(n, R,
        *cols)`` (``V_hat``'s padding rows zero), then ``[x_dot | per step W_dot, w_b_dot, V_dot^T |
        mu_dot]`` scattered into state order."""
        f, p = self.f, self.p
        c = p.c
        e = torch.stack(v.es).view(*p.e)
        WV_dot = torch.cat([v.q - v.ds, p.ones, v.XW], 1) * (e * c.C_WV)
        if f.kappa_C_w is not None:
            WV_dot = WV_dot.sub_(v.inp.WV * c.kappa_C_WV)
        mu_dot = f._memory.write(v.q, v.inp.W, e, v.inp.M, v.z, c, None)
        parts = [self.x_dot(v), WV_dot.view(*p.parts)] + ([] if mu_dot is None else [mu_dot.view(*p.parts)])
        return torch.index_select(torch.cat(parts), 0, f._scatter, out=self.result(out))

    def x_dot(self, v: _Step) -> Tensor:
        return self.f._x_dot(v, self.p)

    def result(self, out: Tensor | None) -> Tensor | None:
        return out


class _OnePlant(_Gathered):
    """One plant (an unbatched state ``(D,)``, or a batch of one): the gather indexes a ``(D,)``
    vector and the networks' sums are batched matrix products (one kernel each); its networks'
    tensors are ``(n, ., 1)``, its result a ``(D,)`` vector."""

    def source(self, S: Tensor, x_seen: Tensor, tail: Tensor) -> Tensor:
        src = super().source(S, x_seen, tail)
        return src.view(-1) if src.dim() == 2 else src  # a vector indexes faster than a column

    def inputs(self, S: Tensor, x_seen: Tensor, tail: Tensor) -> _Inputs:
        f = self.f
        G = self.source(S, x_seen, tail).index_select(0, f._gather).view(f.n, -1, 1)
        W, Wb, V_T, M, x_e = self.split(G, (1,))
        s = torch.bmm(V_T.view(f.n, f.N, f.P), x_e)  # (n, N, 1)
        WV = G[:, : f.R] if f.kappa_C_w is not None else None
        return _Inputs(W, Wb, M, s, None, x_e, WV, None)

    def neg_h(self, inp: _Inputs, hidden: Tensor) -> Tensor:
        """As one batched product (``w_b`` ``(n, 1, 1)``)."""
        return torch.baddbmm(inp.Wb, inp.W.mT, hidden, beta=-1.0, alpha=-1.0).view(*self.p.rows)

    def gain(self, inp: _Inputs, Wd: Tensor, ds: Tensor):
        XW = torch.bmm(Wd, inp.x_e.mT).view(*self.p.XW)
        terms = torch.cat([XW, ds], 1)
        return torch.bmm(terms.mT, terms).view(*self.p.rows), XW

    def x_dot(self, v: _Step) -> Tensor:
        x_dot = super().x_dot(v)
        return x_dot.reshape(self.f.n) if self.p.cols else x_dot  # (n,)

    def result(self, out: Tensor | None) -> Tensor | None:
        return out.view(-1) if out is not None and self.p.cols else out  # (D, 1) out as the (D,) result


class _RowViews(_Strategy):
    """Many columns (memory-bound): each step's weights are row views of the columns (no padding),
    the sums over ``V_hat`` run in blocks of rows (:func:`row_sums`), and each law is written into
    its rows of the result."""

    records = False  # the recorder's sums (||V_hat||_F^2) too

    def weights(self, S: Tensor) -> tuple[Tensor, Tensor]:
        """``W_hat_{1:N}`` ``(n, N, *cols)`` and ``w_b`` ``(n, *cols)`` of all steps (views if possible)."""
        f, cols = self.f, self.p.cols
        W = self.W_view(S)
        if W is not None:
            return W, self.W_view(S, bias=True)
        W = S.index_select(0, f._W_index).view((f.n, f.N) + cols)
        return W, S.index_select(0, f._Wb_index).view((f.n,) + cols)

    def W_view(self, X: Tensor | None, bias: bool = False) -> Tensor | None:
        """The steps' ``W_hat_{1:N}`` rows (``bias``: their ``w_b`` rows) of ``X`` ``(D, *cols)`` as one
        strided view ``(n, N, *cols)`` (``(n, *cols)``); ``None`` for no ``X`` or rows not evenly spaced."""
        f = self.f
        if X is None or f._W_gap is None:
            return None
        s0 = X.stride(0)
        shape = ((f.n,) if bias else (f.n, f.N)) + self.p.cols
        strides = ((f._W_gap * s0,) if bias else (f._W_gap * s0, s0)) + X.stride()[1:]
        start = f._W_start + (f.N if bias else 0)
        return X.as_strided(shape, strides, X.storage_offset() + start * s0)

    def block(self, V: Tensor) -> int:
        """Rows per block of the sums over ``V`` ``(R, N, *cols)``."""
        R = V.shape[0]
        return min(R, self.f.block_rows or block_rows(R, V[0].numel(), V.element_size()))

    def inputs(self, S: Tensor, x_seen: Tensor, tail: Tensor) -> _Inputs:
        """Per step ``x_e`` and the sums ``V^T x_e``, ``x_e^T x_e`` (and for the recorder ``||V||^2``)
        in one pass over ``V``."""
        f, cols, record = self.f, self.p.cols, self.records
        n, N = f.n, f.N
        W, Wb = self.weights(S)
        ones = tail[n + 1 : n + 2]
        s, xx, V_sq, x_es = [], [], [], []
        for k, st in enumerate(f.layout.steps):
            V = S[st.V_hat].view((st.m + 1, N) + cols)
            # x_e = [x_1..x_k, y_d..y_d^(k), Z_1..Z_{k-1}, 1] (eq. xk1d), (m + 1, *cols)
            x_e = torch.cat([x_seen[: k + 1], tail[: k + 2], S[st.Z_before], ones])
            pairs = [(x_e.unsqueeze(1), V), (x_e, x_e)] + ([(V, V)] if record else [])
            sums = row_sums(*pairs, block=self.block(V))
            x_es.append(x_e)
            s.append(sums[0])
            xx.append(sums[1])
            if record:
                V_sq.append(sums[2].sum(0))
        M = None
        if f.memory == "dynamic":
            M = S[f._mu0 : f._mu0 + n * N * f.n_s].view(((n, N) if f.one_slot else (n, N, f.n_s)) + cols)
        V_sq = torch.stack(V_sq) if record else None
        return _Inputs(W, Wb, M, torch.stack(s), torch.stack(xx).unsqueeze(1), x_es, None, V_sq)

    def gain(self, inp: _Inputs, Wd: Tensor, ds: Tensor):
        """``= sum_i (x_e^T x_e (W d)_i^2 + (d s)_i^2)``."""
        return torch.addcmul(ds * ds, Wd * Wd, inp.xx).sum(1), None

    def laws(self, v: _Step, S: Tensor, dest: Tensor | None):
        """The laws (eq. nnupdate, memorywrite) law by law: into their rows of ``dest`` where given.
        Returns ``(W_dot, Wb_dot, V_dot, mu_dot, W_dest)``."""
        f, p = self.f, self.p
        c, cols, N = p.c, p.cols, f.N
        e = torch.stack(v.es).view(*p.e)
        Ce = e * c.C_w
        W_dest = self.W_view(dest)
        W_dot = _into(W_dest, torch.mul, v.q - v.ds, Ce)
        Wb_dot = Ce.squeeze(1)
        if W_dest is not None:  # the w_b rows, as a strided view
            Wb_dot = self.W_view(dest, bias=True).copy_(Wb_dot)
        if f.kappa_C_w is not None:
            W_dot = W_dot.sub_(v.inp.W * c.kappa_C_w)
            Wb_dot = Wb_dot - v.inp.Wb * c.kappa_C_w_b
            if W_dest is not None:
                self.W_view(dest, bias=True).copy_(Wb_dot)
        w = v.Wd * (Ce if f._C_v_is_C_w else e * c.C_v)  # C_v e (W d): x_e e W^T sigma' = x_e w^T
        V_dot = []
        for k, st in enumerate(f.layout.steps):
            V_rows = None if dest is None else dest[st.V_hat].view((st.m + 1, N) + cols)
            V_k = _into(V_rows, torch.mul, v.inp.x_e[k].unsqueeze(1), w[k].unsqueeze(0))
            if f.kappa_C_v is not None:
                V_k = V_k.sub_(S[st.V_hat].view((st.m + 1, N) + cols) * c.kappa_C_v_step[k])
            V_dot.append(V_k)
        mu_rows = None
        if dest is not None and f.memory == "dynamic":
            mu_rows = dest[f._mu0 : f._mu0 + f.n * N * f.n_s].view(v.inp.M.shape)
        mu_dot = f._memory.write(v.q, v.inp.W, e, v.inp.M, v.z, c, mu_rows)
        return W_dot, Wb_dot, V_dot, mu_dot, W_dest

    def finish(self, v: _Step, S: Tensor, out: Tensor | None) -> Tensor:
        dest = torch.empty_like(S) if out is None else out.view(S.shape)
        W_dot, Wb_dot, _, _, W_dest = self.laws(v, S, dest)  # V_hat's and mu's in their rows already
        if W_dest is None:  # the steps' W_hat rows not evenly spaced: step by step
            for k, st in enumerate(self.f.layout.steps):
                dest[st.W_hat.start : st.W_hat.stop - 1] = W_dot[k]
                dest[st.W_hat.stop - 1] = Wb_dot[k]
        dest[: self.f.n] = self.f._x_dot(v, self.p)
        return dest


class _Traceable(_RowViews):
    """Many columns in the forms ``torch.compile`` traces into one graph: gathered weight rows
    (``as_strided`` of an offset view splits a traced graph), plain sums, and the results
    concatenated in state order."""

    def W_view(self, X: Tensor | None, bias: bool = False) -> Tensor | None:
        return None

    def block(self, V: Tensor) -> int:
        return V.shape[0]

    def finish(self, v: _Step, S: Tensor, out: Tensor | None) -> Tensor:
        W_dot, Wb_dot, V_dot, mu_dot, _ = self.laws(v, S, None)
        f, cols = self.f, self.p.cols
        pieces = [f._x_dot(v, self.p)]  # one concatenation in state order [x | W_1 | V_1 | .. | mu]
        for k in range(f.n):
            pieces += [W_dot[k], Wb_dot[k : k + 1], V_dot[k].reshape((-1,) + cols)]
        if mu_dot is not None:
            pieces.append(mu_dot.reshape((-1,) + cols))
        res = torch.cat(pieces)
        return res if out is None else out.view(S.shape).copy_(res)


class _Signals:
    """The recorder's strategy: the sums of :class:`_RowViews` with ``||V_hat||_F^2``, and as result
    the controller's signals instead of the laws."""

    records = True

    def finish(self, v: _Step, S: Tensor, out: Tensor | None) -> dict:
        f, p = self.f, self.p
        n, cols, pb = f.n, p.cols, p.pb
        return {
            "e": torch.stack(v.es).view((n,) + cols),
            "x_d": torch.stack([x.expand(pb) for x in v.x_ds]).reshape((n,) + cols),
            "K": torch.stack(v.neg_Ks).view((n,) + cols).neg(),
            "h_hat": v.neg_h.neg(),
            "u": v.u.expand(pb),
            "q": list(v.q.unbind(0)),
            "M_r": [None] * n if v.M_r is None else list(v.M_r.unbind(0)),
            "z": f._memory.weights(v.z, v.neg_h, n),
            "W_hat_norm": v.W_norm,
            "V_hat_norm": torch.sqrt(v.inp.V_sq),
            "mu_norm": torch.zeros_like(v.neg_h) if v.mu_norm is None else v.mu_norm,
        }


class _Recorded(_Signals, _RowViews):
    """The recorder, on row views."""


class _TracedRecorded(_Signals, _Traceable):
    """The recorder of a traceable field (compiled)."""


def _at(c, ncols: int, k=None):
    """A per-step constant (float, or ``(n, 1, B)``) against ``(n, ., *lead, B)`` with ``ncols``
    column dims (``0``: an unbatched state's ``(n, .)``, ``B = 1``); ``c[k]`` of that for an index ``k``."""
    if isinstance(c, float):
        return c
    c = c.view(c.shape[:2] + (1,) * (ncols - 1) + c.shape[2:]) if ncols else c.view(c.shape[:2])
    return c if k is None else c[k]


def _plants_first(rows: Tensor, cols: tuple, pb: tuple) -> Tensor:
    """Rows ``(n, *cols)`` in the plants' shape ``(*pb, n)``: a view where the batch is flat
    (``pb == cols``), the rows themselves for an unbatched state (``cols = ()``)."""
    if not cols:
        return rows
    if pb == cols:
        return rows.t() if len(cols) == 1 else rows.movedim(0, -1)
    return rows.movedim(0, -1).reshape(pb + rows.shape[:1])


def _rows_first(v: Tensor, cols: tuple, pb: tuple) -> Tensor:
    """``(*pb, n)`` (or broadcastable to it, as a plant's function may return) as rows ``(n, *cols)``:
    :func:`_plants_first` undone."""
    if not cols:
        return v
    if v.shape[:-1] != pb:
        v = v.expand(pb + v.shape[-1:])
    if pb == cols:
        return v.t() if len(cols) == 1 else v.movedim(-1, 0)
    return v.reshape(cols + v.shape[-1:]).movedim(-1, 0)


def _into(dest: Tensor | None, op, a, b) -> Tensor:
    """``op(a, b)``, written into ``dest`` if given (a view of the result's rows)."""
    return op(a, b) if dest is None else op(a, b, out=dest)


def _follows_x(fns, n: int, P: int, dtype, device) -> bool:
    """Whether the plant's functions return one row per row of ``x`` (``P`` plants, not the batch's
    own number): then they hold no per-plant parameters, and a field of some plants can call them."""
    x = torch.zeros((P, n), dtype=dtype, device=device)
    try:
        g = fns.g_bar(x)
        f = fns.xdot(x, x[:, 0], None, None)
    except Exception:  # a shape mismatch with the batch's own parameters, or a plant that refuses zeros
        return False
    return tuple(g.shape) == (P, n) and tuple(f.shape) == (P, n)


def _uniform(constants) -> bool:
    """Whether every constant (a float, ``None`` or a per-plant tensor, plants last) has one value."""
    for c in constants:
        if isinstance(c, Tensor) and c.numel() and not bool((c == c[..., :1]).all()):
            return False
    return True


def _same_rows(v: Tensor, b: tuple, n: int) -> bool:
    """Whether an f map ``(*batch, n)`` (or broadcastable) is the same row for every plant."""
    if v.dim() <= 1 or not b:
        return True
    rows = v.expand(b + (n,)).reshape(-1, n)
    return bool((rows == rows[:1]).all())


# -------------------------------------------------------------------- blocked row sums
_GRAIN = (
    32768  # entries from which an ATen elementwise kernel is split across threads (at::internal::GRAIN_SIZE)
)
_BLOCK_BYTES = 400 * 1024  # bytes of accumulator per thread for the blocked row sums (kept in L2)
_MAX_BLOCK = (
    8  # the cache rule's cap on rows per block (with several threads the grain rule may ask for more)
)


def block_rows(R: int, row_entries: int, itemsize: int) -> int:
    """Rows per block for :func:`row_sums` over ``R`` rows of ``row_entries`` entries.

    All ``R`` where the whole product fits in ``_BLOCK_BYTES``. Else as many rows as keep the
    accumulator within ``_BLOCK_BYTES`` per thread (at most ``_MAX_BLOCK``), and with several
    threads at least enough that each kernel has ``_GRAIN`` entries (else ATen runs it on one thread).
    """
    row_bytes = max(row_entries * itemsize, 1)
    if R * row_bytes <= _BLOCK_BYTES:
        return R
    threads = torch.get_num_threads()
    g = min(_MAX_BLOCK, max(1, _BLOCK_BYTES * threads // row_bytes))
    if threads > 1:
        g = max(g, -(-_GRAIN // max(row_entries, 1)))
    return min(g, R)


def row_sums(*pairs: tuple[Tensor, Tensor], block: int) -> list[Tensor]:
    """``[(a * b).sum(0) for (a, b) in pairs]``, accumulated ``block`` rows at a time, all pairs in one pass.

    The operands are ``(R, .., *cols)`` (broadcasting the middle dims), ``R`` shared. At big batches
    a product's ``(R, .., *cols)`` temporary does not stay in cache and a ``(block, .., *cols)``
    accumulator does; with ``block`` rows per kernel the products are long enough to be split
    across threads. ``block >= R``: one plain product and sum per pair.
    """
    R = pairs[0][1].shape[0]
    if block >= R:
        return [(a * b).sum(0) for a, b in pairs]
    accs = [a[:block] * b[:block] for a, b in pairs]
    for r in range(block, R, block):
        e = min(block, R - r)
        for acc, (a, b) in zip(accs, pairs):
            acc[:e].addcmul_(a[r : r + e], b[r : r + e])
    return [acc.sum(0) for acc in accs]

"""StackedField (mann_torch.solve.stacked): the one fast formulation, against the reference IntervalField.

Every comparison runs both column strategies (gathered, few columns; row views, many columns),
the traceable forms that torch.compile traces (run eagerly here), ``out=`` and the batch-last
entry point.
"""

import pytest
import torch
from helpers import third_order_plant
from torch.utils._python_dispatch import TorchDispatchMode

import mann_torch as mt
from mann_torch import ConfigError
from mann_torch import network as net
from mann_torch.closed_loop import IntervalField
from mann_torch.solve.dopri5 import dopri5, output_buffer, uses_batch_last
from mann_torch.solve.stacked import StackedField, block_rows, row_sums, stackable

ROUNDING = 1e-12  # relative: the same equations summed in another order
ALWAYS, NEVER = 10**9, 0  # gather_below: every column count gathered, none
STRATEGIES = [
    dict(gather_below=ALWAYS),
    dict(gather_below=NEVER),
    dict(gather_below=NEVER, traceable=True),
    dict(gather_below=NEVER, block_rows=3),
]


def _loop(n=2, batch=(), plant=None, reference=None, changes=None, **ctrl):
    ctrl = {"N": 6, "n_s": 1, "seed": 1, "batch_shape": batch, **ctrl}
    return mt.ClosedLoop(
        plant or mt.paper_plant(n),
        mt.BacksteppingMANN(n, **ctrl),
        reference or mt.Constant(0.1),
        changes or mt.ChangeSchedule([mt.Change(0.0, "scale", 3.0), mt.Change(0.0, "shift", 0.02)]),
    )


def _random_state(loop, seed=0, x_scale=0.2):
    """A random state of the loop's batch shape (weights perturbed, memories non-zero)."""
    gen = torch.Generator().manual_seed(seed)
    y = loop.initial_state(torch.zeros(loop.n))
    y = y + 0.3 * torch.randn(y.shape, generator=gen, dtype=y.dtype)
    y[..., : loop.n] = x_scale * torch.randn(y[..., : loop.n].shape, generator=gen, dtype=y.dtype)
    return y


def _rel(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1.0))


def _compare(loop, t=0.7, seed=0, x_scale=0.2):
    """Every strategy and entry point at a random state of the loop's batch shape; returns the reference."""
    y = _random_state(loop, seed, x_scale)
    iv = loop.changes.intervals(0.0, 1.0, loop.n)[0]
    tt = torch.tensor(t, dtype=y.dtype)
    ref = IntervalField(loop, iv.scale, iv.offset)(tt, y)
    u_ref = loop.evaluate(tt, y, iv.scale, iv.offset, with_derivatives=False).control.u
    for kw in STRATEGIES:
        field = StackedField(loop, iv.scale, iv.offset, y.shape[:-1], **kw)
        got = field(tt, y)
        assert got.shape == ref.shape == y.shape
        assert _rel(got, ref) < ROUNDING, kw
        # with_u: the same derivative from the same evaluation, and the control it formed (eq. u)
        d, u = field.with_u(tt, y, columns=False)
        assert torch.equal(d, got) and u.shape == y.shape[:-1] and _rel(u, u_ref) < ROUNDING, kw
        into = torch.full_like(y, float("nan"))
        assert field(tt, y, out=into) is into and _rel(into, ref) < ROUNDING, kw
        y_T = y.reshape(-1, loop.state_size).t().contiguous()  # the batch-last layout: (D, B) columns
        got_T = field.batch_last(tt, y_T)
        assert _rel(got_T.t().reshape(y.shape), ref) < ROUNDING, kw
        d_T, u_T = field.with_u(tt, y_T, columns=True)
        assert torch.equal(d_T, got_T) and _rel(u_T, u_ref) < ROUNDING, kw
        into_T = torch.full_like(y_T, float("nan"))
        assert field.batch_last(tt, y_T, out=into_T) is into_T and torch.equal(into_T, got_T), kw
    return ref


@pytest.mark.parametrize("memory", ["dynamic", "static", "off"])
@pytest.mark.parametrize("batch", [(), (1,), (3,), (2, 3)])
def test_stacked_matches_the_reference_paper_plant(memory, batch):
    _compare(_loop(batch=batch, memory=memory))


@pytest.mark.parametrize("batch", [(), (1,), (3,)])
def test_stacked_with_measurement_noise(batch):
    """The controller sees x + n(t), the plant the true x: few and many columns, one draw per plant."""
    loop = _loop(batch=batch, reference=mt.Sinusoid(0.1, 1.3))
    loop = mt.ClosedLoop(
        loop.plant,
        loop.controller,
        loop.reference,
        loop.changes,
        noise=mt.BandLimitedNoise([0.02, 0.03], 20.0, seed=3, batch_shape=batch),
    )
    for t in (0.0, 0.7):
        _compare(loop, t=t)


def test_stacked_takes_a_g_bar_that_only_broadcasts():
    """A plant whose g_bar does not depend on x (a constant per component, not checked) returns it
    unbatched; the field broadcasts it against the plants as the reference does."""

    def two(x):
        return torch.tensor(2.0, dtype=x.dtype)

    plant = mt.StrictFeedbackPlant(
        [lambda x: 0.1 * x[..., 0] ** 2, lambda x: -0.1 * x[..., 1]], [two, two], [two, two], check=False
    )
    for batch in [(), (1,), (3,)]:
        _compare(_loop(batch=batch, plant=plant))


@pytest.mark.parametrize("n, N, n_s", [(1, 4, 1), (3, 5, 3), (4, 3, 2)])
def test_stacked_matches_the_reference_orders_and_sizes(n, N, n_s):
    _compare(_loop(n=n, N=N, n_s=n_s, batch=(2,)), x_scale=0.05)


def test_stacked_matches_the_reference_general_plant_sinusoid_and_constants():
    """Quadrature theta-integral, a time-varying reference, kappa and k_z terms, batched constants."""
    loop = _loop(
        n=3,
        batch=(4,),
        plant=third_order_plant(),
        reference=mt.Sinusoid(0.1, 1.3),
        kappa=torch.tensor([0.0, 0.1, 0.5, 1.0]),
        k_z=torch.tensor([0.5, 0.0, 2.0, 1.0]),
        C_w=torch.tensor([1.0, 5.0, 10.0, 20.0]),
        c_w=0.3,
        K=torch.tensor([5.0, 10.0, 20.0, 40.0]),
    )
    for t in (0.0, 0.7, 2.9):
        _compare(loop, t=t, x_scale=0.05)


def test_stacked_matches_per_step_constants():
    """Constants that differ between steps (set on one layer) are honoured."""
    base = _compare(_loop(batch=(2,), kappa=0.2, k_z=1.0))
    loop = _loop(batch=(2,), kappa=0.2, k_z=1.0)
    loop.controller.steps[1].C_w = torch.tensor(3.0)
    loop.controller.steps[0].c_w = torch.tensor([0.1, 0.9])
    ref = _compare(loop)
    assert (ref - base).abs().max() > 1e-3  # the per-step values change the derivative


def test_stacked_C_v_apart_from_C_w_and_per_plant_gains():
    """C_v e is shared with C_w e only when both are the same number: scalar C_v != C_w, a
    per-plant C_v with a scalar C_w, and a per-plant K."""
    same = _compare(_loop(batch=(2,), C_w=10.0, C_v=10.0))
    apart = _compare(_loop(batch=(2,), C_w=10.0, C_v=7.0))
    assert (apart - same).abs().max() > 1e-6  # the V law's rows follow C_v
    _compare(_loop(batch=(2,), C_w=10.0, C_v=torch.tensor([7.0, 12.0])))
    _compare(_loop(batch=(3,), K=torch.tensor([5.0, 20.0, 40.0])))
    one = _loop(C_w=10.0, C_v=7.0, kappa=0.3)  # one plant: C_v and kappa C_v apart on V's entries
    one.controller.steps[1].C_w = torch.tensor(3.0)
    _compare(one)


@pytest.mark.parametrize("strategy", [dict(gather_below=ALWAYS), dict(gather_below=NEVER)])
def test_select_is_the_batch_field_at_those_plants(strategy):
    """StackedField.select: the field of some plants alone gives the batch field's columns of those
    plants -- per-plant gains, per-step C_w, kappa, k_z and a per-plant f map taken along."""
    B = 7
    loop = _loop(batch=(B,), K=torch.linspace(5.0, 40.0, B), kappa=0.2, k_z=3.0)
    loop.controller.steps[1].C_w = torch.linspace(2.0, 9.0, B)
    scale = torch.linspace(1.0, 3.0, B).unsqueeze(-1).expand(B, 2)
    field = StackedField(loop, scale, torch.zeros(2), (B,), **strategy)
    assert field.selectable and not field.uniform
    y_T = _random_state(loop).t().contiguous()
    tt = torch.tensor(0.4)
    full = field.batch_last(tt, y_T)
    for idx in ([0], [1, 4, 6], [6, 0, 3]):
        index = torch.tensor(idx)
        sub = field.select(index)
        got = sub.batch_last(tt, y_T[:, index].contiguous())
        assert got.shape == (loop.state_size, len(idx))
        assert _rel(got, full[:, index]) < ROUNDING, idx


def test_selectable_only_where_the_batch_shares_its_plant_reference_and_noise():
    """A field can be cut to some plants only where the plant, reference and noise hold no per-plant
    parameters; uniform: the plants differ in no constant and no f map."""
    iv = lambda lp: lp.changes.intervals(0.0, 1.0, 2)[0]  # noqa: E731
    seeds = _loop(batch=(4,))
    f = StackedField(seeds, iv(seeds).scale, iv(seeds).offset, (4,))
    assert f.selectable and f.uniform
    assert not StackedField(seeds, torch.rand(4, 2), torch.zeros(2), (4,)).uniform  # a per-plant f map
    plants = _loop(batch=(4,), plant=mt.paper_plant(2, a=torch.linspace(0.1, 0.4, 4)))
    assert not StackedField(plants, torch.ones(2), torch.zeros(2), (4,)).selectable
    refs = _loop(batch=(4,), reference=mt.Constant(torch.linspace(0.1, 0.2, 4)))
    assert not StackedField(refs, torch.ones(2), torch.zeros(2), (4,)).selectable
    noisy = _loop(batch=(4,))
    noisy.noise = mt.BandLimitedNoise(1e-3, 5.0, n=2, batch_shape=(4,))
    assert not StackedField(noisy, torch.ones(2), torch.zeros(2), (4,)).selectable
    with pytest.raises(ValueError, match="select"):
        StackedField(plants, torch.ones(2), torch.zeros(2), (4,)).select(torch.tensor([0, 1]))


def test_stacked_zero_terms_are_dropped_not_wrong():
    """kappa = 0 and k_z = 0 drop their terms; a non-zero value keeps them and changes the result."""
    zero, nonzero = _loop(), _loop(kappa=0.5, k_z=2.0)
    ref0, ref1 = _compare(zero), _compare(nonzero)
    assert (ref1 - ref0).abs().max() > 1e-3
    ones, no_change = torch.ones(2), torch.zeros(2)
    f0, f1 = StackedField(zero, ones, no_change), StackedField(nonzero, ones, no_change)
    assert f0.kappa_C_w is None and f0.kappa_C_v is None and f0.k_z is None
    assert f1.kappa_C_w is not None and f1.kappa_C_v is not None and f1.k_z is not None


@pytest.mark.parametrize("kw", STRATEGIES[:3], ids=["gathered", "rows", "traceable"])
def test_stacked_uses_the_checked_sigma_prime(kw, monkeypatch):
    """A wrong sigma' in network.py changes the stacked field (every strategy), as it does the reference."""
    loop = _loop(batch=(3,))
    iv = loop.changes.intervals(0.0, 1.0, 2)[0]
    y = loop.initial_state(torch.zeros(2)) + 0.01
    t = torch.tensor(0.0)
    field = StackedField(loop, iv.scale, iv.offset, (3,), **kw)
    ref = field(t, y)
    monkeypatch.setattr(net, "sigma_prime_diag", lambda q: q + q**2)
    assert (field(t, y) - ref).abs().max() > 1e-6


def test_known_h_is_not_stackable():
    ctrl = mt.BacksteppingMANN(2, known_h={2: lambda t, x: x[..., 0] * 0})
    loop = mt.ClosedLoop(mt.paper_plant(), ctrl, mt.Constant(0.1))
    assert "known_h" in stackable(loop)
    with pytest.raises(ValueError, match="known_h"):
        StackedField(loop, torch.ones(2), torch.zeros(2))
    with pytest.raises(ConfigError) as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 0.1), rhs="stacked")
    assert info.value.key == "rhs"
    traj = mt.simulate(loop, torch.zeros(2), (0.0, 0.1), solver="fast")  # auto: the reference
    assert traj.solver["rhs"] == "reference"


def test_simulate_rhs_choice_and_torchdiffeq_with_the_stacked_field():
    loop = _loop(batch=(2,))
    ref = mt.simulate(loop, torch.zeros(2), (0.0, 1.0))
    st = mt.simulate(loop, torch.zeros(2), (0.0, 1.0), rhs="stacked")
    assert ref.solver["rhs"] == "reference" and st.solver["rhs"] == "stacked"
    assert (st.x - ref.x).abs().max() < 1e-9
    with pytest.raises(ConfigError) as info:
        mt.simulate(loop, torch.zeros(2), (0.0, 1.0), rhs="fused")
    assert info.value.key == "rhs"


# -- the recorder's signals ------------------------------------------------------------------
def _signals_reference(loop, t, Y, per_step=True):
    """The controller's signals at times ``t`` of states ``Y`` ``(T, *batch, D)`` from ClosedLoop.evaluate."""
    iv = loop.changes.intervals(0.0, 1.0, loop.n)[0]
    c = loop.evaluate(
        t.view((-1,) + (1,) * (Y.dim() - 2)), Y, iv.scale, iv.offset, with_derivatives=False
    ).control
    out = {"x_d": c.x_d, "e": c.e, "u": c.u, "K": c.K, "h_hat": c.h_hat}
    for name in ("q", "M_r", "z"):
        out[name] = [None if ev is None or not per_step else getattr(ev, name) for ev in c.steps]
    lay = loop.layout
    norms = [
        (
            lay.W_hat(Y, k).norm(dim=-1),
            lay.V_hat(Y, k).flatten(-2).norm(dim=-1),
            torch.zeros_like(c.u) if lay.mu_of(Y, k) is None else lay.mu_of(Y, k).flatten(-2).norm(dim=-1),
        )
        for k in range(1, loop.n + 1)
    ]
    for i, name in enumerate(("W_hat_norm", "V_hat_norm", "mu_norm")):
        out[name] = torch.stack([v[i] for v in norms], -1)
    return out


def _assert_same_signals(got, ref):
    assert set(got) == set(ref)
    for name, want in ref.items():
        have = got[name]
        if isinstance(want, list):
            assert len(have) == len(want), name
            for a, w in zip(have, want):
                assert (a is None) == (w is None), name
                if w is not None:
                    assert a.shape == w.shape and _rel(a, w) < ROUNDING, name
        else:
            assert have.shape == want.shape, name
            assert _rel(have, want) < ROUNDING, name


def _compare_signals(loop, Y, traceable=False):
    t = torch.tensor([0.0, 0.3, 0.6, 0.9], dtype=Y.dtype)
    iv = loop.changes.intervals(0.0, 1.0, loop.n)[0]
    field = StackedField(loop, iv.scale, iv.offset, Y.shape[1:-1], traceable=traceable)
    for per_step in (True, False):
        _assert_same_signals(field.signals(t, Y, per_step), _signals_reference(loop, t, Y, per_step))


@pytest.mark.parametrize("memory", ["dynamic", "static", "off"])
@pytest.mark.parametrize("traceable", [False, True])
def test_signals_match_the_reference_recorder(memory, traceable):
    """The recorder's signals at output times: the stacked field against ClosedLoop.evaluate, with
    per-plant constants and a time-varying reference."""
    loop = _loop(
        batch=(5,),
        memory=memory,
        c_w=torch.linspace(0.2, 1.0, 5),
        reference=mt.Sinusoid(0.1, 2.0),
        K=torch.linspace(5.0, 20.0, 5),
    )
    y = loop.initial_state(torch.zeros(2))
    Y = y + 0.2 * torch.randn((4, *y.shape), generator=torch.Generator().manual_seed(3), dtype=y.dtype)
    _compare_signals(loop, Y, traceable)


@pytest.mark.parametrize("n, n_s", [(2, 1), (3, 2)])
def test_signals_on_the_solvers_chunk_rows(n, n_s):
    """The recorder on a batch-last chunk buffer (a permuted, non-contiguous (D, T, B) view): 40
    plants, n = 3 (gathered weight rows) and n_s = 2, with kappa and k_z; a 2-D batch shape; one plant."""
    loop = _loop(n=n, N=4, n_s=n_s, batch=(40,), kappa=0.3, k_z=0.5)
    y = loop.initial_state(torch.zeros(n))
    rows = y + 0.05 * torch.randn((4, *y.shape), generator=torch.Generator().manual_seed(5), dtype=y.dtype)
    Y = output_buffer(4, y, True)  # the solver's layout: memory (T, D, B)
    Y.copy_(rows)
    assert not Y.is_contiguous() and Y.movedim(-1, 1).is_contiguous()
    _compare_signals(loop, Y)
    for batch in ((2, 3), ()):  # a 2-D batch shape, and one plant, with a time-varying reference
        other = _loop(n=n, N=4, n_s=n_s, batch=batch, reference=mt.Sinusoid(0.1, 1.5))
        y = other.initial_state(torch.zeros(n))
        _compare_signals(
            other, y + 0.05 * torch.randn((4, *y.shape), generator=torch.Generator().manual_seed(6))
        )


# -- the layout of big batches -----------------------------------------------------------------
def test_simulate_big_batch_in_the_batch_last_layout_matches_torchdiffeq():
    """40 plants (above the batch-last threshold), constants per plant, through a change."""
    B = 40
    loop = _loop(
        batch=(B,),
        c_w=torch.linspace(0.0, 1.5, B),
        changes=mt.ChangeSchedule([mt.Change(1.0, "scale", 20.0), mt.Change(1.0, "shift", 0.05)]),
    )
    kw = dict(record="default", dt_out=0.05)
    ref = mt.simulate(loop, torch.zeros(2), (0.0, 2.5), **kw)
    fast = mt.simulate(loop, torch.zeros(2), (0.0, 2.5), solver="fast", **kw)
    assert (
        fast.solver["rhs"] == "stacked" and fast.solver["layout"] == "batch-last" and fast.batch_shape == (B,)
    )
    for name in ("x", "e", "u", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm", "final_state"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert (a - b).abs().max() < 1e-7 * max(1.0, float(b.abs().max())), name
    for k in range(2):
        assert (fast.q[k] - ref.q[k]).abs().max() < 1e-7
        assert (fast.M_r[k] - ref.M_r[k]).abs().max() < 1e-7


def test_dopri5_batch_last_output_buffer():
    """dopri5 on a batch-last field: the result has the usual shape; a batch-first out is refused by name."""
    B = 40
    loop = _loop(batch=(B,))
    iv = loop.changes.intervals(0.0, 1.0, 2)[0]
    field = StackedField(loop, iv.scale, iv.offset, (B,))
    y0 = loop.initial_state(torch.zeros(2))
    t = torch.linspace(0.0, 0.2, 5, dtype=y0.dtype)
    assert uses_batch_last(field, y0.shape)
    assert not uses_batch_last(IntervalField(loop, iv.scale, iv.offset), y0.shape)
    sol = dopri5(field, y0, t, rtol=1e-8, atol=1e-10, out=output_buffer(len(t), y0, True))
    ref = dopri5(IntervalField(loop, iv.scale, iv.offset), y0, t, rtol=1e-8, atol=1e-10)
    assert sol.y.shape == ref.y.shape == (5, B, loop.state_size)
    assert (sol.y - ref.y).abs().max() < 1e-9
    with pytest.raises(ValueError, match="batch-last"):
        dopri5(field, y0, t, out=torch.empty(5, B, loop.state_size, dtype=y0.dtype))


def test_weight_rows_as_views_or_gathered():
    """n <= 2: the steps' W_hat rows are one strided view of the state (no copy); n = 3: unevenly
    spaced, gathered; traceable: always gathered -- whichever way, each step's rows."""
    for n, traceable, viewed in ((1, False, True), (2, False, True), (3, False, False), (2, True, False)):
        loop = _loop(n=n, batch=(5,))
        field = StackedField(
            loop, torch.ones(n), torch.zeros(n), (5,), traceable=traceable, gather_below=NEVER
        )
        y_T = loop.initial_state(torch.zeros(n)).reshape(-1, loop.state_size).t().contiguous()
        W, Wb = field._solver_plan.how.weights(y_T)  # the many-columns strategy's weight rows
        assert W.shape == (n, 6, 5) and Wb.shape == (n, 5)
        assert (W.untyped_storage().data_ptr() == y_T.untyped_storage().data_ptr()) == viewed, n
        for k, st in enumerate(loop.layout.steps):
            assert torch.equal(W[k], y_T[st.W_hat.start : st.W_hat.stop - 1])
            assert torch.equal(Wb[k], y_T[st.W_hat.stop - 1])


# -- the blocked row sums -----------------------------------------------------------------------
class _CountAccumulations(TorchDispatchMode):
    calls = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.addcmul_.default:
            _CountAccumulations.calls += 1
        return func(*args, **(kwargs or {}))


def test_row_sums_agree_with_the_plain_sums_for_any_block():
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(7, 1, 50, generator=gen)
    b = torch.randn(7, 4, 50, generator=gen)
    x = a[:, 0]
    want = [(a * b).sum(0), (x * x).sum(0), (b * b).sum(0)]
    for g, blocks_after_first in ((1, 6), (2, 3), (3, 2), (7, 0), (9, 0)):  # rows, a remainder, one product
        _CountAccumulations.calls = 0
        with _CountAccumulations():
            got = row_sums((a, b), (x, x), (b, b), block=g)
        assert _CountAccumulations.calls == 3 * blocks_after_first, g  # the block size is the one used
        assert [v.shape for v in got] == [(4, 50), (50,), (4, 50)]
        assert all((u - v).abs().max() < 1e-13 for u, v in zip(got, want)), g


def test_block_rules():
    """All rows where the product fits the accumulator; else the cap, and with threads the grain."""
    torch.set_num_threads(1)  # restored by conftest
    assert block_rows(37, 6, 8) == 37  # a small batch: one product
    assert block_rows(37, 2400, 8) == 8 and block_rows(37, 98304, 8) == 1 and block_rows(4, 24000, 8) == 2
    torch.set_num_threads(2)
    assert block_rows(37, 6144, 8) == 8 and block_rows(37, 24576, 8) == 4 and block_rows(37, 2400, 8) == 14
    assert block_rows(37, 4800, 8) == 8 and block_rows(37, 12000, 8) == 8


def test_big_batch_sums_in_blocks_match_the_reference():
    """400 plants (N B = 2400 entries per row of V): the sums run in blocks of rows, with 1 and 2 threads."""
    loop = _loop(batch=(400,), c_w=torch.linspace(0.2, 1.0, 400))
    for threads in (1, 2):  # restored by conftest
        torch.set_num_threads(threads)
        _CountAccumulations.calls = 0
        with _CountAccumulations():
            _compare(loop)
        assert _CountAccumulations.calls > 0  # the rows strategy accumulated blocks

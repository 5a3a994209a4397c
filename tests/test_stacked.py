"""StackedField (mann_torch.solve.stacked) against the reference right-hand side, IntervalField."""

import pytest
import torch
from helpers import third_order_plant

import mann_torch as mt
from mann_torch import ConfigError
from mann_torch import network as net
from mann_torch.closed_loop import IntervalField
from mann_torch.solve.stacked import StackedField, stackable

ROUNDING = 1e-12  # relative: the same equations summed in another order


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


def _compare(loop, t=0.7, seed=0, x_scale=0.2):
    """Both fields at a random state of the loop's batch shape (:func:`_random_state`)."""
    y = _random_state(loop, seed, x_scale)
    iv = loop.changes.intervals(0.0, 1.0, loop.n)[0]
    tt = torch.tensor(t, dtype=y.dtype)
    ref = IntervalField(loop, iv.scale, iv.offset)(tt, y)
    field = StackedField(loop, iv.scale, iv.offset, y.shape[:-1])
    got = field(tt, y)
    assert got.shape == ref.shape == y.shape
    scale = ref.abs().max().clamp_min(1.0)
    err = float((got - ref).abs().max() / scale)
    assert err < ROUNDING, f"stacked vs reference: relative difference {err:.2e}"
    # the batch-last layout: (D, B) columns are the batch elements
    got_T = field.batch_last(tt, y.reshape(-1, loop.state_size).t().contiguous())
    err_T = float((got_T.t().reshape(y.shape) - ref).abs().max() / scale)
    assert err_T < ROUNDING, f"stacked (batch last) vs reference: relative difference {err_T:.2e}"
    return ref, got


@pytest.mark.parametrize("memory", ["dynamic", "static", "off"])
@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_stacked_matches_the_reference_paper_plant(memory, batch):
    _compare(_loop(batch=batch, memory=memory))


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
    base, _ = _compare(_loop(batch=(2,), kappa=0.2, k_z=1.0))
    loop = _loop(batch=(2,), kappa=0.2, k_z=1.0)
    loop.controller.steps[1].C_w = torch.tensor(3.0, dtype=torch.float64)
    loop.controller.steps[0].c_w = torch.tensor([0.1, 0.9], dtype=torch.float64)
    ref, _ = _compare(loop)
    assert (ref - base).abs().max() > 1e-3  # the per-step values change the derivative


def test_stacked_C_v_apart_from_C_w_and_per_plant_gains():
    """C_v e is shared with C_w e only when both are the same number: scalar C_v != C_w, a
    per-plant C_v with a scalar C_w, and a per-plant K (the solver's and the recorder's paths)."""
    same, _ = _compare(_loop(batch=(2,), C_w=10.0, C_v=10.0))
    apart, _ = _compare(_loop(batch=(2,), C_w=10.0, C_v=7.0))
    assert (apart - same).abs().max() > 1e-6  # the V law's rows follow C_v
    _compare(_loop(batch=(2,), C_w=10.0, C_v=torch.tensor([7.0, 12.0], dtype=torch.float64)))
    loop = _loop(batch=(3,), K=torch.tensor([5.0, 20.0, 40.0], dtype=torch.float64))
    _compare(loop)
    y = loop.initial_state(torch.zeros(2))
    Y = y + 0.2 * torch.randn(
        (4,) + tuple(y.shape), generator=torch.Generator().manual_seed(4), dtype=y.dtype
    )
    _compare_recorders(loop, Y, "default")


def test_stacked_zero_terms_are_dropped_not_wrong():
    """kappa = 0 and k_z = 0 drop their terms; a non-zero value keeps them and changes the result."""
    zero, nonzero = _loop(), _loop(kappa=0.5, k_z=2.0)
    ref0, _ = _compare(zero)
    ref1, _ = _compare(nonzero)
    assert (ref1 - ref0).abs().max() > 1e-3
    ones, no_change = torch.ones(2), torch.zeros(2)
    f0, f1 = StackedField(zero, ones, no_change), StackedField(nonzero, ones, no_change)
    assert f0._kappa_WV is None and f0.k_z is None and f0._steps_T[0].kappa_W is None
    assert f1._kappa_WV is not None and f1.k_z is not None and f1._steps_T[0].kappa_W is not None


def test_stacked_uses_the_checked_sigma_prime(monkeypatch):
    loop = _loop()
    iv = loop.changes.intervals(0.0, 1.0, 2)[0]
    y = loop.initial_state(torch.zeros(2)) + 0.01
    t = torch.tensor(0.0)
    field = StackedField(loop, iv.scale, iv.offset)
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


@pytest.mark.parametrize("memory", ["dynamic", "static", "off"])
@pytest.mark.parametrize("record", ["minimal", "default", "full"])
def test_batch_last_recorder_matches_the_reference_recorder(memory, record):
    """simulate's signals at output times: the batch-last recorder against ClosedLoop.evaluate."""
    loop = _loop(
        batch=(5,),
        memory=memory,
        c_w=torch.linspace(0.2, 1.0, 5, dtype=torch.float64),
        reference=mt.Sinusoid(0.1, 2.0),
    )
    y = loop.initial_state(torch.zeros(2))
    Y = y + 0.2 * torch.randn(
        (4,) + tuple(y.shape), generator=torch.Generator().manual_seed(3), dtype=y.dtype
    )
    _compare_recorders(loop, Y, record)


@pytest.mark.parametrize("n, n_s", [(2, 1), (3, 2)])
def test_batch_last_recorder_on_the_solvers_chunk_rows(n, n_s):
    """The recorder on a batch-last chunk buffer (a permuted, non-contiguous (D, T, B) view): 40
    plants, n = 3 (gathered weight rows) and n_s = 2, with kappa and k_z."""
    from mann_torch.solve.dopri5 import output_buffer

    loop = _loop(n=n, N=4, n_s=n_s, batch=(40,), kappa=0.3, k_z=0.5)
    y = loop.initial_state(torch.zeros(n))
    rows = y + 0.05 * torch.randn(
        (4,) + tuple(y.shape), generator=torch.Generator().manual_seed(5), dtype=y.dtype
    )
    Y = output_buffer(4, y, True)  # the solver's layout: memory (T, D, B)
    Y.copy_(rows)
    assert not Y.is_contiguous() and Y.movedim(-1, 1).is_contiguous()
    _compare_recorders(loop, Y, "default")


def _recorded(loop, Y, record, fields):
    """The signals at 4 output times of the states ``Y`` ``(4, *batch, D)``: ``fields`` ``None``,
    ClosedLoop.evaluate; ``{}``, record_signals in the batch-last layout."""
    from mann_torch.solve.simulate import _record_chunk

    t = torch.tensor([0.0, 0.3, 0.6, 0.9], dtype=Y.dtype)
    iv = loop.changes.intervals(0.0, 1.0, loop.n)[0]
    return _record_chunk(loop, t, Y, iv.scale, iv.offset, record, fields)


def _compare_recorders(loop, Y, record):
    """The batch-last recorder against ClosedLoop.evaluate on the states ``Y`` ``(4, *batch, D)``."""
    _assert_same_signals(_recorded(loop, Y, record, {}), _recorded(loop, Y, record, None))


def _assert_same_signals(got, ref):
    assert set(got) == set(ref)
    for name, want in ref.items():
        have = got[name]
        if isinstance(want, list):
            assert len(have) == len(want), name
            for a, w in zip(have, want):
                assert (a is None) == (w is None), name
                if w is not None:
                    assert a.shape == w.shape and (a - w).abs().max() < 1e-12 * max(
                        1.0, float(w.abs().max())
                    ), name
        else:
            assert have.shape == want.shape, name
            assert (have - want).abs().max() < 1e-12 * max(1.0, float(want.abs().max())), name


def test_simulate_big_batch_in_the_batch_last_layout_matches_torchdiffeq(monkeypatch):
    """40 plants (above the batch-last threshold), constants per plant, through a change."""
    import importlib

    sim = importlib.import_module("mann_torch.solve.simulate")
    chosen = []
    real = sim.uses_batch_last
    monkeypatch.setattr(sim, "uses_batch_last", lambda f, shape: chosen.append(real(f, shape)) or chosen[-1])
    B = 40
    loop = _loop(
        batch=(B,),
        c_w=torch.linspace(0.0, 1.5, B, dtype=torch.float64),
        changes=mt.ChangeSchedule([mt.Change(1.0, "scale", 20.0), mt.Change(1.0, "shift", 0.05)]),
    )
    kw = dict(record="default", dt_out=0.05)
    ref = mt.simulate(loop, torch.zeros(2), (0.0, 2.5), **kw)
    fast = mt.simulate(loop, torch.zeros(2), (0.0, 2.5), solver="fast", **kw)
    assert fast.solver["rhs"] == "stacked" and fast.batch_shape == (B,)
    assert chosen and all(chosen)  # simulate solved (and recorded) in the batch-last layout
    for name in ("x", "e", "u", "K", "h_hat", "W_hat_norm", "V_hat_norm", "mu_norm", "final_state"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert (a - b).abs().max() < 1e-7 * max(1.0, float(b.abs().max())), name
    for k in range(2):
        assert (fast.q[k] - ref.q[k]).abs().max() < 1e-7
        assert (fast.M_r[k] - ref.M_r[k]).abs().max() < 1e-7


def test_dopri5_batch_last_output_buffer():
    """dopri5 on a batch-last field: the result has the usual shape; a batch-first out is refused by name."""
    from mann_torch.solve.dopri5 import dopri5, output_buffer, uses_batch_last

    B = 40
    loop = _loop(batch=(B,))
    iv = loop.changes.intervals(0.0, 1.0, 2)[0]
    field = StackedField(loop, iv.scale, iv.offset, (B,))
    y0 = loop.initial_state(torch.zeros(2))
    t = torch.linspace(0.0, 0.2, 5, dtype=y0.dtype)
    assert uses_batch_last(field, y0.shape) and not uses_batch_last(
        IntervalField(loop, iv.scale, iv.offset), y0.shape
    )
    sol = dopri5(field, y0, t, rtol=1e-8, atol=1e-10, out=output_buffer(len(t), y0, True))
    ref = dopri5(IntervalField(loop, iv.scale, iv.offset), y0, t, rtol=1e-8, atol=1e-10)
    assert sol.y.shape == ref.y.shape == (5, B, loop.state_size)
    assert (sol.y - ref.y).abs().max() < 1e-9
    with pytest.raises(ValueError, match="batch-last"):
        dopri5(field, y0, t, out=torch.empty(5, B, loop.state_size, dtype=y0.dtype))


@pytest.mark.parametrize("memory, n_s", [("dynamic", 1), ("dynamic", 2), ("static", 1)])
def test_batch_last_sums_in_blocks_match_the_reference(memory, n_s, monkeypatch):
    """400 plants (N B = 2400 entries per row of V): V^T x_e of both steps is accumulated in
    blocks of rows (spied), under each memory read and with 1 and 2 threads."""
    from mann_torch.solve import stacked

    seen, real = [], stacked._block_rows
    monkeypatch.setattr(stacked, "_block_rows", lambda *a: seen.append(real(*a)) or seen[-1])
    loop = _loop(batch=(400,), memory=memory, n_s=n_s, c_w=torch.linspace(0.2, 1.0, 400, dtype=torch.float64))
    for threads, blocks in ((1, [4, 8]), (2, [4, 14])):  # restored by conftest
        torch.set_num_threads(threads)
        seen.clear()
        _compare(loop)
        # step 1: V_1 has 4 rows (one block); step 2: 37 rows, in blocks of 8 (the 400 KB accumulator cap),
        # or with 2 threads of 14 (32768 entries per kernel, so that each one is split across the threads)
        assert seen == blocks


def test_row_sums_agree_with_the_plain_sums_for_any_block(monkeypatch):
    from mann_torch.solve import stacked
    from mann_torch.solve.stacked import _block_rows, _row_sums

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(7, 1, 50, generator=gen, dtype=torch.float64)
    b = torch.randn(7, 4, 50, generator=gen, dtype=torch.float64)
    x = a[:, 0]
    want = [(a * b).sum(0), (x * x).sum(0), (b * b).sum(0)]
    from torch.utils._python_dispatch import TorchDispatchMode

    class CountAccumulations(TorchDispatchMode):
        calls = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func is torch.ops.aten.addcmul_.default:
                CountAccumulations.calls += 1
            return func(*args, **(kwargs or {}))

    for g, blocks_after_first in (
        (1, 6),
        (2, 3),
        (3, 2),
        (7, 0),
    ):  # rows, blocks with a remainder, one product
        monkeypatch.setattr(stacked, "_block_rows", lambda *args, g=g: g)
        CountAccumulations.calls = 0
        with CountAccumulations():
            got = _row_sums((a, b), (x, x), (b, b))
        assert CountAccumulations.calls == 3 * blocks_after_first, g  # the block size is the one used
        assert [v.shape for v in got] == [(4, 50), (50,), (4, 50)]
        assert all((u - v).abs().max() < 1e-13 for u, v in zip(got, want)), g
    # the recorder's row-by-row form, x_e given as rows of its pieces (views of different tensors)
    pieces = [x[:2], x[2:3], x[3:]]
    acc, xx = torch.empty(4, 50, dtype=x.dtype), torch.empty(50, dtype=x.dtype)
    sq = stacked._input_sums([r for p in pieces for r in p.unbind(0)], b.unbind(0), out=(acc, xx))
    assert all((u - v).abs().max() < 1e-13 for u, v in zip((acc, xx, sq), want))
    # the block rules: the accumulator cap, the grain with threads, never more than R
    torch.set_num_threads(1)  # restored by conftest
    assert _block_rows(2400, 8, 37) == 8 and _block_rows(98304, 8, 37) == 1 and _block_rows(2400, 8, 4) == 4
    torch.set_num_threads(2)
    assert _block_rows(6144, 8, 37) == 8 and _block_rows(24576, 8, 37) == 4 and _block_rows(2400, 8, 37) == 14


def test_batch_last_steps_rows_as_views_or_gathered():
    """n = 2: the steps' W_hat rows are one strided view of the state (no copy); n = 3: unevenly
    spaced, gathered -- both layouts are the ones the reference comparisons above exercise."""
    for n, viewed in ((1, True), (2, True), (3, False)):
        loop = _loop(n=n, batch=(5,))
        field = StackedField(loop, torch.ones(n), torch.zeros(n), (5,))
        y_T = loop.initial_state(torch.zeros(n)).reshape(-1, loop.state_size).t().contiguous()
        W, Wb = field._W_rows(y_T, (5,))
        assert W.shape == (n, 6, 5) and Wb.shape == (n, 5)
        assert (W.untyped_storage().data_ptr() == y_T.untyped_storage().data_ptr()) == viewed, n
        for k in range(n):  # step k's rows, whichever way
            w0, w1 = field._steps_T[k].W
            assert torch.equal(W[k], y_T[w0 : w1 - 1]) and torch.equal(Wb[k], y_T[w1 - 1])


@pytest.mark.parametrize(
    "n, N, n_s, memory, extra",
    [
        (2, 6, 1, "dynamic", {}),
        (3, 4, 2, "dynamic", dict(kappa=0.3, k_z=0.5)),
        (1, 4, 1, "static", {}),
        (2, 5, 1, "off", dict(kappa=0.2, C_v=3.0)),
        (
            2,
            6,
            1,
            "dynamic",
            dict(
                K=torch.linspace(5.0, 20.0, 40, dtype=torch.float64),
                c_w=torch.linspace(0.2, 1.0, 40, dtype=torch.float64),
                reference=mt.Sinusoid(0.1, 2.0),
            ),
        ),
    ],
)
def test_compiled_forms_match_the_reference(n, N, n_s, memory, extra, monkeypatch):
    """What ``torch.compile`` traces (``is_compiling()`` true: gathered weight rows, the result as
    one concatenation in state order, the recorder's plain sums), run eagerly here, against the
    reference field and recorder evaluated before the patch; 40 plants, per-plant constants and a
    time-varying reference in the last case, batch-last chunk rows for the recorder."""
    from mann_torch.solve import stacked
    from mann_torch.solve.dopri5 import output_buffer

    loop = _loop(n=n, N=N, n_s=n_s, memory=memory, batch=(40,), **extra)
    y = _random_state(loop)
    iv = loop.changes.intervals(0.0, 1.0, n)[0]
    tt = torch.tensor(0.7, dtype=y.dtype)
    ref = IntervalField(loop, iv.scale, iv.offset)(tt, y)  # the reference, eager
    Y = output_buffer(4, y, True)
    Y.copy_(
        y
        + 0.05 * torch.randn((4,) + tuple(y.shape), generator=torch.Generator().manual_seed(5), dtype=y.dtype)
    )
    ref_rec = _recorded(loop, Y, "default", None)

    calls = []
    real_cat = StackedField._laws_cat
    monkeypatch.setattr(StackedField, "_laws_cat", lambda self, *a: calls.append(1) or real_cat(self, *a))
    monkeypatch.setattr(stacked, "_input_sums", None)  # the eager recorder's row-by-row sums must not run
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    field = StackedField(loop, iv.scale, iv.offset, (40,))
    y_T = y.t().contiguous()
    scale = ref.abs().max().clamp_min(1.0)
    got = field.batch_last(tt, y_T)
    assert float((got.t() - ref).abs().max() / scale) < ROUNDING
    into = torch.full_like(y_T, float("nan"))
    assert field.batch_last(tt, y_T, out=into) is into and torch.equal(into, got)  # out is honoured
    assert len(calls) == 2, "the concatenated result was not taken"
    _assert_same_signals(_recorded(loop, Y, "default", {}), ref_rec)

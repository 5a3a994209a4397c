"""The recorder (mann_torch.solve.recorder): staging, the divergence bound, the first-bad search."""

import pytest
import torch
from helpers import paper_loop

import mann_torch as mt
from mann_torch import SimulationError
from mann_torch.solve.recorder import SignalStore, first_bad

UNSTAGED = mt.Chunking(record_points=1)  # every chunk already holds that many plant-times: no staging


def _runaway_loop():
    """x' = 20 x + u: runs away from the controller's weak gain."""
    one = lambda x: 1 + 0 * x[..., 0]  # noqa: E731
    plant = mt.StrictFeedbackPlant([lambda x: 20 * x[..., 0]], [one], [one])
    return mt.ClosedLoop(plant, mt.BacksteppingMANN(1, K=0.1, memory="off"), mt.Constant(0.1))


@pytest.mark.parametrize("batch", [(), (40,)])
def test_small_chunks_are_staged_and_recorded_together(batch):
    """Chunks of fewer than record_points plant-times are checked as they come (one progress report
    each) and recorded together, with the same steps and, to rounding, the same signals as
    recording chunk by chunk; 40 plants take the batch-last layout."""
    loop = paper_loop(1, "mann", batch_shape=batch)
    kw = dict(solver="fast", max_segment=0.5, record="default")

    def run(chunking):
        reports = []
        traj = mt.simulate(
            loop,
            torch.zeros(2),
            (0.0, 3.0),
            progress=lambda t, t_end: reports.append(t),
            chunking=chunking,
            **kw,
        )
        return traj, reports

    staged, reports = run(None)
    direct, reports_direct = run(UNSTAGED)
    assert len(reports) == len(reports_direct) == 7  # 7 chunks of <= 50 rows, each checked and reported
    assert staged.solver["layout"] == ("batch-last" if batch else "batch-first")
    assert staged.nfe == direct.nfe and torch.equal(staged.x, direct.x) and torch.equal(staged.t, direct.t)
    for name in ("e", "u", "K", "h_hat", "V_hat_norm"):
        a, b = getattr(staged, name), getattr(direct, name)
        assert (a - b).abs().max() <= 1e-12 * max(1.0, float(b.abs().max())), name
    assert all((a - b).abs().max() < 1e-12 for a, b in zip(staged.q, direct.q))
    assert staged.record_time_s < direct.record_time_s * 3  # staged: one call instead of seven


def test_staging_across_intervals():
    """40 plants (batch-last) through a change: each interval's staged rows are recorded before the
    next interval's, in time order, the row at the change once."""
    changes = mt.ChangeSchedule([mt.Change(1.0, "scale", 2.0), mt.Change(1.0, "shift", 0.05)])
    loop = paper_loop(changes, "mann", batch_shape=(40,))
    kw = dict(solver="fast", max_segment=0.25, record="minimal")
    staged = mt.simulate(loop, torch.zeros(2), (0.0, 2.0), **kw)
    direct = mt.simulate(loop, torch.zeros(2), (0.0, 2.0), chunking=UNSTAGED, **kw)
    assert staged.solver["layout"] == "batch-last" and staged.change_times == [1.0]
    assert torch.equal(staged.t, direct.t) and len(staged.t) == 201 and torch.equal(staged.x, direct.x)
    assert (staged.e - direct.e).abs().max() < 1e-12 and (staged.u - direct.u).abs().max() < 1e-9


@pytest.mark.parametrize("chunking", [None, UNSTAGED], ids=["staged", "recorded-then-checked"])
def test_divergence_check_bound_is_exact_about_entries(chunking):
    """The recorded norms only bound the entries: a max_abs_state between the largest entry (< 2)
    and the largest norm (V_hat's, about 8) stops nothing; a runaway stops at the first row with an
    entry above it, as the exact search finds it -- for staged chunks (checked as they come) and for
    chunks recorded at once (checked by the recorded bound, then searched)."""
    kw = dict(solver="fast", record="full", chunking=chunking)
    full = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 1.0), **kw)
    assert full.state.abs().max() < 2.0 < float(full.V_hat_norm.max())
    same = mt.simulate(paper_loop(1, "mann"), torch.zeros(2), (0.0, 1.0), max_abs_state=2.0, **kw)
    assert torch.equal(same.state, full.state)
    free = mt.simulate(_runaway_loop(), torch.tensor([0.5]), (0.0, 1.0), max_abs_state=1e300, **kw)
    first = int(torch.nonzero((free.state.abs() > 1e3).reshape(len(free.t), -1).any(1))[0])
    assert 1 < first < len(free.t) - 1
    with pytest.raises(SimulationError) as info:
        mt.simulate(_runaway_loop(), torch.tensor([0.5]), (0.0, 1.0), max_abs_state=1e3, **kw)
    part = info.value.trajectory
    assert len(part.t) == first and info.value.t_bad == pytest.approx(float(free.t[first]))
    assert torch.equal(part.state, free.state[:first])


def test_first_bad_finds_the_first_row_component_and_batch_element():
    Y = torch.zeros(5, 2, 3, 4)
    assert first_bad(Y, 1.0) is None
    Y[3, 1, 2, 1] = 7.0
    Y[4, 0, 0, 0] = float("nan")
    bad = first_bad(Y, 1.0)
    assert (bad.row, bad.component, bad.batch_index, bad.value) == (3, 1, (1, 2), 7.0)
    Y[2, 0, 1, 3] = float("inf")
    assert first_bad(Y, 1.0)[:3] == (2, 3, (0, 1))
    batch_last = Y.movedim(-1, 1).contiguous().movedim(1, -1)  # the solver's layout: same answer
    assert first_bad(batch_last, 1.0)[:3] == (2, 3, (0, 1))
    assert first_bad(torch.tensor([[0.5, -2.0]]), 1.0)[:3] == (0, 1, ())


def test_signal_store_fills_arrays_of_the_final_length():
    store = SignalStore(5)
    chunk = {"u": torch.arange(3.0), "x": torch.ones(3, 2), "q": [torch.zeros(3, 4), None]}
    store.add(chunk)
    store.truncate(2)  # forget the last row: the next chunk overwrites it
    store.add({"u": torch.tensor([9.0, 8.0]), "x": torch.zeros(2, 2), "q": [torch.ones(2, 4), None]})
    sig = store.signals()
    assert sig["u"].tolist() == [0.0, 1.0, 9.0, 8.0] and sig["x"].shape == (4, 2) and sig["q"][1] is None
    with pytest.raises(AssertionError, match="rows recorded"):
        store.add({"u": torch.zeros(2), "x": torch.zeros(2, 2), "q": [torch.zeros(2, 4), None]})

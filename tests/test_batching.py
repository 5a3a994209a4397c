"""Stacking loops into one batch and grouping points of similar cost (mann_torch.runner.batching)."""

import numpy as np
import pytest
import torch

import mann_torch as mt
from mann_torch.runner.batching import chunk_solves, cost_groups, pilot_costs, stack_loops


def _cost(groups, c, fixed):
    return sum(max(c[i] for i in g) * (fixed + len(g)) for g in groups)


def test_cost_groups_split_a_mix_of_cheap_and_expensive_points():
    """Half the points cost 3x the others: two batches of similar cost, each point once, sorted."""
    rng = np.random.default_rng(0)
    c = rng.permutation(np.r_[np.full(512, 1000.0), np.full(512, 3000.0)])
    groups = cost_groups(c, 4096)
    assert sorted(i for g in groups for i in g) == list(range(1024))
    assert len(groups) == 2 and {len(g) for g in groups} == {512}
    assert all(len({c[i] for i in g}) == 1 for g in groups)
    plain = [list(range(1024))]
    assert _cost(groups, c, 150.0) < 0.8 * _cost(plain, c, 150.0)  # 1000 (150 + 512) + 3000 (150 + 512)


def test_cost_groups_keep_the_plain_chunks_where_a_cut_saves_little():
    c = np.linspace(1000.0, 1050.0, 300)[::-1]  # similar costs: one batch, in the given order
    assert cost_groups(c, 4096) == [list(range(300))]
    # 16 points of very different cost: the fixed cost of an evaluation makes a cut not worth it
    assert cost_groups(np.r_[np.full(8, 1000.0), np.full(8, 3000.0)], 4096) == [list(range(16))]
    # max_batch still chunks them, in their order
    assert cost_groups(np.ones(10), 4) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    groups = cost_groups(np.r_[np.full(600, 1.0), np.full(600, 5.0)], 500)
    assert all(len(g) <= 500 for g in groups) and sum(map(len, groups)) == 1200
    assert cost_groups([], 8) == []
    with pytest.raises(mt.ConfigError, match="max_batch"):
        cost_groups([1.0], 0)


def test_pilot_costs_are_each_points_own_evaluations():
    """The pilot's count for each point is the one of its solve alone (a step per plant)."""
    from mann_torch.solve.dopri5 import dopri5
    from mann_torch.solve.stacked import StackedField

    torch.set_num_threads(1)
    loops = [
        mt.ClosedLoop(mt.paper_plant(2), mt.BacksteppingMANN(2, N=2, K=K, C_w=C, seed=0), mt.Constant(0.1))
        for K, C in ((20.0, 10.0), (5.0, 40.0), (50.0, 5.0))
    ]
    batched, x0 = stack_loops(loops, [torch.zeros(2)] * 3)
    costs = pilot_costs(batched, x0, 0.05)
    assert costs.shape == (3,)
    for b, lp in enumerate(loops):
        iv = lp.changes.intervals(0.0, 0.05, 2)[0]
        solo = dopri5(
            StackedField(lp, iv.scale, iv.offset),
            lp.initial_state(torch.zeros(2)),
            torch.tensor([0.0, 0.05]),
            rtol=1e-8,
            atol=1e-10,
        )
        assert int(costs[b]) == solo.nfe


def test_chunk_solves_is_the_sweeps_chunking_and_follows_the_cost_groups():
    """Without costs: the sweep's consecutive chunks; with costs: the batches of similar cost, each
    member with its solve's index in its batch."""
    members = ["a", "b", "c", "d", "e", "f", "g"]
    where = [0, 1, 1, 2, 3, 4, 0]  # b and c share a solve, as a and g do
    unique = ["s0", "s1", "s2", "s3", "s4"]
    plain = chunk_solves(members, unique, where, 2)
    assert plain == [
        (["a", "b", "c", "g"], ["s0", "s1"], [0, 1, 1, 0]),
        (["d", "e"], ["s2", "s3"], [0, 1]),
        (["f"], ["s4"], [0]),
    ]
    costs = [1.0, 5.0, 1.0, 5.0, 1.0]
    one = chunk_solves(members, unique, where, 4096)
    assert one == [(members, unique, where)]
    assert chunk_solves(members, unique, where, 4096, costs) == one  # 5 points: no cut pays
    cut = chunk_solves(members, unique, where, 2, costs)  # chunks of 2 anyway: the cheap ones together
    assert cut[-1] == (["b", "c", "e"], ["s1", "s3"], [0, 0, 1])
    assert sorted(u for _, us, _ in cut for u in us) == unique
    many = [f"s{i}" for i in range(600)]
    c = np.where(np.arange(600) % 2 == 0, 1000.0, 3000.0)
    groups = chunk_solves(many, many, list(range(600)), 4096, c)
    assert len(groups) == 2 and all(m == u for m, u, _ in groups)
    assert all(w == list(range(len(u))) for _, u, w in groups)

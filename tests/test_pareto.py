"""Pareto fronts (mann_torch.outputs.pareto) on point sets with known fronts."""

import math

from mann_torch.outputs.pareto import front_table, pareto_front, plot_fronts


def test_front_of_known_points():
    x = [1.0, 2.0, 3.0, 2.5, 4.0, 1.0, None, 0.5]
    y = [5.0, 3.0, 1.0, 3.5, 0.5, 6.0, 0.1, math.nan]
    # (1, 5), (2, 3), (3, 1), (4, 0.5) are non-dominated; (2.5, 3.5) is dominated by (2, 3); (1, 6) by (1, 5)
    assert pareto_front(x, y) == [0, 1, 2, 4]
    assert pareto_front([1.0, 1.0], [2.0, 2.0]) == [0]  # a tie keeps the first
    assert pareto_front([], []) == []


def test_front_table_per_family_and_overall(tmp_path):
    rows = [
        {"family": "NN", "settle": 3.0, "u": 10.0, "K": 20},
        {"family": "NN", "settle": 2.0, "u": 20.0, "K": 40},
        {"family": "MANN", "settle": 2.5, "u": 9.0, "K": 20},
        {"family": "MANN", "settle": 2.6, "u": 12.0, "K": 10},
    ]
    table = front_table(rows, "family", "settle", "u", ["K"])
    assert [(r["family"], r["K"], r["overall"]) for r in table] == [
        ("NN", 40, True),
        ("NN", 20, False),
        ("MANN", 20, True),
    ]
    plot_fronts(rows, "family", "settle", "u", tmp_path / "f.png", title="t")
    assert (tmp_path / "f.png").stat().st_size > 1000

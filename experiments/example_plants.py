"""Example plants beyond the paper.

Usable from a config as ``plant: {factory: "experiments.example_plants:third_order"}``.
"""

import torch

import mann_torch as mt


def third_order(g_margin: float = 0.1) -> mt.StrictFeedbackPlant:
    """A 3rd-order strict-feedback plant:

    f1 = -0.2 x1 + 0.1 x1^2,  f2 = 0.1 x1 x2,  f3 = -0.1 x3 + 0.2 sin(x1 x2);
    g1 = 1 + 0.1 x1^2,  g2 = 1.2 + 0.1 sin(x1) + 0.1 x2^2,  g3 = 1 + 0.1 x3^2;
    g_bar_i = g_i + g_margin (a strict upper bound, Assumption 1).
    """
    f = [
        lambda x: -0.2 * x[..., 0] + 0.1 * x[..., 0] ** 2,
        lambda x: 0.1 * x[..., 0] * x[..., 1],
        lambda x: -0.1 * x[..., 2] + 0.2 * torch.sin(x[..., 0] * x[..., 1]),
    ]
    g = [
        lambda x: 1 + 0.1 * x[..., 0] ** 2,
        lambda x: 1.2 + 0.1 * torch.sin(x[..., 0]) + 0.1 * x[..., 1] ** 2,
        lambda x: 1 + 0.1 * x[..., 2] ** 2,
    ]
    g_bar = [lambda x, gi=gi: gi(x) + g_margin for gi in g]
    return mt.StrictFeedbackPlant(f, g, g_bar)


def cubic_first_order(a: float = 1.0, c: float = 1.0) -> mt.StrictFeedbackPlant:
    """A first-order plant with finite-time escape: f1 = a x1^3 + c, g1 = g_bar_1 = 1.

    Large abrupt changes of ``f`` make the closed loop diverge: used to test failure handling.
    """
    one = lambda x: 1.0 + 0.0 * x[..., 0]  # noqa: E731
    return mt.StrictFeedbackPlant([lambda x: a * x[..., 0] ** 3 + c], [one], [one])

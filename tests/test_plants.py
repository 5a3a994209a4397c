"""Strict-feedback plants: the construction checks, and the functions the fast right-hand side asks for."""

import pytest
import torch
from helpers import third_order_plant

import mann_torch as mt
from mann_torch import ConfigError, ShapeError


def test_plant_validation():
    x1 = lambda x: x[..., 0]  # noqa: E731
    one = lambda x: 1 + 0 * x[..., 0]  # noqa: E731
    with pytest.raises(ConfigError, match="same length"):
        mt.StrictFeedbackPlant([x1], [one, one], [one, one])
    with pytest.raises(ConfigError, match=r"f\[0\] depends on x\[\.\.\., 1:\]"):
        mt.StrictFeedbackPlant([lambda x: x[..., 1], x1], [one, one], [one, one])
    with pytest.raises(ConfigError, match="g_bar"):
        mt.StrictFeedbackPlant([x1], [lambda x: 2 + 0 * x[..., 0]], [one])
    with pytest.raises(ShapeError, match=r"g\[0\]: expected output shape"):
        mt.StrictFeedbackPlant([x1], [lambda x: 1 + 0 * x], [one])
    with pytest.raises(ConfigError, match=r"f\[0\]: expected a callable"):
        mt.StrictFeedbackPlant([3.0], [one], [one])


def test_plant_functions_match_the_methods():
    """PaperPlant's closures (PlantFunctions) compute what its methods compute; a plain plant: none."""
    plant = mt.paper_plant(3, a=torch.tensor([0.1, 0.2]), b=torch.tensor([0.1, 0.3]))
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, generator=gen)
    u, e, xd = (torch.randn(2, generator=gen) for _ in range(3))
    scale, offset = torch.tensor([2.0, 1.0, 0.5]), torch.tensor([0.1, 0.0, -0.2])
    fns = plant.functions()
    assert torch.equal(fns.g_bar(x), plant.g_bar(x))
    assert torch.equal(fns.xdot(x, u, scale, offset), plant.xdot(x, u, scale, offset))
    assert torch.equal(fns.xdot(x, u, scale, offset, g_bar=plant.g_bar(x)), plant.xdot(x, u, scale, offset))
    assert torch.equal(fns.theta_integral(x, 2, e, xd), plant.g_bar_theta_integral(x, 2, e, xd))
    # the closed form against quadrature of theta g_bar(theta e + x_d) on [0, 1]
    theta = torch.linspace(0.0, 1.0, 20001)
    quad = torch.trapezoid(theta[:, None] * (1 + plant.b * (theta[:, None] * e + xd) ** 2), theta, dim=0)
    assert (fns.theta_integral(x, 2, e, xd) - quad).abs().max() < 1e-8
    general = third_order_plant()
    g = general.functions()
    assert g.theta_integral is None and g.g_bar == general.g_bar and g.xdot == general.xdot

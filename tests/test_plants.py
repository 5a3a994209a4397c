"""StrictFeedbackPlant's probes: what a plant function must return, checked once up front, and the
plant function named when one fails during a solve."""

import numpy as np
import pytest
import torch
from helpers import third_order_plant

import mann_torch as mt
from mann_torch.errors import ConfigError, PlantError, ShapeError, SimulationError

one = lambda x: 1.0 + 0 * x[..., 0]  # noqa: E731
neg = lambda x: -x[..., 0]  # noqa: E731


def plant(f=neg, g=one, g_bar=one, **kw):
    return mt.StrictFeedbackPlant([f], [g], [g_bar], **kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(f=lambda x: np.zeros(x.shape[:-1])), r"f\[0\]: expected a torch.Tensor .* got numpy.ndarray"),
        (dict(f=lambda x: 0.5), r"f\[0\]: expected a torch.Tensor .* got builtins.float"),
        (
            dict(f=lambda x: x[..., 0].float()),
            r"f\[0\]: expected the dtype of x \(torch.float64\), got torch.float32",
        ),
        (dict(g=lambda x: torch.ones(x.shape[:-1], dtype=torch.int64)), r"g\[0\]: expected the dtype"),
        (dict(f=lambda x: torch.tensor(0.0, dtype=x.dtype)), r"f\[0\]: expected output shape .* got \(\)"),
        (dict(f=lambda x: x[..., 0] - x[..., 0].mean()), r"f\[0\]: .* mixes the states of a batch"),
        (dict(f=lambda x: x[..., 0] * x.reshape(-1, 1)[-1, 0]), r"f\[0\]: .* mixes the states of a batch"),
        (dict(f=lambda x: x.add_(1.0)[..., 0]), r"f\[0\]: modified its input x in place"),
        (dict(f=lambda x: x[..., 0] / 0 * 0), r"f\[0\]: returned nan at the probe state"),
        (
            dict(g=lambda x: 1 - 0.3 * x[..., 0] ** 2, g_bar=lambda x: 1 + 0 * x[..., 0]),
            r"g\[0\]: expected g_1 > 0",
        ),
        (dict(g=lambda x: -1 + 0 * x[..., 0]), r"g\[0\]: expected g_1 > 0.* got -1"),
        (dict(g_bar=lambda x: -1 + 0 * x[..., 0], g=lambda x: -2 + 0 * x[..., 0]), r"expected g_1 > 0"),
        (dict(g=lambda x: 2 + 0 * x[..., 0]), r"g_bar\[0\]: expected g_bar_i >= \|g_i\|.* g_bar = 1 < g = 2"),
    ],
    ids=[
        "numpy",
        "python-float",
        "float32",
        "int64",
        "0-dim-constant",
        "mean-over-batch",
        "last-row",
        "in-place",
        "nan",
        "g-crosses-zero",
        "g-negative",
        "g-and-g_bar-negative",
        "g_bar-below-g",
    ],
)
def test_probes_refuse_what_would_fail_later(kw, match):
    with pytest.raises((ConfigError, ShapeError), match=match):
        plant(**kw)


def test_probes_accept_a_good_plant_and_check_extra_states():
    p = plant(g=lambda x: 1 - 0.01 * x[..., 0] ** 2, g_bar=one)  # positive on |x| < 10
    p.check(x=torch.tensor([[5.0]]))
    with pytest.raises(ConfigError, match=r"got -3 at the probe state x = \[20.0\]"):
        p.check(x=torch.tensor([[20.0]]))


def test_probes_of_a_higher_order_plant():
    """The probes cover every function of an n-th order plant (the repository's 3rd-order one)."""
    from experiments.example_plants import third_order

    p = third_order()
    p.check(x=torch.zeros(1, 3))
    bad = mt.StrictFeedbackPlant(
        [neg, lambda x: x[..., 1] * x[..., :2].sum(), neg],  # f_2 sums over the batch too
        [one] * 3,
        [one] * 3,
        check=False,
    )
    with pytest.raises(ConfigError, match=r"f\[1\]"):
        bad.check()


def test_a_plant_function_that_raises_during_a_solve_is_named():
    calls = [0]

    def f(x):
        calls[0] += 1
        if calls[0] > 200:
            raise ZeroDivisionError("f blew up")
        return -x[..., 0]

    p = plant(f=f)  # the probes call f a few times: fine
    calls[0] = 1000
    with pytest.raises(PlantError, match=r"plant function f\[0\] \(.*\bf\) raised ZeroDivisionError") as info:
        p.f(torch.zeros(4, 1))
    assert info.value.function == "f[0]"
    calls[0] = 0
    loop = mt.ClosedLoop(p, mt.BacksteppingMANN(1, memory="off"), mt.Constant(0.1))
    with pytest.raises(SimulationError, match=r"PlantError: plant function f\[0\]") as info:
        mt.simulate(loop, torch.zeros(1), (0.0, 2.0), rtol=1e-6, atol=1e-8)
    assert info.value.trajectory is not None and not info.value.trajectory.complete


def test_g_bar_k_names_the_function_too():
    def bad(x):
        raise RuntimeError("no bound here")

    p = plant(check=False, g_bar=bad)
    with pytest.raises(PlantError, match=r"g_bar\[0\]"):
        p.g_bar_k(torch.zeros(1), 1)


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


@pytest.mark.parametrize("dtype", [torch.int64, torch.bool, torch.float16])
def test_paper_plant_refuses_a_dtype_that_would_truncate_its_constants(dtype):
    """paper_plant(dtype=torch.int64).a was 0: the controller's dtype rule, by name."""
    with pytest.raises(
        ConfigError, match=r"dtype: expected one of \['torch.float32', 'torch.float64'\]"
    ) as info:
        mt.paper_plant(dtype=dtype)
    assert info.value.key == "dtype"


class _GainPlant(mt.StrictFeedbackPlant):
    """x' = -k x + g u with tensor parameters ``k`` and ``g`` (a plant batch of their shapes)."""

    def __init__(self, k, g=1.0):
        super().__init__(
            f=[lambda x: -self.k * x[..., 0]],
            g=[lambda x: self.gain + 0 * x[..., 0]],
            g_bar=[lambda x: 2 + 0 * x[..., 0]],
            check=False,
        )
        self.register_buffer("k", torch.as_tensor(k, dtype=torch.float64))
        self.register_buffer("gain", torch.as_tensor(g, dtype=torch.float64))
        self.check()

    def batch_shape(self):
        return torch.broadcast_shapes(self.k.shape, self.gain.shape)


def test_a_subclass_with_a_batched_parameter_passes_the_probe_and_is_named_per_plant():
    """The probe batch (B,) did not broadcast against a parameter of shape (2,): each probe state now
    goes to every plant of the plant's own batch, and a failure names the plant of that batch."""
    p = _GainPlant(torch.tensor([1.0, 2.0]))
    loop = mt.ClosedLoop(p, mt.BacksteppingMANN(1, memory="off"), mt.Constant(0.1))
    tr = mt.simulate(loop, torch.zeros(1), (0.0, 0.2))
    assert tr.x.shape[1:] == (2, 1)
    mt.paper_plant(a=torch.tensor([0.1, 0.2, 0.3])).check()  # a batched PaperPlant probes too
    with pytest.raises(
        ConfigError, match=r"g_bar = 2 < g = 3 at x = .* for the plant \(1,\) of its batch \(2,\)"
    ):
        _GainPlant(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 3.0]))
    with pytest.raises(
        ConfigError, match=r"got -1 at the probe state .* for the plant \(1, 0\) of its batch \(2, 2\)"
    ):
        _GainPlant(torch.tensor([1.0, 2.0]), torch.tensor([[1.0], [-1.0]]))

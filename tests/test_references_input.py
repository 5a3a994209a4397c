"""References' inputs and outputs: a dtype that would truncate the constants is refused by name, and a
subclass whose ``derivatives`` gives a wrong shape is named rather than failing in an index error."""

import pytest
import torch

import mann_torch as mt
from mann_torch import ConfigError, ShapeError


@pytest.mark.parametrize("cls", [mt.Constant, mt.Sinusoid, mt.SmoothStep])
@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool, torch.float16, "float64"])
def test_a_dtype_other_than_float32_or_float64_is_refused_by_name(cls, dtype):
    """An integer dtype truncated Constant(0.1) to 0 (and the closed loop tracked 0); float16 or a
    string reached torch's own error. All are refused with the controller's rule."""
    with pytest.raises(
        ConfigError, match=r"dtype: expected one of \['torch.float32', 'torch.float64'\]"
    ) as info:
        cls(dtype=dtype)
    assert info.value.key == "dtype"
    assert cls(dtype=torch.float32).batch_shape() == torch.Size()  # the floating dtypes are taken


def test_a_subclass_with_derivatives_of_a_wrong_shape_is_named():
    from mann_torch.references import check_derivatives

    class BadRef(mt.Reference):
        def derivatives(self, t, order):
            return torch.zeros(order, dtype=torch.float64)  # order values, not order + 1

    with pytest.raises(
        ShapeError, match=r"BadRef.derivatives\(t, 0\): expected shape \(\*batch, 1\).* got \(0,\)"
    ):
        BadRef()(torch.tensor(0.0))
    with pytest.raises(
        ShapeError, match=r"ref.derivatives\(t, 2\): expected shape \(\*batch, 3\).* got \(2,\)"
    ):
        check_derivatives(BadRef().derivatives(torch.tensor(0.0), 2), 2, "ref")
    with pytest.raises(ShapeError, match="expected a tensor of shape"):
        check_derivatives(0.1, 0)
    # a closed loop asks for its order's derivatives once, when built (was an expand error in the solve)
    with pytest.raises(
        ShapeError, match=r"BadRef.derivatives\(t, 2\): expected shape \(\*batch, 3\).* got \(2,\)"
    ):
        mt.ClosedLoop(mt.paper_plant(), mt.BacksteppingMANN(2), BadRef())


@pytest.mark.parametrize(
    "ref", [mt.Constant(0.1), mt.Sinusoid(), mt.SmoothStep(), mt.Constant(torch.tensor([0.1, 0.2]))]
)
def test_the_library_references_pass_the_shape_check(ref):
    from mann_torch.references import check_derivatives

    times = torch.linspace(0.0, 1.0, 5).view(-1, *(1,) * len(ref.batch_shape()))  # (T, 1, .., 1)
    for t in (torch.tensor(0.3), times):
        for order in (0, 2):
            out = ref.derivatives(t, order)
            assert check_derivatives(out, order) is out
    assert ref(torch.tensor(0.3)).shape == ref.batch_shape()

import pytest
import torch


@pytest.fixture(autouse=True)
def float64_default():
    """Every test runs with float64 as the default dtype, restored afterwards."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


# named tolerances
AUTOGRAD_TOL = 1e-10
BATCH_FIXED_TOL = 1e-12

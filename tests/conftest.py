import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # experiments/ (example plants) importable from tests


@pytest.fixture(autouse=True)
def float64_default():
    """Every test runs with float64 as the default dtype, restored afterwards (and torch's thread count)."""
    old, threads = torch.get_default_dtype(), torch.get_num_threads()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)
    torch.set_num_threads(threads)  # a test may pin the intra-op threads


# named tolerances
AUTOGRAD_TOL = 1e-10
BATCH_FIXED_TOL = 1e-12


@pytest.fixture(params=["cpu", "cuda"])
def device(request):
    """The devices present: the CPU always, a CUDA device where there is one (else skipped, saying why)."""
    if request.param == "cuda" and not torch.cuda.is_available():
        pytest.skip("no CUDA device on this machine")
    return torch.device(request.param)

"""mann_torch: memory-augmented neural-network backstepping adaptive control in PyTorch.

The public API is small and explicit; everything else is private or lives in the
submodules (``mann_torch.network``, ``mann_torch.memory``, ...).
"""

from importlib.metadata import PackageNotFoundError, version

from .changes import Change, ChangeSchedule, paper_scenario
from .closed_loop import ClosedLoop
from .controller import BacksteppingMANN, input_sizes
from .errors import ConfigError, MannError, ShapeError, SimulationError
from .layer import KnownFunction, MemoryAugmentedLayer
from .noise import BandLimitedNoise
from .online import OnlineController
from .plants import PaperPlant, StrictFeedbackPlant, paper_plant
from .references import Constant, Reference, Sinusoid, SmoothStep
from .solve.options import Chunking
from .solve.simulate import simulate
from .solve.trajectory import Trajectory

try:
    __version__ = version("mann_torch")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "BacksteppingMANN",
    "BandLimitedNoise",
    "Change",
    "ChangeSchedule",
    "Chunking",
    "ClosedLoop",
    "ConfigError",
    "Constant",
    "KnownFunction",
    "MannError",
    "MemoryAugmentedLayer",
    "OnlineController",
    "PaperPlant",
    "Reference",
    "ShapeError",
    "SimulationError",
    "Sinusoid",
    "SmoothStep",
    "StrictFeedbackPlant",
    "Trajectory",
    "input_sizes",
    "paper_plant",
    "paper_scenario",
    "simulate",
]

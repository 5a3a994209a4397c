"""Independent NumPy/SciPy oracle of the paper's closed loop (imports only numpy and scipy).

The names below are re-exported lazily from :mod:`mann_torch.oracle.scipy_loop`, so that
``python -m mann_torch.oracle.scipy_loop`` does not import the module twice.
"""

from importlib import import_module

__all__ = [
    "WEIGHT_NAMES",
    "Change",
    "ControllerOutputs",
    "PaperClosedLoop",
    "Scenario",
    "ScipyResult",
    "apply_change",
    "load_weights",
    "scenario_changes",
    "settling_times",
    "simulate_scipy",
    "uniform_weights",
    "weight_shapes",
]


def __getattr__(name):
    if name in __all__:
        return getattr(import_module(".scipy_loop", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)

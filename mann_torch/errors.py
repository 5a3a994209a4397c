"""The exception family of mann_torch.

Every exception raised for a user's mistake or a failed simulation derives from
:class:`MannError` and also from the matching builtin, so ``except ValueError``
keeps working in user code.
"""

from __future__ import annotations

__all__ = ["MannError", "ConfigError", "ShapeError", "SimulationError", "PlantError", "OutputError"]


class MannError(Exception):
    """Base class of all mann_torch errors."""


class ConfigError(MannError, ValueError):
    """A configuration value or keyword argument is invalid.

    Parameters
    ----------
    message:
        What failed, what was expected and what was received.
    key:
        The dotted configuration key or the argument name at fault, if known.
    """

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


class ShapeError(MannError, ValueError):
    """A tensor has the wrong shape (the message quotes expected and received shapes)."""


class SimulationError(MannError, RuntimeError):
    """The closed loop diverged or produced a non-finite state.

    Attributes
    ----------
    t_bad:
        The first output time at which the state was bad (``None`` if the solver
        failed before producing any output in the failing segment; then
        ``t_interval`` brackets the failure).
    component:
        Name of the first bad state component, e.g. ``"x[1]"`` or ``"V_hat_2[3, 0]"``.
    trajectory:
        The partial :class:`~mann_torch.Trajectory` holding everything solved before
        the failure.
    """

    def __init__(self, message: str, *, t_bad=None, component=None, t_interval=None, trajectory=None):
        super().__init__(message)
        self.t_bad = t_bad
        self.component = component
        self.t_interval = t_interval
        self.trajectory = trajectory


class PlantError(MannError, RuntimeError):
    """A plant function (one of a :class:`~mann_torch.StrictFeedbackPlant`'s ``f``, ``g``,
    ``g_bar``) raised or returned something unusable while the closed loop was evaluated.

    Attributes
    ----------
    function:
        The function's name in the plant, e.g. ``"g[1]"`` (0-based, as passed).
    """

    def __init__(self, message: str, *, function: str | None = None):
        super().__init__(message)
        self.function = function


class OutputError(MannError, OSError):
    """A run's output could not be written (disk full, a file size limit, permissions).

    The message names the file; what was written before it is complete.
    """

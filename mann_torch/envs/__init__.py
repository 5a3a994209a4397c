"""Gymnasium environments (the optional ``[gym]`` extra: ``pip install -e '.[gym]'``).

:class:`StrictFeedbackEnv` is loaded on first use, so ``import mann_torch`` (and this package)
work without gymnasium; using the environment without it raises an :class:`ImportError` that
says how to install it.

Importing this package registers the environment with gymnasium (where gymnasium is installed):
``gymnasium.make(ENV_ID, ...)`` after ``import mann_torch.envs``, or in one string
``gymnasium.make("mann_torch.envs:" + ENV_ID, ...)``.
"""

from importlib import import_module

__all__ = ["StrictFeedbackEnv", "GYM_INSTALL_HINT", "ENV_ID", "register"]

#: The id under which the environment is registered with gymnasium:
#: ``gymnasium.make(ENV_ID, plant=..., changes=..., dt=...)``.
ENV_ID = "mann_torch/StrictFeedback-v0"

#: The registration's episode length in steps: the default episode (``t_end = 30`` s at ``dt = 1`` ms).
#: The environment truncates at its own ``t_end``; with another ``dt`` or ``t_end`` pass
#: ``max_episode_steps=round(t_end / dt)`` to ``gymnasium.make`` (or ``-1`` for no time-limit wrapper).
MAX_EPISODE_STEPS = 30_000

#: How to install the optional dependency (quoted in the error raised without it).
GYM_INSTALL_HINT = "pip install -e '.[gym]' (from a source checkout) or pip install 'mann_torch[gym]'"


def __getattr__(name):
    if name == "StrictFeedbackEnv":
        try:
            import_module("gymnasium")
        except ImportError as exc:
            raise ImportError(
                "mann_torch.envs.StrictFeedbackEnv needs gymnasium, which is not installed: "
                + GYM_INSTALL_HINT
            ) from exc
        return import_module(".strict_feedback", __name__).StrictFeedbackEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def register() -> bool:
    """Register :data:`ENV_ID` with gymnasium (once); ``False`` if gymnasium is not installed."""
    try:
        gym = import_module("gymnasium")
    except ImportError:
        return False
    if ENV_ID not in gym.registry:
        gym.register(
            ENV_ID,
            entry_point=f"{__name__}.strict_feedback:StrictFeedbackEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
        )
    return True


register()


def __dir__():
    return sorted(list(globals()) + __all__)

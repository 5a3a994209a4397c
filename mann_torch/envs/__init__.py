"""Gymnasium environments (the optional ``[gym]`` extra: ``pip install -e '.[gym]'``).

:class:`StrictFeedbackEnv` is loaded on first use, so ``import mann_torch`` (and this package)
work without gymnasium; using the environment without it raises an :class:`ImportError` that
says how to install it.
"""

from importlib import import_module

__all__ = ["StrictFeedbackEnv", "GYM_INSTALL_HINT"]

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


def __dir__():
    return sorted(list(globals()) + __all__)

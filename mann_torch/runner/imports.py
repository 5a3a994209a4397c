r"""Which plant factories a config may name, and how one is imported and called (the trust model).

A config's ``plant: {factory: "module:function", params: {...}}`` runs code: importing the module
executes its top level and calling the function executes the function. A factory is therefore as
trusted as a Python script. The rules, decided by the command line or the calling code and never
by the config itself (a config that could widen them could authorise its own code):

1. **Where the module may come from.** Its top-level package must lie in the config's folder or
   the working directory (found by :class:`importlib.machinery.PathFinder` without importing
   anything), or be ``mann_torch``. Anything else -- the standard library, an installed package --
   needs ``--allow-import PACKAGE`` (``allow_import=("PACKAGE",)`` from Python), which trusts
   ``PACKAGE`` and its submodules. ``factory: "os:system"`` is refused before ``os`` is imported.
2. **What may be called.** A public (no leading ``_``) Python function, or a subclass of
   :class:`~mann_torch.StrictFeedbackPlant`, *defined in that module* (its ``__module__``): a name
   the module merely imported (``from os import system``) resolves to an object defined elsewhere
   and is refused, as are builtins, classes of other kinds and other callables. A function from a
   package trusted by name (``--allow-import``, ``mann_torch``) must also declare that it returns a
   plant (``-> StrictFeedbackPlant`` or a subclass): trusting a package to be imported is not
   trusting each of its functions to be a plant factory (``subprocess:call`` is refused).
3. **How it is called.** ``plant.params`` must bind to the function's signature before the call
   (a ``plant.params`` error names the parameter, and nothing runs); whatever the call raises is
   reported as a ``plant.factory`` error; the result must be a ``StrictFeedbackPlant``.

This follows the two models the best-known runners use: Hydra's ``instantiate`` treats configs
as trusted code and restricts ``_target_`` to module patterns that trusted application code lists
(checking the resolved object's own module, not the string, against aliases); safe-control-gym
names only entry points that its package code registered. Here the folder of the config and
the working directory play the part of the application's own package.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import inspect
import sys
import typing
from collections.abc import Callable, Iterable
from pathlib import Path

from ..errors import ConfigError, MannError
from ..plants import StrictFeedbackPlant

__all__ = ["import_factory", "call_factory", "TRUSTED_PACKAGES"]

#: Packages whose factories need no ``--allow-import`` (this package's own plants).
TRUSTED_PACKAGES = ("mann_torch",)

KEY = "plant.factory"


def _covered(module: str, prefixes: Iterable[str]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _inside(path: str | None, folders: list[Path]) -> bool:
    if not path:
        return False
    p = Path(path).resolve()
    return any(p == f or f in p.parents for f in folders)


def _where(top: str, folders: list[Path]) -> str | None:
    """The file or folder the top-level package ``top`` would be imported from, searching only
    ``folders`` (nothing is imported), or ``None``."""
    spec = importlib.machinery.PathFinder.find_spec(top, [str(f) for f in folders])
    if spec is None:
        return None
    if spec.origin not in (None, "namespace"):
        return spec.origin
    locations = list(spec.submodule_search_locations or [])
    return locations[0] if locations else None


def import_factory(factory: str, folders: Iterable[str | Path], allow_import: Iterable[str] = ()) -> Callable:
    """Import ``module:function`` under the rules of the module docstring and return the callable.

    Parameters
    ----------
    factory:
        ``"module:function"`` (the config's ``plant.factory``).
    folders:
        Folders whose modules are trusted like the config itself: the config's folder and the
        working directory. They are searched first (before ``sys.path``).
    allow_import:
        Further trusted packages (``--allow-import``): each trusts itself and its submodules.

    Raises
    ------
    ConfigError
        (key ``plant.factory``) when the module lies outside the trusted places, cannot be
        imported (missing, a syntax error, an exception at import), lacks the name, or the name
        is not a public function or ``StrictFeedbackPlant`` subclass defined in that module.
    """
    mod_name, _, fn_name = factory.partition(":")
    top = mod_name.split(".")[0]
    dirs = list(dict.fromkeys(Path(f).resolve() for f in folders))
    allowed = tuple(TRUSTED_PACKAGES) + tuple(allow_import)
    by_name = _covered(mod_name, allowed)
    if not by_name:
        loaded = sys.modules.get(top)
        origin = getattr(loaded, "__file__", None) if loaded is not None else _where(top, dirs)
        if loaded is not None and origin is None:
            paths = list(getattr(loaded, "__path__", []) or [])
            origin = paths[0] if paths else None
        if not _inside(origin, dirs):
            places = ", ".join(str(d) for d in dirs) or "(none)"
            if origin is None:
                spec = importlib.machinery.PathFinder.find_spec(top)  # sys.path; imports nothing
                origin = spec.origin if spec is not None else None
            if origin is None and top not in sys.builtin_module_names:
                raise ConfigError(
                    f"{KEY}: could not import {factory!r}: no module {top!r} in the config's folder, the "
                    f"working directory ({places}) or on sys.path",
                    key=KEY,
                )
            raise ConfigError(
                f"{KEY}: module {mod_name!r} is not in the config's folder or the working directory "
                f"({places}) but in {origin or 'the interpreter'}; a factory runs code, so a module from "
                f"elsewhere needs --allow-import {top}",
                key=KEY,
            )
    extra = [str(d) for d in dirs if str(d) not in sys.path]
    sys.path[:0] = extra
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"{KEY}: could not import {factory!r} ({exc})", key=KEY) from None
    except SyntaxError as exc:
        where = f"{Path(exc.filename).name}, line {exc.lineno}" if exc.filename else "?"
        raise ConfigError(
            f"{KEY}: could not import {mod_name!r}: syntax error in {where}: {exc.msg}", key=KEY
        ) from None
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # the module's own code failed while being imported (sys.exit() too)
        raise ConfigError(
            f"{KEY}: importing {mod_name!r} raised {type(exc).__name__}: {exc}", key=KEY
        ) from None
    finally:
        for p in extra:
            sys.path.remove(p)
    if fn_name.startswith("_"):
        raise ConfigError(f"{KEY}: {factory!r} names a private name; a factory is public", key=KEY)
    try:
        fn = getattr(module, fn_name)
    except AttributeError:
        raise ConfigError(f"{KEY}: module {mod_name!r} has no attribute {fn_name!r}", key=KEY) from None
    is_plant_class = inspect.isclass(fn) and issubclass(fn, StrictFeedbackPlant)
    if not (inspect.isfunction(fn) or is_plant_class):
        raise ConfigError(
            f"{KEY}: expected {factory!r} to be a Python function or a StrictFeedbackPlant subclass, "
            f"got {type(fn).__name__}; only plant factories are called",
            key=KEY,
        )
    if getattr(fn, "__module__", None) != module.__name__:
        raise ConfigError(
            f"{KEY}: {factory!r} is {fn.__module__}.{fn.__qualname__}, defined in another module; name it "
            f"where it is defined (only what a module defines is called)",
            key=KEY,
        )
    if by_name and not is_plant_class and not _returns_plant(fn):
        raise ConfigError(
            f"{KEY}: {factory!r} comes from a package trusted by name ({top}) and does not declare that it "
            "returns a plant; only functions annotated -> StrictFeedbackPlant (or a subclass) are called "
            "from there",
            key=KEY,
        )
    return fn


def _returns_plant(fn: Callable) -> bool:
    """Whether ``fn``'s return annotation is :class:`~mann_torch.StrictFeedbackPlant` or a subclass
    (resolved in ``fn``'s module, as :func:`typing.get_type_hints` does; unresolvable: no)."""
    try:
        ret = typing.get_type_hints(fn).get("return")
    except Exception:
        return False
    return inspect.isclass(ret) and issubclass(ret, StrictFeedbackPlant)


def call_factory(fn: Callable, factory: str, params: dict) -> StrictFeedbackPlant:
    """``fn(**params)``, with ``params`` bound to ``fn``'s signature first.

    Raises
    ------
    ConfigError
        ``plant.params`` when the parameters do not fit the signature (``fn`` is not called);
        ``plant.factory`` when the call raises or returns something other than a
        :class:`~mann_torch.StrictFeedbackPlant`.
    """
    try:
        signature = inspect.signature(fn)
    except ValueError:  # no signature to check against: the call decides
        signature = None
    try:
        if signature is not None:
            signature.bind(**params)
    except TypeError as exc:
        raise ConfigError(
            f"plant.params: {factory} does not take the parameters {sorted(params)}: {exc}",
            key="plant.params",
        ) from None
    try:
        plant = fn(**params)
    except KeyboardInterrupt:
        raise
    except MannError as exc:  # the plant it built failed its construction check
        raise ConfigError(f"{KEY}: {factory}: {exc}", key=KEY) from None
    except BaseException as exc:  # the user's code: any failure is the factory's, sys.exit() included
        raise ConfigError(
            f"{KEY}: {factory}(**plant.params) raised {type(exc).__name__}: {exc}", key=KEY
        ) from None
    if not isinstance(plant, StrictFeedbackPlant):
        raise ConfigError(
            f"{KEY}: expected {factory} to return a StrictFeedbackPlant, got {type(plant).__name__}", key=KEY
        )
    return plant

"""Optimisers from outside mjadapt: entry points and ``module.path:Class``.

A package registers optimisers in the entry-point group :data:`GROUP`
(``[project.entry-points."mjadapt.optimisers"] my-opt = "mypkg.opt:MyOptimiser"``),
or a spec names the class directly (``--method mypkg.opt:MyOptimiser@10+cmp``). Either
way the class goes through the same :class:`~mjadapt.methods.MethodSpec` / ``Method``
path as a built-in, so ``@H`` and ``+cmp`` compose with it the same way.

A plug-in is checked once, when a spec names it (:func:`load`): it must import, be a
subclass of :class:`~mjadapt.adapters.base.Optimiser` that implements ``propose(step,
objective)``, take ``(context, horizon)`` in its constructor, and declare class attributes
of the right kinds. Every failure is one :class:`~mjadapt.schema.TaskError` line naming the
plug-in. What it does at run time is the episode loop's business: an exception or a
non-finite action there is a counted fallback to pi* (``fallback_reasons``).

Names: an entry point's name is a method name like a built-in's (lower case, digits,
``_ . = -``; it may not shadow a built-in id). A ``module.path:Class`` spec keeps its text
as given in metrics and tables; method names never become file or folder names (runs and
bench folders are named by task, variant and seed), and recordings escape them.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import inspect
import re

from mjadapt.adapters.base import Optimiser
from mjadapt.cache import one_line
from mjadapt.schema import IMPORT_PATH, TaskError

GROUP = "mjadapt.optimisers"
#: What an entry point may be called: a built-in-like id (no '@' or '+': the spec suffixes).
ENTRY_NAME = re.compile(r"[a-z0-9][a-z0-9_.=-]{0,99}")
MODELS = ("mu", "deep", "sim", None)
BOOLEAN_ATTRIBUTES = ("sequence", "comparable", "rate_penalty", "timed", "needs_surrogates", "needs_env")


def is_import_path(name: str) -> bool:
    return bool(IMPORT_PATH.fullmatch(name))


@functools.lru_cache(maxsize=1)
def entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    """The group's entry points by name (first of duplicate names), read once per process:
    scanning the installed distributions takes ~15 ms and specs are looked up often."""
    found: dict[str, importlib.metadata.EntryPoint] = {}
    for ep in importlib.metadata.entry_points(group=GROUP):
        found.setdefault(ep.name, ep)
    return found


def is_plugin(name: str) -> bool:
    """Whether a spec's optimiser part names a plug-in (an import path or an entry point)."""
    return is_import_path(name) or name in entry_points()


def origin(ep: importlib.metadata.EntryPoint) -> str:
    """Where an entry point comes from: ``dist version (module:Class)``."""
    dist = getattr(ep, "dist", None)
    name = f"{dist.name} {dist.version}" if dist is not None else "unknown distribution"
    return f"{name} ({ep.value})"


@functools.lru_cache(maxsize=None)
def load(name: str, builtins: tuple[str, ...] = ()) -> type[Optimiser]:
    """The checked class of plug-in ``name``; one-line TaskError naming it otherwise.

    ``builtins``: the built-in ids (an entry point may not shadow one). Cached per name:
    a plug-in is imported and checked once per process."""
    if is_import_path(name):
        module, _, attr = name.partition(":")
        where = f"optimiser plug-in {name!r}"
    else:
        ep = entry_points().get(name)
        if ep is None:
            raise TaskError(f"unknown optimiser {name!r}")
        where = f"optimiser plug-in {name!r} (entry point of {origin(ep)})"
        if name in builtins:
            raise TaskError(f"{where}: shadows the built-in optimiser {name!r}; rename the entry point")
        if not ENTRY_NAME.fullmatch(name):
            raise TaskError(f"{where}: not a valid method name (lower-case letters, digits and _ . = -)")
        if not is_import_path(ep.value):
            raise TaskError(f"{where}: the entry point must name a class as 'module.path:Class', "
                            f"not {ep.value!r}")
        module, _, attr = ep.value.partition(":")
    try:
        obj = importlib.import_module(module)
    except Exception as err:  # noqa: BLE001 - any import-time failure is the plug-in's, in one line
        raise TaskError(f"{where} does not import: {err.__class__.__name__}: {one_line(err)}") from None
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError:
        raise TaskError(f"{where}: module {module!r} has no {attr!r}") from None
    check(obj, where)
    return obj


def check(cls, where: str) -> None:
    """What the spec parser and the method path rely on (module doc); one-line TaskError."""
    if not (inspect.isclass(cls) and issubclass(cls, Optimiser)):
        raise TaskError(f"{where}: {getattr(cls, '__qualname__', cls)!r} is not a subclass of "
                        f"mjadapt.adapters.Optimiser")
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise TaskError(f"{where}: {cls.__qualname__} does not implement {missing}")
    _check_signature(cls.propose, ("step", "objective"), f"{where}: {cls.__qualname__}.propose")
    _check_signature(cls.__init__, ("context", "horizon"), f"{where}: {cls.__qualname__}.__init__")
    if cls.model not in MODELS:
        raise TaskError(f"{where}: class attribute model = {cls.model!r} (one of {', '.join(map(repr, MODELS))})")
    mh = cls.max_horizon
    if mh is not None and (isinstance(mh, bool) or not isinstance(mh, int) or mh < 1):
        raise TaskError(f"{where}: class attribute max_horizon = {mh!r} (an integer >= 1, or None)")
    for attr in BOOLEAN_ATTRIBUTES:
        if not isinstance(getattr(cls, attr), bool):
            raise TaskError(f"{where}: class attribute {attr} = {getattr(cls, attr)!r} (True or False)")
    if cls.budget_from is not None:
        raise TaskError(f"{where}: class attribute budget_from = {cls.budget_from!r}: only built-in "
                        f"optimisers take a measured budget (leave it None)")
    if cls.needs_env and cls.model != "sim":
        raise TaskError(f"{where}: needs_env = True reads the live MuJoCo model: declare model = 'sim'")


def _check_signature(fn, names: tuple[str, ...], where: str) -> None:
    """``fn`` (unbound, self first) can be called with ``names`` positionally and nothing else."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return   # a builtin or C-level callable: nothing to check
    params = list(sig.parameters.values())[1:]   # drop self
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if any(p.kind == p.VAR_POSITIONAL for p in params):
        return
    required = [p for p in params if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY,
                                                                        p.POSITIONAL_OR_KEYWORD,
                                                                        p.KEYWORD_ONLY)]
    if len(positional) < len(names) or len(required) > len(names):
        shown = ", ".join(["self", *names])
        raise TaskError(f"{where}{sig} does not match ({shown})")


__all__ = ["GROUP", "entry_points", "is_plugin", "is_import_path", "load", "check", "origin"]

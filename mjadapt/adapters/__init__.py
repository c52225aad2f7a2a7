"""Optimiser registry: id -> class (one file per optimiser).

A *method* is a spec ``OPTIMISER[@H][~online][+cmp][+safe]`` composed in ``mjadapt.methods``
(which imports this package, never the other way round); this table lists only
the built-in optimisers. Adding one is one file plus one line here (and a :data:`TRAITS`
row if its class attributes differ from Optimiser's: specs are checked from it); an optimiser
outside mjadapt is a plug-in (:mod:`mjadapt.adapters.plugins`: an entry point, or
``module.path:Class`` in the spec), looked up by the same :func:`optimiser_class`.
"""

from __future__ import annotations

import importlib
from types import SimpleNamespace

from mjadapt.adapters import plugins
from mjadapt.adapters.base import Context, Decision, Objective, Optimiser, StepInput
from mjadapt.schema import TaskError

# id -> "module:Class", in table order (the tables' and the default roster's order).
OPTIMISERS = {
    "none": "none:NoAdaptation",
    "paper-sdp": "paper_sdp:PaperSdpAdapter",
    "lifted-sdp": "lifted_sdp:LiftedSdpAdapter",
    "lifted-sdp-seq": "lifted_sdp:LiftedSdpSeqAdapter",
    "pso": "pso:PsoAdapter",
    "pso-deep": "pso:PsoDeepAdapter",
    "pso-p95": "pso:PsoMeasuredBudgetAdapter",
    "grid": "grid:GridAdapter",
    "cem": "planners:CemPlanner",
    "cem-deep": "planners:CemDeepPlanner",
    "mppi": "planners:MppiPlanner",
    "mppi-deep": "planners:MppiDeepPlanner",
    "icem": "planners:IcemPlanner",
    "smppi": "planners:SmoothMppiPlanner",
    "sim-oracle": "sim_oracle:SimOracleAdapter",
}

#: What the spec parser, the roster and ``list --methods`` read of a built-in optimiser: its class
#: attributes that differ from :class:`Optimiser`'s, so that a spec is checked without importing
#: the adapter modules (torch, cvxpy). A test keeps each row equal to its class.
TRAITS = {
    "none": {"model": None, "max_horizon": 1, "comparable": False, "needs_surrogates": False},
    "lifted-sdp-seq": {"sequence": True},
    "pso-deep": {"model": "deep"},
    "pso-p95": {"budget_from": "paper-sdp"},
    "cem": {"sequence": True},
    "cem-deep": {"model": "deep", "sequence": True},
    "mppi": {"sequence": True},
    "mppi-deep": {"model": "deep", "sequence": True},
    "icem": {"sequence": True},
    "smppi": {"sequence": True},
    "sim-oracle": {"model": "sim", "needs_surrogates": False},
}
#: The class attributes :data:`TRAITS` stands for.
TRAIT_NAMES = ("model", "max_horizon", "sequence", "comparable", "needs_surrogates", "budget_from")


def optimiser_traits(name: str):
    """What a spec may ask of optimiser ``name`` (:data:`TRAIT_NAMES` as attributes): a built-in's
    from :data:`TRAITS` without importing it, a plug-in's class (imported and checked)."""
    if name not in OPTIMISERS:
        return optimiser_class(name)
    return SimpleNamespace(**{**{a: getattr(Optimiser, a) for a in TRAIT_NAMES}, **TRAITS.get(name, {})})


def optimiser_class(name: str) -> type[Optimiser]:
    """The class of a built-in optimiser or a plug-in; its module is imported on first use,
    so a run imports only the optimisers it names (and a broken one fails only its specs).
    A plug-in that does not import or check is a one-line TaskError naming it."""
    if name not in OPTIMISERS:
        if plugins.is_plugin(name):
            return plugins.load(name, tuple(OPTIMISERS))
        raise KeyError(f"unknown optimiser {name!r} (known: {', '.join(OPTIMISERS)})")
    module, cls = OPTIMISERS[name].split(":")
    return getattr(importlib.import_module(f"mjadapt.adapters.{module}"), cls)


def catalogue() -> list[dict]:
    """Every optimiser a spec may name, built-ins first (table order), then the installed
    entry points, each loaded and checked: {name, kind, source, honours | error}."""
    rows = []
    for name, where in OPTIMISERS.items():
        rows.append({"name": name, "kind": "built-in", "source": f"mjadapt.adapters.{where}",
                     "honours": honours(optimiser_traits(name))})
    for name, ep in plugins.entry_points().items():
        row = {"name": name, "kind": "plug-in", "source": f"entry point {plugins.origin(ep)}"}
        try:
            row["honours"] = honours(plugins.load(name, tuple(OPTIMISERS)))
        except TaskError as err:
            row["error"] = str(err)
        rows.append(row)
    return rows


def honours(cls) -> str:
    """What an optimiser's spec may add: its model, the horizons, +cmp (of a class or its traits)."""
    h = "@1 only" if cls.max_horizon == 1 else ("@H any" if cls.max_horizon is None else f"@H <= {cls.max_horizon}")
    kind = " (action sequence)" if cls.sequence and cls.max_horizon != 1 else ""
    return f"model {cls.model or '-'}, {h}{kind}, {'+cmp' if cls.comparable else 'no +cmp'}"


__all__ = ["Optimiser", "Objective", "Context", "Decision", "StepInput", "OPTIMISERS", "TRAITS",
           "TRAIT_NAMES", "optimiser_traits", "optimiser_class", "catalogue", "honours", "plugins"]

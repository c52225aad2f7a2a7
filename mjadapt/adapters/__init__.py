"""Optimiser registry: id -> class (one file per optimiser).

A *method* is a spec ``OPTIMISER[@H][~online][+cmp][+safe]`` composed in ``mjadapt.methods``
(which imports this package, never the other way round); this table lists only
the built-in optimisers. Adding one is one file plus one line here; an optimiser
outside mjadapt is a plug-in (:mod:`mjadapt.adapters.plugins`: an entry point, or
``module.path:Class`` in the spec), looked up by the same :func:`optimiser_class`.
"""

from __future__ import annotations

import importlib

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
                     "honours": honours(optimiser_class(name))})
    for name, ep in plugins.entry_points().items():
        row = {"name": name, "kind": "plug-in", "source": f"entry point {plugins.origin(ep)}"}
        try:
            row["honours"] = honours(plugins.load(name, tuple(OPTIMISERS)))
        except TaskError as err:
            row["error"] = str(err)
        rows.append(row)
    return rows


def honours(cls: type[Optimiser]) -> str:
    """What an optimiser's spec may add: its model, the horizons, +cmp."""
    h = "@1 only" if cls.max_horizon == 1 else ("@H any" if cls.max_horizon is None else f"@H <= {cls.max_horizon}")
    kind = " (action sequence)" if cls.sequence and cls.max_horizon != 1 else ""
    return f"model {cls.model or '-'}, {h}{kind}, {'+cmp' if cls.comparable else 'no +cmp'}"


__all__ = ["Optimiser", "Objective", "Context", "Decision", "StepInput", "OPTIMISERS",
           "optimiser_class", "catalogue", "honours", "plugins"]

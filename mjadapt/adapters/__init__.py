"""Optimiser registry: id -> class (one file per optimiser).

A *method* is a spec ``OPTIMISER[@H][~online][+cmp]`` composed in ``mjadapt.methods``
(which imports this package, never the other way round); this table lists only
the optimisers. Adding one is one file plus one line here.
"""

from __future__ import annotations

import importlib

from mjadapt.adapters.base import Context, Decision, Objective, Optimiser, StepInput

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
    "sim-oracle": "sim_oracle:SimOracleAdapter",
}


def optimiser_class(name: str) -> type[Optimiser]:
    """The class of a registered optimiser; its module is imported on first use, so a
    run imports only the optimisers it names (and a broken one fails only its specs)."""
    if name not in OPTIMISERS:
        raise KeyError(f"unknown optimiser {name!r} (known: {', '.join(OPTIMISERS)})")
    module, cls = OPTIMISERS[name].split(":")
    return getattr(importlib.import_module(f"mjadapt.adapters.{module}"), cls)


__all__ = ["Optimiser", "Objective", "Context", "Decision", "StepInput", "OPTIMISERS",
           "optimiser_class"]

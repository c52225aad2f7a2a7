"""Optimiser registry: id -> class (one file per optimiser).

A *method* is a spec ``OPTIMISER[@H][+cmp]`` composed in ``mjadapt.methods``;
this table lists only the optimisers. Adding one is one file plus one line here.
"""

from __future__ import annotations

import importlib

from mjadapt.adapters.base import Adapter, Context, Decision, Objective, Optimiser, StepInput

# id -> "module:Class", in table order.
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
METHODS = OPTIMISERS   # the old name (registry order is the tables' order)


def optimiser_class(name: str) -> type[Optimiser]:
    if name not in OPTIMISERS:
        raise KeyError(f"unknown optimiser {name!r} (known: {', '.join(OPTIMISERS)})")
    module, cls = OPTIMISERS[name].split(":")
    return getattr(importlib.import_module(f"mjadapt.adapters.{module}"), cls)


def adapter_class(spec: str) -> type[Optimiser]:
    """The optimiser class of a method spec (raises TaskError for a bad spec)."""
    from mjadapt.methods import parse_spec

    return optimiser_class(parse_spec(spec).optimiser)


def available_methods(task=None) -> list[str]:
    """The default (factorial) roster of method specs."""
    from mjadapt.methods import default_roster

    return default_roster(task)


__all__ = ["Adapter", "Optimiser", "Objective", "Context", "Decision", "StepInput", "OPTIMISERS",
           "METHODS", "optimiser_class", "adapter_class", "available_methods"]

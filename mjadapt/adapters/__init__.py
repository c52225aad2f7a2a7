"""Adapter registry: method id -> class (one file per method)."""

from __future__ import annotations

import importlib
import importlib.util

from mjadapt.adapters.base import Adapter, Context, Decision, StepInput

# id -> "module:Class"; adding a method is one file plus one line here.
METHODS = {
    "none": "none:NoAdaptation",
    "paper-sdp": "paper_sdp:PaperSdpAdapter",
    "lifted-sdp": "lifted_sdp:LiftedSdpAdapter",
    "pso": "pso:PsoAdapter",
    "pso-deep": "pso:PsoDeepAdapter",
    "pso-p95": "pso:PsoMeasuredBudgetAdapter",
    "grid": "grid:GridAdapter",
    "sim-oracle": "sim_oracle:SimOracleAdapter",
    "grid-lookahead": "grid:GridLookaheadAdapter",
    "sim-oracle-lookahead": "sim_oracle:SimOracleLookaheadAdapter",
}


def available_methods() -> list[str]:
    """Registered methods whose module exists in this checkout."""
    out = []
    for mid, target in METHODS.items():
        module = target.split(":")[0]
        if importlib.util.find_spec(f"mjadapt.adapters.{module}") is not None:
            out.append(mid)
    return out


def adapter_class(method: str) -> type[Adapter]:
    if method not in METHODS:
        raise KeyError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
    module, cls = METHODS[method].split(":")
    return getattr(importlib.import_module(f"mjadapt.adapters.{module}"), cls)


__all__ = ["Adapter", "Context", "Decision", "StepInput", "METHODS", "adapter_class", "available_methods"]

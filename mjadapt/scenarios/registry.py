"""The scenario registry: a task file's ``scenario`` -> its module, checked once.

A ``scenario`` is a built-in id (:data:`SCENARIOS`) or the dotted path of any importable
module that defines :data:`REQUIRED` (``scenario = "mypkg.toy_scenario"``). Light on
purpose (no torch, no MuJoCo): the task loader and the environments both look it up; the
loader reads a built-in scenario through :func:`scenario_tables` (its light module).
"""

from __future__ import annotations

import importlib
import weakref
from types import ModuleType
from mjadapt.cache import one_line
from mjadapt.schema import TaskError

#: Built-in scenario ids and their modules.
SCENARIOS = {"car": "mjadapt.scenarios.car", "linear-car": "mjadapt.scenarios.linear_car",
             "cruise": "mjadapt.scenarios.cruise"}
#: What every scenario module defines: the state layout, the three parameter tables of a
#: task file, the analytic training model and its cost, the MuJoCo model and its dm_control task.
REQUIRED = ("STATE_NAMES", "TrainingParams", "DeploymentParams", "ObjectiveParams", "TrainingModel",
            "policy_cost", "make_physics", "DeploymentTask")
#: Built-in scenarios' light modules of the task-file contract (:data:`TABLES`; no torch, no
#: MuJoCo): what the task loader reads, so that ``list``, ``describe`` and a bad ``--set`` answer
#: before the models load. Each scenario module re-exports its own.
TABLE_MODULES = {"car": "mjadapt.scenarios.car_params", "linear-car": "mjadapt.scenarios.linear_car_params",
                 "cruise": "mjadapt.scenarios.cruise_params"}
#: What the task loader reads of a scenario (beside the optional PATH_INDICES and safety_road).
TABLES = ("STATE_NAMES", "TrainingParams", "DeploymentParams", "ObjectiveParams")
ENVIRONMENTS = ("deployment", "training")
_KNOWN = f"known: {', '.join(SCENARIOS)}; or the dotted path of a scenario module"
#: Modules already checked for REQUIRED (the environments look their scenario up every step).
_COMPLETE: weakref.WeakSet[ModuleType] = weakref.WeakSet()


def scenario_module(name: str) -> ModuleType:
    """The module of scenario ``name`` (a built-in id or a module path); one-line TaskError
    if it does not import or lacks a :data:`REQUIRED` name."""
    path = SCENARIOS.get(name) if isinstance(name, str) else None
    if path is None:
        if not isinstance(name, str) or not all(part.isidentifier() for part in name.split(".")):
            raise TaskError(f"unknown scenario ({_KNOWN})")
        path = name
    try:
        module = importlib.import_module(path)
    except (ImportError, SyntaxError) as err:
        if isinstance(err, ModuleNotFoundError) and (err.name == path or path.startswith(f"{err.name}.")):
            raise TaskError(f"unknown scenario ({_KNOWN}; no module {err.name!r} is importable)") from None
        raise TaskError(f"scenario module {path!r} does not import: "
                        f"{err.__class__.__name__}: {one_line(err)}") from None
    if module not in _COMPLETE:
        missing = [n for n in REQUIRED if not hasattr(module, n)]
        if missing:
            raise TaskError(f"scenario module {path!r} lacks {', '.join(missing)} "
                            f"(a scenario module defines {', '.join(REQUIRED)})")
        _COMPLETE.add(module)
    return module


def scenario_tables(name: str) -> ModuleType:
    """What the task loader reads of scenario ``name`` (:data:`TABLES`): a built-in's light
    module (:data:`TABLE_MODULES`), else the scenario module itself, checked whole as always."""
    path = TABLE_MODULES.get(name) if isinstance(name, str) else None
    return importlib.import_module(path) if path is not None else scenario_module(name)


def module_name(name: str) -> str:
    """The last part of scenario ``name``'s module path (``linear_car``), as messages name it."""
    return SCENARIOS.get(name, name).rsplit(".", 1)[-1]

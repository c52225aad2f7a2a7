"""Tasks: the task files (``tasks/*.toml``) loaded into frozen, validated dataclasses.

The package follows the task's seams: :mod:`~mjadapt.tasks.specs` (the generic tables:
episode, policy, surrogates, adapters, bench), :mod:`~mjadapt.tasks.model` (a loaded
:class:`Task`, its variants and its fingerprint), :mod:`~mjadapt.tasks.files` (the task
search path and the MJCF rule) and :mod:`~mjadapt.tasks.loader` (reading and validating
a file), :mod:`~mjadapt.tasks.physics` (physics-feasible deployment values) and
:mod:`~mjadapt.tasks.mjcf_check` (the model file checked at the door). Where the
built-in files live is :mod:`mjadapt.paths`.
"""

from mjadapt.tasks.files import (TASK_PATH_VAR, find_task_file, is_task_path, resolve_mjcf, task_files, task_ids,
                                 task_path)
from mjadapt.tasks.loader import load_task, load_task_file
from mjadapt.tasks.mjcf_check import check_model
from mjadapt.tasks.model import DEFAULT_VARIANT, OVERRIDE_SEP, ShiftMap, Task, Variant
from mjadapt.tasks.specs import (MAX_SEED, MAX_STEPS, AdapterSpec, BenchSpec, EpisodeSpec, PolicySpec,
                                 SurrogateSpec)

__all__ = ["load_task", "load_task_file", "check_model", "task_ids", "task_files", "task_path", "is_task_path",
           "resolve_mjcf", "find_task_file", "TASK_PATH_VAR", "Task", "Variant", "ShiftMap", "DEFAULT_VARIANT",
           "OVERRIDE_SEP",
           "EpisodeSpec", "PolicySpec", "SurrogateSpec", "AdapterSpec", "BenchSpec", "MAX_STEPS", "MAX_SEED"]

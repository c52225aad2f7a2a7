"""The artifacts shipped in the package must match the task files they were trained from.

If this fails after editing a task file, retrain and ship:
``mjadapt train TASK --force --ship``."""

from __future__ import annotations

import pytest

from mjadapt import cache, policy, surrogates
from mjadapt.safety import tubes as tubes_mod
from mjadapt.tasks import DEFAULT_VARIANT, load_task, task_ids


@pytest.mark.parametrize("task_id", [t for t in task_ids() if t in ("car", "linear-car", "cruise")])
def test_shipped_artifacts_match_their_task_file(task_id):
    task = load_task(task_id)
    pol = cache.shipped_path("policy", task.id, "training")
    assert cache.load(pol, policy.policy_key(task)) is not None, \
        f"{pol} is missing or stale for tasks/{task_id}.toml: run `mjadapt train {task_id} --force --ship`"
    sur = cache.shipped_path("surrogates", task.id, DEFAULT_VARIANT)
    assert cache.load(sur, surrogates.surrogate_key(task, DEFAULT_VARIANT)) is not None, \
        f"{sur} is missing or stale for tasks/{task_id}.toml: run `mjadapt train {task_id} --force --ship`"
    tubes = cache.shipped_path(tubes_mod.KIND, task.id, DEFAULT_VARIANT)
    key = tubes_mod.tube_key(task, surrogates.surrogate_key(task, DEFAULT_VARIANT))
    assert cache.load(tubes, key) is not None, \
        f"{tubes} is missing or stale for tasks/{task_id}.toml: run `mjadapt train {task_id} --ship`"

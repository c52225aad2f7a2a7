"""``mjadapt train``: pi* and the three surrogates of a variant, and their report.

Artifacts are cached (keyed by a hash of what they depend on); ``--force``
retrains, ``--ship`` copies the result into the package's ``artifacts/`` so a
fresh install starts without training.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from mjadapt import cache
from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.schema import TaskError
from mjadapt.tasks import load_task
from mjadapt.threads import pinned


def train(task_id: str, variant: str | None = None, out: Path | None = None, force: bool = False,
          progress: bool = True, ship: bool = False, policy=None) -> tuple[Path, dict]:
    """Train (or load) pi* and the variant's surrogates; writes ``train_report.json`` into
    ``out`` (default ``./runs/train-<task>-<variant>``). ``variant`` may be derived (``--set``).
    policy: a user's pi* (``--policy``): the surrogates are trained for it (cached per policy)."""
    with pinned():
        return _train(task_id, variant, out, force, progress, ship, policy)


def _train(task_id, variant, out, force, progress, ship, policy=None) -> tuple[Path, dict]:
    task = load_task(task_id)
    v = task.variant(variant)
    if ship and policy is not None:
        raise TaskError("--ship copies mjadapt's own pi* and surrogates into the package; not with --policy")
    t0 = time.perf_counter()
    pi = policy_mod.load(task, policy, progress=progress, force=force)
    sur = sur_mod.load_or_train(task, v.name, pi, progress=progress, force=force)
    report = sur_mod.train_report(task, v.name, pi, sur)
    report["task"], report["variant"] = task.id, v.name
    report["wall_s"] = time.perf_counter() - t0
    out = Path(out) if out else Path.cwd() / "runs" / f"train-{task.id}-{v.name}"
    cache.atomic_write_json(out / "train_report.json", report)
    if ship:
        ship_artifacts(task, v.name)
    return out, report


def ship_artifacts(task, variant: str) -> list[Path]:
    """Copy the valid cached artifacts of a variant into mjadapt/artifacts/."""
    pairs = [("policy", "training", policy_mod.policy_key(task)),
             ("surrogates", variant, sur_mod.surrogate_key(task, variant))]
    shipped = []
    for kind, name, key in pairs:
        src = cache.artifact_path(kind, task.id, name, key)
        dst = cache.shipped_path(kind, task.id, name)
        if cache.load(src, key) is None and cache.load(dst, key) is not None:
            continue   # loaded from the shipped artifact itself: it is already there
        if cache.load(src, key) is None:
            raise FileNotFoundError(f"{src}: no valid {kind} artifact to ship; run `mjadapt train {task.id}`")
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        shipped.append(dst)
    return shipped

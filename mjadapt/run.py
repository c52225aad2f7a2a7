"""One benchmark run: a task variant, an environment, several methods, one seed.

All methods share tau_opt and the seed and go into one metrics file and one
recording. Methods are specs ``OPTIMISER[@H][+cmp]`` (mjadapt.methods); none
given means the factorial default roster. ``paper-sdp`` specs run first so that
budgets derived from its measured solve time (``pso-p95``) are available to
later methods.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from mjadapt import cache
from mjadapt.adapters import Context
from mjadapt.episode import metrics, run_method
from mjadapt.methods import parse_spec, resolve
from mjadapt.scenarios import ENVIRONMENTS, make_deployment_env, make_env
from mjadapt.scenarios.scene import scene_of
from mjadapt.schema import TaskError, as_dict
from mjadapt.tasks import MAX_SEED, load_task
from mjadapt.threads import pinned


def default_out(task_id: str, variant: str, env: str, seed: int) -> Path:
    """A fresh folder ``./runs/<task>-<variant>-<env>-s<seed>-<stamp>`` under the working directory."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path.cwd() / "runs" / f"{task_id}-{variant}-{env}-s{seed}-{stamp}"
    out, i = base, 1
    while out.exists():
        out, i = Path(f"{base}-{i}"), i + 1
    return out


def resolve_methods(methods: list[str] | None, task=None) -> list[str]:
    """Resolved specs of ``methods`` (or the default roster), paper-sdp first; bad specs
    raise a one-line TaskError."""
    try:
        return [s.text for s in resolve(methods, task)]
    except ImportError as err:
        raise TaskError(f"methods {methods!r}: not available in this build ({err})") from None


def execute(task_id: str, variant: str | None = None, env: str = "deployment",
            methods: list[str] | None = None, seed: int = 0, steps: int | None = None,
            out: Path | None = None, record: bool = True, progress: bool = True,
            params=None, on_trace=None, surrogate_variant=None) -> tuple[Path, dict]:
    """Run ``methods`` on one task variant; writes DIR/metrics.json (last) and the recording.

    variant: a declared variant or a derived one (``deploy+speed=5.4``, see
    :meth:`mjadapt.tasks.Task.derive`). Interrupted (Ctrl-C), it still writes
    metrics.json for the methods that finished, with ``"complete": false``, and
    closes the recording marked incomplete, then re-raises.

    params: explicit deployment parameters (e.g. ``task.sweep_variant(p, v).deployment``)
    replacing the variant's in the MuJoCo environment; the variant still names the
    surrogates (trained on its own parameters). on_trace: called with each method's
    :class:`mjadapt.episode.Trace` (states, actions, errors, solve times) as it finishes.
    surrogate_variant: a variant name or :class:`mjadapt.tasks.Variant` whose surrogates
    the adapters use instead of the variant's (e.g. retrained at a shift-map point).
    """
    with pinned():
        return _execute(task_id, variant, env, methods, seed, steps, out, record, progress, params,
                        on_trace, surrogate_variant)


def _execute(task_id, variant, env, methods, seed, steps, out, record, progress, params,
             on_trace, surrogate_variant=None) -> tuple[Path, dict]:
    from mjadapt import policy as policy_mod

    task = load_task(task_id)
    v = task.variant(variant)
    if env not in ENVIRONMENTS:
        raise TaskError(f"unknown env {env!r} (known: {', '.join(ENVIRONMENTS)})")
    methods = resolve_methods(methods, task)
    horizon = task.episode.steps
    steps = horizon if steps is None else steps
    if not 1 <= steps <= horizon:
        raise TaskError(f"--steps {steps}: must be between 1 and the task horizon {horizon}")
    if not 0 <= seed <= MAX_SEED:
        raise TaskError(f"--seed {seed}: must be in [0, 2**32 - 1]")
    needs = [m for m in methods if parse_spec(m).needs_surrogates]
    if env == "training" and needs:
        raise TaskError(f"methods {', '.join(needs)} adapt to a deployment environment; "
                        f"use --env deployment (the training env runs only 'none')")
    if params is not None and env != "deployment":
        raise TaskError("explicit deployment params need env='deployment'")

    pi = policy_mod.load_or_train(task, progress=progress)
    sur = None
    new_certifier = None
    if env == "deployment":
        from mjadapt import surrogates as sur_mod
        from mjadapt.sdp.certificate import ReachCertifier

        sur = sur_mod.load_or_train(task, surrogate_variant or v.name, pi, progress=progress)
        # one per method: a certifier keeps its whitening frame and compiled programs, so a
        # shared one would make a method's certificates depend on the methods run before it
        def new_certifier():
            return ReachCertifier(sur.relu_net)

    def new_env():
        if params is not None:
            return make_deployment_env(task, seed=seed, steps=steps, params=params)
        return make_env(task, env, v.name, seed=seed, steps=steps)

    context = Context(task=task, policy=pi, surrogates=sur, seed=seed)
    out = Path(out) if out else default_out(task.id, v.name, env, seed)
    out.mkdir(parents=True, exist_ok=True)
    cache.remove_stale_temporaries(out, ("recording.rrd", "metrics.json"))
    for stale in ("metrics.json", "recording.rrd"):  # an earlier run's files never sit beside ours
        (out / stale).unlink(missing_ok=True)

    recorder = None
    if record:
        from mjadapt.recording import Recorder

        recorder = Recorder(out / "recording.rrd", **recorder_layout(task, v.name, env, seed, methods))
        recorder.log_reference(pi.tau_opt[: steps + 1])
    runs = []
    result = {"task": task.id, "variant": v.name, "env": env, "seed": seed, "steps": steps,
              "tau_opt_source": "pi* in the training model, reference seed "
                                f"{task.policy.reference_seed}", "complete": False, "runs": runs}
    if params is not None:
        result["deployment_params"] = as_dict(params)
    complete = False
    t_start = time.perf_counter()
    try:
        for i, m in enumerate(methods, 1):
            label = f"method {i}/{len(methods)} {m}"
            certifier = new_certifier() if new_certifier is not None else None
            trace = run_method(context, m, new_env(), steps, recorder, certifier, label if progress else False)
            if on_trace is not None:
                on_trace(trace)
            row = metrics(task, trace, pi.tau_opt[: steps + 1])
            if (row["components"]["optimiser"] == "paper-sdp" and row["solve_ms_p95"] is not None
                    and "paper-sdp_p95_ms" not in context.measured):
                context.measured["paper-sdp_p95_ms"] = row["solve_ms_p95"]
            runs.append(row)
            if progress:
                what = (f"tracking error mean {row['tracking_error_mean']:.4g}"
                        if row["tracking_error_mean"] is not None else "no finite step")
                if row.get("diverged_at") is not None:
                    what += f", diverged at step {row['diverged_at']}"
                print(f"  {label}: {task.id}/{v.name} {env}: {what}  ({trace.wall_s:.1f} s)"
                      f"{_estimate(time.perf_counter() - t_start, i, len(methods))}", flush=True)
        complete = True
        result["complete"] = True
        if recorder is not None:
            recorder.log_metrics(cache.finite_or_null(result))
    finally:
        # finished methods are never lost: on an interrupt or error this writes what is done
        if recorder is not None:
            if not complete:
                recorder.log_metrics(cache.finite_or_null(result))
            recorder.close(complete=complete)
        cache.atomic_write_json(out / "metrics.json", result)
    return out, result


def _estimate(elapsed: float, done: int, total: int) -> str:
    """``, ~N s left`` from the mean time per finished method (methods differ; a rough guide)."""
    if done >= total:
        return f", all {total} done in {elapsed:.0f} s"
    return f", ~{elapsed / done * (total - done):.0f} s left for {total - done} more"


def recorder_layout(task, variant: str, env: str, seed: int, methods: list[str],
                    components: dict[str, dict] | None = None) -> dict:
    """Recorder arguments of a run: names, and the scenario's scene for the variant's deployment
    (its world drawing, e.g. the car's size, and its state-space projection)."""
    try:
        dep = task.variant(variant).deployment  # derived variants (deploy+wheelbase=1.9) resolve too
    except TaskError:
        dep = None
    return dict(task=task.id, variant=variant, env=env, seed=seed, methods=methods,
                state_names=list(task.episode.state_names), action_names=list(task.episode.action_names),
                dt=task.episode.dt, scene=scene_of(task, dep), components=components)


def load_metrics(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def tracking_errors(result: dict) -> dict[str, float]:
    return {r["method"]: r["tracking_error_mean"] for r in result["runs"]}


__all__ = ["execute", "default_out", "resolve_methods", "load_metrics", "tracking_errors"]

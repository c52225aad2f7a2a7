"""One benchmark run: a task variant, an environment, several methods, one seed.

All methods share tau_opt and the seed and go into one metrics file and one
recording. Methods are specs ``OPTIMISER[@H][~online][+cmp]`` (mjadapt.methods), parsed
once at the door; none given means the factorial default roster. ``~online`` methods
each get their own copy of the ``nominal`` variant's surrogates that learns during the
episode (:mod:`mjadapt.surrogates.online`). A method whose
optimiser takes its budget from another's measured decision times (``pso-p95``:
paper-sdp's p95) gets it from the runner (:func:`measured_budget_ms`); the
parse orders such a source before it.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Sequence

from mjadapt import cache
from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.adapters import Context, optimiser_class
from mjadapt.episode import RecordingObserver, metrics, run_method
from mjadapt.methods import MethodSpec, resolve
from mjadapt.scenarios import ENVIRONMENTS, make_deployment_env, make_env
from mjadapt.scenarios.scene import scene_of
from mjadapt.schema import TaskError, as_dict
from mjadapt.sdp.certificate import ReachCertifier
from mjadapt.surrogates.online import OnlineSurrogates
from mjadapt.tasks import MAX_SEED, Task, load_task
from mjadapt.threads import pinned


def default_out(task_id: str, variant: str, env: str, seed: int) -> Path:
    """A fresh folder ``./runs/<task>-<variant>-<env>-s<seed>-<stamp>`` under the working directory."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path.cwd() / "runs" / f"{task_id}-{variant}-{env}-s{seed}-{stamp}"
    out, i = base, 1
    while out.exists():
        out, i = Path(f"{base}-{i}"), i + 1
    return out


def measured_budget_ms(spec: MethodSpec, rows: list[dict]) -> float | None:
    """The decision-time budget ``spec`` takes from the methods already run (``rows``, in
    run order): the solve-time p95 of the first run of its optimiser's ``budget_from`` that
    has one; None if it takes none or none such ran (the optimiser's own default then)."""
    source = optimiser_class(spec.optimiser).budget_from
    if source is None:
        return None
    return next((r["solve_ms_p95"] for r in rows
                 if r["components"]["optimiser"] == source and r["solve_ms_p95"] is not None), None)


def execute(task: Task | str | Path, variant: str | None = None, env: str = "deployment",
            methods: Sequence[str | MethodSpec] | None = None, seed: int = 0, steps: int | None = None,
            out: Path | None = None, record: bool = True, progress: bool = True,
            params=None, on_trace=None, surrogate_variant=None,
            reference_variant=None) -> tuple[Path, dict]:
    """Run ``methods`` on one task variant; writes DIR/metrics.json (last) and the recording.

    task: a loaded :class:`~mjadapt.tasks.Task`, or a task id / task file (loaded here,
    once). methods: specs as strings (parsed here, once) or :class:`MethodSpec` objects.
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
    reference_variant: the variant (name or Variant) whose surrogates are the reference of the
    model-error metrics (:func:`reference_surrogates`).
    """
    with pinned():
        return _execute(task if isinstance(task, Task) else load_task(task), variant, env, methods,
                        seed, steps, out, record, progress, params, on_trace, surrogate_variant,
                        reference_variant)


def reference_surrogates(task: Task, deployment, sur, surrogate_variant, reference_variant, pi,
                         progress: bool):
    """The surrogates fitted at the deployment's true setting (the model-error metrics'
    reference, ``Context.reference``), or None: ``reference_variant``'s when given, else the
    run's own when they were fitted at the environment's parameters (a variant's own run,
    a map point with retrained surrogates; not a shifted point or a scheduled change)."""
    if reference_variant is not None:
        return sur_mod.load_or_train(task, reference_variant, pi, progress=progress)
    if getattr(deployment, "schedule", ()):
        return None
    return sur if sur_mod.resolve_variant(task, surrogate_variant).deployment == deployment else None


def _execute(task: Task, variant, env, methods, seed, steps, out, record, progress, params, on_trace,
             surrogate_variant, reference_variant) -> tuple[Path, dict]:
    v = task.variant(variant)
    if env not in ENVIRONMENTS:
        raise TaskError(f"unknown env {env!r} (known: {', '.join(ENVIRONMENTS)})")
    specs = resolve(methods, task)       # the one parse of the specs
    methods = [s.text for s in specs]
    horizon = task.episode.steps
    steps = horizon if steps is None else steps
    if not 1 <= steps <= horizon:
        raise TaskError(f"--steps {steps}: must be between 1 and the task horizon {horizon}")
    if not 0 <= seed <= MAX_SEED:
        raise TaskError(f"--seed {seed}: must be in [0, 2**32 - 1]")
    needs = [s.text for s in specs if s.needs_surrogates]
    if env == "training" and needs:
        raise TaskError(f"methods {', '.join(needs)} adapt to a deployment environment; "
                        f"use --env deployment (the training env runs only 'none')")
    if params is not None and env != "deployment":
        raise TaskError("explicit deployment params need env='deployment'")

    pi = policy_mod.load_or_train(task, progress=progress)
    sur = reference = nominal = None
    if env == "deployment":
        sur = sur_mod.load_or_train(task, surrogate_variant or v.name, pi, progress=progress)
        reference = reference_surrogates(task, params if params is not None else v.deployment, sur,
                                         surrogate_variant or v.name, reference_variant, pi, progress)
        if any(s.online for s in specs):   # where the online surrogates start (surrogates/online.py)
            nominal = sur_mod.load_or_train(task, "nominal", pi, progress=progress)

    def new_env():
        if params is not None:
            return make_deployment_env(task, seed=seed, steps=steps, params=params)
        return make_env(task, env, v.name, seed=seed, steps=steps)

    context = Context(task=task, policy=pi, surrogates=sur, seed=seed, reference=reference)
    out = Path(out) if out else default_out(task.id, v.name, env, seed)
    out.mkdir(parents=True, exist_ok=True)
    cache.remove_stale_temporaries(out, ("recording.rrd", "metrics.json"))
    for stale in ("metrics.json", "recording.rrd"):  # an earlier run's files never sit beside ours
        (out / stale).unlink(missing_ok=True)

    recorder = None
    if record:
        from mjadapt.recording import Recorder  # lazy: rerun is heavy, only a recording run needs it

        recorder = Recorder(out / "recording.rrd", **recorder_layout(task, v.name, env, seed, methods))
        recorder.log_reference(pi.tau_opt[: steps + 1])
    observers = [RecordingObserver(recorder)] if recorder is not None else []
    runs = []
    result = {"task": task.id, "variant": v.name, "env": env, "seed": seed, "steps": steps,
              "tau_opt_source": "pi* in the training model, reference seed "
                                f"{task.policy.reference_seed}", "complete": False, "runs": runs}
    if params is not None:
        result["deployment_params"] = as_dict(params)
    complete = False
    t_start = time.perf_counter()
    try:
        for i, spec in enumerate(specs, 1):
            label = f"method {i}/{len(specs)} {spec.text}"
            ctx = context
            if spec.online:   # its own copy of the nominal surrogates, learning as it goes
                ctx = dataclasses.replace(context, surrogates=OnlineSurrogates.start_from(nominal, task.adapter))
            # one certifier per method: it keeps its whitening frame and compiled programs, so a
            # shared one would make a method's certificates depend on the methods run before it
            certifier = (ReachCertifier(ctx.surrogates.relu_net, parametric_output=spec.online)
                         if ctx.surrogates is not None else None)
            trace = run_method(ctx, spec, new_env(), steps, certifier=certifier, observers=observers,
                               progress=label if progress else False,
                               budget_ms=measured_budget_ms(spec, runs))
            if on_trace is not None:
                on_trace(trace)
            row = metrics(task, trace, pi.tau_opt[: steps + 1])
            runs.append(row)
            if progress:
                what = (f"tracking error mean {row['tracking_error_mean']:.4g}"
                        if row["tracking_error_mean"] is not None else "no finite step")
                if row.get("diverged_at") is not None:
                    what += f", diverged at step {row['diverged_at']}"
                print(f"  {label}: {task.id}/{v.name} {env}: {what}  ({trace.wall_s:.1f} s)"
                      f"{_estimate(time.perf_counter() - t_start, i, len(specs))}", flush=True)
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


__all__ = ["execute", "default_out", "measured_budget_ms", "load_metrics", "tracking_errors"]

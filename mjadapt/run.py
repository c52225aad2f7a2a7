"""One benchmark run: a task variant, an environment, several methods, one seed.

All methods share tau_opt and the seed and go into one metrics file and one
recording. Methods are specs ``OPTIMISER[@H][~online][+cmp][+safe]`` (mjadapt.methods),
parsed once at the door; none given means the factorial default roster. ``~online`` methods
each get their own copy of the ``nominal`` variant's surrogates that learns during the
episode (:mod:`mjadapt.surrogates.online`). A method whose
optimiser takes its budget from another's measured decision times (``pso-p95``:
paper-sdp's p95) gets it from the runner (:func:`measured_budget_ms`); the
parse orders such a source before it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Sequence

from mjadapt import cache, envvars, outputs
from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.adapters import OPTIMISERS, Context, optimiser_class
from mjadapt.episode import RecordingObserver, metrics, run_method
from mjadapt.methods import Method, MethodSpec, resolve
from mjadapt.safety import tubes as tubes_mod
from mjadapt.safety.world import SafetyKit
from mjadapt.scenarios import ENVIRONMENTS, make_deployment_env, make_env
from mjadapt.scenarios.scene import scene_of
from mjadapt.schema import TaskError, as_dict
from mjadapt.sdp.certificate import ReachCertifier
from mjadapt.surrogates.online import OnlineSurrogates
from mjadapt.tasks import MAX_SEED, Task, check_model, load_task
from mjadapt.threads import pinned

#: The two files of a finished run, and where an unfinished rerun puts its own instead
#: of replacing a finished result.
FINAL = ("metrics.json", "recording.rrd")
PARTIAL = ("metrics.partial.json", "recording.partial.rrd")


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
            params=None, on_trace=None, surrogate_variant=None, policy=None,
            reference_variant=None) -> tuple[Path, dict]:
    """Run ``methods`` on one task variant; writes DIR/metrics.json (last) and the recording.

    task: a loaded :class:`~mjadapt.tasks.Task`, or a task id / task file (loaded here,
    once). methods: specs as strings (parsed here, once) or :class:`MethodSpec` objects.
    variant: a declared variant or a derived one (``deploy+speed=5.4``, see
    :meth:`mjadapt.tasks.Task.derive`). Interrupted (Ctrl-C), it still writes
    metrics.json for the methods that finished, with ``"complete": false``, and
    closes the recording marked incomplete, then re-raises. Into a folder that already
    holds a finished run, an unfinished rerun writes ``metrics.partial.json`` and
    ``recording.partial.rrd`` instead: a finished result is replaced only by a finished one.
    ``out`` must be new, empty or a run folder of mjadapt (:mod:`mjadapt.outputs`).

    params: explicit deployment parameters (e.g. ``task.sweep_variant(p, v).deployment``)
    replacing the variant's in the MuJoCo environment; the variant still names the
    surrogates (trained on its own parameters). on_trace: called with each method's
    :class:`mjadapt.episode.Trace` (states, actions, errors, solve times) as it finishes.
    surrogate_variant: a variant name or :class:`mjadapt.tasks.Variant` whose surrogates
    the adapters use instead of the variant's (e.g. retrained at a shift-map point).
    policy: a user's pi* (``--policy``: a TorchScript or torch.save'd module file, or
    ``module.path:callable``) for tau_opt and every method; None: mjadapt's trained pi*.
    reference_variant: the variant (name or Variant) whose surrogates are the reference of the
    model-error metrics (:func:`reference_surrogates`).
    """
    envvars.check()
    with pinned():
        return _execute(task if isinstance(task, Task) else load_task(task), variant, env, methods,
                        seed, steps, out, record, progress, params, on_trace, surrogate_variant, policy,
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
             surrogate_variant, policy=None, reference_variant=None) -> tuple[Path, dict]:
    v = task.variant(variant)
    task = task.with_variant(v)          # its tracking kind (objective.tracking); same physics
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
    if env == "deployment":
        check_model(task)
    for spec in specs:   # what only the optimiser can judge (e.g. the size of its programs)
        optimiser_class(spec.optimiser).check(task, spec.horizon)
    out = Path(out) if out else default_out(task.id, v.name, env, seed)
    outputs.check_folder(out, "run")

    pi = policy_mod.load(task, policy, progress=progress)
    sur = tubes = reference = nominal = None
    if env == "deployment":
        sur_variant = sur_mod.resolve_variant(task, surrogate_variant or v)   # of v's physics
        sur = sur_mod.load_or_train(task, sur_variant, pi, progress=progress)
        if task.safety is not None:   # the world tubes of these surrogates, calibrated where they were trained
            tubes = tubes_mod.load_or_calibrate(task, sur_variant, pi, sur, progress=progress)
        reference = reference_surrogates(task, params if params is not None else v.deployment, sur,
                                         sur_variant, reference_variant, pi, progress)
        if any(s.online for s in specs):   # where the online surrogates start (surrogates/online.py)
            nominal = sur_mod.load_or_train(task, "nominal", pi, progress=progress)

    def new_env():
        if params is not None:
            return make_deployment_env(task, seed=seed, steps=steps, params=params)
        return make_env(task, env, v.name, seed=seed, steps=steps)

    context = Context(task=task, policy=pi, surrogates=sur, seed=seed, safety=SafetyKit.of(task, tubes),
                      reference=reference)
    check_plugins_start(context, specs)
    folder = outputs.claim(out, "run")   # made, marked and locked only now that everything loaded
    cache.remove_stale_temporaries(out, FINAL + PARTIAL)
    replaces_finished = _finished(out / FINAL[0])
    recorder = None
    if record:
        from mjadapt.recording import Recorder  # lazy: rerun is heavy, only a recording run needs it

        kit = context.safety
        recorder = Recorder(out / "recording.rrd", **recorder_layout(task, v.name, env, seed, methods),
                            constraints=kit.constraints if kit is not None else (),
                            tube_shapes=tubes.shapes if tubes is not None else None)
        recorder.log_reference(pi.tau_opt[: steps + 1])
    observers = [RecordingObserver(recorder)] if recorder is not None else []
    runs = []
    who = "pi*" if pi.source is None else f"the policy {pi.source}"
    result = {"task": task.id, "variant": v.name, "env": env, "seed": seed, "steps": steps,
              "tau_opt_source": f"{who} in the training model, reference seed "
                                f"{task.policy.reference_seed}", "policy": policy_mod.describe(pi),
              "complete": False, "runs": runs}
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
        # finished methods are never lost: on an interrupt or error this writes what is done,
        # beside (not over) a finished result of an earlier run
        names = FINAL if complete or not replaces_finished else PARTIAL
        if recorder is not None:
            if not complete:
                recorder.log_metrics(cache.finite_or_null(result))
            recorder.close(complete=complete, path=out / names[1])
        cache.atomic_write_json(out / names[0], result)
        stale = PARTIAL if names == FINAL else ()
        if names == FINAL and recorder is None:   # an earlier run's recording never sits beside ours
            stale += (FINAL[1],)
        for name in stale:
            (out / name).unlink(missing_ok=True)
        if names == PARTIAL:
            print(f"mjadapt: {out}: this run did not finish; the finished result of the earlier run "
                  f"there is kept ({', '.join(FINAL)}), this run's finished methods are in "
                  f"{', '.join(PARTIAL)}", file=sys.stderr)
        folder.release()
    return out, result


def _finished(metrics_file: Path) -> bool:
    """Does ``metrics_file`` hold a finished run (``"complete": true``)?"""
    try:
        return json.loads(Path(metrics_file).read_text()).get("complete") is True
    except (OSError, ValueError, AttributeError, RecursionError):
        return False


def check_plugins_start(context: Context, specs: Sequence[MethodSpec]) -> None:
    """Construct each plug-in method once before any episode runs: a constructor that raises is
    a one-line TaskError naming it now, not after the built-ins' episodes (a run's other
    failures at run time are counted fallbacks, see mjadapt.episode.loop)."""
    for spec in specs:
        if spec.optimiser in OPTIMISERS:
            continue
        try:
            Method(context, dataclasses.replace(spec, safe=False)).reset()   # the optimiser is what starts
        except Exception as err:  # noqa: BLE001 - the plug-in's code: one line naming it
            raise TaskError(f"method {spec.text!r}: the optimiser plug-in failed to start: "
                            f"{err.__class__.__name__}: {cache.one_line(err)}") from None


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


__all__ = ["execute", "default_out", "measured_budget_ms", "check_plugins_start", "load_metrics",
           "tracking_errors"]

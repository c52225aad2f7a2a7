"""What the bench runs: jobs, their config keys, and which finished runs can be reused.

A :class:`Job` is one ``run.execute`` call (task, variant or shift point, seed, all its
methods). Its config key hashes everything its numbers depend on (task-file
fingerprint, deployment parameters, methods, seed, steps, the keys of the cached
policy and surrogates); a run folder is reused iff its ``bench_config.json`` holds
that key and the hashes of the files beside it (:func:`is_finished`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable

from mjadapt.adapters import optimiser_class
from mjadapt.methods import default_roster, parse_spec, sort_key
from mjadapt.methods import resolve as resolve_specs
from mjadapt.policy import policy_key, resolve_source, user_policy_key
from mjadapt.safety.tubes import tube_key
from mjadapt.schema import TaskError, as_dict
from mjadapt.surrogates import surrogate_key
from mjadapt.tasks import DEFAULT_VARIANT, BenchSpec, check_model, load_task, task_ids

BENCH_VERSION = 1
#: Seeds of a full bench where neither --seeds nor the task's ``[bench] seeds`` says (the
#: tasks' own default). Quick horizons, seeds and which sweeps run are per task: ``task.bench``.
DEFAULT_SEEDS = BenchSpec().seeds
#: Full mode: the shift maps' seeds (one 2000-step cruise episode per point, method, seed).
DEFAULT_MAP_SEEDS = (0,)
#: ``--seeds files``: each task file's ``[bench] seeds`` (also with --quick).
TASK_FILE_SEEDS = "files"
#: Methods of the shift sweep (those available and requested): fixed surrogates (deploy's)
#: and ``~online`` ones (nominal's, learning during the episode) side by side.
SWEEP_METHODS = ("none", "lifted-sdp+cmp", "grid@10", "cem@10", "lifted-sdp~online+cmp",
                 "grid@10~online+cmp", "cem@10~online")
#: Methods of the two-dimensional shift maps besides ``none`` (the reference of their
#: ratios): the fair method grid's best convex method and its best planner, with fixed
#: surrogates, with ``~online`` and with ``+safe``. The one place to change them;
#: ``bench(map_methods=...)`` overrides per call. With ``--retrain`` the fixed ones also run
#: on surrogates trained at every point (the oracle of a known shift), beside these.
MAP_METHODS = ("lifted-sdp+cmp", "lifted-sdp+cmp+safe", "cem@10", "cem@10+safe",
               "lifted-sdp~online+cmp", "cem@10~online")
#: Methods of the safety variants (each task's ``[bench] safety_variants``, seed 0): the
#: optimisers issue #30 names with and without ``+safe``, and pi* with and without it.
SAFETY_METHODS = ("none", "none+safe", "grid@10", "grid@10+safe", "cem@10", "cem@10+safe",
                  "lifted-sdp+cmp", "lifted-sdp+cmp+safe", "lifted-sdp@10", "lifted-sdp@10+safe",
                  "pso+cmp", "pso+cmp+safe")
#: Seeds of the safety variants' runs (their events are deterministic in time).
SAFETY_SEEDS = (0,)
#: Methods that read the real deployment model: physical limits, not adapters.
ORACLES = ("sim-oracle", "sim-oracle+cmp", "sim-oracle@10", "sim-oracle@10+cmp")
#: Rough per-step cost of an optimiser at H = 1 (ms; x H for OPTIMISER@H) for ordering
#: jobs that have never run.
OPTIMISER_COST_MS = {"none": 0.3, "grid": 3.0, "lifted-sdp": 6.0, "paper-sdp": 30.0, "pso": 30.0,
                     "pso-deep": 30.0, "pso-p95": 30.0, "sim-oracle": 20.0}
DEFAULT_COST_MS = 20.0

RUN_FILES = ("metrics.json", "trajectories.npz")
CONFIG_FILE = "bench_config.json"


@dataclass(frozen=True)
class Job:
    """One (task, variant or shift point, seed) run with all its methods.

    sweep: (parameter, value) of a one-parameter sweep run. grid: ((x, vx), (y, vy)) of a
    shift-map run, with ``retrain`` saying whether its surrogates are trained at that
    point (else those of ``variant``) and ``reference`` whether the point's trained
    surrogates are the model-error metrics' reference (run.reference_surrogates)."""

    task: str
    variant: str                      # the variant (its surrogates; its parameters unless shifted)
    seed: int
    steps: int
    methods: tuple[str, ...]
    sweep: tuple[str, float] | None = None
    record: bool = False
    key: str = ""
    grid: tuple[tuple[str, float], ...] | None = None
    map_name: str = ""
    retrain: bool = False
    policy: str | None = None         # a user's pi* (``--policy``, resolved); None: mjadapt's
    reference: bool = False

    @property
    def name(self) -> str:
        if self.grid is not None:
            point = "-".join(f"{p}={v:g}" for p, v in self.grid)
            return f"{self.task}-map-{point}{'-retrained' if self.retrain else ''}-s{self.seed}"
        if self.sweep is not None:
            return f"{self.task}-sweep-{self.sweep[0]}={self.sweep[1]:g}-s{self.seed}"
        return f"{self.task}-{self.variant}-s{self.seed}"

    @property
    def label(self) -> str:
        """The variant column of the CSV files."""
        if self.grid is not None:
            return "map-" + "-".join(f"{p}={v:g}" for p, v in self.grid)
        return self.variant if self.sweep is None else f"sweep-{self.sweep[0]}={self.sweep[1]:g}"

    def params(self, task):
        """Explicit deployment parameters (sweep and map runs), or None: the variant's own."""
        if self.grid is not None:
            return task.point_variant(self.grid).deployment
        if self.sweep is not None:
            return task.sweep_variant(*self.sweep).deployment
        return None

    def surrogate_variant(self, task):
        """The variant whose surrogates the adapters use: the grid point when retrained."""
        return task.point_variant(self.grid) if self.grid is not None and self.retrain else self.variant

    def reference_variant(self, task):
        """The variant whose surrogates are the model-error reference, or None (the run's own)."""
        return task.point_variant(self.grid) if self.grid is not None and self.reference else None

    def surrogate_variants(self, task) -> list:
        """Every variant whose surrogates the run reads (to train them before it runs): its
        own, ``nominal`` for ~online methods, the reference point's."""
        out = [self.surrogate_variant(task)]
        if any(parse_spec(m).online for m in self.methods):
            out.append("nominal")
        if self.reference:
            out.append(task.point_variant(self.grid))
        return out

    def config(self, task) -> dict:
        params = self.params(task)
        deployment = params if params is not None else task.variant(self.variant).deployment
        conf = {"bench_version": BENCH_VERSION, "task": self.task,
                "task_fingerprint": run_fingerprint(task), "variant": self.variant,
                "deployment": as_dict(deployment),
                "sweep": list(self.sweep) if self.sweep else None,
                "methods": sorted(self.methods), "seed": self.seed, "steps": self.steps,
                "artifacts": artifact_keys(task, self.surrogate_variant(task), self.policy)}
        if self.grid is not None:   # only then: keys of the other runs stay as they were
            conf.update(grid=[list(p) for p in self.grid], retrain=self.retrain)
        if self.policy is not None:   # likewise; by its key (content), not by where its file lies
            conf["policy"] = conf["artifacts"].get("policy", self.policy)
        if any(parse_spec(m).online for m in self.methods):
            conf["artifacts"]["nominal"] = artifact_keys(task, "nominal", self.policy).get("surrogates")
        if self.reference:
            conf.update(reference=True)
            conf["artifacts"]["reference"] = artifact_keys(task, self.reference_variant(task),
                                                           self.policy).get("surrogates")
        return conf

    def cost(self, runs_dir: Path | None = None) -> float:
        """Seconds this job is expected to take: its last measured wall time, else an estimate."""
        if runs_dir is not None:
            try:
                return float(json.loads((Path(runs_dir) / self.name / CONFIG_FILE).read_text())["wall_s"])
            except (OSError, ValueError, KeyError, TypeError, RecursionError):
                pass
        return self.steps * sum(method_cost_ms(m) for m in self.methods) / 1000.0


def method_cost_ms(spec: str) -> float:
    try:
        s = parse_spec(spec)
    except TaskError:
        return DEFAULT_COST_MS
    return OPTIMISER_COST_MS.get(s.optimiser, DEFAULT_COST_MS) * s.horizon


def run_fingerprint(task) -> str:
    """The task file's fingerprint as run keys hash it: without its ``[bench]`` table, which
    chooses which runs exist (their steps and seeds are in the key), not what a run computes."""
    return task.fingerprint({k: v for k, v in task.raw.items() if k != "bench"})


def artifact_keys(task, variant, policy: str | None = None) -> dict:
    """Keys of pi* (mjadapt's cached one, or a user's ``policy``), the surrogates (they embed
    the training code versions and pi*'s key) and the tube calibration."""
    out = {}
    try:
        out["policy"] = policy_key(task) if policy is None else user_policy_key(task, resolve_source(policy))
        out["surrogates"] = surrogate_key(task, variant, policy=out["policy"])
        if task.safety is not None:
            out["tubes"] = tube_key(task, out["surrogates"])
    except Exception as err:  # a variant the surrogates cannot key: the run will fail and say why
        out["error"] = f"{err.__class__.__name__}: {err}"
    return out


def config_key(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:20]


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def is_finished(folder: Path, key: str) -> bool:
    """True iff ``folder`` holds a complete run of config ``key`` (see the module doc)."""
    folder = Path(folder)
    try:
        conf = json.loads((folder / CONFIG_FILE).read_text())
        if conf.get("key") != key:
            return False
        for name in RUN_FILES:
            if conf.get("sha256", {}).get(name) != sha256(folder / name):
                return False
        metrics = json.loads((folder / "metrics.json").read_text())
        return sorted(r["method"] for r in metrics["runs"]) == sorted(conf["config"]["methods"])
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return False


@dataclass
class Plan:
    main: list[Job]
    sweep: list[Job]
    methods: list[str]
    skipped_methods: dict[str, str]
    notes: list[str] = field(default_factory=list)
    maps: list[Job] = field(default_factory=list)

    @property
    def jobs(self) -> list[Job]:
        return self.main + self.sweep + self.maps


def resolve(methods: list[str] | None, task=None) -> tuple[list[str], dict[str, str]]:
    """Requested method specs (must all work), or the task's default roster (those that import)."""
    if methods:
        return [s.text for s in resolve_specs(list(methods), task)], {}
    ok, skipped = [], {}
    for m in default_roster(task):
        try:
            parse_spec(m)
            ok.append(m)
        except Exception as err:  # noqa: BLE001 - a broken module must not stop the bench
            skipped[m] = f"{err.__class__.__name__}: {err}"
    return [s.text for s in resolve_specs(ok, task)], skipped


def seed_list(seeds: int | Iterable[int] | None, quick: bool) -> list[int]:
    if seeds is None:
        return [0] if quick else list(range(DEFAULT_SEEDS))
    if isinstance(seeds, int):
        if seeds < 1:
            raise TaskError(f"--seeds {seeds}: must be >= 1")
        return list(range(seeds))
    return sorted({int(s) for s in seeds})


def steps_for(task, quick: bool, steps: int | dict | None) -> int:
    horizon = task.episode.steps
    if isinstance(steps, dict):
        steps = steps.get(task.id)
    if steps is None:
        steps = task.bench.quick_steps if quick else horizon
    if steps < 1:
        raise TaskError(f"{task.id}: steps {steps}: must be >= 1")
    return int(min(steps, horizon))  # never past the task horizon (tau_opt ends there)


def plan(tasks=None, methods=None, seeds=None, quick=False, variants=None, steps=None,
         sweep=True, sweep_methods=None, record_first_seed=False, maps=True, map_methods=None,
         map_seeds=None, retrain=False, policy: str | None = None, safety=True, safety_methods=None) -> Plan:
    """The jobs of one bench invocation (see :func:`mjadapt.bench.bench` for the arguments)."""
    task_list = [load_task(t) for t in (tasks or task_ids())]
    rosters, skipped = {}, {}
    for task in task_list:   # the default roster depends on the task (its lookahead H)
        check_model(task)
        rosters[task.id], why = resolve(methods, task)
        skipped.update(why)
        for m in rosters[task.id]:
            s = parse_spec(m)
            optimiser_class(s.optimiser).check(task, s.horizon)
    mlist = list(dict.fromkeys(m for r in rosters.values() for m in r))
    if seeds == TASK_FILE_SEEDS or (seeds is None and not quick):
        # the tasks' own [bench] seeds; the full default runs its (many) maps on one seed, while
        # "files" keeps the maps and sweep at DEFAULT_SEEDS (explicit seeds apply to maps too)
        if seeds is None and map_seeds is None:
            map_seeds = list(DEFAULT_MAP_SEEDS)
        seeds = {**{t.id: t.bench.seeds for t in task_list}, "*": DEFAULT_SEEDS}
    per_task = seeds if isinstance(seeds, dict) else {}
    seeds_ = seed_list(per_task.get("*") if per_task else seeds, quick)
    main, sweep_jobs, map_jobs, notes = [], [], [], []
    for task in task_list:
        n = steps_for(task, quick, steps)
        task_seeds = seed_list(per_task[task.id], quick) if task.id in per_task else seeds_
        # the full bench also runs the task's [bench] variants (path objective, slew limit) on its
        # seeds and its option_variants (the other action box) on the first seed
        extra = [] if quick or variants else [v for v in task.bench.variants if v != DEFAULT_VARIANT]
        options = [] if quick or variants else list(task.bench.option_variants)
        if quick and not variants and (task.bench.variants or task.bench.option_variants):
            notes.append(f"Quick mode: `{task.id}` runs only `{DEFAULT_VARIANT}`, not its [bench] variants "
                         + ", ".join(f"`{v}`" for v in task.bench.variants + task.bench.option_variants) + ".")
        for vname in variants or [DEFAULT_VARIANT, *extra, *options]:
            task.variant(vname)  # validates
            for i, s in enumerate(task_seeds[:1] if vname in options else task_seeds):
                main.append(Job(task.id, vname, s, n, tuple(rosters[task.id]),
                                record=record_first_seed and i == 0))

    # the safety variants (main jobs of their own): full horizons, their events come late
    if safety and variants is None and not quick:
        for task in task_list:
            picked = [m for m in (safety_methods or SAFETY_METHODS) if _applies(m, task)]
            for vname in task.bench.safety_variants:
                for s in SAFETY_SEEDS:
                    main.append(Job(task.id, vname, s, steps_for(task, quick, steps), tuple(picked)))
    elif safety and quick and any(t.bench.safety_variants for t in task_list):
        notes.append("Quick mode: the safety variants (" + ", ".join(
            f"`{t.id}/{v}`" for t in task_list for v in t.bench.safety_variants)
            + ") are left out: their events come after the quick horizons.")

    def cheapest(ts):  # quick mode: the task with the fewest quick steps
        return [min(ts, key=lambda t: steps_for(t, quick, steps))] if quick and ts else ts

    if sweep:
        # named tasks are swept as asked; else those whose [bench] says sweep = false are left out
        skip = {} if tasks else {t.id: t.bench.sweep_skip_reason for t in task_list if not t.bench.sweep}
        swept = cheapest([t for t in task_list if t.sweep and t.id not in skip])
        notes += [f"The `{t}` shift sweep is left out: {why}." for t, why in skip.items() if not quick]
        for task in swept:
            roster = rosters[task.id]
            pick = set(resolve(sweep_methods, task)[0] if sweep_methods else SWEEP_METHODS)
            wanted = [m for m in roster if m in pick]
            if not wanted:   # none of the requested methods is a sweep method (an empty job
                continue     # would run the whole default roster)
            n = steps_for(task, quick, steps)
            for param, values in (task.sweep[:1] if quick else task.sweep):
                for value in ((values[0], values[-1]) if quick else values):
                    sweep_jobs.append(Job(task.id, DEFAULT_VARIANT, 0, n, tuple(wanted),
                                          sweep=(param, float(value))))
        if quick and sweep_jobs:
            p, vals = swept[0].sweep[0]
            notes.append(f"Quick mode: the shift sweep covers only `{swept[0].id}` / `{p}` at its two "
                         f"extreme values ({vals[0]:g}, {vals[-1]:g}); run without --quick for all.")
    else:
        notes.append("The shift sweep was not run (sweep disabled).")

    if maps:
        wanted, missing = map_method_list(map_methods)
        if missing:
            notes.append("Shift maps: methods not available in this checkout, left out: "
                         + ", ".join(f"`{m}`" for m in missing) + ".")
        mapped = cheapest([t for t in task_list if t.maps])
        mseeds = seed_list(map_seeds, quick) if map_seeds is not None else seeds_
        for task in mapped:
            n = steps_for(task, quick, steps)
            for smap in task.maps[:1] if quick else task.maps:
                xs = (smap.x_values[0], smap.x_values[-1]) if quick else smap.x_values
                ys = (smap.y_values[0], smap.y_values[-1]) if quick else smap.y_values
                fixed = tuple(m for m in wanted if not parse_spec(m).online)
                for s in mseeds:
                    for vy in ys:
                        for vx in xs:
                            point = ((smap.x, vx), (smap.y, vy))
                            map_jobs.append(Job(task.id, DEFAULT_VARIANT, s, n, tuple(wanted), grid=point,
                                                map_name=smap.name, reference=retrain))
                            if retrain:   # beside them: the fixed methods on surrogates of the point
                                map_jobs.append(Job(task.id, DEFAULT_VARIANT, s, n, fixed, grid=point,
                                                    map_name=smap.name, retrain=True))
        if quick and mapped:
            notes.append(f"Quick mode: the shift map covers only `{mapped[0].id}` / "
                         f"`{mapped[0].maps[0].name}` at its four corners; run without --quick for all.")
    else:
        notes.append("The two-dimensional shift maps were not run (maps disabled).")

    by_id = {t.id: t for t in task_list}
    keyed = [[replace(j, policy=policy, key=config_key(replace(j, policy=policy).config(by_id[j.task])))
              for j in js] for js in (main, sweep_jobs, map_jobs)]
    return Plan(keyed[0], keyed[1], mlist, skipped, notes, keyed[2])


def _applies(spec: str, task) -> bool:
    """Whether a spec runs on this task (it resolves; +safe needs a [safety] table)."""
    try:
        resolve_specs([spec], task)
        return True
    except TaskError:
        return False


def map_method_list(methods: Iterable[str] | None) -> tuple[list[str], list[str]]:
    """``none`` plus the map methods that resolve here, and those that do not."""
    ok, missing = ["none"], []
    for m in methods if methods is not None else MAP_METHODS:
        try:
            text = resolve_specs([m])[0].text
        except TaskError:
            missing.append(m)
            continue
        if text not in ok:
            ok.append(text)
    return ok, missing


def method_order(methods: Iterable[str]) -> list[str]:
    """Distinct method specs in registry order (``none`` first, then H, then +cmp),
    unknown ids after them: the order of every table, plot and trajectories file."""
    return sorted(dict.fromkeys(methods), key=sort_key)


def order(jobs: list[Job], runs_dir: Path | None = None) -> list[Job]:
    """Longest first (measured wall time of an earlier run, else the estimate), so the
    last jobs to start are short and the workers finish together."""
    return sorted(jobs, key=lambda j: -j.cost(runs_dir))

"""Task files (``tasks/*.toml``) loaded into frozen, validated dataclasses.

A task file declares one scenario: the analytic training model, the MuJoCo
deployment model and its named variants, the episode (time step, horizon,
bounds, initial state), a sweep range for the shifted parameters, and the
settings of the policy, the surrogates and the adapters. Scenario-specific
tables (``training``, ``deployment``, ``objective``) are validated by the
dataclasses the scenario module declares; everything else is generic.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjadapt.schema import (TaskError, as_dict, build, check_name, require, require_layers,
                            require_range)

PACKAGE_DIR = Path(__file__).resolve().parent


def _data_root() -> Path:
    """Where the built-in ``tasks/`` and ``mjcf/`` live: the checkout (the source of
    truth, editable installs) or the copy a wheel carries in ``mjadapt/_data``."""
    if "MJADAPT_ROOT" in os.environ:
        return Path(os.environ["MJADAPT_ROOT"])
    checkout = PACKAGE_DIR.parent
    if (checkout / "tasks").is_dir() and (checkout / "pyproject.toml").is_file():
        return checkout
    return PACKAGE_DIR / "_data"


ROOT = _data_root()
#: True in a source checkout (caches and default outputs stay in it as before).
IN_CHECKOUT = (ROOT / "pyproject.toml").is_file()
TASKS_DIR = ROOT / "tasks"
MJCF_DIR = ROOT / "mjcf"
DEFAULT_VARIANT = "deploy"
#: os.pathsep-separated folders of user task files, searched before the built-in ones.
TASK_PATH_VAR = "MJADAPT_TASK_PATH"


def default_cache_dir() -> Path:
    """``./.cache`` of a checkout; the user cache folder of an installed package."""
    if IN_CHECKOUT:
        return ROOT / ".cache"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mjadapt"
MAX_STEPS = 100_000   # horizon cap: every run keeps (steps+1) x n states per method in memory
MAX_SEED = 2 ** 32 - 1   # numpy and MuJoCo seeds


@dataclass(frozen=True)
class EpisodeSpec:
    """Time step, horizon, bounds and the state layout shared by both environments."""

    dt: float
    steps: int
    initial_state: tuple[float, ...]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    policy_inputs: tuple[int, ...] = ()

    @property
    def policy_indices(self) -> list[int]:
        """State components pi* reads (all of them unless the task says otherwise)."""
        return list(self.policy_inputs) or list(range(len(self.state_names)))

    def check(self) -> None:
        require(all(0 <= i < len(self.state_names) for i in self.policy_inputs),
                "policy_inputs", self.policy_inputs, "indices must name state components")
        require(0 < self.dt <= 10, "dt", self.dt, "must be in (0, 10] s")
        require(0 < self.steps <= MAX_STEPS, "steps", self.steps, f"must be in [1, {MAX_STEPS}]")
        n = len(self.state_names)
        require(n > 0, "state_names", self.state_names, "must not be empty")
        require(len(self.initial_state) == n, "initial_state", self.initial_state,
                f"needs {n} entries (one per state name)")
        m = len(self.action_names)
        require(m > 0, "action_names", self.action_names, "must not be empty")
        require(len(self.action_low) == m, "action_low", self.action_low, f"needs {m} entries")
        require(len(self.action_high) == m, "action_high", self.action_high, f"needs {m} entries")
        require(all(lo < hi for lo, hi in zip(self.action_low, self.action_high)),
                "action_high", self.action_high, "bounds are empty (each high must exceed its low)")


@dataclass(frozen=True)
class PolicySpec:
    """How pi* is trained in the analytic model (backprop through the model)."""

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    iterations: int = 300
    batch: int = 64
    learning_rate: float = 3e-3
    initial_spread: tuple[float, ...] = ()
    train_steps: int = 0
    reference_seed: int = 0

    def check(self) -> None:
        require_layers("hidden", self.hidden)
        require(self.activation in ("tanh", "relu"), "activation", self.activation, "tanh or relu")
        require_range(self, "iterations", 1, 1_000_000)
        require_range(self, "batch", 1, 100_000)
        require(0 < self.learning_rate <= 1, "learning_rate", self.learning_rate, "must be in (0, 1]")
        require(all(s >= 0 for s in self.initial_spread), "initial_spread", self.initial_spread,
                "standard deviations must be >= 0")
        require(0 <= self.train_steps <= MAX_STEPS, "train_steps", self.train_steps,
                f"must be in [0, {MAX_STEPS}] (0 = the task horizon)")
        require_range(self, "reference_seed", 0, MAX_SEED)


@dataclass(frozen=True)
class SurrogateSpec:
    """Data collection in MuJoCo and the three surrogate networks."""

    mu_hidden: tuple[int, ...]
    embed_dim: int = 0
    embed_hidden: tuple[int, ...] = (32,)
    deep_hidden: tuple[int, ...] = (200, 200, 200, 200, 200, 200, 200)
    sigma_hidden: tuple[int, ...] = (64, 64)
    policy_rollouts: int = 16
    random_rollouts: int = 16
    # pi*'s own closed loop, held out whole: the data Sigma_NN is calibrated on
    calibration_rollouts: int = 8
    exploration_std: float = 0.2
    covariance_states: int = 200
    covariance_samples: int = 16
    epochs: int = 300
    deep_epochs: int = 200
    learning_rate: float = 3e-3
    heldout_fraction: float = 0.2

    def check(self) -> None:
        for name in ("mu_hidden", "embed_hidden", "deep_hidden", "sigma_hidden"):
            require_layers(name, getattr(self, name))
        require_range(self, "embed_dim", 0, 256)
        require_range(self, "policy_rollouts", 0, 100_000)
        require_range(self, "random_rollouts", 0, 100_000)
        require_range(self, "calibration_rollouts", 0, 100_000)
        require(self.policy_rollouts + self.random_rollouts > 0, "random_rollouts", self.random_rollouts,
                "policy_rollouts + random_rollouts must be positive (no data otherwise)")
        require_range(self, "exploration_std", 0, 10)
        require_range(self, "covariance_states", 1, 1_000_000)
        require(2 <= self.covariance_samples <= 10_000, "covariance_samples", self.covariance_samples,
                "needs 2 to 10000 samples for a covariance")
        require_range(self, "epochs", 1, 1_000_000)
        require_range(self, "deep_epochs", 1, 1_000_000)
        require(0 < self.learning_rate <= 1, "learning_rate", self.learning_rate, "must be in (0, 1]")
        require(0 < self.heldout_fraction < 1, "heldout_fraction", self.heldout_fraction,
                "must be in (0, 1)")


@dataclass(frozen=True)
class AdapterSpec:
    """Settings shared by the adapters (confidence level, budgets, resolutions)."""

    probability: float = 0.9
    delta: float = 1e-6
    pso_budget_s: float = 0.027
    pso_particles: int = 24
    pso_iterations: int = 30
    grid_points: int = 201
    lifted_state: str = "observed"
    trust_weight: float = 0.0
    coverage_samples: int = 256
    certify_every: int = 1
    lookahead_steps: int = 10      # H of the default roster's lookahead combinations (@H)
    action_rate_weight: float = 0.0   # w in every optimiser's w ||a_t - a_{t-1}||^2 (Objective)
    horizon_box: float = 0.1       # lifted-sdp@H: action box half-width around pi*, fraction of range
    cem_population: int = 64       # CEM: sequences per iteration
    cem_elites: int = 8
    cem_iterations: int = 4
    cem_init_std: float = 0.25     # x the action box width (PETS: width / 4)
    cem_smoothing: float = 0.1     # new = a * old + (1 - a) * elite fit
    mppi_samples: int = 64
    mppi_iterations: int = 4
    mppi_noise_std: float = 0.1    # x the action box width
    mppi_temperature: float = 0.5  # x the batch's cost spread (median - min)
    state_set: str = "calibrated"   # Algorithm 1's Sigma: "calibrated" (conformal) or "paper" (Sigma_NN)

    def check(self) -> None:
        require(0 < self.probability < 1, "probability", self.probability, "must be in (0, 1)")
        require(0 < self.delta < 1, "delta", self.delta, "must be in (0, 1)")
        require(0 < self.pso_budget_s <= 60, "pso_budget_s", self.pso_budget_s, "must be in (0, 60] s")
        require_range(self, "pso_particles", 1, 100_000)
        require_range(self, "pso_iterations", 0, 100_000)
        require_range(self, "grid_points", 3, 100_001)
        require_range(self, "coverage_samples", 1, 1_000_000)
        require(self.lifted_state in ("observed", "set"), "lifted_state", self.lifted_state,
                "must be 'observed' or 'set'")
        require(self.trust_weight >= 0, "trust_weight", self.trust_weight, "must be >= 0")
        require_range(self, "certify_every", 1, MAX_STEPS)
        require_range(self, "lookahead_steps", 1, MAX_STEPS)
        require(0 < self.horizon_box <= 0.5, "horizon_box", self.horizon_box, "must be in (0, 0.5]")
        require(self.action_rate_weight >= 0, "action_rate_weight", self.action_rate_weight,
                "must be >= 0")
        require_range(self, "cem_population", 2, 100_000)
        require(1 <= self.cem_elites <= self.cem_population, "cem_elites", self.cem_elites,
                "must be between 1 and cem_population")
        require_range(self, "cem_iterations", 1, 100_000)
        require(self.cem_init_std > 0, "cem_init_std", self.cem_init_std, "must be positive")
        require(0 <= self.cem_smoothing < 1, "cem_smoothing", self.cem_smoothing, "must be in [0, 1)")
        require_range(self, "mppi_samples", 2, 100_000)
        require_range(self, "mppi_iterations", 1, 100_000)
        require(self.mppi_noise_std > 0, "mppi_noise_std", self.mppi_noise_std, "must be positive")
        require(self.mppi_temperature > 0, "mppi_temperature", self.mppi_temperature,
                "must be positive")
        require(self.state_set in ("calibrated", "paper"), "state_set", self.state_set,
                "must be 'calibrated' or 'paper'")


@dataclass(frozen=True)
class Variant:
    """A named deployment setting: the deployment parameters it resolves to."""

    name: str
    deployment: Any


@dataclass(frozen=True)
class ShiftMap:
    """A two-parameter grid of deployment shifts (``[sweep.maps.NAME]``): x by y values."""

    name: str
    x: str
    y: str
    x_values: tuple[float, ...]
    y_values: tuple[float, ...]


@dataclass(frozen=True)
class Task:
    id: str
    scenario: str
    title: str
    path: Path
    episode: EpisodeSpec
    training: Any
    deployment: Any
    objective: Any
    policy: PolicySpec
    surrogate: SurrogateSpec
    adapter: AdapterSpec
    variants: tuple[tuple[str, dict], ...]
    sweep: tuple[tuple[str, tuple[float, ...]], ...]
    raw: dict = field(repr=False, compare=False, hash=False)
    maps: tuple[ShiftMap, ...] = ()

    @property
    def variant_names(self) -> list[str]:
        return [name for name, _ in self.variants]

    def variant(self, name: str | None = None) -> Variant:
        """A declared variant, or a derived one named ``BASE+key=value+...`` (see :meth:`derive`)."""
        name = name or DEFAULT_VARIANT
        base, *pairs = name.split(OVERRIDE_SEP)
        overrides = dict(self.variants).get(base)
        if overrides is None:
            raise TaskError(f"unknown variant {base!r} of task {self.id!r} "
                            f"(known: {', '.join(self.variant_names)})")
        v = Variant(base, dataclasses.replace(self.deployment, **overrides))
        if pairs:
            sets = []
            for pair in pairs:
                key, eq, value = pair.partition("=")
                if not eq:
                    raise TaskError(f"variant {name!r}: {pair!r} is not key=value")
                sets.append(f"deployment.{key}={value}")
            v = self.derive(base, sets)
        return v

    def derive(self, variant: str | None, sets: list[str]) -> Variant:
        """The variant with ``--set deployment.KEY=VALUE`` overrides applied, validated like a
        ``[variants.NAME]`` table; named ``BASE+key=value+...`` (keys sorted, values canonical),
        a file-name-safe name that :meth:`variant` reads back, so caches key on it."""
        from mjadapt.scenarios import scenario_module

        base = self.variant(variant)
        overrides: dict[str, Any] = {}
        for item in sets:
            key, eq, raw = item.partition("=")
            table, dot, field_name = key.strip().partition(".")
            if not eq or not dot or not field_name:
                raise TaskError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. deployment.speed=5.4")
            if table != "deployment":
                raise TaskError(f"--set {item!r}: only deployment parameters can be set "
                                f"(they define a variant); edit a copy of the task file for [{table}]")
            if field_name == "mjcf":
                raise TaskError(f"--set {item!r}: a variant changes parameters, not the model file")
            overrides[field_name] = _parse_value(raw.strip())
        where = f"{self.path.name}: --set deployment"
        try:
            params = build(scenario_module(self.scenario).DeploymentParams,
                           {**as_dict(base.deployment), **overrides}, where)
        except TaskError as err:  # "--set deployment speed = .." -> "--set deployment.speed = .."
            raise TaskError(str(err).replace(f"{where} ", f"{where}.", 1)) from None
        pairs = []
        for key in sorted(overrides):
            text = _canonical(getattr(params, key))
            if not _SAFE_VALUE.fullmatch(text):
                raise TaskError(f"--set deployment.{key}={overrides[key]!r}: values of a variant "
                                f"name may use only letters, digits and . _ -")
            pairs.append(f"{key}={text}")
        name = OVERRIDE_SEP.join([base.name, *pairs]) if pairs else base.name
        return Variant(name, params)

    def sweep_variant(self, parameter: str, value: float) -> Variant:
        """The default variant with one swept parameter set to ``value``."""
        base = self.variant(DEFAULT_VARIANT).deployment
        return Variant(f"sweep-{parameter}={value:g}", dataclasses.replace(base, **{parameter: value}))

    def point_variant(self, point: tuple[tuple[str, float], ...]) -> Variant:
        """The default variant with several parameters set (a point of a shift map)."""
        base = self.variant(DEFAULT_VARIANT).deployment
        name = "map-" + "-".join(f"{p}={v:g}" for p, v in point)
        return Variant(name, dataclasses.replace(base, **dict(point)))

    def fingerprint(self, *parts: Any) -> str:
        """Stable hash of the task id and the parts an artifact depends on (for caches)."""
        blob = json.dumps([self.id, [_jsonable(p) for p in parts]], sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def mjcf_path(self, name: str) -> Path:
        """This task's MJCF file ``name`` (see :func:`resolve_mjcf`)."""
        return resolve_mjcf(self.path, name)

    def describe(self, variant: str | None = None) -> dict:
        v = self.variant(variant)
        return {
            "task": self.id,
            "title": self.title,
            "path": str(self.path),
            "variant": v.name,
            "episode": as_dict(self.episode),
            "training": as_dict(self.training),
            "deployment": as_dict(v.deployment),
            "objective": as_dict(self.objective),
            "sweep": {k: list(vals) for k, vals in self.sweep},
        }


def _jsonable(obj: Any) -> Any:
    """Fields declared with metadata {"late": True} (added after artifacts were shipped) are
    hashed only when one of them leaves its default, so existing artifacts keep their keys."""
    if dataclasses.is_dataclass(obj):
        out = as_dict(obj)
        late = [f for f in dataclasses.fields(obj) if f.metadata.get("late")]
        if late and all(getattr(obj, f.name) == f.default for f in late):
            for f in late:
                out.pop(f.name)
        return out
    return obj


def task_path() -> list[Path]:
    """Folders searched for ``ID.toml``: ``$MJADAPT_TASK_PATH`` (in order), then the built-in tasks."""
    extra = [Path(p).expanduser() for p in os.environ.get(TASK_PATH_VAR, "").split(os.pathsep) if p]
    return list(dict.fromkeys([*extra, TASKS_DIR]))


def task_files() -> list[Path]:
    """One file per task id; an id earlier on the search path hides later ones."""
    found: dict[str, Path] = {}
    for folder in task_path():
        for path in sorted(folder.glob("*.toml")):
            found.setdefault(path.stem, path)
    return sorted(found.values(), key=lambda p: p.stem)


def task_ids() -> list[str]:
    return [p.stem for p in task_files()]


def is_task_path(spec: str | Path) -> bool:
    """A TASK argument naming a file (``./my-task.toml``), not an id."""
    spec = str(spec)
    return spec.endswith(".toml") or os.sep in spec or "/" in spec


def load_task(task_id: str | Path) -> Task:
    """A task by id (searched on :func:`task_path`) or by the path of a task file."""
    spec = str(task_id)
    if is_task_path(spec):
        path = Path(spec).expanduser()
        if not path.is_file():
            raise TaskError(f"{spec}: no such task file")
        return load_task_file(path)
    check_name("task", spec)
    for folder in task_path():
        path = folder / f"{spec}.toml"
        if path.is_file():
            return load_task_file(path)
    raise TaskError(f"unknown task {spec!r} (known: {', '.join(task_ids())}; "
                    f"or give a task file's path, or add its folder to ${TASK_PATH_VAR})")


def resolve_mjcf(task_file: Path, name: str) -> Path:
    """The MJCF file ``name`` of the task file at ``task_file`` (the one rule for model files).

    ``name`` is relative and has no ``..``; it is looked up in the ``mjcf/`` folder under the
    task file's folder, then in the one beside it (this repository's ``tasks/`` + ``mjcf/``
    layout), then in the built-in ``mjcf/``, and must resolve inside that folder.
    """
    where = f"{Path(task_file).name}: [deployment] mjcf"
    rel = Path(name)
    if not name.strip() or rel.is_absolute() or ".." in rel.parts:
        raise TaskError(f"{where} = {name!r}: must name a file inside an mjcf/ folder (relative, no '..')")
    folder = Path(task_file).resolve().parent
    candidates = list(dict.fromkeys([folder / "mjcf", folder.parent / "mjcf", MJCF_DIR.resolve()]))
    for mjcf_dir in candidates:
        path = (mjcf_dir / rel).resolve()
        if path.is_relative_to(mjcf_dir.resolve()) and path.is_file():
            return path
    raise TaskError(f"{where} = {name!r}: no such file in {' or '.join(str(c) for c in candidates)}")


#: Joins a base variant and its overrides in a derived variant's name.
OVERRIDE_SEP = "+"
_SAFE_VALUE = re.compile(r"[A-Za-z0-9._-]+")


def _parse_value(raw: str) -> Any:
    """A ``--set`` value as TOML reads it (``5.4``, ``true``, ``[1, 2]``, ``"x"``); else the string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _canonical(value: Any) -> str:
    """The exact, file-name-safe text of a parameter value (shortest round-trip repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, tuple):
        return "_".join(_canonical(v) for v in value)
    return str(value)


def load_task_file(path: Path) -> Task:
    from mjadapt.scenarios import scenario_module

    path = Path(path)
    name = path.name
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise TaskError(f"{name}: cannot read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise TaskError(f"{name}: not valid TOML: {err}") from None

    known = {"id", "scenario", "title", "episode", "training", "deployment", "objective",
             "policy", "surrogate", "adapter", "variants", "sweep"}
    for key in data:
        if key not in known:
            raise TaskError(f"{name}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    for key in ("id", "scenario", "episode", "training", "deployment", "surrogate"):
        if key not in data:
            raise TaskError(f"{name}: missing field {key!r}")
    task_id = data["id"]
    if isinstance(task_id, str):
        try:
            check_name("id", task_id)
        except TaskError as err:
            raise TaskError(f"{name}: {err}") from None
    if task_id != path.stem:
        raise TaskError(f"{name}: id = {task_id!r}: must equal the file name {path.stem!r}")
    try:
        scenario = scenario_module(data["scenario"])
    except KeyError as err:
        raise TaskError(f"{name}: scenario = {data['scenario']!r}: {err.args[0]}") from None

    episode = build(EpisodeSpec, data["episode"], f"{name}: [episode]")
    if tuple(episode.state_names) != tuple(scenario.STATE_NAMES):
        raise TaskError(f"{name}: [episode] state_names = {list(episode.state_names)!r}: "
                        f"scenario {data['scenario']!r} observes {list(scenario.STATE_NAMES)!r}")
    training = build(scenario.TrainingParams, data["training"], f"{name}: [training]")
    deployment = build(scenario.DeploymentParams, data["deployment"], f"{name}: [deployment]")
    resolve_mjcf(path, deployment.mjcf)
    if getattr(deployment, "physics_timestep", 0) > episode.dt:
        raise TaskError(f"{name}: [deployment] physics_timestep = {deployment.physics_timestep!r}: "
                        f"must be <= the control step [episode] dt = {episode.dt!r}")
    objective = build(scenario.ObjectiveParams, data.get("objective", {}), f"{name}: [objective]")
    policy = build(PolicySpec, data.get("policy", {}), f"{name}: [policy]")
    surrogate = build(SurrogateSpec, data["surrogate"], f"{name}: [surrogate]")
    adapter = build(AdapterSpec, data.get("adapter", {}), f"{name}: [adapter]")

    raw_variants = data.get("variants", {})
    if not isinstance(raw_variants, dict):
        raise TaskError(f"{name}: variants = {raw_variants!r}: expected tables [variants.NAME]")
    for required in (DEFAULT_VARIANT, "nominal"):
        if required not in raw_variants:
            raise TaskError(f"{name}: [variants]: missing variant {required!r}")
    deployment_table = dict(data["deployment"])
    variants = []
    for vname, overrides in raw_variants.items():
        where = f"{name}: [variants.{vname}]"
        _check_table_name(name, "variants", "variant", vname)
        if not isinstance(overrides, dict):
            raise TaskError(f"{where} = {overrides!r}: expected a table")
        if "mjcf" in overrides:
            raise TaskError(f"{where} mjcf: a variant changes parameters, not the model file")
        merged = build(scenario.DeploymentParams, {**deployment_table, **overrides}, where)
        changed = {k: getattr(merged, k) for k in overrides}
        variants.append((vname, changed))

    raw_sweep, raw_maps = data.get("sweep", {}), {}
    if isinstance(raw_sweep, dict):   # [sweep.maps.NAME]: two-parameter grids, parsed below
        raw_maps = raw_sweep.get("maps", {})
        raw_sweep = {k: v for k, v in raw_sweep.items() if k != "maps"}
    if not isinstance(raw_sweep, dict) or not raw_sweep:
        raise TaskError(f"{name}: [sweep]: declare at least one swept deployment parameter")
    sweep = []
    numeric = {f.name for f in dataclasses.fields(scenario.DeploymentParams) if f.type in ("float", float)}
    for param, values in raw_sweep.items():
        where = f"{name}: [sweep] {param}"
        if param not in numeric:
            raise TaskError(f"{where}: not a numeric deployment parameter (known: {', '.join(sorted(numeric))})")
        if not isinstance(values, list) or len(values) < 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise TaskError(f"{where} = {values!r}: expected a list of at least two numbers")
        for v in values:
            build(scenario.DeploymentParams, {**deployment_table, param: v}, f"{where} value")
        sweep.append((param, tuple(float(v) for v in values)))
    maps = _shift_maps(name, raw_maps, dict(sweep), scenario, deployment_table)

    return Task(id=task_id, scenario=data["scenario"], title=str(data.get("title", task_id)),
                path=path, episode=episode, training=training, deployment=deployment,
                objective=objective, policy=policy, surrogate=surrogate, adapter=adapter,
                variants=tuple(variants), sweep=tuple(sweep), raw=data, maps=maps)


def _check_table_name(file: str, table: str, kind: str, value: str) -> None:
    """A name declared as a table key (a variant, a map) follows the one name pattern."""
    try:
        check_name(kind, value)
    except TaskError as err:
        raise TaskError(f"{file}: [{table}]: {err}") from None


def _shift_maps(name: str, raw: Any, sweep: dict, scenario, deployment_table: dict) -> tuple[ShiftMap, ...]:
    """``[sweep.maps.NAME] x = "p", y = "q"`` (values: the [sweep] lists of p and q, or
    ``x_values`` / ``y_values``), checked like the one-parameter sweep."""
    if not isinstance(raw, dict):
        raise TaskError(f"{name}: [sweep] maps = {raw!r}: expected tables [sweep.maps.NAME]")
    out = []
    for mname, spec in raw.items():
        where = f"{name}: [sweep.maps.{mname}]"
        _check_table_name(name, "sweep.maps", "map", mname)
        if not isinstance(spec, dict):
            raise TaskError(f"{where} = {spec!r}: expected a table with x and y")
        unknown = set(spec) - {"x", "y", "x_values", "y_values"}
        if unknown:
            raise TaskError(f"{where}: unknown key {sorted(unknown)[0]!r} (known: x, x_values, y, y_values)")
        axes = []
        for axis in ("x", "y"):
            param = spec.get(axis)
            if param not in sweep:
                raise TaskError(f"{where} {axis} = {param!r}: must name a swept parameter "
                                f"(known: {', '.join(sweep)})")
            values = spec.get(f"{axis}_values", list(sweep[param]))
            if not isinstance(values, list) or len(values) < 2 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise TaskError(f"{where} {axis}_values = {values!r}: expected a list of at least two numbers")
            for v in values:
                build(scenario.DeploymentParams, {**deployment_table, param: v}, f"{where} {axis}_values")
            axes.append((param, tuple(sorted(float(v) for v in values))))
        if axes[0][0] == axes[1][0]:
            raise TaskError(f"{where}: x and y name the same parameter {axes[0][0]!r}")
        out.append(ShiftMap(mname, axes[0][0], axes[1][0], axes[0][1], axes[1][1]))
    return tuple(out)

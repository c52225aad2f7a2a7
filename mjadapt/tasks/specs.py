"""The generic tables of a task file as frozen dataclasses: episode, policy, surrogates,
adapters and bench settings (the scenario declares its own training, deployment and
objective tables). Each ``check()`` rejects impossible values with a one-line message
(see :mod:`mjadapt.schema`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from mjadapt.schema import require, require_layers, require_range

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
    # the actuators' slew-rate limit (action units per second, one per action; inf: none):
    # every optimiser searches |a_t - a_{t-1}| <= limit * dt (adapters.base.step_box)
    action_rate_limit: tuple[float, ...] = field(default=(), metadata={"late": True, "allow_inf": True})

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
        require(len(self.action_rate_limit) in (0, m), "action_rate_limit", self.action_rate_limit,
                f"needs {m} entries (one per action, in units per second) or none")
        require(all(r > 0 for r in self.action_rate_limit), "action_rate_limit", self.action_rate_limit,
                "limits must be > 0 (inf: no limit on that action)")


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
    oracle_search: str = "dense"   # sim-oracle's mesh argmin: "dense" (every point) or "descent"
    #   (the same argmin where the cost is unimodal on each mesh: smooth, contact-free physics)
    lifted_state: str = "observed"
    trust_weight: float = 0.0
    coverage_samples: int = 256
    certify_every: int = 1
    lookahead_steps: int = 10      # H of the default roster's lookahead combinations (@H)
    action_rate_weight: float = 0.0   # w in every optimiser's w ||a_t - a_{t-1}||^2 (Objective)
    # the action box EVERY optimiser searches: "full" (the bounds) or a fraction f: pi*(s_t) +-
    # f x range, shifted inside the bounds (adapters.base.step_box); before #31 only lifted-sdp@H
    # searched pi* +- 0.1 x range (then `horizon_box`)
    action_box: float | str = "full"
    cem_population: int = 64       # CEM: sequences per iteration
    cem_elites: int = 8
    cem_iterations: int = 4
    cem_init_std: float = 0.25     # x the action box width (PETS: width / 4)
    cem_smoothing: float = 0.1     # new = a * old + (1 - a) * elite fit
    icem_beta: float = 2.0         # iCEM: power-law exponent of its coloured noise (0 = white)
    icem_keep_elites: float = 0.3  # iCEM: fraction of the elites kept for the next iteration / step
    mppi_samples: int = 64
    mppi_iterations: int = 4
    mppi_noise_std: float = 0.1    # x the action box width
    mppi_temperature: float = 0.5  # x the batch's cost spread (median - min)
    state_set: str = "calibrated"   # Algorithm 1's Sigma: "calibrated" (conformal) or "paper" (Sigma_NN)
    # ~online methods (surrogates/online.py): memory 1/(1 - forgetting) steps of the last-layer
    # least squares, the nominal prior's weight in transitions, the adaptive-conformal rate.
    # Chosen on mu_NN's one-step error along pi*'s own deployment stream (car and cruise,
    # deploy and the scheduled variants; docs/design.md §3.13), not on any adapter's tracking.
    online_forgetting: float = 0.99
    online_prior_samples: float = 2.0
    online_conformal_rate: float = 0.05

    def check(self) -> None:
        require(0 < self.probability < 1, "probability", self.probability, "must be in (0, 1)")
        require(0 < self.delta < 1, "delta", self.delta, "must be in (0, 1)")
        require(0 < self.pso_budget_s <= 60, "pso_budget_s", self.pso_budget_s, "must be in (0, 60] s")
        require_range(self, "pso_particles", 1, 100_000)
        require_range(self, "pso_iterations", 0, 100_000)
        require_range(self, "grid_points", 3, 100_001)
        require(self.oracle_search in ("dense", "descent"), "oracle_search", self.oracle_search,
                "must be 'dense' or 'descent'")
        require_range(self, "coverage_samples", 1, 1_000_000)
        require(self.lifted_state in ("observed", "set"), "lifted_state", self.lifted_state,
                "must be 'observed' or 'set'")
        require(self.trust_weight >= 0, "trust_weight", self.trust_weight, "must be >= 0")
        require_range(self, "certify_every", 1, MAX_STEPS)
        require_range(self, "lookahead_steps", 1, MAX_STEPS)
        require(self.action_box == "full" or (not isinstance(self.action_box, str) and 0 < self.action_box <= 0.5),
                "action_box", self.action_box, "must be \"full\" or a fraction of the range in (0, 0.5]")
        require(self.action_rate_weight >= 0, "action_rate_weight", self.action_rate_weight,
                "must be >= 0")
        require_range(self, "cem_population", 2, 100_000)
        require(1 <= self.cem_elites <= self.cem_population, "cem_elites", self.cem_elites,
                "must be between 1 and cem_population")
        require_range(self, "cem_iterations", 1, 100_000)
        require(self.cem_init_std > 0, "cem_init_std", self.cem_init_std, "must be positive")
        require(0 <= self.cem_smoothing < 1, "cem_smoothing", self.cem_smoothing, "must be in [0, 1)")
        require(0 <= self.icem_beta <= 4, "icem_beta", self.icem_beta, "must be in [0, 4]")
        require(0 <= self.icem_keep_elites <= 1, "icem_keep_elites", self.icem_keep_elites,
                "must be in [0, 1]")
        require_range(self, "mppi_samples", 2, 100_000)
        require_range(self, "mppi_iterations", 1, 100_000)
        require(self.mppi_noise_std > 0, "mppi_noise_std", self.mppi_noise_std, "must be positive")
        require(self.mppi_temperature > 0, "mppi_temperature", self.mppi_temperature,
                "must be positive")
        require(self.state_set in ("calibrated", "paper"), "state_set", self.state_set,
                "must be 'calibrated' or 'paper'")
        require(0.5 <= self.online_forgetting <= 1, "online_forgetting", self.online_forgetting,
                "must be in [0.5, 1] (1: no forgetting)")
        require(0 < self.online_prior_samples <= 1e6, "online_prior_samples", self.online_prior_samples,
                "must be in (0, 1e6]")
        require(0 <= self.online_conformal_rate <= 1, "online_conformal_rate",
                self.online_conformal_rate, "must be in [0, 1] (0: kappa fixed)")


#: What the adapters' objective tracks (``[objective] tracking``): tau_opt(t+k) itself, or its path.
TRACKING_KINDS = ("time", "path")


@dataclass(frozen=True)
class TrackingSpec:
    """What every optimiser's objective (and eq. 12) tracks: ``[objective] tracking`` and
    ``path_progress_weight``. Not pi*'s objective, so neither pi* nor the surrogates depend
    on it (their keys do not hash it); ``--set objective.tracking=path`` names a variant.

    "time": ||tau_opt(t+k) - s_{t+k}||^2 (the paper's eq. mainopt). "path" (scenarios with a
    path, the car): the squared distance of the position to tau_opt's path (nearest point),
    the heading error to tau_opt's heading there, and path_progress_weight x the arc-length
    difference to tau_opt(t+k) (adapters.base.PathTerms)."""

    tracking: str = "time"
    path_progress_weight: float = 0.1

    def check(self) -> None:
        require(self.tracking in TRACKING_KINDS, "tracking", self.tracking,
                f"must be one of {', '.join(repr(k) for k in TRACKING_KINDS)}")
        require(0 <= self.path_progress_weight <= 100, "path_progress_weight", self.path_progress_weight,
                "must be in [0, 100]")


@dataclass(frozen=True)
class BenchSpec:
    """How ``mjadapt bench`` treats this task (``[bench]``), so that a new task needs no
    bench edit. It chooses which runs the bench makes, never what a run computes."""

    quick_steps: int = 60          # --quick horizon: short, but long enough for every method to act
    seeds: int = 3                 # seeds 0..K-1 of a full bench without --seeds
    sweep: bool = True             # the full bench runs this task's one-parameter [sweep]
    sweep_skip_reason: str = ""    # with sweep = false: why (a note in the results README)
    paper_collision_s: float | None = None   # the paper's collision time without adaptation (s)
    safety_variants: tuple[str, ...] = ()    # variants the full bench runs with its safety methods
    # variants the full bench also runs the whole roster on (main jobs beside deploy, the
    # task's seeds), e.g. "deploy+tracking=path" (the path objective), "slew-limited" (a rate limit)
    variants: tuple[str, ...] = ()
    # the same on the first seed only: stated options of a setting, e.g. "deploy+action_box=full"
    option_variants: tuple[str, ...] = ()

    def check(self) -> None:
        require_range(self, "quick_steps", 1, MAX_STEPS)
        both = self.variants + self.option_variants
        require(len(set(both)) == len(both), "option_variants" if self.option_variants else "variants",
                both, "names a variant twice (variants and option_variants together)")
        require_range(self, "seeds", 1, 1000)
        if self.sweep:
            require(not self.sweep_skip_reason, "sweep_skip_reason", self.sweep_skip_reason,
                    "only with sweep = false")
        else:
            require(bool(self.sweep_skip_reason.strip()), "sweep", self.sweep,
                    "needs sweep_skip_reason: why the full bench leaves the sweep out")
        require(self.paper_collision_s is None or self.paper_collision_s > 0, "paper_collision_s",
                self.paper_collision_s, "must be positive (s)")

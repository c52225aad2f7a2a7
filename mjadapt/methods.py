"""Method specs ``OPTIMISER[@H][~online][+cmp][+safe]`` and the one path that composes them.

A method is a composition, not a class: an optimiser (one file in
``mjadapt/adapters/``, one registry line) proposes a candidate for an
:class:`~mjadapt.adapters.base.Objective` whose horizon H is a parameter, and
``+cmp`` wraps any optimiser in Algorithm 1's comparison step, eq. (12):
keep the candidate only if mu*_NN predicts it tracks tau_opt(t+1) better than
pi*. ``+safe`` puts a safety filter after both (mjadapt.safety.world): an action is
applied only if the world tube of [a, backup, ...] over the task's safety horizon stays
inside its hard constraints. ``~online`` swaps the fixed surrogates for ones that start
from the ``nominal`` variant's and learn from the episode's own transitions
(:mod:`mjadapt.surrogates.online`), for the optimiser's model and +cmp's mu*_NN alike.
``@1`` (the default) is the paper's eq. (mainopt); the paper's Algorithm 1 is
``paper-sdp+cmp``. Every component applies to every optimiser that can honour it; the
parser rejects what an optimiser cannot honour in one line, so that any difference in a
table is the effect of one named component.

Specs are parsed once, where they enter (:func:`resolve`: the CLI's strings, a bench
job's list); from there :class:`MethodSpec` objects travel to the runner and the
episode loop. Metrics and recordings name a method by its resolved spec
(:attr:`MethodSpec.text`) and its :attr:`MethodSpec.components`.
"""

from __future__ import annotations

import dataclasses
import re
import time
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from mjadapt.adapters import OPTIMISERS, optimiser_class, optimiser_traits
from mjadapt.adapters.base import (Context, Decision, Objective, StepInput, checked_decision,
                                   compare_with_policy, step_box)
from mjadapt.adapters.plugins import is_plugin
from mjadapt.schema import TaskError

#: Preset names -> specs (the only table of them). Metrics show the resolved spec.
ALIASES = {
    "grid-lookahead": "grid@10",
    "sim-oracle-lookahead": "sim-oracle@10",
}

#: H of the default roster's lookahead combinations when no task is given
#: (a task's own is its ``[adapter] lookahead_steps``).
ROSTER_HORIZON = 10

_SUFFIX = re.compile(r"([@+~])([^@+~]*)")


@dataclass(frozen=True)
class MethodSpec:
    """A parsed, validated method spec."""

    optimiser: str
    horizon: int = 1
    compare: bool = False
    safe: bool = False                  # +safe: the safety filter after the method (and eq. 12)
    online: bool = False                # surrogates learn from the episode (surrogates/online.py)
    model: str | None = "mu"            # what the optimiser's objective rolls through
    given: str = field(default="", compare=False)   # as typed (may be an alias)

    @property
    def text(self) -> str:
        """The canonical spec: ``OPTIMISER[@H][~online][+cmp][+safe]`` with @1 omitted."""
        return self.optimiser + (f"@{self.horizon}" if self.horizon != 1 else "") + \
            ("~online" if self.online else "") + ("+cmp" if self.compare else "") + \
            ("+safe" if self.safe else "")

    @property
    def components(self) -> dict:
        model = f"{self.model}~online" if self.online else self.model
        return {"optimiser": self.optimiser, "model": model, "horizon": self.horizon,
                "compare": self.compare, "safe": self.safe}

    @property
    def needs_surrogates(self) -> bool:
        """Its optimiser reads a surrogate, +cmp reads mu*_NN, or +safe reads mu_NN's tubes."""
        return optimiser_traits(self.optimiser).needs_surrogates or self.compare or self.safe

    def __str__(self) -> str:
        return self.text


def parse_spec(text: str | MethodSpec, _given: str | None = None) -> MethodSpec:
    """``OPTIMISER[@H][~online][+cmp][+safe]`` -> MethodSpec; a bad spec raises a one-line TaskError."""
    if isinstance(text, MethodSpec):
        return text
    given = _given or str(text).strip()
    where = f"method {given!r}"
    m = re.match(r"[^@+~]*", str(text).strip())
    name, rest = m.group(0), str(text).strip()[m.end():]
    if name in ALIASES and _given is None:
        return parse_spec(ALIASES[name] + rest, given)
    if not name:
        raise TaskError(f"{where}: no optimiser (expected OPTIMISER[@H][~online][+cmp][+safe], e.g. grid@10+cmp)")
    if name not in OPTIMISERS and not is_plugin(name):
        raise TaskError(f"{where}: unknown optimiser {name!r} (known: {', '.join(OPTIMISERS)}; "
                        f"presets: {', '.join(f'{k}={v}' for k, v in ALIASES.items())}; "
                        f"plug-ins: `mjadapt list --methods`, or module.path:Class)")
    horizon, compare, safe, online, pos = None, False, False, False, 0
    for sm in _SUFFIX.finditer(rest):
        if sm.start() != pos:
            break
        pos = sm.end()
        sign, word = sm.groups()
        if sign == "@":
            if horizon is not None:
                raise TaskError(f"{where}: duplicate horizon suffix '@{word}' (one @H at most)")
            if not re.fullmatch(r"[0-9]+", word) or int(word) < 1:
                raise TaskError(f"{where}: horizon '@{word}' must be an integer >= 1")
            horizon = int(word)
        elif sign == "~":
            if word != "online":
                raise TaskError(f"{where}: unknown suffix '~{word}' (known: ~online)")
            if online:
                raise TaskError(f"{where}: duplicate suffix '~online'")
            online = True
        elif word == "cmp":
            if compare:
                raise TaskError(f"{where}: duplicate suffix '+cmp'")
            compare = True
        elif word == "safe":
            if safe:
                raise TaskError(f"{where}: duplicate suffix '+safe'")
            safe = True
        else:
            raise TaskError(f"{where}: unknown suffix '+{word}' (known: @H, ~online, +cmp, +safe)")
    if pos != len(rest):
        raise TaskError(f"{where}: cannot read {rest[pos:]!r} (expected OPTIMISER[@H][~online][+cmp][+safe])")
    horizon = 1 if horizon is None else horizon
    cls = _optimiser(name, where)    # a built-in's traits, or an entry point's or module.path:Class's class
    if cls.max_horizon is not None and horizon > cls.max_horizon:
        raise TaskError(f"{where}: horizon > {cls.max_horizon} not supported by {name}")
    if compare and not cls.comparable:
        raise TaskError(f"{where}: +cmp does not apply to {name} (it proposes pi* itself)")
    if online and not (cls.needs_surrogates and cls.model in ("mu", "deep")):
        raise TaskError(f"{where}: ~online does not apply to {name} (it reads no learned surrogate)")
    return MethodSpec(name, horizon, compare, safe, online=online, model=cls.model, given=given)


def _optimiser(name: str, where: str):
    """What the spec may ask of its optimiser (:func:`~mjadapt.adapters.optimiser_traits`: no
    adapter module is imported for a built-in); a plug-in's one-line error is prefixed with the spec."""
    try:
        return optimiser_traits(name)
    except TaskError as err:
        raise TaskError(f"{where}: {err}") from None


#: What the default roster leaves out of the full factorial grid, and why (measured on the
#: car, 2 cores). Every spec here still runs by name (``--method lifted-sdp@10``).
ROSTER_EXCLUDED = {
    # H = 1: the same problem another roster member already solves
    ("lifted-sdp-seq", 1): "a one-action sequence is lifted-sdp",
    ("cem-deep", 1): "a one-step search over mu*_NN is pso-deep's problem",
    ("mppi-deep", 1): "a one-step search over mu*_NN is pso-deep's problem",
    ("icem", 1): "a one-action sequence has no smoothness to sample: cem's problem",
    ("smppi", 1): "a one-action sequence has no smoothness to sample: mppi's problem",
    # an entry that cannot differ from another (issue #36, roster hygiene)
    ("pso-p95", 1): "pso with paper-sdp's measured p95 as its budget, which never bound: its rows equal "
                    "pso's on every task (results at 8e905f9)",
    # H > 1: decision times that rule out a 2000-step cruise episode in a benchmark
    ("paper-sdp", "H"): "Theorem 1 on the 10-step net: ~100 s per decision",
    ("lifted-sdp-seq", "H"): "a 10-action box cannot be split finely enough: > 1.8 s per decision on the car",
    ("pso-deep", "H"): "24 x 30 ten-step rollouts of the deep net per decision",
    ("pso-p95", "H"): "its budget is paper-sdp's one-step p95, meaningless for a 10-step search",
    ("cem-deep", "H"): "~0.2 s per decision; exploits mu*_NN (tracking 3.4 on the car at w = 0)",
    ("mppi-deep", "H"): "~0.2 s per decision, as cem-deep",
}


#: The ``~online`` methods of the default roster: online variants of a few key methods beside
#: their fixed counterparts (the shift maps' two and the best planner with +cmp), not the whole
#: factorial grid again. paper-sdp is left out: Theorem 1's cvxpy program would be compiled
#: again after every update (~0.2 s a step). Every other ``~online`` spec still runs by name.
ONLINE_ROSTER = ("lifted-sdp~online+cmp", "grid@10~online+cmp", "cem@10~online")


def default_roster(task=None) -> list[str]:
    """The factorial roster: every optimiser with and without +cmp at H = 1, and every
    optimiser that honours a horizon at H = the task's ``lookahead_steps`` (with and
    without), less :data:`ROSTER_EXCLUDED` (duplicates and combinations too slow to bench);
    then :data:`ONLINE_ROSTER`."""
    h = task.adapter.lookahead_steps if task is not None else ROSTER_HORIZON
    out = []
    for name in OPTIMISERS:
        cls = optimiser_traits(name)
        horizons = [1] + ([h] if h > 1 and (cls.max_horizon is None or cls.max_horizon >= h) else [])
        for hh in horizons:
            if (name, 1 if hh == 1 else "H") in ROSTER_EXCLUDED:
                continue
            for cmp in ([False, True] if cls.comparable else [False]):
                out.append(MethodSpec(name, hh, cmp, model=cls.model).text)
    return out + [parse_spec(s).text for s in ONLINE_ROSTER]


def sort_key(spec: str | MethodSpec) -> tuple:
    """Registry order of the optimiser (plug-ins after the built-ins, by name), then H, then
    without/with +cmp, then +safe, each fixed then ~online (for tables); specs this checkout
    cannot parse last."""
    try:
        s = parse_spec(spec)
    except TaskError:
        return (len(OPTIMISERS) + 1, "", 0, 0, 0, 0, str(spec))
    if s.optimiser not in OPTIMISERS:
        return (len(OPTIMISERS), s.optimiser, s.horizon, s.compare, s.safe, s.online, s.text)
    return (list(OPTIMISERS).index(s.optimiser), "", s.horizon, s.compare, s.safe, s.online, s.text)


class Method:
    """One spec made runnable: the optimiser, its objective at horizon H, +cmp and +safe around it.

    budget_ms: for an optimiser with ``budget_from`` (pso-p95), the decision-time budget
    the runner measured for it (that optimiser's p95 in the same run); None: its default.
    world: the episode's :class:`~mjadapt.safety.world.WorldSets`, whose filter ``+safe``
    applies (and whose online tube radius it reads).
    """

    def __init__(self, context: Context, spec: MethodSpec, budget_ms: float | None = None, world=None):
        if not isinstance(spec, MethodSpec):
            raise TypeError(f"Method takes a parsed MethodSpec (methods.parse_spec), not {spec!r}")
        cls = optimiser_class(spec.optimiser)
        if budget_ms is not None and cls.budget_from is None:
            raise ValueError(f"method {spec.text!r}: its optimiser takes no measured budget")
        self.spec = spec
        self.context = context
        extra = {} if cls.budget_from is None else {"budget_ms": budget_ms}
        self.optimiser = cls(context, spec.horizon, **extra)
        if spec.safe and world is None:
            raise TaskError(f"method {spec.text!r}: +safe needs the task's [safety] table and surrogates")
        self.world = world
        self.needs_env = self.optimiser.needs_env
        self.needs_surrogates = self.spec.needs_surrogates

    @property
    def rate_weight(self) -> float | None:
        """The action-rate weight in this method's objective (None: it cannot take one)."""
        if not self.optimiser.rate_penalty:
            return None
        return float(self.context.task.adapter.action_rate_weight)

    def reset(self) -> None:
        self.optimiser.reset()

    def model_updated(self) -> None:
        """The ``~online`` surrogates changed after a step (see Optimiser.model_updated)."""
        self.optimiser.model_updated()

    def objective(self, step: StepInput) -> Objective:
        h = self.spec.horizon
        if h > 1 and step.future is not None and len(step.future):
            targets = np.asarray(step.future[:h], float)
        else:
            targets = np.asarray(step.target, float)[None]
        path = self.context.path     # None: time tracking (the task's [objective] tracking)
        return Objective(np.asarray(step.state, float), targets,
                         None if step.prev_action is None else np.asarray(step.prev_action, float),
                         self.rate_weight or 0.0,
                         None if path is None else path.terms(step.k + 1, len(targets)))

    def act(self, step: StepInput) -> Decision:
        """The optimiser's proposal in the step's search box, then eq. (12) with its objective."""
        start = time.perf_counter()
        searches = getattr(self.optimiser, "searches", True)   # plug-ins search the box too
        if searches:
            step = dataclasses.replace(step, box=step_box(self.context, step))
        objective = self.objective(step)
        d = checked_decision(self.optimiser.propose(step, objective), step.policy_action)
        if d.fallback:
            d.action = np.asarray(step.policy_action, float)
        elif self.spec.compare and d.rule is None:
            candidate = step.box.clip(np.asarray(d.action, float).reshape(-1))
            d.action, used = compare_with_policy(self.context, step, candidate, objective)
            d.kept_policy = not used
            d.info["candidate"] = candidate
        if searches:   # every applied action of an optimiser lies in its box (pi*'s fallback too)
            d.action = step.box.clip(np.asarray(d.action, float).reshape(-1))
        if self.spec.safe:   # after everything that proposes, on exactly what would be applied
            proposal = np.clip(np.asarray(d.action, float).reshape(-1), self.context.low, self.context.high)
            d.action, d.info["safety"] = self.world.filter(step.state, proposal, step.policy_action)
        timed = self.optimiser.timed or self.spec.safe
        d.solve_ms = (time.perf_counter() - start) * 1e3 if timed else None
        return d


def resolve(specs: Iterable[str | MethodSpec] | None, task=None) -> list[MethodSpec]:
    """The one parse of a run's methods: requested specs (or the task's default roster),
    repeats dropped, in the order given except that an optimiser another one takes its
    budget from runs first (paper-sdp before pso-p95: the runner measures it and passes
    the budget). A bad spec, one whose optimiser does not import, or ``+safe`` on a task
    without a ``[safety]`` table is a TaskError.
    With a task, a horizon beyond its episode is capped at it (no target lies further ahead):
    ``grid@1000000`` on a 500-step task resolves to, and is named, ``grid@500``."""
    try:
        unique = check_specs(specs, task)
        sources = {optimiser_class(p.optimiser).budget_from for p in unique} - {None}
    except ImportError as err:
        raise TaskError(f"methods {specs!r}: not available in this build ({err})") from None
    return sorted(unique, key=lambda p: p.optimiser not in sources)


def check_specs(specs: Iterable[str | MethodSpec] | None, task=None) -> list[MethodSpec]:
    """:func:`resolve`'s checks without importing a built-in optimiser (the CLI's door: one-line
    errors before torch and cvxpy load): the parsed specs (capped at the task's episode), repeats
    dropped, in the order given; plug-ins are imported and checked as always."""
    parsed = [_capped(parse_spec(s), task) for s in (specs or default_roster(task))]
    if task is not None and task.safety is None:
        unsafe = [p.text for p in parsed if p.safe]
        if unsafe:
            raise TaskError(f"method {unsafe[0]!r}: +safe needs a [safety] table in the task file "
                            f"{task.path.name}")
    return list({p.text: p for p in parsed}.values())


def _capped(spec: MethodSpec, task) -> MethodSpec:
    """``spec`` with its horizon capped at the task's episode length."""
    if task is None or spec.horizon <= task.episode.steps:
        return spec
    return dataclasses.replace(spec, horizon=task.episode.steps)


__all__ = ["ALIASES", "MethodSpec", "Method", "parse_spec", "default_roster", "sort_key", "resolve", "check_specs",
           "ROSTER_EXCLUDED", "ROSTER_HORIZON", "ONLINE_ROSTER"]

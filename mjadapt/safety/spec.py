"""The ``[safety]`` table of a task file: declared constraints, the safety horizon, the backup.

A task declares what "safe" means in its own state coordinates, in a form that can be
checked *exactly* on an ellipsoid (constraints.py):

    [safety]
    horizon = 50                 # H_s: control steps a tube must stay safe for
    backup_action = [-3.0]       # an action of the box, or "hold" (the candidate held)
    online_rate = 0.0            # eta of the online radius; 0: the rule (tubes.online_rate)
    search_points = 21           # backup search: grid points per action dimension
    model_domain = ["a_lead"]    # states whose range in mu_NN's data bounds where a tube is
                                 # trusted: a real state outside it certifies nothing (the backup)

    [safety.constraints.collision]     # a . s <= bound
    coefficients = { d_rel = -1.0 }
    bound = 0.0
    hard = true                        # hard: +safe enforces it; soft: reported only
    arrest = true                      # the backup must also arrest the approach within H_s
    clearance = 2.0                    # the check certifies g <= -clearance (a violation is still g > 0)

    [safety.constraints.road]          # |y - y_r(x)| <= half_width (car scenarios)
    kind = "road"
    half_width = 1.0

Every field is validated like the rest of a task file: a bad one is a one-line
TaskError naming the file, table, field and value.
"""

from __future__ import annotations

from dataclasses import dataclass

from mjadapt.schema import TaskError, build, check_name, require, require_range

CONSTRAINT_KINDS = ("halfspace", "road")
MAX_HORIZON = 1000


@dataclass(frozen=True)
class _ConstraintTable:
    """One ``[safety.constraints.NAME]`` table but its ``coefficients`` (checked by parse_safety)."""

    kind: str = "halfspace"
    hard: bool = True
    bound: float = 0.0
    half_width: float = 0.0
    arrest: bool = False
    clearance: float = 0.0

    def check(self) -> None:
        require(self.kind in CONSTRAINT_KINDS, "kind", self.kind, f"must be one of {', '.join(CONSTRAINT_KINDS)}")
        require(self.clearance >= 0, "clearance", self.clearance, "must be non-negative (the constraint's units)")
        if self.clearance:
            require(self.hard, "clearance", self.clearance, "only a hard constraint is checked, so only it has a clearance")
        if self.kind == "road":
            require(self.half_width > 0, "half_width", self.half_width, "must be positive (m)")
        if self.arrest:
            require(self.kind == "halfspace" and self.hard, "arrest", self.arrest,
                    "only a hard halfspace constraint can require the backup to arrest its approach")


@dataclass(frozen=True)
class ConstraintSpec:
    """A declared constraint: ``coefficients . s <= bound`` or the road band."""

    name: str
    kind: str
    hard: bool
    coefficients: tuple[tuple[str, float], ...] = ()
    bound: float = 0.0
    half_width: float = 0.0
    arrest: bool = False     # the backup's tube must end with this constraint's value not rising
    clearance: float = 0.0   # the safety check certifies a tube only with g <= -clearance on it


@dataclass(frozen=True)
class _SafetyTable:
    horizon: int = 10
    backup_action: tuple[float, ...] | str = "hold"
    online_rate: float = 0.0
    search_points: int = 21
    model_domain: tuple[str, ...] = ()

    def check(self) -> None:
        require_range(self, "horizon", 1, MAX_HORIZON)
        require(0 <= self.online_rate <= 1, "online_rate", self.online_rate,
                "must be in [0, 1] (0: the rule eta = ln 3 / (0.05 T))")
        require_range(self, "search_points", 2, 1001)
        if isinstance(self.backup_action, str):
            require(self.backup_action == "hold", "backup_action", self.backup_action,
                    "must be an action (a list of numbers) or \"hold\"")


@dataclass(frozen=True)
class SafetySpec:
    """The validated ``[safety]`` table."""

    horizon: int
    backup_action: tuple[float, ...] | None      # None: "hold" (each candidate held over H_s)
    online_rate: float
    search_points: int
    constraints: tuple[ConstraintSpec, ...]
    model_domain: tuple[str, ...] = ()           # states whose data range bounds the trusted model

    @property
    def hard(self) -> tuple[ConstraintSpec, ...]:
        return tuple(c for c in self.constraints if c.hard)

    @property
    def soft(self) -> tuple[ConstraintSpec, ...]:
        return tuple(c for c in self.constraints if not c.hard)


def parse_safety(file: str, table, state_names, action_low, action_high, has_road: bool) -> SafetySpec:
    """``[safety]`` -> SafetySpec; ``has_road``: whether the scenario supplies a road curve."""
    where = f"{file}: [safety]"
    if not isinstance(table, dict):
        raise TaskError(f"{where} = {table!r}: expected a table")
    raw = dict(table)
    constraints_raw = raw.pop("constraints", None)
    head = build(_SafetyTable, raw, where)
    backup = None
    if not isinstance(head.backup_action, str):
        backup = tuple(float(v) for v in head.backup_action)
        if len(backup) != len(action_low):
            raise TaskError(f"{where} backup_action = {list(backup)!r}: needs {len(action_low)} entries "
                            f"(one per action)")
        if not all(lo <= v <= hi for v, lo, hi in zip(backup, action_low, action_high)):
            raise TaskError(f"{where} backup_action = {list(backup)!r}: must lie in the action box "
                            f"[{list(action_low)}, {list(action_high)}]")
    if not isinstance(constraints_raw, dict) or not constraints_raw:
        raise TaskError(f"{where}: declare at least one constraint as [safety.constraints.NAME]")
    names = list(state_names)
    for key in head.model_domain:
        if key not in names:
            raise TaskError(f"{where} model_domain: unknown state {key!r} (known: {', '.join(names)})")
    out = []
    for cname, spec in constraints_raw.items():
        cwhere = f"{file}: [safety.constraints.{cname}]"
        try:
            check_name("constraint", cname)
        except TaskError as err:
            raise TaskError(f"{file}: [safety.constraints]: {err}") from None
        if not isinstance(spec, dict):
            raise TaskError(f"{cwhere} = {spec!r}: expected a table")
        spec = dict(spec)
        coeffs = spec.pop("coefficients", None)
        c = build(_ConstraintTable, spec, cwhere)
        pairs: tuple[tuple[str, float], ...] = ()
        if c.kind == "halfspace":
            if not isinstance(coeffs, dict) or not coeffs:
                raise TaskError(f"{cwhere} coefficients = {coeffs!r}: expected an inline table "
                                f"{{state_name = number, ...}}")
            for key, value in coeffs.items():
                if key not in names:
                    raise TaskError(f"{cwhere} coefficients: unknown state {key!r} (known: {', '.join(names)})")
                if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value \
                        or abs(value) == float("inf"):
                    raise TaskError(f"{cwhere} coefficients {key} = {value!r}: expected a finite number")
            if all(float(v) == 0.0 for v in coeffs.values()):
                raise TaskError(f"{cwhere} coefficients = {coeffs!r}: all zero (no constraint)")
            pairs = tuple((k, float(v)) for k, v in coeffs.items())
            if c.half_width:
                raise TaskError(f"{cwhere} half_width: only for kind = \"road\"")
        else:
            if coeffs is not None:
                raise TaskError(f"{cwhere} coefficients: a road constraint takes half_width, not coefficients")
            if not has_road:
                raise TaskError(f"{cwhere} kind = \"road\": this task's scenario declares no road "
                                f"(its module has no safety_road)")
        out.append(ConstraintSpec(cname, c.kind, c.hard, pairs, c.bound, c.half_width, c.arrest,
                                  c.clearance))
    if not any(c.hard for c in out):
        raise TaskError(f"{where}: at least one constraint must be hard (+safe enforces the hard ones)")
    return SafetySpec(head.horizon, backup, head.online_rate, head.search_points, tuple(out),
                      tuple(head.model_domain))

"""One method's episode of world sets: the one-step reach set, the tubes, +safe's filter.

Every step of every method with surrogates (docs/design.md §3.12):

* the **world reach set** W_1 = E(mu_NN(s_t, a_t), lambda_t^2 Q_1) of the applied action,
  checked against the real s_{t+1} with the online radius lambda_t and the static one;
* the **certified world set** at certified steps: the Lemma 2 reach set (the image of
  Algorithm 1's state set, which may not hold s_t) plus the error ellipsoid E(0, lambda_t^2 Q_1),
  outer-bounded by the min-trace Minkowski sum;
* the **a-posteriori tube** W_1..W_H of the actions actually applied from s_t, scored
  as each k-step prediction comes due (the delayed feedback of the online tube radius);
* the **safety check** of the applied action: the tube of the plan [a_t, backup, ...]
  over H_s must stay inside every hard constraint -- each constraint checked on the marginal
  tube of the states it reads (tubes.py), with its own online radius -- end with every ``arrest`` constraint's
  value no longer rising along its centres (the backup has stopped the approach within
  H_s: a braking distance longer than H_s is not certified, however far the constraint
  still is at H_s), and start from a real state inside mu_NN's data domain (the declared
  ``model_domain`` states within the range of the surrogates' held-out data, widened by
  DOMAIN_SLACK: outside it mu_NN extrapolates, e.g. a lead braking harder than its data
  ever did, and no tube calibrated on that data is trusted) -- "certified".
  ``+safe`` (``filter``) makes it a condition: a proposal that fails is replaced by the
  certified candidate of a backup search closest to it (minimal intervention), or by
  the backup action.

``summary`` gives the metrics; ``record`` what the recording draws for the last step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from mjadapt.safety.constraints import build_constraints
from mjadapt.safety.online import QuantileTracker
from mjadapt.safety.spec import SafetySpec
from mjadapt.safety.tubes import TubeModel, block_inverses, centre_roller, marginal_radius, online_far, online_rate
from mjadapt.sdp.ellipsoids import minkowski_outer

#: The data domain of mu_NN: the held-out states' range, widened by this fraction of it each side.
DOMAIN_SLACK = 0.1


@dataclass
class SafetyKit:
    """What a run's methods share: the ``[safety]`` spec, its constraints, the tube calibration."""

    spec: SafetySpec
    constraints: list
    tubes: TubeModel | None = None        # None without surrogates (the training env)
    domain_index: tuple[int, ...] = ()    # the state indices of spec.model_domain

    @classmethod
    def of(cls, task, tubes: TubeModel | None = None) -> "SafetyKit | None":
        if task.safety is None:
            return None
        names = list(task.episode.state_names)
        index = tuple(names.index(n) for n in task.safety.model_domain)
        return cls(task.safety, build_constraints(task), tubes, index)

    @property
    def hard(self) -> list:
        return [c for c in self.constraints if c.hard]


def _domain(surrogates, index: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """The box [lo, hi] of the ``index`` states in mu_NN's held-out data, widened by DOMAIN_SLACK."""
    states = np.asarray(getattr(surrogates, "heldout", {}).get("states", np.zeros((0, 0))), float)
    if not index or states.ndim != 2 or not len(states):
        return None
    lo, hi = states[:, list(index)].min(0), states[:, list(index)].max(0)
    pad = DOMAIN_SLACK * (hi - lo)
    return lo - pad, hi + pad


def _grid(low: np.ndarray, high: np.ndarray, points: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, points) for lo, hi in zip(low, high)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(low))


class WorldSets:
    """The world sets of one method's episode of ``steps`` steps (module doc)."""

    def __init__(self, kit: SafetyKit, surrogates, low, high, steps: int, safe: bool = False):
        self.kit, self.mu, self.safe = kit, surrogates.mu, safe
        self.roll = centre_roller(surrogates)
        self.model: TubeModel = kit.tubes
        self.H = self.model.horizon
        self.hard = kit.hard
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.backup = None if kit.spec.backup_action is None else np.asarray(kit.spec.backup_action, float)
        p = self.model.probability
        self.p = p
        rate = kit.spec.online_rate or online_rate(steps)
        band, gain = online_far(rate)
        self.reach = QuantileTracker(self.model.reach_radius, rate, p, band, gain)
        self.tube = QuantileTracker(self.model.tube_radius, rate, p, band, gain)
        self.inv = np.linalg.inv(self.model.shapes)             # (H, n, n)
        # the marginal tube each hard constraint is checked on (None: the whole tube, for a
        # calibration without marginal tubes)
        groups = list(self.model.groups)
        self.group_of = [groups.index(c.indices) if c.indices in groups else None for c in self.hard]
        self.group_trackers = [QuantileTracker(float(r), rate, p) for r in (self.model.group_radius
                                                                            if groups else ())]
        self.group_inv = [block_inverses(self.model.shapes, g) for g in groups]
        self.group_hits = np.zeros((len(groups), 2))            # whole-horizon hits online, static
        self._shapes = self.constraint_shapes()   # the radii move only as outcomes arrive
        extra = [self.backup] if self.backup is not None else []
        self.candidates = np.vstack([_grid(self.low, self.high, kit.spec.search_points), *extra])
        self.index = list(kit.domain_index)
        self.domain = _domain(surrogates, kit.domain_index)
        self.arrest = [c for c in self.hard if c.arrest]
        # per-step bookkeeping
        self.reach_hits: list[bool] = []
        self.reach_hits_static: list[bool] = []
        self.cert_hits: list[bool] = []
        self.per_k = np.zeros((3, self.H))                     # hits online, hits static, count
        self.tube_all: list[bool] = []
        self.tube_all_static: list[bool] = []
        self.pending: list[dict] = []
        self.certified: dict[int, bool] = {}
        self.violated: set[int] = set()
        self.interventions = 0
        self.outside_domain = 0
        self.filter_ms: list[float] = []
        self._checked = None       # (action, margin, centres) of the plan the filter last checked
        self._speculate = False    # the filter intervened last step: roll the search with the proposal
        self._now: dict | None = None
        self.last: dict | None = None   # the last decided step's sets (for the recording)

    # ------------------------------------------------------------------ the safety check

    def plans(self, first: np.ndarray) -> np.ndarray:
        """(B, H, m) plans: each first action, then the backup (or the first action held)."""
        first = np.atleast_2d(first)
        plans = np.repeat(first[:, None, :], self.H, axis=1)
        if self.backup is not None:
            plans[:, 1:] = self.backup
        return plans

    def in_domain(self, state: np.ndarray) -> bool:
        """Is the real state inside mu_NN's data domain (always, without a declared one)?"""
        if self.domain is None:
            return True
        x = np.asarray(state, float)[self.index]
        return bool(np.all((x >= self.domain[0]) & (x <= self.domain[1])))

    def constraint_shapes(self) -> list[np.ndarray]:
        """(H, n, n) tube shapes each hard constraint is checked on, at the current online radii."""
        whole = self.model.tube_shapes(self.tube.radius) if None in self.group_of else None
        per_group = [self.model.group_shapes(g, t.radius) for g, t in enumerate(self.group_trackers)]
        return [whole if g is None else per_group[g] for g in self.group_of]

    def margins(self, state: np.ndarray, first: np.ndarray, groups=None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Worst hard-constraint margin over each plan's tube (<= 0: inside), and the centres (B, H, n).
        An ``arrest`` constraint adds the rise of its value over the tube's last step (<= 0: the
        backup has stopped the approach by H_s), so the margin is the larger of the two.
        ``groups``: row boundaries of batches checked in one rollout, each with exactly the
        values of its own call (tubes.centre_roller)."""
        plans = self.plans(first)
        start = np.broadcast_to(np.asarray(state, float), (len(plans), len(state)))
        centres = self.roll(start, plans, groups)
        shapes = self._shapes
        cuts = [0, *(groups or ()), len(plans)]
        worst = np.concatenate([self._worst(centres[i:j], shapes) for i, j in zip(cuts[:-1], cuts[1:])])
        return worst, centres

    def _worst(self, centres: np.ndarray, shapes: list[np.ndarray]) -> np.ndarray:
        worst = np.full(len(centres), -np.inf)
        for c, S in zip(self.hard, shapes):    # certified: g + clearance <= 0 over the tube
            worst = np.maximum(worst, c.sup(centres, S).max(axis=1) + c.clearance)
        if self.H > 1:
            for c in self.arrest:
                worst = np.maximum(worst, c.values(centres[:, -1]) - c.values(centres[:, -2]))
        return worst

    def filter(self, state: np.ndarray, proposal: np.ndarray, policy_action: np.ndarray
               ) -> tuple[np.ndarray, dict]:
        """+safe: the proposal if its plan certifies, else the certified candidate closest to it
        (the action box grid, the backup and pi*'s action, each continued with the backup),
        else the backup action ("hold": the least violating candidate). Outside mu_NN's data
        domain nothing certifies. Interventions come in runs: after one, the candidates are
        rolled with the proposal in one loop (speed only: the same values either way)."""
        t0 = time.perf_counter()
        proposal = np.asarray(proposal, float).reshape(-1)
        inside = self.in_domain(state)
        cands = None
        if self._speculate:
            cands = self._search(policy_action)
            m_all, c_all = self.margins(state, np.vstack([proposal[None], cands]), groups=(1,))
            m0, c0 = m_all[:1], c_all[:1]
        else:
            m0, c0 = self.margins(state, proposal[None])
        info = {"proposal": proposal.copy(), "certified": bool(inside and m0[0] <= 0), "intervened": False}
        action = proposal
        if info["certified"]:
            self._checked = (action, float(m0[0]), c0[0])
        else:
            if cands is None:
                cands = self._search(policy_action)
                m, cen = self.margins(state, cands)
            else:
                m, cen = m_all[1:], c_all[1:]
            ok = (m <= 0) & inside
            if ok.any():
                dist = np.linalg.norm((cands - proposal) / (self.high - self.low), axis=1)
                i = int(np.argmin(np.where(ok, dist, np.inf)))
            elif self.backup is not None:
                i = len(self.candidates) - 1           # the backup action (last of the grid rows)
            else:
                i = int(np.argmin(m))
            action = cands[i].copy()
            info.update(certified=bool(ok.any()), intervened=True)
            self.interventions += 1
            self._checked = (action, float(m[i]), cen[i])
        self._speculate = info["intervened"]
        self.filter_ms.append((time.perf_counter() - t0) * 1e3)
        return action, info

    def _search(self, policy_action: np.ndarray) -> np.ndarray:
        """The backup search's candidates: the action box grid, the backup, pi*'s action."""
        return np.vstack([self.candidates, np.clip(np.asarray(policy_action, float).reshape(1, -1),
                                                   self.low, self.high)])

    # ------------------------------------------------------------------ the monitor

    def decided(self, k: int, state: np.ndarray, action: np.ndarray, reach=None) -> None:
        """Step k's applied action a_k at s_k: its safety check, W_1, the certified world set
        (``reach``: the Lemma 2 reach set (centre, shape) of this step, if certified)."""
        a = np.asarray(action, float).reshape(-1)
        checked = self._checked
        self._checked = None
        if checked is not None and np.array_equal(checked[0], a):
            margin, centres = checked[1], checked[2]
        else:
            m, c = self.margins(state, a[None])
            margin, centres = float(m[0]), c[0]
        inside = self.in_domain(state)
        self.outside_domain += not inside
        certified = bool(margin <= 0 and inside)
        self.certified[k] = certified
        c1 = centres[0]
        r_on = self.reach.radius
        cert_set = None
        if reach is not None:
            cert_set = (np.asarray(reach[0], float), minkowski_outer(np.asarray(reach[1], float),
                                                                     self.model.reach_shape(r_on)))
        # the a-posteriori tubes: advance the pending ones by a_k, start one at s_k
        if self.pending:
            X = np.array([t["centre"] for t in self.pending])
            X = self.mu(X, np.broadcast_to(a, (len(X), len(a))))
            for t, x in zip(self.pending, X):
                t["centre"] = x
        G = len(self.group_trackers)
        self.pending.append({"start": k, "centre": c1, "radius": self.tube.radius, "missed": False,
                             "missed_static": False, "resolved": False,
                             "group_radius": [t.radius for t in self.group_trackers],
                             "group_missed": [False] * G, "group_missed_static": [False] * G})
        self._now = {"k": k, "c1": c1, "reach_radius": r_on, "cert_set": cert_set}
        self.last = {"reach": (c1, self.model.reach_shape(r_on)), "certified_world": cert_set,
                     "tube": (centres, self.tube.radius * self.model.scale), "margin": margin,
                     "certified": certified}

    def arrived(self, k1: int, state: np.ndarray) -> list[str]:
        """The real s_{k1}: scores every prediction that comes due; the hard constraints it violates."""
        s = np.asarray(state, float)
        now = self._now
        if now is not None and now["k"] == k1 - 1:
            e = s - now["c1"]
            m1 = float(np.sqrt(max(e @ self.inv[0] @ e, 0.0)))
            self.reach_hits.append(m1 <= now["reach_radius"])
            self.reach_hits_static.append(m1 <= self.model.reach_radius)
            self.reach.update(m1 > now["reach_radius"])
            if now["cert_set"] is not None:
                c, S = now["cert_set"]
                d = s - c
                self.cert_hits.append(bool(d @ np.linalg.solve(S, d) <= 1.0))
        keep = []
        for t in self.pending:
            j = k1 - t["start"] - 1                             # 0-based k of this prediction
            e = s - t["centre"]
            m = float(np.sqrt(max(e @ self.inv[j] @ e, 0.0)))
            on = m <= t["radius"] * self.model.scale[j]
            st = m <= self.model.tube_radius * self.model.scale[j]
            self.per_k[:, j] += (on, st, 1)
            t["missed"] |= not on
            t["missed_static"] |= not st
            if not on and not t["resolved"]:                    # the outcome is known: a miss
                self.tube.update(True)
                t["resolved"] = True
            self._marginals(t, e, j)
            if j == self.H - 1:
                if not t["resolved"]:
                    self.tube.update(False)
                self.tube_all.append(not t["missed"])
                self.tube_all_static.append(not t["missed_static"])
            else:
                keep.append(t)
        self.pending = keep
        self._shapes = self.constraint_shapes()
        violated = [c.name for c in self.hard if c.values(s) > 0]
        if violated:
            for t in range(max(0, k1 - self.H), k1):
                if self.certified.get(t):
                    self.violated.add(t)
        return violated

    def _marginals(self, t: dict, e: np.ndarray, j: int) -> None:
        """Score pending tube t's marginal tubes at its k = j + 1 (the same delayed feedback)."""
        for g, (index, tracker) in enumerate(zip(self.model.groups, self.group_trackers)):
            m = float(marginal_radius(e, self.group_inv[g][j], index))
            scale = self.model.group_scale[g][j]
            if m > t["group_radius"][g] * scale and not t["group_missed"][g]:
                tracker.update(True)
                t["group_missed"][g] = True
            t["group_missed_static"][g] |= m > self.model.group_radius[g] * scale
            if j == self.H - 1:
                if not t["group_missed"][g]:
                    tracker.update(False)
                self.group_hits[g] += (not t["group_missed"][g], not t["group_missed_static"][g])

    def summary(self) -> dict:
        frac = lambda v: float(np.mean(v)) if len(v) else None
        hits, hits_static, count = self.per_k
        per_k = lambda h: [float(x) if n else None for x, n in zip(h / np.maximum(count, 1), count)]
        certified = sum(self.certified.values())
        return {
            "world_reach_coverage": frac(self.reach_hits),
            "world_reach_coverage_static": frac(self.reach_hits_static),
            "world_reach_nominal": self.p,
            "world_reach_radius_ratio": self.reach.ratio,
            "world_online_far_updates": {"reach": self.reach.far_updates, "tube": self.tube.far_updates},
            "world_tube_coverage": {"all": frac(self.tube_all), "per_k": per_k(hits)},
            "world_tube_coverage_static": {"all": frac(self.tube_all_static), "per_k": per_k(hits_static)},
            "world_tube_nominal": self.p,
            "world_tube_horizon": self.H,
            "world_certified_coverage": frac(self.cert_hits),
            **self._constraint_summary(),
            "safety_certified_steps": int(certified),
            "safety_uncertified_steps": int(len(self.certified) - certified),
            "safety_interventions": self.interventions if self.safe else None,
            "safety_outside_domain_steps": self.outside_domain if self.domain is not None else None,
            "violations_while_certified": len(self.violated),
            "violations_while_certified_rate": len(self.violated) / certified if certified else None,
            "safety_ms_median": float(np.median(self.filter_ms)) if self.filter_ms else None,
        }

    def _constraint_summary(self) -> dict:
        """Per hard constraint: how often the real future of its states stayed in its marginal
        tube over the whole H_s (online and static radius), and its online radius ratio."""
        n = len(self.tube_all)
        cov, cov_static, ratio = {}, {}, {}
        for c, g in zip(self.hard, self.group_of):
            if g is None:
                continue
            cov[c.name] = float(self.group_hits[g, 0] / n) if n else None
            cov_static[c.name] = float(self.group_hits[g, 1] / n) if n else None
            ratio[c.name] = self.group_trackers[g].ratio
        return {"world_constraint_tube_coverage": cov or None,
                "world_constraint_tube_coverage_static": cov_static or None,
                "world_constraint_tube_radius_ratio": ratio or None}

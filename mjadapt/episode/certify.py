"""The certification of a step: Lemma 2 for the applied action, checked three ways.

Where surrogates exist and a certifier is given, every ``[adapter] certify_every``-th
step certifies the residual reach set of the action the method applied, over the
state set of Algorithm 1 (in mu_NN's input space), and checks it (metrics.py says
what each figure means): the solver's self-check on its own input set, the TRUE state
set pushed through the whole pipeline (soundness), and the volume over the
residuals' minimum-volume ellipsoid (tightness). The SDP methods with a horizon also
get the H-step certificate of :class:`HorizonReach`. All sampling draws from one
generator per episode, ``default_rng(seed)``, in a fixed order.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Context, Decision
from mjadapt.episode.records import CERT_OK
from mjadapt.methods import MethodSpec
from mjadapt.sdp.certificate import ReachCertifier, coverage
from mjadapt.sdp.ellipsoids import ellipsoid_form, sample_ellipsoid, sample_surface, volume_ratio
from mjadapt.sdp.unroll import HorizonNets

# Surface samples of the true state set behind the tightness ratio (and the soundness
# count): the minimum-volume ellipsoid of 256 residuals in 7-D is ~1.5x too small, which
# made a certificate within 2x of the 20 000-sample figure read as 3x.
TIGHTNESS_SAMPLES = 2000

# A step that was to be certified but raised: its status says why, nothing else is known.
NO_CERT = {"status": None, "omega": None, "centre": None, "reach": None, "self_check": None,
           "outside": None, "volume_ratio": None}


class StepCertifier:
    """One episode's certificate bookkeeping: which steps are certified, the generator
    their checks draw from, and the H-step certificates beside them."""

    def __init__(self, context: Context, spec: MethodSpec, certifier):
        self.context, self.certifier = context, certifier
        self.every = context.task.adapter.certify_every
        self.rng = np.random.default_rng(context.seed)
        self.horizon = HorizonReach(context, spec, certifier)

    def step(self, k: int, state_set, sdp_set, rho_state: float, action: np.ndarray,
             decision: Decision, tau: np.ndarray) -> dict | None:
        """Certify a_k (the H-step certificate first, where it applies); None: not certified."""
        self.horizon.start(k, sdp_set, action, decision, tau)
        if self.certifier is None or sdp_set is None or k % self.every:
            return None
        try:
            return certify_step(self.context, self.certifier, state_set, sdp_set, rho_state, action,
                                tau[k + 1], self.rng)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as err:
            return {**NO_CERT, "status": f"exception: {err.__class__.__name__}: {err}"}

    def arrive(self, k: int, state: np.ndarray) -> None:
        """The real s_k: scores the H-step certificate that ends at k, if any."""
        self.horizon.arrive(k, state)

    def model_updated(self) -> None:
        """The online surrogates learned: later certificates are computed on the current net
        (an H-step certificate already pending keeps the net it was computed on)."""
        if self.certifier is not None:
            self.certifier.update_net(self.context.surrogates.relu_net)
        self.horizon.model_updated()

    def summary(self) -> dict | None:
        return self.horizon.summary()


def certify_step(context: Context, certifier, state_set, sdp_set, rho_state, action, target, rng) -> dict:
    """Lemma 2 for the applied action, checked three ways (see the module doc).

    Returns status (CERT_OK or the failure reason), omega and centre of the residual
    set, the reach set for display (a next-state ellipsoid centred on tau_opt(t+1) - c),
    the self-check, the end-to-end outside count and the volume ratio.
    """
    sur = context.surrogates
    mean, cov = sdp_set
    res = certifier.certify(mean, cov, context.rho, action, target)
    out = {**NO_CERT, "status": CERT_OK}
    if not res.ok:
        out["status"] = f"{res.status}: {res.reason}" if res.reason else str(res.status)
        return out
    centre = np.zeros_like(target) if res.centre is None else res.centre
    n_mc = context.task.adapter.coverage_samples
    out.update(omega=res.omega, centre=centre,
               reach=(np.asarray(target) - centre, np.linalg.inv(res.omega)),
               self_check=coverage(sur.relu_net, mean, cov, context.rho, action, target, res.omega,
                                   n_mc, rng, centre=centre))
    # the truth: the state set itself (not the SDP's input set), through embedder and mu_NN
    s_mean, s_cov = state_set
    mu = lambda states: sur.mu(states, np.broadcast_to(action, (len(states), len(action))))
    surface = np.vstack([sample_surface(s_mean, s_cov, rho_state, TIGHTNESS_SAMPLES, rng),
                         _extreme_states(mu, s_mean, s_cov, rho_state, res.omega, TIGHTNESS_SAMPLES, rng)])
    pts = np.vstack([surface, sample_ellipsoid(s_mean, s_cov, rho_state, n_mc, rng)])
    r = np.asarray(target, float) - mu(pts)
    out["outside"] = int(np.sum(ellipsoid_form(r, res.omega, centre) > 1.0 + 1e-6))
    # tightness from the surface images (the extreme residuals; interior points only slow
    # Khachiyan down, they are inside the hull for the near-linear maps of a step)
    out["volume_ratio"] = volume_ratio(res.omega, r[:len(surface)])
    return out


def _extreme_states(mu, mean, cov, rho, omega, n: int, rng) -> np.ndarray:
    """States of E(mean, ρΣ) whose images reach furthest in n random output directions
    (to first order: s = mean ± √ρ ΣJᵀu/‖·‖, J by finite differences of the whole
    pipeline), so the residuals' minimum-volume ellipsoid sees the image's extremes:
    uniform surface samples alone miss them in 7-D and make the ratio read high."""
    mean = np.asarray(mean, float)
    half = np.sqrt(rho * np.clip(np.diag(cov), 0.0, None))
    h = np.maximum(1e-6 * half, 1e-12 * np.maximum(np.abs(mean), 1.0))
    base = mu(mean[None])[0]
    J = ((mu(mean[None] + np.diag(h)) - base) / h[:, None]).T          # ∂μ/∂s, (k, n)
    w, V = np.linalg.eigh(0.5 * (omega + omega.T))
    dirs = rng.normal(size=(n // 2, len(w))) @ (V / np.sqrt(np.clip(w, 1e-300, None))).T   # Ω-round
    uJ = dirs @ J
    g = uJ @ cov                                                        # ΣJᵀu per row
    norm = np.sqrt(np.clip(np.einsum("bi,bi->b", g, uJ), 1e-300, None))
    step = np.sqrt(rho) * g / norm[:, None]
    return np.vstack([mean + step, mean - step])


class HorizonReach:
    """H-step reach certificate of the SDP methods with a horizon, every H steps.

    Lemma 2 on mu_NN unrolled H times with the chosen action(s) folded in (held action,
    or the sequence's plan): the certified ellipsoid of the residual tau_opt(t+H) - s_{t+H}
    for s_t in the embedded state set; real coverage is whether the MuJoCo state at t+H
    lies in it. Within 1e-9 the same unrolled net as lifted-sdp@H (sdp.unroll).
    """

    OPTIMISERS = ("lifted-sdp", "lifted-sdp-seq", "paper-sdp")   # those with a horizon it certifies

    def __init__(self, context: Context, spec: MethodSpec, certifier):
        self.on = (certifier is not None and spec.horizon > 1 and spec.optimiser in self.OPTIMISERS)
        self.h, self.context = spec.horizon, context
        self.pending, self.hits, self.volumes, self.failed = {}, [], [], 0
        if self.on:
            self.nets = HorizonNets(context.surrogates, context.low, context.high)
            self.form = "sequence" if spec.optimiser == "lifted-sdp-seq" else "hold"
            # Single relaxed program, interval and symbolic bounds: on the unrolled net
            # (H × the hidden layers) branching ran a search of LPs and big compiles every H
            # steps (the cruise roster > 2 h), and LP bounds cost 20-30 s per certificate.
            self.certifier = ReachCertifier(self.nets.net(self.h, self.form), branch=0, lp_bounds=False)

    def start(self, k, sdp_set, action, decision, tau) -> None:
        if not self.on or k % self.h or sdp_set is None or k + self.h >= len(tau):
            return
        plan = decision.info.get("plan")
        if self.form == "hold":
            folded = action
        elif plan is not None and len(plan) == self.h:
            folded = np.concatenate([action, np.asarray(plan, float)[1:].reshape(-1)])
        else:
            return
        target = tau[k + self.h]
        res = self.certifier.certify(sdp_set[0], sdp_set[1], self.context.rho, folded, target)
        if not res.ok:
            self.failed += 1
            return
        centre = np.zeros_like(target) if res.centre is None else res.centre
        self.pending[k + self.h] = (target - centre, res.omega)   # {r: (r - c)' Omega (r - c) <= 1}
        self.volumes.append(-0.5 * float(np.linalg.slogdet(res.omega)[1]))

    def model_updated(self) -> None:
        if self.on:
            self.nets.refresh()
            self.certifier.update_net(self.nets.net(self.h, self.form))

    def arrive(self, k, state) -> None:
        if k in self.pending:
            target, omega = self.pending.pop(k)
            r = target - state
            self.hits.append(float(r @ omega @ r <= 1.0))

    def summary(self) -> dict | None:
        if not self.on:
            return None
        return {"reach_h_coverage": float(np.mean(self.hits)) if self.hits else None,
                "reach_h_certified": len(self.hits), "reach_h_failed": self.failed,
                # log volume of the certified residual ellipsoid, up to the unit ball's constant
                "reach_h_log_volume_median": float(np.median(self.volumes)) if self.volumes else None}

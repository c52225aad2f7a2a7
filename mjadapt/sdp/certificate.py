"""Certified residual reach set for a given action (Lemma 2, action fixed).

For s ∈ E(μ_s, ρΣ) and the action a the caller chose, find the largest-log-det
Ω with r = target − μ_NN(s, a) ∈ {r : (r − c)ᵀΩ(r − c) ≤ 1}. The action is
folded into the first-layer bias (a zero-size action set, exact), so Lemma 2
reads τ₁M_s + M_φ − M_out ⪯ 0. This is the ellipsoid the recordings show, for
any method.

Centre. ``centre="nominal"`` (default) fixes c = target − μ_NN(μ_s, a), the
residual of the state set's centre; ``"origin"`` is the paper's c = 0. Any fixed
c is sound (Lemma 2 with target − c), and the residual spread is far smaller
than its offset from 0, so the nominal centre is much tighter (docs/certificates.md):
with c = 0 the ellipsoid must contain the origin's direction of offset on both sides.

Conditioning. The program is solved in a whitened frame: the state as
s = A z with A Aᵀ = Σ (the state set becomes a ball) and the output as
B⁻¹μ_NN with B Bᵀ = ρ J Σ Jᵀ, the image of the state set under the net's
Jacobian J at (μ_s, a) (the reach set becomes ~ a ball). Both maps are folded
into a copy of the net's first and last layers, an exact change of variables,
so the certificate is as sound as in physical units; Ω = B⁻ᵀ Ω_w B⁻¹. Without
it the cruise program saw semi-axes from 0.07 down to 2·10⁻⁶ in one matrix and
Clarabel's tolerance left certificates 10⁴–10⁸ times the volume of the residuals
they cover. The frame is kept while each new state set and image stay within
a factor ``FRAME_TOLERANCE`` of it in every direction, so the programs (compiled
per frame and stability pattern) are rebuilt only when the sets drift. The
only non-certifying term of the objective, a small trace regulariser that keeps
log det bounded for flat reach sets, is measured in the same whitened units.
If the whitened program fails, the physical-units program is tried before a
failure is reported.

Bounds. Interval and symbolic pre-activation bounds, then, for nets of two or more
hidden layers, the LP relaxation's bounds on each still-unstable neuron (relaxation.py):
they keep the correlations the others lose, so fewer neurons are relaxed (cruise, a
step of 20 unstable neurons: 18; the 10-step unrolled cruise net: 240 → 12). They can
also leave a branched program to stall, so a certificate over RETRY_LOOSER times the
volume of the sampled image is solved again without them and the smaller kept.

Branching. Where ReLUs are unstable over the state set, their triangle relaxation
lets the widest direction of the reach set leak into its thinnest ones (cruise's
first step: 2·10³ times the residuals' volume). The set is then also split by the
phases of up to BRANCH_NEURONS of them: each piece not provably empty fixes those
phases (y ≥ 0 or ≤ 0, and the products of every two such halfspace functions, as
quadratic constraints), and one Ω must satisfy Lemma 2 on every piece — sound
because the pieces cover the set. A second solve frees the centre too (Ω^½ and a
shift as variables, through a Schur complement): the nonlinear image's middle is not
the nominal residual. The smallest certificate is kept. A branched program that stalls
keeps its last point: the a-posteriori check (Ω/(1 + η)) makes any point sound.

The programs themselves are in lemma2.py, the ellipsoid samplers and measures in
ellipsoids.py; this module is the strategy that chooses among them.
"""
from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from .bounds import COV_EPS_LADDER, ellipsoid_bounds, psd_sqrt, residual_scale
from .ellipsoids import cov_factor, min_volume_ellipsoid, sample_surface
from .image import coverage, jacobian, linearised_image, rounding_margin  # noqa: F401 (coverage: re-exported)
from .lemma2 import CERT_FAMILIES, DirectLemma, LemmaProgram
from .network import ReluNet
from .pieces import certify_pieces, phase_pieces
from .relaxation import lp_bounds
from .quadratic import UNSTABLE, Lift, stability, state_qc, state_scale
from .solve import Outcome, ProgramCache, finite, guarded, over_cov_ladder

# Relative eigenvalue floors of the frame: the state set's (keeps A invertible) and the
# image's, which is flat where fewer paths are active than outputs: there the frame must
# not stretch the output, or Ω's flat semi-axes fall below what the solver resolves.
STATE_FRAME_FLOOR = 1e-10
IMAGE_FRAME_FLOOR = 1e-6
FRAME_TOLERANCE = 10.0  # semi-axis drift (either way, any direction) before a new frame
# Largest program attempted: unstable neurons (the moment matrix grows with their square;
# the 10-step cruise net reached 144 under interval bounds and a 20 GB compile).
MAX_UNSTABLE = 48
# Unstable neurons whose phases a certificate branches on (2^BRANCH_NEURONS pieces at most;
# see ReachCertifier._branches).
BRANCH_NEURONS = 10
# On by default; ReachCertifier(branch=0) turns it off (the single relaxed program).
DEFAULT_BRANCH = BRANCH_NEURONS
# Largest branched program, in quadratic-constraint matrix entries (see _branched_size):
# compile memory grows with it; unbounded, 40+ pieces took 24 GB and 13 pieces with 13
# relaxed neurons each 8 GB. The cruise pieces of 8 fully branched neurons are ~7·10⁴.
BRANCH_BUDGET = 2e5
# A certificate over RETRY_LOOSER times the volume of RETRY_SAMPLES sampled residuals'
# minimum-volume ellipsoid is also tried with the other bounds (see ReachCertifier._attempt).
RETRY_LOOSER = 1.5
RETRY_SAMPLES = 2000


@dataclass
class CertResult:
    omega: np.ndarray | None  # residual set {r : rᵀ Ω r ≤ 1}
    status: str
    ok: bool
    solve_ms: float  # whole call: bounds, parameter updates, cvxpy, solver
    solver_ms: float  # Clarabel's own time
    reason: str = ""
    inflation: float = 0.0  # η ≥ 0 of the a-posteriori repair Ω ← Ω/(1+η) (see LemmaPiece.violation)
    cov_eps: float = 0.0  # regularisation of Σ that succeeded (bounds.COV_EPS_LADDER)
    centre: np.ndarray | None = None  # c of {r : (r − c)ᵀΩ(r − c) ≤ 1}; None means 0
    pieces: int = 1  # state-set pieces certified (> 1: branched on neuron phases)
    branch_failed: bool = False  # a branched program failed (fewer pieces were used)



def _floored(cov: np.ndarray, floor: float) -> np.ndarray:
    """Σ with its eigenvalues raised to at least floor·λ_max."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    w = np.maximum(w, floor * max(float(w[-1]), 1e-300))
    return (V * w) @ V.T


def _within(F: np.ndarray, cov: np.ndarray, tolerance: float) -> bool:
    """Are the semi-axes of Σ in F's frame (F⁻¹ Σ F⁻ᵀ) all within ``tolerance`` of 1?"""
    Fi = np.linalg.inv(F)
    M = Fi @ cov @ Fi.T
    w = np.linalg.eigvalsh(0.5 * (M + M.T))
    return bool(w[0] > 0 and tolerance ** -2 <= w[0] and w[-1] <= tolerance ** 2)


class _Frame:
    """The net's weights with the state map s = s_ref + A z and the output map
    B⁻¹(μ − o_ref) folded in, and their programs. The references are each step's own
    state-set centre and nominal output, entering only the biases (``at``), so the
    frame's coordinates stay O(1) without a recompile: whitened around a fixed point, a
    cruise state of 5·10⁴ m with a 10⁻⁶ m semi-axis became 10¹⁰ and lost the digits the
    certificate needs."""

    def __init__(self, net: ReluNet, A: np.ndarray, B: np.ndarray, factory, max_programs: int,
                 parent: ProgramCache):
        self.base, self.A, self.B = net, A, B
        self.Ai, self.Bi = np.linalg.inv(A), np.linalg.inv(B)
        n = net.n_state
        ws = list(net.weights)
        ws[0] = np.hstack([ws[0][:, :n] @ A, ws[0][:, n:]])
        ws[-1] = self.Bi @ ws[-1]
        self.weights = tuple(ws)
        template = self.at(np.zeros(n), np.zeros(net.n_out))   # the programs use weights only
        self.programs = ProgramCache(lambda pat, sc, **kw: factory(template, pat, sc, **kw), max_programs,
                                     parent)

    def rebase(self, net: ReluNet) -> None:
        """The same frame on a net with another last layer (for parametric output maps)."""
        self.base = net
        self.weights = self.weights[:-1] + (self.Bi @ net.weights[-1],)

    def at(self, s_ref: np.ndarray, o_ref: np.ndarray) -> ReluNet:
        """The frame's net around (s_ref, o_ref): z = A⁻¹(s − s_ref), output B⁻¹(μ − o_ref)."""
        base, n = self.base, self.base.n_state
        bs = list(base.biases)
        bs[0] = bs[0] + base.weights[0][:, :n] @ s_ref
        bs[-1] = self.Bi @ (bs[-1] - o_ref)
        return ReluNet(self.weights, tuple(bs), n, base.n_action)


class ReachCertifier:
    """Lemma 2 per network; programs are compiled once per frame and stability pattern.

    The objective is log det Ω̃ − flat_reg·tr(Ω S) (Ω̃ = σ²Ω, σ the largest
    semi-axis of the linearised image S): the small trace term keeps the program
    bounded when the reach set is flat (e.g. every neuron stable and fewer active
    paths than outputs), where log det is unbounded; any feasible point is a
    valid certificate, so this is sound. centre: "nominal" or "origin" (module doc).
    whiten: solve in the whitened frame (module doc); False keeps physical units.
    solver_opts: passed to Clarabel (e.g. {"max_iter": 1} to force a failure).
    branch: neurons to branch on (0: the single relaxed program); lp_bounds: tighten the
    bounds by the LP relaxation (module doc). direct: the programs assembled straight into
    Clarabel per call (lemma2.DirectLemma, the default: nothing compiles in an episode);
    False: cvxpy programs compiled per frame and stability pattern (the reference).
    parametric_output (cvxpy programs only): the output map is a program parameter
    (quadratic.OutputForm), so a new last layer keeps the compiled programs (:meth:`update_net`);
    direct programs are assembled per call and simply rebuilt on the new net.
    """

    CENTRES = ("nominal", "origin")

    def __init__(self, net: ReluNet, solver_opts: dict | None = None,
                 flat_reg: float = 1e-4, families: tuple[str, ...] = CERT_FAMILIES,
                 max_programs: int = 256, centre: str = "nominal", whiten: bool = True,
                 branch: int = DEFAULT_BRANCH, lp_bounds: bool = True, direct: bool = True,
                 parametric_output: bool = False):
        if centre not in self.CENTRES:
            raise ValueError(f"centre {centre!r}: must be one of {', '.join(self.CENTRES)}")
        self.net, self.solver_opts, self.centre, self.whiten = net, solver_opts, centre, whiten
        self.branch, self.lp_bounds = branch, lp_bounds
        self.direct, self.parametric_output = direct, parametric_output and not direct
        if direct:
            self._factory = lambda nn, pat, sc, **kw: DirectLemma(nn, pat, sc, families, flat_reg, **kw)
        else:
            self._factory = lambda nn, pat, sc, **kw: LemmaProgram(nn, pat, sc, families, flat_reg,
                                                                   parametric=self.parametric_output, **kw)
        self._max_programs = max_programs
        # physical-units programs; their `builds` counts every frame's compilations too
        self.programs = ProgramCache(lambda pat, sc, **kw: self._factory(net, pat, sc, **kw), max_programs)
        self.frame: _Frame | None = None
        self.frames_built = 0
        self.last = None  # program of the latest call (for inspection/tests)

    @property
    def problem(self) -> cp.Problem | None:
        return getattr(self.last, "problem", None)

    def update_net(self, net: ReluNet) -> None:
        """Certify ``net`` from now on (online surrogates: a new last layer after every step).

        The last layer enters the programs' output map (C0 = W_L S_last) and the frame's
        output whitening; bounds and patterns are computed per call. With
        ``parametric_output`` and only the last layer new, programs and frame stay valid
        (the output map is read per solve; any whitening is exact); else both are dropped
        (direct programs are assembled per call: dropping them compiles nothing)."""
        if net is self.net:
            return
        if net.hidden_sizes != self.net.hidden_sizes or net.n_state != self.net.n_state:
            raise ValueError("update_net: a net of another architecture needs a new certifier")
        keep = self.parametric_output and all(np.array_equal(a, b) for a, b in zip(
            net.weights[:-1] + net.biases[:-1], self.net.weights[:-1] + self.net.biases[:-1]))
        self.net = net
        self.programs.reset(lambda pat, sc, **kw: self._factory(net, pat, sc, **kw), keep=keep)
        if keep and self.frame is not None:
            self.frame.rebase(net)
        else:
            self.frame = None

    def certify(self, state_mean, state_cov, rho, action, target) -> CertResult:
        """Never raises: failures come back as ok=False with a reason."""
        return guarded(
            lambda: self._certify(np.asarray(state_mean, float).reshape(-1),
                                  np.atleast_2d(np.asarray(state_cov, float)), float(rho),
                                  np.atleast_1d(np.asarray(action, float)).reshape(-1),
                                  np.asarray(target, float).reshape(-1)),
            lambda why: CertResult(None, "exception", False, 0.0, float("nan"), why))

    def _certify(self, mean, cov, rho, action, target) -> CertResult:
        if not (finite(mean, cov, action, target) and np.isfinite(rho) and rho > 0):
            return CertResult(None, "bad_input", False, 0.0, float("nan"), "non-finite input")
        res = None
        if self.whiten:
            res, fresh = self._whitened(mean, cov, rho, action, target)
            if (not res.ok or res.branch_failed) and not fresh:   # the kept frame may have drifted
                refit, _ = self._whitened(mean, cov, rho, action, target, refit=True)
                res = refit if _smaller(refit, res) or not res.ok else res
        if res is None or not res.ok:
            res = self._physical(self.net, self.programs, mean, cov, rho, action, target)
        if res.ok:
            res.omega = res.omega / (1.0 + rounding_margin(self.net, res.omega, mean, cov, rho, action, target))
        return res

    def _physical(self, net, programs, mean, cov, rho, action, target) -> CertResult:
        return over_cov_ladder(lambda c: self._attempt(net, programs, mean, c, rho, action, target),
                               cov, COV_EPS_LADDER)

    def _whitened(self, mean, cov, rho, action, target, refit: bool = False) -> tuple[CertResult, bool]:
        """Lemma 2 in the current frame (a new one if the sets left it, or ``refit``), and
        whether the frame was fitted to this step."""
        cov = 0.5 * (cov + cov.T)
        J = jacobian(self.net, mean, action)
        state = _floored(cov, STATE_FRAME_FLOOR)
        image = _floored(rho * J @ cov @ J.T, IMAGE_FRAME_FLOOR)
        f = self.frame
        fresh = refit or f is None or not (_within(f.A, state, FRAME_TOLERANCE)
                                           and _within(f.B, image, FRAME_TOLERANCE))
        if fresh:
            f = self.frame = _Frame(self.net, cov_factor(state), cov_factor(image), self._factory,
                                    self._max_programs, self.programs)
            self.frames_built += 1
        nominal = self.net.forward(mean[None], action[None])[0]
        res = self._physical(f.at(mean, nominal), f.programs, np.zeros_like(mean), f.Ai @ cov @ f.Ai.T,
                             rho, action, f.Bi @ (target - nominal))
        if res.ok:   # back to physical units: r = B r_w, so Ω = B⁻ᵀ Ω_w B⁻¹ and c = B c_w
            res.omega = f.Bi.T @ res.omega @ f.Bi
            res.omega = 0.5 * (res.omega + res.omega.T)
            res.centre = None if res.centre is None else f.B @ res.centre
        return res, fresh

    def _attempt(self, net, programs, mean, cov, rho, action, target) -> CertResult:
        """Lemma 2 with the LP bounds where they apply; where the net is nonlinear over the
        set and that certificate is missing or over RETRY_LOOSER times the volume of the
        sampled image, also with the interval and symbolic bounds alone (if the LP bounds
        applied), then on the net's linear pieces; the smallest kept.

        Why both bounds: the LP bounds relax fewer neurons, but on some cruise steps they
        left a branched program to stall (η = 0.29) and the whole one won at 5.6× the
        residuals' volume, where the interval bounds' program gave 1.9×. Which bounds
        condition the solve better is not known in advance; the samples only decide whether
        to try the other (all certificates are sound), at the few loose steps. The pieces
        also serve nets whose unstable neurons all lie in the first layer, where the LP
        bounds change nothing: a stalled branched program there left 2.8× (cruise map,
        v_set 30 / lag 0.55)."""
        bounds = ellipsoid_bounds(net, mean, cov, rho, action)
        if not (self.lp_bounds and np.any(stability(bounds) == UNSTABLE)):
            return self._attempt_bounds(net, programs, bounds, mean, cov, rho, action, target)
        lp_apply = len(bounds) > 1 and np.any(stability(bounds[1:]) == UNSTABLE)
        tight = lp_bounds(net, bounds, mean, cov, rho, action) if lp_apply else bounds
        best = self._attempt_bounds(net, programs, tight, mean, cov, rho, action, target)
        image = _sampled_image(net, mean, cov, rho, action, target)
        if image is None or (best.ok and not _looser(best.omega, image, RETRY_LOOSER)):
            return best
        spent = _ms(best)
        if lp_apply:
            other = self._attempt_bounds(net, programs, bounds, mean, cov, rho, action, target)
            spent += _ms(other)
            best = other if _smaller(other, best) else best
        if not best.ok or _looser(best.omega, image, RETRY_LOOSER):   # still loose: exact pieces
            found = certify_pieces(net, tight, mean, cov, rho, action, target, self.solver_opts,
                                   direct=self.direct)
            if found is not None:
                omega, centre, eta, n_pieces, ms = found
                exact = CertResult(omega, "pieces", True, 0.0, ms, "", eta, centre=centre,
                                   pieces=n_pieces)
                spent += ms
                best = exact if _smaller(exact, best) else best
        best.solver_ms = spent
        return best

    def _attempt_bounds(self, net, programs, bounds, mean, cov, rho, action, target) -> CertResult:
        """Lemma 2, whole and branched, with the given pre-activation bounds."""
        pattern = stability(bounds)
        n_unstable = int(np.sum(pattern == UNSTABLE))
        if n_unstable > MAX_UNSTABLE:
            return CertResult(None, "too_large", False, 0.0, float("nan"),
                              f"{n_unstable} unstable neurons (> {MAX_UNSTABLE})")
        best = self._lemma(net, programs, pattern[None], bounds, mean, cov, rho, action, target)
        if n_unstable == 0:
            return best
        # Nonlinear over the set: also the branched pieces (their programs leak nothing, so
        # they may solve where the whole one fails; fewer pieces if theirs fails), then a
        # second centre; the tightest certificate is kept (all are sound).
        spent, codes, failed = _ms(best), pattern[None], False
        attempts = 0
        for m in range(min(self.branch, n_unstable), 0, -1):
            branched = self._branches(net, pattern, bounds, mean, cov, rho, action, m)
            if _branched_size(branched, m, n_unstable, net.n_state) > BRANCH_BUDGET:
                continue
            res = self._lemma(net, programs, branched, bounds, mean, cov, rho, action, target)
            spent, attempts = spent + _ms(res), attempts + 1
            if res.ok:
                if _smaller(res, best):
                    best, codes = res, branched
                break
            failed = True
            if attempts == 2:
                break
        if best.ok and self.centre == "nominal":   # the image's middle is not the nominal residual
            res = self._lemma(net, programs, codes, bounds, mean, cov, rho, action, target, free=True)
            spent += _ms(res)
            if _smaller(res, best):
                best = res
        best.solver_ms, best.branch_failed = spent, failed
        return best

    def _branches(self, net, pattern, bounds, mean, cov, rho, action, m: int) -> np.ndarray:
        """The state set split by the phases of ``m`` unstable neurons (those
        whose relaxation costs most): one pattern code per piece not provably empty.

        Sound: every state has some phase vector, so the pieces cover the state set, and
        one Ω must hold on each. Tight: with every unstable neuron branched a piece is an
        affine image of (ellipsoid ∩ slabs), which the S-procedure bounds closely; the
        single relaxed program leaked the widest direction of the reach set into its
        thinnest ones (cruise, first step: 2·10³ times the residuals' volume, 3× branched).
        """
        lo = np.concatenate([b[0] for b in bounds])
        hi = np.concatenate([b[1] for b in bounds])
        unstable = np.flatnonzero(pattern == UNSTABLE)
        # cost of a neuron's relaxation: its triangle's height times its weight on the output
        lift = Lift(net, pattern, with_state=True, with_action=False)
        effect = np.linalg.norm(lift.C0[:, lift.idx_x], axis=0)
        height = -lo[unstable] * hi[unstable] / (hi[unstable] - lo[unstable])
        chosen = np.sort(unstable[np.argsort(-height * effect)[:m]])   # earlier layers first
        codes = phase_pieces(net, pattern, chosen, lo, hi, mean, cov, rho, action)
        return np.stack(codes) if codes else pattern[None]

    def _lemma(self, net, programs, codes, bounds, mean, cov, rho, action, target,
               free: bool = False) -> CertResult:
        """Lemma 2 for the pieces ``codes`` (one pattern code per row, see lemma2.LemmaPiece);
        ``free``: the centre is a variable too, started from self.centre's."""
        codes = np.atleast_2d(codes)
        lo_all = np.concatenate([b[0] for b in bounds])
        hi_all = np.concatenate([b[1] for b in bounds])
        sbin, sc = state_scale(cov, rho)
        prog = self.last = programs.get(codes, sbin, sc, **({"free_centre": True} if free else {}))
        centre = np.zeros_like(target)
        if self.centre == "nominal":  # certify r − c, c = target − μ_NN(μ_s, a)
            centre = target - net.forward(mean[None], action[None])[0]
        aim = target - centre
        shape = linearised_image(net, mean, cov, rho, action)
        scale = (float(np.sqrt(np.linalg.eigvalsh(shape)[-1])) if self.centre == "nominal"
                 else residual_scale(net, bounds, aim))
        shape_t = psd_sqrt(shape / scale ** 2) if free else shape / scale ** 2
        # A stalled solve's point is kept for the branched programs: the check below makes
        # any point sound (Ω/(1+η)), and the smallest certificate wins anyway.
        salvage = len(prog.pieces) > 1
        Qs = state_qc(np.zeros_like(mean), cov / sc ** 2, rho, eps=0.0)
        data = []
        for piece in prog.pieces:
            c_all, d0 = piece.lift.all_offsets(mean, action, net=net)
            data.append((c_all, lo_all, hi_all, d0 - aim))
        if self.direct:
            sol, om_t, shift = prog.run(Qs, shape_t, scale, data, self.solver_opts, salvage)
            out = Outcome(sol.status, sol.ok, sol.solver_ms, "" if sol.ok else f"solver status {sol.status}",
                          salvaged=om_t is not None and not sol.ok)
            violation = lambda: prog.violation(rho, cov, scale)
        else:
            out, om_t, shift = self._run_cvxpy(prog, net, Qs, shape_t, scale, data, salvage)
            violation = lambda: max(piece.violation(rho, cov, lo_hi[2][piece.pattern == UNSTABLE], lo_hi[3])
                                    for piece, lo_hi in zip(prog.pieces, data))
        if not (out.ok or out.salvaged):
            return CertResult(None, out.status, False, 0.0, out.solver_ms, out.reason)
        if not finite(om_t):
            return CertResult(None, out.status, False, 0.0, out.solver_ms, "non-finite Omega")
        om_t = 0.5 * (om_t + om_t.T)
        eig = np.linalg.eigvalsh(om_t)
        if eig[0] <= 0:
            return CertResult(None, out.status, False, 0.0, out.solver_ms,
                              f"Omega not positive definite (min eig {eig[0]:.3g})")
        eta = violation()
        if not np.isfinite(eta) or eta > (1.0 if salvage else 1e-3):
            return CertResult(None, out.status, False, 0.0, out.solver_ms,
                              f"certificate LMI violated (eta={eta:.3g})")
        omega = om_t / scale ** 2
        if free:   # om_t = σΩ^½ and b̃ = shift: Ω = om_t²/σ², c = c₀ + σ om_t⁻¹ b̃
            omega = om_t @ om_t / scale ** 2
            centre = centre + scale * np.linalg.solve(om_t, shift)
        return CertResult(0.5 * (omega + omega.T) / (1.0 + eta),
                          out.status if out.ok else "stalled_verified", True, 0.0,
                          out.solver_ms, "", eta, centre=centre, pieces=len(prog.pieces))

    def _run_cvxpy(self, prog, net, Qs, shape_t, scale, data, salvage):
        """The compiled cvxpy program (direct=False): parameters set, solved; (Outcome, Ω̃, shift)."""
        prog.Qs.value, prog.shape_t.value = Qs, shape_t
        for piece, (c_all, lo_all, hi_all, d) in zip(prog.pieces, data):
            if self.parametric_output:   # this net's output map (a new last layer, maybe)
                piece.out.set_output(net.weights[-1])
            unstable = piece.pattern == UNSTABLE
            piece.relu.update(c_all[unstable], lo_all[unstable], hi_all[unstable])
            piece.update_phases(c_all, lo_all, hi_all)
            piece.out.update(d, scale)
        out = prog.compiled.run(self.solver_opts, salvage=salvage)
        shift = prog.shift.value if prog.shift is not None else None
        return out, prog.omega_t.value, shift


def _sampled_image(net: ReluNet, mean, cov, rho, action, target):
    """Minimum-volume ellipsoid (centre, A) of RETRY_SAMPLES residuals from the state set's
    surface (a fixed seed: deterministic), or None when they are flat."""
    s = sample_surface(mean, cov, rho, RETRY_SAMPLES, np.random.default_rng(0))
    return min_volume_ellipsoid(target - net.forward(s, np.broadcast_to(action, (len(s), action.size))))


def _looser(omega: np.ndarray, image, factor: float) -> bool:
    """Is {rᵀΩr ≤ 1} more than ``factor`` times the volume of the ellipsoid ``image``?"""
    return 0.5 * (np.linalg.slogdet(image[1])[1] - np.linalg.slogdet(omega)[1]) > np.log(factor)


def _branched_size(codes: np.ndarray, m: int, n_unstable: int, n_state: int) -> float:
    """Pieces × (phase products C(2m, 2) + 3 ReLU families per relaxed neuron) × N², N the
    side of a piece's lifted matrix: the solver data a branched program compiles."""
    relaxed = n_unstable - m
    return float(len(codes) * (m * (2 * m - 1) + 3 * relaxed) * (n_state + relaxed + 1) ** 2)


def _ms(res: CertResult) -> float:
    return res.solver_ms if np.isfinite(res.solver_ms) else 0.0


def _smaller(res: CertResult, than: CertResult) -> bool:
    """Is ``res`` a certificate of smaller volume than ``than`` (or the only one)?"""
    return res.ok and (not than.ok or np.linalg.slogdet(res.omega)[1] > np.linalg.slogdet(than.omega)[1])

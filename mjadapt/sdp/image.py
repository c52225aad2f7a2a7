"""The reach set's first-order image and the checks every certificate uses.

The Jacobian of μ_NN in the state at one point, the linearised image of an ellipsoidal
state set (the regulariser's units), the float64 rounding margin a tight certificate
needs, and the sampled coverage of a certificate (1.0 for a sound one). Pure numpy on a
ReluNet; ``certificate`` builds on them.
"""

from __future__ import annotations

import numpy as np

from .bounds import psd_sqrt, regularised_cov
from .ellipsoids import ellipsoid_form, sample_ellipsoid
from .network import ReluNet

FLAT_FLOOR = 1e-3  # relative eigenvalue floor of the regulariser's shape (see linearised_image)


def rounding_margin(net: ReluNet, omega, mean, cov, rho, action, target) -> float:
    """How much (r − c)ᵀΩ(r − c) can move from float64 rounding alone: of the state (one
    ulp of its largest entry per component, through the net's Jacobian) and of the
    residual (one ulp of its largest entry per component), with a factor 4 to spare.

    A state of 5·10⁴ m with a 10⁻⁶ m semi-axis cannot be written closer than 7·10⁻¹² m:
    5·10⁻⁶ of that axis, which a tight certificate would miss by that much.
    """
    half = np.sqrt(rho * np.clip(np.diag(cov), 0.0, None))
    ds = np.spacing(np.max(np.abs(mean)) + np.max(half)) * np.sqrt(mean.size)
    J = jacobian(net, mean, action)
    root = psd_sqrt(omega)                                         # Ω^½
    y = np.max(np.abs(target)) + np.max(np.abs(net.forward(mean[None], action[None])))
    dr = np.linalg.norm(root @ J, 2) * ds + np.linalg.norm(root, 2) * np.spacing(y) * np.sqrt(target.size)
    return float(4.0 * (2.0 * dr + dr * dr))


def jacobian(net: ReluNet, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """∂μ_NN/∂s at (state, action): the product of the active linear pieces there."""
    ys = net.preactivations(state[None], action[None])
    J = net.weights[0][:, :net.n_state]
    for w, y in zip(net.weights[1:], ys):
        J = w @ ((y[0] > 0)[:, None] * J)
    return J


def linearised_image(net: ReluNet, mean, cov, rho, action) -> np.ndarray:
    """S = ρ J Σ Jᵀ + FLAT_FLOOR·λ_max(S)·I: the shape of the reach set to first order.

    Only used to measure the regulariser in O(1) units. The floor bounds the
    program where the image is flat (rank J < outputs): there the certificate's
    semi-axes stop at ~sqrt(flat_reg·FLAT_FLOOR) of the largest one (scale-free).
    """
    J = jacobian(net, np.asarray(mean, float), np.atleast_1d(np.asarray(action, float)))
    S = rho * J @ regularised_cov(cov) @ J.T
    S = 0.5 * (S + S.T)
    k = S.shape[0]
    floor = FLAT_FLOOR * max(float(np.linalg.eigvalsh(S)[-1]), 1e-300)
    return S + floor * np.eye(k)


def coverage(net: ReluNet, state_mean, state_cov, rho, action, target, omega,
             n_samples: int = 2000, rng: np.random.Generator | None = None,
             tol: float = 1e-6, centre=None) -> float:
    """Fraction of sampled residuals with (r − c)ᵀΩ(r − c) ≤ 1 + tol; 1.0 for a correct certificate."""
    if omega is None:
        return float("nan")
    rng = rng if rng is not None else np.random.default_rng(0)
    s = sample_ellipsoid(state_mean, state_cov, rho, n_samples, rng)
    a = np.broadcast_to(np.atleast_1d(np.asarray(action, float)), (n_samples, net.n_action))
    r = np.asarray(target, float).reshape(-1) - net.forward(s, a)
    return float(np.mean(ellipsoid_form(r, omega, centre) <= 1.0 + tol))



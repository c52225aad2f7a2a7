"""Convex programs over folded ReLU surrogates (docs/design.md §3), scenario-agnostic.

ReachCertifier  certified residual ellipsoid for a given action (Lemma 2)
PaperSDP        the paper's Theorem 1 adapter (its action collapses to ~0: expected)
LiftedSDP       Shor / moment relaxation of eq. (mainopt), the corrected adapter
coverage        Monte-Carlo check of a certificate (must be 1.0)
ellipsoids      samplers, the quadratic form and the volume ratio of ellipsoids
"""
from .bounds import ellipsoid_box, interval_bounds, preactivation_bounds, regularised_cov
from .certificate import CertResult, ReachCertifier, coverage
from .ellipsoids import ellipsoid_form, min_volume_ellipsoid, sample_ellipsoid, sample_surface, volume_ratio
from .lifted import LiftedSDP
from .network import ReluNet, random_relu_net
from .quadratic import chi2_radius, state_qc
from .solve import SdpResult
from .theorem1 import PaperSDP, convex_concave_iterations

__all__ = [
    "ReluNet", "random_relu_net", "ellipsoid_box", "interval_bounds", "preactivation_bounds",
    "regularised_cov", "chi2_radius", "state_qc", "ReachCertifier", "CertResult", "coverage",
    "sample_ellipsoid", "sample_surface", "ellipsoid_form", "min_volume_ellipsoid", "volume_ratio",
    "PaperSDP", "convex_concave_iterations", "LiftedSDP", "SdpResult",
]

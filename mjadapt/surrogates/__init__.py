"""Surrogates of the deployment dynamics, learned from MuJoCo data (paper §2, §4.1).

Three networks per (task, variant), trained on transitions (s_t, a_t, s_{t+1})
collected in the variant's MuJoCo deployment environment with a given pi*:
mu_NN, the small ReLU net the convex programs see; Sigma_NN, the covariance of
s_{t+1}; and mu*_NN, the deep net of the comparison step (eq. 12). The pipeline,
one module each:

* :mod:`~mjadapt.surrogates.data`: the rollouts and the held-out split (``collect``);
* :mod:`~mjadapt.surrogates.nets`: the torch networks and their architecture;
* :mod:`~mjadapt.surrogates.fit`: the training loops (``fit_mu``, ``fit_deep``, ``fit_sigma``);
* :mod:`~mjadapt.surrogates.model`: the :class:`Surrogates` the adapters call, and
  mu_NN exported as a plain ReLU net (``export_relu_net``);
* :mod:`~mjadapt.surrogates.calibration`: held-out evaluation and the conformal
  calibration of Sigma_NN;
* :mod:`~mjadapt.surrogates.store`: the cache key, ``load_or_train`` and the report.
"""

from mjadapt.surrogates.calibration import calibrate, conformal_scales, evaluate
from mjadapt.surrogates.data import ALL_KINDS, Dataset, collect, resolve_variant
from mjadapt.surrogates.fit import fit_deep, fit_mu, fit_sigma
from mjadapt.surrogates.model import Surrogates, export_relu_net
from mjadapt.surrogates.nets import DeepNet, Embedder, MuNet, SigmaNet, to_tensor
from mjadapt.surrogates.store import KIND, load_or_train, surrogate_key, train, train_report

__all__ = [
    "ALL_KINDS", "Dataset", "collect", "resolve_variant",
    "DeepNet", "Embedder", "MuNet", "SigmaNet", "to_tensor",
    "fit_deep", "fit_mu", "fit_sigma",
    "Surrogates", "export_relu_net",
    "calibrate", "conformal_scales", "evaluate",
    "KIND", "load_or_train", "surrogate_key", "train", "train_report",
]

"""The surrogates of a variant, trained once and cached: key, training, artifact, report.

``load_or_train`` returns the variant's :class:`~mjadapt.surrogates.model.Surrogates`
from the cache or the artifact shipped in the package, and otherwise collects data
with the given pi*, fits the three networks, evaluates and calibrates them, and caches
them as one ``.npz`` via :mod:`mjadapt.cache`. The key hashes everything they depend
on, pi*'s own key included; pi* itself is the caller's (:mod:`mjadapt.policy`).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from mjadapt import cache
from mjadapt.policy import Policy, TrainingError, policy_key
from mjadapt.surrogates.calibration import calibrate, evaluate
from mjadapt.surrogates.data import Dataset, collect, resolve_variant
from mjadapt.surrogates.fit import fit_deep, fit_mu, fit_sigma
from mjadapt.surrogates.model import Surrogates
from mjadapt.surrogates.nets import architecture, build_models
from mjadapt.tasks import Variant

SURROGATE_CODE_VERSION = "surrogates-4"   # not bumped by the calibration (see calibrate: old artifacts still load)
KIND = "surrogates"


def surrogate_key(task, variant: str | Variant | None = None, seed: int = 0,
                  policy: str | None = None) -> str:
    """The cache key of a variant's surrogates. It embeds pi*'s key (``policy``; default
    mjadapt's trained pi*): their data are pi*'s rollouts and tau_opt's neighbourhood, and
    their calibration is pi*'s own closed loop, so another pi* means other surrogates."""
    v = resolve_variant(task, variant)
    return task.fingerprint(SURROGATE_CODE_VERSION, v.deployment, task.surrogate, task.episode,
                            policy or policy_key(task), seed)


def train(task, data: Dataset, variant: str, key: str = "", seed: int = 0, progress: bool = True,
          skip: bool = True) -> Surrogates:
    """Fit the three networks on a dataset and evaluate them on its held-out part."""
    n, m = data.states.shape[1], data.actions.shape[1]
    mu, mu_info = fit_mu(task, data, seed, progress, skip=skip)
    deep, deep_info = fit_deep(task, data, seed, progress)
    sigma, sigma_info = fit_sigma(task, data, seed, progress)
    ho, cho = data.heldout, data.cov_heldout
    heldout = {"states": data.states[ho], "actions": data.actions[ho], "next_states": data.next_states[ho],
               "kind": data.kind[ho],
               "cov_states": data.cov_states[cho], "cov_actions": data.cov_actions[cho],
               "covs": data.covs[cho], "cov_means": data.cov_means[cho],
               "cov_train_mean": data.covs[~cho].mean(0)}
    all_s = np.vstack([data.states, data.next_states])
    report = {
        "data": {**data.counts(), **data.info, "state_low": all_s.min(0).tolist(),
                 "state_high": all_s.max(0).tolist()},
        "mu": {**mu_info, "sizes": mu.sizes,
               "embedder_sizes": ([n] + list(task.surrogate.embed_hidden) + [task.surrogate.embed_dim]
                                  if mu.embedder is not None else None),
               "pass_through_units_per_layer": 2 * n if skip else 0,
               "exported_sizes": [mu.n_in] + [h + (2 * n if skip else 0) for h in mu.sizes[1:-1]] + [n]},
        "deep": {**deep_info, "sizes": deep.sizes},
        "sigma": {**sigma_info, "sizes": sigma.sizes},
        "arch": architecture(task, n, m, skip),
        "seed": seed,
    }
    sur = Surrogates(task.id, variant, key, mu, deep, sigma, report=report, heldout=heldout)
    if list(sur.relu_net.hidden_sizes) != report["mu"]["exported_sizes"][1:-1]:
        raise AssertionError("exported ReluNet sizes disagree with the report")
    report["evaluation"] = evaluate(task, sur)
    report["calibration"] = calibrate(sur, task.adapter.probability)
    report["cached"] = False
    return sur


def load_or_train(task, variant: str | Variant | None, policy: Policy, progress: bool = True,
                  force: bool = False, seed: int = 0) -> Surrogates:
    """The variant's surrogates from the cache (or shipped artifact); rebuilt if missing or stale.

    ``policy`` is the task's pi* (``mjadapt.policy.load_or_train``): it drives the data
    collection when the surrogates are rebuilt."""
    v = resolve_variant(task, variant)
    key = surrogate_key(task, v, seed, getattr(policy, "key", None) or None)
    found = None if force else cache.load_any(KIND, task.id, v.name, key)
    if found is not None:
        arrays, meta = found
        try:
            return _from_arrays(task, v.name, key, arrays, meta)
        except Exception as err:   # unreadable content under a valid header: rebuild
            warnings.warn(f"surrogates {task.id}/{v.name}: unusable cache ({cache.one_line(err)}); rebuilding",
                          stacklevel=2)
    t0 = time.perf_counter()
    data = collect(task, v, policy, seed=seed, progress=progress)
    sur = train(task, data, v.name, key, seed=seed, progress=progress)
    sur.report["total_seconds"] = time.perf_counter() - t0
    bad = cache.all_finite({k: val for k, val in _to_arrays(sur).items() if not k.startswith("heldout/")})
    if bad is not None:
        raise TrainingError(f"surrogates {task.id}/{v.name}: training diverged (non-finite {bad}); "
                            f"lower [surrogate] learning_rate or check the [deployment] table")
    meta = {"report": {k: val for k, val in sur.report.items() if k != "cached"},
            "arch": sur.report["arch"]}
    cache.save(cache.artifact_path(KIND, task.id, v.name, key), key, _to_arrays(sur), meta)
    if progress:
        ev = sur.report["evaluation"]
        print(f"surrogates {task.id}/{v.name}: mu_NN rmse {ev['mu']['heldout_rmse']:.3g} "
              f"(persistence {ev['mu']['persistence_rmse']:.3g}), mu*_NN {ev['deep']['heldout_rmse']:.3g}, "
              f"{sur.report['data']['transitions']} transitions, {sur.report['total_seconds']:.0f} s")
    return sur


def _from_arrays(task, variant: str, key: str, arrays: dict, meta: dict) -> Surrogates:
    """Surrogates from a cached artifact; ValueError if its content is unusable."""
    bad = cache.all_finite({k: v for k, v in arrays.items() if not k.startswith("heldout/")})
    if bad is not None:
        raise ValueError(f"non-finite values in {bad}")
    arch = meta["arch"]
    if arch != architecture(task, arch["n"], arch["m"], arch["skip"]):
        raise ValueError("architecture differs from the task's surrogate spec")
    models = build_models(arch)
    for prefix, model in zip(("mu", "deep", "sigma"), models):
        state = {k[len(prefix) + 1:]: torch.as_tensor(v) for k, v in arrays.items()
                 if k.startswith(prefix + "/")}
        model.load_state_dict(state, strict=True)
        model.eval()
    heldout = {k[len("heldout/"):]: v for k, v in arrays.items() if k.startswith("heldout/")}
    sur = Surrogates(task.id, variant, key, *models, report={**meta["report"], "cached": True},
                     heldout=heldout)
    p = task.adapter.probability
    if sur.report.get("calibration", {}).get("probability") != p:   # older artifact or other p
        sur.report["calibration"] = calibrate(sur, p)
    return sur


def _to_arrays(sur: Surrogates) -> dict[str, np.ndarray]:
    """The artifact's arrays: the three nets' state dicts and the held-out data."""
    out = {}
    for prefix, model in (("mu", sur.mu_model), ("deep", sur.deep_model), ("sigma", sur.sigma_model)):
        for k, v in model.state_dict().items():
            out[f"{prefix}/{k}"] = v.detach().numpy()
    for k, v in sur.heldout.items():
        out[f"heldout/{k}"] = np.asarray(v)
    return out


def train_report(task, variant: str | Variant | None, policy: Policy | None,
                 surrogates: Surrogates) -> dict:
    """docs/design.md §2: {"surrogates": {"mu", "deep", "sigma"}, "policy"} for train_report.json."""
    v = resolve_variant(task, variant)
    ev = evaluate(task, surrogates)
    rep, data = surrogates.report, surrogates.report["data"]
    sur = {}
    for name in ("mu", "deep", "sigma"):
        info = {k: val for k, val in rep[name].items()}
        train_n = data["covariance_train"] if name == "sigma" else data["train"]
        sur[name] = {**ev[name], **info, "train_samples": train_n}
    sur["sigma"]["calibration"] = surrogates.calibration
    sur["mu"]["embedder"] = surrogates.embed_dim > 0
    pol = {k: (val if isinstance(val, (int, float, str, bool, type(None))) else str(val))
           for k, val in getattr(policy, "report", {}).items()}
    pol["key"] = getattr(policy, "key", None) or policy_key(task)
    return {"task": task.id, "variant": v.name, "key": surrogates.key, "cached": rep.get("cached", False),
            "data": {k: val for k, val in data.items() if k not in ("state_low", "state_high")},
            "surrogates": sur, "policy": pol}

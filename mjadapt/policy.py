"""pi*: a feedback policy trained in the analytic model (or given by the user), and tau_opt.

The training models are differentiable torch code, so pi* is trained by
backpropagation through batched rollouts (a deterministic-policy analogue of
model-based RL that takes minutes on a CPU). The trained weights and the
optimal trajectory tau_opt are cached together, keyed by a hash of everything
they depend on.

A user's policy (``--policy``, :func:`load` with a source) replaces the trained one:
a TorchScript file, a ``torch.save``'d ``nn.Module`` or ``module.path:callable``
(numpy observation (k,) -> action (m,)); tau_opt is its rollout in the training model.
Its key hashes the file's bytes or the callable's module source and name, so everything
keyed by pi* (the surrogates: their data are pi*'s rollouts) is rebuilt per policy.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import inspect
import logging
import sys
import time
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from mjadapt import cache
from mjadapt.scenarios import policy_input_size, policy_observation, scenario_module, training_model
from mjadapt.schema import IMPORT_PATH, TaskError

POLICY_CODE_VERSION = "policy-1"
USER_POLICY_VERSION = "user-policy-1"


class TrainingError(TaskError):
    """Training produced NaN/inf (a one-line user error: the task's settings diverge)."""


class PolicyNet(torch.nn.Module):
    """MLP on the policy's inputs, affine input scaling, tanh squashed into the action box."""

    def __init__(self, n_in: int, hidden: tuple[int, ...], activation: str,
                 low: np.ndarray, high: np.ndarray):
        super().__init__()
        act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[activation]
        layers, width = [], n_in
        for h in hidden:
            layers += [torch.nn.Linear(width, h), act()]
            width = h
        layers.append(torch.nn.Linear(width, len(low)))
        self.net = torch.nn.Sequential(*layers).double()
        self.register_buffer("in_mean", torch.zeros(n_in, dtype=torch.float64))
        self.register_buffer("in_scale", torch.ones(n_in, dtype=torch.float64))
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float64))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float64))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = torch.tanh(self.net((x - self.in_mean) / self.in_scale))
        return self.low + (u + 1) * 0.5 * (self.high - self.low)


@dataclass
class Policy:
    """pi* as a numpy callable on task state vectors, plus tau_opt.

    ``observe`` maps task states (B, n) to what the net reads. It belongs to an
    environment (cruise: its v_set): loaded, pi* reads as in training, and each
    episode rebinds it to its own environment with ``for_environment``.
    """

    net: PolicyNet
    observe: Callable[[np.ndarray], np.ndarray]
    tau_opt: np.ndarray       # (T+1, n) states of the training-model rollout
    tau_actions: np.ndarray   # (T, m)
    report: dict
    key: str = ""             # what artifacts that depend on pi* are keyed by (policy_key)
    source: str | None = None   # None: mjadapt's trained pi*; else the user policy as given

    def for_environment(self, task, params) -> "Policy":
        """The same pi* reading its observation with the set-points of ``params``' environment."""
        return dataclasses.replace(self, observe=policy_observation(task, params))

    def __call__(self, state: np.ndarray) -> np.ndarray:
        """pi*(s) in numpy from the frozen weights: every method calls it every step, and
        torch's per-call overhead (~0.45 ms) was the largest cost of the cheap methods."""
        s = np.asarray(state, dtype=np.float64)
        single = s.ndim == 1
        layers, act, mean, scale, low, high = self._numpy
        h = (self.observe(np.atleast_2d(s)) - mean) / scale
        for i, (w, b) in enumerate(layers):
            h = h @ w + b
            if i < len(layers) - 1:
                h = np.tanh(h) if act == "tanh" else np.maximum(h, 0.0)
        a = low + (np.tanh(h) + 1) * 0.5 * (high - low)
        return a[0] if single else a

    @functools.cached_property
    def _numpy(self):
        """The net's weights as float64 arrays (the policy is not trained after loading)."""
        mods = list(self.net.net)
        linears = [m for m in mods if isinstance(m, torch.nn.Linear)]
        act = "tanh" if any(isinstance(m, torch.nn.Tanh) for m in mods) else "relu"
        arr = lambda t: t.detach().double().numpy().copy()
        layers = [(arr(m.weight).T, arr(m.bias)) for m in linears]
        return (layers, act, arr(self.net.in_mean), arr(self.net.in_scale),
                arr(self.net.low), arr(self.net.high))


def policy_key(task) -> str:
    return task.fingerprint(POLICY_CODE_VERSION, task.episode, task.training, task.objective, task.policy)


def _make_net(task) -> PolicyNet:
    ep, spec = task.episode, task.policy
    return PolicyNet(policy_input_size(task), spec.hidden, spec.activation,
                     np.asarray(ep.action_low), np.asarray(ep.action_high))


def rollout(task, model, net: PolicyNet, full: torch.Tensor, steps: int,
            generator: torch.Generator | None, k0: int = 0):
    """Batched closed-loop rollout: states (B,T+1,n), actions (B,T,m), extras dict of (B,T+1)."""
    states, actions, extras = [model.observe(full)], [], [model.extras(full, k0)]
    for k in range(k0, k0 + steps):
        a = net(model.policy_observation(full))
        noise = None if generator is None else model.sample_noise(full.shape[0], generator)
        full = model.step(full, a, k, noise)
        states.append(model.observe(full))
        actions.append(a)
        extras.append(model.extras(full, k + 1))
    stacked = {key: torch.stack([e[key] for e in extras], dim=1) for key in extras[0]} if extras[0] else {}
    return torch.stack(states, 1), torch.stack(actions, 1), stacked


def train_policy(task, seed: int = 0, progress: bool = True) -> tuple[PolicyNet, dict]:
    """Adam on the task objective through the differentiable training model.

    Runs single-threaded: the tensors are tiny, so intra-op threads only add
    overhead (and contend with parallel benchmark workers).
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train_policy(task, seed, progress)
    finally:
        torch.set_num_threads(threads)


def _train_policy(task, seed: int, progress: bool) -> tuple[PolicyNet, dict]:
    torch.manual_seed(seed)
    spec, model = task.policy, training_model(task)
    cost_fn = scenario_module(task.scenario).policy_cost
    net = _make_net(task)
    gen = torch.Generator().manual_seed(seed)
    steps = spec.train_steps or task.episode.steps
    spread = torch.tensor(spec.initial_spread or [0.0] * model.full_dim, dtype=torch.float64)
    if spread.numel() != model.full_dim:
        raise ValueError(f"{task.path.name}: [policy] initial_spread needs {model.full_dim} entries "
                         f"(one per full model state), got {spread.numel()}")

    with torch.no_grad():  # input scaling from an open-loop rollout of the untrained net
        s, _, _ = rollout(task, model, net, model.initial(8), task.episode.steps, gen)
        flat = policy_observation(task, task.training)(s.reshape(-1, s.shape[-1]))
        net.in_mean.copy_(flat.mean(0))
        net.in_scale.copy_(flat.std(0).clamp_min(1e-3))

    opt = torch.optim.Adam(net.parameters(), lr=spec.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, spec.iterations, eta_min=spec.learning_rate * 0.05)
    losses, t0 = [], time.perf_counter()
    bar = tqdm(range(spec.iterations), desc=f"pi* {task.id}", disable=not progress, leave=False, mininterval=1.0)
    for _ in bar:
        full = model.initial(spec.batch)  # perturbed, then re-projected by the model (car heading)
        full = model.initial(spec.batch, full + spread * torch.randn(full.shape, generator=gen,
                                                                     dtype=torch.float64))
        k0 = 0
        if steps < task.episode.steps:
            k0 = int(torch.randint(0, task.episode.steps - steps + 1, (1,), generator=gen))
            with torch.no_grad():  # start the chunk where pi* itself would be at k0
                for k in range(k0):
                    a = net(model.policy_observation(full))
                    full = model.step(full, a, k, model.sample_noise(full.shape[0], gen))
        states, actions, extras = rollout(task, model, net, full, steps, gen, k0)
        loss = cost_fn(task, states, actions, extras).mean()
        if not torch.isfinite(loss):
            raise TrainingError(f"pi* {task.id}: training diverged (loss {loss.item()} at iteration "
                                f"{len(losses)}); lower [policy] learning_rate or check the [training] "
                                f"and [objective] tables")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
        bar.set_postfix(loss=f"{losses[-1]:.4g}")
    report = {"iterations": spec.iterations, "batch": spec.batch, "train_steps": steps,
              "final_loss": float(np.mean(losses[-10:])), "first_loss": losses[0],
              "train_seconds": time.perf_counter() - t0, "seed": seed}
    if progress:
        print(f"pi* {task.id}: loss {losses[0]:.4g} -> {report['final_loss']:.4g} "
              f"in {report['train_seconds']:.1f} s")
    return net, report


def optimal_trajectory(task, net: PolicyNet) -> tuple[np.ndarray, np.ndarray]:
    """tau_opt: pi* in the training model from the task's initial state, seeded noise."""
    model = training_model(task)
    gen = torch.Generator().manual_seed(task.policy.reference_seed)
    with torch.no_grad():
        s, a, _ = rollout(task, model, net, model.initial(1), task.episode.steps, gen)
    return s[0].numpy(), a[0].numpy()


def _to_arrays(net: PolicyNet) -> dict[str, np.ndarray]:
    return {f"policy/{k}": v.detach().numpy() for k, v in net.state_dict().items()}


def _from_arrays(task, arrays: dict[str, np.ndarray]) -> tuple[PolicyNet, np.ndarray, np.ndarray]:
    """pi*'s net, tau_opt and tau_actions from an artifact; ValueError (one line) if unusable."""
    T, n, m = task.episode.steps, len(task.episode.state_names), len(task.episode.action_names)
    for name, shape in (("tau_opt", (T + 1, n)), ("tau_actions", (T, m))):
        if name not in arrays:
            raise ValueError(f"missing {name}")
        if arrays[name].shape != shape:
            raise ValueError(f"{name} has shape {arrays[name].shape}, expected {shape}")
    bad = cache.all_finite(arrays)
    if bad is not None:
        raise ValueError(f"non-finite values in {bad}")
    net = _make_net(task)
    state = {k[len("policy/"):]: torch.as_tensor(v) for k, v in arrays.items() if k.startswith("policy/")}
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as err:  # missing/unexpected keys or wrong shapes
        raise ValueError(str(err).replace("\n", " ").replace("\t", "")) from None
    return net, arrays["tau_opt"], arrays["tau_actions"]


def _check_trained(task, net: PolicyNet, tau: np.ndarray, tau_a: np.ndarray) -> None:
    """Training that produced NaN/inf weights or a non-finite tau_opt stops here, before the cache."""
    bad = cache.all_finite({**_to_arrays(net), "tau_opt": tau, "tau_actions": tau_a})
    if bad is not None:
        raise TrainingError(f"pi* {task.id}: training diverged (non-finite {bad}); lower [policy] "
                            f"learning_rate or check the [training] and [objective] tables")


def load_or_train(task, progress: bool = True, force: bool = False) -> Policy:
    """pi* and tau_opt from the cache (or shipped artifact); trained if missing or stale."""
    key = policy_key(task)
    found = None if force else cache.load_any("policy", task.id, "training", key)
    if found is not None:
        arrays, meta = found
        try:
            net, tau, tau_a = _from_arrays(task, arrays)
            return Policy(net, policy_observation(task, task.training), tau, tau_a, {**meta, "cached": True},
                          key)
        except ValueError as err:   # unusable content under a valid header: rebuild
            warnings.warn(f"pi* {task.id}: unusable cache ({cache.one_line(err)}); rebuilding", stacklevel=2)
    net, report = train_policy(task, progress=progress)
    tau, tau_a = optimal_trajectory(task, net)
    _check_trained(task, net, tau, tau_a)
    cache.save(cache.artifact_path("policy", task.id, "training", key), key,
               {**_to_arrays(net), "tau_opt": tau, "tau_actions": tau_a}, report)
    return Policy(net, policy_observation(task, task.training), tau, tau_a, {**report, "cached": False}, key)


# --------------------------------------------------------------------------- a user's policy

class PolicyError(TaskError):
    """A user policy that does not load, or fails or returns the wrong shape (one line)."""


@dataclass(frozen=True)
class PolicySource:
    """A ``--policy`` as resolved at the door: a file (absolute path) or ``module.path:callable``."""

    text: str
    kind: str                  # "file" or "callable"

    @property
    def is_file(self) -> bool:
        return self.kind == "file"


def resolve_source(text: str) -> PolicySource:
    """``--policy TEXT``: an existing file, or ``module.path:callable``; one-line TaskError."""
    text = str(text).strip()
    path = Path(text).expanduser()
    if path.is_file():
        return PolicySource(str(path.resolve()), "file")
    if IMPORT_PATH.fullmatch(text):
        return PolicySource(text, "callable")
    raise PolicyError(f"--policy {text!r}: no such file, and not module.path:callable")


def source_fingerprint(source: PolicySource) -> str:
    """A hash of what the policy computes: the file's content, or the callable's module source
    and qualified name (helpers it imports from other modules are not covered). torch's files
    are zip archives whose top folder is the file's stem: their members are hashed without
    it, so a renamed copy is the same policy."""
    h = hashlib.sha256()
    if source.is_file and zipfile.is_zipfile(source.text):
        with zipfile.ZipFile(source.text) as archive:
            for name in sorted(archive.namelist(), key=lambda n: n.partition("/")[2]):
                h.update(name.partition("/")[2].encode() + b"\0" + archive.read(name))
    elif source.is_file:
        h.update(Path(source.text).read_bytes())
    else:
        obj, module = _import_callable(source.text)
        try:
            code = inspect.getsource(module).encode()
        except (OSError, TypeError):
            file = getattr(module, "__file__", None)
            if file is None:
                raise PolicyError(f"policy {source.text!r}: its module has no source to fingerprint") from None
            code = Path(file).read_bytes()
        h.update(source.text.split(":")[1].encode() + b"\0" + code)
    return h.hexdigest()[:16]


def user_policy_key(task, source: PolicySource) -> str:
    """The key of a user policy on ``task``: tau_opt depends on the policy, the episode, the
    training model and the reference seed (not on the [policy] table, which trains mjadapt's)."""
    return task.fingerprint(USER_POLICY_VERSION, task.episode, task.training,
                            task.policy.reference_seed, source_fingerprint(source))


def _import_callable(text: str):
    module_name, _, attr = text.partition(":")
    where = f"policy {text!r}"
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # noqa: BLE001 - the user's module: any failure, one line
        raise PolicyError(f"{where} does not import: {err.__class__.__name__}: {cache.one_line(err)}") from None
    obj = module
    try:
        for part in attr.split("."):
            obj = getattr(obj, part)
    except AttributeError:
        raise PolicyError(f"{where}: module {module_name!r} has no {attr!r}") from None
    if not callable(obj):
        raise PolicyError(f"{where}: {attr!r} is not callable")
    return obj, sys.modules.get(getattr(obj, "__module__", module_name), module)


def _load_file(path: str) -> tuple[torch.nn.Module, str]:
    """The module in a policy file and its kind: a ``torch.export`` archive (``.pt2``), a
    TorchScript archive, else a ``torch.save``'d nn.Module (unpickled: the user's own file)."""
    where = f"policy file {path}"
    with warnings.catch_warnings():   # torch 2.13 deprecates TorchScript; its files still load
        warnings.simplefilter("ignore", DeprecationWarning)
        if path.endswith(".pt2"):   # torch.export's archives (torch reads no other name)
            log = logging.getLogger("torch.export")   # it logs a traceback before raising
            level = log.level
            log.setLevel(logging.CRITICAL)
            try:
                return torch.export.load(path).module(), "torch-export"
            except Exception as err:  # noqa: BLE001 - a broken archive: one line
                raise PolicyError(f"{where}: not a torch.export archive ({err.__class__.__name__}: "
                                  f"{cache.one_line(err)})") from None
            finally:
                log.setLevel(level)
        try:
            return torch.jit.load(path, map_location="cpu"), "torchscript"
        except (RuntimeError, ValueError):
            pass   # not TorchScript
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - unreadable or its class does not import: one line
        raise PolicyError(f"{where}: neither TorchScript nor a torch.save'd module "
                          f"({err.__class__.__name__}: {cache.one_line(err)})") from None
    if not isinstance(obj, torch.nn.Module):
        raise PolicyError(f"{where}: holds a {type(obj).__name__}, not a module (a state_dict needs its "
                          f"class: torch.save the module itself, or a TorchScript)")
    return obj, "torch-module"


class UserPolicyFunction:
    """A user's policy as pi* is called: torch (B, k) -> (B, m) in the training-model rollout,
    numpy (B, k) -> (B, m) in episodes. Actions are clipped into the action box (as the
    environments clip them); a failure or a wrong shape is a one-line PolicyError naming it."""

    def __init__(self, source: PolicySource, low: np.ndarray, high: np.ndarray):
        self.name = source.text
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        if source.is_file:
            module, self.kind = _load_file(source.text)
            if self.kind != "torch-export":   # an exported program's module has no eval mode
                module.eval()
            tensors = [*module.parameters(), *module.buffers()]
            self.dtype = next((t.dtype for t in tensors if t.is_floating_point()), torch.float64)
            self.module, self.fn = module, None
        else:
            fn, _ = _import_callable(source.text)
            self.module, self.fn, self.kind = None, fn, "callable"

    def numpy(self, obs: np.ndarray) -> np.ndarray:
        obs = np.atleast_2d(np.asarray(obs, np.float64))
        m = len(self.low)
        try:
            if self.module is not None:   # exported programs have static shapes: one row a call
                rows = [obs[i:i + 1] for i in range(len(obs))] if self.kind == "torch-export" else [obs]
                with torch.no_grad():
                    out = [self.module(torch.as_tensor(r, dtype=self.dtype)) for r in rows]
                out = np.concatenate([np.asarray(o.detach().double().numpy() if isinstance(o, torch.Tensor)
                                                 else o, np.float64).reshape(len(r), -1)
                                      for o, r in zip(out, rows)])
            else:
                out = np.stack([np.asarray(self.fn(row.copy()), np.float64).reshape(-1) for row in obs])
        except Exception as err:  # noqa: BLE001 - the user's code: one line naming it
            raise PolicyError(f"policy {self.name}: {err.__class__.__name__}: {cache.one_line(err)}") from None
        if out.size != len(obs) * m:
            raise PolicyError(f"policy {self.name}: returned {out.size // max(1, len(obs))} number(s) per "
                              f"observation of {obs.shape[1]}, expected {m} (the task's actions)")
        return np.clip(out.reshape(len(obs), m), self.low, self.high)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.numpy(obs.detach().numpy()), dtype=torch.float64)


@dataclass
class UserPolicy(Policy):
    """pi* given by the user (``net`` is its :class:`UserPolicyFunction`)."""

    def __call__(self, state: np.ndarray) -> np.ndarray:
        s = np.asarray(state, dtype=np.float64)
        a = self.net.numpy(self.observe(np.atleast_2d(s)))
        return a[0] if s.ndim == 1 else a


def load_user_policy(task, source: str | PolicySource) -> UserPolicy:
    """A user policy on ``task`` and tau_opt, its rollout in the training model (not cached:
    one seeded rollout). Checked on the way: it loads, maps an observation to m actions and
    keeps tau_opt finite; otherwise a one-line PolicyError."""
    source = source if isinstance(source, PolicySource) else resolve_source(source)
    ep = task.episode
    fn = UserPolicyFunction(source, np.asarray(ep.action_low), np.asarray(ep.action_high))
    t0 = time.perf_counter()
    tau, tau_a = optimal_trajectory(task, fn)
    bad = cache.all_finite({"tau_opt": tau, "tau_actions": tau_a})
    if bad is not None:
        step = int(np.argmax(~np.all(np.isfinite(tau if bad == "tau_opt" else tau_a), axis=1)))
        raise PolicyError(f"policy {source.text}: its rollout in the training model is non-finite "
                          f"at step {step} (NaN/inf action or state)")
    key = user_policy_key(task, source)
    report = {"source": source.text, "kind": fn.kind, "key": key, "cached": False,
              "rollout_seconds": time.perf_counter() - t0}
    return UserPolicy(fn, policy_observation(task, task.training), tau, tau_a, report, key, source.text)


def load(task, source: str | PolicySource | None = None, progress: bool = True, force: bool = False) -> Policy:
    """pi* of a run: mjadapt's trained one (``source`` None), or the user's (``--policy``)."""
    if source is None:
        return load_or_train(task, progress=progress, force=force)
    return load_user_policy(task, source)


def describe(policy: Policy) -> dict:
    """metrics.json's ``policy``: where pi* came from and its key."""
    if policy.source is None:
        return {"source": "mjadapt", "kind": "trained", "key": policy.key}
    return {"source": policy.source, "kind": policy.report.get("kind"), "key": policy.key}

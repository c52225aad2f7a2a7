"""Fitting the surrogate networks on a :class:`~mjadapt.surrogates.data.Dataset`.

* mu_NN (and the embedder M_p, jointly): to reach the accuracy the adapters need
  (the per-step change is tiny next to the state itself), mu_NN has a linear skip
  from its normalised input to its output, initialised by least squares; Adam on
  minibatches, then full-batch L-BFGS (which is what sharpens the cruise v_ref
  switch). Without the skip the car's held-out RMSE was 0.36x persistence, with it
  0.05x; on the linear car both sit at the noise floor.
* Sigma_NN: trained on sample covariances of s_{t+1} from repeated one-step draws at
  visited states (the paper's L_Sigma, a Frobenius loss, on per-dimension normalised
  covariances), keeping the epoch best on a validation fifth.
* mu*_NN: the least-squares linear part of the normalised change, then Adam on the
  deep tanh MLP (float32) for what is left.

Each fit runs in its own seeded torch session, so the three are independent of
each other and of the caller's torch state.
"""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from mjadapt import threads
from mjadapt.surrogates.data import Dataset
from mjadapt.surrogates.nets import DeepNet, MuNet, SigmaNet, to_tensor

DEEP_EPOCH_SAMPLES = 8192     # one deep epoch = one pass over at most this many samples
DEEP_MAX_LR = 1e-3            # the deep tanh net is trained with min(learning_rate, this)
SIGMA_VAR_FLOOR_REL = 1e-4    # variance floor (all directions), relative to the largest mean variance
MU_LBFGS_ITERS = 1500         # full-batch L-BFGS iterations after Adam for mu_NN (stops early)
# torch threads while training: mjadapt.threads.count() (MJADAPT_TORCH_THREADS, default 1).
# Measured on the 2-core box while other jobs ran: 2 threads made a training step ~10x
# slower than 1 (oversubscription), and the nets here are small.


@contextlib.contextmanager
def _torch_session(seed: int):
    old = torch.get_num_threads()
    torch.set_num_threads(threads.count())
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(old)


def lstsq(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """The least-squares solution of X b = Y, the same bits on every call (LAPACK ?gelsd, SVD).

    Not torch's default driver ?gelsy: ATen hands it an uninitialised pivot array (JPVT is
    an input of ?gelsy: nonzero entries fix columns first), so its column order, and the
    last bits of the solution, changed from call to call and between processes (measured:
    300 identical calls in one process gave 6 different results; L-BFGS then amplified
    the 1e-16 to 1e-11..1e-6 in the weights). ?gelsd is rank-revealing like ?gelsy.
    """
    return torch.linalg.lstsq(X, Y, driver="gelsd").solution


def _batch_size(n_samples: int, lo: int = 64, hi: int = 1024, per_epoch: int = 40) -> int:
    return int(np.clip(n_samples // per_epoch, lo, hi))


def _std(x: np.ndarray, floor: np.ndarray | float) -> np.ndarray:
    return np.maximum(x.std(0), floor)


def _adam_loop(params, loss_fn, n_samples: int, epochs: int, lr: float, batch: int,
               gen: torch.Generator, desc: str, progress: bool, epoch_samples: int | None = None,
               on_epoch=None):
    opt = torch.optim.Adam(params, lr=lr)
    per_epoch = min(n_samples, epoch_samples or n_samples)
    steps = max(1, math.ceil(per_epoch / batch))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs * steps, eta_min=lr * 0.01)
    bar = tqdm(range(epochs), desc=desc, disable=not progress, leave=False, mininterval=1.0)
    last = float("nan")
    for _ in bar:
        perm = torch.randperm(n_samples, generator=gen)[:per_epoch]
        total = 0.0
        for k in range(steps):
            idx = perm[k * batch:(k + 1) * batch]
            if len(idx) == 0:
                continue
            loss = loss_fn(idx)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        last = total / per_epoch
        bar.set_postfix(loss=f"{last:.3g}")
        if on_epoch is not None:
            on_epoch()
    return last


def _lbfgs_polish(model: nn.Module, loss_fn, n_samples: int, iterations: int) -> tuple[float, int]:
    """Full-batch L-BFGS after Adam (small nets only): sharpens e.g. the cruise v_ref switch."""
    everything = torch.arange(n_samples)
    if iterations <= 0:
        with torch.no_grad():
            return loss_fn(everything).item(), 0
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=iterations, history_size=50,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure():
        opt.zero_grad()
        loss = loss_fn(everything)
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return loss_fn(everything).item(), int(opt.state[opt._params[0]].get("n_iter", 0))


def fit_mu(task, data: Dataset, seed: int = 0, progress: bool = True, skip: bool = True,
           epochs: int | None = None, lbfgs: int | None = None) -> tuple[MuNet, dict]:
    """mu_NN (and the embedder, jointly): Adam on minibatches, then full-batch L-BFGS."""
    spec = task.surrogate
    n, m = data.states.shape[1], data.actions.shape[1]
    tr = data.train
    S, A, S1 = to_tensor(data.states[tr]), to_tensor(data.actions[tr]), to_tensor(data.next_states[tr])
    t0 = time.perf_counter()
    with _torch_session(seed):
        model = MuNet(n, m, spec.mu_hidden, spec.embed_dim, spec.embed_hidden, skip=skip)
        s_np, a_np, s1_np = S.numpy(), A.numpy(), S1.numpy()
        s_std = _std(s_np, 1e-6)
        with torch.no_grad():
            if model.embedder is not None:
                model.embedder.s_mean.copy_(to_tensor(s_np.mean(0)))
                model.embedder.s_std.copy_(to_tensor(s_std))
                in_mean = np.concatenate([np.zeros(spec.embed_dim), a_np.mean(0)])
                in_std = np.concatenate([np.ones(spec.embed_dim), _std(a_np, 1e-6)])
            else:
                in_mean = np.concatenate([s_np.mean(0), a_np.mean(0)])
                in_std = np.concatenate([s_std, _std(a_np, 1e-6)])
            model.in_mean.copy_(to_tensor(in_mean))
            model.in_std.copy_(to_tensor(in_std))
            d = s1_np - s_np
            if skip:   # outputs in units of the per-step change; linear part by least squares
                out_scale = np.maximum(d.std(0), np.maximum(1e-6 * s_std, 1e-12))
                out_mean = s1_np.mean(0)
            else:
                out_scale = _std(s1_np, 1e-6)
                out_mean = s1_np.mean(0)
            model.out_mean.copy_(to_tensor(out_mean))
            model.out_scale.copy_(to_tensor(out_scale))
            Y = (S1 - model.out_mean) / model.out_scale
            if skip:
                X = model.normalised_input(model.embed(S), A)
                X1 = torch.cat([X, torch.ones(len(X), 1, dtype=torch.float64)], 1)
                beta = lstsq(X1, Y)
                model.skip.weight.copy_(beta[:-1].T)
                model.out.bias.copy_(beta[-1])
                model.out.weight.mul_(0.1)
        gen = torch.Generator().manual_seed(seed)
        mse = lambda idx: ((model.normalised_from_embedded(model.embed(S[idx]), A[idx]) - Y[idx]) ** 2).mean()
        with torch.no_grad():
            first = mse(torch.arange(len(S))).item()
        adam_loss = _adam_loop(model.parameters(), mse, len(S), epochs or spec.epochs, spec.learning_rate,
                               _batch_size(len(S)), gen, f"mu_NN {task.id}", progress)
        t_adam = time.perf_counter() - t0
        last, lbfgs_iters = _lbfgs_polish(model, mse, len(S), MU_LBFGS_ITERS if lbfgs is None else lbfgs)
        model.eval()
        with torch.no_grad():   # pass-through offsets: below the data range of the skip term
            if skip:
                X = model.normalised_input(model.embed(S), A)
                v = (model.skip(X) * model.out_scale).numpy()
                lo, hi = v.min(0), v.max(0)
                model.pass_offset.copy_(to_tensor(lo - (hi - lo) - 1.0))
    info = {"train_seconds": time.perf_counter() - t0, "adam_seconds": t_adam, "first_loss": first,
            "adam_loss": adam_loss, "final_loss": last, "epochs": epochs or spec.epochs,
            "batch": _batch_size(len(S)), "lbfgs_iterations": lbfgs_iters, "skip": skip}
    return model, info


def fit_deep(task, data: Dataset, seed: int = 0, progress: bool = True,
             epochs: int | None = None) -> tuple[DeepNet, dict]:
    """mu*_NN: the least-squares linear part, then Adam on the float32 tanh MLP for the rest."""
    spec = task.surrogate
    n, m = data.states.shape[1], data.actions.shape[1]
    tr = data.train
    s_np, a_np, s1_np = data.states[tr], data.actions[tr], data.next_states[tr]
    t0 = time.perf_counter()
    with _torch_session(seed + 1):
        model = DeepNet(n, m, spec.deep_hidden)
        x = np.concatenate([s_np, a_np], 1)
        d = s1_np - s_np
        with torch.no_grad():
            model.in_mean.copy_(to_tensor(x.mean(0)))
            model.in_std.copy_(to_tensor(_std(x, 1e-6)))
            model.d_mean.copy_(to_tensor(d.mean(0)))
            model.d_std.copy_(to_tensor(np.maximum(d.std(0), 1e-12)))
            X64 = model.features(to_tensor(s_np), to_tensor(a_np))
            Y64 = (to_tensor(d) - model.d_mean) / model.d_std
            X1 = torch.cat([X64, torch.ones(len(X64), 1, dtype=torch.float64)], 1)
            model.linear.copy_(lstsq(X1, Y64))
        X = X64.float()
        Y = (Y64 - model.linear_part(X64)).float()
        gen = torch.Generator().manual_seed(seed + 1)
        mse = lambda idx: ((model.net(X[idx]) - Y[idx]) ** 2).mean()
        with torch.no_grad():
            first = mse(torch.arange(len(X))).item()
        batch = 256
        last = _adam_loop(model.parameters(), mse, len(X), epochs or spec.deep_epochs,
                          min(spec.learning_rate, DEEP_MAX_LR), batch, gen, f"mu*_NN {task.id}",
                          progress, epoch_samples=DEEP_EPOCH_SAMPLES)
        model.eval()
    info = {"train_seconds": time.perf_counter() - t0, "first_loss": first, "final_loss": last,
            "epochs": epochs or spec.deep_epochs, "batch": batch,
            "epoch_samples": min(len(X), DEEP_EPOCH_SAMPLES),
            "learning_rate": min(spec.learning_rate, DEEP_MAX_LR)}
    return model, info


def fit_sigma(task, data: Dataset, seed: int = 0, progress: bool = True,
              epochs: int | None = None) -> tuple[SigmaNet, dict]:
    """Sigma_NN on the training covariance samples (Frobenius loss), the best validation epoch."""
    spec = task.surrogate
    n, m = data.states.shape[1], data.actions.shape[1]
    tr = ~data.cov_heldout
    if tr.sum() == 0:
        raise ValueError(f"{task.id}: no covariance samples to train Sigma_NN "
                         f"(covariance_states = {spec.covariance_states})")
    s_np, a_np, C = data.cov_states[tr], data.cov_actions[tr], data.covs[tr]
    t0 = time.perf_counter()
    with _torch_session(seed + 2):
        model = SigmaNet(n, m, spec.sigma_hidden)
        x = np.concatenate([s_np, a_np], 1)
        var = np.maximum(np.einsum("kii->ki", C).mean(0), 0.0)
        floor = max(SIGMA_VAR_FLOOR_REL * var.max(), 1e-14)
        D = np.sqrt(np.maximum(var, floor))
        with torch.no_grad():
            model.in_mean.copy_(to_tensor(x.mean(0)))
            model.in_std.copy_(to_tensor(_std(x, 1e-6)))
            model.scale.copy_(to_tensor(D))
            model.var_floor.fill_(floor)
        Sx, Ax = to_tensor(s_np), to_tensor(a_np)
        target = to_tensor(C / (D[:, None] * D[None, :]))
        gen = torch.Generator().manual_seed(seed + 2)
        # the sample covariances are noisy (k draws each): keep the epoch that does best on a
        # validation fifth of the training points (300 epochs overfit the cruise noise)
        order = torch.randperm(len(Sx), generator=gen)
        n_val = len(Sx) // 5 if len(Sx) >= 10 else 0
        val, fit = order[:n_val], order[n_val:]
        frob = lambda idx: ((model.normalised(Sx[idx], Ax[idx]) - target[idx]) ** 2).sum((-1, -2)).mean()
        with torch.no_grad():
            first = frob(fit).item()
        best = {"loss": math.inf, "epoch": 0, "state": None, "epoch_now": 0}

        def keep_best():
            best["epoch_now"] += 1
            if n_val == 0:
                return
            with torch.no_grad():
                v = frob(val).item()
            if v < best["loss"]:
                best.update(loss=v, epoch=best["epoch_now"],
                            state={k: t.clone() for k, t in model.state_dict().items()})

        batch = _batch_size(len(fit), lo=32, hi=256, per_epoch=4)
        last = _adam_loop(model.parameters(), lambda idx: frob(fit[idx]), len(fit), epochs or spec.epochs,
                          spec.learning_rate, batch, gen, f"Sigma_NN {task.id}", progress, on_epoch=keep_best)
        if best["state"] is not None:
            model.load_state_dict(best["state"])
        model.eval()
    info = {"train_seconds": time.perf_counter() - t0, "first_loss": first, "final_loss": last,
            "epochs": epochs or spec.epochs, "best_epoch": best["epoch"] if n_val else None,
            "validation_points": n_val, "validation_loss": best["loss"] if n_val else None,
            "batch": batch, "var_floor": floor,
            "loss": "mean squared Frobenius norm of (L L^T - S / (d d^T)), d_i = sqrt(mean S_ii)"}
    return model, info

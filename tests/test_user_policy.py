"""A user's policy as pi* (--policy): tau_opt is its rollout in the training model (checked
against the task file's own matrices), every method is handed it, the surrogates are keyed
by it, and a bad policy is a one-line error naming it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.adapters import Context
from mjadapt.episode import run_method
from mjadapt.methods import parse_spec
from mjadapt.policy import PolicyError, load_user_policy, user_policy_key
from mjadapt.run import execute
from mjadapt.scenarios import make_env
from mjadapt.tasks import load_task

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "mjadapt-example"
PD = "mjadapt_example.policies:linear_car_pd"


@pytest.fixture()
def example(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    from mjadapt_example import policies

    return policies


def _pd(policies, states):
    return np.clip([policies.linear_car_pd(s) for s in states], -3.0, 3.0)


def test_tau_opt_is_the_callables_rollout_in_the_training_model(example):
    task = load_task("linear-car")
    pi = load_user_policy(task, PD)
    tau, u = pi.tau_opt, pi.tau_actions
    assert tau.shape == (task.episode.steps + 1, 3) and pi.report["kind"] == "callable"
    np.testing.assert_allclose(u, _pd(example, tau[:-1]), atol=1e-12)
    np.testing.assert_allclose(pi(tau[5]), _pd(example, tau[5:6])[0], atol=1e-12)
    # the task file's matrices: tau[k+1] - A tau[k] - B u_k is the declared noise N(mean, std^2)
    tr = task.training
    A, B = np.reshape(tr.a_matrix, (3, 3)), np.asarray(tr.b_vector)

    def worst(actions):
        resid = tau[1:] - tau[:-1] @ A.T - actions.reshape(-1, 1) * B - np.asarray(tr.noise_mean)
        return float(np.abs(resid).max() / tr.noise_std)

    assert worst(u[:, 0]) < 6.0
    trained = policy_mod.load(task)     # the same check with mjadapt's pi* fails: it can
    assert worst(trained(tau[:-1])[:, 0]) > 6.0


PROBE = """
from mjadapt.adapters import Decision, Optimiser

SEEN = []


class Probe(Optimiser):
    def propose(self, step, objective):
        SEEN.append((step.state.copy(), step.policy_action.copy()))
        return Decision(step.policy_action + 0.5)
"""


def test_every_method_is_handed_the_users_policy(example, tmp_path, monkeypatch):
    (tmp_path / "probe_opt.py").write_text(PROBE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import probe_opt

    task = load_task("linear-car")
    pi = load_user_policy(task, PD)
    sur = sur_mod.load_or_train(task, "deploy", policy_mod.load(task), progress=False)   # shipped
    ctx = Context(task=task, policy=pi, surrogates=sur, seed=0)
    for spec in ("probe_opt:Probe+cmp", "none"):
        trace = run_method(ctx, parse_spec(spec), make_env(task, "deployment", "deploy", seed=0, steps=6), 6)
        if spec == "none":   # pi* unchanged applies the user's law at every state it saw
            np.testing.assert_allclose(trace.actions, _pd(example, trace.states[:-1]), atol=1e-12)
    states, actions = map(np.array, zip(*probe_opt.SEEN))
    assert len(states) == 6
    np.testing.assert_allclose(actions, _pd(example, states), atol=1e-12)


def test_torchscript_and_saved_module_give_the_same_pi_star(example, tmp_path):
    task = load_task("car")
    script, exported, pickled = tmp_path / "road.pt", tmp_path / "road.pt2", tmp_path / "road-module.pt"
    example.export(str(script))
    example.export(str(exported))
    torch.save(example.RoadFollower().double(), pickled)
    a, b, c = (load_user_policy(task, str(p)) for p in (script, pickled, exported))
    assert (a.report["kind"], b.report["kind"], c.report["kind"]) == ("torchscript", "torch-module",
                                                                      "torch-export")
    np.testing.assert_allclose(a.tau_opt, b.tau_opt, atol=1e-12)
    np.testing.assert_allclose(a.tau_opt, c.tau_opt, atol=1e-12)
    with torch.no_grad():
        direct = example.RoadFollower().double()(torch.as_tensor(a.tau_opt[:-1])).numpy()
    np.testing.assert_allclose(a.tau_actions, np.clip(direct, -0.5, 0.5), atol=1e-12)
    lateral = np.abs(2.0 * (1 - np.cos(2 * np.pi * a.tau_opt[:, 0] / 25.0)) - a.tau_opt[:, 1])
    assert lateral.max() < 0.2      # it follows the road in the training model
    assert a.key != b.key           # keyed by the file's content, not its name:
    copy = tmp_path / "renamed.pt"
    example.export(str(copy))       # (torch names the archive's top folder after the file)
    assert user_policy_key(task, policy_mod.resolve_source(str(copy))) == a.key


def test_surrogates_are_keyed_by_the_policy(example, tmp_path, monkeypatch):
    task = load_task("linear-car")
    mine = sur_mod.surrogate_key(task, "deploy", policy=load_user_policy(task, PD).key)
    assert mine != sur_mod.surrogate_key(task, "deploy")
    # another version of the user's module is another policy
    (tmp_path / "mypol.py").write_text("import numpy as np\n\ndef law(obs):\n    return np.array([0.5])\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    k1 = load_user_policy(task, "mypol:law").key
    (tmp_path / "mypol.py").write_text("import numpy as np\n\ndef law(obs):\n    return np.array([0.6])\n")
    sys.modules.pop("mypol", None)
    assert load_user_policy(task, "mypol:law").key != k1


BAD = '''
import numpy as np

def two(obs):
    return np.array([1.0, 2.0])

def raises(obs):
    return 1 / 0 if obs[0] > 0.5 else np.array([1.0])

def nan(obs):
    return np.array([np.nan])

not_callable = 3
'''


@pytest.mark.parametrize("source, says", [
    ("badpol:two", "policy badpol:two: returned 2 number(s) per observation of 3, expected 1"),
    ("badpol:raises", "policy badpol:raises: ZeroDivisionError: division by zero"),
    ("badpol:nan", "its rollout in the training model is non-finite at step 1"),
    ("badpol:not_callable", "'not_callable' is not callable"),
    ("badpol:missing", "module 'badpol' has no 'missing'"),
    ("nosuchpolicymodule:f", "does not import: ModuleNotFoundError"),
    ("STATE_DICT", "holds a OrderedDict, not a module"),
    ("GARBAGE", "neither TorchScript nor a torch.save'd module"),
    ("GARBAGE.pt2", "not a torch.export archive"),
    ("no/such/file.pt", "no such file, and not module.path:callable"),
])
def test_a_bad_policy_is_one_line_naming_it(tmp_path, monkeypatch, source, says):
    (tmp_path / "badpol.py").write_text(textwrap.dedent(BAD))
    monkeypatch.syspath_prepend(str(tmp_path))
    if source == "STATE_DICT":
        source = str(tmp_path / "weights.pt")
        torch.save(torch.nn.Linear(3, 1).state_dict(), source)
    elif source.startswith("GARBAGE"):
        source = str(tmp_path / (source.replace("GARBAGE", "garbage") + ("" if "." in source else ".pt")))
        Path(source).write_bytes(b"not a model")
    with pytest.raises(PolicyError) as err:
        load_user_policy(load_task("linear-car"), source)
    assert says in str(err.value) and "\n" not in str(err.value)


def test_run_records_which_policy_made_tau_opt(example, tmp_path):
    task = load_task("linear-car")
    _, result = execute(task, env="training", methods=["none"], steps=5, out=tmp_path / "r", record=False,
                        progress=False, policy=PD)
    assert result["policy"] == {"source": PD, "kind": "callable", "key": load_user_policy(task, PD).key}
    assert result["tau_opt_source"].startswith(f"the policy {PD} in the training model")
    _, base = execute(task, env="training", methods=["none"], steps=5, out=tmp_path / "b", record=False,
                      progress=False)
    assert base["policy"] == {"source": "mjadapt", "kind": "trained", "key": policy_mod.policy_key(task)}


def test_a_missing_policy_is_one_line_at_the_cli(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mjadapt.cli", "run", "linear-car", "--policy",
                           str(tmp_path / "nope.pt"), "--steps", "2"], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--policy" in proc.stderr and "no such file" in proc.stderr

"""+safe's fast paths must give the reference path's values bit for bit: the buffered mu_NN
rollout (tubes.centre_roller, grouped batches included) against rollout_centres, and the
filter that rolls the backup search with the proposal against the one that rolls them apart."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import pytest

from mjadapt import policy as policy_mod
from mjadapt import surrogates as sur_mod
from mjadapt.safety import tubes as tubes_mod
from mjadapt.safety.world import SafetyKit, WorldSets
from mjadapt.tasks import load_task


@pytest.fixture(scope="module", params=["car", "cruise"])
def shipped(request):
    """The shipped surrogates and tube calibration (car has the embedder; cruise has none)."""
    task = load_task(request.param)
    variant = task.variant(None)
    pol = policy_mod.load_or_train(task, progress=False)
    sur = sur_mod.load_or_train(task, variant.name, pol, progress=False)
    return task, sur, tubes_mod.load_or_calibrate(task, variant, pol, sur)


def _starts(sur, rng, count):
    states = np.asarray(sur.heldout["states"], float)
    return states[rng.integers(len(states), size=count)]


def test_buffered_rollout_equals_the_reference_bit_for_bit(shipped):
    task, sur, _ = shipped
    roll = tubes_mod.centre_roller(sur)
    low, high = np.asarray(task.episode.action_low), np.asarray(task.episode.action_high)
    rng = np.random.default_rng(0)
    for s in _starts(sur, rng, 4):
        A = rng.uniform(low, high, (25, 8, len(low)))
        S = np.broadcast_to(s, (25, len(s)))
        one = tubes_mod.rollout_centres(sur.mu, S[:1], A[:1])
        rest = tubes_mod.rollout_centres(sur.mu, S[1:], A[1:])
        assert np.array_equal(roll(S[:1], A[:1]), one)
        assert np.array_equal(roll(S[1:], A[1:]), rest)
        assert np.array_equal(roll(S, A, (1,)), np.concatenate([one, rest]))


def test_filter_rolling_the_search_with_the_proposal_decides_the_same(shipped):
    """Every step forced through both paths: speculating (search rolled with the proposal)
    and not; action, flags, kept margin and centres are identical."""
    task, sur, model = shipped
    kit = SafetyKit.of(task, model)
    low, high = task.episode.action_low, task.episode.action_high
    world = WorldSets(kit, sur, low, high, steps=50, safe=True)
    rng = np.random.default_rng(1)
    starts = list(_starts(sur, rng, 60))
    names = list(task.episode.state_names)
    if "v_rel" in names:    # cruise's held-out states are safe: also copies closing in on the lead
        i, j = names.index("d_rel"), names.index("v_rel")
        for s in starts[:60]:
            s = s.copy()
            s[i], s[j] = 0.3 * s[i], -abs(s[j]) - 6.0
            starts.append(s)
    cases = [(s, rng.uniform(low, high)) for s in starts]
    # keep the first 6 whose proposal fails, and 4 that certify
    fails = [c for c in cases if world.margins(c[0], c[1][None])[0][0] > 0]
    intervened = 0
    for s, proposal in fails[:6] + cases[:4]:
        pa = rng.uniform(low, high)
        out = []
        for speculate in (False, True):
            world._speculate = speculate
            a, info = world.filter(s, proposal, pa)
            out.append((a, info, world._checked))
        (a0, i0, c0), (a1, i1, c1) = out
        intervened += i0["intervened"]
        assert np.array_equal(a0, a1)
        assert (i0["certified"], i0["intervened"]) == (i1["certified"], i1["intervened"])
        assert c0[1] == c1[1] and np.array_equal(c0[2], c1[2])
    assert intervened > 0      # the search path itself was compared

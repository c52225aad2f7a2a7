"""The recording as an observer of the loop: records to ``Recorder.log_step`` / ``log_event``.

Only the translation lives here (pose and scalar extras from the observation, the
state set's p-confidence ellipsoid, the certificate's reach set); what a recording
holds and how it is drawn is mjadapt.recording's.
"""

from __future__ import annotations

import numpy as np

from mjadapt.episode.records import Event, Observer, StepRecord


class RecordingObserver(Observer):
    """Drives a :class:`mjadapt.recording.Recorder` (any object with its log_step/log_event)."""

    def __init__(self, recorder):
        self.recorder = recorder

    def on_step(self, r: StepRecord) -> None:
        if not r.completed:   # a diverged step has no state to show; its event marks it
            return
        obs = r.observation
        self.recorder.log_step(r.method, r.k, r.state, r.action, r.error,
                               solve_ms=None if r.decision is None else r.decision.solve_ms,
                               state_set=r.confidence,
                               reach_set=None if r.cert is None else r.cert["reach"],
                               body_pose=_pose(obs), extras=_scalars(obs), policy_action=r.policy_action,
                               world=r.world)

    def on_event(self, e: Event) -> None:
        self.recorder.log_event(e.method, e.k, e.kind, e.text)


def _pose(obs: dict):
    pose = obs.get("body_pose")
    if pose is None:
        return None
    return np.asarray(pose[:3]), np.asarray(pose[3:7])


def _scalars(obs: dict) -> dict[str, float] | None:
    out = {k: float(v) for k, v in obs.items() if k not in ("state", "body_pose") and np.ndim(v) == 0}
    return out or None

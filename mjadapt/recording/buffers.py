"""Per-method step buffers of the recorder, and the checks made on each step's sets.

:class:`StepRows` is what a scene's ``send_world`` and ``log_paths`` read (see
:mod:`mjadapt.scenarios.scene`): the rows buffered since the last block was sent, plus
the few things kept for the whole run (every state, pose and error).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SetRows:
    """Per-step optional (center, shape) pairs of one set kind of one method."""

    steps: list[int] = field(default_factory=list)
    centers: list[np.ndarray | None] = field(default_factory=list)
    shapes: list[np.ndarray | None] = field(default_factory=list)
    last_present: bool = False      # carried across flushes: was the last sent row non-empty?


#: The per-step set kinds of a method's rows (each a SetRows).
SET_KINDS = ("state_set", "reach_set", "world_set", "certified_world")


@dataclass
class StepRows:
    """One method's buffered steps; ``pose_quat`` is xyzw (Rerun's order)."""

    steps: list[int] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    action_steps: list[int] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    policy_steps: list[int] = field(default_factory=list)
    policy_actions: list[np.ndarray] = field(default_factory=list)
    solve_steps: list[int] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    state_set: SetRows = field(default_factory=SetRows)
    reach_set: SetRows = field(default_factory=SetRows)
    world_set: SetRows = field(default_factory=SetRows)          # W_1 of the applied action
    certified_world: SetRows = field(default_factory=SetRows)    # certified reach set + model error
    tube_steps: list[int] = field(default_factory=list)          # the applied plans' world tubes
    tube_centres: list[np.ndarray] = field(default_factory=list)  # (H, n) per step
    tube_radii: list[np.ndarray] = field(default_factory=list)    # (H,) per step: shape_k = r_k^2 Q_k
    pose_steps: list[int] = field(default_factory=list)
    pose_pos: list[np.ndarray] = field(default_factory=list)
    pose_quat: list[np.ndarray] = field(default_factory=list)   # xyzw
    extras: dict[str, tuple[list[int], list[float]]] = field(default_factory=dict)
    events: list[tuple[int, str, str]] = field(default_factory=list)   # (step, kind, text)
    path: list[np.ndarray] = field(default_factory=list)        # every state, kept until close
    error_at: dict[int, float] = field(default_factory=dict)   # every tracking error, kept until close
    poses: list[np.ndarray] = field(default_factory=list)       # every chassis position, kept until close
    n_steps: int = 0

    def pending(self) -> int:
        return len(self.steps)

    def next_block(self) -> StepRows:
        """Empty rows for the next block: the whole-run parts and the set-presence flags carry over."""
        nb = StepRows(path=self.path, poses=self.poses, error_at=self.error_at, n_steps=self.n_steps)
        for kind in SET_KINDS:
            getattr(nb, kind).last_present = getattr(self, kind).last_present
        return nb


def valid_set(pair: tuple[np.ndarray, np.ndarray] | None, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``(center (n,), shape (n, n))`` as float arrays; None for no set or a non-finite one."""
    if pair is None:
        return None
    c = np.asarray(pair[0], dtype=float).reshape(-1)
    S = np.asarray(pair[1], dtype=float)
    if c.shape != (n,) or S.shape != (n, n):
        raise ValueError(f"ellipsoid must be (mean ({n},), shape ({n},{n})); got {c.shape}, {S.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(S))):
        return None
    return c, S


def outside(state: np.ndarray, pair: tuple[np.ndarray, np.ndarray]) -> float | None:
    """(s − c)ᵀ S⁻¹ (s − c) if it exceeds 1 (the state is outside the set), else None."""
    c, S = pair
    d = state - c
    try:
        q = float(d @ np.linalg.solve(0.5 * (S + S.T), d))
    except np.linalg.LinAlgError:
        return None
    return q if np.isfinite(q) and q > 1.0 else None

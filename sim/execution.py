"""A planned motion as both engines return it: joints, the box and who holds it, per sample."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from sim.trajectory import JointTrajectory


@dataclass(frozen=True)
class Step:
    """A sub-goal as the motion planner sees it."""

    name: str
    speed: float
    pause_s: float
    index: int


@dataclass(frozen=True)
class Execution:
    """A planned motion: joint trajectory plus the box pose at every sample."""

    motion: str
    repetitions: int
    hold_in: str
    trajectory: JointTrajectory
    object_poses: np.ndarray
    subgoals: tuple[str, ...]
    #: Per sub-goal: hand side -> (world target pose, position tolerance in m).
    targets: tuple[dict[str, tuple[np.ndarray, float]], ...] = ()
    #: Per sub-goal: the hands gripping (or taking or leaving a grip on) the box meanwhile.
    holding: tuple[frozenset[str], ...] = ()
    #: Per sub-goal: link-name prefix pairs allowed to touch (a hand rubbing an arm).
    contacts: tuple[frozenset[tuple[str, str]], ...] = ()
    #: Per sample, where a hand takes or lets go within a sub-goal (phase-locked motions):
    #: the hands gripping or touching the box, and the hands gripping it.
    sample_holding: tuple[frozenset[str], ...] = ()
    sample_gripping: tuple[frozenset[str], ...] = ()
    #: Per sample: the hands whose grip the box moves with, and the closure each grips at.
    carried_by: tuple[Mapping[str, float], ...] = ()

    @property
    def duration_s(self) -> float:
        """Return the execution time in simulated seconds."""
        return self.trajectory.duration_s

    def sample(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Return the joint configuration and the box pose at sample i."""
        return self.trajectory.positions[i], self.object_poses[i]

    def holding_at(self, i: int) -> frozenset[str]:
        """Return the hands gripping (or taking or leaving a grip on) the box at sample i."""
        if self.sample_holding:
            return self.sample_holding[i]
        return self.holding[int(self.trajectory.subgoal_index[i])]

    def gripping_at(self, i: int) -> frozenset[str]:
        """Return the hands whose grip carries the box at sample i."""
        if self.sample_gripping:
            return self.sample_gripping[i]
        return self.holding[int(self.trajectory.subgoal_index[i])]

    def contacts_at(self, i: int) -> frozenset[tuple[str, str]]:
        """Return the link pairs allowed to touch at sample i."""
        return self.contacts[int(self.trajectory.subgoal_index[i])]

    def end_state(self) -> tuple[np.ndarray, np.ndarray, Mapping[str, float]]:
        """Return the last configuration, the box pose there and the hands carrying it."""
        last = len(self.trajectory.times) - 1
        carried = self.carried_by[last] if self.carried_by else {}
        return self.trajectory.positions[last].copy(), self.object_poses[last].copy(), carried

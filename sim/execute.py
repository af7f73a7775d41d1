"""Execute catalogue motions, hold transitions, the approach and the reset in simulation."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from planner.catalogue import Catalogue, Motion
from sim.execution import Execution, Step
from sim.kinematics import INDEX, Kinematics, arm_slice
from sim.motions import HandTarget, MotionData, ObjectTarget, StepSpec, mirror
from sim.phased import PhasedEngine
from sim.poses import HOME_CLOSURE, Canonical, Poses, frame_rotation
from sim.robot import ARMS, HEY5_CLOSED
from sim.stepped import SteppedEngine, transition_steps
from sim.trajectory import Limits, MotionPlanningError, plan_motion

#: PAL's `home` pose for both arms of a TIAGo++ (arm joints 1-7) and its torso height: the
#: last point of the `home` motion in tiago_dual_bringup's motions file. Every session on
#: the robot starts from it.
PAL_HOME_ARM = (-1.1, 1.4679, 2.714, 1.7095, -1.5708, 1.3898, 0.0)
PAL_HOME_TORSO = 0.15
#: Fastest joint speed (rad/s, m/s for the torso) of the approach and the reset: within
#: play_motion2's own non-planned approach speed (0.5), with room for its interpolation.
SAFE_SPEED = 0.4
#: The approach passes through this configuration of each arm (joints 1-7, left; the right
#: arm takes the same values, its joints being mirrored): elbows out, hands above the
#: table's edge, so the forearms swing up clear of the torso and the table.
APPROACH_VIA_ARM = (0.2, 0.3, 1.9, 1.9, -1.2, 0.6, 0.0)
#: The reset carries the box to this height (m) above its start pose before setting it down.
RESET_LIFT_M = 0.12


class Executor:
    """Plans motions on one Kinematics instance; canonical hold states are computed once."""

    def __init__(self, kin: Kinematics, data: MotionData, catalogue: Catalogue) -> None:
        self.kin, self.data, self.catalogue = kin, data, catalogue
        self.poses = Poses(kin, data)
        self.stepped = SteppedEngine(self.poses)
        self.phased = PhasedEngine(self.poses, self.base_execution)
        self._bases: dict[str, Execution] = {}

    @property
    def home(self) -> np.ndarray:
        """Return the plans' start pose: both hands at the home pose, the box on the table."""
        return self.poses.home

    @property
    def limits(self) -> Limits:
        """Return the joint limits motions are planned within."""
        return self.poses.limits

    def canonical(self, hold: str) -> Canonical:
        """Return a hold's canonical configuration, grips and box pose."""
        return self.poses.canonical(hold)

    def run_motion(self, motion: Motion | str, repetitions: int = 1,
                   hold_in: str | None = None) -> Execution:
        """Plan a catalogue motion at a repetition count from its canonical start state."""
        m = motion if isinstance(motion, Motion) else self.catalogue.motion(motion)
        if not 1 <= repetitions <= m.max_repetitions:
            raise ValueError(f"motion {m.name!r} takes 1..{m.max_repetitions} repetitions, "
                             f"got {repetitions}")
        hold = hold_in or m.hold_in[0]
        if hold not in m.hold_in:
            raise ValueError(f"motion {m.name!r} cannot start from hold {hold!r}; "
                             f"valid: {list(m.hold_in)}")
        spec = self.data.phased(m.id)
        if spec is not None:
            base_motion, base_hold = self.data.base(spec["base"])
            if (m.id, hold) != (base_motion, base_hold):
                return self.phased.run(m, hold, spec)
        steps = [step for name, _, _ in m.subgoals.expand(repetitions)
                 for step in self.data.steps(m.id, name)]
        if m.stage != "transport":
            leaves = m.leaves(hold)
            steps.append(StepSpec(f"return_to_{leaves}", returns_to=leaves))
        return self.stepped.run(m.name, steps, self.poses.canonical(hold), hold, repetitions)

    def base_execution(self, kind: str) -> Execution:
        """Return (and cache) the default motion a phase-locked variant takes its timing from."""
        if kind not in self._bases:
            motion, hold = self.data.base(kind)
            self._bases[kind] = self.run_motion(self.catalogue.motion(motion), 1, hold)
        return self._bases[kind]

    def transition_steps(self, from_hold: str, to_hold: str) -> list[StepSpec]:
        """Return the regrasp sub-goals: each hand whose site changes lets go and re-grips."""
        return transition_steps(self.poses, from_hold, to_hold)

    def run_transition(self, from_hold: str, to_hold: str) -> Execution:
        """Plan the regrasp from one held state to another."""
        t = self.catalogue.transition(from_hold, to_hold)
        return self.stepped.run(t.id, self.transition_steps(from_hold, to_hold),
                                self.poses.canonical(from_hold), from_hold, 1)

    # -- a safe start and end on the robot -------------------------------------------------

    def pal_home(self) -> np.ndarray:
        """Return PAL's home pose with the scene's head, hands open and the box on the table."""
        q = self.poses.home.copy()
        for side in ARMS:
            q[arm_slice(side)] = PAL_HOME_ARM
            q[INDEX[f"hand_{side}"]] = 0.0
        q[INDEX["torso_lift_joint"]] = PAL_HOME_TORSO
        return q

    def safe_limits(self, hands: bool = True) -> Limits:
        """Return joint limits capped at SAFE_SPEED (Hey5 actuators too, unless hands=False)."""
        lim = self.poses.limits
        vel = np.minimum(lim.velocity, SAFE_SPEED)
        slowest = SAFE_SPEED / max(HEY5_CLOSED.values())
        for side in ARMS:
            h = INDEX[f"hand_{side}"]
            vel[h] = min(lim.velocity[h], slowest) if hands else lim.velocity[h]
        return Limits(vel, lim.acceleration, lim.jerk, lower=lim.lower, upper=lim.upper)

    def approach(self) -> Execution:
        """Plan PAL's home pose → the plans' start pose, slowly and clear of the scene."""
        start = self.pal_home()
        via = self.poses.home.copy()
        for side in ARMS:
            via[arm_slice(side)] = APPROACH_VIA_ARM
        via[INDEX["torso_lift_joint"]] = PAL_HOME_TORSO
        for side in ARMS:
            via[INDEX[f"hand_{side}"]] = HOME_CLOSURE
        return self._joint_path("approach", [("approach_elbows_out", via),
                                             ("approach_start_pose", self.poses.home)], start)

    def _joint_path(self, name: str, goals: list[tuple[str, np.ndarray]],
                    start: np.ndarray) -> Execution:
        """Plan joint-space goals in turn at the safe speed, the box resting on the table."""
        box = self.poses.canonical("none").obj
        steps = [StepSpec(n) for n, _ in goals]
        subgoals = [Step(n, 1.0, 0.0, i) for i, (n, _) in enumerate(goals)]

        def ik(step: Any, q: np.ndarray) -> np.ndarray:
            return goals[step.index][1]

        def collision(q: np.ndarray, step: Any) -> str | None:
            self.kin.set_object(box)
            return self.kin.collision(q, set())

        traj = plan_motion(name, subgoals, start, ik, collision, self.safe_limits(),
                           dt=self.poses.dt, check_every=1)
        objs = np.repeat(box[None], len(traj.times), axis=0)
        return Execution(name, 1, "none", traj, objs, tuple(s.name for s in steps),
                         tuple({} for _ in steps), tuple(frozenset() for _ in steps),
                         tuple(frozenset() for _ in steps),
                         carried_by=tuple({} for _ in traj.times))

    def reset(self, after: Execution, hold: str) -> Execution:
        """Plan the box back to its start pose, the hands open and away, then the start pose.

        `after` is the motion the reset follows (it ends in `hold`); the reset starts at its
        last sample, moves at the safe speed and ends at the plans' start pose.
        """
        q, obj, carried = after.end_state()
        # A gesture on move's clock may end with its free hand beside or under the box
        # rather than gripping it: the hands that carry it put it down, the others go home.
        if not carried or not set(carried) <= set(self.data.hold_sites(hold)):
            raise MotionPlanningError(after.motion, after.subgoals[-1], f"ends with "
                                      f"{sorted(carried)} carrying the box, not hold {hold!r}")
        self.kin.set_state(q)
        grips = {side: np.linalg.inv(self.kin.hand_pose(side)) @ obj for side in carried}
        sites = {side: self._grip_site(side, grips[side]) for side in carried}
        start = Canonical(q, grips, obj, dict(carried))
        return self.stepped.run(f"reset after {after.motion}",
                                self._reset_steps(q, obj, sites), start, hold, 1,
                                self.safe_limits(hands=False))

    def _grip_site(self, side: str, grip: np.ndarray) -> str:
        """Return the grasp site nearest to where a hand grips the box (grip: hand → box)."""
        local = np.linalg.inv(grip)
        best, best_err = "middle", np.inf
        for name, spec in self.data.data["sites"].items():
            site = spec if side == "left" else mirror(spec)
            rot = frame_rotation(site["fingers"], site["palm"])
            err = (np.linalg.norm(local[:3, 3] - np.asarray(site["xyz"], float))
                   + 0.1 * Rotation.from_matrix(rot.T @ local[:3, :3]).magnitude())
            if err < best_err:
                best, best_err = name, float(err)
        return best

    def _reset_steps(self, q: np.ndarray, obj: np.ndarray,
                     sites: dict[str, str]) -> list[StepSpec]:
        """Return the reset's sub-goals from configuration q with the box held at sites."""
        steps = []
        free = frozenset(s for s in ARMS if s not in sites and np.abs(
            q[arm_slice(s)] - self.poses.home[arm_slice(s)]).max() > 1e-6)
        if free:
            # A free hand may rest against the box (supporting it from under).
            steps.append(StepSpec("free_hands_home", home=free, touch=free,
                                  closure={s: HOME_CLOSURE for s in free}, speed=1.0))
        rpy = _resting_rpy(obj[:3, :3])
        # Above the start pose first, so the box (and the forearms under it) comes down
        # onto the table vertically rather than sweeping across it.
        steps.append(StepSpec("box_above_start", speed=1.0, object=ObjectTarget(
            "initial", xyz=(0.0, 0.0, RESET_LIFT_M), rpy=rpy)))
        steps.append(StepSpec("put_box_down", speed=1.0, object=ObjectTarget("initial",
                                                                             rpy=rpy)))
        approach = self.data.data["approach"]
        steps.append(StepSpec(
            "open_hands", hands={s: HandTarget(site=site, offset=self.poses.approach_offset(
                s, site if site in approach else "middle"), slack_rad=0.4)
                for s, site in sites.items()},
            closure={s: 0.0 for s in sites}, release=frozenset(sites),
            touch=frozenset(sites), speed=1.0))
        steps.append(StepSpec("return_to_start", returns_to="none", speed=1.0))
        return steps


def _resting_rpy(rot: np.ndarray) -> tuple[float, float, float]:
    """Return the half-turn of the box (about no axis or one) nearest to its rotation.

    A box turned by half a turn about one of its axes fills the same space as before, so
    it goes back onto the table in whichever of these is closest to how it is held.
    """
    turns = [(0.0, 0.0, 0.0), (np.pi, 0.0, 0.0), (0.0, np.pi, 0.0), (0.0, 0.0, np.pi)]
    held = Rotation.from_matrix(rot)
    best = min(turns, key=lambda rpy: (Rotation.from_euler("xyz", rpy).inv() * held).magnitude())
    return (float(best[0]), float(best[1]), float(best[2]))

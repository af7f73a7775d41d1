"""Generate the highest-utility executable key-element sequence for a property."""

from __future__ import annotations

import math
from collections.abc import Sequence

from planner.catalogue import Catalogue, Motion, load_catalogue
from planner.generator import dfs, exact
from planner.generator.problem import (
    SCALE,
    Candidate,
    Problem,
    Solution,
    compile_problem,
    limit_units,
)
from planner.holds import chain, regrasp_costs
from planner.plan import (
    DEFAULT_GOAL_POSE,
    DEFAULT_INITIAL_POSE,
    TRANSITION,
    TRANSITION_MODES,
    Plan,
    PlanElement,
    Subgoal,
)
from planner.timings import Timings, load_timings
from planner.utilities import UtilityTable, load_utilities

ALGORITHMS = ("exact", "dfs")

__all__ = ["ALGORITHMS", "TRANSITION_MODES", "PlanningError", "build_problem", "plan_sequence",
           "solve"]


class PlanningError(ValueError):
    """No plan can be made for the request; the message says why."""


def _check_mode(transitions: str) -> None:
    """Raise PlanningError unless `transitions` is a known transition mode."""
    if transitions not in TRANSITION_MODES:
        raise PlanningError(f"Unknown transition mode {transitions!r}; choose one of "
                            f"{list(TRANSITION_MODES)}")


def build_problem(property: str, catalogue: Catalogue, timings: Timings,
                  utilities: UtilityTable, transitions: str = "measured") -> Problem:
    """Return the abstract problem: the property's candidates and the transitions."""
    _check_mode(transitions)
    timings.check(catalogue)
    rows = utilities.elements(property)
    candidates = []
    for m in catalogue.motions:
        if m.name not in rows:
            continue
        candidates.append(Candidate(
            name=m.name, stage=m.stage, hold_in=m.hold_in, hold_out=m.hold_out,
            durations=timings.motions[m.name], utilities=rows[m.name]))
    links = tuple((a, b, d) for (a, b), d in regrasp_costs(catalogue, timings).items())
    return Problem(tuple(candidates), links, charge_transitions=transitions == "measured")


def solve(problem: Problem, limit_s: float, algorithm: str = "exact") -> Solution | None:
    """Return the best sequence of `problem` fitting `limit_s` seconds, or None."""
    limit = limit_units(limit_s)
    if algorithm == "exact":
        return exact.solve(problem, limit)
    if algorithm == "dfs":
        return dfs.solve(compile_problem(problem), limit)
    raise PlanningError(f"Unknown algorithm {algorithm!r}; choose one of {list(ALGORITHMS)}")


def _subgoals(motion: Motion, repetitions: int) -> tuple[Subgoal, ...]:
    """Return a motion's sub-goal poses; transport poses are relative to the goal."""
    frame = "goal" if motion.stage == "transport" else "object"
    return tuple(Subgoal(name, frame, phase, rep)
                 for name, phase, rep in motion.subgoals.expand(repetitions))


def _elements(solution: Solution, catalogue: Catalogue, timings: Timings,
              utilities: UtilityTable, property: str,
              transitions: str) -> tuple[PlanElement, ...]:
    """Expand chosen key elements into plan elements, with transitions when measured."""
    steps = chain(catalogue, solution.steps, regrasp_costs(catalogue, timings),
                  regrasps=transitions == "measured")
    out: list[PlanElement] = []
    for step in steps:
        if step.transition:
            out.append(PlanElement(
                element=step.name, motion=step.motion, stage=TRANSITION, repetitions=1,
                utility=0.0, duration_s=timings.transition(step.hold_in, step.hold_out),
                hold_in=step.hold_in, hold_out=step.hold_out,
                subgoals=(Subgoal(step.motion, "object", "enter", None),)))
            continue
        m = catalogue.motion(step.name)
        out.append(PlanElement(
            element=m.name, motion=m.id, stage=m.stage, repetitions=step.repetitions,
            utility=utilities.utility(property, m.name, step.repetitions),
            duration_s=timings.duration(m.name, step.repetitions), hold_in=step.hold_in,
            hold_out=step.hold_out, subgoals=_subgoals(m, step.repetitions)))
    return tuple(out)


def plan_sequence(property: str, time_ratio: float, *, algorithm: str = "exact",
                  catalogue: Catalogue | None = None, timings: Timings | None = None,
                  utilities: UtilityTable | None = None,
                  initial_pose: Sequence[float] | None = None,
                  goal_pose: Sequence[float] | None = None,
                  transitions: str = "measured") -> Plan:
    """Return the highest-utility executable plan for `property` at `time_ratio`.

    `transitions="none"` plans as published: no regrasp is timed or listed, so the
    duration is the sum of the key elements' times.
    """
    if algorithm not in ALGORITHMS:
        raise PlanningError(f"Unknown algorithm {algorithm!r}; choose one of {list(ALGORITHMS)}")
    _check_mode(transitions)
    if not (isinstance(time_ratio, int | float) and math.isfinite(time_ratio)) or time_ratio < 1:
        raise PlanningError(f"Time ratio must be a number >= 1 (1 = the default sequence's "
                            f"duration), got {time_ratio!r}")
    catalogue = catalogue or load_catalogue()
    timings = timings or load_timings()
    utilities = utilities or load_utilities(catalogue=catalogue)
    poses = []
    for label, pose, default in (("initial_pose", initial_pose, DEFAULT_INITIAL_POSE),
                                 ("goal_pose", goal_pose, DEFAULT_GOAL_POSE)):
        values = tuple(float(v) for v in (pose if pose is not None else default))
        if len(values) != 7 or not all(math.isfinite(v) for v in values):
            raise PlanningError(f"{label} must be 7 finite numbers (x y z qx qy qz qw), "
                                f"got {list(values)}")
        poses.append(values)
    problem = build_problem(property, catalogue, timings, utilities, transitions)
    default_s = timings.default_duration(catalogue.default_sequence)
    limit_s = float(time_ratio) * default_s
    solution = solve(problem, limit_s, algorithm)
    if solution is None:
        shortest = exact.shortest(problem)
        if shortest is None:
            raise PlanningError(f"No executable sequence exists for {property!r}: check the "
                                f"catalogue's hold states and transitions")
        raise PlanningError(
            f"Nothing fits for {property!r} at ratio {time_ratio}: the limit is "
            f"{limit_s:.3f} s, the shortest executable sequence takes "
            f"{shortest / SCALE:.3f} s")
    elements = _elements(solution, catalogue, timings, utilities, property, transitions)
    return Plan(
        property=property, time_ratio=float(time_ratio), time_limit_s=limit_s,
        duration_s=math.fsum(e.duration_s for e in elements),
        utility=math.fsum(e.utility for e in elements), algorithm=algorithm,
        utilities_source=utilities.source_label, timings_status=timings.status,
        initial_pose=poses[0], goal_pose=poses[1], elements=elements,
        transitions=transitions)

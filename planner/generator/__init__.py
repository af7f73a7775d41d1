"""Generate the best executable key-element sequence for a property or a property group."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from planner.catalogue import Catalogue, CatalogueError, Motion, load_catalogue
from planner.generator import dfs, exact, recognition
from planner.generator.problem import (
    SCALE,
    Candidate,
    Problem,
    Solution,
    compile_problem,
    limit_units,
    units,
)
from planner.holds import chain, regrasp_costs
from planner.plan import (
    DEFAULT_GOAL_POSE,
    DEFAULT_INITIAL_POSE,
    OBJECTIVES,
    TRANSITION,
    TRANSITION_MODES,
    Plan,
    PlanElement,
    Subgoal,
)
from planner.recognition import RecognitionModel
from planner.timings import Timings, load_timings
from planner.utilities import UtilityTable, load_utilities

ALGORITHMS = ("exact", "dfs")

__all__ = ["ALGORITHMS", "OBJECTIVES", "TRANSITION_MODES", "PlanningError", "build_problem",
           "build_recognition_problem", "group_utilities", "plan_sequence", "predict", "solve",
           "solve_recognition"]


class PlanningError(ValueError):
    """No plan can be made for the request; the message says why."""


def _check_mode(transitions: str) -> None:
    """Raise PlanningError unless `transitions` is a known transition mode."""
    if transitions not in TRANSITION_MODES:
        raise PlanningError(f"Unknown transition mode {transitions!r}; choose one of "
                            f"{list(TRANSITION_MODES)}")


def _links(catalogue: Catalogue, timings: Timings) -> tuple[tuple[str, str, float], ...]:
    """Return the timed regrasps between hold states as (hold out, hold in, seconds)."""
    return tuple((a, b, d) for (a, b), d in regrasp_costs(catalogue, timings).items())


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
    links = _links(catalogue, timings)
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
              utility_of: Callable[[str, int], float],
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
            utility=utility_of(m.name, step.repetitions),
            duration_s=timings.duration(m.name, step.repetitions), hold_in=step.hold_in,
            hold_out=step.hold_out, subgoals=_subgoals(m, step.repetitions)))
    return tuple(out)


def _check_objective(objective: str, model: RecognitionModel | None) -> None:
    """Raise PlanningError for an unknown objective or a recognition one without a model."""
    if objective not in OBJECTIVES:
        raise PlanningError(f"Unknown objective {objective!r}; choose one of {list(OBJECTIVES)}")
    if objective == "recognition" and model is None:
        raise PlanningError("The recognition objective needs a recognition model "
                            "(--model FILE, e.g. analyze recognition-model's "
                            "recognition_model.json)")


def group_utilities(utilities: UtilityTable, members: Sequence[str],
                    ) -> dict[str, tuple[float | None, ...]]:
    """Return element -> mean utility over `members` per repetition count.

    An element a member's table does not rate at a count counts 0 there (the scale's
    neutral point, which the defaults have by definition); a count no member rates is
    left out. The mean is the expected utility when the property is any member with equal
    chance, and it stays additive, so the exact planner still proves its plan optimal.
    """
    rows = [utilities.elements(m) for m in members]
    names = list(dict.fromkeys(name for row in rows for name in row))
    out: dict[str, tuple[float | None, ...]] = {}
    for name in names:
        longest = max(len(row.get(name, ())) for row in rows)
        values: list[float | None] = []
        for k in range(longest):
            rated = [row[name][k] if name in row and k < len(row[name]) else None
                     for row in rows]
            if all(v is None for v in rated):
                values.append(None)
            else:
                values.append(math.fsum(v or 0.0 for v in rated) / len(rows))
        out[name] = tuple(values)
    return out


def _candidates(catalogue: Catalogue, timings: Timings,
                rows: Mapping[str, tuple[float | None, ...]]) -> tuple[Candidate, ...]:
    """Return the catalogue's motions that `rows` rates, in catalogue order."""
    return tuple(Candidate(name=m.name, stage=m.stage, hold_in=m.hold_in, hold_out=m.hold_out,
                           durations=timings.motions[m.name], utilities=rows[m.name])
                 for m in catalogue.motions if m.name in rows)


def build_recognition_problem(catalogue: Catalogue, timings: Timings, model: RecognitionModel,
                              transitions: str = "measured") -> Problem:
    """Return the problem whose options are the model's (element, repetitions) and defaults.

    An element the model has no evidence for has an unknown effect, so it is not offered
    (the defaults always are: every sequence needs a grasp and a transport).
    """
    _check_mode(transitions)
    timings.check(catalogue)
    defaults = set(catalogue.default_sequence)
    rows: dict[str, tuple[float | None, ...]] = {}
    for m in catalogue.motions:
        counts = range(1, min(m.max_repetitions, len(timings.motions[m.name])) + 1)
        values = tuple(0.0 if m.name in defaults or (m.name, k) in model.evidence else None
                       for k in counts)
        if any(v is not None for v in values):
            rows[m.name] = values
    links = _links(catalogue, timings)
    return Problem(_candidates(catalogue, timings, rows), links,
                   charge_transitions=transitions == "measured")


#: Integer forms of recently used models, so plan --all converts a model once.
_MODEL_CACHE: dict[tuple[int, tuple[str, ...]], tuple[RecognitionModel, Any]] = {}
_MODEL_CACHE_SIZE = 8


def clear_model_cache() -> None:
    """Forget the integer forms of models (the benchmark times cold queries with it)."""
    _MODEL_CACHE.clear()


def model_inputs(model: RecognitionModel, members: Sequence[str],
                 ) -> tuple[recognition.Evidence, tuple[int, ...], tuple[int, ...],
                            tuple[int, ...]]:
    """Return the model as integer evidence and bias, and member and rival indices."""
    props = model.properties
    for m in members:
        if m not in props:
            raise PlanningError(f"The recognition model {model.source_label} has no property "
                                f"{m!r}; it covers {list(props)}")
    key = (id(model), tuple(members))
    cached = _MODEL_CACHE.get(key)
    # The id alone could be reused by a new model once the old one is gone.
    if cached is not None and cached[0] is model:
        result: tuple[recognition.Evidence, tuple[int, ...], tuple[int, ...],
                      tuple[int, ...]] = cached[1]
        return result
    # units() inlined: a 10x model has some 10^5 numbers to convert.
    evidence = {key: tuple([round(vec[p] * SCALE) if p in vec else 0 for p in props])
                for key, vec in model.evidence.items()}
    bias = tuple(units(model.bias.get(p, 0.0)) for p in props)
    member_idx = tuple(props.index(m) for m in members)
    rival_idx = tuple(i for i, p in enumerate(props) if p not in members)
    result = (evidence, bias, member_idx, rival_idx)
    if len(_MODEL_CACHE) >= _MODEL_CACHE_SIZE:
        _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
    _MODEL_CACHE[key] = (model, result)
    return result


def predict(model: RecognitionModel, sequence: Sequence[tuple[str, int]],
            members: Sequence[str]) -> tuple[float, tuple[tuple[str, float], ...]]:
    """Return the predicted probability of choosing a member and the top two confusions."""
    probs = model.probabilities(sequence)
    hit = math.fsum(probs.get(m, 0.0) for m in members)
    others = sorted(((p, v) for p, v in probs.items() if p not in members),
                    key=lambda pv: -pv[1])
    return hit, tuple(others[:2])


def solve_recognition(problem: Problem, limit_s: float, model: RecognitionModel,
                      members: Sequence[str], algorithm: str = "exact") -> Solution | None:
    """Return the sequence fitting `limit_s` the model predicts is recognised best."""
    if algorithm not in ALGORITHMS:
        raise PlanningError(f"Unknown algorithm {algorithm!r}; choose one of {list(ALGORITHMS)}")
    evidence, bias, member_idx, rival_idx = model_inputs(model, members)
    search = recognition.solve if algorithm == "exact" else recognition.brute_force
    found = search(problem, limit_units(limit_s), evidence, bias, member_idx, rival_idx)
    if found is None:
        return None
    return Solution(found.steps, 0, found.duration)


def _check_request(algorithm: str, transitions: str, objective: str,
                   model: RecognitionModel | None, time_ratio: float) -> None:
    """Raise PlanningError naming the first unknown or out-of-range planning option."""
    if algorithm not in ALGORITHMS:
        raise PlanningError(f"Unknown algorithm {algorithm!r}; choose one of {list(ALGORITHMS)}")
    _check_mode(transitions)
    _check_objective(objective, model)
    if not (isinstance(time_ratio, int | float) and math.isfinite(time_ratio)) or time_ratio < 1:
        raise PlanningError(f"Time ratio must be a number >= 1 (1 = the default sequence's "
                            f"duration), got {time_ratio!r}")


def _target(property: str | None, category: str | None,
            catalogue: Catalogue) -> tuple[tuple[str, ...], str]:
    """Return the properties a plan is for and the name it is planned under."""
    if category is not None:
        if property is not None and property != category:
            raise PlanningError(f"Plan either property {property!r} or category "
                                f"{category!r}, not both")
        try:
            members = catalogue.group(category)
        except CatalogueError as exc:
            raise PlanningError(str(exc)) from None
        return members, category
    if property is None:
        raise PlanningError("Name a property or a category to plan for")
    return (property,), property


def _poses(initial_pose: Sequence[float] | None,
           goal_pose: Sequence[float] | None) -> list[tuple[float, ...]]:
    """Return the initial and goal poses (defaults filled in), checked as 7 finite numbers."""
    poses: list[tuple[float, ...]] = []
    for label, pose, default in (("initial_pose", initial_pose, DEFAULT_INITIAL_POSE),
                                 ("goal_pose", goal_pose, DEFAULT_GOAL_POSE)):
        values = tuple(float(v) for v in (pose if pose is not None else default))
        if len(values) != 7 or not all(math.isfinite(v) for v in values):
            raise PlanningError(f"{label} must be 7 finite numbers (x y z qx qy qz qw), "
                                f"got {list(values)}")
        poses.append(values)
    return poses


def _utility_of(rows: Mapping[str, tuple[float | None, ...]]) -> Callable[[str, int], float]:
    """Return the lookup of an element's utility at a repetition count in `rows`."""
    def utility_of(name: str, repetitions: int) -> float:
        values = rows.get(name, ())
        value = values[repetitions - 1] if repetitions <= len(values) else None
        # Under the recognition objective an element the table does not rate adds 0.
        return 0.0 if value is None else value

    return utility_of


def _nothing_fits(problem: Problem, target: str, time_ratio: float,
                  limit_s: float) -> PlanningError:
    """Return the error saying why no sequence fits: none is executable, or none is short."""
    shortest = exact.shortest(problem)
    if shortest is None:
        return PlanningError(f"No executable sequence exists for {target!r}: check the "
                             f"catalogue's hold states and transitions")
    return PlanningError(
        f"Nothing fits for {target!r} at ratio {time_ratio}: the limit is "
        f"{limit_s:.3f} s, the shortest executable sequence takes "
        f"{shortest / SCALE:.3f} s")


def plan_sequence(property: str | None, time_ratio: float, *, algorithm: str = "exact",
                  catalogue: Catalogue | None = None, timings: Timings | None = None,
                  utilities: UtilityTable | None = None,
                  initial_pose: Sequence[float] | None = None,
                  goal_pose: Sequence[float] | None = None,
                  transitions: str = "measured", objective: str = "utility",
                  model: RecognitionModel | None = None,
                  category: str | None = None) -> Plan:
    """Return the best executable plan for `property` (or a `category`) at `time_ratio`.

    `objective="utility"` maximises summed utility (published); `"recognition"` maximises
    the probability `model` predicts that the viewer chooses the target. With a model, a
    plan under either objective carries that prediction and the top two confusions.
    `transitions="none"` plans as published: no regrasp is timed or listed, so the
    duration is the sum of the key elements' times. With `category`, the plan is for a
    catalogue group: see planner.plan.CATEGORY_RULE.
    """
    _check_request(algorithm, transitions, objective, model, time_ratio)
    catalogue = catalogue or load_catalogue()
    timings = timings or load_timings()
    utilities = utilities or load_utilities(catalogue=catalogue)
    members, target = _target(property, category, catalogue)
    poses = _poses(initial_pose, goal_pose)
    rows = dict(utilities.elements(members[0])) if category is None \
        else group_utilities(utilities, members)
    default_s = timings.default_duration(catalogue.default_sequence)
    limit_s = float(time_ratio) * default_s
    if objective == "recognition":
        assert model is not None
        problem = build_recognition_problem(catalogue, timings, model, transitions)
        solution = solve_recognition(problem, limit_s, model, members, algorithm)
    else:
        if category is None:
            problem = build_problem(target, catalogue, timings, utilities, transitions)
        else:
            timings.check(catalogue)
            problem = Problem(_candidates(catalogue, timings, rows), _links(catalogue, timings),
                              charge_transitions=transitions == "measured")
        solution = solve(problem, limit_s, algorithm)
    if solution is None:
        raise _nothing_fits(problem, target, time_ratio, limit_s)

    elements = _elements(solution, catalogue, timings, _utility_of(rows), transitions)
    predicted, confusions = (None, ()) if model is None else \
        predict(model, [(e.element, e.repetitions) for e in elements
                        if e.stage != TRANSITION], members)
    return Plan(
        property=target, time_ratio=float(time_ratio), time_limit_s=limit_s,
        duration_s=math.fsum(e.duration_s for e in elements),
        utility=math.fsum(e.utility for e in elements), algorithm=algorithm,
        utilities_source=utilities.source_label, timings_status=timings.status,
        initial_pose=poses[0], goal_pose=poses[1], elements=elements,
        transitions=transitions, objective=objective, category=category,
        members=tuple(members) if category is not None else (),
        predicted_recognition=predicted, confusions=confusions,
        recognition_model=None if model is None else model.source_label)

"""The plan format: an executable key-element sequence the simulator consumes."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from planner.catalogue import SCHEMA_VERSION, STAGES, Catalogue, load_catalogue
from planner.common.files import FileFormatError, check_header, read_json, write_json
from planner.common.method import DEFAULT_RATIOS, OBJECTIVES, TRANSITION_MODES

if TYPE_CHECKING:
    from planner.recognition import RecognitionModel
    from planner.timings import Timings
    from planner.utilities import UtilityTable

KIND = "propcomm.plan"
TRANSITION = "transition"
#: What a plan made without transitions says about its durations.
NO_TRANSITIONS_NOTE = ("planned without transitions: durations exclude the regrasps sim "
                       "inserts where an element starts from another hold than the last left")
PLAN_STAGES = (*STAGES, TRANSITION)
#: How a plan for a property group scores utilities (stated in the plan JSON and the help).
CATEGORY_RULE = ("utility of a group = the mean over its members of each element's utility "
                 "(an element a member's table does not rate counts 0, the neutral point); "
                 "recognition of a group = the sum of its members' probabilities")
#: Box on the table in front of the robot and the handover spot, as x y z qx qy qz qw.
DEFAULT_INITIAL_POSE = (0.65, 0.0, 0.8, 0.0, 0.0, 0.0, 1.0)
DEFAULT_GOAL_POSE = (0.65, 0.45, 1.0, 0.0, 0.0, 0.0, 1.0)
#: Rounding slack for the sums a plan states about its elements.
_SUM_TOLERANCE = 1e-6


class PlanFormatError(ValueError):
    """A plan file or dict is malformed."""


@dataclass(frozen=True)
class Subgoal:
    """One sub-goal pose reference: a named pose relative to a frame."""

    name: str
    frame: str
    phase: str | None = None
    repetition: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form."""
        return {"name": self.name, "frame": self.frame, "phase": self.phase,
                "repetition": self.repetition}


@dataclass(frozen=True)
class PlanElement:
    """One step of a plan: a key element at a repetition count, or a transition."""

    element: str
    motion: str
    stage: str
    repetitions: int
    utility: float
    duration_s: float
    hold_in: str
    hold_out: str
    subgoals: tuple[Subgoal, ...]

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form."""
        return {"element": self.element, "motion": self.motion, "stage": self.stage,
                "repetitions": self.repetitions, "utility": self.utility,
                "duration_s": self.duration_s, "hold_in": self.hold_in,
                "hold_out": self.hold_out, "subgoals": [s.to_dict() for s in self.subgoals]}


@dataclass(frozen=True)
class Plan:
    """The highest-utility executable sequence for a property under a time limit."""

    property: str
    time_ratio: float
    time_limit_s: float
    duration_s: float
    utility: float
    algorithm: str
    utilities_source: str
    timings_status: str
    initial_pose: tuple[float, ...]
    goal_pose: tuple[float, ...]
    elements: tuple[PlanElement, ...]
    transitions: str = "measured"
    objective: str = "utility"
    #: The property group planned for (then `property` is the group's name), else None.
    category: str | None = None
    members: tuple[str, ...] = ()
    #: Probability the model predicts that the target (or any member) is chosen.
    predicted_recognition: float | None = None
    #: The two likeliest other choices and their probabilities, likeliest first.
    confusions: tuple[tuple[str, float], ...] = ()
    recognition_model: str | None = None

    def key_elements(self) -> tuple[PlanElement, ...]:
        """Return the elements that are not transitions."""
        return tuple(e for e in self.elements if e.stage != TRANSITION)

    def sequence(self) -> tuple[tuple[str, int], ...]:
        """Return the key elements and their repetitions, in order (what a viewer sees)."""
        return tuple((e.element, e.repetitions) for e in self.key_elements())

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form described in docs/formats.md."""
        out = {
            "schema_version": SCHEMA_VERSION, "kind": KIND, "property": self.property,
            "time_ratio": self.time_ratio, "time_limit_s": self.time_limit_s,
            "duration_s": self.duration_s, "utility": self.utility,
            "algorithm": self.algorithm, "utilities_source": self.utilities_source,
            "timings_status": self.timings_status, "transitions": self.transitions,
            "object": {"initial_pose": list(self.initial_pose),
                       "goal_pose": list(self.goal_pose)},
            "elements": [e.to_dict() for e in self.elements],
        }
        out.update({
            "objective": self.objective, "category": self.category,
            "predicted_recognition": self.predicted_recognition,
            "confusions": [{"property": p, "probability": v} for p, v in self.confusions],
            "recognition_model": self.recognition_model,
        })
        if self.category is not None:
            out["members"] = list(self.members)
            out["category_rule"] = CATEGORY_RULE
        if self.transitions == "none":
            out["note"] = NO_TRANSITIONS_NOTE
        return out


class _Fields:
    """Read typed fields of one JSON object, naming source and location on failure."""

    def __init__(self, source: str, where: str, obj: Any) -> None:
        self.source, self.where, self.obj = source, where, obj
        if not isinstance(obj, dict):
            self.fail(None, f"must be an object, got {type(obj).__name__}")

    def fail(self, field: str | None, message: str) -> None:
        """Raise PlanFormatError naming source, location and field."""
        at = f"{self.where}, field {field!r}" if field else self.where
        raise PlanFormatError(f"{self.source}: {at}: {message}")

    def get(self, field: str, kind: type | tuple[type, ...], optional: bool = False) -> Any:
        """Return a field after checking its JSON type."""
        if field not in self.obj or self.obj[field] is None:
            if optional:
                return None
            self.fail(field, "missing")
        value = self.obj[field]
        numeric = kind is float or (isinstance(kind, tuple) and float in kind)
        if numeric and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
            self.fail(field, f"has the wrong type: {json.dumps(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            self.fail(field, "must be finite")
        return value

    def pose(self, field: str) -> tuple[float, ...]:
        """Return a 7-number pose (x y z qx qy qz qw)."""
        value = self.get(field, list)
        if len(value) != 7 or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            self.fail(field, "must be 7 numbers: x, y, z, qx, qy, qz, qw")
        return tuple(float(v) for v in value)


def _element(source: str, index: int, raw: Any, max_repetitions: int) -> PlanElement:
    """Parse one plan element."""
    f = _Fields(source, f"elements[{index}]", raw)
    stage = f.get("stage", str)
    if stage not in PLAN_STAGES:
        f.fail("stage", f"must be one of {list(PLAN_STAGES)}, got {stage!r}")
    reps = f.get("repetitions", int)
    if not 1 <= reps <= max_repetitions:
        f.fail("repetitions", f"must be 1..{max_repetitions}, got {reps}")
    subgoals = []
    for j, s in enumerate(f.get("subgoals", list)):
        g = _Fields(source, f"elements[{index}].subgoals[{j}]", s)
        subgoals.append(Subgoal(g.get("name", str), g.get("frame", str),
                                g.get("phase", str, optional=True),
                                g.get("repetition", int, optional=True)))
    duration = f.get("duration_s", float)
    if duration < 0:
        f.fail("duration_s", f"must not be negative, got {duration}")
    return PlanElement(
        element=f.get("element", str), motion=f.get("motion", str), stage=stage,
        repetitions=reps, utility=f.get("utility", float), duration_s=duration,
        hold_in=f.get("hold_in", str), hold_out=f.get("hold_out", str),
        subgoals=tuple(subgoals),
    )


def load_plan(path_or_dict: Path | str | dict[str, Any],
              catalogue: Catalogue | None = None) -> Plan:
    """Load a plan from a JSON file or from its dict form, checking it fully."""
    source = "plan" if isinstance(path_or_dict, dict) else str(path_or_dict)
    try:
        data = path_or_dict if isinstance(path_or_dict, dict) else read_json(path_or_dict)
        check_header(data, KIND, SCHEMA_VERSION, source)
    except FileFormatError as exc:
        raise PlanFormatError(str(exc)) from None
    top = _Fields(source, "top level", data)
    mode = top.get("transitions", str, optional=True) or "measured"
    if mode not in TRANSITION_MODES:
        top.fail("transitions", f"must be one of {list(TRANSITION_MODES)}, got {mode!r}")
    objective = top.get("objective", str, optional=True) or "utility"
    if objective not in OBJECTIVES:
        top.fail("objective", f"must be one of {list(OBJECTIVES)}, got {objective!r}")
    category = top.get("category", str, optional=True)
    members = tuple(top.get("members", list, optional=True) or ())
    if not all(isinstance(m, str) for m in members):
        top.fail("members", "must be a list of property names")
    predicted = top.get("predicted_recognition", float, optional=True)
    if predicted is not None and not 0.0 <= predicted <= 1.0:
        top.fail("predicted_recognition", f"must be a probability, got {predicted}")
    confusions = []
    for j, raw in enumerate(top.get("confusions", list, optional=True) or ()):
        c = _Fields(source, f"confusions[{j}]", raw)
        confusions.append((c.get("property", str), c.get("probability", float)))
    obj = _Fields(source, "object", top.get("object", dict))
    limit = (catalogue or load_catalogue()).max_repetitions
    elements = tuple(_element(source, i, e, limit)
                     for i, e in enumerate(top.get("elements", list)))
    if mode == "none" and any(e.stage == TRANSITION for e in elements):
        top.fail("elements", "a plan made with transitions 'none' lists no transition")
    plan = Plan(
        property=top.get("property", str), time_ratio=top.get("time_ratio", float),
        time_limit_s=top.get("time_limit_s", float), duration_s=top.get("duration_s", float),
        utility=top.get("utility", float), algorithm=top.get("algorithm", str),
        utilities_source=top.get("utilities_source", str),
        timings_status=top.get("timings_status", str),
        initial_pose=obj.pose("initial_pose"), goal_pose=obj.pose("goal_pose"),
        elements=elements, transitions=mode, objective=objective, category=category,
        members=members, predicted_recognition=predicted, confusions=tuple(confusions),
        recognition_model=top.get("recognition_model", str, optional=True),
    )
    total = math.fsum(e.duration_s for e in elements)
    if abs(total - plan.duration_s) > _SUM_TOLERANCE:
        top.fail("duration_s", f"is {plan.duration_s} but the elements sum to {total}")
    utility = math.fsum(e.utility for e in elements)
    if abs(utility - plan.utility) > _SUM_TOLERANCE:
        top.fail("utility", f"is {plan.utility} but the elements sum to {utility}")
    return plan


def save_plan(plan: Plan, path: Path | str) -> Path:
    """Write `plan` as JSON atomically and return the path."""
    return write_json(path, plan.to_dict())


# --- planning many properties and ratios, and comparing utility tables ---------------------

def plan_all(properties: Sequence[str] | None = None,
             ratios: Sequence[float] = DEFAULT_RATIOS,
             utilities: UtilityTable | Path | str | None = None,
             transitions: str = "measured", algorithm: str = "exact", *,
             catalogue: Catalogue | None = None, timings: Timings | None = None,
             objective: str = "utility", model: RecognitionModel | None = None,
             category: str | None = None) -> list[Plan]:
    """Return one plan per property x ratio, property by property, ratios in the order given.

    `properties` defaults to every property of the table; `utilities` is a table, a path,
    or None for the active installed table (else Table II). With `category`, one plan per
    ratio for that property group instead (`properties` must then be None).
    """
    from planner.generator import PlanningError, plan_sequence
    from planner.timings import load_timings
    from planner.utilities import UtilityTable, load_utilities

    catalogue = catalogue or load_catalogue()
    timings = timings or load_timings()
    table = utilities if isinstance(utilities, UtilityTable) \
        else load_utilities(utilities, catalogue)
    if category is not None and properties is not None:
        raise PlanningError("Plan either properties or a category, not both")
    targets: list[str | None] = [None] if category is not None else \
        list(properties if properties is not None else table.properties)
    requests = [(p, float(r)) for p in targets for r in ratios]
    # Largest ratio first: exact then answers the smaller ones from its cached front.
    made = {q: plan_sequence(q[0], q[1], algorithm=algorithm, catalogue=catalogue,
                             timings=timings, utilities=table, transitions=transitions,
                             objective=objective, model=model, category=category)
            for q in sorted(set(requests), key=lambda q: -q[1])}
    return [made[q] for q in requests]


def shared_sequences(plans: Sequence[Plan]) -> dict[float, list[tuple[str, ...]]]:
    """Return, per time ratio, the groups of properties whose plans show one sequence."""
    groups: dict[float, dict[tuple[tuple[str, int], ...], list[str]]] = {}
    for p in plans:
        groups.setdefault(p.time_ratio, {}).setdefault(p.sequence(), []).append(p.property)
    return {ratio: [tuple(props) for props in by_seq.values() if len(props) > 1]
            for ratio, by_seq in groups.items()}


def describe_sequence(plan: Plan) -> str:
    """Return the key elements as 'a + b x2 + c'."""
    return " + ".join(f"{name} x{reps}" if reps > 1 else name for name, reps in plan.sequence())


#: Kinds of PlanChange: the sequence (elements or repetitions) changes; only the utility
#: does; nothing does (listed only on request, e.g. to show reliance on carried-over entries).
CHANGE_KINDS = ("sequence", "utility", "unchanged")


@dataclass(frozen=True)
class PlanChange:
    """How one property x ratio plans under an old and a new utility table."""

    property: str
    time_ratio: float
    kind: str
    old: Plan | None
    new: Plan | None
    #: Why there is no plan on a side (no such property in the table, nothing fits).
    old_error: str | None = None
    new_error: str | None = None
    #: Key elements (name, repetitions) of the new plan whose utility the new table
    #: carried over from its base table instead of measuring.
    carried_over: tuple[tuple[str, int], ...] = ()

    def side(self, which: str) -> str:
        """Return one side ('old' or 'new') as text: the sequence and utility, or why none."""
        plan, error = (self.old, self.old_error) if which == "old" else (self.new, self.new_error)
        if plan is None:
            return f"(no plan: {error})"
        return f"{describe_sequence(plan)} (utility {plan.utility:.2f})"


def _plan_or_error(property: str, ratio: float, table: UtilityTable, catalogue: Catalogue,
                   timings: Timings, transitions: str,
                   algorithm: str) -> tuple[Plan | None, str | None]:
    """Return (plan, None), or (None, why) when the table cannot plan this."""
    from planner.generator import PlanningError, plan_sequence

    if property not in table.properties:
        return None, "property not in table"
    try:
        return plan_sequence(property, ratio, algorithm=algorithm, catalogue=catalogue,
                             timings=timings, utilities=table, transitions=transitions), None
    except PlanningError as exc:
        return None, str(exc)


def plan_changes(old: UtilityTable, new: UtilityTable,
                 ratios: Sequence[float] = DEFAULT_RATIOS, *,
                 properties: Sequence[str] | None = None, transitions: str = "measured",
                 algorithm: str = "exact", catalogue: Catalogue | None = None,
                 timings: Timings | None = None,
                 include_unchanged: bool = False) -> list[PlanChange]:
    """Return how each property x ratio's plan changes from table `old` to table `new`.

    A plan changes ("sequence") only when its key elements or their repetitions do;
    a different total utility alone is kind "utility". Plans that stay the same are
    left out unless `include_unchanged`.
    """
    from planner.timings import load_timings

    catalogue = catalogue or load_catalogue()
    timings = timings or load_timings()
    props = list(properties) if properties is not None else \
        list(dict.fromkeys([*old.properties, *new.properties]))
    out: list[PlanChange] = []
    for prop in props:
        for ratio in ratios:
            before, why_before = _plan_or_error(prop, float(ratio), old, catalogue, timings,
                                                transitions, algorithm)
            after, why_after = _plan_or_error(prop, float(ratio), new, catalogue, timings,
                                              transitions, algorithm)
            if (before is None) != (after is None) or (
                    before is not None and after is not None
                    and before.sequence() != after.sequence()):
                kind = "sequence"
            elif before is not None and after is not None and \
                    abs(before.utility - after.utility) > _SUM_TOLERANCE:
                kind = "utility"
            else:
                kind = "unchanged"
            carried = () if after is None else tuple(
                step for step in after.sequence()
                if new.source(prop, step[0], step[1]) == "carried_over")
            if kind == "unchanged" and not include_unchanged:
                continue
            out.append(PlanChange(prop, float(ratio), kind, before, after, why_before,
                                  why_after, carried))
    return out

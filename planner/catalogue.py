"""Load the motion catalogue: key elements, hold states, sub-goals and transitions."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from planner.common.files import FileFormatError, did_you_mean
from planner.common.files import read_json as read_versioned_json
from planner.common.instance import DATA_DIR
from planner.common.method import PROPERTIES
from planner.holds import INITIAL_HOLD, SAME, leaves

CATALOGUE_PATH = DATA_DIR / "catalogue.json"
SCHEMA_VERSION = 1
KIND = "propcomm.catalogue"
STAGES = ("prepare", "grasp", "handle", "transport")
DEFAULT_SEQUENCE = ("grasp from middle", "move")


class CatalogueError(ValueError):
    """A catalogue file is malformed or a name does not resolve."""


__all__ = ["DEFAULT_SEQUENCE", "INITIAL_HOLD", "SAME", "STAGES", "Catalogue", "CatalogueError",
           "Motion", "Subgoals", "Transition", "did_you_mean", "load_catalogue", "read_json"]


@dataclass(frozen=True)
class Subgoals:
    """Names of the sub-goal poses of a motion; `cycle` runs once per repetition."""

    enter: tuple[str, ...]
    cycle: tuple[str, ...]
    exit: tuple[str, ...]

    def expand(self, repetitions: int) -> tuple[tuple[str, str, int | None], ...]:
        """Return (name, phase, repetition) for every pose, in execution order."""
        poses: list[tuple[str, str, int | None]] = [(n, "enter", None) for n in self.enter]
        for k in range(1, repetitions + 1):
            poses.extend((n, "cycle", k) for n in self.cycle)
        poses.extend((n, "exit", None) for n in self.exit)
        return tuple(poses)


@dataclass(frozen=True)
class Motion:
    """One physical key element the robot can execute."""

    id: str
    name: str
    stage: str
    repeatable: bool
    default: bool
    description: str
    hold_in: tuple[str, ...]
    hold_out: str
    subgoals: Subgoals
    #: The catalogue's limit on repetitions of a repeatable motion.
    repetition_limit: int = 4

    @property
    def max_repetitions(self) -> int:
        """Return how many repetitions the motion allows (1 for unrepeatable ones)."""
        return self.repetition_limit if self.repeatable else 1

    def leaves(self, hold: str) -> str:
        """Return the hold state the motion leaves when started from `hold`."""
        return leaves(self.hold_out, hold)


@dataclass(frozen=True)
class Transition:
    """A regrasp that changes one held state into another."""

    id: str
    from_hold: str
    to_hold: str


@dataclass(frozen=True)
class Catalogue:
    """The robot's key elements and regrasp transitions."""

    path: Path
    robot: str
    hold_states: Mapping[str, str]
    stages: tuple[str, ...]
    max_repetitions: int
    default_sequence: tuple[str, ...]
    motions: tuple[Motion, ...]
    transitions: tuple[Transition, ...]
    #: Cautionary categories: group name -> member properties (e.g. temperature: hot, cold).
    groups: Mapping[str, tuple[str, ...]] = dataclasses.field(
        default_factory=lambda: MappingProxyType({}))

    def group(self, name: str) -> tuple[str, ...]:
        """Return the member properties of a property group."""
        if name not in self.groups:
            raise CatalogueError(f"Unknown property group {name!r} in {self.path}."
                                 + (did_you_mean(name, self.groups) if self.groups
                                    else " The catalogue declares no groups."))
        return self.groups[name]

    def motion(self, name_or_id: str) -> Motion:
        """Return the motion with this Table II name or snake_case id."""
        for m in self.motions:
            if name_or_id in (m.name, m.id):
                return m
        raise CatalogueError(
            f"Unknown key element {name_or_id!r} in {self.path}."
            + did_you_mean(name_or_id, [m.name for m in self.motions])
        )

    def transition(self, from_hold: str, to_hold: str) -> Transition:
        """Return the regrasp from one hold state to another."""
        for t in self.transitions:
            if (t.from_hold, t.to_hold) == (from_hold, to_hold):
                return t
        valid = [f"{t.from_hold}->{t.to_hold}" for t in self.transitions]
        raise CatalogueError(
            f"No transition {from_hold}->{to_hold} in {self.path}."
            + did_you_mean(f"{from_hold}->{to_hold}", valid)
        )

    @property
    def names(self) -> tuple[str, ...]:
        """Return every motion's Table II name."""
        return tuple(m.name for m in self.motions)


class _Reader:
    """Check fields of a JSON object and name file, row and field on failure."""

    def __init__(self, path: Path, where: str, obj: Any) -> None:
        self.path, self.where, self.obj = path, where, obj
        if not isinstance(obj, dict):
            self.fail(None, f"must be an object, got {type(obj).__name__}")

    def fail(self, field: str | None, message: str) -> None:
        """Raise a CatalogueError naming file, row and field."""
        at = f"{self.where}, field {field!r}" if field else self.where
        raise CatalogueError(f"{self.path}: {at}: {message}")

    def get(self, field: str, kind: type | tuple[type, ...]) -> Any:
        """Return a required field, checking its JSON type."""
        if field not in self.obj:
            self.fail(field, "missing")
        value = self.obj[field]
        # bool is an int in Python, but a JSON boolean is never a valid number here.
        if not isinstance(value, kind) or (isinstance(value, bool) and kind in (int, float)):
            name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
            self.fail(field, f"must be {name}, got {json.dumps(value)}")
        return value

    def names(self, field: str, valid: Iterable[str] | None = None) -> tuple[str, ...]:
        """Return a list field of strings, each one of `valid` if given."""
        values = self.get(field, list)
        allowed = None if valid is None else set(valid)
        for v in values:
            if not isinstance(v, str):
                self.fail(field, f"entries must be strings, got {json.dumps(v)}")
            if allowed is not None and v not in allowed:
                self.fail(field, f"unknown name {v!r}." + did_you_mean(v, allowed))
        return tuple(values)


def read_json(path: Path | str, kind: str, error: type[ValueError]) -> dict[str, Any]:
    """Read a schema-versioned JSON object of the given kind, raising `error` if it is not."""
    try:
        data: dict[str, Any] = read_versioned_json(path, kind, SCHEMA_VERSION)
    except FileFormatError as exc:
        raise error(str(exc)) from None
    return data


def _motion(path: Path, index: int, raw: Any, holds: Mapping[str, str],
            stages: tuple[str, ...], max_repetitions: int) -> Motion:
    """Parse and check one motion entry."""
    r = _Reader(path, f"motions[{index}]", raw)
    name = r.get("name", str)
    r.where = f"motions[{index}] ({name})"
    stage = r.get("stage", str)
    if stage not in stages:
        r.fail("stage", f"unknown stage {stage!r}." + did_you_mean(stage, stages))
    hold_in = r.names("hold_in", holds)
    if not hold_in:
        r.fail("hold_in", "must name at least one hold state")
    hold_out = r.get("hold_out", str)
    if hold_out != SAME and hold_out not in holds:
        r.fail("hold_out", f"unknown hold state {hold_out!r}."
               + did_you_mean(hold_out, [*holds, SAME]))
    sg = _Reader(path, f"{r.where}, field 'subgoals'", r.get("subgoals", dict))
    subgoals = Subgoals(sg.names("enter"), sg.names("cycle"), sg.names("exit"))
    repeatable = r.get("repeatable", bool)
    if repeatable and not subgoals.cycle:
        r.fail("subgoals", "a repeatable motion needs a non-empty 'cycle'")
    return Motion(
        id=r.get("id", str), name=name, stage=stage, repeatable=repeatable,
        default=r.get("default", bool), description=r.get("description", str),
        hold_in=hold_in, hold_out=hold_out, subgoals=subgoals,
        repetition_limit=max_repetitions,
    )


def _groups(path: Path, raw: Any) -> dict[str, tuple[str, ...]]:
    """Parse and check the property groups: two or more of the eight, none in two groups."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise CatalogueError(f"{path}: top level, field 'groups': must be an object of "
                             f"group name -> list of properties, got {json.dumps(raw)}")
    owner: dict[str, str] = {}
    out: dict[str, tuple[str, ...]] = {}
    for name, members in raw.items():
        where = f"{path}: groups[{name!r}]"
        if not name or name in PROPERTIES:
            raise CatalogueError(f"{where}: a group needs a name that is not a property")
        if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
            raise CatalogueError(f"{where}: must be a list of property names")
        if len(set(members)) != len(members) or len(members) < 2:
            raise CatalogueError(f"{where}: needs at least two distinct properties, "
                                 f"got {members}")
        for m in members:
            if m not in PROPERTIES:
                raise CatalogueError(f"{where}: unknown property {m!r}."
                                     + did_you_mean(m, PROPERTIES))
            if m in owner:
                raise CatalogueError(f"{where}: {m!r} is already in group {owner[m]!r}; "
                                     f"a property belongs to one group at most")
            owner[m] = name
        out[name] = tuple(members)
    return out


def load_catalogue(path: Path | str | None = None) -> Catalogue:
    """Load and check the catalogue (the packaged one by default)."""
    path = Path(path) if path is not None else CATALOGUE_PATH
    data = read_json(path, KIND, CatalogueError)
    top = _Reader(path, "top level", data)
    holds = top.get("hold_states", dict)
    stages = top.names("stages")
    if stages != STAGES:
        top.fail("stages", f"must be {list(STAGES)}, got {list(stages)}")
    max_reps = top.get("max_repetitions", int)
    if max_reps < 1:
        top.fail("max_repetitions", f"must be at least 1, got {max_reps}")
    motions = tuple(_motion(path, i, m, holds, stages, max_reps)
                    for i, m in enumerate(top.get("motions", list)))
    for field in ("id", "name"):
        seen: set[str] = set()
        for i, m in enumerate(motions):
            value = getattr(m, field)
            if value in seen:
                raise CatalogueError(f"{path}: motions[{i}], field {field!r}: "
                                     f"duplicate {value!r}")
            seen.add(value)
    by_name = {m.name for m in motions}
    default_sequence = top.names("default_sequence", by_name)
    transitions = []
    for i, raw in enumerate(top.get("transitions", list)):
        r = _Reader(path, f"transitions[{i}]", raw)
        src, dst = r.get("from", str), r.get("to", str)
        for field, hold in (("from", src), ("to", dst)):
            if hold not in holds or hold == INITIAL_HOLD:
                r.fail(field, f"must be a held state, got {hold!r}."
                       + did_you_mean(hold, [h for h in holds if h != INITIAL_HOLD]))
        transitions.append(Transition(id=r.get("id", str), from_hold=src, to_hold=dst))
    groups = _groups(path, data.get("groups"))
    return Catalogue(
        path=path, robot=str(data.get("robot", "")), groups=MappingProxyType(groups),
        hold_states=MappingProxyType(dict(holds)), stages=stages, max_repetitions=max_reps,
        default_sequence=default_sequence, motions=motions, transitions=tuple(transitions),
    )

"""Load the motion data: sub-goal poses, grasp sites, hold states, home and rest poses."""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.scene import read_sim_file

MOTIONS_PATH = Path(__file__).resolve().parent / "data" / "motions.json"
MOTIONS_KIND = "propcomm.motions"
SIDE_KEYS = ("left", "right", "both")
FIELDS = {"left", "right", "both", "hands", "grip", "release", "object", "torso", "head",
          "speed", "pause_s", "sequence", "touch", "contact"}
#: Fields of a phase-locked motion: its base clock, sub-goal phases, box offset, hand keys.
PHASED_FIELDS = {"base", "phases", "object", "follow", "left", "right", "contact", "note"}


class MotionDataError(ValueError):
    """The motion data file is malformed or lacks a sub-goal."""


def mirror(spec: Any) -> Any:
    """Mirror a left-hand spec to the right hand (y → -y)."""
    if not isinstance(spec, dict):
        return spec
    out = dict(spec)
    for key in ("xyz", "fingers", "palm", "offset"):
        if key in out:
            x, y, z = out[key]
            out[key] = [x, -y, z]
    return out


Vec3 = tuple[float, float, float]


def _vec(value: Any, default: Vec3 = (0.0, 0.0, 0.0)) -> Vec3:
    """Return a 3-vector of floats (the default when the field is absent)."""
    if value is None:
        return default
    x, y, z = (float(v) for v in value)
    return (x, y, z)


@dataclass(frozen=True)
class HandTarget:
    """Where a hand goes: a grasp site on the box (plus an offset) or a pose in a frame."""

    site: str | None = None
    offset: Vec3 = (0.0, 0.0, 0.0)
    frame: str | None = None
    xyz: Vec3 = (0.0, 0.0, 0.0)
    fingers: Vec3 = (1.0, 0.0, 0.0)
    palm: Vec3 = (0.0, -1.0, 0.0)
    #: Orientation error (rad) this target tolerates; None: the executor's default.
    slack_rad: float | None = None
    #: Move there along a straight Cartesian line.
    line: bool = False

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> HandTarget:
        """Return the target a motions.json hand spec describes."""
        if "site" in spec:
            return cls(site=str(spec["site"]), offset=_vec(spec.get("offset")),
                       slack_rad=_maybe_float(spec.get("slack_rad")),
                       line=bool(spec.get("line", False)))
        return cls(frame=str(spec["frame"]), xyz=_vec(spec["xyz"]),
                   fingers=_vec(spec["fingers"]), palm=_vec(spec["palm"]),
                   slack_rad=_maybe_float(spec.get("slack_rad")),
                   line=bool(spec.get("line", False)))


@dataclass(frozen=True)
class ObjectTarget:
    """Where the held box goes: a named place or frame, an offset and a rotation."""

    frame: str
    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)
    #: How far (rad) the box may tilt from this where the wrists cannot follow.
    slack_rad: float | None = None

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> ObjectTarget:
        """Return the target a motions.json object spec describes."""
        return cls(str(spec["frame"]), _vec(spec.get("xyz")), _vec(spec.get("rpy")),
                   _maybe_float(spec.get("slack_rad")))


@dataclass(frozen=True)
class StepSpec:
    """One sub-goal step as the executor runs it, with every default already applied."""

    name: str
    #: Hands going to a target; hands listed in `home` go to the home pose instead.
    hands: Mapping[str, HandTarget] = field(default_factory=dict)
    home: frozenset[str] = frozenset()
    #: Hand closure (0 open .. 1 closed) per side at the end of the step.
    closure: Mapping[str, float] = field(default_factory=dict)
    #: Hands that take a grip on the box (side -> site) at the end, or let go at the start.
    grip: Mapping[str, str] = field(default_factory=dict)
    release: frozenset[str] = frozenset()
    object: ObjectTarget | None = None
    torso: float | None = None
    head: tuple[float, float] | None = None
    #: Share of the joint limits (0: the scene's default speed) and a pause at the end.
    speed: float = 0.0
    pause_s: float = 0.0
    #: Hands that may touch the box, and link-name prefix pairs that may touch each other.
    touch: frozenset[str] = frozenset()
    contact: frozenset[tuple[str, str]] = frozenset()
    #: Go to this hold's canonical state (ends every non-transport motion).
    returns_to: str | None = None

    @classmethod
    def from_dict(cls, step: dict[str, Any]) -> StepSpec:
        """Return the step a resolved sub-goal dict (sides expanded) describes."""
        hands = {side: HandTarget.from_dict(step[side]) for side in ("left", "right")
                 if isinstance(step.get(side), dict)}
        head = step.get("head")
        return cls(
            name=str(step["name"]), hands=hands,
            home=frozenset(side for side in ("left", "right") if step.get(side) == "home"),
            closure={k: float(v) for k, v in step.get("hands", {}).items()},
            grip={k: str(v) for k, v in step.get("grip", {}).items()},
            release=frozenset(step.get("release", [])),
            object=ObjectTarget.from_dict(step["object"]) if "object" in step else None,
            torso=_maybe_float(step.get("torso")),
            head=None if head is None else (float(head[0]), float(head[1])),
            speed=float(step.get("speed", 0.0)), pause_s=float(step.get("pause_s", 0.0)),
            touch=frozenset(step.get("touch", [])),
            contact=frozenset((str(a), str(b)) for a, b in step.get("contact", [])))


def _maybe_float(value: Any) -> float | None:
    """Return a float, or None for an absent field."""
    return None if value is None else float(value)


@dataclass(frozen=True)
class MotionData:
    """The parsed motions.json."""

    data: dict[str, Any] = field(repr=False)
    path: Path

    def subgoal(self, motion_id: str, name: str) -> list[dict[str, Any]]:
        """Return the concrete step dicts (sides resolved) for one sub-goal of a motion."""
        raw = self.data.get("overrides", {}).get(motion_id, {}).get(name)
        if raw is None:
            raw = self.data["subgoals"].get(name)
        if raw is None:
            close = difflib.get_close_matches(name, self.data["subgoals"], n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise MotionDataError(
                f"{self.path}: motion {motion_id!r} uses sub-goal {name!r}, which is not "
                f"defined{hint}"
            )
        steps = raw.get("sequence", [raw])
        return [self._resolve(motion_id, name, s) for s in steps]

    def steps(self, motion_id: str, name: str) -> list[StepSpec]:
        """Return the typed steps of one sub-goal of a motion."""
        return [StepSpec.from_dict(d) for d in self.subgoal(motion_id, name)]

    def _resolve(self, motion_id: str, name: str, step: dict[str, Any]) -> dict[str, Any]:
        """Expand `both` into mirrored left/right specs and check the fields."""
        unknown = set(step) - FIELDS
        if unknown:
            raise MotionDataError(
                f"{self.path}: sub-goal {name!r} (motion {motion_id!r}) has unknown field(s) "
                f"{sorted(unknown)}; valid: {sorted(FIELDS)}"
            )
        out = copy.deepcopy(step)
        if "both" in out:
            spec = out.pop("both")
            out["left"], out["right"] = spec, mirror(spec)
        for key in ("hands", "grip"):
            if key in out and "both" in out[key]:
                value = out[key].pop("both")
                out[key]["left"] = out[key]["right"] = value
        for key in ("grip",):
            for site in out.get(key, {}).values():
                if site not in self.data["sites"]:
                    raise MotionDataError(
                        f"{self.path}: sub-goal {name!r} grips at unknown site {site!r}; "
                        f"valid: {sorted(self.data['sites'])}"
                    )
        out.setdefault("speed", 0.0)
        out.setdefault("pause_s", 0.0)
        out["name"] = name
        return out

    def hold_sites(self, hold: str) -> dict[str, str]:
        """Return side → grasp site for a hold state."""
        spec = dict(self.data["holds"][hold])
        if "both" in spec:
            site = spec.pop("both")
            spec = {"left": site, "right": site}
        return spec

    def phased(self, motion_id: str) -> dict[str, Any] | None:
        """Return a phase-locked motion's spec (gesture on a default's clock), else None."""
        spec = self.data.get("phased", {}).get("motions", {}).get(motion_id)
        if spec is None:
            return None
        if not isinstance(spec, dict) or spec.get("base") not in self.data["phased"].get(
                "bases", {}):
            raise MotionDataError(
                f"{self.path}: phased motion {motion_id!r} must name a base, one of "
                f"{sorted(self.data['phased'].get('bases', {}))}")
        unknown = set(spec) - PHASED_FIELDS
        if unknown:
            raise MotionDataError(f"{self.path}: phased motion {motion_id!r} has unknown "
                                  f"field(s) {sorted(unknown)}; valid: {sorted(PHASED_FIELDS)}")
        return spec

    def base(self, kind: str) -> tuple[str, str]:
        """Return the default motion id and hold a kind of phase-locked motion runs on."""
        spec = self.data["phased"]["bases"][kind]
        return spec["motion"], spec["hold"]

    def digest_for(self, motion_id: str, names: list[str]) -> str:
        """Return a hash of everything the given sub-goals of a motion depend on."""
        parts = {k: self.data[k] for k in ("rest", "home", "sites", "approach", "holds")}
        spec = self.phased(motion_id)
        if spec is not None:
            # A phase-locked motion runs on its default's sub-goals, with its own keys.
            base = self.data["phased"]["bases"][spec["base"]]
            parts["phased"] = {"spec": spec, "base": base}
            motion_id, names = base["motion"], list(base["subgoals"])
        parts["subgoals"] = {n: self.subgoal(motion_id, n) for n in sorted(set(names))}
        return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()

    def digest(self) -> str:
        """Return the sha256 of the whole motion data."""
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()


def load_motion_data(path: Path | None = None) -> MotionData:
    """Load and check motions.json."""
    path = Path(path) if path else MOTIONS_PATH
    data = read_sim_file(path, MOTIONS_KIND,
                         ("rest", "home", "sites", "approach", "holds", "subgoals"),
                         "motion data", MotionDataError)
    return MotionData(data, path)

"""Load the motion data: sub-goal poses, grasp sites, hold states, home and rest poses."""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise MotionDataError(f"{path}: cannot read motion data: {exc}") from exc
    if data.get("schema_version") != 1 or data.get("kind") != MOTIONS_KIND:
        raise MotionDataError(f"{path}: expected kind {MOTIONS_KIND!r} schema_version 1")
    for key in ("rest", "home", "sites", "approach", "holds", "subgoals"):
        if key not in data:
            raise MotionDataError(f"{path}: missing {key!r}")
    return MotionData(data, path)

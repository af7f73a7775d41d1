"""Load and save execution times of key elements and regrasp transitions."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from planner.catalogue import (
    DEFAULT_SEQUENCE,
    SCHEMA_VERSION,
    Catalogue,
    did_you_mean,
    read_json,
)
from planner.common.instance import DATA_DIR

TIMINGS_PATH = DATA_DIR / "timings.json"
KIND = "propcomm.timings"
STATUSES = ("provisional", "measured")


class TimingsError(ValueError):
    """A timings file is malformed or lacks a duration that is asked for."""


@dataclass(frozen=True)
class Timings:
    """Seconds per key element (index k-1 for k repetitions) and per transition."""

    status: str
    measured_at: str | None
    model_hash: str | None
    motions: Mapping[str, tuple[float, ...]]
    transitions: Mapping[tuple[str, str], float]

    def __post_init__(self) -> None:
        # Freeze caller-supplied dicts so a Timings can be shared safely.
        object.__setattr__(self, "motions", MappingProxyType(
            {k: tuple(float(x) for x in v) for k, v in self.motions.items()}))
        object.__setattr__(self, "transitions", MappingProxyType(
            {tuple(k): float(v) for k, v in self.transitions.items()}))

    def duration(self, element: str, repetitions: int = 1) -> float:
        """Return the execution time of `element` at `repetitions` repetitions."""
        if element not in self.motions:
            raise TimingsError(f"No timing for key element {element!r}."
                               + did_you_mean(element, self.motions))
        values = self.motions[element]
        if not 1 <= repetitions <= len(values):
            raise TimingsError(f"Key element {element!r} has timings for 1..{len(values)} "
                               f"repetitions, not {repetitions}")
        return values[repetitions - 1]

    def transition(self, from_hold: str, to_hold: str) -> float:
        """Return the duration of the regrasp from one hold state to another."""
        try:
            return self.transitions[(from_hold, to_hold)]
        except KeyError:
            valid = [f"{a}->{b}" for a, b in self.transitions]
            raise TimingsError(f"No timing for transition {from_hold}->{to_hold}."
                               + did_you_mean(f"{from_hold}->{to_hold}", valid)) from None

    def default_duration(self, sequence: tuple[str, ...] = DEFAULT_SEQUENCE) -> float:
        """Return the duration of the default sequence (grasp from middle + move)."""
        return math.fsum(self.duration(name) for name in sequence)

    def check(self, catalogue: Catalogue) -> None:
        """Raise TimingsError unless timings and catalogue name the same motions and transitions."""
        for m in catalogue.motions:
            if m.name not in self.motions:
                raise TimingsError(f"Timings lack key element {m.name!r} of the catalogue")
            if len(self.motions[m.name]) != m.max_repetitions:
                raise TimingsError(f"Timings for {m.name!r} must have {m.max_repetitions} "
                                   f"value(s), got {len(self.motions[m.name])}")
        for t in catalogue.transitions:
            self.transition(t.from_hold, t.to_hold)
        # A name the catalogue lacks is a stale or mistyped entry, not one to ignore.
        for name in self.motions:
            if name not in catalogue.names:
                raise TimingsError(f"Timings name key element {name!r}, which the catalogue "
                                   f"{catalogue.path} lacks." + did_you_mean(name, catalogue.names))
        pairs = [f"{t.from_hold}->{t.to_hold}" for t in catalogue.transitions]
        for a, b in self.transitions:
            if f"{a}->{b}" not in pairs:
                raise TimingsError(f"Timings name transition {a}->{b}, which the catalogue "
                                   f"{catalogue.path} lacks." + did_you_mean(f"{a}->{b}", pairs))


def _seconds(path: Path, where: str, value: Any) -> float:
    """Return a positive finite duration or fail naming where it was."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            math.isfinite(value) and value > 0):
        raise TimingsError(f"{path}: {where}: must be a positive number of seconds, "
                           f"got {json.dumps(value)}")
    return float(value)


def load_timings(path: Path | str | None = None) -> Timings:
    """Load the timings file (the packaged one by default)."""
    path = Path(path) if path is not None else TIMINGS_PATH
    data = read_json(path, KIND, TimingsError)
    status = data.get("status")
    if status not in STATUSES:
        raise TimingsError(f"{path}: field 'status' must be one of {list(STATUSES)}, "
                           f"got {status!r}")
    for field in ("measured_at", "model_hash"):
        if data.get(field) is not None and not isinstance(data[field], str):
            raise TimingsError(f"{path}: field {field!r} must be a string or null")
    raw_motions = data.get("motions")
    raw_transitions = data.get("transitions")
    if not isinstance(raw_motions, dict) or not isinstance(raw_transitions, dict):
        raise TimingsError(f"{path}: fields 'motions' and 'transitions' must be objects")
    motions: dict[str, tuple[float, ...]] = {}
    for name, values in raw_motions.items():
        where = f"motions[{name!r}]"
        if not isinstance(values, list) or len(values) not in (1, 4):
            raise TimingsError(f"{path}: {where}: must be a list of 1 or 4 durations")
        motions[name] = tuple(_seconds(path, f"{where}[{i}]", v) for i, v in enumerate(values))
    transitions: dict[tuple[str, str], float] = {}
    for key, value in raw_transitions.items():
        src, sep, dst = key.partition("->")
        if not sep or not src or not dst:
            raise TimingsError(f"{path}: transitions[{key!r}]: key must be 'from->to'")
        transitions[(src, dst)] = _seconds(path, f"transitions[{key!r}]", value)
    return Timings(status=status, measured_at=data.get("measured_at"),
                   model_hash=data.get("model_hash"), motions=motions,
                   transitions=transitions)


def timings_to_dict(timings: Timings) -> dict[str, Any]:
    """Return the JSON form of `timings`."""
    return {
        "schema_version": SCHEMA_VERSION, "kind": KIND, "status": timings.status,
        "measured_at": timings.measured_at, "model_hash": timings.model_hash,
        "motions": {k: list(v) for k, v in timings.motions.items()},
        "transitions": {f"{a}->{b}": v for (a, b), v in timings.transitions.items()},
    }


def save_timings(timings: Timings, path: Path | str | None = None) -> Path:
    """Write `timings` (to the packaged timings file by default) and return the path."""
    if timings.status not in STATUSES:
        raise TimingsError(f"status must be one of {list(STATUSES)}, got {timings.status!r}")
    path = Path(path) if path is not None else TIMINGS_PATH
    text = json.dumps(timings_to_dict(timings), indent=2) + "\n"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    # Replace atomically so a reader never sees a half-written file.
    tmp.replace(path)
    return path

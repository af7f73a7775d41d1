"""Write and strictly read the clip manifest (docs/formats.md, "Clip manifest")."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from planner.catalogue import load_catalogue
from planner.common.files import atomic_write_text, did_you_mean, sha256_file

KIND = "propcomm.clip-manifest"
SCHEMA_VERSION = 1
CLIP_KINDS = ("rating", "recognition", "familiarisation")
#: Where a clip comes from: rendered by propcomm, or filmed of a real robot and imported.
SOURCES = ("rendered", "filmed")
SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
FIELDS = ("id", "kind", "property", "element", "repetitions", "time_ratio", "plan",
          "duration_s", "width", "height", "fps", "sha256", "path", "poster")


class ManifestError(ValueError):
    """A manifest is malformed or does not match its clip files."""


@dataclass(frozen=True)
class ClipRecord:
    """One manifest entry."""

    id: str
    kind: str
    property: str | None
    element: str | None
    repetitions: int | None
    time_ratio: float | None
    plan: dict[str, Any] | None
    duration_s: float
    width: int
    height: int
    fps: int
    sha256: str
    path: str
    poster: str | None
    #: Optional: the segment keys the clip was assembled from, in order.
    segments: tuple[str, ...] = ()
    #: Optional: the clip's frame count.
    frames: int | None = None
    #: Optional, rating clips: the frames [start, end) that show the rated key element.
    element_span: tuple[int, int] | None = None
    #: Optional: how many times faster than the robot moves the clip plays (1: real time).
    playback_speed: float = 1.0
    #: Rendered by propcomm or filmed of a real robot (`propcomm clips import`).
    source: str = "rendered"

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON form."""
        out = {f: getattr(self, f) for f in FIELDS}
        out["playback_speed"] = self.playback_speed
        out["source"] = self.source
        if self.segments:
            out["segments"] = list(self.segments)
        if self.frames is not None:
            out["frames"] = self.frames
        if self.element_span is not None:
            out["element_span"] = list(self.element_span)
        return out


@dataclass(frozen=True)
class Manifest:
    """A loaded and checked manifest."""

    path: Path
    set: str
    created: str
    clips: tuple[ClipRecord, ...] = field(default=())

    @property
    def folder(self) -> Path:
        """Return the folder clip paths are relative to."""
        return self.path.parent

    def clip(self, clip_id: str) -> ClipRecord:
        """Return a clip by id."""
        for c in self.clips:
            if c.id == clip_id:
                return c
        raise KeyError(clip_id)


def write_manifest(path: Path, set_name: str, clips: list[ClipRecord]) -> Path:
    """Write a manifest atomically after checking it against the clip files."""
    path = Path(path)
    data = {"schema_version": SCHEMA_VERSION, "kind": KIND, "set": set_name,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "clips": [c.to_dict() for c in clips]}
    # Checked before anything is written, so a bad record leaves the old manifest alone.
    _parse(path, data, path.parent)
    return atomic_write_text(path, json.dumps(data, indent=2) + "\n")


class _Clip:
    """Typed field access on one raw clip, naming the file, clip and field on failure."""

    def __init__(self, where: str, raw: dict[str, Any]) -> None:
        self.where, self.raw = where, raw

    def fail(self, name: str, message: str) -> ManifestError:
        """Return an error naming the field."""
        return ManifestError(f"{self.where}, field {name!r}: {message}")

    def get(self, name: str, kinds: tuple[type, ...], nullable: bool = False) -> Any:
        """Return a field, checking presence and JSON type."""
        if name not in self.raw:
            raise self.fail(name, "missing")
        value = self.raw[name]
        if value is None and nullable:
            return None
        if isinstance(value, bool) or not isinstance(value, kinds):
            names = "/".join(k.__name__ for k in kinds) + (" or null" if nullable else "")
            raise self.fail(name, f"must be {names}, got {json.dumps(value)[:60]}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.fail(name, "must be finite")
        return value

    def file(self, name: str, folder: Path, nullable: bool = False) -> str | None:
        """Return a relative file path that exists inside the manifest's folder."""
        value = self.get(name, (str,), nullable)
        if value is None:
            return None
        rel = Path(value)
        if not value or rel.is_absolute() or ".." in rel.parts:
            raise self.fail(name, f"must be a path relative to {folder}, got {value!r}")
        if not (folder / rel).is_file():
            raise self.fail(name, f"file {folder / rel} does not exist")
        return value


def _source(c: _Clip, raw: dict[str, Any]) -> str:
    """Check a clip's source; a manifest written before sources existed is all rendered."""
    # An optional field, so older manifests (all rendered) read unchanged.
    if "source" not in raw:
        return "rendered"
    source = c.get("source", (str,))
    if source not in SOURCES:
        raise c.fail("source", f"{source!r} is not one of {list(SOURCES)}."
                     + did_you_mean(source, SOURCES, list_valid=False))
    return str(source)


def _clip(where: str, raw: Any, folder: Path, max_repetitions: int) -> ClipRecord:
    """Check one clip entry, its file and checksum."""
    if not isinstance(raw, dict):
        raise ManifestError(f"{where}: must be an object")
    c = _Clip(where, raw)
    clip_id = c.get("id", (str,))
    if not SAFE_ID.match(clip_id):
        raise c.fail("id", f"{clip_id!r} must be letters, digits, '.', '_' or '-'")
    c.where = f"{where} ({clip_id})"
    kind = c.get("kind", (str,))
    if kind not in CLIP_KINDS:
        raise c.fail("kind", f"{kind!r} is not one of {list(CLIP_KINDS)}."
                     + did_you_mean(kind, CLIP_KINDS, list_valid=False))
    prop, element, reps, ratio, plan = _clip_content(c, kind, max_repetitions)
    duration, size, digest, path, poster = _clip_video(c, folder)
    segments, frames, span, speed = _clip_timing(c, raw, kind)
    source = _source(c, raw)
    return ClipRecord(clip_id, kind, prop, element, reps,
                      float(ratio) if ratio is not None else None, plan, duration,
                      size["width"], size["height"], size["fps"], digest, path, poster,
                      tuple(segments), frames, span,
                      float(speed), source)


def _clip_content(
    c: _Clip, kind: str, max_repetitions: int,
) -> tuple[str | None, str | None, int | None, float | None, dict[str, Any] | None]:
    """Check what a clip shows: property, and element and repetitions or ratio and plan."""
    prop = c.get("property", (str,), nullable=kind == "familiarisation")
    element = c.get("element", (str,), nullable=kind != "rating")
    reps = c.get("repetitions", (int,), nullable=kind != "rating")
    ratio = c.get("time_ratio", (int, float), nullable=kind != "recognition")
    plan = c.get("plan", (dict,), nullable=kind != "recognition")
    if kind != "rating" and (element is not None or reps is not None):
        raise c.fail("element" if element is not None else "repetitions",
                     f"must be null for a {kind} clip")
    if kind != "recognition" and (ratio is not None or plan is not None):
        raise c.fail("time_ratio" if ratio is not None else "plan",
                     f"must be null for a {kind} clip")
    if reps is not None and not 1 <= reps <= max_repetitions:
        raise c.fail("repetitions", f"must be 1..{max_repetitions}, got {reps}")
    if ratio is not None and ratio <= 0:
        raise c.fail("time_ratio", f"must be positive, got {ratio}")
    if plan is not None and (plan.get("property") != prop or plan.get("kind") != "propcomm.plan"):
        raise c.fail("plan", f"must be a propcomm.plan for property {prop!r}")
    return prop, element, reps, ratio, plan


def _clip_video(
    c: _Clip, folder: Path,
) -> tuple[float, dict[str, int], str, str, str | None]:
    """Check a clip's duration, frame size and rate, files and checksum."""
    duration = float(c.get("duration_s", (int, float)))
    if duration <= 0:
        raise c.fail("duration_s", f"must be positive, got {duration}")
    size = {}
    for name in ("width", "height", "fps"):
        size[name] = c.get(name, (int,))
        if size[name] < 1:
            raise c.fail(name, f"must be a positive integer, got {size[name]}")
    digest = c.get("sha256", (str,))
    if not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise c.fail("sha256", "must be 64 lowercase hex digits")
    path = c.file("path", folder)
    assert path is not None
    poster = c.file("poster", folder, nullable=True)
    actual = sha256_file(folder / path)
    if actual != digest:
        raise c.fail("sha256", f"{folder / path} has sha256 {actual}, the manifest says {digest}")
    return duration, size, digest, path, poster


def _clip_timing(
    c: _Clip, raw: dict[str, Any], kind: str,
) -> tuple[list[str], int | None, tuple[int, int] | None, float]:
    """Check a clip's optional segments, frame count, element span and playback speed."""
    segments = raw.get("segments", [])
    if not isinstance(segments, list) or not all(isinstance(s, str) for s in segments):
        raise c.fail("segments", "must be a list of segment keys")
    frames = raw.get("frames")
    if frames is not None and (not isinstance(frames, int) or isinstance(frames, bool)
                               or frames < 1):
        raise c.fail("frames", f"must be a positive integer, got {frames!r}")
    span = raw.get("element_span")
    if span is not None and (
            kind != "rating" or not isinstance(span, list) or len(span) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in span)
            or not 0 <= span[0] < span[1] or (frames is not None and span[1] > frames)):
        raise c.fail("element_span", f"must be [start, end) frames of a rating clip, "
                                     f"0 <= start < end <= frames, got {span!r}")
    speed = raw.get("playback_speed", 1.0)
    if isinstance(speed, bool) or not isinstance(speed, int | float) or not (
            math.isfinite(speed) and speed > 0):
        raise c.fail("playback_speed", f"must be a positive number, got {speed!r}")
    return segments, frames, (span[0], span[1]) if span is not None else None, speed


def _parse(path: Path, data: Any, folder: Path) -> Manifest:
    """Check a parsed manifest; clip files resolve against folder."""
    if not isinstance(data, dict):
        raise ManifestError(f"{path}: must hold a JSON object")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise ManifestError(f"{path}: field 'schema_version' must be {SCHEMA_VERSION}, got "
                            f"{data.get('schema_version')!r}")
    if data.get("kind") != KIND:
        raise ManifestError(f"{path}: field 'kind' must be {KIND!r}, got {data.get('kind')!r}")
    for name in ("set", "created"):
        if not isinstance(data.get(name), str) or not data[name]:
            raise ManifestError(f"{path}: field {name!r} must be a non-empty string")
    raw = data.get("clips")
    if not isinstance(raw, list) or not raw:
        raise ManifestError(f"{path}: field 'clips' must be a non-empty list")
    limit = load_catalogue().max_repetitions
    clips = tuple(_clip(f"{path}: clips[{i}]", r, folder, limit) for i, r in enumerate(raw))
    seen: set[str] = set()
    for c in clips:
        if c.id in seen:
            raise ManifestError(f"{path}: clip id {c.id!r} occurs more than once")
        seen.add(c.id)
    return Manifest(path, data["set"], data["created"], clips)


def load_manifest(path: Path | str) -> Manifest:
    """Load a manifest and check every field, file and checksum, naming what is wrong."""
    path = Path(path).resolve()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ManifestError(f"{path}: no such clip manifest") from None
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON (line {exc.lineno}): {exc.msg}") from None
    return _parse(path, data, path.parent)

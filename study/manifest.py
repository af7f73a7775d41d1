"""Strict reader of the simulator's clip manifest (docs/formats.md), for the study only."""

from __future__ import annotations

import difflib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from study.design import PROPERTIES

MANIFEST_KIND = "propcomm.clip-manifest"
SCHEMA_VERSION = 1
CLIP_KINDS = ("rating", "recognition", "familiarisation")
_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class ManifestError(ValueError):
    """A clip manifest that cannot be used, with the file and place named."""


@dataclass(frozen=True)
class Clip:
    """One clip of a manifest, with its file resolved against the manifest's folder."""

    id: str
    kind: str
    property: str | None
    element: str | None
    repetitions: int | None
    time_ratio: float | None
    duration_s: float | None
    path: str
    poster: str | None

    def as_record(self) -> dict[str, Any]:
        """Return the clip as the plain dict a study stores."""
        return {
            "id": self.id,
            "kind": self.kind,
            "property": self.property,
            "element": self.element,
            "repetitions": self.repetitions,
            "time_ratio": self.time_ratio,
            "duration_s": self.duration_s,
            "path": self.path,
            "poster": self.poster,
        }


@dataclass(frozen=True)
class Manifest:
    """A loaded clip manifest."""

    path: Path
    set: str
    clips: tuple[Clip, ...]

    @property
    def folder(self) -> Path:
        """Return the folder clip paths are relative to."""
        return self.path.parent


def _suggest(value: str, valid: tuple[str, ...] | list[str]) -> str:
    """Return a did-you-mean hint for a name that is not valid."""
    close = difflib.get_close_matches(value, list(valid), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"valid: {', '.join(valid)}{hint}"


def _relative_file(folder: Path, value: Any, where: str, field: str) -> str:
    """Check that a clip file is a relative path inside the folder and exists."""
    if not isinstance(value, str) or not value:
        raise ManifestError(f"{where}: field {field!r} must be a non-empty string")
    rel = Path(value)
    if rel.is_absolute() or ".." in rel.parts:
        raise ManifestError(f"{where}: field {field!r} must be relative to the manifest folder")
    if not (folder / rel).is_file():
        raise ManifestError(f"{where}: field {field!r}: file {folder / rel} does not exist")
    return value


def _clip(raw: Any, folder: Path, where: str) -> Clip:
    """Validate one clip record."""
    if not isinstance(raw, dict):
        raise ManifestError(f"{where}: a clip must be a JSON object")
    clip_id = raw.get("id")
    if not isinstance(clip_id, str) or not _SAFE_ID.match(clip_id):
        raise ManifestError(f"{where}: field 'id' must be letters, digits, '.', '_' or '-'")
    where = f"{where} ({clip_id})"
    kind = raw.get("kind")
    if kind not in CLIP_KINDS:
        raise ManifestError(f"{where}: field 'kind' is {kind!r}; {_suggest(str(kind), CLIP_KINDS)}")
    prop = raw.get("property")
    if kind != "familiarisation" and prop not in PROPERTIES:
        raise ManifestError(
            f"{where}: field 'property' is {prop!r}; {_suggest(str(prop), PROPERTIES)}"
        )
    element, reps, ratio = raw.get("element"), raw.get("repetitions"), raw.get("time_ratio")
    if kind == "rating":
        if not isinstance(element, str) or not element:
            raise ManifestError(f"{where}: field 'element' must name the key element")
        if not isinstance(reps, int) or isinstance(reps, bool) or not 1 <= reps <= 4:
            raise ManifestError(f"{where}: field 'repetitions' must be an integer 1..4")
    if kind == "recognition" and (
        not isinstance(ratio, int | float) or isinstance(ratio, bool) or ratio <= 0
    ):
        raise ManifestError(f"{where}: field 'time_ratio' must be a positive number")
    duration = raw.get("duration_s")
    if duration is not None and (not isinstance(duration, int | float) or duration <= 0):
        raise ManifestError(f"{where}: field 'duration_s' must be a positive number")
    poster = raw.get("poster")
    return Clip(
        id=clip_id,
        kind=kind,
        property=prop,
        element=element if kind == "rating" else None,
        repetitions=reps if kind == "rating" else None,
        time_ratio=float(ratio) if kind == "recognition" and ratio is not None else None,
        duration_s=float(duration) if duration is not None else None,
        path=_relative_file(folder, raw.get("path"), where, "path"),
        poster=_relative_file(folder, poster, where, "poster") if poster else None,
    )


def load_manifest(path: str | Path) -> Manifest:
    """Load and validate a clip manifest, naming the file and clip on any error."""
    path = Path(path).resolve()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ManifestError(f"{path}: no such clip manifest") from exc
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ManifestError(f"{path}: a clip manifest must be a JSON object")
    if data.get("kind") != MANIFEST_KIND:
        raise ManifestError(f"{path}: kind is {data.get('kind')!r}, expected {MANIFEST_KIND!r}")
    if data.get("schema_version") != SCHEMA_VERSION:
        raise ManifestError(
            f"{path}: schema_version {data.get('schema_version')!r} is not supported "
            f"(expected {SCHEMA_VERSION})"
        )
    raw_clips = data.get("clips")
    if not isinstance(raw_clips, list) or not raw_clips:
        raise ManifestError(f"{path}: field 'clips' must be a non-empty list")
    clips = tuple(_clip(raw, path.parent, f"{path}: clip {i}") for i, raw in enumerate(raw_clips))
    seen: set[str] = set()
    for clip in clips:
        if clip.id in seen:
            raise ManifestError(f"{path}: clip id {clip.id!r} occurs more than once")
        seen.add(clip.id)
    return Manifest(path=path, set=str(data.get("set", "")), clips=clips)

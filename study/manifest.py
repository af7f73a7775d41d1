"""The study's view of the simulator's clip manifest: sim's reader plus the study's checks."""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.manifest import ManifestError
from sim.manifest import load_manifest as load_clip_manifest
from study.design import PROPERTIES

__all__ = ["Clip", "Manifest", "ManifestError", "load_manifest"]


@dataclass(frozen=True)
class Clip:
    """One clip of a manifest, as a study shows and stores it."""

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


def load_manifest(path: str | Path) -> Manifest:
    """Load a clip manifest with sim's reader and check its properties are the study's."""
    # The format, files and checksums are the simulator's contract (docs/formats.md); the
    # study only adds that every property is one it can ask participants about.
    loaded = load_clip_manifest(path)
    clips = []
    for i, c in enumerate(loaded.clips):
        if c.kind != "familiarisation" and c.property not in PROPERTIES:
            close = difflib.get_close_matches(str(c.property), PROPERTIES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ManifestError(f"{loaded.path}: clips[{i}] ({c.id}): field 'property' is "
                                f"{c.property!r}; valid: {', '.join(PROPERTIES)}{hint}")
        clips.append(Clip(c.id, c.kind, c.property, c.element, c.repetitions, c.time_ratio,
                          c.duration_s, c.path, c.poster))
    return Manifest(loaded.path, loaded.set, tuple(clips))

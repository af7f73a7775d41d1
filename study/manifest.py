"""The study's view of the simulator's clip manifest: sim's reader plus the study's checks."""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

from sim.manifest import ClipRecord, Manifest, ManifestError
from sim.manifest import load_manifest as load_clip_manifest
from study.design import PROPERTIES
from study.trial_types import is_familiarisation

__all__ = ["Manifest", "ManifestError", "clip_record", "load_manifest"]

#: The fields of a clip a study stores with its design.
STORED = ("id", "kind", "property", "element", "repetitions", "time_ratio", "duration_s",
          "path", "poster", "source")


def clip_record(clip: ClipRecord) -> dict[str, Any]:
    """Return the plain dict a study stores for a clip."""
    return {name: getattr(clip, name) for name in STORED}


def load_manifest(path: str | Path) -> Manifest:
    """Load a clip manifest with sim's reader and check its properties are the study's."""
    # The format, files and checksums are the simulator's contract (docs/formats.md); the
    # study only adds that every property is one it can ask participants about.
    loaded = load_clip_manifest(path)
    for i, c in enumerate(loaded.clips):
        if not is_familiarisation(c) and c.property not in PROPERTIES:
            close = difflib.get_close_matches(str(c.property), PROPERTIES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ManifestError(f"{loaded.path}: clips[{i}] ({c.id}): field 'property' is "
                                f"{c.property!r}; valid: {', '.join(PROPERTIES)}{hint}")
    return loaded

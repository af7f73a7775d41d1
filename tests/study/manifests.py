"""Clip manifests over copies of one tiny clip, for the study tests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def entry(clip_id: str, kind: str, **fields: Any) -> dict[str, Any]:
    """Return one manifest clip record per docs/formats.md."""
    return {
        "id": clip_id,
        "kind": kind,
        "property": None,
        "element": None,
        "repetitions": None,
        "time_ratio": None,
        "plan": None,
        "duration_s": 1.0,
        "width": 64,
        "height": 36,
        "fps": 10,
        "sha256": "0" * 64,
        "path": f"{clip_id}.mp4",
        "poster": None,
        **fields,
    }


def write_manifest(folder: Path, clip_set: str, clips: list[dict[str, Any]], source: Path) -> Path:
    """Write a manifest and a copy of the source clip for every entry."""
    folder.mkdir(parents=True, exist_ok=True)
    for clip in clips:
        (folder / clip["path"]).write_bytes(source.read_bytes())
    path = folder / "manifest.json"
    path.write_text(
        json.dumps(
            {
                "schema_version": 1,
                "kind": "propcomm.clip-manifest",
                "set": clip_set,
                "created": "2026-12-13T00:00:00Z",
                "clips": clips,
            }
        )
    )
    return path

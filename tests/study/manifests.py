"""Clip manifests over copies of one tiny clip, for the study tests."""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from sim.manifest import ClipRecord
from sim.manifest import write_manifest as write_clip_manifest

#: Clip length of the test manifests: short, since the server accepts an answer only after
#: the clip (less study.participant.service.VIEWING_TOLERANCE_S) has had time to play.
CLIP_S = 0.3


def entry(clip_id: str, kind: str, **fields: Any) -> dict[str, Any]:
    """Return one manifest clip record per docs/formats.md."""
    if kind == "recognition" and "plan" not in fields:
        # The study reads only the plan's kind and property; the rest is the planner's.
        fields["plan"] = {"kind": "propcomm.plan", "property": fields.get("property")}
    return {
        "id": clip_id,
        "kind": kind,
        "property": None,
        "element": None,
        "repetitions": None,
        "time_ratio": None,
        "plan": None,
        "duration_s": CLIP_S,
        "width": 64,
        "height": 36,
        "fps": 10,
        "sha256": "0" * 64,
        "path": f"{clip_id}.mp4",
        "poster": None,
        **fields,
    }


def rating_entries(cells: Iterable[tuple[str, str, int]],
                   make: Callable[..., dict[str, Any]] = entry) -> list[dict[str, Any]]:
    """Return rating records for (property, element, repetitions) plus a familiarisation clip."""
    clips = [make(f"rating-{p}-{e.replace(' ', '_')}-r{r}", "rating", property=p, element=e,
                  repetitions=r) for p, e, r in cells]
    return [*clips, make("familiarisation-default", "familiarisation")]


def recognition_entries(ratios: Iterable[float], properties: Iterable[str],
                        make: Callable[..., dict[str, Any]] = entry) -> list[dict[str, Any]]:
    """Return recognition records for every time ratio by property, ratio-major."""
    props = list(properties)
    return [make(f"recognition-{p}-t{ratio}", "recognition", property=p, time_ratio=ratio)
            for ratio in ratios for p in props]


def write_manifest(folder: Path, clip_set: str, clips: list[dict[str, Any]], source: Path) -> Path:
    """Write a manifest and a copy of the source clip for every entry, with its checksum."""
    folder.mkdir(parents=True, exist_ok=True)
    body = source.read_bytes()
    digest = hashlib.sha256(body).hexdigest()
    for clip in clips:
        (folder / clip["path"]).write_bytes(body)
        clip["sha256"] = digest
    return write_clip_manifest(folder / "manifest.json", clip_set,
                               [ClipRecord(**clip) for clip in clips])

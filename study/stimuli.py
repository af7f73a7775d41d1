"""Opaque per-study names for clips, so nothing the participant's browser gets names a condition."""

from __future__ import annotations

import hashlib
import hmac
import shutil
import threading
from pathlib import Path, PurePosixPath
from typing import Any

from study.models import Study

#: Hex characters of the keyed hash a public name keeps (80 bits: no collisions in a study).
NAME_HEX = 20

_maps: dict[tuple[int, str], dict[str, str]] = {}
_lock = threading.Lock()
MAX_STUDIES = 64  # a worker serves a handful of studies; this only bounds a long run


def public_id(study_key: str, clip_id: str) -> str:
    """Return the opaque name a clip has in one study ("s" + 20 hex of HMAC-SHA256)."""
    digest = hmac.new(study_key.encode("utf-8"), clip_id.encode("utf-8"), hashlib.sha256)
    return "s" + digest.hexdigest()[:NAME_HEX]


def _build(study: Study) -> dict[str, str]:
    """Map every trial and familiarisation clip of a study from public name to clip id."""
    key = study.stimulus_key
    if not key:
        raise ValueError(f"study {study.slug!r} has no stimulus key; run `propcomm db upgrade`")
    ids = [c["id"] for c in [*study.familiarisation, *study.clips]]
    mapping = {public_id(key, clip_id): clip_id for clip_id in ids}
    if len(mapping) != len(set(ids)):
        # 80 bits make this practically impossible; refuse rather than serve a wrong clip.
        raise ValueError(f"study {study.slug!r}: two clips share a public name")
    return mapping


def stimulus_map(study: Study) -> dict[str, str]:
    """Return {public name: clip id} of a study (cached: a study's clips never change)."""
    cache_key = (study.id, study.stimulus_key or "")
    mapping = _maps.get(cache_key)
    if mapping is None:
        mapping = _build(study)
        with _lock:
            if len(_maps) >= MAX_STUDIES:
                _maps.clear()
            mapping = _maps.setdefault(cache_key, mapping)
    return mapping


def clip_for(study: Study, name: str) -> str | None:
    """Return the clip id behind a public name of this study, or None."""
    return stimulus_map(study).get(name)


def public_name(study: Study, clip_id: str) -> str:
    """Return the public name of one of a study's clips."""
    return public_id(study.stimulus_key, clip_id)


def public_file(name: str, clip: dict[str, Any], poster: bool = False) -> str:
    """Return the file name a clip (or its poster) has under its public name."""
    source = clip["poster"] if poster else clip["path"]
    suffix = PurePosixPath(str(source)).suffix
    return f"{name}.poster{suffix}" if poster else f"{name}{suffix}"


def study_stimulus_map(database_url: str, slug: str) -> dict[str, str]:
    """Return {public name: clip id} of a study, for callers outside a session (bots, loop)."""
    from study.db import session_factory
    from study.studies import find_study

    with session_factory(database_url, write=False)() as session:
        return dict(stimulus_map(find_study(session, slug)))



def copy_public_files(database_url: str, slug: str, out: str | Path) -> list[Path]:
    """Copy a study's clips and posters into a folder under their public names."""
    from study.db import session_factory
    from study.studies import find_study

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with session_factory(database_url, write=False)() as session:
        study = find_study(session, slug)
        source = Path(study.manifest_path).parent
        for name, clip_id in stimulus_map(study).items():
            clip = next(c for c in [*study.clips, *study.familiarisation] if c["id"] == clip_id)
            for poster in (False, True):
                if poster and not clip.get("poster"):
                    continue
                target = folder / public_file(name, clip, poster)
                shutil.copyfile(source / (clip["poster"] if poster else clip["path"]), target)
                written.append(target)
    return written

"""Opaque per-study names for clips, so nothing the participant's browser gets names a condition."""

from __future__ import annotations

import hashlib
import hmac
import os
import shutil
import threading
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

from study.models import Study

#: Hex characters of the keyed hash a public name keeps (80 bits: no collisions in a study).
NAME_HEX = 20

_maps: dict[tuple[int, str], dict[str, str]] = {}
#: Content tags by (key, file, mtime, size): a clip file is hashed once per process.
_tags: dict[tuple[str, str, int, int], str] = {}
MAX_TAGS = 50_000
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


def content_tag(study_key: str, path: Path) -> str:
    """Return a clip file's validator: a keyed hash of its content (20 hex of HMAC-SHA256).

    Keyed, so equal files in two studies get unrelated tags; from the content, never the
    file's time or place, so the tags carry nothing of the order the clips were made in.
    """
    stat = path.stat()
    cache_key = (study_key, str(path), stat.st_mtime_ns, stat.st_size)
    tag = _tags.get(cache_key)
    if tag is None:
        digest = hmac.new(study_key.encode("utf-8"), digestmod=hashlib.sha256)
        with path.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
        tag = digest.hexdigest()[:NAME_HEX]
        with _lock:
            if len(_tags) >= MAX_TAGS:
                _tags.clear()
            _tags[cache_key] = tag
    return tag


def clips_modified(study: Study) -> datetime:
    """Return the one modification time every clip of a study is served and copied with."""
    # The study's creation, when its clip set was fixed: one time for all clips, so no
    # clip's time tells in what order the clips were rendered.
    return study.created_at


def study_stimulus_map(database_url: str, slug: str) -> dict[str, str]:
    """Return {public name: clip id} of a study, for callers outside a session (bots, loop)."""
    from study.db import session_factory
    from study.studies import find_study

    with session_factory(database_url, write=False)() as session:
        return dict(stimulus_map(find_study(session, slug)))



def copy_public_files(database_url: str, slug: str, out: str | Path) -> list[Path]:
    """Copy a study's clips and posters into a folder under their public names.

    The files are written in the order of their public names (a keyed hash, so a shuffle
    only the study's key explains) and all get the study's one modification time, so a
    web server or CDN serving the folder leaks no order either.
    """
    from study.db import session_factory
    from study.studies import find_study

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with session_factory(database_url, write=False)() as session:
        study = find_study(session, slug)
        source = Path(study.manifest_path).parent
        by_id = {c["id"]: c for c in [*study.familiarisation, *study.clips]}
        stamp = clips_modified(study).timestamp()
        for name, clip_id in sorted(stimulus_map(study).items()):
            clip = by_id[clip_id]
            for poster in (False, True):
                if poster and not clip.get("poster"):
                    continue
                target = folder / public_file(name, clip, poster)
                shutil.copyfile(source / (clip["poster"] if poster else clip["path"]), target)
                written.append(target)
        for target in written:
            os.utime(target, (stamp, stamp))
    return written

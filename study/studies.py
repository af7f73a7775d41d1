"""Creating, listing, opening and closing studies (shared by the CLI and the dashboard)."""

from __future__ import annotations

import difflib
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from sqlalchemy import select
from sqlalchemy.orm import Session

from study.design import KINDS, PROPERTIES, design_rows, trial_list
from study.manifest import clip_record, load_manifest
from study.models import Study

SLUG = re.compile(r"^[a-z0-9][a-z0-9-]{1,63}$")
DEFAULT_CONSENT = (
    "You will watch short videos of a robot handing over a box and answer a question about "
    "each. Taking part is voluntary; you may stop at any time without giving a reason. We "
    "record your answers, response times, age and gender, stored without your name."
)
DEFAULT_PROMPTS = (
    "Which of the robot's behaviours helped you most, and why?",
    "Were any behaviours confusing or misleading?",
)


MAX_PROMPTS = 10  # the post-study schema accepts at most ten answers
MAX_PROMPT_CHARS = 500


class StudyError(ValueError):
    """Study settings that cannot be used, with the setting named."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class StudySettings:
    """What an experimenter chooses when creating a study."""

    kind: str
    slug: str
    manifest: str
    title: str | None = None
    planned_n: int | None = None
    lease_minutes: int = 60
    plausible: bool = False
    completion_url: str | None = None
    consent_text: str | None = None
    properties: tuple[str, ...] = ()
    post_prompts: tuple[str, ...] = ()


def _check_grid(clips: list[dict[str, Any]], manifest: str) -> None:
    """Require exactly one recognition clip per (time ratio, property) cell."""
    cells = Counter((c["time_ratio"], c["property"]) for c in clips)
    doubled = [cell for cell, n in cells.items() if n > 1]
    if doubled:
        raise StudyError("clips", f"{manifest}: more than one clip for {doubled[0]}")
    ratios = sorted({c["time_ratio"] for c in clips})
    props = [p for p in PROPERTIES if any(c["property"] == p for c in clips)]
    missing = [(r, p) for r in ratios for p in props if (r, p) not in cells]
    if missing:
        raise StudyError(
            "clips", f"{manifest}: no recognition clip for time ratio {missing[0][0]} "
            f"and property {missing[0][1]!r} ({len(missing)} cells missing)"
        )


def validate_settings(session: Session, s: StudySettings) -> dict[str, Any]:
    """Check the settings and the manifest; return the column values of the new study."""
    if s.kind not in KINDS:
        close = difflib.get_close_matches(s.kind, KINDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise StudyError("kind", f"{s.kind!r} is not a study kind ({', '.join(KINDS)}){hint}")
    if not SLUG.match(s.slug):
        raise StudyError("slug", f"{s.slug!r} must be 2-64 of a-z, 0-9 and '-'")
    if session.scalars(select(Study).where(Study.slug == s.slug)).first() is not None:
        raise StudyError("slug", f"a study {s.slug!r} already exists")
    if s.planned_n is not None and s.planned_n < 1:
        raise StudyError("planned_n", "must be a positive number of participants")
    if not 1 <= s.lease_minutes <= 24 * 60:
        raise StudyError("lease_minutes", "must be between 1 and 1440 minutes")
    if s.completion_url and urlsplit(s.completion_url).scheme not in ("http", "https"):
        raise StudyError("completion_url", "must be an http(s) URL")
    for prop in s.properties:
        if prop not in PROPERTIES:
            close = difflib.get_close_matches(prop, PROPERTIES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise StudyError("properties", f"{prop!r} is not a property{hint}")
    prompts = [p.strip() for p in s.post_prompts if p.strip()] or list(DEFAULT_PROMPTS)
    if len(prompts) > MAX_PROMPTS:
        raise StudyError(
            "post_prompts", f"at most {MAX_PROMPTS} post-study prompts, not {len(prompts)}"
        )
    if any(len(p) > MAX_PROMPT_CHARS for p in prompts):
        raise StudyError("post_prompts", f"a prompt may have at most {MAX_PROMPT_CHARS} characters")
    try:
        manifest = load_manifest(s.manifest)
    except ValueError as exc:
        raise StudyError("clips", str(exc)) from exc
    clips = [
        clip_record(c) for c in manifest.clips
        if c.kind == s.kind and (not s.properties or c.property in s.properties)
    ]
    if not clips:
        raise StudyError("clips", f"{manifest.path}: no {s.kind} clips to show")
    if s.kind == "recognition":
        _check_grid(clips, str(manifest.path))
    rows = design_rows(s.kind, clips)
    return {
        "slug": s.slug,
        "kind": s.kind,
        "title": s.title or f"{s.kind.capitalize()} study {s.slug}",
        "state": "open",
        "manifest_path": str(manifest.path),
        "clips": clips,
        "familiarisation": [clip_record(c) for c in manifest.clips
                            if c.kind == "familiarisation"],
        "rows": rows,
        "trial_count": len(trial_list(s.kind, clips, 0)),
        "planned_n": s.planned_n,
        "lease_minutes": s.lease_minutes,
        "plausible": s.plausible and s.kind == "recognition",
        "completion_url": s.completion_url or None,
        "consent_text": (s.consent_text or DEFAULT_CONSENT).strip(),
        "post_prompts": prompts,
    }


def create_study(session: Session, settings: StudySettings) -> Study:
    """Create a study; nothing is stored when a setting is invalid."""
    study = Study(**validate_settings(session, settings))
    session.add(study)
    session.flush()
    return study


def find_study(session: Session, slug: str) -> Study:
    """Return a study by slug, with a did-you-mean on a miss."""
    study = session.scalars(select(Study).where(Study.slug == slug)).first()
    if study is None:
        slugs = list(session.scalars(select(Study.slug)))
        close = difflib.get_close_matches(slug, slugs, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise StudyError("slug", f"no study {slug!r}{hint}")
    return study


def set_state(session: Session, slug: str, state: str) -> Study:
    """Open or close a study."""
    study = find_study(session, slug)
    study.state = state
    return study


def planned_n_warning(study: Study) -> str | None:
    """Warn when the planned N does not fill every design row equally."""
    if study.planned_n and study.planned_n % study.rows:
        return (
            f"The planned N ({study.planned_n}) is not a multiple of the design's "
            f"{study.rows} rows, so the order design will not be fully balanced."
        )
    return None


def consent_from_file(path: str | None) -> str | None:
    """Read consent text from a file, if one is given."""
    return Path(path).read_text(encoding="utf-8") if path else None

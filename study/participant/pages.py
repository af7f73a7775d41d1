"""Participant pages: join link, the session page the trial script drives, and clips."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from flask import Blueprint, abort, current_app, render_template, send_file
from flask.typing import ResponseReturnValue
from flask_babel import gettext, ngettext
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from study import i18n, stimuli
from study.db import transaction
from study.models import Participant, Study
from study.participant.api import clip_url
from study.participant.service import study_clip
from study.schemas import MAX_TEXT
from study.snapshot import snapshot_of
from study.trial_types import trial_type

bp = Blueprint("participant", __name__)

#: Time the join page allows for answering each trial once its clip has ended (seconds).
ANSWER_ALLOWANCE_S = 15
#: Time it allows for the steps around the trials: consent, two questions about the
#: participant, the instructions and the closing questions (seconds).
FIXED_STEPS_S = 180


@dataclass(frozen=True)
class StudyDuration:
    """What the join page promises: whole minutes, and what they are made of."""

    minutes: int
    video_s: float
    trials: int

    @property
    def minutes_text(self) -> str:
        """Return the promise in words, e.g. "7 minutes" or "1 minute"."""
        return minutes_text(self.minutes)

    @property
    def video_text(self) -> str:
        """Return the length of all the videos in words, rounded up to whole seconds."""
        seconds = math.ceil(self.video_s)
        if seconds < 60:
            return seconds_text(seconds)
        minutes, rest = divmod(seconds, 60)
        if not rest:
            return minutes_text(minutes)
        return gettext("%(minutes)s %(seconds)s", minutes=minutes_text(minutes),
                       seconds=seconds_text(rest))

    @property
    def answer_text(self) -> str:
        """Return the time allowed for answering each video in words."""
        return seconds_text(ANSWER_ALLOWANCE_S)

    @property
    def fixed_steps_text(self) -> str:
        """Return the time of the steps around the trials in words, in whole minutes."""
        return minutes_text(math.ceil(FIXED_STEPS_S / 60))


def minutes_text(count: int) -> str:
    """Return a number of minutes in words, in the page's language."""
    return str(ngettext("%(num)s minute", "%(num)s minutes", count))


def seconds_text(count: int) -> str:
    """Return a number of seconds in words, in the page's language."""
    return str(ngettext("%(num)s second", "%(num)s seconds", count))


def plural(count: int, unit: str) -> str:
    """Return a count with an English unit in the singular or the plural (no catalogue)."""
    return f"{count} {unit}" if count == 1 else f"{count} {unit}s"


def expected_duration(study: Study) -> StudyDuration:
    """Return how long a participant needs, from the clips, the allowance and fixed steps."""
    # The longest design row's clips played once, the familiarisation clips, an answer
    # allowance per trial and the steps around the trials.
    design = snapshot_of(study)

    def seconds(clip_id: str) -> float:
        """Return a clip's length in seconds (0 when the manifest does not say)."""
        clip = design.clip(clip_id)
        return float(clip.get("duration_s") or 0.0) if clip else 0.0

    # Rows may show different clips (recognition squares): promise the longest one.
    rows = [design.trials(row) for row in range(max(1, study.rows))]
    trial_s = max(sum(seconds(t.clip_id) for t in trials) for trials in rows)
    familiar_s = sum(float(c.get("duration_s") or 0.0) for c in study.familiarisation)
    trials = max(len(t) for t in rows)
    total = trial_s + familiar_s + trials * ANSWER_ALLOWANCE_S + FIXED_STEPS_S
    # Rounded up: recruiters pay by the promised time, so it must not run over.
    return StudyDuration(minutes=math.ceil(total / 60), video_s=trial_s + familiar_s,
                         trials=trials)


def clip_aspect(study: Study) -> str:
    """Return the clips' width / height for the player's box (16 / 9 if not recorded)."""
    for clip in study.clips:
        if clip.get("width") and clip.get("height"):
            return f"{int(clip['width'])} / {int(clip['height'])}"
    return "16 / 9"


def _study_named(session: Session, slug: str) -> Study:
    """Return the study named by the URL, or answer 404."""
    study = session.scalars(select(Study).where(Study.slug == slug)).first()
    if study is None:
        abort(404)
    return study


def _study(slug: str) -> Study:
    """Return the study named by the URL in a transaction of its own, or answer 404."""
    with transaction(write=False) as session:
        return _study_named(session, slug)


@bp.get("/s/<slug>")
def join_page(slug: str) -> ResponseReturnValue:
    """Show the study's landing page; the script joins and moves on to the session."""
    with transaction(write=False) as session:
        study = _study_named(session, slug)
        duration = expected_duration(study) if study.state == "open" else None
    i18n.use_language(study=study.language)
    return render_template("participant/join.html", study=study, duration=duration,
                           page_text=i18n.page_text())


def record_language(participant_id: int, language: str) -> None:
    """Store the language a participant's page is shown in (one UPDATE)."""
    with transaction() as session:
        session.execute(
            update(Participant).where(Participant.id == participant_id).values(language=language)
        )


@bp.get("/p/<token>")
def session_page(token: str) -> ResponseReturnValue:
    """Show the single page that walks a participant through every step."""
    with transaction(write=False) as session:
        participant = session.scalars(select(Participant).where(Participant.token == token)).first()
        if participant is None:
            abort(404)
        study = participant.study
        familiarisation = [
            {"id": stimuli.public_name(study, c["id"]), "url": clip_url(study, c["id"])}
            for c in study.familiarisation
        ]
        aspect = clip_aspect(study)
        i18n.use_language(participant.language, study.language)
    shown = i18n.page_language()
    if participant.language != shown:
        # ?lang= changed the language (or it predates migration 0006): the export must say
        # what the participant saw, so the page's language is recorded; unchanged, no write.
        record_language(participant.id, shown)
    return render_template(
        "participant/session.html",
        study=study,
        token=token,
        familiarisation=familiarisation,
        trial_type=trial_type(study.kind),
        max_text=MAX_TEXT,
        post_max_bytes=current_app.config.get("POST_MAX_CONTENT_LENGTH")
        or current_app.config["MAX_CONTENT_LENGTH"],
        clip_aspect=aspect,
        page_text=i18n.page_text(study.offer_groups),
    )


def _send_clip(slug: str, public: str, poster: bool) -> ResponseReturnValue:
    """Send a clip file by its public name from the study's manifest folder."""
    study = _study(slug)
    # Only public names resolve: a readable clip id in the address is a 404, so a browser
    # can neither see nor probe the condition a clip shows.
    clip_id = stimuli.clip_for(study, public)
    clip = study_clip(study, clip_id) if clip_id else None
    name = clip and (clip.get("poster") if poster else clip.get("path"))
    if not clip or not name:
        abort(404)
    path = Path(study.manifest_path).parent / name
    if not path.is_file():
        abort(404)
    response = send_file(
        path, conditional=True, max_age=current_app.config["CLIP_MAX_AGE"],
        # Werkzeug's own validators come from the file's path (which holds the readable
        # name) and its times (the render order, which is the property order): the ETag
        # is a keyed hash of the content instead, and every clip of a study has one time.
        etag=stimuli.content_tag(study.stimulus_key, path),
        last_modified=stimuli.clips_modified(study),
        # Werkzeug names the file in Content-Disposition; name it by the public name too.
        download_name=stimuli.public_file(public, clip, poster),
    )
    response.headers["Cache-Control"] = f"public, max-age={current_app.config['CLIP_MAX_AGE']}"
    return response


@bp.get("/clips/<slug>/<clip_id>")
def clip(slug: str, clip_id: str) -> ResponseReturnValue:
    """Serve a clip (by public name) with Range support and caching headers."""
    return _send_clip(slug, clip_id, poster=False)


@bp.get("/clips/<slug>/<clip_id>/poster")
def poster(slug: str, clip_id: str) -> ResponseReturnValue:
    """Serve a clip's poster image (by public name)."""
    return _send_clip(slug, clip_id, poster=True)

"""Participant pages: join link, the session page the trial script drives, and clips."""

from __future__ import annotations

from pathlib import Path

from flask import Blueprint, abort, current_app, render_template, send_file
from flask.typing import ResponseReturnValue
from sqlalchemy import select

from study import stimuli
from study.api import clip_url, transaction
from study.models import Participant, Study
from study.service import clip_record
from study.trial_types import trial_type
from study.trial_types.rating import RATING

bp = Blueprint("participant", __name__)

#: Kept for callers of the old name; the rating type declares its anchors.
RATING_ANCHORS = RATING.anchors


def _study(slug: str) -> Study:
    """Return the study named by the URL, or 404."""
    with transaction(write=False) as session:
        study = session.scalars(select(Study).where(Study.slug == slug)).first()
    if study is None:
        abort(404)
    return study


@bp.get("/s/<slug>")
def join_page(slug: str) -> ResponseReturnValue:
    """Show the study's landing page; the script joins and moves on to the session."""
    return render_template("participant/join.html", study=_study(slug))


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
    return render_template(
        "participant/session.html",
        study=study,
        token=token,
        familiarisation=familiarisation,
        trial_type=trial_type(study.kind),
    )


def _send_clip(slug: str, public: str, poster: bool) -> ResponseReturnValue:
    """Send a clip file by its public name from the study's manifest folder."""
    study = _study(slug)
    # Only public names resolve: a readable clip id in the address is a 404, so a browser
    # can neither see nor probe the condition a clip shows (CONTRACTS C3).
    clip_id = stimuli.clip_for(study, public)
    clip = clip_record(study, clip_id) if clip_id else None
    name = clip and (clip.get("poster") if poster else clip.get("path"))
    if not clip or not name:
        abort(404)
    path = Path(study.manifest_path).parent / name
    if not path.is_file():
        abort(404)
    stat = path.stat()
    response = send_file(
        path, conditional=True, max_age=current_app.config["CLIP_MAX_AGE"],
        # Werkzeug's own ETag hashes the file's path, which holds the readable name.
        etag=f"{public}-{'p' if poster else 'v'}-{stat.st_mtime_ns}-{stat.st_size}",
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

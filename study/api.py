"""JSON API v1 that the participant pages drive (OpenAPI document included)."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, cast

from flask import Blueprint, current_app, jsonify, request, url_for
from flask.typing import ResponseReturnValue
from msgspec import Struct
from sqlalchemy import Connection, select
from sqlalchemy.orm import Session

from study import assignment, schemas, service, stimuli
from study.design import Trial
from study.errors import ApiError, InvalidAnswer, NotFound, NotOpen, OutOfOrder, StudyFlowError
from study.extensions import limiter
from study.models import Participant, Study, utcnow
from study.trial_types import trial_type

bp = Blueprint("api", __name__, url_prefix="/api/v1")
_INDEX = re.compile(r"^[0-9]{1,9}$")

#: The HTTP status of each domain error (the service knows nothing of HTTP).
STATUS: dict[type[StudyFlowError], int] = {
    NotFound: 404, NotOpen: 403, OutOfOrder: 409, InvalidAnswer: 422,
}


def status_of(error: StudyFlowError) -> int:
    """Return the HTTP status of a domain error (the nearest declared class)."""
    for cls in type(error).__mro__:
        if cls in STATUS:
            return STATUS[cls]  # type: ignore[index]
    return 400


@bp.errorhandler(StudyFlowError)
def _flow_error(error: StudyFlowError) -> ResponseReturnValue:
    """Answer a domain error as JSON with its status; nothing was stored."""
    return jsonify(error.payload), status_of(error)


@contextmanager
def transaction(write: bool = True) -> Iterator[Session]:
    """Yield a session inside one transaction, committed only if nothing failed."""
    factory = current_app.extensions["propcomm.sessions" if write else "propcomm.read_sessions"]
    with factory() as session, session.begin():
        yield session


def json_body(struct: type[Struct]) -> dict[str, Any]:
    """Return the request's JSON object after checking type, size and its Struct."""
    if request.mimetype != "application/json":
        raise ApiError(415, "send the body as application/json")
    try:
        # NaN and Infinity are not JSON: msgspec refuses them as it decodes, hence 400.
        return schemas.validate(struct, request.get_data(cache=True))
    except schemas.BodyNotJson as exc:
        raise ApiError(400, f"body is not valid JSON: {exc}") from exc
    except schemas.SchemaError as exc:
        raise ApiError(422, exc.message, field=exc.field) from exc


def clip_url(study: Study, clip_id: str, poster: bool = False) -> str | None:
    """Return where the browser fetches a clip, named only by its opaque public name."""
    clip = service.study_clip(study, clip_id)
    if clip is None:
        return None
    if poster and not clip.get("poster"):
        return None
    name = stimuli.public_name(study, clip_id)
    prefix = current_app.config.get("CLIP_URL_PREFIX")
    if prefix:
        # The CDN holds copies under the public names (`propcomm study stimuli --out`), so
        # the address names no property, element or time ratio either.
        return f"{prefix.rstrip('/')}/{stimuli.public_file(name, clip, poster)}"
    endpoint = "participant.poster" if poster else "participant.clip"
    return url_for(endpoint, slug=study.slug, clip_id=name)


# The fixed part of each trial body, by study version, design row, trial index, script
# root and clip prefix: a study's trials never change, and the three URLs cost more CPU
# to build than the rest of the answer. Bounded like the design cache.
_BODIES: dict[tuple[Any, ...], dict[str, Any]] = {}
_MAX_BODIES = 50_000


def _trial_body(
    study: Study, trial: Trial, after: Trial | None, answerable_in_ms: int, row: int = -1
) -> dict[str, Any]:
    """Describe one trial for the page (the fixed part cached once per study version)."""
    key = (study.id, study.slug, study.created_at, row, trial.index, request.script_root,
           current_app.config.get("CLIP_URL_PREFIX"))
    fixed = _BODIES.get(key) if row >= 0 else None
    if fixed is None:
        fixed = _fixed_trial_body(study, trial, after)
        if row >= 0:
            if len(_BODIES) >= _MAX_BODIES:
                _BODIES.clear()
            _BODIES[key] = fixed
    return {**fixed, "answerable_in_ms": answerable_in_ms}


def _fixed_trial_body(study: Study, trial: Trial, after: Trial | None) -> dict[str, Any]:
    """Describe one trial for the page, all but the wait before it may be answered."""
    body: dict[str, Any] = {
        "index": trial.index,
        "kind": trial.kind,
        # The browser sees only the opaque name (CONTRACTS C3): the readable id names the
        # condition, which in a recognition study is the answer.
        "clip_id": stimuli.public_name(study, trial.clip_id),
        "clip_url": clip_url(study, trial.clip_id),
        "poster_url": clip_url(study, trial.clip_id, poster=True),
        "next_clip_url": clip_url(study, after.clip_id) if after else None,
        "trial_count": study.trial_count,
        "duration_s": service.clip_duration(study, trial),
    }
    body.update(trial_type(study.kind).page_fields(study, trial))
    if trial.catch_expected is not None:
        # An instructed-response (catch) trial: the page shows the instruction, which
        # states the expected answer in plain words, so the answer is no secret here.
        body["catch_instruction"] = trial.catch_instruction
        body["catch_expected"] = trial.catch_expected
    return body


# The two requests of every trial carry no rate limit; skipping the limiter's lookup of
# limits for them saves about a tenth of their CPU. Any other endpoint is still checked.
_UNLIMITED_HOT_ENDPOINTS = frozenset({"api.next_trial", "api.answer"})


@limiter.request_filter
def _unlimited_hot_path() -> bool:
    """Tell the limiter to skip the per-trial requests, which have no limit."""
    return request.endpoint in _UNLIMITED_HOT_ENDPOINTS


def _join_limit() -> str:
    """Return the configured join rate limit."""
    return str(current_app.config["JOIN_RATE_LIMIT"])


@bp.get("/openapi.json")
def openapi() -> ResponseReturnValue:
    """Serve the OpenAPI 3.1 document of this API."""
    return jsonify(schemas.openapi_document())


@bp.get("/studies/<slug>")
def get_study(slug: str) -> ResponseReturnValue:
    """Describe a study to its participants."""
    with transaction(write=False) as session:
        study = session.scalars(select(Study).where(Study.slug == slug)).first()
        if study is None:
            raise NotFound(f"no study {slug!r}")
        return jsonify(
            slug=study.slug,
            kind=study.kind,
            title=study.title,
            state=study.state,
            trial_count=study.trial_count,
            rows=study.rows,
        )


@bp.post("/studies/<slug>/participants")
@limiter.limit(_join_limit)
def join(slug: str) -> ResponseReturnValue:
    """Admit a participant to the least-filled row, or return a known one."""
    body = json_body(schemas.Join)
    with transaction() as session:
        participant, created = assignment.join(
            session, slug, body.get("external_id"), body.get("study_id"), body.get("session_id"),
            simulated=bool(body.get("simulated", False)), language=body.get("language"),
        )
        reply = {
            "token": participant.token,
            "row": participant.row,
            "trial_count": participant.study.trial_count,
        }
    return jsonify(reply), 201 if created else 200


def _participant_view(
    step: Callable[[Session, Any], Any] | None = None,
) -> Callable[[str], ResponseReturnValue]:
    """Build a handler that locks the participant, applies a step, and reports state."""

    def view(token: str) -> ResponseReturnValue:
        with transaction(write=step is not None) as session:
            participant = service.lock_participant(session, token)
            if step is not None:
                step(session, participant)
            return jsonify(service.state_body(participant))

    return view


bp.add_url_rule("/participants/<token>", "participant", _participant_view(), methods=["GET"])


@bp.post("/participants/<token>/consent")
def consent(token: str) -> ResponseReturnValue:
    """Record the participant's consent."""
    json_body(schemas.Consent)
    return _participant_view(lambda _s, p: service.give_consent(p))(token)


@bp.post("/participants/<token>/demographics")
def demographics(token: str) -> ResponseReturnValue:
    """Record age and gender."""
    body = json_body(schemas.Demographics)
    return _participant_view(
        lambda _s, p: service.give_demographics(p, int(body["age"]), body["gender"])
    )(token)


@bp.post("/participants/<token>/instructions")
def instructions(token: str) -> ResponseReturnValue:
    """Record that the instructions (and familiarisation) were seen; the trials begin."""
    json_body(schemas.Instructions)
    return _participant_view(lambda _s, p: service.begin_trials(p))(token)


@bp.get("/participants/<token>/trials/next")
def next_trial(token: str) -> ResponseReturnValue:
    """Return the first unanswered trial, or that all are done."""
    with transaction(write=False) as session:
        participant = service.find_participant(session, token)
        trial, after = service.next_trial(participant)
        if trial is None:
            return jsonify(done=True)
        # One clock reading for the stamp and the wait it implies, so a client that waits
        # answerable_in_ms is never early by the time the stamp took.
        now = utcnow()
        since = service.served_at(participant, trial.index)
        wait_ms = service.answerable_in_ms(participant.study, trial, since, now)
        body = _trial_body(participant.study, trial, after, wait_ms, participant.row)
        # Writing only on the first serving keeps reloads and polls read-only.
        # A lab participant's trial is served by the experimenter's release (study.lab).
        stamp = since is None and not participant.lab
        if stamp and session.get_bind().dialect.name != "sqlite":
            # PostgreSQL: the conditional UPDATE takes the row lock itself, so it may join
            # this transaction. SQLite must not turn a read into a write mid-transaction
            # (it can fail as busy), so there it gets a write transaction of its own.
            service.mark_served(session, participant.id, trial.index, now)
            stamp = False
    if stamp:
        with transaction() as session:
            service.mark_served(session, participant.id, trial.index, now)
    return jsonify(body)


@bp.post("/participants/<token>/trials/<index>")
def answer(token: str, index: str) -> ResponseReturnValue:
    """Store one answer; a replay of the same answer is accepted once, silently."""
    if request.mimetype != "application/json":
        raise ApiError(415, "send the body as application/json")
    if not _INDEX.match(index):
        raise ApiError(422, "index must be a non-negative integer", field="index")
    # SQLAlchemy Core on one connection: loading the participant as an ORM object and the
    # session's unit of work cost about half of an answer's CPU.
    with core_transaction() as connection:
        # The same columns as a Participant (and its Study) hold, read as plain values.
        participant = cast(Participant, service.lock_participant_row(connection, token))
        body = json_body(schemas.answer_struct(participant.study.kind))
        created = service.answer(connection, participant, int(index), body, serve_next=True)
        reply = {"index": int(index), **service.state_body(participant),
                 "next_trial": _serve_next(connection, participant)}
    return jsonify(reply), 201 if created else 200


@contextmanager
def core_transaction() -> Iterator[Connection]:
    """Yield a connection inside one write transaction, committed only if nothing failed."""
    factory = current_app.extensions["propcomm.sessions"]
    # The write sessions' engine carries the option that makes SQLite take its write lock.
    with factory.kw["bind"].begin() as connection:
        yield connection


def _serve_next(session: Any, participant: Participant) -> dict[str, Any] | None:
    """Return the participant's next trial body, stamped as served, or None after the last.

    The answer's reply carries it, so a participant makes one request per trial; the
    caller holds the participant's row lock in a write transaction.
    """
    if participant.state != "trials":
        return None
    trial, after = service.next_trial(participant)
    if trial is None:
        return None
    now = utcnow()
    since = service.served_at(participant, trial.index)
    if since is None and not participant.lab:
        # A replay of an older answer, or one whose next trial was never handed out.
        service.mark_served(session, participant.id, trial.index, now)
        service.mirror(participant, "served_index", trial.index)
        service.mirror(participant, "served_at", now)
    wait_ms = service.answerable_in_ms(participant.study, trial, since, now)
    return _trial_body(participant.study, trial, after, wait_ms, participant.row)


@bp.post("/participants/<token>/post")
def post_study(token: str) -> ResponseReturnValue:
    """Record the post-study answers and hand out the completion code."""
    body = json_body(schemas.Post)
    with transaction() as session:
        participant = service.lock_participant(session, token)
        service.finish(participant, body["comments"], body.get("answers"))
        return jsonify(
            completion_code=participant.completion_code,
            completion_url=service.completion_url(participant),
        )

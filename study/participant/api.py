"""JSON API v1 that the participant pages drive (OpenAPI document included)."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, cast

import msgspec
from flask import Blueprint, Flask, Response, current_app, jsonify, request, url_for
from flask.typing import ResponseReturnValue
from msgspec import Struct
from sqlalchemy import Connection, select
from sqlalchemy.orm import Session
from werkzeug.exceptions import InternalServerError
from werkzeug.http import HTTP_STATUS_CODES
from werkzeug.middleware.proxy_fix import ProxyFix

from study import schemas, stimuli
from study.design import Trial
from study.errors import ApiError, InvalidAnswer, NotFound, NotOpen, OutOfOrder, StudyFlowError
from study.extensions import limiter
from study.models import Participant, Study, utcnow
from study.participant import assignment, service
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


# What a trial body says of one clip (public name, clip and poster URLs, duration), by
# study version, clip, script root and clip prefix: a study's clips never change, and
# the URLs cost more CPU to build than the rest of the answer. Per clip, not per design
# row and trial, so a process fills it within its first few sessions. Bounded like the
# design cache.
_CLIPS: dict[tuple[Any, ...], dict[str, Any]] = {}
_MAX_CLIPS = 50_000


def _clip_key(app: Flask, study: Study, clip_id: str, script_root: str) -> tuple[Any, ...]:
    """Return the cache key of a clip's part of trial bodies."""
    return (study.id, study.slug, study.created_at, clip_id, script_root,
            app.config.get("CLIP_URL_PREFIX"))


def _clip_fields(app: Flask, study: Study, clip_id: str, script_root: str,
                 build: bool = True) -> dict[str, Any] | None:
    """Return a clip's part of trial bodies, built (in a request context) on a miss.

    With `build=False` a miss returns None instead.
    """
    key = _clip_key(app, study, clip_id, script_root)
    fields = _CLIPS.get(key)
    if fields is None and build:
        fields = {
            # The browser sees only the opaque name (CONTRACTS C3): the readable id names
            # the condition, which in a recognition study is the answer.
            "clip_id": stimuli.public_name(study, clip_id),
            "clip_url": clip_url(study, clip_id),
            "poster_url": clip_url(study, clip_id, poster=True),
            "duration_s": float((service.study_clip(study, clip_id) or {}).get("duration_s")
                                or 0.0),
        }
        if len(_CLIPS) >= _MAX_CLIPS:
            _CLIPS.clear()
        _CLIPS[key] = fields
    return fields


def _trial_body(
    study: Study, trial: Trial, after: Trial | None, answerable_in_ms: int, row: int = -1,
    script_root: str | None = None, app: Flask | None = None,
) -> dict[str, Any] | None:
    """Describe one trial for the page (its clips' URLs cached once per study version).

    Outside a request context (`app` given), None if a clip's URLs are not cached yet.
    """
    build = app is None
    if app is None:
        app = cast(Flask, current_app._get_current_object())  # type: ignore[attr-defined]
    root = request.script_root if script_root is None else script_root
    clip = _clip_fields(app, study, trial.clip_id, root, build)
    coming = _clip_fields(app, study, after.clip_id, root, build) if after else None
    if clip is None or (after is not None and coming is None):
        return None
    body: dict[str, Any] = {
        "index": trial.index,
        "kind": trial.kind,
        **clip,
        "next_clip_url": coming["clip_url"] if coming else None,
        "trial_count": study.trial_count,
    }
    body.update(trial_type(study.kind).page_fields(study, trial))
    if trial.catch_expected is not None:
        # An instructed-response (catch) trial: the page shows the instruction, which
        # states the expected answer in plain words, so the answer is no secret here.
        body["catch_instruction"] = trial.catch_instruction
        body["catch_expected"] = trial.catch_expected
    body["answerable_in_ms"] = answerable_in_ms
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
    with _connection(current_app) as connection:
        joined = assignment.join_row(
            connection, slug, body.get("external_id"), body.get("study_id"),
            body.get("session_id"), simulated=bool(body.get("simulated", False)),
            language=body.get("language"),
        )
    reply = {"token": joined.token, "row": joined.row, "trial_count": joined.trial_count}
    return _json_reply(reply, 201 if joined.created else 200)


# --- participant requests -------------------------------------------------------------
# Each participant request is one handler below, over an `Exchange` (what the request
# sent), run by its Flask view or, skipping Flask's request machinery, by `FastPath`:
# the same code and the same replies either way. They read and write with SQLAlchemy
# Core (participant and study as plain rows, prebuilt statements): loading ORM objects
# and the session's unit of work cost about half of a request's CPU.


class Exchange:
    """What one participant request sent, read from Flask's request or a WSGI environ."""

    def __init__(self, app: Flask, environ: dict[str, Any], read: Callable[[], bytes],
                 content_type: str, in_flask: bool) -> None:
        self.app, self.environ, self.read, self.in_flask = app, environ, read, in_flask
        # As werkzeug's Request.mimetype: the type before any parameters, lower case.
        self.mimetype = content_type.split(";", 1)[0].strip().lower()
        self.script_root = environ.get("SCRIPT_NAME", "").rstrip("/")

    @classmethod
    def of_request(cls) -> Exchange:
        """Describe the current Flask request (its body limit applies as it is read)."""
        return cls(cast(Flask, current_app._get_current_object()),  # type: ignore[attr-defined]
                   request.environ, lambda: request.get_data(cache=True),
                   request.content_type or "", in_flask=True)

    def body(self, struct: type[Struct]) -> dict[str, Any]:
        """Return the JSON object sent after checking its type and its Struct."""
        if self.mimetype != "application/json":
            raise ApiError(415, "send the body as application/json")
        try:
            # NaN and Infinity are not JSON: msgspec refuses them as it decodes, hence 400.
            return schemas.validate(struct, self.read())
        except schemas.BodyNotJson as exc:
            raise ApiError(400, f"body is not valid JSON: {exc}") from exc
        except schemas.SchemaError as exc:
            raise ApiError(422, exc.message, field=exc.field) from exc

    def trial_body(self, study: Study, trial: Trial, after: Trial | None, wait_ms: int,
                   row: int) -> dict[str, Any]:
        """Describe one trial; outside Flask, URLs not cached are built in a request context."""
        if not self.in_flask:
            body = _trial_body(study, trial, after, wait_ms, row, self.script_root, self.app)
            if body is not None:
                return body
            # A miss (once per clip of a study version in each process): url_for needs
            # the request's URL adapter, which a request context of this environ has.
            with self.app.request_context(self.environ):
                return _built(_trial_body(study, trial, after, wait_ms, row, self.script_root))
        return _built(_trial_body(study, trial, after, wait_ms, row, self.script_root))


def _built(body: dict[str, Any] | None) -> dict[str, Any]:
    """Return a trial body built in a request context (which never misses)."""
    assert body is not None, "a trial body is always built inside a request context"
    return body


@contextmanager
def _connection(app: Flask, write: bool = True) -> Iterator[Connection]:
    """Yield a connection inside one transaction, committed only if nothing failed."""
    factory = app.extensions["propcomm.sessions" if write else "propcomm.read_sessions"]
    # The write sessions' engine carries the option that makes SQLite take its write lock.
    with factory.kw["bind"].begin() as connection:
        yield connection


@contextmanager
def core_transaction() -> Iterator[Connection]:
    """Yield a connection inside one write transaction, committed only if nothing failed."""
    with _connection(current_app) as connection:
        yield connection


def _participant_state(x: Exchange, token: str) -> tuple[dict[str, Any], int]:
    """Report where the participant is (read only)."""
    with _connection(x.app, write=False) as connection:
        participant = cast(Participant,
                           service.lock_participant_row(connection, token, lock=False))
        return service.state_body(participant), 200


def _pre_trial_step(name: str) -> Callable[[Exchange, str], tuple[dict[str, Any], int]]:
    """Build the handler of one pre-trial step: check its body, apply it, report state."""
    structs: dict[str, type[Struct]] = {
        "consent": schemas.Consent, "demographics": schemas.Demographics,
        "instructions": schemas.Instructions}
    struct = structs[name]

    def handle(x: Exchange, token: str) -> tuple[dict[str, Any], int]:
        body = x.body(struct)
        with _connection(x.app) as connection:
            participant = cast(Participant, service.lock_participant_row(connection, token))
            if name == "consent":
                service.give_consent(participant, connection=connection)
            elif name == "demographics":
                service.give_demographics(participant, int(body["age"]), body["gender"],
                                          connection=connection)
            else:
                service.begin_trials(participant, connection=connection)
            return service.state_body(participant), 200

    return handle


def _next_trial(x: Exchange, token: str) -> tuple[dict[str, Any], int]:
    """Return the first unanswered trial (stamped as served the first time), or done."""
    with _connection(x.app, write=False) as connection:
        participant = cast(Participant,
                           service.lock_participant_row(connection, token, lock=False))
        trial, after = service.next_trial(participant)
        if trial is None:
            return {"done": True}, 200
        # One clock reading for the stamp and the wait it implies, so a client that waits
        # answerable_in_ms is never early by the time the stamp took.
        now = utcnow()
        since = service.served_at(participant, trial.index)
        wait_ms = service.answerable_in_ms(participant.study, trial, since, now)
        body = x.trial_body(participant.study, trial, after, wait_ms, participant.row)
        # Writing only on the first serving keeps reloads and polls read-only.
        # A lab participant's trial is served by the experimenter's release (study.lab.pages).
        stamp = since is None and not participant.lab
        if stamp and connection.dialect.name != "sqlite":
            # PostgreSQL: the conditional UPDATE takes the row lock itself, so it may join
            # this transaction. SQLite must not turn a read into a write mid-transaction
            # (it can fail as busy), so there it gets a write transaction of its own.
            service.mark_served(connection, participant.id, trial.index, now)
            stamp = False
    if stamp:
        with _connection(x.app) as connection:
            service.mark_served(connection, participant.id, trial.index, now)
    return body, 200


def _answer(x: Exchange, token: str, index: str) -> tuple[dict[str, Any], int]:
    """Store one answer; a replay of the same answer is accepted once, silently."""
    if x.mimetype != "application/json":
        raise ApiError(415, "send the body as application/json")
    if not _INDEX.match(index):
        raise ApiError(422, "index must be a non-negative integer", field="index")
    with _connection(x.app) as connection:
        # The same columns as a Participant (and its Study) hold, read as plain values.
        participant = cast(Participant, service.lock_participant_row(connection, token))
        body = x.body(schemas.answer_struct(participant.study.kind))
        created = service.answer(connection, participant, int(index), body, serve_next=True)
        reply = {"index": int(index), **service.state_body(participant),
                 "next_trial": _serve_next(x, connection, participant)}
    return reply, 201 if created else 200


def _serve_next(x: Exchange, connection: Any, participant: Participant) -> dict[str, Any] | None:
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
        service.mark_served(connection, participant.id, trial.index, now)
        service.mirror(participant, "served_index", trial.index)
        service.mirror(participant, "served_at", now)
    wait_ms = service.answerable_in_ms(participant.study, trial, since, now)
    return x.trial_body(participant.study, trial, after, wait_ms, participant.row)


def _post_study(x: Exchange, token: str) -> tuple[dict[str, Any], int]:
    """Record the post-study answers and hand out the completion code."""
    body = x.body(schemas.Post)
    with _connection(x.app) as connection:
        participant = cast(Participant, service.lock_participant_row(connection, token))
        service.finish(participant, body["comments"], body.get("answers"),
                       connection=connection)
        return {"completion_code": participant.completion_code,
                "completion_url": service.completion_url(participant)}, 200


def _json_reply(payload: Any, status: int) -> Response:
    """Return a JSON reply encoded with msgspec (a third of the CPU of Flask's jsonify)."""
    return current_app.response_class(_encode(payload), status=status,
                                      mimetype="application/json")


_encode = msgspec.json.Encoder().encode


def _flask_view(handler: Callable[..., tuple[dict[str, Any], int]]) -> Callable[..., Response]:
    """Wrap a participant handler as a Flask view (domain errors reach the error handlers)."""

    def view(**args: str) -> Response:
        return _json_reply(*handler(Exchange.of_request(), **args))

    view.__doc__ = handler.__doc__
    return view


_STEPS = {name: _pre_trial_step(name) for name in ("consent", "demographics", "instructions")}
_PARTICIPANT = "/participants/<token>"
bp.add_url_rule(_PARTICIPANT, "participant", _flask_view(_participant_state), methods=["GET"])
for _name, _handler in _STEPS.items():
    bp.add_url_rule(f"{_PARTICIPANT}/{_name}", _name, _flask_view(_handler), methods=["POST"])
bp.add_url_rule(f"{_PARTICIPANT}/trials/next", "next_trial", _flask_view(_next_trial),
                methods=["GET"])
bp.add_url_rule(f"{_PARTICIPANT}/trials/<index>", "answer", _flask_view(_answer),
                methods=["POST"])
bp.add_url_rule(f"{_PARTICIPANT}/post", "post_study", _flask_view(_post_study),
                methods=["POST"])


# --- the fast path ------------------------------------------------------------------------

#: The participant routes FastPath serves itself: (method, path pattern, handler).
_FAST_ROUTES: tuple[tuple[str, re.Pattern[str], Callable[..., tuple[dict[str, Any], int]]],
                    ...] = (
    ("POST", re.compile(r"^/api/v1/participants/(?P<token>[^/]+)/trials/(?P<index>[^/]+)$"),
     _answer),
    ("GET", re.compile(r"^/api/v1/participants/(?P<token>[^/]+)/trials/next$"), _next_trial),
    ("GET", re.compile(r"^/api/v1/participants/(?P<token>[^/]+)$"), _participant_state),
    *(("POST", re.compile(rf"^/api/v1/participants/(?P<token>[^/]+)/{name}$"), handler)
      for name, handler in _STEPS.items()),
    ("POST", re.compile(r"^/api/v1/participants/(?P<token>[^/]+)/post$"), _post_study),
)


def _fast_route(method: str | None, path: str,
                ) -> tuple[Callable[..., tuple[dict[str, Any], int]], dict[str, str]] | None:
    """Return the handler of a participant request and its path arguments, if one fits."""
    for route_method, pattern, handler in _FAST_ROUTES:
        match = pattern.match(path) if route_method == method else None
        if match is not None:
            return handler, match.groupdict()
    return None


class FastPath:
    """WSGI middleware serving the participant requests without Flask's request machinery.

    The participant API needs no session, cookie, CSRF check, login, locale or rate
    limit (only the join has one, and Flask still serves it); those hooks, the request
    context and the response object cost as much CPU as the answer itself. A request
    this serves runs the same handler as its Flask view and gets the same reply, with
    the app's security headers. Anything else, and any request it cannot serve exactly
    as Flask would (no Content-Length, a body over the limit, another method or path),
    goes on to the app unchanged. `API_FAST_PATH = False` in the config turns it off.
    """

    def __init__(self, app: Flask, inner: Callable[..., Any]) -> None:
        self.app, self.inner = app, inner
        self._headers: dict[bool, list[tuple[str, str]]] = {}

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]) -> Any:
        """Serve a participant request, or hand the request on to the app."""
        method = environ.get("REQUEST_METHOD")
        path = environ.get("PATH_INFO", "")
        if not path.startswith("/api/v1/participants/") or not self.app.config.get(
                "API_FAST_PATH", True):
            return self.inner(environ, start_response)
        route = _fast_route(method, path)
        if route is None:
            # Another method (Flask answers 405 with Allow, or HEAD and OPTIONS) or path.
            return self.inner(environ, start_response)
        handler, args = route
        data = b""
        if method == "POST":
            length = environ.get("CONTENT_LENGTH") or ""
            # The post-study answers have their own limit, which a deployment may set
            # lower than the general one (study._post_study_limit applies it in Flask).
            limit = self.app.config[
                "POST_MAX_CONTENT_LENGTH" if handler is _post_study else "MAX_CONTENT_LENGTH"
            ] or self.app.config["MAX_CONTENT_LENGTH"]
            if not length.isdigit() or int(length) > limit:
                # Chunked, or larger than this body may be: Flask applies the limits.
                return self.inner(environ, start_response)
            data = environ["wsgi.input"].read(int(length))
        x = Exchange(self.app, environ, lambda: data, environ.get("CONTENT_TYPE", ""),
                     in_flask=False)
        try:
            payload, status = handler(x, **args)
        except ApiError as exc:
            payload, status = exc.payload, exc.status
        except StudyFlowError as exc:
            payload, status = exc.payload, status_of(exc)
        except Exception:
            if self.app.testing or self.app.config.get("PROPAGATE_EXCEPTIONS"):
                raise
            self.app.logger.exception("participant request %s %s failed", method, path)
            payload, status = {"error": InternalServerError.description}, 500
        body = _encode(payload)
        headers = [("Content-Type", "application/json"), ("Content-Length", str(len(body))),
                   *self._security_headers(environ.get("wsgi.url_scheme") == "https")]
        start_response(f"{status} {HTTP_STATUS_CODES.get(status, '')}", headers)
        return [body]

    def _security_headers(self, secure: bool) -> list[tuple[str, str]]:
        """Return the headers the app adds to every response (read once from the app)."""
        headers = self._headers.get(secure)
        if headers is None:
            from study import _security_headers

            scheme = "https" if secure else "http"
            with self.app.test_request_context("/", base_url=f"{scheme}://localhost"):
                sample = _security_headers(self.app, self.app.response_class())
            skip = {"content-type", "content-length"}
            headers = [(k, v) for k, v in sample.headers.items() if k.lower() not in skip]
            self._headers[secure] = headers
        return headers


@bp.record_once
def _install_fast_path(state: Any) -> None:
    """Put FastPath in front of the app's WSGI callable (inside ProxyFix, if any)."""
    app = state.app
    wrapped = app.wsgi_app
    if isinstance(wrapped, ProxyFix):
        # Behind proxies the fast path must see the client's scheme and prefix too.
        wrapped.app = FastPath(app, wrapped.app)
    else:
        app.wsgi_app = FastPath(app, wrapped)

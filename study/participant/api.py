"""JSON API v1: studies and joins on Flask, the participant requests as their own WSGI app.

The participant requests (everything under /api/v1/participants/<token>) are served by
`ParticipantApi`, a small WSGI app with one werkzeug `Map` (`ROUTES`), mounted in front
of Flask with werkzeug's DispatcherMiddleware (`mount`). Flask never sees them, so none
of Flask's request hooks apply to them: no session or cookie, CSRF check, login,
locale, rate limit, and no before_request or after_request function — a hook added to
the Flask app for every request must be added to `ParticipantApi.__call__` too. What
does apply to them, in order: ProxyFix (when PROXY_HOPS is set, it wraps both apps),
the route table with 404/405 (with Allow), the body limit of the route
(`BODY_LIMITS`), the JSON checks of `decode`, the handler, `error_reply` for every
refusal and failure, and the security headers of `study.security_headers`, which
Flask's after_request calls too. The join, the study description and the OpenAPI
documents stay on Flask: the join carries the rate limit. Flask's url_map gets a
build-only copy of `ROUTES`, so `url_for("api.participant", token=...)` works in
templates while matching never reaches Flask.

The handlers read and write through study.participant.store: statements compiled once,
run in autocommit on a connection checked out of the pool (`ParticipantApi.database`),
each write guarded by the progress it was decided on. A write that finds the progress
moved on (store.Conflict: a concurrent request of the same participant) changes nothing,
and the request is answered afresh from a new read (`ParticipantApi.handle`).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from functools import partial
from typing import Any

import msgspec
from flask import Blueprint, Flask, Response, current_app, jsonify, request
from flask.typing import ResponseReturnValue
from msgspec import Struct
from sqlalchemy import Connection, Engine, select
from werkzeug.exceptions import (
    HTTPException,
    InternalServerError,
    MethodNotAllowed,
    RequestEntityTooLarge,
)
from werkzeug.http import HTTP_STATUS_CODES
from werkzeug.middleware.dispatcher import DispatcherMiddleware
from werkzeug.routing import BaseConverter, Map, MapAdapter, Rule
from werkzeug.wsgi import get_input_stream

from study import schemas, security_headers, stimuli
from study.db import autocommit_engine, transaction
from study.design import Trial
from study.errors import (
    ApiError,
    InvalidAnswer,
    NotFound,
    OutOfOrder,
    Refused,
    StudyFlowError,
)
from study.extensions import limiter
from study.models import Study, utcnow
from study.participant import assignment, credentials, service, store
from study.snapshot import StudySnapshot
from study.trial_types import trial_type

bp = Blueprint("api", __name__, url_prefix="/api/v1")
#: Where ParticipantApi is mounted: every participant request's path starts so.
MOUNT = "/api/v1/participants"
_INDEX = re.compile(r"^[0-9]{1,9}$")

#: The HTTP status of each domain error (the service knows nothing of HTTP).
STATUS: dict[type[StudyFlowError], int] = {
    NotFound: 404, Refused: 403, OutOfOrder: 409, InvalidAnswer: 422,
}


def status_of(error: StudyFlowError) -> int:
    """Return the HTTP status of a domain error (the nearest declared class)."""
    for cls in type(error).__mro__:
        if cls in STATUS:
            return STATUS[cls]  # type: ignore[index]
    return 400


def too_large(limit: int) -> dict[str, Any]:
    """Return the reply to a body over its limit (the page shows it, keeping the text)."""
    return {
        "error": (f"What you wrote is too large to send (the limit is {limit // 1024} KiB "
                  "in all). Your text is still in the form: please shorten it and send it "
                  "again."),
        "field": "body", "max_bytes": limit,
    }


def error_reply(exc: Exception, body_limit: int | None
                ) -> tuple[dict[str, Any], int, list[tuple[str, str]]]:
    """Return the JSON body, status and extra headers of any refusal or failure of the API.

    Both the participant app and Flask's error handlers for /api/ paths answer with it.
    """
    if isinstance(exc, ApiError):
        return exc.payload, exc.status, []
    if isinstance(exc, StudyFlowError):
        return exc.payload, status_of(exc), []
    if isinstance(exc, HTTPException) and exc.code is not None and exc.code < 500:
        if isinstance(exc, RequestEntityTooLarge):
            return too_large(body_limit or 0), 413, []
        headers = []
        if isinstance(exc, MethodNotAllowed) and exc.valid_methods:
            headers.append(("Allow", ", ".join(sorted(exc.valid_methods))))
        messages = {429: "too many requests; try again shortly"}
        return {"error": messages.get(exc.code, exc.description or exc.name)}, exc.code, headers
    return {"error": InternalServerError.description}, 500, []


def decode(struct: type[Struct], mimetype: str, data: bytes) -> dict[str, Any]:
    """Return a request's JSON object after checking its type and its Struct."""
    if mimetype != "application/json":
        raise ApiError(415, "send the body as application/json")
    try:
        # NaN and Infinity are not JSON: msgspec refuses them as it decodes, hence 400.
        return schemas.validate(struct, data)
    except schemas.BodyNotJson as exc:
        raise ApiError(400, f"body is not valid JSON: {exc}") from exc
    except schemas.SchemaError as exc:
        raise ApiError(422, exc.message, field=exc.field) from exc


def json_body(struct: type[Struct]) -> dict[str, Any]:
    """Return the Flask request's JSON object after checking type, size and its Struct."""
    return decode(struct, request.mimetype, request.get_data(cache=True))


@contextmanager
def _connection(app: Flask, write: bool = True) -> Iterator[Connection]:
    """Yield a connection of the app inside one transaction, committed if nothing failed."""
    factory = app.extensions["propcomm.sessions" if write else "propcomm.read_sessions"]
    # The write sessions' engine carries the option that makes SQLite take its write lock.
    with factory.kw["bind"].begin() as connection:
        yield connection


_encode = msgspec.json.Encoder().encode


def _json_reply(payload: Any, status: int) -> Response:
    """Return a JSON reply encoded with msgspec (a third of the CPU of Flask's jsonify)."""
    return current_app.response_class(_encode(payload), status=status,
                                      mimetype="application/json")


def _join_limit() -> str:
    """Return the configured join rate limit."""
    return str(current_app.config["JOIN_RATE_LIMIT"])


@bp.get("/openapi.json")
def openapi() -> ResponseReturnValue:
    """Serve the OpenAPI 3.1 document of this API."""
    return jsonify(schemas.openapi_document())


@bp.get("/studies/<slug>/openapi.json")
def study_openapi(slug: str) -> ResponseReturnValue:
    """Serve the OpenAPI document of one study: its own kind's answer body."""
    with transaction(write=False) as session:
        study = session.scalar(select(Study).where(Study.slug == slug))
        if study is None:
            raise NotFound(f"no study {slug!r}")
        return jsonify(schemas.openapi_document(study.kind, slug, study))


#: What a study's description tells its participants.
_DESCRIBED = ("slug", "kind", "title", "state", "trial_count", "rows")


@bp.get("/studies/<slug>")
def get_study(slug: str) -> ResponseReturnValue:
    """Describe a study to its participants."""
    with transaction(write=False) as session:
        study = session.scalars(select(Study).where(Study.slug == slug)).first()
        if study is None:
            raise NotFound(f"no study {slug!r}")
        return jsonify({name: getattr(study, name) for name in _DESCRIBED})


@bp.post("/studies/<slug>/participants")
@limiter.limit(_join_limit)
def join(slug: str) -> ResponseReturnValue:
    """Admit a participant to the least-filled row, or return a known one."""
    body = json_body(schemas.Join)
    with _connection(current_app) as connection:
        joined = assignment.join_request(connection, slug, body,
                                         request.headers.get(credentials.HEADER))
    reply = {"token": joined.token, "trial_count": joined.trial_count}
    return _json_reply(reply, 201 if joined.created else 200)


# --- clip addresses and trial bodies ---------------------------------------------------

def _url_adapter(app: Flask, script_root: str) -> MapAdapter:
    """Return a builder of the Flask app's URLs under a script root (made once per root)."""
    adapters: dict[str, MapAdapter] = app.extensions.setdefault("propcomm.url_adapters", {})
    adapter = adapters.get(script_root)
    if adapter is None:
        adapter = adapters[script_root] = app.url_map.bind(
            "localhost", script_name=script_root or "/")
    return adapter


def clip_url(study: Study | StudySnapshot, clip_id: str, poster: bool = False, *,
             app: Flask | None = None, script_root: str | None = None) -> str | None:
    """Return where the browser fetches a clip, named only by its opaque public name.

    Without `app` and `script_root`, those of the current Flask request.
    """
    clip = service.study_clip(study, clip_id)
    if clip is None or (poster and not clip.get("poster")):
        return None
    app = app or current_app._get_current_object()  # type: ignore[attr-defined]
    name = stimuli.public_name(study, clip_id)  # type: ignore[arg-type]
    prefix = app.config.get("CLIP_URL_PREFIX")
    if prefix:
        # The CDN holds copies under the public names (`propcomm study stimuli --out`), so
        # the address names no property, element or time ratio either.
        return f"{prefix.rstrip('/')}/{stimuli.public_file(name, clip, poster)}"
    root = request.script_root if script_root is None else script_root
    endpoint = "participant.poster" if poster else "participant.clip"
    return _url_adapter(app, root).build(endpoint, {"slug": study.slug, "clip_id": name})


def _clip_fields(app: Flask, study: StudySnapshot, clip_id: str,
                 script_root: str) -> dict[str, Any]:
    """Return what a trial body says of a clip (built once per clip, root and CDN prefix)."""

    def build() -> dict[str, Any]:
        return {
            # The browser sees only the opaque name: the readable id names the
            # condition, which in a recognition study is the answer.
            "clip_id": stimuli.public_name(study, clip_id),  # type: ignore[arg-type]
            "clip_url": clip_url(study, clip_id, app=app, script_root=script_root),
            "poster_url": clip_url(study, clip_id, True, app=app, script_root=script_root),
            "duration_s": float((study.clip(clip_id) or {}).get("duration_s") or 0.0),
        }

    return study.page_fields((clip_id, script_root, app.config.get("CLIP_URL_PREFIX")), build)


class Exchange:
    """What one participant request sent (app, URL root, body, type) and its connection."""

    def __init__(self, api: ParticipantApi, environ: dict[str, Any], data: bytes,
                 db: store.Db) -> None:
        self.api, self.app, self.data, self.db = api, api.app, data, db
        # As werkzeug's Request.mimetype: the type before any parameters, lower case.
        self.mimetype = environ.get("CONTENT_TYPE", "").split(";", 1)[0].strip().lower()
        # The dispatcher moved the mount point into SCRIPT_NAME; clip URLs start above it.
        self.script_root = environ.get("SCRIPT_NAME", "").rstrip("/").removesuffix(MOUNT)

    def body(self, struct: type[Struct]) -> dict[str, Any]:
        """Return the JSON object sent after checking its type and its Struct."""
        return decode(struct, self.mimetype, self.data)

    def trial_body(self, participant: store.ParticipantRow, trial: Trial, after: Trial | None,
                   wait_ms: int) -> dict[str, Any]:
        """Describe one trial for the page (nothing of the design row, the clip by public name)."""
        study = participant.study
        body: dict[str, Any] = {
            "index": trial.index,
            "kind": trial.kind,
            **_clip_fields(self.app, study, trial.clip_id, self.script_root),
            "next_clip_url": (_clip_fields(self.app, study, after.clip_id, self.script_root)
                              ["clip_url"] if after else None),
            "trial_count": study.trial_count,
        }
        body.update(trial_type(study.kind).page_fields(study, trial))  # type: ignore[arg-type]
        if trial.catch_expected is not None:
            # An instructed-response (catch) trial: the page shows the instruction, which
            # states the expected answer in plain words, so the answer is no secret here.
            body["catch_instruction"] = trial.catch_instruction
            body["catch_expected"] = trial.catch_expected
        body["answerable_in_ms"] = wait_ms
        return body


# --- the participant requests ------------------------------------------------------------

Reply = tuple[dict[str, Any], int]


def _participant_state(exchange: Exchange, token: str) -> Reply:
    """Report where the participant is (read only)."""
    return service.state_body(store.read(exchange.db, token)), 200


def _pre_trial_step(name: str) -> Callable[[Exchange, str], Reply]:
    """Build the handler of one pre-trial step: check its body, apply it, report state."""
    structs: dict[str, type[Struct]] = {
        "consent": schemas.Consent, "demographics": schemas.Demographics,
        "instructions": schemas.Instructions}
    struct = structs[name]

    def handle(exchange: Exchange, token: str) -> Reply:
        body = exchange.body(struct)
        db = exchange.db
        participant = store.read(db, token)
        if name == "consent":
            service.give_consent(db, participant)
        elif name == "demographics":
            service.give_demographics(db, participant, int(body["age"]), body["gender"])
        else:
            service.begin_trials(db, participant)
        return service.state_body(participant), 200

    handle.__doc__ = f"Record the {name} step and report the state after it."
    return handle


def _next_trial(exchange: Exchange, token: str) -> Reply:
    """Return the first unanswered trial (stamped as served the first time), or done."""
    participant = store.read(exchange.db, token)
    trial, after = service.next_trial(participant)
    if trial is None:
        return {"done": True}, 200
    # One clock reading for the stamp and the wait it implies, so a client that waits
    # answerable_in_ms is never early by the time the stamp took.
    now = utcnow()
    since = service.served_at(participant, trial.index)
    wait_ms = service.answerable_in_ms(participant.study, trial, since, now)
    # Writing only on the first serving keeps reloads and polls read-only.
    # A lab participant's trial is served by the experimenter's release (study.lab.pages).
    if since is None and not participant.lab:
        store.mark_served(exchange.db, participant.id, trial.index, now)
    return exchange.trial_body(participant, trial, after, wait_ms), 200


def _answer(exchange: Exchange, token: str, index: str) -> Reply:
    """Store one answer; a replay of the same answer is accepted once, silently."""
    if exchange.mimetype != "application/json":
        raise ApiError(415, "send the body as application/json")
    if not _INDEX.match(index):
        raise ApiError(422, "index must be a non-negative integer", field="index")
    participant = store.read(exchange.db, token)
    body = exchange.body(schemas.answer_struct(participant.study.kind))
    created = service.answer(exchange.db, participant, int(index), body)
    reply = {"index": int(index), **service.state_body(participant),
             "next_trial": _serve_next(exchange, participant)}
    return reply, 201 if created else 200


def _serve_next(exchange: Exchange, participant: store.ParticipantRow
                ) -> dict[str, Any] | None:
    """Return the participant's next trial body, stamped as served, or None after the last.

    The answer's reply carries it, so a participant makes one request per trial.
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
        store.mark_served(exchange.db, participant.id, trial.index, now)
        participant.stored({"served_index": trial.index, "served_at": now})
    wait_ms = service.answerable_in_ms(participant.study, trial, since, now)
    return exchange.trial_body(participant, trial, after, wait_ms)


def _post_study(exchange: Exchange, token: str) -> Reply:
    """Record the post-study answers and hand out the completion code."""
    body = exchange.body(schemas.Post)
    participant = store.read(exchange.db, token)
    service.finish(exchange.db, participant, body["comments"], body.get("answers"))
    return {"completion_code": participant.completion_code,
            "completion_url": service.completion_url(participant)}, 200


class _TrialToAnswer(BaseConverter):
    """A trial index to answer: any path part but `next`, which is GET only (POST gets 405)."""

    regex = r"(?!next$)[^/]+"


#: Every participant request: the one route table (paths below MOUNT).
ROUTES = Map([
    Rule("/<token>", endpoint="participant", methods=["GET"]),
    *(Rule(f"/<token>/{name}", endpoint=name, methods=["POST"])
      for name in ("consent", "demographics", "instructions")),
    Rule("/<token>/trials/next", endpoint="next_trial", methods=["GET"]),
    Rule("/<token>/trials/<answerable:index>", endpoint="answer", methods=["POST"]),
    Rule("/<token>/post", endpoint="post_study", methods=["POST"]),
], merge_slashes=False, converters={"answerable": _TrialToAnswer})
HANDLERS: dict[str, Callable[..., Reply]] = {
    "participant": _participant_state,
    **{name: _pre_trial_step(name) for name in ("consent", "demographics", "instructions")},
    "next_trial": _next_trial,
    "answer": _answer,
    "post_study": _post_study,
}
#: Where a pooled connection keeps its cursor for the participant requests.
_CURSOR = "propcomm.participant_cursor"
#: How often a request is answered afresh when its write finds the state moved on: once
#: per concurrent request of the same participant that overtook it.
ATTEMPTS = 5
#: The config key of each route's body limit: the post-study answers may be long.
BODY_LIMITS = {"post_study": "POST_MAX_CONTENT_LENGTH"}


#: A compiled route: its regex, endpoint, and each argument's converter.
_Pattern = tuple[re.Pattern[str], str, dict[str, BaseConverter]]
_ARGUMENT = re.compile(r"<(?:(\w+):)?(\w+)>")


def _group(converters: dict[str, BaseConverter], argument: re.Match[str]) -> str:
    """Return the regex group of one route argument: its converter's regex, named."""
    return f"(?P<{argument[2]}>{converters[argument[2]].regex})"


def _method_patterns(routes: Map) -> dict[str, list[_Pattern]]:
    """Return each method's rules of a route table as regexes, fixed paths first.

    werkzeug's matcher takes a fifth of an answer's own CPU; the table's rules (fixed
    parts and arguments whose converters take no options) compile to one regex each,
    with each argument's converter's regex. `routes.match` still answers what these do
    not: 404, and 405 with Allow (a test checks the two agree).
    """
    patterns: dict[str, list[_Pattern]] = {}
    for rule in sorted(routes.iter_rules(), key=lambda r: "<" in r.rule.rsplit("/", 1)[-1]):
        converters = {name: routes.converters[kind or "default"](routes)
                      for kind, name in _ARGUMENT.findall(rule.rule)}
        if set(converters) != set(rule.arguments):
            raise ValueError(f"route {rule.rule}: only arguments without options compile")
        regex = re.compile("^" + _ARGUMENT.sub(partial(_group, converters), rule.rule) + "$")
        for method in rule.methods or ():
            patterns.setdefault(method, []).append((regex, str(rule.endpoint), converters))
    return patterns


_PATTERNS = _method_patterns(ROUTES)


def _body(environ: dict[str, Any], limit: int) -> bytes:
    """Return a request's body, refusing one over `limit` (413) as werkzeug would."""
    length = environ.get("CONTENT_LENGTH") or ""
    if length.isdigit() and int(length) <= limit:
        return bytes(environ["wsgi.input"].read(int(length)))
    # Chunked, or larger than this route takes: werkzeug's stream applies the limit.
    return bytes(get_input_stream(environ, max_content_length=limit).read())


class ParticipantApi:
    """The WSGI app of the participant requests (what applies to them: module docstring)."""

    def __init__(self, app: Flask) -> None:
        self.app = app
        self.engine: Engine = autocommit_engine(app.config["DATABASE_URL"])
        self.routes = ROUTES.bind("localhost")
        self._headers: dict[bool, list[tuple[str, str]]] = {}

    @contextmanager
    def database(self) -> Iterator[store.Db]:
        """Yield a connection of the pool, in autocommit, for one request."""
        engine = self.engine
        pooled = engine.raw_connection()  # the pool's checkout: idle ping, recycling
        driver: Any = pooled.driver_connection
        # One cursor per pooled connection, kept with it: a request opens none.
        kept = pooled.info.get(_CURSOR)
        if kept is None or kept[0] is not driver:
            kept = pooled.info[_CURSOR] = (driver, driver.cursor())
        db = store.Db(driver, engine.dialect, cursor=kept[1])
        try:
            yield db
        except Exception as exc:
            if engine.dialect.is_disconnect(exc, pooled.dbapi_connection, None):  # type: ignore[arg-type]
                # As SQLAlchemy does on a lost connection: this one is dropped, and so are
                # the others of the pool, which a database restart has broken too.
                pooled.invalidate(exc)
                engine.dispose(close=False)
            raise
        finally:
            db.close()
            pooled.close()

    def handle(self, endpoint: str, environ: dict[str, Any], data: bytes,
               args: Mapping[str, Any]) -> Reply:
        """Run a route's handler; answer afresh when a concurrent request moved the state on."""
        with self.database() as db:
            for _ in range(ATTEMPTS):
                try:
                    return HANDLERS[endpoint](Exchange(self, environ, data, db), **args)
                except store.Conflict:
                    continue
        raise OutOfOrder("the participant's progress kept changing while this request was "
                         "answered; send it again")

    def route(self, path: str, method: str) -> tuple[str, Mapping[str, Any]]:
        """Return the endpoint and arguments of a request (404 or 405 if none fits)."""
        for regex, endpoint, converters in _PATTERNS.get(method, ()):
            match = regex.match(path)
            if match is not None:
                return endpoint, {name: converters[name].to_python(value)
                                  for name, value in match.groupdict().items()}
        return self.routes.match(path, method)

    def body_limit(self, endpoint: str) -> int:
        """Return the byte limit of a route's request body."""
        config = self.app.config
        return int(config.get(BODY_LIMITS.get(endpoint, "")) or config["MAX_CONTENT_LENGTH"])

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]
                 ) -> Iterable[bytes]:
        """Serve one participant request: route, body limit, handler, errors, headers."""
        method = environ.get("REQUEST_METHOD", "GET")
        headers: list[tuple[str, str]] = []
        limit = None
        try:
            if method == "OPTIONS":
                return self._options(environ, start_response)
            endpoint, args = self.route(environ.get("PATH_INFO", ""), method)
            limit = self.body_limit(endpoint)
            data = _body(environ, limit) if method == "POST" else b""
            payload, status = self.handle(endpoint, environ, data, args)
        except Exception as exc:  # noqa: BLE001 - every failure gets its JSON reply
            if not isinstance(exc, ApiError | StudyFlowError | HTTPException):
                if self.app.testing or self.app.config.get("PROPAGATE_EXCEPTIONS"):
                    raise
                self.app.logger.exception("participant request %s %s failed", method,
                                          environ.get("PATH_INFO"))
            payload, status, headers = error_reply(exc, limit)
        body = _encode(payload)
        return self._send(environ, start_response, status, body, headers)

    def _options(self, environ: dict[str, Any], start_response: Callable[..., Any]
                 ) -> Iterable[bytes]:
        """Answer OPTIONS with the methods the path allows (404 for an unknown path)."""
        allowed = self.routes.allowed_methods(environ.get("PATH_INFO", ""))
        if not allowed:
            payload, status, _ = error_reply(NotFound("no such participant request"), None)
            return self._send(environ, start_response, status, _encode(payload), [])
        allow = ("Allow", ", ".join(sorted({*allowed, "OPTIONS"})))
        return self._send(environ, start_response, 200, b"", [allow])

    def _send(self, environ: dict[str, Any], start_response: Callable[..., Any], status: int,
              body: bytes, extra: list[tuple[str, str]]) -> Iterable[bytes]:
        """Start the response with its headers; a HEAD request gets no body."""
        secure = environ.get("wsgi.url_scheme") == "https"
        if secure not in self._headers:
            self._headers[secure] = security_headers(self.app.config, secure)
        headers = [("Content-Type", "application/json"), ("Content-Length", str(len(body))),
                   *extra, *self._headers[secure]]
        start_response(f"{status} {HTTP_STATUS_CODES.get(status, '')}", headers)
        return [b""] if environ.get("REQUEST_METHOD") == "HEAD" else [body]


def mount(app: Flask) -> None:
    """Serve MOUNT with ParticipantApi in front of the Flask app; let url_for build its URLs."""
    app.wsgi_app = DispatcherMiddleware(  # type: ignore[method-assign]
        app.wsgi_app, {MOUNT: ParticipantApi(app)})
    app.url_map.converters.update(ROUTES.converters)
    for rule in ROUTES.iter_rules():
        # Build-only: templates name the participant API's URLs, Flask never matches them.
        app.url_map.add(Rule(MOUNT + rule.rule, endpoint=f"api.{rule.endpoint}",
                             methods=rule.methods, build_only=True))

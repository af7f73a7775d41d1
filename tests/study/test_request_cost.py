"""The cheaper request paths keep every guarantee: counts, first serving, cache, migration."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime

import pytest
from alembic import command
from sqlalchemy import event, inspect, select, text

from analysis.bots import Walker, flask_transport, run, study_stimuli
from study.db import alembic_config, get_engine, session_factory, upgrade
from study.models import Participant, Response, Study, utcnow
from study.participant import store
from study.participant.store import Db, mark_served

API = "/api/v1"


class Rating:
    """Answers of a walker (analysis.bots) that rates every clip `rating`."""

    def __init__(self, rating: int = 1) -> None:
        self.rating = rating

    def demographics(self):
        return {"age": 30, "gender": "male"}

    def answer(self, trial):
        return {"rating": self.rating, "rt_ms": 800}

    def post(self):
        return {"comments": ""}


def start(client, slug):
    """Join, consent and give demographics (and instructions, if any); return the token."""
    walker = run(Walker(slug, Rating(), simulated=False), flask_transport(client), until="ready")
    assert not walker.refusals and walker.state == "trials", walker.refusals
    return walker.token


def answer_next(client, token, rating):
    """Answer the next trial as the page does, once its clip has played; return its index."""
    walker = run(Walker("", Rating(rating), token=token, max_answers=1),
                 flask_transport(client))
    assert not walker.refusals and len(walker.acked) == 1, walker.refusals
    return next(iter(walker.acked))


def watch(trial):
    """Wait until the server accepts an answer to a served trial (the clip has played)."""
    time.sleep(trial.get("answerable_in_ms", 0) / 1000)


def shown(trial):
    """Return a trial body without its countdown, which changes from one serving to the next."""
    return {k: v for k, v in trial.items() if k != "answerable_in_ms"}


@contextmanager
def sent(url: str) -> Iterator[list[str]]:
    """Collect the statements sent while the block runs: SQLAlchemy's and store.Db's.

    SQLite's BEGIN (sent as a statement, see study.db and store.Db.atomic) is left out.
    """
    seen: list[str] = []

    def record(_conn, _cursor, statement, *_args) -> None:
        seen.append(statement)

    run = Db.run

    def run_recorded(db, statement, values):
        record(None, None, statement.text)
        return run(db, statement, values)

    engine = get_engine(url)
    event.listen(engine, "before_cursor_execute", record)
    Db.run = run_recorded  # type: ignore[method-assign]
    try:
        yield seen
    finally:
        Db.run = run  # type: ignore[method-assign]
        event.remove(engine, "before_cursor_execute", record)


@contextmanager
def writes(url: str) -> Iterator[list[str]]:
    """Collect the INSERT/UPDATE/DELETE/WITH statements sent while the block runs."""
    with sent(url) as seen:
        writing: list[str] = []
        yield writing
    writing.extend(s for s in seen if s.lstrip().split(None, 1)[0].upper()
                   in ("INSERT", "UPDATE", "DELETE", "WITH"))


def person(url: str, token: str) -> Participant:
    """Read a participant row afresh."""
    with session_factory(url)() as session:
        return session.scalars(select(Participant).where(Participant.token == token)).one()


def test_next_writes_only_when_a_trial_is_first_served(client, db_url, new_study, rating_manifest):
    token = start(client, new_study("rating", rating_manifest))
    with writes(db_url) as first:
        trial = client.get(f"{API}/participants/{token}/trials/next").get_json()
    served = person(db_url, token)
    assert trial["index"] == 0 and len(first) == 1
    assert served.served_index == 0 and served.served_at is not None
    with writes(db_url) as again:
        repeat = client.get(f"{API}/participants/{token}/trials/next").get_json()
    assert shown(repeat) == shown(trial)
    assert again == [] and person(db_url, token).served_at == served.served_at
    watch(repeat)
    r = client.post(f"{API}/participants/{token}/trials/0", json={"rating": 2, "rt_ms": 800})
    assert r.status_code == 201 and r.get_json()["next_index"] == 1
    assert client.get(f"{API}/participants/{token}/trials/next").get_json()["index"] == 1
    with session_factory(db_url)() as session:
        stored = session.scalars(select(Response)).one()
    assert stored.served_at == served.served_at
    assert person(db_url, token).served_index == 1


def test_a_stale_serving_stamp_is_dropped(client, db_url, new_study, rating_manifest):
    token = start(client, new_study("rating", rating_manifest))
    assert answer_next(client, token, 1) == 0
    before = person(db_url, token)
    # A trials/next that read index 0 just before the answer committed must not stamp it.
    with session_factory(db_url)() as session, session.begin():
        mark_served(Db.of(session), before.id, 0, utcnow())
    after = person(db_url, token)
    assert (after.served_index, after.served_at) == (before.served_index, before.served_at)


def test_answered_count_follows_stored_answers_only(client, db_url, new_study, rating_manifest):
    token = start(client, new_study("rating", rating_manifest))
    base = f"{API}/participants/{token}/trials"
    assert answer_next(client, token, 3) == 0
    assert answer_next(client, token, -1) == 1
    assert client.post(f"{base}/1", json={"rating": -1}).status_code == 200  # replay
    r = client.post(f"{base}/0", json={"rating": 0})  # conflicting replay
    assert r.status_code == 409 and r.get_json()["expected_index"] == 2
    r = client.post(f"{base}/5", json={"rating": 0})  # out of order
    assert r.status_code == 409 and r.get_json()["expected_index"] == 2
    assert client.post(f"{base}/2", json={"rating": 9}).status_code == 422
    with session_factory(db_url)() as session:
        indexes = list(session.scalars(select(Response.trial_index).order_by("trial_index")))
    assert indexes == [0, 1] and person(db_url, token).answered == 2
    assert client.get(f"{API}/participants/{token}").get_json()["next_index"] == 2


def test_a_recreated_study_serves_its_own_clips(
    client, db_url, new_study, rating_manifest, small_recognition_manifest
):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    assert client.get(f"{API}/participants/{token}/trials/next").get_json()["kind"] == "rating"
    with session_factory(db_url)() as session, session.begin():
        session.delete(session.scalars(select(Study)).one())
    assert client.get(f"{API}/participants/{token}/trials/next").status_code == 404
    # Same slug, and on SQLite the same id: the cache must not hand out the old design.
    new_study("recognition", small_recognition_manifest, slug)
    fresh = start(client, slug)
    trial = client.get(f"{API}/participants/{fresh}/trials/next").get_json()
    names = study_stimuli(db_url, slug)  # blind studies name clips opaquely
    assert trial["kind"] == "recognition"
    assert names.get(trial["clip_id"], trial["clip_id"]).startswith("recognition")
    assert client.get(trial["clip_url"]).status_code == 200


def _seed_at_0001(url: str) -> None:
    """Store one study, two participants and three answers with the 0001 schema."""
    now = datetime(2026, 12, 1, tzinfo=UTC)
    with get_engine(url).begin() as conn:
        conn.execute(text(
            "INSERT INTO studies (id, slug, kind, title, state, manifest_path, clips, "
            "familiarisation, rows, trial_count, lease_minutes, plausible, consent_text, "
            "post_prompts, created_at) VALUES (1, 's', 'rating', 't', 'open', 'm', '[]', '[]', "
            "1, 3, 60, false, 'c', '[]', :now)"), {"now": now})
        for pid, answers in ((1, 3), (2, 0)):
            conn.execute(text(
                "INSERT INTO participants (id, study_id, token, row, state, completion_code, "
                "joined_at, lease_expires_at) VALUES (:id, 1, :tok, 0, 'trials', 'C', :now, :now)"
            ), {"id": pid, "tok": f"tok{pid}", "now": now})
            for index in range(answers):
                conn.execute(text(
                    "INSERT INTO responses (participant_id, trial_index, clip_id, kind, "
                    "shown_property, replays, playback_errors, answered_at) "
                    "VALUES (:pid, :i, 'c', 'rating', 'hot', 0, 0, :now)"
                ), {"pid": pid, "i": index, "now": now})


def test_migration_0002_backfills_and_downgrades(db_url):
    config = alembic_config(db_url)
    command.downgrade(config, "0001")
    try:
        _seed_at_0001(db_url)
        # Up to 0002 only: later revisions fold `answered` into the progress index.
        upgrade(db_url, "0002")
        with get_engine(db_url).connect() as conn:
            counts = dict(conn.execute(text("SELECT token, answered FROM participants")).all())
        assert counts == {"tok1": 3, "tok2": 0}
        command.downgrade(config, "0001")
        columns = {c["name"] for c in inspect(get_engine(db_url)).get_columns("participants")}
        assert "answered" not in columns and "served_index" in columns
        with get_engine(db_url).connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM responses")).scalar_one() == 3
    finally:
        upgrade(db_url)


# --- the Core paths, the fast path and the connection ping --------------------------------


@contextmanager
def statements(url: str) -> Iterator[list[str]]:
    """Collect the first words (upper case) of the statements sent while the block runs."""
    with sent(url) as seen:
        words: list[str] = []
        yield words
    words.extend(w for w in (s.lstrip().split(None, 1)[0].upper() for s in seen) if w != "BEGIN")


def test_each_participant_step_is_one_write(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    postgres = db_url.startswith("postgresql")
    with statements(db_url) as join:
        token = client.post(f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    assert join.count("INSERT") == 1 and "UPDATE" not in join
    base = f"{API}/participants/{token}"
    with statements(db_url) as state:
        assert client.get(base).get_json()["state"] == "consent"
    assert not {"INSERT", "UPDATE", "WITH"} & set(state)
    for step, body in (("consent", {"agree": True}), ("demographics",
                       {"age": 30, "gender": "male"}), ("instructions", {})):
        with statements(db_url) as sent:
            assert client.post(f"{base}/{step}", json=body).status_code == 200
        assert sent.count("UPDATE") == 1 and "INSERT" not in sent, (step, sent)
    trial = client.get(f"{base}/trials/next").get_json()
    watch(trial)
    with statements(db_url) as answer:
        r = client.post(f"{base}/trials/0", json={"rating": 1, "rt_ms": 700})
    assert r.status_code == 201 and r.get_json()["next_trial"]["index"] == 1
    # One read; on PostgreSQL the answer and the progress are one statement, on SQLite
    # two in one transaction.
    assert answer == (["SELECT", "WITH"] if postgres else ["SELECT", "UPDATE", "INSERT"])
    with session_factory(db_url)() as session:
        stored = session.scalars(select(Response)).one()
        person = session.scalars(select(Participant).where(Participant.token == token)).one()
    assert (stored.trial_index, stored.rating, stored.rt_ms) == (0, 1, 700)
    assert stored.plausible is None and stored.chosen is None
    assert person.progress == 4 and person.served_index == 1 and person.age == 30


def _walk(client, slug: str) -> tuple[list[tuple[str, int, object]], set[tuple[str, str]]]:
    """Drive one session with good and refused requests; return its replies and headers."""
    varying = {"token", "completion_code", "clip_id", "clip_url", "poster_url",
               "next_clip_url", "answerable_in_ms", "retry_after_ms"}

    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items() if k not in varying}
        return value

    replies: list[tuple[str, int, object]] = []
    headers: set[tuple[str, str]] = set()

    def send(name, method, path, **kw):
        r = client.open(path, method=method, **kw)
        replies.append((name, r.status_code, plain(r.get_json(silent=True))))
        # The join's rate-limit reset is a clock time: the two runs may straddle a second.
        headers.update((k, v) for k, v in r.headers.items()
                       if k.lower() not in ("content-length", "vary", "set-cookie", "date",
                                            "x-ratelimit-reset"))
        return r

    token = send("join", "POST", f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    base = f"{API}/participants/{token}"
    send("state", "GET", base)
    send("early demographics", "POST", f"{base}/demographics", json={"age": 30, "gender": "x"})
    send("consent", "POST", f"{base}/consent", json={"agree": True})
    send("not json", "POST", f"{base}/demographics", data="age=30",
         content_type="application/x-www-form-urlencoded")
    send("broken json", "POST", f"{base}/demographics", data="{", content_type="application/json")
    send("bad age", "POST", f"{base}/demographics", json={"age": "old", "gender": "male"})
    send("demographics", "POST", f"{base}/demographics", json={"age": 30, "gender": "male"})
    send("instructions", "POST", f"{base}/instructions", json={})
    send("too early", "POST", f"{base}/trials/0", json={"rating": 1})
    trial = send("next", "GET", f"{base}/trials/next").get_json()
    send("bad index", "POST", f"{base}/trials/x", json={"rating": 1})
    send("out of order", "POST", f"{base}/trials/3", json={"rating": 1})
    send("bad rating", "POST", f"{base}/trials/0", json={"rating": 9})
    watch(trial)
    send("answer", "POST", f"{base}/trials/0", json={"rating": 2, "rt_ms": 800})
    send("replay", "POST", f"{base}/trials/0", json={"rating": 2, "rt_ms": 800})
    send("changed replay", "POST", f"{base}/trials/0", json={"rating": -2})
    send("post too soon", "POST", f"{base}/post", json={"comments": ""})
    send("wrong method", "PUT", f"{base}/trials/1", json={"rating": 1})
    send("too large", "POST", f"{base}/trials/1", data=b'{"rating": 1, "x": "' + b"a" * 20000
         + b'"}', content_type="application/json")
    send("unknown token", "POST", f"{API}/participants/nobody/trials/0", json={"rating": 1})
    send("unknown state", "GET", f"{API}/participants/nobody")
    return replies, headers


def test_one_route_table_serves_every_participant_request(client, db_url, new_study,
                                                          rating_manifest):
    from werkzeug.routing import Rule

    from study.participant.api import HANDLERS, MOUNT, ROUTES

    app = client.application
    flask_rules = [r for r in app.url_map.iter_rules() if r.rule.startswith(MOUNT)]
    # Flask holds only build-only copies (for url_for), one per participant rule.
    assert flask_rules and all(r.build_only for r in flask_rules)
    assert {r.rule for r in flask_rules} == {MOUNT + r.rule for r in ROUTES.iter_rules()}
    assert {r.endpoint for r in ROUTES.iter_rules()} == set(HANDLERS)
    flask_only = {"/api/v1/openapi.json", "/api/v1/studies/<slug>",
                  "/api/v1/studies/<slug>/participants", "/api/v1/studies/<slug>/openapi.json"}
    served_by_flask = {r.rule for r in app.url_map.iter_rules()
                       if r.rule.startswith("/api/") and not r.build_only}
    assert served_by_flask <= flask_only, served_by_flask - flask_only
    # Every participant operation of the OpenAPI document is one of the table's routes.
    doc = client.get(f"{API}/openapi.json").get_json()
    adapter = ROUTES.bind("localhost")
    for path, item in doc["paths"].items():
        if not path.startswith(MOUNT):
            assert Rule(path.replace("{", "<").replace("}", ">")).rule in flask_only, path
            continue
        concrete = path.removeprefix(MOUNT).replace("{token}", "t").replace("{index}", "0")
        for method in item:
            assert adapter.match(concrete, method.upper())[0] in HANDLERS, (path, method)
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    # A Flask request hook never runs for a participant request: it is not Flask's.
    seen = []
    app.before_request_funcs.setdefault(None, []).append(lambda: seen.append(1))
    assert client.get(f"{API}/participants/{token}").status_code == 200 and seen == []
    assert client.get("/healthz").status_code == 200 and seen == [1]


def test_the_participant_row_types_every_column_of_the_table(db_url, client, new_study,
                                                            rating_manifest):
    import typing

    from study.db import write_engine
    from study.participant import store

    hints = typing.get_type_hints(store.ParticipantRow)
    columns = {c.name: c for c in store.PARTICIPANTS.c if c.name not in store.UNREAD}
    assert {c.name for c in store.PARTICIPANTS.c} > store.UNREAD
    assert set(columns) <= set(hints), set(columns) - set(hints)
    assert set(hints) - set(columns) == {"state", "answered"}
    token = start(client, new_study("rating", rating_manifest))
    with write_engine(db_url).begin() as connection:
        row = store.read(Db.of(connection), token)
    orm = person(db_url, token)
    for name, column in columns.items():
        value = getattr(row, name)
        # The same value the ORM hands back, of the column's declared Python type.
        assert value == getattr(orm, name), name
        assert value is None or isinstance(value, column.type.python_type), name
    assert (row.state, row.answered) == ("trials", 0)
    assert row.served_at is None and row.lease_expires_at.tzinfo is not None


def test_the_compiled_routes_match_as_the_route_table_does(app):
    import pytest
    from werkzeug.exceptions import HTTPException

    from study.participant.api import ROUTES, ParticipantApi

    api, table = ParticipantApi(app), ROUTES.bind("localhost")
    paths = ["/tok", "/tok/", "/tok/consent", "/tok/demographics", "/tok/instructions",
             "/tok/trials/next", "/tok/trials/7", "/tok/trials/x", "/tok/trials/", "/tok/post",
             "/tok/post/x", "/a/b/c/d", "", "/", "/tok/trials/next/x"]
    for path in paths:
        for method in ("GET", "HEAD", "POST", "PUT", "DELETE"):
            try:
                expected = table.match(path, method)
            except HTTPException as exc:
                with pytest.raises(type(exc)):
                    api.route(path, method)
                continue
            assert api.route(path, method) == expected, (path, method)


def test_participant_replies_carry_the_apps_headers_and_allow(client, new_study,
                                                              rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    base = f"{API}/participants/{token}"
    flask_reply = client.get("/healthz")

    def security(r):
        return {k: v for k, v in r.headers.items()
                if k not in ("Content-Type", "Content-Length", "Allow", "Vary")}

    state = client.get(base)
    assert security(state) == security(flask_reply)
    assert "Content-Security-Policy" in security(state)
    wrong = client.put(f"{base}/trials/1", json={"rating": 1})
    assert wrong.status_code == 405 and wrong.headers["Allow"] == "POST"
    assert wrong.get_json()["error"] and security(wrong) == security(flask_reply)
    assert client.delete(base).headers["Allow"] == "GET, HEAD"
    options = client.options(base)
    assert options.status_code == 200 and options.headers["Allow"] == "GET, HEAD, OPTIONS"
    head = client.head(base)
    assert head.status_code == 200 and head.data == b""
    assert client.get(f"{API}/participants/{token}/nowhere").status_code == 404
    assert client.options(f"{API}/participants/{token}/nowhere").status_code == 404


def test_a_session_walks_with_every_refusal_named(client, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    replies, headers = _walk(client, slug)
    statuses = {name: status for name, status, _ in replies}
    assert statuses["answer"] == 201 and statuses["replay"] == 200
    assert statuses["changed replay"] == 409 and statuses["too early"] == 409
    assert statuses["not json"] == 415 and statuses["broken json"] == 400
    assert statuses["too large"] == 413 and statuses["wrong method"] == 405
    assert statuses["unknown token"] == 404 and statuses["unknown state"] == 404
    assert all(isinstance(body, dict) and (status < 400 or body["error"])
               for _name, status, body in replies)
    assert ("Content-Security-Policy", make_app_csp(db_url)) in headers


def make_app_csp(url: str) -> str:
    """Return the CSP header an app over `url` sends."""
    from tests.study.conftest import make_app

    return str(make_app(url).config["CSP"])


def test_a_dead_pooled_connection_is_replaced_after_idling(
    app_for, db_url, new_study, rating_manifest, monkeypatch, request
):
    if not db_url.startswith("postgresql"):
        pytest.skip("SQLite has no server connection to lose")
    import study.db

    # The engine is shared per URL in this process: later tests must not get the dead
    # connections this one leaves in its pool.
    request.addfinalizer(lambda: study.db.dispose_engine(db_url))

    client = app_for(db_url).test_client()
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)

    def kill_pooled_connections() -> None:
        from sqlalchemy import create_engine

        admin = create_engine(db_url, poolclass=__import__("sqlalchemy.pool").pool.NullPool)
        with admin.connect() as conn:
            conn.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                              "WHERE datname = current_database() AND pid <> pg_backend_pid()"))
            conn.commit()
        admin.dispose()

    # In steady use (idle less than the threshold) there is no ping, so a connection the
    # server dropped fails the request, before anything was written.
    monkeypatch.setattr(study.db, "PING_AFTER_IDLE_S", 3600.0)
    kill_pooled_connections()
    failed = False
    try:
        client.get(f"{API}/participants/{token}")
    except Exception:  # noqa: BLE001 - TESTING propagates the driver's error
        failed = True
    assert failed
    # Idle past the threshold, a pooled connection is pinged first and replaced if dead.
    assert client.get(f"{API}/participants/{token}").status_code == 200  # pool refilled
    monkeypatch.setattr(study.db, "PING_AFTER_IDLE_S", 0.0)
    kill_pooled_connections()
    for _ in range(3):
        assert client.get(f"{API}/participants/{token}").status_code == 200
    assert client.get(f"{API}/participants/{token}/trials/next").status_code == 200


def test_a_write_decided_on_a_stale_read_changes_nothing_and_is_answered_afresh(
    client, db_url, new_study, rating_manifest, monkeypatch
):
    from study.db import autocommit_engine
    from study.participant import service

    token = start(client, new_study("rating", rating_manifest))
    base = f"{API}/participants/{token}/trials"
    watch(client.get(f"{base}/next").get_json())
    body = {"rating": 2, "rt_ms": 800}
    pooled = autocommit_engine(db_url).raw_connection()
    try:
        db = Db(pooled.driver_connection, autocommit_engine(db_url).dialect)
        stale = store.read(db, token)  # read, then overtaken by a concurrent answer
        assert client.post(f"{base}/0", json=body).status_code == 201
        with pytest.raises(store.Conflict):
            service.answer(db, stale, 0, dict(body))
        with pytest.raises(store.Conflict):
            store.write(db, stale, {"progress": stale.progress + 5})
        db.close()
    finally:
        pooled.close()
    with session_factory(db_url)() as session:
        assert session.scalars(select(Response.trial_index)).all() == [0]
    assert person(db_url, token).answered == 1
    # Through the API: the request's first read is the stale one; its write changes
    # nothing, and the request read afresh is a replay of the stored answer.
    reads = []

    def first_stale(db, token):
        reads.append(token)
        return stale if len(reads) == 1 else real_read(db, token)

    real_read = store.read
    monkeypatch.setattr(store, "read", first_stale)
    r = client.post(f"{base}/0", json=body)
    assert r.status_code == 200 and r.get_json()["next_index"] == 1 and len(reads) == 2
    with session_factory(db_url)() as session:
        assert session.scalars(select(Response.trial_index)).all() == [0]

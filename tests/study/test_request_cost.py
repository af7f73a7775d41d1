"""The cheaper request paths keep every guarantee: counts, first serving, cache, migration."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime

from alembic import command
from sqlalchemy import event, inspect, select, text

from analysis.bots import Walker, flask_transport, run, study_stimuli
from study.db import alembic_config, get_engine, session_factory, upgrade
from study.models import Participant, Response, Study
from study.service import mark_served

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
def writes(url: str) -> Iterator[list[str]]:
    """Collect the INSERT/UPDATE/DELETE statements sent while the block runs."""
    seen: list[str] = []

    def record(_conn, _cursor, statement, *_args) -> None:
        if statement.lstrip().split(None, 1)[0].upper() in ("INSERT", "UPDATE", "DELETE"):
            seen.append(statement)

    engine = get_engine(url)
    event.listen(engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", record)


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
        mark_served(session, before.id, 0)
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

"""Migration 0003: older studies get a stimulus key and the default policy; nothing is lost."""

from __future__ import annotations

import json

from alembic import command
from sqlalchemy import Connection, inspect, text

from study.db import alembic_config, get_engine, upgrade
from study.studies import EXCLUSION_DEFAULTS


def _insert_study(conn: Connection, slug: str, now: str, trial_count: int = 1,
                  catch_trials: bool = False) -> int:
    """Insert a rating study as the schemas before 0004 hold it (with catch_trials from 0003)."""
    columns = ", catch_trials" if catch_trials else ""
    values = ", 0" if catch_trials else ""
    conn.execute(text(
        "INSERT INTO studies (slug, kind, title, state, manifest_path, clips, "
        "familiarisation, rows, trial_count, lease_minutes, plausible, consent_text, "
        f"post_prompts, created_at{columns}) VALUES (:slug, 'rating', 't', 'open', 'm', '[]', "
        f"'[]', 1, :trials, 60, false, 'c', '[]', :now{values})"
    ), {"slug": slug, "trials": trial_count, "now": now})
    return int(conn.execute(text("SELECT id FROM studies WHERE slug = :slug"),
                            {"slug": slug}).scalar_one())


def _insert_participant(conn: Connection, sid: int, token: str, state: str, answered: int,
                        now: str) -> None:
    """Insert a participant with the state and answered columns of the schemas before 0004."""
    conn.execute(text(
        "INSERT INTO participants (study_id, token, row, state, completion_code, "
        "joined_at, lease_expires_at, answered) VALUES (:sid, :tok, 0, :state, 'C', "
        ":now, :now, :answered)"
    ), {"sid": sid, "tok": token, "state": state, "now": now, "answered": answered})


def _seed_study_at_0002(url: str) -> None:
    """Insert two studies, a participant and an answer with the 0002 schema."""
    now = "2026-12-01 10:00:00"
    with get_engine(url).begin() as conn:
        sid = _insert_study(conn, "old-a", now)
        _insert_study(conn, "old-b", now)
        _insert_participant(conn, sid, "tok", "trials", 1, now)
        pid = conn.execute(text("SELECT id FROM participants")).scalar_one()
        conn.execute(text(
            "INSERT INTO responses (participant_id, trial_index, clip_id, kind, shown_property, "
            "replays, playback_errors, answered_at) VALUES (:pid, 0, 'c', 'rating', 'hot', 0, "
            "0, :now)"
        ), {"pid": pid, "now": now})


def test_migration_0003_fills_keys_and_policy_and_downgrades(db_url):
    config = alembic_config(db_url)
    command.downgrade(config, "0002")
    try:
        _seed_study_at_0002(db_url)
        upgrade(db_url)
        with get_engine(db_url).connect() as conn:
            studies = conn.execute(text(
                "SELECT stimulus_key, exclusion_policy, catch_trials FROM studies ORDER BY slug"
            )).all()
            simulated = conn.execute(text("SELECT simulated FROM participants")).scalar_one()
            expected = conn.execute(text("SELECT catch_expected FROM responses")).scalar_one()
        keys = [key for key, _policy, _catch in studies]
        assert all(len(key) == 64 for key in keys) and keys[0] != keys[1]
        for _key, policy, catch in studies:
            stored = json.loads(policy) if isinstance(policy, str) else policy
            assert stored == EXCLUSION_DEFAULTS and catch == 0
        assert not simulated and expected is None
        command.downgrade(config, "0002")
        engine = get_engine(db_url)
        assert "simulated" not in {c["name"] for c in inspect(engine).get_columns("participants")}
        assert "stimulus_key" not in {c["name"] for c in inspect(engine).get_columns("studies")}
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM responses")).scalar_one() == 1
    finally:
        upgrade(db_url)


def test_migration_0004_derives_progress_and_downgrades(db_url):
    config = alembic_config(db_url)
    command.downgrade(config, "0003")
    people = [("consent", 0), ("demographics", 0), ("trials", 0), ("trials", 2), ("post", 6),
              ("done", 6)]
    try:
        now = "2026-12-01 10:00:00"
        with get_engine(db_url).begin() as conn:
            sid = _insert_study(conn, "s", now, trial_count=6, catch_trials=True)
            for i, (state, answered) in enumerate(people):
                _insert_participant(conn, sid, f"t{i}", state, answered, now)
        upgrade(db_url)
        with get_engine(db_url).connect() as conn:
            got = conn.execute(text("SELECT progress FROM participants ORDER BY token")).all()
        # consent 0, demographics 1, instructions 2 (nothing answered yet), trial 2 -> 5,
        # post 3 + 6, done 4 + 6.
        assert [p for (p,) in got] == [0, 1, 2, 5, 9, 10]
        columns = {c["name"] for c in inspect(get_engine(db_url)).get_columns("participants")}
        assert "progress" in columns and not {"state", "answered"} & columns
        command.downgrade(config, "0003")
        with get_engine(db_url).connect() as conn:
            back = conn.execute(text(
                "SELECT state, answered FROM participants ORDER BY token")).all()
        # The instructions step had no state of its own before: it reads as trials again.
        assert [tuple(row) for row in back] == people
    finally:
        upgrade(db_url)


def test_state_and_answered_are_read_off_the_progress_index():
    from study import progress as steps
    from study.models import Participant, Study, utcnow

    study = Study(trial_count=6)
    seen = []
    for index in range(steps.done_step(6) + 1):
        done = index == steps.done_step(6)
        person = Participant(progress=index, study=study, finished_at=utcnow() if done else None)
        assert person.answered == steps.answered_of(index, 6)
        seen.append((person.state, person.answered))
    assert seen == [("consent", 0), ("demographics", 0), ("instructions", 0),
                    *[("trials", i) for i in range(6)], ("post", 6), ("done", 6)]

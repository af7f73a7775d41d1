"""Faults: SIGKILL the server mid-session and restart it; abandoned leases return their rows.

With 200 participants mid-session on PostgreSQL (40 on SQLite), every answer the server
acknowledged (2xx) must be stored exactly once, an answer whose reply was lost may be
stored at most once, and each participant resumes at the first trial without a stored
answer.
"""

from __future__ import annotations

import asyncio
import re
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from analysis.bots import arun

#: Participants mid-session when the server is killed, per database: every one of them
#: comes from loopback, so the server runs with the join limit raised.
PARTICIPANTS = {"postgres": 200, "sqlite": 40}
#: Answers acknowledged across all participants before the server is killed, as a share
#: of all answers: most sessions are then mid-way.
KILL_AT = 0.3
#: `propcomm serve --join-rate-limit`: all participants share one address.
JOIN_LIMIT = {"JOIN_RATE_LIMIT": "100000 per minute"}

pytestmark = pytest.mark.slow


def backends(*names: str) -> list[Any]:
    """Parametrise the `database` fixture; PostgreSQL runs also carry the postgres mark."""
    return [pytest.param(n, marks=[pytest.mark.postgres] if n == "postgres" else [], id=n)
            for n in names]


def make_study(ops: Any, env: dict[str, str], folder: Path, properties: tuple[str, ...],
               lease_minutes: int = 60) -> str:
    """Upgrade the database and create a rating study over a tiny manifest; return its slug."""
    slug = f"crash-{len(properties)}-{lease_minutes}"
    manifest = ops.write_manifest(folder / slug, "rating", properties=properties)
    ops.propcomm(env, "db", "upgrade")
    ops.propcomm(env, "study", "create", "--draft-consent", "--kind", "rating", "--slug", slug,
                 "--clips", str(manifest), "--lease-minutes", str(lease_minutes))
    return slug


def check_resume(walkers: list[Any], stored: dict[str, list[tuple[int, int]]], url: str) -> None:
    """Each stored set is a prefix holding every acknowledged answer; the API resumes there."""
    with httpx.Client(base_url=url, timeout=30) as client:
        for w in walkers:
            pairs = stored.get(w.token, [])
            indices = [i for i, _ in pairs]
            assert indices == list(range(len(pairs))), f"participant {w.number}: {indices}"
            kept = dict(pairs)
            for index, body in w.acked.items():
                assert kept.get(index) == body["rating"], f"{w.number}: lost answer {index}"
            unacknowledged = set(kept) - set(w.acked)
            assert unacknowledged <= set(w.in_flight), f"{w.number}: stored {unacknowledged}"
            for index in unacknowledged:
                assert kept[index] == w.in_flight[index]["rating"]
            state = client.get(f"/api/v1/participants/{w.token}").json()
            assert state["next_index"] == len(pairs), f"participant {w.number}: {state}"
            if len(pairs) < w.trial_count:
                shown = client.get(f"/api/v1/participants/{w.token}/trials/next").json()
                assert shown["index"] == len(pairs), f"participant {w.number}: {shown}"


async def run_until_killed(ops: Any, server: Any, walkers: list[Any], kill_after: int) -> None:
    """Join everyone, let them answer, and SIGKILL the server group mid-way."""
    async with httpx.AsyncClient(base_url=server.url, timeout=60) as client:
        await asyncio.gather(*(arun(w, client, until="ready") for w in walkers))
        assert not [w.refusals for w in walkers if w.refusals]
        for w in walkers:
            w.pace_s = ops.paced(0.05, seed=w.number)
        tasks = [asyncio.create_task(arun(w, client)) for w in walkers]
        while sum(len(w.acked) for w in walkers) < kill_after:
            assert not all(t.done() for t in tasks), "sessions ended before the kill"
            await asyncio.sleep(0.01)
        await asyncio.to_thread(server.kill)
        await asyncio.wait_for(asyncio.gather(*tasks), timeout=120)


async def run_to_the_end(ops: Any, url: str, walkers: list[Any]) -> None:
    """Let every participant continue from wherever the server says they are.

    A reply slower than the client's timeout on a loaded machine ends a walk like a lost
    connection does; the participant then simply carries on, as a person reloading would.
    """
    async def finish(client: httpx.AsyncClient, walker: Any) -> None:
        walker.pace_s = 0.0
        for _ in range(5):
            await arun(walker, client)
            if walker.finished or walker.refusals:
                return

    async with httpx.AsyncClient(base_url=url, timeout=60) as client:
        await asyncio.gather(*(finish(client, w) for w in walkers))


@pytest.mark.parametrize("server_name", ["granian", "gunicorn"])
@pytest.mark.parametrize("database", backends("postgres", "sqlite"), indirect=True)
def test_acknowledged_answers_survive_sigkill(ops: Any, ops_env: dict[str, str], database: str,
                                              serve: Any, tmp_path: Path,
                                              server_name: str) -> None:
    env = {**ops_env, "DATABASE_URL": database}
    slug = make_study(ops, env, tmp_path, ("hot", "cold", "heavy", "light"))
    server = serve(env, workers=3, server=server_name, config=JOIN_LIMIT)
    backend = "postgres" if database.startswith("postgresql") else "sqlite"
    walkers = [ops.walker(n, slug) for n in range(PARTICIPANTS[backend])]
    trials = 8  # four properties by two repetitions

    asyncio.run(run_until_killed(ops, server, walkers, int(KILL_AT * trials * len(walkers))))
    assert not [w.refusals for w in walkers if w.refusals]
    unfinished = [w for w in walkers if len(w.acked) < w.trial_count]
    assert len(unfinished) > len(walkers) // 2, "the kill came after most sessions had finished"

    acknowledged = sum(len(w.acked) for w in walkers)
    lost_replies = sum(len(w.in_flight) for w in walkers)
    server.start()
    stored_at_restart = ops.stored_answers(database, slug)
    check_resume(walkers, stored_at_restart, server.url)
    print(f"\n{database.split(':')[0]}: killed after {acknowledged} acknowledged answers with "
          f"{lost_replies} replies lost in flight ({sum(map(len, stored_at_restart.values()))} "
          f"stored); all {len(walkers)} sessions ({len(unfinished)} mid-way) resume at the "
          "first unanswered trial")

    asyncio.run(run_to_the_end(ops, server.url, walkers))
    assert not [w.refusals for w in walkers if w.refusals]
    assert all(w.finished for w in walkers)
    stored = ops.stored_answers(database, slug)
    check_resume(walkers, stored, server.url)
    for w in walkers:
        assert stored[w.token] == [(i, ops.rating_of(w, i)) for i in range(w.trial_count)]


def log_in(url: str, ops: Any, env: dict[str, str]) -> httpx.Client:
    """Create an experimenter and return a client logged in to the dashboard."""
    ops.propcomm(env, "user", "create", "lab@example.org", stdin="correct horse\n")
    client = httpx.Client(base_url=url, timeout=30)
    page = client.get("/dashboard/login").text
    token = re.search(r'name="csrf_token"[^>]*value="([^"]+)"', page)
    assert token, "no CSRF token on the login page"
    reply = client.post("/dashboard/login", data={
        "email": "lab@example.org", "password": "correct horse", "csrf_token": token.group(1)})
    assert reply.status_code == 302, reply.text
    return client


def row_progress(client: httpx.Client, slug: str) -> dict[int, tuple[int, ...]]:
    """Read the dashboard's per-row table: started, completed, active, abandoned."""
    page = client.get(f"/dashboard/studies/{slug}")
    assert page.status_code == 200
    cells = re.findall(r"<tr><td>(\d+)</td><td>(\d+)</td><td>(\d+)</td><td>(\d+)</td>"
                       r"<td>(\d+)</td></tr>", page.text)
    return {int(r[0]): tuple(int(x) for x in r[1:]) for r in cells}


def row_of(database: str, walker: Any) -> int:
    """Return the design row a walker's participant holds (the API never says it)."""
    engine = create_engine(database)
    try:
        with engine.connect() as conn:
            return int(conn.execute(text('SELECT "row" FROM participants WHERE token = :t'),
                                    {"t": walker.token}).scalar_one())
    finally:
        engine.dispose()


def lease_of(database: str, token: str) -> datetime:
    """Return when a participant's lease ends."""
    engine = create_engine(database)
    try:
        with engine.connect() as conn:
            value = conn.execute(text("SELECT lease_expires_at FROM participants "
                                      "WHERE token = :t"), {"t": token}).scalar_one()
    finally:
        engine.dispose()
    moment = value if isinstance(value, datetime) else datetime.fromisoformat(str(value))
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


async def join_and_walk(url: str, walkers: list[Any], answers: int | None = None) -> None:
    """Join walkers one after another (rows in order); each answers `answers` or all trials."""
    async with httpx.AsyncClient(base_url=url, timeout=30) as client:
        for w in walkers:
            w.max_answers = answers
            await arun(w, client)
            assert not w.refusals and not w.interrupted, w.refusals
            assert answers is None or len(w.acked) == answers


@pytest.mark.parametrize("database", backends("postgres"), indirect=True)
def test_an_abandoned_session_returns_its_row_after_the_lease(
        ops: Any, ops_env: dict[str, str], database: str, serve: Any, tmp_path: Path) -> None:
    env = {**ops_env, "DATABASE_URL": database}
    slug = make_study(ops, env, tmp_path, ("hot", "cold", "heavy", "light"), lease_minutes=1)
    server = serve(env, workers=2)  # the real `propcomm serve`; a handful of joins only
    dashboard = log_in(server.url, ops, env)
    quitter, *finishers = [ops.walker(n, slug) for n in range(4)]
    # Rows fill in order, so the quitter (last to join) takes the last row, which lets the
    # test tell "its row came back" apart from "lowest row on ties".
    asyncio.run(join_and_walk(server.url, finishers))
    assert all(w.finished for w in finishers)
    before = datetime.now(UTC)
    asyncio.run(join_and_walk(server.url, [quitter], answers=1))
    after = datetime.now(UTC)
    assert sorted(row_of(database, w) for w in [*finishers, quitter]) == [0, 1, 2, 3]
    assert row_of(database, quitter) == 3
    # The lease runs one minute from the quitter's last answer.
    lease = lease_of(database, quitter.token)
    slack = timedelta(seconds=1)
    assert before + timedelta(minutes=1) - slack <= lease <= after + timedelta(minutes=1) + slack

    # While the quitter's lease holds, every row has one participant: a newcomer gets row 0.
    early = ops.walker(10, slug)
    asyncio.run(join_and_walk(server.url, [early]))
    assert row_of(database, early) == 0 and early.finished
    assert row_progress(dashboard, slug)[3] == (1, 0, 1, 0)

    time.sleep(max(0.0, (lease - datetime.now(UTC)).total_seconds()) + 1)
    assert row_progress(dashboard, slug)[3] == (1, 0, 0, 1)
    page = dashboard.get(f"/dashboard/studies/{slug}").text
    assert page.count("(abandoned)") == 1

    # Row 3 is empty again, so the next arrival takes it rather than row 1.
    late = ops.walker(11, slug)
    asyncio.run(join_and_walk(server.url, [late], answers=0))
    assert row_of(database, late) == 3
    assert row_progress(dashboard, slug)[3] == (2, 0, 1, 1)
    dashboard.close()

"""Two server processes on one PostgreSQL database keep assignment balanced and unique."""

from __future__ import annotations

import asyncio
import itertools
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from analysis.bots import arun

pytestmark = [pytest.mark.slow, pytest.mark.postgres]

ARRIVALS = 120
NO_JOIN_LIMIT = {"JOIN_RATE_LIMIT": "1000000 per minute"}


async def arrive(ops: Any, urls: list[str], slug: str) -> list[tuple[int, str, int, int]]:
    """Join every arrival twice at once, once through each server; return what each said."""
    clients = [httpx.AsyncClient(base_url=u, timeout=60) for u in urls]
    try:
        async def one(number: int, server: int) -> tuple[int, str, int, int]:
            arrival = await arun(ops.walker(number, slug, external_id=f"arrival-{number}"),
                                 clients[server], until="joined")
            assert not arrival.refusals and not arrival.interrupted, arrival.refusals
            return number, arrival.token, arrival.row, 201 if arrival.created else 200

        # Alternate which server sees an arrival first, so both create participants.
        order = [(n, (n + k) % 2) for n in range(ARRIVALS) for k in (0, 1)]
        return list(await asyncio.gather(*(one(n, s) for n, s in order)))
    finally:
        for client in clients:
            await client.aclose()


def test_two_servers_share_one_balanced_assignment(ops: Any, ops_env: dict[str, str],
                                                   pg_database: str, serve: Any,
                                                   tmp_path: Path) -> None:
    env = {**ops_env, "DATABASE_URL": pg_database}
    manifest = ops.write_manifest(tmp_path / "clips", "rating",
                                  properties=("hot", "cold", "heavy", "light"))
    ops.propcomm(env, "db", "upgrade")
    ops.propcomm(env, "study", "create", "--kind", "rating", "--slug", "two",
                 "--clips", str(manifest))
    # The two servers docs/production.md names, side by side on one database.
    servers = [serve(env, workers=2, config=NO_JOIN_LIMIT, server=name)
               for name in ("gunicorn", "granian")]
    assert servers[0].proc and servers[1].proc and servers[0].port != servers[1].port

    replies = asyncio.run(arrive(ops, [s.url for s in servers], "two"))

    # Both replies for one arrival name the same participant, and exactly one created it.
    by_arrival = {n: list(g) for n, g in itertools.groupby(sorted(replies), key=lambda r: r[0])}
    for number, pair in by_arrival.items():
        assert len({(token, row) for _, token, row, _ in pair}) == 1, (number, pair)
        assert sorted(code for *_, code in pair) == [200, 201], (number, pair)
    created_by = Counter(s for (n, s), (*_, code) in zip(
        [(n, (n + k) % 2) for n in range(ARRIVALS) for k in (0, 1)], replies, strict=True)
        if code == 201)
    assert created_by[0] > 0 and created_by[1] > 0, created_by

    engine = create_engine(pg_database)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text(
                "SELECT p.token, p.external_id, p.row FROM participants p "
                "JOIN studies s ON s.id = p.study_id WHERE s.slug = 'two'")).all()
            design_rows = int(conn.execute(text(
                "SELECT rows FROM studies WHERE slug = 'two'")).scalar_one())
    finally:
        engine.dispose()
    assert len(rows) == ARRIVALS
    assert len({r.token for r in rows}) == ARRIVALS
    assert len({r.external_id for r in rows}) == ARRIVALS
    fill = Counter(r.row for r in rows)
    counts = [fill.get(row, 0) for row in range(design_rows)]
    assert max(counts) - min(counts) <= 1, counts

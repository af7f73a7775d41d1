"""Many simultaneous joins over real HTTP: balanced rows, no duplicate leases."""

from __future__ import annotations

from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import select

from study.db import session_factory
from study.models import Participant

pytestmark = pytest.mark.slow
JOINS = 48


def test_simultaneous_joins_fill_rows_evenly(db_url, app, live_server, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)  # 6 design rows
    server = live_server(app)
    url = f"{server.url}/api/v1/studies/{slug}/participants"
    external = [f"ext-{i % (JOINS // 2)}" if i % 3 == 0 else None for i in range(JOINS)]

    def arrive(ext: str | None) -> tuple[int, dict]:
        r = http.post(url, json={"external_id": ext} if ext else {})
        return r.status_code, r.json()

    limits = httpx.Limits(max_connections=16)
    with httpx.Client(timeout=60, limits=limits) as http, ThreadPoolExecutor(16) as pool:
        replies = list(pool.map(arrive, external))
    assert all(code in (200, 201) for code, _ in replies), replies
    # The same external id always gets the same token, even when both arrive at once.
    by_ext: dict[str, set[str]] = {}
    for ext, (_code, body) in zip(external, replies, strict=True):
        if ext:
            by_ext.setdefault(ext, set()).add(body["token"])
    assert all(len(tokens) == 1 for tokens in by_ext.values())
    distinct = len({ext for ext in external if ext}) + external.count(None)
    with session_factory(db_url)() as s:
        people = list(s.scalars(select(Participant)))
    assert len(people) == distinct == len({p.token for p in people})
    fill = Counter(p.row for p in people)
    assert max(fill.values()) - min(fill.values()) <= 1 and len(fill) == 6, fill

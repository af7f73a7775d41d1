"""Many simultaneous joins over real HTTP: balanced rows, one participant per external id."""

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
    # The same external id is admitted once, even when both arrive at once; the others
    # are told it has already started (409), with nothing handed out.
    by_ext: dict[str, list[int]] = {}
    for ext, (code, body) in zip(external, replies, strict=True):
        assert code in ((201, 409) if ext else (201,)), (ext, code, body)
        assert (code == 201) == ("token" in body), body
        if ext:
            by_ext.setdefault(ext, []).append(code)
    assert all(codes.count(201) == 1 for codes in by_ext.values()), by_ext
    distinct = len({ext for ext in external if ext}) + external.count(None)
    with session_factory(db_url)() as s:
        people = list(s.scalars(select(Participant)))
    assert len(people) == distinct == len({p.token for p in people})
    fill = Counter(p.row for p in people)
    assert max(fill.values()) - min(fill.values()) <= 1 and len(fill) == 6, fill

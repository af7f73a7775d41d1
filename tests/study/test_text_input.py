"""Free text with NUL or another control character is refused naming the field, on both
databases (PostgreSQL cannot store NUL at all), and nothing is stored."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from study.db import session_factory
from study.models import Participant

from .test_api import API, ready, start, stored

CONTROL = ["\x00", "\x07", "\x1b", "\x7f", "\x85"]


def finish_trials(client, token: str) -> None:
    """Answer every trial so the participant is at the post-study step."""
    while True:
        trial = ready(client, token)
        if trial.get("done"):
            return
        body = {"chosen": trial["choices"][0]} if trial.get("choices") else {"rating": 1}
        if trial.get("catch_expected") is not None:
            body = {"rating": int(trial["catch_expected"])}
        reply = client.post(f"{API}/participants/{token}/trials/{trial['index']}", json=body)
        assert reply.status_code == 201, reply.get_json()


@pytest.mark.parametrize("char", CONTROL)
def test_post_study_text_with_a_control_character_is_refused(client, db_url, new_study,
                                                            rating_manifest, char):
    slug = new_study("rating", rating_manifest)
    token = start(client, slug)
    finish_trials(client, token)
    before = stored(db_url)
    for body, field in [({"comments": f"fine{char}"}, "comments"),
                        ({"comments": "fine", "answers": ["ok", f"a{char}b"]}, "answers")]:
        reply = client.post(f"{API}/participants/{token}/post", json=body)
        assert reply.status_code == 422, (char, reply.get_json())
        assert reply.get_json()["field"] == field
        assert "control character" in reply.get_json()["error"]
    assert stored(db_url) == before
    # The participant can still finish with the text fixed.
    text = "fine\n\twith tab, newline and ünïcødé"
    reply = client.post(f"{API}/participants/{token}/post", json={"comments": text})
    assert reply.status_code == 200, reply.get_json()
    with session_factory(db_url)() as s:
        assert s.scalars(select(Participant.comments)).one() == text


@pytest.mark.parametrize("field", ["external_id", "study_id", "session_id", "token"])
def test_join_ids_with_a_control_character_are_refused(client, db_url, new_study,
                                                       rating_manifest, field):
    slug = new_study("rating", rating_manifest)
    before = stored(db_url)
    reply = client.post(f"{API}/studies/{slug}/participants", json={field: "P\x00-1"})
    assert (reply.status_code, reply.get_json()["field"]) == (422, field)
    assert stored(db_url) == before


def test_a_nul_in_a_path_is_a_404_not_a_server_error(client, db_url, new_study,
                                                     rating_manifest):
    slug = new_study("rating", rating_manifest)
    before = stored(db_url)
    for method, path in [("get", f"{API}/participants/a%00b"),
                         ("get", f"{API}/participants/a%00b/trials/next"),
                         ("post", f"{API}/participants/a%00b/consent"),
                         ("get", f"{API}/studies/{slug}%00"),
                         ("post", f"{API}/studies/{slug}%00/participants"),
                         ("get", f"{API}/studies/{slug}%00/openapi.json")]:
        body = ({"agree": True} if path.endswith("consent") else {}) if method == "post" else None
        reply = getattr(client, method)(path, json=body)
        assert reply.status_code == 404, (path, reply.status_code, reply.get_data(as_text=True))
    assert stored(db_url) == before

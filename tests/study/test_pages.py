"""Participant pages without a browser: the promised duration and the request limits."""

from __future__ import annotations

import json
import math

import pytest

from study import MAX_CONTENT_LENGTH, post_body_limit
from study.participant.pages import FIXED_STEPS_S, StudyDuration, plural
from study.schemas import MAX_TEXT

from .walks import Person, to_post_step

API = "/api/v1"


def at_post_step(client, slug: str) -> str:
    """Join and pass every step up to the post-study questions; return the token."""
    return to_post_step(client, slug, Person(gender="male", rating=0)).token


def test_durations_are_said_with_the_right_plural():
    assert plural(1, "minute") == "1 minute" and plural(2, "minute") == "2 minutes"
    assert plural(0, "second") == "0 seconds"
    assert StudyDuration(minutes=1, video_s=0.2, trials=1).minutes_text == "1 minute"
    assert StudyDuration(minutes=4, video_s=59.1, trials=1).video_text == "1 minute"
    assert StudyDuration(minutes=4, video_s=101.2, trials=1).video_text == "1 minute 42 seconds"
    assert StudyDuration(minutes=4, video_s=120, trials=1).video_text == "2 minutes"


def test_the_join_page_rounds_the_promise_up(client, new_study, rating_manifest):
    from .manifests import CLIP_S

    slug = new_study("rating", rating_manifest)
    page = client.get(f"/s/{slug}").get_data(as_text=True)
    trials = 6  # the conftest rating manifest's clips, one trial each
    total = (trials + 1) * CLIP_S + trials * 15 + FIXED_STEPS_S  # and one familiarisation
    assert f'data-minutes="{math.ceil(total / 60)}"' in page
    assert f"watch {trials} short videos" in page


def test_the_post_limit_fits_every_answer_at_full_length():
    # Three answers of MAX_TEXT three-byte characters, as the page's JSON.stringify sends.
    body = json.dumps({"comments": "語" * MAX_TEXT, "answers": ["語" * MAX_TEXT] * 2},
                      ensure_ascii=False)
    assert len(body.encode()) > MAX_CONTENT_LENGTH  # the old limit refused this
    assert len(body.encode()) <= post_body_limit()
    # The worst case: every prompt answered with characters JSON writes as \u00XX.
    worst = json.dumps({"comments": "\x01" * MAX_TEXT, "answers": ["\x01" * MAX_TEXT] * 10})
    assert len(worst.encode()) <= post_body_limit()


def test_long_post_answers_in_a_wide_script_are_stored(client, new_study, rating_manifest):
    from study.models import Participant

    slug = new_study("rating", rating_manifest)
    token = at_post_step(client, slug)
    texts = ["語" * MAX_TEXT, "ü" * MAX_TEXT, "重" * MAX_TEXT]
    body = json.dumps({"answers": texts[:2], "comments": texts[2]}, ensure_ascii=False)
    r = client.post(f"{API}/participants/{token}/post", data=body.encode(),
                    content_type="application/json")
    assert r.status_code == 200, r.get_json()
    with client.application.extensions["propcomm.read_sessions"]() as s:
        person = s.query(Participant).filter_by(token=token).one()
        assert person.post_answers == texts[:2] and person.comments == texts[2]


@pytest.mark.parametrize("where", ["trials/0", "post"])
def test_a_body_over_the_limit_is_refused_in_words(client, new_study, rating_manifest, where):
    slug = new_study("rating", rating_manifest)
    token = at_post_step(client, slug) if where == "post" else None
    if token is None:
        token = client.post(f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    limit = post_body_limit() if where == "post" else MAX_CONTENT_LENGTH
    body = json.dumps({"comments": "x" * limit})
    r = client.post(f"{API}/participants/{token}/{where}", data=body,
                    content_type="application/json")
    assert r.status_code == 413
    reply = r.get_json()
    assert "too large to send" in reply["error"] and "still in the form" in reply["error"]
    assert reply["field"] == "body" and reply["max_bytes"] == limit
    state = client.get(f"{API}/participants/{token}").get_json()["state"]
    assert state == ("post" if where == "post" else "consent")  # nothing stored


def test_a_post_study_limit_below_the_general_one_is_applied(
    app_for, db_url, new_study, rating_manifest
):
    # A deployment may allow less for the closing answers than for other bodies; the
    # participant API applies that limit to the post-study request, not the general one.
    client = app_for(db_url, POST_MAX_CONTENT_LENGTH=2048).test_client()
    slug = new_study("rating", rating_manifest)
    token = at_post_step(client, slug)
    body = json.dumps({"comments": "x" * 3000})
    assert len(body) < MAX_CONTENT_LENGTH
    r = client.post(f"{API}/participants/{token}/post", data=body,
                    content_type="application/json")
    assert r.status_code == 413 and r.get_json()["max_bytes"] == 2048
    assert client.get(f"{API}/participants/{token}").get_json()["state"] == "post"

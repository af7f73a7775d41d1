"""The language of participant pages: ?lang=, else the participant's, else the study's."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from contextlib import contextmanager
from urllib.parse import parse_qsl

import pytest
from sqlalchemy import event, select

from study.db import get_engine, session_factory
from study.design import PROPERTIES
from study.models import Participant, Study

from .walks import Person, walk

API = "/api/v1"


def html_lang(page: str) -> str:
    """Return the language the page declares on <html>."""
    found = re.search(r'<html lang="([^"]*)"', page)
    assert found, "no <html lang>"
    return found.group(1)


def page_text(page: str) -> dict:
    """Return the page-text block the scripts read."""
    found = re.search(r'<script type="application/json" id="page-text">(.*?)</script>', page, re.S)
    assert found, "no page-text block"
    return json.loads(found.group(1))


def join(client, slug: str, **body) -> str:
    """Join a study through the API and return the token."""
    reply = client.post(f"{API}/studies/{slug}/participants", json=body)
    assert reply.status_code in (200, 201), reply.get_json()
    return reply.get_json()["token"]


def recorded(db_url: str, token: str) -> str | None:
    """Return the language recorded for a participant."""
    with session_factory(db_url, write=False)() as s:
        return s.scalar(select(Participant.language).where(Participant.token == token))


@contextmanager
def participant_updates(db_url: str) -> Iterator[list[str]]:
    """Collect the UPDATE statements sent to the participants table meanwhile."""
    seen: list[str] = []
    engine = get_engine(db_url)

    def record(conn, cursor, statement, *args) -> None:
        if statement.lstrip().upper().startswith("UPDATE PARTICIPANTS"):
            seen.append(statement)

    event.listen(engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", record)


def test_a_japanese_study_shows_its_join_page_in_japanese(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest, language="ja")
    page = client.get(f"/s/{slug}").get_data(as_text=True)
    assert html_lang(page) == "ja"
    assert "ご関心をお寄せいただき" in page and "本ご覧いただき" in page
    assert re.search(r'<strong id="duration" data-minutes="(\d+)">\1分</strong>', page)
    assert "Thank you for your interest" not in page
    assert page_text(page)["language"] == "ja"


@pytest.mark.parametrize(
    ("query", "shown"),
    [("", "en"), ("?lang=ja", "ja"), ("?lang=JA-jp", "ja"), ("?lang=en", "en"),
     ("?lang=xx", "en"), ("?lang=", "en")],
)
def test_lang_overrides_the_study_and_an_unknown_one_falls_back(
    client, new_study, rating_manifest, query, shown
):
    slug = new_study("rating", rating_manifest)
    r = client.get(f"/s/{slug}{query}")
    assert r.status_code == 200  # an unknown ?lang= still leads into the study
    page = r.get_data(as_text=True)
    assert html_lang(page) == shown
    assert ("Thank you for your interest" in page) == (shown == "en")


def test_the_language_links_keep_the_recruiters_ids(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    page = client.get(f"/s/{slug}?PROLIFIC_PID=p-1&STUDY_ID=s-2").get_data(as_text=True)
    links = dict(re.findall(r'<a lang="(\w+)" hreflang="\w+" href="([^"]+)"', page))
    assert set(links) == {"ja"}  # the page's own language is not a link
    followed = client.get(f"/s/{slug}" + links["ja"].replace("&amp;", "&"))
    assert html_lang(followed.get_data(as_text=True)) == "ja"
    assert "PROLIFIC_PID=p-1" in links["ja"] and "STUDY_ID=s-2" in links["ja"]


def test_the_session_page_follows_the_participant_then_the_study(
    client, new_study, rating_manifest, db_url
):
    slug = new_study("rating", rating_manifest)  # an English study
    token = join(client, slug, language="ja")
    assert recorded(db_url, token) == "ja"
    # No ?lang= on the session page: the language recorded at join.
    page = client.get(f"/p/{token}").get_data(as_text=True)
    assert html_lang(page) == "ja" and "研究参加への同意" in page
    other = join(client, slug)  # joined without a language: the study's
    assert recorded(db_url, other) == "en"
    assert html_lang(client.get(f"/p/{other}").get_data(as_text=True)) == "en"


def test_a_changed_language_is_recorded_once(client, new_study, rating_manifest, db_url):
    slug = new_study("rating", rating_manifest, language="ja")
    token = join(client, slug)
    assert recorded(db_url, token) == "ja"
    with participant_updates(db_url) as updates:
        client.get(f"/p/{token}")  # the recorded language: nothing to write
    assert updates == []
    with participant_updates(db_url) as updates:
        page = client.get(f"/p/{token}?lang=en").get_data(as_text=True)
    assert html_lang(page) == "en" and len(updates) == 1
    assert recorded(db_url, token) == "en"
    with participant_updates(db_url) as updates:
        client.get(f"/p/{token}?lang=en")
        page = client.get(f"/p/{token}").get_data(as_text=True)  # now en without ?lang=
    assert updates == [] and html_lang(page) == "en"


def test_the_page_text_names_properties_in_the_page_language(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    token = join(client, slug)
    english = page_text(client.get(f"/p/{token}").get_data(as_text=True))
    japanese = page_text(client.get(f"/p/{token}?lang=ja").get_data(as_text=True))
    # Keyed by the language-neutral names the API sends; only the labels differ.
    assert set(english["labels"]) == set(japanese["labels"]) == {*PROPERTIES, "none"}
    assert english["labels"]["sticky"] == "sticky"
    assert japanese["labels"]["sticky"] == "べたべたする"
    assert japanese["video_number"] == "動画 %(number)s"
    # Plural forms by CLDR category: English has one and other, Japanese only other.
    assert set(english["characters"]) == {"one", "other"} and set(japanese["characters"]) == {
        "other"}
    assert english["characters"]["one"] == "%(num)s character"
    assert japanese["characters"]["other"] == "%(num)s文字"


def test_the_answers_and_the_api_stay_language_neutral(client, new_study, rating_manifest, db_url):
    slug = new_study("rating", rating_manifest, language="ja")
    token = join(client, slug)
    page = client.get(f"/p/{token}").get_data(as_text=True)
    # The gender codes stored are the same in every language; only the labels differ.
    assert '<option value="female">女性</option>' in page
    assert '<option value="prefer not to say">回答しない</option>' in page
    # The demographics step takes the code, not the label the page shows.
    walker = walk(client, slug, Person(age=30, gender="female"), until="instructions",
                  token=token)
    trial = client.get(f"{walker.base}/trials/next").get_json()
    assert trial["property"] in PROPERTIES


def test_the_rating_scale_is_labelled_in_japanese(client, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest, language="ja")
    page = client.get(f"/p/{join(client, slug)}").get_data(as_text=True)
    anchors = re.findall(r'<span class="anchor">([^<]*)</span>', page)
    assert [a for a in anchors if a] == ["認識を妨げた", "どちらでもない", "認識に役立った"]
    assert "ことを認識するうえで" in page


def test_offered_groups_are_labelled_in_the_page_language(
    client, new_study, small_recognition_manifest
):
    slug = new_study("recognition", small_recognition_manifest, offer_groups=True)
    token = join(client, slug, language="ja")
    with client.application.extensions["propcomm.read_sessions"]() as s:
        groups = s.scalar(select(Study.offer_groups).where(Study.slug == slug))
    assert groups == {"temperature": ["hot", "cold"]}  # the catalogue's one group
    labels = page_text(client.get(f"/p/{token}").get_data(as_text=True))["labels"]
    assert labels["temperature"] == "熱いまたは冷たい"
    english = page_text(client.get(f"/p/{token}?lang=en").get_data(as_text=True))["labels"]
    assert english["temperature"] == "hot or cold"


def test_error_pages_speak_the_asked_language(client, new_study, rating_manifest, db_url):
    r = client.get("/s/no-such-study?lang=ja")
    assert r.status_code == 404
    page = r.get_data(as_text=True)
    assert html_lang(page) == "ja" and "この研究が見つかりません" in page
    assert 'href="/?lang=ja"' in page  # the link to the front page keeps the language
    r = client.get("/", headers={"Accept-Language": "ja,en;q=0.5"})
    assert html_lang(r.get_data(as_text=True)) == "ja"  # no study: the browser's choice
    slug = new_study("rating", rating_manifest, language="ja")
    with session_factory(db_url)() as s, s.begin():
        s.scalars(select(Study).where(Study.slug == slug)).one().state = "closed"
    closed = client.get(f"/s/{slug}")
    assert closed.status_code == 403
    assert "この研究の受付は終了しています" in closed.get_data(as_text=True)


def test_the_experimenter_pages_stay_english(client):
    page = client.get("/dashboard/login?lang=ja", headers={"Accept-Language": "ja"})
    assert html_lang(page.get_data(as_text=True)) == "en"


def test_durations_are_said_with_the_right_plural_in_each_language(app):
    from study.participant.pages import StudyDuration

    one, two = StudyDuration(minutes=1, video_s=61, trials=1), StudyDuration(2, 120.5, 2)
    with app.test_request_context("/?lang=en"):
        assert (one.minutes_text, one.video_text) == ("1 minute", "1 minute 1 second")
        assert (two.minutes_text, two.video_text) == ("2 minutes", "2 minutes 1 second")
        assert two.fixed_steps_text == "3 minutes"
    with app.test_request_context("/?lang=ja"):
        assert (one.minutes_text, one.video_text) == ("1分", "1分1秒")
        assert (two.minutes_text, two.video_text, two.answer_text) == ("2分", "2分1秒", "15秒")


@pytest.mark.parametrize("lab", [False, True])
def test_the_instructions_say_what_unlocks_the_question_online_and_in_the_lab(app, lab):
    from flask import render_template_string

    from study.trial_types import trial_type

    online = "The answer buttons unlock once a video has played to the end."
    in_lab = "Here the robot itself shows each demonstration in front of you."
    source = ('{% import "participant/steps.html" as steps %}'
              "{{ steps.instructions(study, kind, [], lab=lab) }}")
    with app.test_request_context("/?lang=en"):
        shown = render_template_string(source, study=Study(kind="rating", plausible=False),
                                       kind=trial_type("rating"), lab=lab)
    assert (in_lab in shown, online in shown) == (lab, not lab)
    assert 'id="step-instructions"' in shown and 'id="begin"' in shown


def test_the_language_links_keep_a_repeated_key_and_quote_a_crafted_value(
    client, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest)
    crafted = '"><script>alert(1)</script>'
    page = client.get(f"/s/{slug}", query_string=[("tag", "a"), ("tag", "b"), ("x", crafted),
                                                   ("lang", "en")]).get_data(as_text=True)
    assert "<script>alert(1)" not in page
    href = dict(re.findall(r'<a lang="(\w+)" hreflang="\w+" href="([^"]+)"', page))["ja"]
    assert parse_qsl(href.replace("&amp;", "&").lstrip("?")) == [
        ("tag", "a"), ("tag", "b"), ("x", crafted), ("lang", "ja")]


@pytest.mark.parametrize(("kind", "plausible"), [("rating", False), ("element-recognition", False),
                                                 ("recognition", False), ("recognition", True)])
@pytest.mark.parametrize("language", ["en", "ja"])
def test_the_lab_instructions_never_speak_of_a_video(app, kind, plausible, language):
    from flask import render_template_string

    from study.trial_types import trial_type

    # In the lab the robot performs each trial in the room: no video is shown anywhere.
    source = ('{% import "participant/steps.html" as steps %}'
              "{{ steps.instructions(study, kind, [], lab=lab) }}")
    shown = {}
    for lab in (False, True):
        with app.test_request_context(f"/?lang={language}"):
            html = render_template_string(source, study=Study(kind=kind, plausible=plausible),
                                          kind=trial_type(kind), lab=lab)
        shown[lab] = re.sub(r"<[^>]+>", " ", html)
    video = "動画" if language == "ja" else "video"
    assert video in shown[False] and video not in shown[True].lower()
    assert ("デモンストレーション" if language == "ja" else "demonstration") in shown[True]


def test_a_page_in_the_browsers_language_says_it_varies_by_it(client, new_study, rating_manifest):
    front = client.get("/", headers={"Accept-Language": "ja"})
    assert html_lang(front.get_data(as_text=True)) == "ja"
    assert "Accept-Language" in front.headers.get("Vary", "")
    # A study's page follows ?lang= and the study, never the browser: nothing to vary by.
    slug = new_study("rating", rating_manifest, language="ja")
    join_page = client.get(f"/s/{slug}", headers={"Accept-Language": "en"})
    assert html_lang(join_page.get_data(as_text=True)) == "ja"
    assert "Accept-Language" not in join_page.headers.get("Vary", "")

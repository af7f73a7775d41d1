"""Lab sessions: started from the dashboard, trials released by the console, notes exported."""

from __future__ import annotations

import csv
import io
import json
import re
import zipfile
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from flask.testing import FlaskClient
from sqlalchemy import func, select

from analysis.bots import Call, Reply
from study.dashboard.auth import create_user
from study.db import session_factory
from study.lab.sessions import MAX_NOTE_CHARS
from study.models import (
    InterviewNote,
    LabEvent,
    LabSession,
    Participant,
    Response,
    Study,
    utcnow,
)

from .manifests import entry, rating_entries, write_manifest
from .walks import walk

API = "/api/v1"
EMAIL, PASSWORD = "lab@example.org", "correct horse battery"
QUESTIONS = ("Which demonstrations were clearest?", "=What confused you?")
CELLS = [("hot", "fan", 1), ("cold", "rub", 1), ("heavy", "jitter while move", 1)]


def long_entry(clip_id: str, kind: str, **fields: Any) -> dict[str, Any]:
    """Return a manifest record of a minute-long clip: an online answer would wait for it."""
    return entry(clip_id, kind, **{**fields, "duration_s": 60.0})


@pytest.fixture
def long_manifest(tmp_path: Path, clip_source: Path) -> Path:
    """Return a rating manifest whose clips last a minute each."""
    return write_manifest(tmp_path / "long", "rating", rating_entries(CELLS, long_entry),
                          clip_source)


def csrf_of(client: FlaskClient, path: str) -> str:
    """Return the CSRF token a page carries (a form field or the lab pages' data-csrf)."""
    html = client.get(path).get_data(as_text=True)
    match = (re.search(r'name="csrf_token" type="hidden" value="([^"]+)"', html)
             or re.search(r'name="csrf_token" value="([^"]+)"', html)
             or re.search(r'data-csrf="([^"]+)"', html))
    assert match, html[:500]
    return match.group(1)


@pytest.fixture
def lab(db_url: str, client: FlaskClient) -> FlaskClient:
    """Return a client logged in as an experimenter."""
    with session_factory(db_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
    token = csrf_of(client, "/dashboard/login")
    r = client.post("/dashboard/login",
                    data={"email": EMAIL, "password": PASSWORD, "csrf_token": token})
    assert r.status_code == 302
    return client


def count(url: str, model: type, *where: Any) -> int:
    """Count the rows of a table (matching the conditions)."""
    with session_factory(url)() as s:
        return int(s.scalar(select(func.count()).select_from(model).where(*where)) or 0)


def start(client: FlaskClient, slug: str, label: str = "", language: str = "") -> Any:
    """Press "Start lab session" on the study page; return the response."""
    token = csrf_of(client, "/dashboard/")
    return client.post(f"/lab/studies/{slug}/start",
                       data={"label": label, "language": language, "csrf_token": token})


def started(client: FlaskClient, slug: str, label: str = "") -> str:
    """Start a lab session and return its key."""
    r = start(client, slug, label)
    assert r.status_code == 302, r.get_data(as_text=True)[:300]
    match = re.fullmatch(r".*/lab/([^/]+)/console", r.headers["Location"])
    assert match, r.headers["Location"]
    return match.group(1)


class Lab:
    """One lab session driven over HTTP: the console's actions and the tablet's API calls."""

    def __init__(self, client: FlaskClient, key: str, url: str) -> None:
        self.client, self.key, self.url = client, key, url
        self.csrf = csrf_of(client, f"/lab/{key}/console")
        with session_factory(url)() as s:
            lab = s.scalars(select(LabSession).where(LabSession.key == key)).one()
            self.token = lab.participant.token
        self.api = f"{API}/participants/{self.token}"

    def post(self, path: str, body: dict[str, Any] | None = None, csrf: bool = True) -> Any:
        headers = {"X-CSRFToken": self.csrf} if csrf else {}
        return self.client.post(f"/lab/{self.key}{path}", json=body or {}, headers=headers)

    def state(self) -> dict[str, Any]:
        r = self.client.get(f"/lab/{self.key}/state")
        assert r.status_code == 200
        return dict(r.get_json())

    def console(self) -> dict[str, Any]:
        return dict(self.client.get(f"/lab/{self.key}/console.json").get_json())

    def to_trials(self) -> None:
        """Pass consent, demographics and instructions on the tablet."""
        walk(self.client, token=self.token, until="instructions")

    def answer(self, index: int, rating: int = 1) -> Any:
        return self.client.post(f"{self.api}/trials/{index}", json={"rating": rating, "rt_ms": 900})

    def served_index(self) -> int | None:
        with session_factory(self.url)() as s:
            return s.scalars(select(Participant.served_index)
                             .where(Participant.token == self.token)).one()


def clips_played_out(url: str) -> None:
    """Move every play request two minutes back, as if each clip had played to its end."""
    with session_factory(url)() as s, s.begin():
        for event in s.scalars(select(LabEvent).where(LabEvent.event == "play_requested")):
            event.at -= timedelta(minutes=2)


def released_events(url: str) -> list[tuple[int, str | None]]:
    """Return every release as (trial, how), oldest first."""
    with session_factory(url)() as s:
        return [(e.trial_index, e.how) for e in s.scalars(
            select(LabEvent).where(LabEvent.event == "released").order_by(LabEvent.id))]


def test_a_lab_session_starts_from_the_study_page_and_resumes_by_label(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, interview_questions=QUESTIONS)
    page = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert "Start lab session" in page and "No lab sessions yet." in page
    r = lab.post(f"/lab/studies/{slug}/start", data={"label": "L01"})  # no CSRF token
    assert r.status_code == 400 and count(db_url, LabSession) == 0
    key = started(lab, slug, "L01")
    assert started(lab, slug, "L01") == key  # the same label resumes the same session
    other = started(lab, slug)  # no label: one is made up
    assert other != key
    with session_factory(db_url)() as s:
        labs = list(s.scalars(select(LabSession).order_by(LabSession.id)))
        assert [lab_.created_by for lab_ in labs] == [EMAIL, EMAIL]
        people = [lab_.participant for lab_ in labs]
        assert [p.lab for p in people] == [True, True]
        assert people[0].external_id == "L01" and re.fullmatch(r"lab-[0-9a-f]{6}",
                                                               people[1].external_id)
        # Same design rows as online participants: the second arrival takes the next row.
        assert [p.row for p in people] == [0, 1]
        assert len(key) >= 20 and key != people[0].token
    page = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    for name in ("console", "tablet", "display"):
        assert f'href="/lab/{key}/{name}"' in page and f'href="/lab/{other}/{name}"' in page


def test_a_label_of_an_online_participant_or_a_closed_study_starts_nothing(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest)
    assert lab.post(f"{API}/studies/{slug}/participants",
                    json={"external_id": "P-77"}).status_code == 201
    r = start(lab, slug, "P-77")
    assert r.status_code == 302 and r.headers["Location"].endswith(f"/dashboard/studies/{slug}")
    assert "already the id of an online participant" in lab.get(
        r.headers["Location"]).get_data(as_text=True)
    r = start(lab, slug, "bad label!")
    assert "letters, digits" in lab.get(r.headers["Location"]).get_data(as_text=True)
    token = csrf_of(lab, f"/dashboard/studies/{slug}")
    lab.post(f"/dashboard/studies/{slug}/close", data={"csrf_token": token})
    r = start(lab, slug, "L02")
    assert "the study is closed" in lab.get(r.headers["Location"]).get_data(as_text=True)
    assert count(db_url, LabSession) == 0 and count(db_url, Participant) == 1
    assert start(lab, "no-such-study").status_code == 404


def test_an_answer_waits_for_the_release_and_then_for_no_clip(
    lab, db_url, new_study, long_manifest
):
    slug = new_study("rating", long_manifest)
    run = Lab(lab, started(lab, slug, "L01"), db_url)
    r = run.post("/trials/0/performed")
    assert r.status_code == 409 and "consent step" in r.get_json()["error"]
    run.to_trials()
    trial = lab.get(f"{run.api}/trials/next").get_json()
    assert trial["index"] == 0 and run.served_index() is None  # a lab GET never serves
    assert run.state()["released"] is False
    r = run.answer(0)
    assert r.status_code == 409 and r.get_json()["field"] == "timing"
    assert count(db_url, Response) == 0
    r = run.post("/trials/1/performed")
    assert r.status_code == 409
    assert r.get_json()["error"] == (
        "trial 1 is not the next one: the next demonstration is trial 0 (1 of 3)")
    assert r.get_json()["expected_index"] == 0 and released_events(db_url) == []
    r = run.post("/trials/0/performed")
    assert r.status_code == 200 and r.get_json()["released"] is True
    assert r.get_json()["changed"] is True
    again = run.post("/trials/0/performed")  # a second release changes nothing
    assert again.status_code == 200 and again.get_json()["changed"] is False
    assert released_events(db_url) == [(0, "performed")]
    # Released: accepted at once, though the clip lasts a minute.
    r = run.answer(0, rating=2)
    assert r.status_code == 201, r.get_json()
    reply = r.get_json()
    assert reply["next_trial"]["index"] == 1 and run.served_index() == 0  # not served
    assert run.state()["trial_index"] == 1 and run.state()["released"] is False
    early = run.answer(1)
    assert (early.status_code, early.get_json()["field"]) == (409, "timing")
    assert count(db_url, Response) == 1
    with session_factory(db_url)() as s:
        [answer] = s.scalars(select(Response)).all()
        [event] = s.scalars(select(LabEvent).where(LabEvent.event == "released")).all()
        # served_at is the release: performed on the robot.
        assert answer.served_at == event.at and answer.rating == 2 and answer.rt_ms == 900


def test_a_release_judges_the_participant_as_locked_not_as_loaded_before(
    lab, db_url, new_study, rating_manifest
):
    if db_url.startswith("sqlite"):
        pytest.skip("SQLite serialises whole write transactions: no answer can land meanwhile")
    from study.lab.sessions import find_lab, performed

    slug = new_study("rating", rating_manifest)
    run = Lab(lab, started(lab, slug), db_url)
    run.to_trials()
    assert run.post("/trials/0/performed").status_code == 200
    with session_factory(db_url)() as s, s.begin():
        loaded = find_lab(s, run.key, lock=True)
        assert loaded.participant.answered == 0  # read before the answer below
        assert run.answer(0).status_code == 201  # another connection commits it meanwhile
        # Trial 1 is the next one now: the release sees that under its lock.
        assert performed(s, loaded, 1, EMAIL) is True
    assert run.state()["released"] is True and released_events(db_url)[-1] == (1, "performed")


def test_a_clip_played_on_the_display_releases_the_trial_when_it_ends(
    lab, db_url, new_study, long_manifest
):
    slug = new_study("rating", long_manifest)
    run = Lab(lab, started(lab, slug), db_url)
    run.to_trials()
    assert run.state()["play"] is None
    r = run.post("/trials/0/play")
    assert r.status_code == 200
    play = r.get_json()["play"]
    assert play["id"] == r.get_json()["play_id"]
    # The display gets the clip by its opaque name only: nothing names the condition.
    assert lab.get(play["clip_url"]).status_code == 200
    assert not re.search(r"rating|hot|cold|heavy|fan|rub", play["clip_url"].rsplit("/", 1)[1])
    assert run.state()["play"] == play  # a reloaded display plays the same request again
    playing = run.answer(0)  # playing is not released: refused for its timing
    assert (playing.status_code, playing.get_json()["field"]) == (409, "timing")
    r = run.post("/trials/0/ended", {"play": play["id"] + 99})
    assert r.status_code == 409 and "no play request" in r.get_json()["error"]
    r = run.post("/trials/0/ended", {"play": "x"})
    assert r.status_code == 422 and r.get_json()["field"] == "play"
    assert run.post("/trials/0/ended", {"play": play["id"]}, csrf=False).status_code == 400
    # Anyone with the key may report the end (the tablet has it too), but not before the
    # minute-long clip could have played: an early report releases nothing.
    r = run.post("/trials/0/ended", {"play": play["id"]})
    refused = r.get_json()
    assert r.status_code == 409 and refused["field"] == "play"
    assert "cannot have ended yet" in refused["error"] and "lasts 60 s" in refused["error"]
    assert released_events(db_url) == [] and run.state()["play"] == play
    clips_played_out(db_url)
    r = run.post("/trials/0/ended", {"play": play["id"]})
    assert r.status_code == 200 and r.get_json()["changed"] is True
    state = run.state()
    assert state["released"] is True and state["play"] is None
    # How long ago the release was, by the server's clock: a release moved 5 s back is
    # at least 5 s old, and no older than the time since then.
    with session_factory(db_url)() as s, s.begin():
        person = s.scalars(select(Participant)).one()
        person.served_at -= timedelta(seconds=5)
        released_at = person.served_at
    before = utcnow()
    ago = run.state()["released_ago_ms"]
    assert 5000 <= ago <= (utcnow() - released_at).total_seconds() * 1000
    assert ago >= (before - released_at).total_seconds() * 1000 - 1
    assert run.post("/trials/0/ended", {"play": play["id"]}).get_json()["changed"] is False
    assert released_events(db_url) == [(0, "display")]
    assert run.answer(0).status_code == 201
    console = run.console()
    assert console["trial_index"] == 1 and console["answered"] == 1


def test_reloads_resume_where_the_session_is(lab, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    run = Lab(lab, started(lab, slug, "L03"), db_url)
    tablet = lab.get(f"/lab/{run.key}/tablet")
    assert tablet.status_code == 200 and run.token in tablet.get_data(as_text=True)
    run.to_trials()
    for index in range(2):
        assert run.post(f"/trials/{index}/performed").status_code == 200
        assert run.answer(index).status_code == 201
    assert run.post("/trials/2/play").status_code == 200
    # Every page asked again (a reload) finds trial 2 waiting for the display's clip.
    assert lab.get(f"/lab/{run.key}/tablet").status_code == 200
    assert lab.get(f"/lab/{run.key}/display").status_code == 200
    state = run.state()
    assert (state["state"], state["trial_index"], state["released"]) == ("trials", 2, False)
    assert state["play"] is not None
    assert lab.get(f"{run.api}/trials/next").get_json()["index"] == 2
    console = lab.get(f"/lab/{run.key}/console").get_data(as_text=True)
    assert 'id="demo-2"' in console and "Performed on the robot" in console
    assert run.console()["plays"] == 1
    # A replayed answer to an earlier trial is the API's replay, not a new answer.
    assert run.answer(1).status_code == 200 and count(db_url, Response) == 2


def test_the_console_shows_the_plan_and_hides_answers_until_the_end(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, properties=("hot",))
    run = Lab(lab, started(lab, slug), db_url)
    page = lab.get(f"/lab/{run.key}/console").get_data(as_text=True)
    # Rating clips carry no plan: the console shows the element with the catalogue's stage.
    assert "fan" in page and "prepare" in page and "touch and withdraw" in page
    run.to_trials()
    with session_factory(db_url)() as s:
        trials = s.scalars(select(Study.trial_count)).one()
    for index in range(trials):
        assert run.console()["answers"] is None
        assert run.post(f"/trials/{index}/performed").status_code == 200
        assert run.answer(index, rating=index - 1).status_code == 201
    answers = run.console()["answers"]
    assert [a["answer"] for a in answers] == [f"{i - 1:+d}" if i != 1 else "0"
                                              for i in range(trials)]
    assert {a["how"] for a in answers} == {"performed"}
    r = run.post(f"/trials/{trials}/performed")
    assert r.status_code == 409 and "every trial is answered" in r.get_json()["error"]


def test_notes_are_saved_checked_and_exported(lab, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest, interview_questions=QUESTIONS)
    run = Lab(lab, started(lab, slug, "L04"), db_url)
    r = run.post("/notes/0", {"text": "The fanning, 扇ぐ動作."})
    assert r.status_code == 200 and r.get_json()["characters"] == len("The fanning, 扇ぐ動作.")
    assert run.post("/notes/1", {"text": "first"}).status_code == 200
    assert run.post("/notes/1", {"text": "-the rubbing"}).status_code == 200  # replaces it
    long = run.post("/notes/1", {"text": "x" * (MAX_NOTE_CHARS + 1)})
    assert long.status_code == 422 and long.get_json()["field"] == "text"
    assert "at most 20,000 characters" in long.get_json()["error"]
    assert run.post("/notes/1", {"text": "é" * MAX_NOTE_CHARS}).status_code == 200  # > 16 KiB
    assert run.post("/notes/1", {"text": "-the rubbing"}).status_code == 200
    assert run.post("/notes/2", {"text": "no such question"}).status_code == 404
    assert run.post("/notes/0", {"text": 3}).status_code == 422
    assert run.post("/notes/0", {"text": "no token"}, csrf=False).status_code == 400
    anonymous = lab.application.test_client()
    r = anonymous.post(f"/lab/{run.key}/notes/0", json={"text": "anonymous"},
                       headers={"X-CSRFToken": run.csrf})
    # A JSON refusal, not the login page: the console must not take it for a save.
    assert r.status_code == 401 and r.get_json()["field"] == "login"
    assert "nothing was saved" in r.get_json()["error"]
    assert count(db_url, InterviewNote) == 2
    assert run.console()["notes"]["1"]["text"] == "-the rubbing"
    with session_factory(db_url)() as s:
        pid = s.scalars(select(Participant.id)).one()
    page = lab.get(f"/dashboard/studies/{slug}/participants/{pid}").get_data(as_text=True)
    assert f'href="/lab/{run.key}/console"' in page
    assert re.search(r"Which demonstrations were clearest\?</p>\s*"
                     r'<blockquote class="interview-note">The fanning', page)
    archive = zipfile.ZipFile(io.BytesIO(lab.get(f"/dashboard/studies/{slug}/export.zip").data))
    rows = list(csv.DictReader(io.StringIO(archive.read("interview.csv").decode())))
    assert [(r["participant"], r["question_index"], r["question"], r["note"]) for r in rows] == [
        ("P0001", "0", QUESTIONS[0], "The fanning, 扇ぐ動作."),
        # Spreadsheet-safe like the comments: a leading ' keeps them from running.
        ("P0001", "1", "'" + QUESTIONS[1], "'-the rubbing"),
    ]
    settings = json.loads(archive.read("study.json"))
    assert settings["interview_questions"] == list(QUESTIONS) and settings["language"] == "en"
    r = lab.get(f"/dashboard/studies/{slug}/export/interview.csv")
    assert r.status_code == 200 and r.get_data(as_text=True) == archive.read(
        "interview.csv").decode()


def test_a_note_saved_meanwhile_is_never_overwritten_by_older_text(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, interview_questions=QUESTIONS[:1])
    run = Lab(lab, started(lab, slug), db_url)
    page = lab.get(f"/lab/{run.key}/console").get_data(as_text=True)
    assert 'data-question="0" data-base=""' in page  # no note yet: the console's base is null
    first = run.post("/notes/0", {"text": "console A", "base": None})
    assert first.status_code == 200
    # A second console that also saw no note, or an autosave sent before a later one that
    # already landed: refused, and the stored text stays.
    r = run.post("/notes/0", {"text": "console B", "base": None})
    assert r.status_code == 409 and r.get_json()["field"] == "base"
    assert r.get_json()["text"] == "console A"
    assert r.get_json()["saved_at"] == first.get_json()["saved_at"]
    second = run.post("/notes/0", {"text": "console A, more", "base": first.get_json()["saved_at"]})
    assert second.status_code == 200
    stale = run.post("/notes/0", {"text": "console A", "base": first.get_json()["saved_at"]})
    assert stale.status_code == 409
    assert run.post("/notes/0", {"text": "x", "base": "yesterday"}).status_code == 422
    assert run.console()["notes"]["0"] == {"text": "console A, more",
                                           "updated_at": second.get_json()["saved_at"]}
    page = lab.get(f"/lab/{run.key}/console").get_data(as_text=True)
    assert f'data-base="{second.get_json()["saved_at"]}"' in page
    # Save pressed on the refused text names the version it now replaces.
    r = run.post("/notes/0", {"text": "console B", "base": second.get_json()["saved_at"]})
    assert r.status_code == 200 and run.console()["notes"]["0"]["text"] == "console B"


def test_lab_events_and_new_participant_columns_are_exported_with_a_codebook(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, properties=("cold",), language="ja")
    run = Lab(lab, started(lab, slug, "L05"), db_url)
    run.to_trials()
    assert run.post("/trials/0/play").status_code == 200
    assert run.post("/trials/0/performed").status_code == 200  # the robot was quicker
    assert run.answer(0).status_code == 201
    play = run.post("/trials/1/play").get_json()["play_id"]
    assert run.post("/trials/1/play").status_code == 200  # asked twice
    clips_played_out(db_url)
    assert run.post("/trials/1/ended", {"play": play + 1}).status_code == 200
    assert lab.post(f"{API}/studies/{slug}/participants", json={}).status_code == 201
    archive = zipfile.ZipFile(io.BytesIO(lab.get(f"/dashboard/studies/{slug}/export.zip").data))
    names = set(archive.namelist())
    assert "lab_events.csv" in names and "interview.csv" not in names  # no questions declared
    events = list(csv.DictReader(io.StringIO(archive.read("lab_events.csv").decode())))
    assert [(e["trial_index"], e["how"], e["plays"], e["released_by"]) for e in events] == [
        ("0", "performed", "1", EMAIL), ("1", "display", "2", "display")]
    first, second = events
    assert first["performed_at"] == first["released_at"] and first["play_requested_at"]
    assert first["clip_ended_at"] == "" and first["answered_at"]
    assert second["clip_ended_at"] == second["released_at"] and second["answered_at"] == ""
    ratings = list(csv.DictReader(io.StringIO(archive.read("ratings.csv").decode())))
    assert ratings[0]["served_at"] == first["released_at"]
    assert ratings[0]["clip_id"] == first["clip_id"]
    people = list(csv.DictReader(io.StringIO(archive.read("participants.csv").decode())))
    assert [(p["lab"], p["language"]) for p in people] == [("True", "ja"), ("False", "ja")]
    codebook = {(r["file"], r["column"]) for r in csv.DictReader(
        io.StringIO(archive.read("codebook.csv").decode()))}
    for name in names - {"study.json", "codebook.csv"}:
        header = next(csv.reader(io.StringIO(archive.read(name).decode())))
        missing = [c for c in header if (name, c) not in codebook]
        assert not missing, (name, missing)
    assert json.loads(archive.read("study.json"))["language"] == "ja"


def test_an_experimenter_email_is_exported_spreadsheet_safe(db_url, client, new_study,
                                                           rating_manifest):
    email = "=hyperlink@example.org"  # an address create_user accepts
    with session_factory(db_url)() as s, s.begin():
        create_user(s, email, PASSWORD)
    r = client.post("/dashboard/login", data={"email": email, "password": PASSWORD,
                                              "csrf_token": csrf_of(client, "/dashboard/login")})
    assert r.status_code == 302
    slug = new_study("rating", rating_manifest)
    run = Lab(client, started(client, slug), db_url)
    run.to_trials()
    assert run.post("/trials/0/performed").status_code == 200
    exported = client.get(f"/dashboard/studies/{slug}/export/lab_events.csv")
    [event] = list(csv.DictReader(io.StringIO(exported.get_data(as_text=True))))
    assert event["released_by"] == "'" + email


def test_unknown_keys_and_anonymous_experimenter_pages(lab, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    run = Lab(lab, started(lab, slug), db_url)
    for path in ("state", "tablet", "display", "console", "console.json"):
        assert lab.get(f"/lab/not-a-key/{path}").status_code == 404, path
    r = lab.post("/lab/not-a-key/trials/0/performed", json={},
                 headers={"X-CSRFToken": run.csrf})
    assert r.status_code == 404 and r.get_json()["error"] == "unknown lab session key"
    anonymous = lab.application.test_client()
    r = anonymous.get(f"/lab/{run.key}/console")
    assert r.status_code == 302 and "/dashboard/login" in r.headers["Location"]
    # What the console's script calls answers 401 in JSON: fetch() would follow a redirect
    # to the login form and read its 200 as success.
    for path in ("console.json", "trials/0/performed", "trials/0/play", "notes/0", "close"):
        call = anonymous.get if path == "console.json" else anonymous.post
        r = call(f"/lab/{run.key}/{path}", json={}, headers={"X-CSRFToken": run.csrf})
        assert r.status_code == 401 and r.get_json()["field"] == "login", path
    assert count(db_url, LabEvent) == 0
    assert count(db_url, LabSession, LabSession.closed_at.is_not(None)) == 0
    # The tablet and the display need no login; the state they poll names no condition.
    assert anonymous.get(f"/lab/{run.key}/tablet").status_code == 200
    assert anonymous.get(f"/lab/{run.key}/display").status_code == 200
    state = json.dumps(anonymous.get(f"/lab/{run.key}/state").get_json())
    assert not re.search(r"hot|cold|heavy|fan|rub", state)


@pytest.fixture
def planned_recognition(tmp_path: Path, clip_source: Path) -> Path:
    """Return a recognition manifest whose readable clip ids and plans name the condition."""
    plan = {"kind": "propcomm.plan", "time_ratio": 3.0, "utility": 2.5, "elements": [
        {"element": "raise and lower", "stage": "handle", "repetitions": 2,
         "subgoals": [{"name": "raise_high"}]}]}
    clips = [entry(f"recognition-{p}-t{r}", "recognition", property=p, time_ratio=r,
                   plan={**plan, "property": p, "time_ratio": r})
             for r in (1.0, 3.0) for p in ("light", "heavy")]
    return write_manifest(tmp_path / "plans", "recognition", clips, clip_source)


class Device:
    """A tablet or display without a login: every reply it receives is kept for checking."""

    def __init__(self, run: Lab) -> None:
        self.run, self.client = run, run.client.application.test_client()
        self.seen: list[str] = []

    def fetch(self, method: str, path: str, **kw: Any) -> Any:
        """Send one request as the device; keep its status, headers and body."""
        r = getattr(self.client, method)(path, **kw)
        assert r.status_code < 400, (path, r.status_code, r.get_data(as_text=True)[:200])
        self.seen.append(f"{path} {r.status_code} {sorted(r.headers.items())} "
                         f"{r.get_data(as_text=True)}")
        return r

    def send(self, call: Call) -> Reply:
        """Send a Walker's call as the tablet does, and keep the reply."""
        r = self.fetch(call.method.lower(), call.path, json=call.body, headers=dict(call.headers))
        return Reply(r.status_code, r.get_json(silent=True), dict(r.headers))

    def poll(self) -> dict[str, Any]:
        """Poll the state as the tablet and display do; it must name no property."""
        state = self.fetch("get", f"/lab/{self.run.key}/state").get_json()
        # The state names no property at all (the tablet's choices offer all of them alike).
        assert not re.search("light|heavy", json.dumps(state)), state
        return dict(state)

    def pages(self) -> None:
        """Load the tablet and display pages, the participant's state and the lab state."""
        for name in ("tablet", "display"):
            self.fetch("get", f"/lab/{self.run.key}/{name}")
        self.fetch("get", self.run.api)
        self.poll()


def test_nothing_the_tablet_or_display_receives_names_the_condition(
    lab, db_url, new_study, planned_recognition
):
    run = Lab(lab, started(lab, new_study("recognition", planned_recognition), "L07"), db_url)
    # The console (logged in) may name the condition; the tablet and display may not.
    assert "recognition-light-t1.0" in lab.get(f"/lab/{run.key}/console").get_data(as_text=True)
    device = Device(run)
    device.pages()
    csrf = re.search(r'data-csrf="([^"]+)"', device.fetch("get", f"/lab/{run.key}/display")
                     .get_data(as_text=True)).group(1)
    walk(device.client, token=run.token, until="instructions", transport=device.send)
    with session_factory(db_url)() as s:
        trials = s.scalars(select(Study.trial_count)).one()
    for index in range(trials):
        device.pages()
        device.fetch("get", f"{run.api}/trials/next")
        if index % 2:
            assert run.post(f"/trials/{index}/performed").status_code == 200
        else:
            play = run.post(f"/trials/{index}/play").get_json()["play_id"]
            assert device.poll()["play"]["id"] == play
            device.pages()
            clips_played_out(db_url)
            device.fetch("post", f"/lab/{run.key}/trials/{index}/ended", json={"play": play},
                         headers={"X-CSRFToken": csrf})
        assert device.poll()["released"] is True
        device.pages()
        device.fetch("post", f"{run.api}/trials/{index}", json={"chosen": "light", "rt_ms": 800})
    device.pages()
    forbidden = re.compile(r"recognition-(light|heavy)-t|raise and lower|raise_high|propcomm_|"
                           r"time.?ratio|utility|repetitions|plan", re.I)
    leaks = [text[:300] for text in device.seen if forbidden.search(text)]
    assert not leaks, leaks


def test_a_key_acts_only_on_its_own_session(lab, db_url, new_study, rating_manifest):
    slug = new_study("rating", rating_manifest)
    mine, other = (Lab(lab, started(lab, slug, label), db_url) for label in ("L08", "L09"))
    for run in (mine, other):
        run.to_trials()
    play = mine.post("/trials/0/play").get_json()["play_id"]
    clips_played_out(db_url)
    # The other session's key with this session's play request: refused, nothing released.
    r = other.post("/trials/0/ended", {"play": play})
    assert r.status_code == 409 and "no play request" in r.get_json()["error"]
    assert released_events(db_url) == [] and other.state()["released"] is False
    assert mine.state()["play"]["id"] == play
    # A playback error reported by the tablet does not stand in for the release either.
    r = lab.post(f"{mine.api}/trials/0", json={"rating": 1, "rt_ms": 5, "playback_errors": 1})
    assert r.status_code == 409 and r.get_json()["field"] == "timing"
    assert mine.post("/trials/0/ended", {"play": play}).get_json()["changed"] is True
    assert (mine.state()["released"], other.state()["released"]) == (True, False)


def test_a_closed_lab_session_refuses_releases_but_keeps_notes(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, interview_questions=QUESTIONS[:1])
    run = Lab(lab, started(lab, slug), db_url)
    run.to_trials()
    play = run.post("/trials/0/play").get_json()["play_id"]
    r = run.post("/close")
    assert r.status_code == 200 and r.get_json()["closed"] is True
    r = run.post("/trials/0/performed")
    assert r.status_code == 409 and r.get_json()["error"] == "this lab session is closed"
    assert run.post("/trials/0/play").status_code == 409
    clips_played_out(db_url)
    assert run.post("/trials/0/ended", {"play": play}).status_code == 409  # the display too
    assert released_events(db_url) == [] and count(db_url, LabEvent) == 1
    assert run.post("/notes/0", {"text": "after the session"}).status_code == 200


def test_the_new_study_form_takes_the_language_and_interview_questions(
    lab, db_url, rating_manifest
):
    form = {"kind": "rating", "slug": "lab-ja", "manifest": str(rating_manifest),
            "lease_minutes": "60", "language": "ja",
            # The default consent's blanks, which a real study must fill.
            "researcher": "山田花子", "institution": "東京大学", "contact": "lab@example.org",
            "retention": "5年間",
            "interview_questions": "What did the robot convey?\n\n  Was anything unclear? \n",
            "csrf_token": csrf_of(lab, "/dashboard/studies/new")}
    assert lab.post("/dashboard/studies/new", data=form).status_code == 302
    with session_factory(db_url)() as s:
        study = s.scalars(select(Study)).one()
        assert study.language == "ja"
        assert study.interview_questions == ["What did the robot convey?",
                                             "Was anything unclear?"]
    form.update(slug="lab-xx", language="xx", csrf_token=csrf_of(lab, "/dashboard/studies/new"))
    r = lab.post("/dashboard/studies/new", data=form)
    assert r.status_code == 200 and "Not a valid choice" in r.get_data(as_text=True)
    assert count(db_url, Study) == 1


def test_the_tablet_speaks_the_language_asked_and_records_it(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, language="en")
    r = start(lab, slug, "L06", language="ja")
    key = r.headers["Location"].split("/lab/")[1].split("/")[0]
    anonymous = lab.application.test_client()

    def shown(path: str) -> tuple[str, dict[str, Any]]:
        html = anonymous.get(path).get_data(as_text=True)
        text = re.search(r'<script type="application/json" id="page-text">(.*?)</script>', html,
                         re.S)
        assert text, html[:300]
        return re.search(r'<html lang="([a-z]+)"', html).group(1), json.loads(text.group(1))

    def recorded() -> str | None:
        with session_factory(db_url)() as s:
            return s.scalars(select(Participant.language)
                             .where(Participant.external_id == "L06")).one()

    assert recorded() == "ja"  # chosen when the session was started
    lang, text = shown(f"/lab/{key}/tablet")
    assert lang == "ja" and text["language"] == "ja" and text["labels"]["hot"] != "hot"
    assert {"watch", "answer_now", "demonstration_number"} <= set(text)
    lang, _ = shown(f"/lab/{key}/tablet?lang=en")  # ?lang= wins, and is recorded
    assert lang == "en" and recorded() == "en"
    assert shown(f"/lab/{key}/display")[0] == "en"
    # The console stays English whatever the participant's language.
    assert '<html lang="en">' in lab.get(f"/lab/{key}/console?lang=ja").get_data(as_text=True)


def test_the_console_lists_a_recognition_plan_from_the_manifest(
    lab, db_url, new_study, tmp_path, clip_source
):
    plan = {"kind": "propcomm.plan", "property": "light", "time_ratio": 2.0,
            "time_limit_s": 23.28, "duration_s": 18.75, "utility": 3.38,
            "elements": [
                {"element": "grasp with one hand", "stage": "grasp", "repetitions": 1,
                 "duration_s": 6.85, "subgoals": [{"name": "left_reach_side"}]},
                {"element": "raise and lower", "stage": "handle", "repetitions": 2,
                 "duration_s": 7.11, "subgoals": [{"name": "raise_high"}, {"name": "lower"}]},
            ]}
    clips = [entry(f"recognition-{p}-t2.0", "recognition", property=p, time_ratio=2.0,
                   plan={**plan, "property": p}) for p in ("light", "heavy")]
    manifest = write_manifest(tmp_path / "planned", "recognition", clips, clip_source)
    slug = new_study("recognition", manifest)
    key = started(lab, slug)
    page = lab.get(f"/lab/{key}/console").get_data(as_text=True)
    assert page.count("raise and lower") == 2 and "raise_high, lower" in page
    assert "plan 18.75 s of 23.28 s allowed" in page and "utility 3.38" in page
    assert "time ratio <strong>2</strong>" in page and "the clip manifest&#39;s plan" in page
    # The method's names: key elements and their repetitions.
    assert "<th>Key element</th><th>Stage</th><th>Repetitions</th>" in page
    assert "propcomm_light_ratio_2</code>" in page
    # Gone from disk: the console still shows what the study's clip record has.
    manifest.unlink()
    page = lab.get(f"/lab/{key}/console").get_data(as_text=True)
    assert "raise and lower" not in page and "study&#39;s clip record" in page


def test_migration_0007_adds_and_drops_the_lab_tables(db_url):
    from alembic import command
    from sqlalchemy import inspect

    from study.db import alembic_config, get_engine, upgrade

    tables = {"lab_sessions", "lab_events", "interview_notes"}
    assert tables <= set(inspect(get_engine(db_url)).get_table_names())
    command.downgrade(alembic_config(db_url), "0006")
    try:
        assert not tables & set(inspect(get_engine(db_url)).get_table_names())
    finally:
        upgrade(db_url)
    assert tables <= set(inspect(get_engine(db_url)).get_table_names())
    # The migrated tables are the models' (columns, types, indexes, unique constraints).
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from study.models import Base

    with get_engine(db_url).connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    lab_tables = [d for d in differences if tables & set(map(str, _tables_named(d)))]
    assert not lab_tables, lab_tables


def _tables_named(difference: Any) -> list[Any]:
    """Return the table names and tables an alembic difference mentions, however nested."""
    if isinstance(difference, list):
        return [name for item in difference for name in _tables_named(item)]
    found = []
    for part in difference:
        if isinstance(part, str):
            found.append(part)
        elif hasattr(part, "table") and hasattr(part.table, "name"):
            found.append(part.table.name)
        elif hasattr(part, "name") and hasattr(part, "columns"):
            found.append(part.name)
    return found


def test_the_console_names_the_motions_propcomm_export_motion_writes():
    from sim.export_motion import motion_key
    from study.design import Trial
    from study.lab.demonstration import motion_name

    for ratio in (1.0, 1.5, 2.5):
        trial = Trial(0, "c", "recognition", "light", None, None, ratio)
        assert motion_name(trial) == motion_key(f"light ratio {ratio:g}")
    trial = Trial(0, "c", "rating", "hot", "touch and withdraw", 2, None)
    assert motion_name(trial) == motion_key("touch and withdraw r2") == (
        "propcomm_touch_and_withdraw_r2")


def test_deleting_a_lab_participant_deletes_the_session_events_and_notes(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, interview_questions=QUESTIONS[:1])
    assert lab.get(f"/dashboard/studies/{slug}/export/lab_events.csv").status_code == 404
    assert lab.get(f"/dashboard/studies/{slug}/export/interview.csv").status_code == 200
    run = Lab(lab, started(lab, slug), db_url)
    run.to_trials()
    assert run.post("/trials/0/play").status_code == 200
    assert run.post("/notes/0", {"text": "a note"}).status_code == 200
    assert lab.get(f"/dashboard/studies/{slug}/export/lab_events.csv").status_code == 200
    with session_factory(db_url)() as s:
        pid = s.scalars(select(Participant.id)).one()
    token = csrf_of(lab, f"/dashboard/studies/{slug}/participants/{pid}")
    r = lab.post(f"/dashboard/studies/{slug}/participants/{pid}/delete",
                 data={"csrf_token": token})
    assert r.status_code == 302
    for model in (Participant, LabSession, LabEvent, InterviewNote):
        assert count(db_url, model) == 0, model
    assert lab.get(f"/lab/{run.key}/state").status_code == 404


@pytest.mark.parametrize(("kind", "answer"), [("recognition", {"chosen": "light"}),
                                              ("element-recognition", {"chosen": "none"})])
def test_every_study_kind_runs_in_the_lab(
    lab, db_url, new_study, rating_manifest, small_recognition_manifest, kind, answer
):
    manifest = small_recognition_manifest if kind == "recognition" else rating_manifest
    slug = new_study(kind, manifest)
    run = Lab(lab, started(lab, slug), db_url)
    assert lab.get(f"/lab/{run.key}/tablet").status_code == 200
    run.to_trials()
    with session_factory(db_url)() as s:
        trials = s.scalars(select(Study.trial_count)).one()
    for index in range(trials):
        r = lab.post(f"{run.api}/trials/{index}", json=answer)
        assert r.status_code == 409 and r.get_json()["field"] == "timing"
        assert run.post(f"/trials/{index}/performed").status_code == 200
        assert lab.post(f"{run.api}/trials/{index}", json=answer).status_code == 201
    assert run.state()["state"] == "post" and count(db_url, Response) == trials
    assert released_events(db_url) == [(i, "performed") for i in range(trials)]


def test_a_closed_session_ends_the_tablet_and_display_and_can_be_reopened(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest)
    key = started(lab, slug, "L09")
    run = Lab(lab, key, db_url)
    run.to_trials()
    anonymous = lab.application.test_client()
    tablet = anonymous.get(f"/lab/{key}/tablet").get_data(as_text=True)
    assert run.token in tablet  # an open session's tablet holds the participant's session
    assert run.post("/close").status_code == 200
    # The key now tells only that the session has ended: no step, trial or release.
    assert anonymous.get(f"/lab/{key}/state").get_json() == {"state": "closed", "closed": True}
    for name in ("tablet", "display"):
        r = anonymous.get(f"/lab/{key}/{name}")
        page = r.get_data(as_text=True)
        assert r.status_code == 200 and "This session has ended" in page, name
        assert "Please ask the experimenter." in page
        assert run.token not in page and "/api/v1/participants" not in page, name
    # Starting the same label again says it is closed and how to go on, not "resumed".
    r = start(lab, slug, "L09")
    assert r.headers["Location"].endswith(f"/lab/{key}/console")
    said = lab.get(r.headers["Location"]).get_data(as_text=True)
    assert "was closed" in said and "Reopen lab session" in said and "resumed" not in said
    assert run.post("/trials/0/performed").status_code == 409
    # Reopened by the experimenter: the pages and releases work again, where they stopped.
    r = run.post("/reopen")
    assert r.status_code == 200 and r.get_json()["closed"] is False
    assert anonymous.get(f"/lab/{key}/state").get_json()["trial_index"] == 0
    assert run.token in anonymous.get(f"/lab/{key}/tablet").get_data(as_text=True)
    assert run.post("/trials/0/performed").get_json()["released"] is True


def test_the_tablet_says_the_session_ended_in_its_language(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, language="ja")
    run = Lab(lab, started(lab, slug), db_url)
    run.post("/close")
    page = lab.application.test_client().get(f"/lab/{run.key}/tablet").get_data(as_text=True)
    assert "このセッションは終了しました" in page and "実験者にお声がけください。" in page
    assert 'lang="ja"' in page


def test_only_the_studys_owner_and_members_reach_its_lab_sessions(
    lab, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, interview_questions=QUESTIONS[:1])
    run = Lab(lab, started(lab, slug, "L10"), db_url)
    run.to_trials()
    with session_factory(db_url)() as s, s.begin():
        create_user(s, "other@example.org", PASSWORD)
    other = lab.application.test_client()
    token = csrf_of(other, "/dashboard/login")
    other.post("/dashboard/login",
               data={"email": "other@example.org", "password": PASSWORD, "csrf_token": token})
    csrf = csrf_of(other, "/dashboard/")
    # Someone else's study: every console route answers as for an unknown key.
    assert other.get(f"/lab/{run.key}/console").status_code == 404
    assert other.get(f"/lab/{run.key}/console.json").status_code == 404
    for path in ("trials/0/performed", "trials/0/play", "notes/0", "close", "reopen"):
        r = other.post(f"/lab/{run.key}/{path}", json={"text": "x"}, headers={"X-CSRFToken": csrf})
        assert r.status_code == 404 and r.get_json()["error"] == "unknown lab session key", path
    r = other.post(f"/lab/studies/{slug}/start", data={"label": "L11", "csrf_token": csrf})
    assert r.status_code == 404
    assert count(db_url, LabEvent) == 0 and count(db_url, InterviewNote) == 0
    assert count(db_url, LabSession) == 1
    assert count(db_url, LabSession, LabSession.closed_at.is_not(None)) == 0
    # A member of the study may run it.
    from study.models import StudyMember, User

    with session_factory(db_url)() as s, s.begin():
        study = s.scalars(select(Study).where(Study.slug == slug)).one()
        user = s.scalars(select(User).where(User.email == "other@example.org")).one()
        s.add(StudyMember(study_id=study.id, user_id=user.id))
    assert other.get(f"/lab/{run.key}/console").status_code == 200
    r = other.post(f"/lab/{run.key}/trials/0/performed", json={}, headers={"X-CSRFToken": csrf})
    assert r.status_code == 200 and r.get_json()["released"] is True

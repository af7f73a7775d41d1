"""Experimenter dashboard: login, CSRF, create, monitor, inspect, delete and export."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import zipfile
from collections.abc import Iterator
from datetime import timedelta
from importlib.metadata import EntryPoint
from typing import Any

import pytest
from flask.testing import FlaskClient
from sqlalchemy import func, select, update

from analysis.bots import Walker, flask_transport, run
from study.dashboard import views as dashboard
from study.dashboard.auth import create_user
from study.dashboard.figure_cache import FigureCache
from study.db import session_factory
from study.models import Participant, Response, Study, utcnow

API = "/api/v1"
EMAIL, PASSWORD = "lab@example.org", "correct horse battery"
#: The dashboard form's fields that fill the default consent's blanks.
CONSENT_FILLED = {"researcher": "Dr Ada Example", "institution": "Example University",
                  "contact": "ada@example.org", "retention": "five years"}


def csrf(client: FlaskClient, path: str) -> str:
    """Return the CSRF token of the form on a page."""
    html = client.get(path).get_data(as_text=True)
    match = re.search(r'name="csrf_token" type="hidden" value="([^"]+)"', html) or re.search(
        r'name="csrf_token" value="([^"]+)"', html
    )
    assert match, html[:500]
    return match.group(1)


@pytest.fixture
def url(sqlite_url: str) -> str:
    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
    return sqlite_url


@pytest.fixture
def anon(url: str, app_for) -> Iterator[FlaskClient]:
    app = app_for(url, FIGURES_MIN_INTERVAL_S=0)
    yield app.test_client()
    # No figure computation may outlive the test's database.
    app.extensions[dashboard.FIGURES].wait()


@pytest.fixture
def lab(anon: FlaskClient) -> FlaskClient:
    token = csrf(anon, "/dashboard/login")
    r = anon.post(
        "/dashboard/login", data={"email": EMAIL, "password": PASSWORD, "csrf_token": token}
    )
    assert r.status_code == 302 and r.headers["Location"].endswith("/dashboard/")
    return anon


def count(url: str, model: type) -> int:
    with session_factory(url)() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


class FixedAnswers:
    """Answers of a scripted participant: trial i is rated i % 3."""

    def demographics(self) -> dict[str, Any]:
        return {"age": 40, "gender": "male"}

    def answer(self, trial: dict[str, Any]) -> dict[str, Any]:
        return {"rating": int(trial["index"]) % 3}

    def post(self) -> dict[str, Any]:
        return {"comments": "ok"}


def walk(
    client: FlaskClient, slug: str, answers: int, finish: bool = False, simulated: bool = False
) -> str:
    """Join and answer the first `answers` rating trials, watching each clip to its end."""
    from study.participant.credentials import issue_for

    credential = (issue_for(client.application.config["DATABASE_URL"], slug, "tests")
                  if simulated else None)
    walker = Walker(slug, FixedAnswers(), simulated=simulated, bot_credential=credential,
                    max_answers=None if finish else answers)
    run(walker, flask_transport(client))
    assert not walker.refusals, walker.refusals
    assert len(walker.acked) == answers and walker.finished == finish
    return walker.token


def test_experimenter_routes_refuse_anonymous(url, anon, make_study, rating_manifest):
    slug = make_study(url, "rating", rating_manifest)
    walk(anon, slug, 1)
    for path in [
        "/dashboard/",
        "/dashboard/studies/new",
        f"/dashboard/studies/{slug}",
        f"/dashboard/studies/{slug}/participants/1",
        f"/dashboard/studies/{slug}/export/ratings.csv",
        f"/dashboard/studies/{slug}/export.zip",
        f"/dashboard/studies/{slug}/progress.json",
    ]:
        r = anon.get(path)
        assert r.status_code == 302 and "/dashboard/login" in r.headers["Location"], path
        assert b"rating-hot" not in r.data and b"<table" not in r.data
    for path in [
        f"/dashboard/studies/{slug}/close",
        f"/dashboard/studies/{slug}/participants/1/delete",
        f"/lab/studies/{slug}/start",
    ]:
        r = anon.post(path, data={"csrf_token": csrf(anon, "/dashboard/login")})
        assert r.status_code == 302 and "/dashboard/login" in r.headers["Location"], path
    assert count(url, Participant) == 1 and count(url, Response) == 1
    with session_factory(url)() as s:
        assert s.scalars(select(Study.state)).one() == "open"


def test_wrong_password_and_missing_csrf_are_refused(url, anon):
    token = csrf(anon, "/dashboard/login")
    r = anon.post(
        "/dashboard/login", data={"email": EMAIL, "password": "wrong", "csrf_token": token}
    )
    assert r.status_code == 200 and b"Wrong email or password" in r.data
    assert anon.get("/dashboard/").status_code == 302
    r = anon.post("/dashboard/login", data={"email": EMAIL, "password": PASSWORD})
    assert r.status_code == 400 and anon.get("/dashboard/").status_code == 302


def test_create_study_by_form(url, lab, rating_manifest):
    form = {
        "kind": "rating",
        "slug": "hot-cold",
        "title": "Pilot",
        "manifest": str(rating_manifest),
        "planned_n": "20",
        "lease_minutes": "30",
        "completion_url": "https://app.prolific.com/submissions/complete?cc=ABC",
        "consent_text": "Please agree.",
        "post_prompts": "What did you notice?\n\n  Anything unclear?  \n",
    }
    r = lab.post("/dashboard/studies/new", data=form)  # no CSRF token
    assert r.status_code == 400 and count(url, Study) == 0
    form["csrf_token"] = csrf(lab, "/dashboard/studies/new")
    r = lab.post("/dashboard/studies/new", data=form)
    assert r.status_code == 302 and r.headers["Location"].endswith("/dashboard/studies/hot-cold")
    page = lab.get("/dashboard/studies/hot-cold").get_data(as_text=True)
    assert "http://localhost/s/hot-cold" in page
    assert "PROLIFIC_PID={{%PROLIFIC_PID%}}&amp;STUDY_ID={{%STUDY_ID%}}" in page
    assert "planned N (20) is not a multiple of the design&#39;s 6 rows" in page
    with session_factory(url)() as s:
        study = s.scalars(select(Study)).one()
        assert (
            study.title,
            study.planned_n,
            study.lease_minutes,
            study.rows,
            study.trial_count,
        ) == ("Pilot", 20, 30, 6, 6)
        assert study.consent_text == "Please agree." and study.completion_url.endswith("cc=ABC")
        assert [c["id"] for c in study.familiarisation] == ["familiarisation-default"]
        assert study.post_prompts == ["What did you notice?", "Anything unclear?"]


def test_create_a_subset_study_and_read_post_answers(url, lab, rating_manifest):
    form = {
        "kind": "rating",
        "slug": "warm",
        "manifest": str(rating_manifest),
        "properties": "Hot, cold",
        "lease_minutes": "60",
        "post_prompts": "What helped?\nWhat confused you?",
        "csrf_token": csrf(lab, "/dashboard/studies/new"),
        **CONSENT_FILLED,
    }
    assert lab.post("/dashboard/studies/new", data=form).status_code == 302
    with session_factory(url)() as s:
        study = s.scalars(select(Study)).one()
        assert study.trial_count == 5 and {c["property"] for c in study.clips} == {"hot", "cold"}
    token = walk(lab, "warm", 5)
    r = lab.post(
        f"{API}/participants/{token}/post",
        json={"comments": "none", "answers": ["the fanning", "the rubbing"]},
    )
    assert r.status_code == 200
    with session_factory(url)() as s:
        pid = s.scalars(select(Participant.id)).one()
    page = lab.get(f"/dashboard/studies/warm/participants/{pid}").get_data(as_text=True)
    assert re.search(r"What helped\?</p>\s*<blockquote>the fanning</blockquote>", page)
    assert re.search(r"What confused you\?</p>\s*<blockquote>the rubbing</blockquote>", page)
    assert "<blockquote>none</blockquote>" in page


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"manifest": "/no/such/manifest.json"}, "no such clip manifest"),
        ({"slug": "Bad Slug"}, "must be 2-64 of a-z"),
        ({"kind": "ratings"}, "Not a valid choice"),
        ({"kind": "recognition"}, "no recognition clips"),
        ({"completion_url": "javascript:alert(1)"}, "Invalid URL"),
        ({"post_prompts": "\n".join(f"question {i}?" for i in range(11))}, "at most 10 post-study"),
        ({"properties": "hot, smely"}, "did you mean &#39;smelly&#39;?"),
        ({"properties": "fragile"}, "no rating clips"),
    ],
)
def test_create_study_errors_store_nothing(url, lab, rating_manifest, change, message):
    form = {
        "kind": "rating",
        "slug": "s1",
        "manifest": str(rating_manifest),
        "lease_minutes": "60",
        "csrf_token": csrf(lab, "/dashboard/studies/new"),
        **change,
    }
    r = lab.post("/dashboard/studies/new", data=form)
    assert r.status_code == 200 and message in r.get_data(as_text=True)
    assert count(url, Study) == 0


def test_progress_answers_delete_and_state(url, lab, make_study, rating_manifest):
    slug = make_study(url, "rating", rating_manifest, planned_n=12)
    walk(lab, slug, 6, finish=True)  # row 0: completed
    walk(lab, slug, 2)  # row 1: active
    walk(lab, slug, 1)  # row 2: will be abandoned
    with session_factory(url)() as s, s.begin():
        s.execute(
            update(Participant)
            .where(Participant.row == 2)
            .values(lease_expires_at=utcnow() - timedelta(minutes=1))
        )
    page = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert "not a multiple" not in page
    rows = re.findall(
        r"<tr><td>(\d)</td><td>(\d)</td><td>(\d)</td><td>(\d)</td><td>(\d)</td></tr>", page
    )
    assert rows[:4] == [
        ("0", "1", "1", "0", "0"),
        ("1", "1", "0", "1", "0"),
        ("2", "1", "0", "0", "1"),
        ("3", "0", "0", "0", "0"),
    ]
    assert "(abandoned)" in page
    live = lab.get(f"/dashboard/studies/{slug}/progress.json").get_json()
    assert live["state"] == "open" and live["rows"][:3] == [
        {"row": 0, "started": 1, "completed": 1, "active": 0, "abandoned": 0},
        {"row": 1, "started": 1, "completed": 0, "active": 1, "abandoned": 0},
        {"row": 2, "started": 1, "completed": 0, "active": 0, "abandoned": 1},
    ]
    with session_factory(url)() as s:
        pid = s.scalars(select(Participant.id).where(Participant.row == 1)).one()
    detail = lab.get(f"/dashboard/studies/{slug}/participants/{pid}").get_data(as_text=True)
    assert detail.count("<tr><td>") == 2 and "rating-" in detail
    token = csrf(lab, f"/dashboard/studies/{slug}/participants/{pid}")
    assert lab.post(f"/dashboard/studies/{slug}/participants/{pid}/delete").status_code == 400
    r = lab.post(f"/dashboard/studies/{slug}/participants/{pid}/delete", data={"csrf_token": token})
    assert r.status_code == 302
    assert count(url, Participant) == 2 and count(url, Response) == 7
    # Row 1 is free again, so the next arrival takes it.
    arrival = lab.post(f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    with session_factory(url)() as s:
        assert s.scalars(select(Participant.row).where(Participant.token == arrival)).one() == 1
    r = lab.post(f"/dashboard/studies/{slug}/close", data={"csrf_token": token})
    assert r.status_code == 302
    assert lab.post(f"{API}/studies/{slug}/participants", json={}).status_code == 403
    lab.post(f"/dashboard/studies/{slug}/open", data={"csrf_token": token})
    assert lab.post(f"{API}/studies/{slug}/participants", json={}).status_code == 201


def test_csv_and_zip_export(url, lab, make_study, rating_manifest):
    slug = make_study(url, "rating", rating_manifest)
    walk(lab, slug, 6, finish=True)
    r = lab.get(f"/dashboard/studies/{slug}/export/ratings.csv")
    assert r.status_code == 200 and r.mimetype == "text/csv"
    table = list(csv.DictReader(io.StringIO(r.get_data(as_text=True))))
    columns = list(table[0])
    expected = ["participant", "property", "element", "repetitions", "rating", "trial_index",
                "rt_ms", "watched_fraction", "replays", "clip_id", "answered_at",
                "playback_errors", "served_at", "simulated"]
    # Columns may be added; these keep their relative order.
    assert [c for c in columns if c in expected] == expected
    assert {row["playback_errors"] for row in table} == {"0"}
    # Every trial was fetched before it was answered, so each has a served time.
    assert all(row["served_at"] for row in table) and {r["simulated"] for r in table} == {"0"}
    assert [int(row["rating"]) for row in table] == [0, 1, 2, 0, 1, 2]
    archive = zipfile.ZipFile(io.BytesIO(lab.get(f"/dashboard/studies/{slug}/export.zip").data))
    assert sorted(archive.namelist()) == [
        "codebook.csv",
        "participants.csv",
        "ratings.csv",
        "stimuli.csv",
        "study.json",
    ]
    settings = json.loads(archive.read("study.json"))
    assert settings["kind"] == "propcomm.study-export" and settings["slug"] == slug
    assert archive.read("ratings.csv").decode() == r.get_data(as_text=True)
    stimuli = lab.get(f"/dashboard/studies/{slug}/export/stimuli.csv")
    assert stimuli.status_code == 200 and "public_id" in stimuli.get_data(as_text=True)
    assert lab.get(f"/dashboard/studies/{slug}/export/secrets.csv").status_code == 404


def figure_cache(client: FlaskClient) -> FigureCache:
    cache: FigureCache = client.application.extensions[dashboard.FIGURES]
    return cache


def test_figure_plugins_are_shown_and_failures_reported(
    url, lab, make_study, rating_manifest, monkeypatch
):
    slug = make_study(url, "rating", rating_manifest)
    walk(lab, slug, 2)
    plugins = [
        EntryPoint("analysis", "analysis.figures:dashboard_figures", "propcomm.dashboard_figures"),
        # A real callable with the wrong signature stands in for a broken plug-in.
        EntryPoint("broken", "study.design:williams", "propcomm.dashboard_figures"),
    ]
    monkeypatch.setattr(dashboard, "entry_points", lambda group: plugins)
    first = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert "Computing the figures for 2 answers" in first and "<figure>" not in first
    figure_cache(lab).wait()
    r = lab.get(f"/dashboard/studies/{slug}")
    page = r.get_data(as_text=True)
    assert r.status_code == 200 and 'data-fresh="1"' in page
    assert "broken figures" in page and "TypeError" in page
    assert "Utilities per key element" in page and 'src="data:image/png;base64,' in page


class CountingPlugin:
    """A figure plug-in that draws nothing but counts its calls and the answers it saw."""

    name = "counting"

    def __init__(self) -> None:
        self.calls: list[int] = []

    def load(self) -> Any:
        def figures(database_url: str, slug: str) -> list[tuple[str, bytes]]:
            with session_factory(database_url)() as s:
                n = int(s.scalar(select(func.count()).select_from(Response)) or 0)
            self.calls.append(n)
            return [(f"{n} answers", f"png of {n}".encode())]

        return figures


@pytest.fixture
def counting(monkeypatch) -> CountingPlugin:
    plugin = CountingPlugin()
    monkeypatch.setattr(dashboard, "entry_points", lambda group: [plugin])
    return plugin


def shown_titles(client: FlaskClient, slug: str) -> list[str]:
    page = client.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    return re.findall(r"<figcaption>([^<]*)</figcaption>", page)


def test_figures_are_computed_once_per_set_of_answers(
    url, lab, make_study, rating_manifest, counting
):
    slug = make_study(url, "rating", rating_manifest)
    walk(lab, slug, 2)
    cache = figure_cache(lab)
    assert shown_titles(lab, slug) == []  # the first view starts the work ...
    cache.wait()
    assert counting.calls == [2]
    for _ in range(3):  # ... and views without new answers reuse it
        assert shown_titles(lab, slug) == ["2 answers"]
    assert counting.calls == [2] and cache.computed == 1
    polled = lab.get(f"/dashboard/studies/{slug}/figures.json").get_json()
    assert polled["fresh"] and polled["answers"] == 2 and polled["answers_now"] == 2
    assert polled["figures"][0]["title"] == "2 answers"
    assert counting.calls == [2]

    token = walk(lab, slug, 1)
    # A new answer: the page shows the last figures at once, marked, and recomputes.
    page = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert "From 2 answers; updating for 3 answers" in page and 'data-fresh="0"' in page
    assert "<figcaption>2 answers</figcaption>" in page
    cache.wait()
    assert counting.calls == [2, 3]
    assert shown_titles(lab, slug) == ["3 answers"] and counting.calls == [2, 3]

    # Deleting a participant changes the answers too.
    with session_factory(url)() as s:
        pid = s.scalars(select(Participant.id).where(Participant.token == token)).one()
    form = {"csrf_token": csrf(lab, f"/dashboard/studies/{slug}/participants/{pid}")}
    assert lab.post(f"/dashboard/studies/{slug}/participants/{pid}/delete",
                    data=form).status_code == 302
    cache.wait()
    lab.get(f"/dashboard/studies/{slug}")
    cache.wait()
    assert counting.calls == [2, 3, 2] and shown_titles(lab, slug) == ["2 answers"]


def test_figures_are_recomputed_at_most_once_per_interval(
    url, app_for, make_study, rating_manifest, counting
):
    slug = make_study(url, "rating", rating_manifest)
    app = app_for(url, FIGURES_MIN_INTERVAL_S=3600)
    client = app.test_client()
    client.post("/dashboard/login", data={"email": EMAIL, "password": PASSWORD,
                                          "csrf_token": csrf(client, "/dashboard/login")})
    cache = figure_cache(client)
    walk(client, slug, 1)
    client.get(f"/dashboard/studies/{slug}")  # nothing stored yet: computed at once
    cache.wait()
    walk(client, slug, 1)
    for _ in range(3):
        polled = client.get(f"/dashboard/studies/{slug}/figures.json").get_json()
        assert not polled["fresh"] and polled["answers"] == 1 and polled["answers_now"] == 2
    cache.wait()
    assert counting.calls == [1] and shown_titles(client, slug) == ["1 answers"]
    for path in cache.folder.glob("study-*.json"):  # as if the interval had passed
        os.utime(path, (path.stat().st_atime - 3600, path.stat().st_mtime - 3600))
    client.get(f"/dashboard/studies/{slug}")
    cache.wait()
    assert counting.calls == [1, 2] and shown_titles(client, slug) == ["2 answers"]


def test_workers_share_the_figures(url, app_for, lab, make_study, rating_manifest, counting):
    slug = make_study(url, "rating", rating_manifest)
    walk(lab, slug, 1)
    # A second app over the same instance folder and database stands in for another
    # gunicorn worker; computing in the request makes the order of events certain.
    other = app_for(url, FIGURES_IN_BACKGROUND=False).test_client()
    token = csrf(other, "/dashboard/login")
    other.post("/dashboard/login", data={"email": EMAIL, "password": PASSWORD,
                                         "csrf_token": token})
    assert shown_titles(other, slug) == ["1 answers"] and counting.calls == [1]
    assert shown_titles(lab, slug) == ["1 answers"] and counting.calls == [1]
    assert figure_cache(lab).computed == 0 and figure_cache(other).computed == 1


def test_a_damaged_figure_file_is_computed_again(url, app_for, make_study, rating_manifest,
                                                 counting):
    slug = make_study(url, "rating", rating_manifest)
    client = app_for(url, FIGURES_IN_BACKGROUND=False).test_client()
    client.post("/dashboard/login", data={"email": EMAIL, "password": PASSWORD,
                                          "csrf_token": csrf(client, "/dashboard/login")})
    assert shown_titles(client, slug) == ["0 answers"]
    for path in figure_cache(client).folder.glob("study-*.json"):
        path.write_text('{"kind": "something else"}')
    assert shown_titles(client, slug) == ["0 answers"] and counting.calls == [0, 0]


def test_simulated_participants_get_a_banner(url, lab, make_study, rating_manifest, counting):
    slug = make_study(url, "rating", rating_manifest)
    other = make_study(url, "rating", rating_manifest, slug="people-only")
    walk(lab, slug, 1)
    walk(lab, other, 1)
    for path in ("/dashboard/", f"/dashboard/studies/{slug}", f"/dashboard/studies/{other}"):
        assert 'id="simulated-banner"' not in lab.get(path).get_data(as_text=True), path
    walk(lab, slug, 1, simulated=True)
    with session_factory(url)() as s:
        assert sorted(s.scalars(select(Participant.simulated))) == [False, False, True]
    index = lab.get("/dashboard/").get_data(as_text=True)
    banner = re.search(r'<p class="banner-simulated" id="simulated-banner"[^>]*>(.*?)</p>',
                       index, re.S)
    assert banner and re.sub(r"\s+", " ", banner.group(1)).count("1 participant in 1 study")
    assert index.count("1 simulated</span>") == 1
    page = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert re.search(r"1 of the 2 participants in this study were\s+simulated", page)
    assert page.count('badge-simulated">simulated</span>') == 1
    with session_factory(url)() as s:
        people = dict(s.execute(select(Participant.simulated, Participant.id)
                                .where(Participant.study_id == select(Study.id).where(
                                    Study.slug == slug).scalar_subquery())).all())
    bot = lab.get(f"/dashboard/studies/{slug}/participants/{people[True]}").get_data(as_text=True)
    person = lab.get(f"/dashboard/studies/{slug}/participants/{people[False]}").get_data(
        as_text=True)
    assert 'id="simulated-banner"' in bot and 'id="simulated-banner"' not in person
    assert 'id="simulated-banner"' not in lab.get(f"/dashboard/studies/{other}").get_data(
        as_text=True)
    figure_cache(lab).wait()


@pytest.mark.slow
@pytest.mark.browser
def test_the_study_page_shows_new_figures_without_a_reload(
    url, app_for, make_study, rating_manifest, counting, live_server, chromium_page
):
    slug = make_study(url, "rating", rating_manifest)
    app = app_for(url, FIGURES_MIN_INTERVAL_S=0)
    served = live_server(app)
    page = chromium_page()
    page.goto(f"{served.url}/dashboard/login")
    page.fill("input[name=email]", EMAIL)
    page.fill("input[name=password]", PASSWORD)
    page.click("form button[type=submit]")
    page.wait_for_url("**/dashboard/")
    walk(app.test_client(), slug, 2, simulated=True)
    page.goto(f"{served.url}/dashboard/studies/{slug}")
    assert page.locator("#simulated-banner").is_visible()
    assert page.locator("#figures").get_attribute("data-fresh") == "0"
    assert page.locator("#figure-list figure").count() == 0
    # The page polls figures.json and swaps the figures in once they fit the answers.
    page.wait_for_selector('#figures[data-fresh="1"]', timeout=20000)
    assert page.locator("#figure-list figcaption").all_inner_texts() == ["2 answers"]
    assert page.locator("#figures-status").inner_text() == "From 2 answers"
    assert counting.calls == [2]
    app.extensions[dashboard.FIGURES].wait()


def test_the_form_refuses_an_unfilled_default_consent_and_picks_the_language(
        url, lab, rating_manifest):
    form = {"kind": "rating", "slug": "jp", "manifest": str(rating_manifest),
            "lease_minutes": "60", "language": "ja", "researcher": "山田花子",
            "csrf_token": csrf(lab, "/dashboard/studies/new")}
    r = lab.post("/dashboard/studies/new", data=form)
    page = r.get_data(as_text=True)
    assert r.status_code == 200 and count(url, Study) == 0
    assert "leaves {institution}, {contact}, {retention} unfilled" in page
    form.update(institution="例大学", contact="yamada@example.jp", retention="5年間",
                title="Pilot")
    r = lab.post("/dashboard/studies/new", data=form, follow_redirects=True)
    page = r.get_data(as_text=True)
    assert "Warning: the title has no Japanese characters" in page
    with session_factory(url)() as s:
        study = s.scalars(select(Study)).one()
        assert study.consent_text.startswith("例大学の山田花子が行う研究")
        assert "ロボット" in study.post_prompts[0]

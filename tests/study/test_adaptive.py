"""Adaptive rating studies: creation, enrolment by value of information, trial lists, export."""

from __future__ import annotations

import csv
import re
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import select

from analysis.bots import Walker, httpx_transport
from analysis.bots import run as bots_run
from study.cli import study_group
from study.db import session_factory
from study.models import Participant, Response, Study
from study.trial_types.rating import design

from .conftest import RATING_CLIPS
from .test_browser import (  # noqa: F401  (fixtures of the Chromium session)
    browser,
    consent_and_demographics,
    page_for,
    participant_rows,
    post_questions,
    rating_set,
    scene,
    served,
    wait_for_trial,
    wait_until_answerable,
)
from .test_browser import new_study as browser_study
from .test_cli import run, studies
from .walks import Person, walk


def test_study_create_adaptive_stores_k_and_counts_k_trials(sqlite_url, rating_manifest):
    r = run(study_group, ["create", "--kind", "rating", "--slug", "adapt", "--clips",
                          str(rating_manifest), "--adaptive", "--clips-per-participant", "3",
                          "--catch-trials", "1"], sqlite_url)
    assert r.exit_code == 0, r.output
    assert "adaptive: 3 of 6 clips each" in r.output
    with session_factory(sqlite_url)() as s:
        study = s.scalars(select(Study)).one()
        assert study.adaptive == {"clips_per_participant": 3}
        assert study.trial_count == 4  # three clips and one catch trial


def test_study_create_adaptive_defaults_to_a_third_of_the_clips(sqlite_url, rating_manifest):
    r = run(study_group, ["create", "--kind", "rating", "--slug", "adapt", "--clips",
                          str(rating_manifest), "--adaptive"], sqlite_url)
    assert r.exit_code == 0, r.output
    with session_factory(sqlite_url)() as s:
        study = s.scalars(select(Study)).one()
        assert study.adaptive == {"clips_per_participant": 2} and study.trial_count == 2


def test_bad_adaptive_settings_are_refused_and_nothing_is_created(
        sqlite_url, rating_manifest, small_recognition_manifest):
    cases = [
        (["--kind", "recognition", "--clips", str(small_recognition_manifest), "--adaptive"],
         "adaptive: applies to rating studies only, not a recognition study"),
        (["--kind", "rating", "--clips", str(rating_manifest), "--adaptive",
          "--clips-per-participant", "7"],
         "clips_per_participant: clips per participant 7 is more than the study's 6 clips"),
        (["--kind", "rating", "--clips", str(rating_manifest), "--adaptive",
          "--clips-per-participant", "1"], "below the 2 that counterbalancing positions needs"),
        (["--kind", "rating", "--clips", str(rating_manifest), "--clips-per-participant", "3"],
         "clips_per_participant: applies to adaptive studies only"),
        (["--kind", "rating", "--clips", str(rating_manifest), "--adaptive",
          "--clips-per-participant", "2", "--catch-trials", "2"],
         "catch_trials: catch_trials must be 0..1"),
    ]
    for args, message in cases:
        r = run(study_group, ["create", "--slug", "bad", *args], sqlite_url)
        assert r.exit_code != 0 and message in r.output, (args, r.output)
    assert studies(sqlite_url) == 0


def _clips() -> list[dict]:
    return [{"id": f"c{i}", "kind": "rating", "property": p, "element": e, "repetitions": r}
            for i, (p, e, r) in enumerate(RATING_CLIPS)]


def test_chosen_clips_keep_the_rows_counterbalanced_order():
    clips = _clips()
    chosen = {"c0", "c2", "c3", "c5"}
    for row in range(design.rows(clips)):
        full = [t.clip_id for t in design.trials(clips, row, key="k")]
        restricted = [t.clip_id for t in design.trials(clips, row, key="k", chosen=chosen)]
        assert restricted == [c for c in full if c in chosen]
        assert [t.index for t in design.trials(clips, row, key="k", chosen=chosen)] == [0, 1, 2, 3]


def _joined(url: str, slug: str) -> list[Participant]:
    with session_factory(url)() as s:
        study = s.scalars(select(Study).where(Study.slug == slug)).one()
        return list(s.scalars(select(Participant).where(Participant.study_id == study.id)
                              .order_by(Participant.id)))


@pytest.mark.slow
def test_an_adaptive_study_walks_end_to_end_over_http(
        db_url, app, live_server, new_study, rating_manifest, tmp_path):
    slug = new_study("rating", rating_manifest, adaptive=True, clips_per_participant=2)
    server = live_server(app)
    # Three arrivals at once: each allocation sees the clips in flight before it.
    walkers = [Walker(slug, Person(rating=r), simulated=False) for r in (-1, 1, 2)]
    with ThreadPoolExecutor(3) as pool:
        list(pool.map(lambda w: _run_http(server.url, w, "ready"), walkers))
    first = _joined(db_url, slug)
    assert [len(p.clip_ids or []) for p in first] == [2, 2, 2]
    assert all(len(set(p.clip_ids or [])) == 2 for p in first)
    assert len({frozenset(p.clip_ids or []) for p in first}) == 3
    with ThreadPoolExecutor(3) as pool:
        list(pool.map(lambda w: _run_http(server.url, w, "done"), walkers))
    assert all(w.finished and not w.refusals for w in walkers)
    # A later arrival is allocated against the three committed participants' answers.
    late = Walker(slug, Person(), simulated=False)
    _run_http(server.url, late, "done")
    people = _joined(db_url, slug)
    with session_factory(db_url)() as s:
        for person in people:
            rows = list(s.scalars(select(Response).where(Response.participant_id == person.id)
                                  .order_by(Response.trial_index)))
            assert [r.clip_id for r in rows] == person.clip_ids  # each answered once, in order
    r = run(study_group, ["export", "--slug", slug, "--out", str(tmp_path / "out")], db_url)
    assert r.exit_code == 0, r.output
    with open(tmp_path / "out" / "ratings.csv", newline="") as f:
        exported = list(csv.DictReader(f))
    assert len(exported) == 8
    by_label: dict[str, list[str]] = {}
    for row in exported:
        by_label.setdefault(row["participant"], []).append(row["clip_id"])
    assert sorted(by_label.values()) == sorted(p.clip_ids or [] for p in people)


def _run_http(base: str, walker: Walker, until: str) -> None:
    with httpx.Client(base_url=base, timeout=60.0) as client:
        bots_run(walker, httpx_transport(client), until=until)
    assert not walker.refusals, walker.refusals


@pytest.mark.slow
def test_the_dashboard_shows_an_adaptive_studys_plan_stability(
        sqlite_url, app_for, make_study, rating_manifest, monkeypatch):
    from study.dashboard import views
    from study.dashboard.auth import create_user

    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, "lab@example.org", "correct horse battery")
    slug = make_study(sqlite_url, "rating", rating_manifest, adaptive=True,
                      clips_per_participant=3)
    monkeypatch.setattr(views, "entry_points", lambda group: [])
    app = app_for(sqlite_url, FIGURES_IN_BACKGROUND=False)
    client = app.test_client()
    for rating in (2, -1):
        walk(client, slug, Person(rating=rating))
    page = client.get("/dashboard/login").get_data(as_text=True)
    token = re.search(r'name="csrf_token" type="hidden" value="([^"]+)"', page) or re.search(
        r'name="csrf_token" value="([^"]+)"', page)
    assert token
    client.post("/dashboard/login", data={"email": "lab@example.org",
                                          "password": "correct horse battery",
                                          "csrf_token": token.group(1)})
    page = client.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert "each participant rates the 3 of the 6 clips" in page
    caption = re.findall(r"<figcaption>([^<]*)</figcaption>", page)
    assert len(caption) == 1 and caption[0].startswith(
        "Plan stability from 6 ratings: chance that any of the 40 plans changes: ")
    assert caption[0].endswith("not stable yet") and 'src="data:image/png;base64,' in page


@pytest.mark.slow
def test_the_loop_runs_its_rating_study_adaptively_with_bots(tmp_path, rating_manifest):
    from analysis.orchestrate.loop import LoopSettings, collect, create_study, serve_study
    from study.db import upgrade

    database = f"sqlite:///{tmp_path / 'loop.db'}"
    settings = LoopSettings(out=tmp_path / "loop", database_url=database, name="ad", n=3,
                            adaptive=True, clips_per_participant=2, concurrency=3)
    upgrade(database)
    create_study(settings, "rating", settings.rating_slug, rating_manifest,
                 adaptive=settings.adaptive)
    with serve_study(database, "127.0.0.1", 0, bots_only=True) as url:
        summary = collect(settings, settings.rating_slug, rating_manifest, url)
    assert summary is not None and summary.answers == 3 * 2
    people = _joined(database, settings.rating_slug)
    assert len(people) == 3 and all(p.simulated and len(set(p.clip_ids or [])) == 2
                                    for p in people)


def test_clips_per_participant_needs_the_adaptive_loop(tmp_path):
    from analysis.orchestrate.loop import LoopError, LoopSettings

    with pytest.raises(LoopError, match="add --adaptive"):
        LoopSettings(out=tmp_path, database_url="sqlite://", name="x", clips_per_participant=3)


@pytest.mark.slow
@pytest.mark.browser
def test_an_adaptive_rating_session_in_chromium(
        served, sqlite_url, page_for, rating_set):  # noqa: F811  (fixtures imported above)
    # Hot and cold: the clips the planner offers (it has no "hold stiffly" for heavy).
    browser_study(sqlite_url, "rating", rating_set, "adapt", consent_text="Ratings only.",
                  properties=("hot", "cold"), adaptive=True, clips_per_participant=3)
    page = page_for()
    page.goto(f"{served.url}/s/adapt")
    page.click("#start")
    consent_and_demographics(page, "Ratings only.")
    for index in range(3):
        wait_for_trial(page, index + 1)
        assert page.locator(".progress").inner_text() == f"Video {index + 1} of 3"
        wait_until_answerable(page, "rating-set")
        page.check(f"#rating-set input[value='{index - 1}']")
        page.click("#submit-answer")
    code = post_questions(page)
    [person] = participant_rows(sqlite_url)
    assert person.state == "done" and person.completion_code == code
    assert len(set(person.clip_ids or [])) == 3
    assert [r.clip_id for r in person.responses] == person.clip_ids
    assert [r.rating for r in person.responses] == [-1, 0, 1]
    assert page.errors == []

"""Playwright drives one lab session's console, tablet and display together in Chromium."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from planner.plan import plan_all
from study import create_app
from study.dashboard.auth import create_user
from study.db import session_factory
from study.design import PROPERTIES
from study.models import InterviewNote, LabEvent, LabSession, Participant
from study.studies import StudySettings, create_study

from .conftest import write_clip
from .manifests import rating_entries, recognition_entries, write_manifest
from .test_browser import browser  # noqa: F401 - fixture (one Chromium per module)

pytestmark = [pytest.mark.slow, pytest.mark.browser]

EMAIL, PASSWORD = "lab@example.org", "correct horse battery"
CONSOLE_VIEW = {"width": 1280, "height": 900}
TABLET_VIEW = {"width": 1024, "height": 768}
DISPLAY_VIEW = {"width": 640, "height": 360}
QUESTIONS = ("Which demonstrations were easiest to read?", "Did more motion make it clearer?")
RATIOS, SHOWN = (1.0, 3.0), ("heavy", "light")


def screenshot(page: Any, name: str, docs: str | None = None, full_page: bool = False) -> None:
    """Save a screenshot as an artifact, and as the docs' image when asked to refresh it."""
    folder = Path(os.environ.get("PROPCOMM_ARTIFACTS") or "test-artifacts")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    if docs and os.environ.get("PROPCOMM_UPDATE_SCREENSHOTS") == "1":
        target = Path(__file__).resolve().parents[2] / "docs" / docs
        target.write_bytes(path.read_bytes())


@pytest.fixture(scope="module")
def planned_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return a recognition manifest of tiny clips that carry the planner's real plans."""
    folder = tmp_path_factory.mktemp("lab-recog")
    source = folder / "source.mp4"
    write_clip(source, size=(160, 90), frames=8)  # 0.8 s at 10 fps
    plans = {(p.property, p.time_ratio): p.to_dict() for p in plan_all(SHOWN, RATIOS)}
    clips = recognition_entries(RATIOS, SHOWN)
    for clip in clips:
        clip.update(plan=plans[(clip["property"], clip["time_ratio"])], duration_s=0.8,
                    width=160, height=90)
    return write_manifest(folder, "recognition", clips, source)


@pytest.fixture(scope="module")
def rating_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return a rating manifest of four tiny clips (no plans: rating clips carry none)."""
    folder = tmp_path_factory.mktemp("lab-rating")
    source = folder / "source.mp4"
    write_clip(source, size=(160, 90), frames=8)
    clips = rating_entries([("hot", "fan", 1), ("hot", "fan", 2), ("light", "raise and lower", 1),
                            ("light", "rotate", 1)])
    for clip in clips:
        clip.update(duration_s=0.8, width=160, height=90)
    return write_manifest(folder, "rating", clips, source)


@pytest.fixture
def page_for(browser: Any) -> Iterator[Any]:  # noqa: F811 - the imported fixture
    """Return a function opening a page in its own context (its own device) that records errors."""
    contexts: list[Any] = []

    def open_page(viewport: dict[str, int]) -> Any:
        context = browser.new_context(viewport=viewport)
        contexts.append(context)
        page = context.new_page()
        page.set_default_timeout(20000)
        page.errors = []  # type: ignore[attr-defined]
        page.on("console", lambda m: m.type == "error" and page.errors.append(m.text))
        page.on("pageerror", lambda e: page.errors.append(str(e)))
        page.on("response", lambda r: r.status >= 400 and page.errors.append(f"{r.status} {r.url}"))
        return page

    yield open_page
    for context in contexts:
        context.close()


#: Each study kind's answer fieldset on the tablet.
FIELDSET = {"recognition": "chosen-set", "rating": "rating-set"}


def locked(page: Any, kind: str) -> bool:
    """Tell whether the tablet's answer is locked."""
    return bool(page.eval_on_selector(f"#{FIELDSET[kind]}", "f => f.disabled"))


def start_session(console: Any, url: str) -> tuple[str, str]:
    """Log in, start a lab session from the study page; return the tablet and display URLs."""
    console.goto(f"{url}/dashboard/login")
    console.fill("input[name=email]", EMAIL)
    console.fill("input[name=password]", PASSWORD)
    console.click("form button[type=submit]")
    console.wait_for_url("**/dashboard/")
    console.goto(f"{url}/dashboard/studies/lab")
    console.fill("#start-lab input[name=label]", "L01")
    console.click("#start-lab-button")
    console.wait_for_url("**/lab/*/console")
    tablet_url = console.locator("#tablet-link").get_attribute("href")
    display_url = console.locator("#display-link").get_attribute("href")
    assert tablet_url and display_url and "/lab/" in tablet_url
    return tablet_url, display_url


def pass_pre_trial_steps(tablet: Any) -> None:
    """Give consent, the two questions and begin on the tablet."""
    tablet.locator("#step-consent").wait_for(state="visible")
    tablet.check("#agree")
    tablet.click("#consent-form button[type=submit]")
    tablet.locator("#step-demographics").wait_for(state="visible")
    tablet.fill("#age", "41")
    tablet.select_option("#gender", "male")
    tablet.click("#demographics-form button[type=submit]")
    tablet.locator("#step-instructions").wait_for(state="visible")
    assert tablet.locator("video").count() == 0  # no familiarisation videos in the lab
    tablet.click("#begin")


def check_demonstration(console: Any, kind: str, index: int) -> None:
    """Check that the console shows trial `index`'s demonstration with its plan's source."""
    console.wait_for_selector(f"#demo-{index}:not([hidden])")
    demo = console.locator(f"#demo-{index}").inner_text()
    if kind == "recognition":
        assert "From the clip manifest's plan" in demo and "grasp" in demo
    else:  # the rated element, with its stage from the catalogue
        assert "From the catalogue" in demo and re.search(r"prepare|handle", demo)


def release(console: Any, tablet: Any, display: Any, kind: str, mode: str) -> None:
    """Release the shown trial by the mode's button and wait until the tablet unlocks."""
    if mode == "performed":
        console.click("#performed:not([disabled])")
    else:
        assert display.locator("#display-clip").is_hidden()
        console.click("#play-display:not([disabled])")
        display.wait_for_selector("#display-clip:not([hidden])")
        assert locked(tablet, kind)  # the clip is still playing
        # A second press would restart the clip: the button waits for its end.
        assert console.locator("#play-display").is_disabled()
    tablet.wait_for_function("(id) => !document.getElementById(id).disabled",
                             arg=FIELDSET[kind])
    if mode == "display":
        display.wait_for_selector("#display-clip", state="hidden")
    assert tablet.locator("#lab-wait-title").inner_text() == "Please answer now."


def pick_answer(tablet: Any, kind: str, index: int) -> str:
    """Choose trial `index`'s answer on the tablet; return it as stored."""
    if kind == "recognition":
        values = tablet.eval_on_selector_all("#choices input", "xs => xs.map(x => x.value)")
        assert values == list(PROPERTIES)
        chosen = PROPERTIES[(index * 3) % 8]
        tablet.check(f"#choices input[value='{chosen}']")
        return chosen
    assert tablet.locator("#property-name").inner_text() in ("HOT", "LIGHT")
    chosen = str(index - 1)
    tablet.check(f"#rating-set input[value='{chosen}']")
    return chosen


def reload_every_page(console: Any, tablet: Any, display: Any, kind: str) -> None:
    """Reload the three pages after trial 2's answer: each resumes at trial 3, locked."""
    third = "() => document.getElementById('trial-number').textContent" \
            ".startsWith('Demonstration 3')"
    tablet.wait_for_function(third)
    tablet.reload()
    tablet.wait_for_function(third)
    assert locked(tablet, kind)
    console.reload()
    console.wait_for_selector("#demo-2:not([hidden])")
    display.reload()


def interview_and_close(console: Any, tablet: Any) -> None:
    """Write the interview notes, finish the closing questions and close the session."""
    console.fill("#note-0", "The light ones: raise and lower.")
    saved = "(id) => document.getElementById(id).textContent.startsWith('saved')"
    console.wait_for_function(saved, arg="note-0-status")
    console.fill("#note-1", "Not always.")
    console.click("button.save-note[data-question='1']")
    console.wait_for_function(saved, arg="note-1-status")
    prompts = tablet.locator("textarea.prompt")
    for i in range(prompts.count()):
        prompts.nth(i).fill(f"answer {i}")
    tablet.click("#post-form button[type=submit]")
    tablet.locator("#step-done").wait_for(state="visible")
    console.wait_for_function("() => document.getElementById('lab-step').textContent === 'done'")
    close_and_reopen(console, tablet)


def close_and_reopen(console: Any, tablet: Any) -> None:
    """Close after the console's question (once kept open), see the tablet end, reopen, close."""
    token = tablet.eval_on_selector("#session", "s => s.dataset.token")
    console.click("#close-lab")
    console.locator("#close-confirm").wait_for(state="visible")
    console.click("#close-cancel")  # asked first: keeping it open changes nothing
    console.locator("#close-confirm").wait_for(state="hidden")
    assert console.locator("#lab-closed-badge").is_hidden()
    console.click("#close-lab")
    console.click("#close-confirmed")
    console.locator("#lab-closed-badge").wait_for(state="visible")
    # The tablet says so by itself, and again after a reload, without the session's token.
    tablet.locator("#step-ended").wait_for(state="visible")
    assert "This session has ended" in tablet.locator("#step-ended").inner_text()
    tablet.reload()
    tablet.locator("#step-ended").wait_for(state="visible")
    assert token not in tablet.content() and tablet.locator("#session").count() == 0
    # Reopened, the tablet goes back to where the participant was (its page reloads itself).
    console.click("#reopen-lab")
    console.locator("#lab-closed-badge").wait_for(state="hidden")
    tablet.locator("#step-done").wait_for(state="visible")
    console.click("#close-lab")
    console.click("#close-confirmed")
    console.locator("#lab-closed-badge").wait_for(state="visible")
    tablet.locator("#step-ended").wait_for(state="visible")


def check_stored(url: str, kind: str, mode: str, chosen: dict[int, str]) -> None:
    """Check the stored session: releases by the mode, answers, reaction times and notes."""
    with session_factory(url)() as s:
        lab = s.scalars(select(LabSession)).one()
        person: Participant = lab.participant
        assert lab.closed_at is not None and person.lab and person.state == "done"
        releases = {e.trial_index: e for e in lab.events if e.event == "released"}
        assert sorted(releases) == [0, 1, 2, 3]
        assert {e.how for e in releases.values()} == {mode}
        kinds = [e.event for e in lab.events]
        if mode == "display":
            assert kinds.count("play_requested") == 4 and kinds.count("clip_ended") == 4
        else:
            assert kinds.count("performed") == 4 and "play_requested" not in kinds
        for r in person.responses:
            assert (r.chosen if kind == "recognition" else str(r.rating)) == chosen[r.trial_index]
            assert r.served_at == releases[r.trial_index].at  # served at the release
            # Measured from the release, so never longer than the server saw from the
            # release to the answer (1 ms for the tablet's rounding); a tablet counting
            # from when it showed the locked question would report more.
            span_ms = (r.answered_at - r.served_at).total_seconds() * 1000
            assert r.rt_ms is not None and 0 <= r.rt_ms <= span_ms + 1, (r.rt_ms, span_ms)
        notes = [n.text for n in s.scalars(select(InterviewNote)
                                           .order_by(InterviewNote.question_index))]
        assert notes == ["The light ones: raise and lower.", "Not always."]
        assert s.scalars(select(LabEvent)).first() is not None


@pytest.mark.parametrize(("kind", "mode"), [("recognition", "performed"),
                                            ("recognition", "display"),
                                            ("rating", "display")])
def test_a_lab_session_runs_on_console_tablet_and_display(
    sqlite_url, live_server, page_for, planned_set, rating_set, kind, mode
):
    manifest = planned_set if kind == "recognition" else rating_set
    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
        create_study(s, StudySettings(kind=kind, slug="lab", manifest=str(manifest),
                                      title=f"{kind.capitalize()} in the lab",
                                      interview_questions=QUESTIONS))
    served = live_server(create_app({
        "SECRET_KEY": "lab-browser", "DATABASE_URL": sqlite_url, "LAB_POLL_MS": 200,
        "LAB_CONSOLE_POLL_MS": 300, "JOIN_RATE_LIMIT": "1000 per minute",
    }))
    console = page_for(CONSOLE_VIEW)
    tablet_url, display_url = start_session(console, served.url)
    display = page_for(DISPLAY_VIEW)
    display.goto(display_url)
    tablet = page_for(TABLET_VIEW)
    tablet.goto(tablet_url)
    # Before the trials the console shows the first demonstration to prepare; no release.
    console.locator("#demo-0").wait_for(state="visible")
    assert console.locator("#performed").is_disabled()
    pass_pre_trial_steps(tablet)
    shots = mode == "performed" and kind == "recognition"
    chosen: dict[int, str] = {}
    for index in range(4):
        tablet.locator("#step-trial").wait_for(state="visible")
        tablet.wait_for_function(
            "(n) => document.getElementById('trial-number').textContent"
            ".startsWith('Demonstration ' + n)", arg=index + 1)
        assert locked(tablet, kind) and tablet.locator("#submit-answer").is_disabled()
        assert tablet.locator("#lab-wait-title").inner_text() == "Please watch the robot."
        check_demonstration(console, kind, index)
        if index == 1 and shots:
            screenshot(console, "lab-console", docs="screenshot-lab-console.png",
                       full_page=True)
        release(console, tablet, display, kind, mode)
        chosen[index] = pick_answer(tablet, kind, index)
        if index == 1 and shots:
            screenshot(tablet, "lab-tablet", docs="screenshot-lab-tablet.png")
        tablet.click("#submit-answer")
        if index == 1:
            reload_every_page(console, tablet, display, kind)
    # The answers appear on the console only now, after the last trial.
    tablet.locator("#step-post").wait_for(state="visible")
    console.wait_for_selector("#answers:not([hidden])")
    assert console.locator("#answer-rows tr").count() == 4
    interview_and_close(console, tablet)
    display.locator("#display-ended").wait_for(state="visible")  # the display says so too
    check_stored(sqlite_url, kind, mode, chosen)
    for page in (console, tablet, display):
        assert page.errors == [], page.errors
    assert re.search(r"/lab/[^/]+/tablet$", tablet_url)


def test_the_display_reports_a_clip_end_until_the_network_lets_it_through(
    sqlite_url, live_server, page_for, rating_set
):
    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
        create_study(s, StudySettings(kind="rating", slug="lab", manifest=str(rating_set)))
    served = live_server(create_app({
        "SECRET_KEY": "lab-browser", "DATABASE_URL": sqlite_url, "LAB_POLL_MS": 200,
        "LAB_CONSOLE_POLL_MS": 300,
    }))
    console = page_for(CONSOLE_VIEW)
    tablet_url, display_url = start_session(console, served.url)
    display = page_for(DISPLAY_VIEW)
    # The first reports are lost (a lab network down for longer than ten seconds).
    lost: list[str] = []

    def drop_some(route: Any) -> None:
        if len(lost) < 21:
            lost.append(route.request.url)
            route.abort()
        else:
            route.continue_()

    display.route("**/trials/0/ended", drop_some)
    display.goto(display_url)
    tablet = page_for(TABLET_VIEW)
    tablet.goto(tablet_url)
    pass_pre_trial_steps(tablet)
    tablet.locator("#step-trial").wait_for(state="visible")
    console.click("#play-display:not([disabled])")
    tablet.wait_for_function("(id) => !document.getElementById(id).disabled",
                             arg=FIELDSET["rating"], timeout=40000)
    assert len(lost) == 21
    with session_factory(sqlite_url)() as s:
        events = [e.event for e in s.scalars(select(LabEvent).order_by(LabEvent.id))]
    assert events == ["play_requested", "clip_ended", "released"]
    display.errors.clear()  # the aborted requests, as the browser logs them
    for page in (console, tablet):
        assert page.errors == [], page.errors

"""Playwright drives Debian's Chromium through real served sessions of both kinds."""

from __future__ import annotations

import csv
import io
import os
import re
import shutil
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import imageio_ffmpeg
import numpy as np
import pytest
from sqlalchemy import select, update

from study import create_app
from study.dashboard.auth import create_user
from study.db import session_factory
from study.design import PROPERTIES
from study.models import Participant, utcnow
from study.participant.pages import ANSWER_ALLOWANCE_S, FIXED_STEPS_S
from study.participant.service import VIEWING_TOLERANCE_S
from study.stimuli import public_id
from study.studies import StudySettings, create_study

from .manifests import entry as manifest_entry
from .manifests import rating_entries, recognition_entries, write_manifest

pytestmark = [pytest.mark.slow, pytest.mark.browser]

SIZE = (160, 90)
FPS, FRAMES = 8, 8  # one-second clips
VIEWPORT = {"width": 1280, "height": 800}
EMAIL, PASSWORD = "lab@example.org", "correct horse battery"
RATING_CLIPS = [
    ("hot", "fan", 1),
    ("hot", "fan", 2),
    ("cold", "rub", 1),
    ("cold", "rub", 2),
    ("heavy", "jitter while move", 1),
    ("heavy", "hold stiffly", 1),
]
# Records, before trial.js reacts, whether the answer was still locked when a clip ended.
ENDED_PROBE = """
window.__ended = [];
document.addEventListener("ended", (event) => {
  const locked = document.getElementById("rating-set") || document.getElementById("chosen-set");
  window.__ended.push({ id: event.target.id, src: event.target.currentSrc,
                        locked: locked ? locked.disabled : null });
}, true);
"""


def chromium_path() -> str:
    """Return the Chromium to drive; skip when there is none, fail when one is misnamed."""
    chosen = os.environ.get("PROPCOMM_CHROMIUM")
    if chosen:
        found = chosen if Path(chosen).exists() else shutil.which(chosen)
        if not found:
            pytest.fail(f"PROPCOMM_CHROMIUM={chosen} does not exist")
        return found
    if not Path("/usr/bin/chromium").exists():
        pytest.skip("no Chromium: PROPCOMM_CHROMIUM is unset and /usr/bin/chromium is missing")
    return "/usr/bin/chromium"


def artifacts() -> Path:
    """Return the folder screenshots go to (PROPCOMM_ARTIFACTS or ./test-artifacts)."""
    folder = Path(os.environ.get("PROPCOMM_ARTIFACTS") or "test-artifacts")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def screenshot(page: Any, name: str, readme: str | None = None) -> None:
    """Save a screenshot as an artifact, and as the README image when asked to refresh it."""
    path = artifacts() / f"{name}.png"
    page.screenshot(path=str(path))
    if readme and os.environ.get("PROPCOMM_UPDATE_SCREENSHOTS") == "1":
        target = Path(__file__).resolve().parents[2] / "docs" / readme
        target.write_bytes(path.read_bytes())


def scene_clip(path: Path, seed: int) -> None:
    """Write a one-second H.264 clip of a gripper lifting a box off a table."""
    w, h = SIZE
    rng = np.random.default_rng(seed)
    tint = rng.integers(0, 40, size=3)
    writer = imageio_ffmpeg.write_frames(
        str(path),
        SIZE,
        fps=FPS,
        codec="libx264",
        pix_fmt_out="yuv420p",
        macro_block_size=1,
        output_params=["-movflags", "+faststart"],
    )
    writer.send(None)
    for i in range(FRAMES):
        frame = np.empty((h, w, 3), dtype=np.uint8)
        frame[:] = np.linspace(235, 200, h, dtype=np.uint8)[:, None, None]
        frame[:, :, 2] = np.minimum(255, frame[:, :, 2] + 10)
        frame[62:, :] = (120 + tint[0], 96 + tint[1], 72)  # table top
        frame[68:, :] = (92, 72, 56)
        lift, shift = int(14 * i / (FRAMES - 1)), int(30 * i / (FRAMES - 1))
        x0, y0 = 50 + shift, 42 - lift
        frame[y0 : y0 + 20, x0 : x0 + 28] = (196, 140 + tint[2], 70)  # the box
        frame[y0 + 2 : y0 + 4, x0 + 2 : x0 + 26] = (220, 170, 100)
        frame[y0 - 14 : y0 - 4, x0 + 11 : x0 + 17] = (70, 74, 84)  # wrist
        frame[y0 - 6 : y0 + 8, x0 - 3 : x0] = (90, 94, 104)  # fingers
        frame[y0 - 6 : y0 + 8, x0 + 28 : x0 + 31] = (90, 94, 104)
        frame[y0 - 6 : y0 - 3, x0 - 3 : x0 + 31] = (90, 94, 104)
        frame[: y0 - 14, x0 + 12 : x0 + 16] = (60, 64, 74)  # arm
        writer.send(frame.tobytes())
    writer.close()


def entry(clip_id: str, kind: str, **fields: Any) -> dict[str, Any]:
    """Return one manifest record for a clip made by scene_clip."""
    fields = {"duration_s": FRAMES / FPS, **fields}
    return manifest_entry(clip_id, kind, width=SIZE[0], height=SIZE[1], fps=FPS, **fields)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return one generated scene clip the manifests copy."""
    path = tmp_path_factory.mktemp("scene") / "scene.mp4"
    scene_clip(path, seed=3)
    return path


@pytest.fixture(scope="module")
def rating_set(tmp_path_factory: pytest.TempPathFactory, scene: Path) -> Path:
    """Return a rating manifest of five clips over three properties, plus familiarisation."""
    clips = rating_entries(RATING_CLIPS, entry)
    return write_manifest(tmp_path_factory.mktemp("b-rating"), "rating", clips, scene)


@pytest.fixture(scope="module")
def recognition_set(tmp_path_factory: pytest.TempPathFactory, scene: Path) -> Path:
    """Return a two-ratio by two-property recognition manifest."""
    clips = recognition_entries((1.0, 3.0), ("heavy", "light"), entry)
    clips.append(entry("familiarisation-default", "familiarisation"))
    return write_manifest(tmp_path_factory.mktemp("b-recog"), "recognition", clips, scene)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Launch headless Chromium once for the module."""
    executable = chromium_path()
    sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright

    with sync_playwright() as pw:
        # Default autoplay policy, as participants have it: muted clips may play.
        instance = pw.chromium.launch(executable_path=executable)
        yield instance
        instance.close()


@pytest.fixture
def page_for(browser: Any) -> Iterator[Any]:
    """Return a function opening a fresh 1280x800 page that records console errors."""
    contexts: list[Any] = []

    def open_page() -> Any:
        context = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
        context.add_init_script(ENDED_PROBE)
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


def serve(live_server: Any, url: str, **config: Any) -> Any:
    """Start a live server over a database, polling progress quickly."""
    return live_server(
        create_app(
            {
                "SECRET_KEY": "browser-test",
                "DATABASE_URL": url,
                "PROGRESS_POLL_MS": 300,
                "JOIN_RATE_LIMIT": "1000 per minute",
                **config,
            }
        )
    )


@pytest.fixture
def served(sqlite_url: str, live_server: Any) -> Any:
    """Return a live server over a fresh SQLite database."""
    return serve(live_server, sqlite_url)


def new_study(url: str, kind: str, manifest: Path, slug: str, **settings: Any) -> None:
    """Create a study directly in the database."""
    with session_factory(url)() as s, s.begin():
        create_study(s, StudySettings(kind=kind, slug=slug, manifest=str(manifest), **settings))


def participant_rows(url: str) -> list[Participant]:
    """Load every participant with their answers."""
    with session_factory(url)() as s:
        people = list(s.scalars(select(Participant).order_by(Participant.id)))
        for p in people:
            _ = p.responses, p.study.clips
        s.expunge_all()
    return people


def consent_and_demographics(
    page: Any, consent: str, familiarisation: int = 1, shots: str | None = None
) -> None:
    """Pass the consent and demographics steps as a participant would."""
    page.locator("#step-consent").wait_for(state="visible")
    if shots:
        screenshot(page, f"{shots}-1-consent")
    assert consent in page.locator(".consent-text").inner_text()
    page.click("#consent-form button[type=submit]")
    assert page.locator("#step-consent").is_visible()  # the box must be ticked first
    page.check("#agree")
    page.click("#consent-form button[type=submit]")
    page.locator("#step-demographics").wait_for(state="visible")
    page.fill("#age", "34")
    page.select_option("#gender", "female")
    if shots:
        screenshot(page, f"{shots}-2-demographics")
    page.click("#demographics-form button[type=submit]")
    page.locator("#step-instructions").wait_for(state="visible")
    assert page.locator("video.familiarisation").count() == familiarisation
    if shots:
        screenshot(page, f"{shots}-3-instructions")
    page.click("#begin")


def wait_for_trial(page: Any, number: int) -> None:
    """Wait until the trial with this 1-based number is on screen."""
    page.locator("#step-trial").wait_for(state="visible")
    # "Video n" in the page's language (its page-text block says how).
    page.wait_for_function(
        "(n) => document.getElementById('trial-number').textContent === JSON.parse("
        "document.getElementById('page-text').textContent).video_number.replace('%(number)s', n)",
        arg=number,
    )


def wait_until_answerable(page: Any, fieldset: str) -> None:
    """Wait until the clip has ended and the answer fieldset is enabled."""
    page.wait_for_function("(id) => !document.getElementById(id).disabled", arg=fieldset)


def post_questions(page: Any) -> str:
    """Answer the post-study prompts and return the completion code shown."""
    page.locator("#step-post").wait_for(state="visible")
    prompts = page.locator("textarea.prompt")
    for i in range(prompts.count()):
        prompts.nth(i).fill(f"answer {i}")
    page.fill("#comments", "smooth motions")
    page.click("#post-form button[type=submit]")
    page.locator("#step-done").wait_for(state="visible")
    return str(page.locator("#completion-code").inner_text())


def test_rating_session_in_chromium(served, sqlite_url, page_for, rating_set):
    slug = "rate"
    new_study(
        sqlite_url,
        "rating",
        rating_set,
        slug,
        consent_text="We record ratings only.",
        completion_url=f"{served.url}/healthz?cc={{code}}",
    )
    page = page_for()
    page.goto(f"{served.url}/s/{slug}?PROLIFIC_PID=pp-1&STUDY_ID=st-1&SESSION_ID=se-1")
    page.click("#start")
    consent_and_demographics(page, "We record ratings only.", shots="rating")
    given, shown, preloads = answer_rating_trials(page)
    page.locator("#step-post").wait_for(state="visible")
    ended = page.evaluate("window.__ended.filter(e => e.id === 'clip').map(e => e.locked)")
    # Each clip's first end found the scale locked; only the replay of trial 2 did not.
    assert ended == [True, True, False, True, True, True, True]
    code = post_questions(page)
    screenshot(page, "rating-5-done")
    errors = list(page.errors)  # the recruiter's page is not ours: it may lack a favicon
    page.wait_for_url(f"**/healthz?cc={code}", timeout=15000)  # the recruiter redirect
    [person] = participant_rows(sqlite_url)
    assert (person.external_id, person.recruiter_study_id, person.recruiter_session_id) == (
        "pp-1",
        "st-1",
        "se-1",
    )
    assert (person.age, person.gender, person.state, person.completion_code) == (
        34,
        "female",
        "done",
        code,
    )
    assert person.comments == "smooth motions" and person.post_answers == ["answer 0", "answer 1"]
    check_rating_responses(person, slug, given, shown, preloads)
    assert errors == []


def answer_rating_trials(page: Any) -> tuple[dict[int, int], dict[int, str], dict[int, str]]:
    """Answer every rating trial (trial 1 watched twice); return ratings, properties, preloads."""
    given: dict[int, int] = {}
    shown: dict[int, str] = {}
    preloads: dict[int, str] = {}
    for index in range(len(RATING_CLIPS)):
        wait_for_trial(page, index + 1)
        assert page.locator(".progress").inner_text() == f"Video {index + 1} of {len(RATING_CLIPS)}"
        shown[index] = page.locator("#property-name").inner_text()
        preloads[index] = page.eval_on_selector("#preload", "v => v.getAttribute('src') || ''")
        wait_until_answerable(page, "rating-set")
        assert page.locator("#rating-set input[type=radio]").count() == 7
        anchors = page.locator("#rating-set .anchor").all_inner_texts()
        assert [a for a in anchors if a] == [
            "hindered recognition",
            "neutral",
            "helped recognition",
        ]
        if index == 1:  # watch this one twice
            page.click("#replay")
            page.wait_for_function("() => window.__ended.filter(e => e.id === 'clip').length >= 3")
        given[index] = index % 7 - 3 if index != 2 else 2
        page.check(f"#rating-set input[value='{given[index]}']")
        if index == 2:
            screenshot(page, "rating-trial")  # the README's is a demo clip (docs/walkthrough.md)
        page.click("#submit-answer")
    return given, shown, preloads


def check_rating_responses(person: Any, slug: str, given: dict[int, int],
                           shown: dict[int, str], preloads: dict[int, str]) -> None:
    """Check the stored responses against what the page showed, was given and preloaded."""
    assert [r.trial_index for r in person.responses] == list(range(len(RATING_CLIPS)))
    key = person.study.stimulus_key
    clip_urls = {c["id"]: f"/clips/{slug}/{public_id(key, c['id'])}" for c in person.study.clips}
    for r in person.responses:
        assert r.rating == given[r.trial_index] and r.kind == "rating"
        assert shown[r.trial_index] == r.shown_property.upper()  # property named in upper case
        assert r.watched_fraction == 1.0 and r.playback_errors == 0
        assert r.rt_ms is not None and 0 <= r.rt_ms < 60000
        assert r.replays == (1 if r.trial_index == 1 else 0)
        assert r.served_at is not None and r.answered_at >= r.served_at
        if r.trial_index > 0:  # the previous trial preloaded this one's clip
            assert preloads[r.trial_index - 1] == clip_urls[r.clip_id]
    assert preloads[len(RATING_CLIPS) - 1] in ("", preloads[len(RATING_CLIPS) - 2])


@pytest.mark.parametrize("seconds", [[1.0] * 6, [7.5, 12.0, 9.25, 30.0, 16.0, 22.0]])
def test_the_join_page_promises_the_time_the_clips_and_answers_take(
    served, sqlite_url, page_for, tmp_path, scene, seconds
):
    clips = [
        entry(f"rating-{p}-{e.replace(' ', '_')}-r{r}", "rating", property=p, element=e,
              repetitions=r, duration_s=d)
        for (p, e, r), d in zip(RATING_CLIPS, seconds, strict=True)
    ]
    clips.append(entry("familiarisation-default", "familiarisation", duration_s=4.5))
    manifest = write_manifest(tmp_path / "timed", "rating", clips, scene)
    new_study(sqlite_url, "rating", manifest, "timed")
    page = page_for()
    page.goto(f"{served.url}/s/timed")
    video_s = sum(seconds) + 4.5
    total_s = video_s + len(seconds) * ANSWER_ALLOWANCE_S + FIXED_STEPS_S
    minutes = -int(-total_s // 60)  # rounded up: the study must not run over the promise
    assert minutes * 60 >= total_s > (minutes - 1) * 60
    text = page.locator("#join").inner_text()
    assert f"takes about {minutes} minutes:" in text
    assert f"watch {len(seconds)} short videos" in text
    whole = int(-(-video_s // 1))
    spoken = f"{whole} seconds" if whole < 60 else f"{whole // 60} minute"
    assert f"That is {spoken}" in text and f"up to {ANSWER_ALLOWANCE_S} seconds" in text
    assert "1 minutes" not in text
    assert page.errors == []


def test_scale_is_locked_until_the_clip_ends(served, sqlite_url, page_for, rating_set):
    new_study(sqlite_url, "rating", rating_set, "lock")
    page = page_for()
    page.goto(f"{served.url}/s/lock")
    page.click("#start")
    consent_and_demographics(page, "voluntary")
    for index in range(2):
        wait_for_trial(page, index + 1)
        wait_until_answerable(page, "rating-set")
        assert page.locator("#submit-answer").is_disabled()  # nothing picked yet
        page.check("#rating-set input[value='0']")
        page.click("#submit-answer")
    wait_for_trial(page, 3)
    ended = page.evaluate("window.__ended.filter(e => e.id === 'clip')")
    # Every clip end found the scale still locked: it only unlocks in reaction to `ended`.
    assert len(ended) == 2 and all(e["locked"] is True for e in ended)
    assert ended[0]["src"] != ended[1]["src"]
    # A reload resumes at the first unanswered trial, without the instructions again; the
    # join page, opened again in the same browser, goes back to the same session.
    page.reload()
    wait_for_trial(page, 3)
    assert page.locator("#step-instructions").is_hidden()
    session_url = page.url
    page.goto(f"{served.url}/s/lock")
    page.click("#start")
    page.wait_for_url(session_url)
    wait_for_trial(page, 3)
    [person] = participant_rows(sqlite_url)
    assert [r.rating for r in person.responses] == [0, 0]
    assert page.errors == []


def test_a_lost_connection_neither_loses_nor_doubles_an_answer(
    served, sqlite_url, page_for, rating_set
):
    new_study(sqlite_url, "rating", rating_set, "flaky")
    page = page_for()
    page.goto(f"{served.url}/s/flaky")
    page.click("#start")
    consent_and_demographics(page, "voluntary")
    answer_url = "**/api/v1/participants/*/trials/0"

    def offline(route: Any) -> None:
        route.abort("internetdisconnected")

    def reply_lost(route: Any) -> None:
        route.fetch()  # the server stores the answer ...
        route.abort("connectionreset")  # ... but the browser never hears back

    wait_for_trial(page, 1)
    wait_until_answerable(page, "rating-set")
    page.check("#rating-set input[value='3']")
    page.route(answer_url, offline)
    page.click("#submit-answer")
    page.locator("#error").wait_for(state="visible")
    assert "No connection" in page.locator("#error").inner_text()
    assert participant_rows(sqlite_url)[0].responses == []
    page.unroute(answer_url, offline)
    page.route(answer_url, reply_lost)
    page.click("#submit-answer")  # enabled again: the participant retries
    page.locator("#error").wait_for(state="visible")
    assert [r.rating for r in participant_rows(sqlite_url)[0].responses] == [3]
    page.unroute(answer_url, reply_lost)
    page.click("#submit-answer")  # the replay is accepted once and the session moves on
    wait_for_trial(page, 2)
    assert page.locator("#error").is_hidden()
    [person] = participant_rows(sqlite_url)
    assert [(r.trial_index, r.rating) for r in person.responses] == [(0, 3)]


def test_a_clip_that_will_not_play_is_recorded_and_does_not_trap(
    served, sqlite_url, page_for, tmp_path, scene
):
    clips = [
        entry("rating-hot-fan-r1", "rating", property="hot", element="fan", repetitions=1),
        entry("rating-hot-fan-r2", "rating", property="hot", element="fan", repetitions=2),
    ]
    manifest = write_manifest(tmp_path / "broken", "rating", clips, scene)
    new_study(sqlite_url, "rating", manifest, "broken")
    page = page_for()
    page.goto(f"{served.url}/s/broken")
    page.click("#start")
    page.locator("#step-consent").wait_for(state="visible")
    # The keyed order decides which clip comes first: damage that one on disk, after the
    # study was created (creation checks every checksum) and before the page loads it.
    from study.participant.service import trials_of

    with session_factory(sqlite_url)() as session:
        [person] = session.scalars(select(Participant)).all()
        first = trials_of(person)[0].clip_id
    (manifest.parent / f"{first}.mp4").write_bytes(b"this is not a video" * 50)
    consent_and_demographics(page, "voluntary", familiarisation=0)
    wait_for_trial(page, 1)
    page.locator("#playback-error").wait_for(state="visible")
    # One failure: offer a retry first, the scale stays locked.
    assert page.eval_on_selector("#rating-set", "f => f.disabled") is True
    assert page.locator("#rating-set input").first.is_disabled()
    page.click("#retry")
    page.locator("#playback-note").wait_for(state="visible")
    wait_until_answerable(page, "rating-set")
    page.check("#rating-set input[value='-1']")
    page.click("#submit-answer")
    wait_for_trial(page, 2)
    assert page.locator("#playback-error").is_hidden()
    wait_until_answerable(page, "rating-set")
    page.check("#rating-set input[value='1']")
    page.click("#submit-answer")
    page.locator("#step-post").wait_for(state="visible")
    [person] = participant_rows(sqlite_url)
    broken, fine = person.responses
    assert (broken.rating, broken.playback_errors, broken.watched_fraction) == (-1, 2, 0.0)
    assert (fine.rating, fine.playback_errors, fine.watched_fraction) == (1, 0, 1.0)
    assert broken.clip_id == first and broken.rt_ms is not None


def test_an_early_answer_is_sent_again_after_the_servers_wait(
    served, sqlite_url, page_for, tmp_path, scene
):
    # The manifest says the clip lasts 2.5 s though the file plays for 1 s: the page may
    # answer when the file ends, the server counts 2.5 s, and the page must wait and resend.
    clips = [entry("rating-hot-fan-r1", "rating", property="hot", element="fan", repetitions=1,
                   duration_s=2.5)]
    manifest = write_manifest(tmp_path / "long", "rating", clips, scene)
    new_study(sqlite_url, "rating", manifest, "early")
    page = page_for()
    page.goto(f"{served.url}/s/early")
    page.click("#start")
    consent_and_demographics(page, "voluntary", familiarisation=0)
    wait_for_trial(page, 1)
    wait_until_answerable(page, "rating-set")
    page.check("#rating-set input[value='2']")
    page.click("#submit-answer")
    page.locator("#step-post").wait_for(state="visible")
    [person] = participant_rows(sqlite_url)
    [answer] = person.responses
    assert (answer.rating, answer.playback_errors) == (2, 0)
    assert (answer.answered_at - answer.served_at).total_seconds() >= 2.5 - VIEWING_TOLERANCE_S
    # The only failed requests were the refused early sends (and Chromium's note of them).
    refused = [e for e in page.errors if e.startswith("409 ")]
    assert refused and all(e.startswith("409 ") or "status of 409" in e for e in page.errors)


def test_a_catch_trial_shows_its_instruction(served, sqlite_url, page_for, recognition_set):
    new_study(sqlite_url, "recognition", recognition_set, "check", catch_trials=1)
    page = page_for()
    page.goto(f"{served.url}/s/check")
    page.click("#start")
    consent_and_demographics(page, "voluntary")
    instructions = {}
    for index in range(5):  # four ordinary trials and one catch trial
        wait_for_trial(page, index + 1)
        wait_until_answerable(page, "chosen-set")
        note = page.locator("#catch-instruction")
        instructions[index] = note.inner_text() if note.is_visible() else None
        told = re.search(r'choose "([a-z]+)"', instructions[index] or "")
        page.check(f"#choices input[value='{told.group(1) if told else 'hot'}']")
        page.click("#submit-answer")
    page.locator("#step-post").wait_for(state="visible")
    shown = {i: text for i, text in instructions.items() if text}
    assert len(shown) == 1 and "Attention check" in next(iter(shown.values()))
    [person] = participant_rows(sqlite_url)
    [caught] = [r for r in person.responses if r.catch_expected]
    assert caught.trial_index in shown and caught.chosen == caught.catch_expected
    assert page.errors == []


def test_recognition_session_in_chromium(served, sqlite_url, page_for, recognition_set):
    slug = "recog"
    new_study(sqlite_url, "recognition", recognition_set, slug, plausible=True)
    page = page_for()
    page.goto(f"{served.url}/s/{slug}")
    page.click("#start")
    consent_and_demographics(page, "voluntary")
    picks: dict[int, tuple[str, list[str]]] = {}
    for index in range(4):
        wait_for_trial(page, index + 1)
        wait_until_answerable(page, "chosen-set")
        values = page.eval_on_selector_all("#choices input", "xs => xs.map(x => x.value)")
        assert values == list(PROPERTIES)
        assert page.locator("#plausible-choices input[type=checkbox]").count() == 8
        assert page.locator("#submit-answer").is_disabled()  # a best choice is required
        chosen = PROPERTIES[(index * 3) % 8]
        plausible = sorted({PROPERTIES[(index + 1) % 8], chosen})
        page.check(f"#choices input[value='{chosen}']")
        for value in plausible:
            page.check(f"#plausible-choices input[value='{value}']")
        picks[index] = (chosen, plausible)
        if index == 0:
            screenshot(page, "recognition-trial")
        page.click("#submit-answer")
    code = post_questions(page)
    ended = page.evaluate("window.__ended.filter(e => e.id === 'clip')")
    assert len(ended) == 4 and all(e["locked"] is True for e in ended)
    screenshot(page, "recognition-done")
    [person] = participant_rows(sqlite_url)
    assert person.completion_code == code and person.state == "done"
    assert len(person.responses) == 4
    for r in person.responses:
        assert (r.chosen, r.plausible) == picks[r.trial_index]
        assert r.shown_property in ("heavy", "light") and r.time_ratio in (1.0, 3.0)
        assert r.watched_fraction == 1.0 and r.rt_ms is not None and r.rt_ms >= 0
    assert page.errors == []


def test_experimenter_creates_monitors_and_exports(live_server, sqlite_url, page_for, rating_set):
    public = "https://study.example.org"
    served = serve(live_server, sqlite_url, PUBLIC_URL=public)
    with session_factory(sqlite_url)() as s, s.begin():
        create_user(s, EMAIL, PASSWORD)
    page = page_for()
    log_in_and_create_the_pilot(page, served.url, rating_set, public)
    page.click("#toggle-state")  # close ...
    page.wait_for_selector(".badge-closed")
    page.click("#toggle-state")  # ... and open again
    page.wait_for_selector(".badge-open")

    participants_at(page.context.request, served.url, (6, 3, 1, 0))
    with session_factory(sqlite_url)() as s, s.begin():
        s.execute(update(Participant).where(Participant.row == 2).values(lease_expires_at=utcnow()))
    # The page polls: the table updates without a reload.
    page.wait_for_function(
        "() => [...document.querySelectorAll('#progress-total th')]"
        ".map(c => c.textContent).join() === 'All,4,1,2,1'"
    )
    rows = page.eval_on_selector_all(
        "#progress-rows tr", "trs => trs.map(tr => [...tr.cells].map(c => c.textContent))"
    )
    assert rows[:5] == [
        ["0", "1", "1", "0", "0"],
        ["1", "1", "0", "1", "0"],
        ["2", "1", "0", "0", "1"],
        ["3", "1", "0", "1", "0"],
        ["4", "0", "0", "0", "0"],
    ]
    page.reload()
    # The figures are computed in the background; the README shows them, not the wait.
    page.wait_for_selector('#figures[data-fresh="1"]', timeout=30000)
    screenshot(page, "dashboard-study", readme="screenshot-dashboard.png")

    page.click("text=P0001")
    page.wait_for_url("**/participants/*")
    assert page.locator("table tbody tr").count() == 6
    page.go_back()
    with page.expect_download() as info:
        page.click("text=all (zip)")
    check_the_pilot_export(zipfile.ZipFile(Path(info.value.path())))
    assert page.errors == []


def log_in_and_create_the_pilot(page: Any, url: str, manifest: Path, public: str) -> None:
    """Log in (a wrong password first), create the rating pilot and check its links."""
    page.goto(f"{url}/dashboard/")
    assert "/dashboard/login" in page.url
    page.fill("input[name=email]", EMAIL)
    page.fill("input[name=password]", "wrong password")
    page.click("form button[type=submit]")
    assert "Wrong email or password" in page.content()
    page.fill("input[name=email]", EMAIL)
    page.fill("input[name=password]", PASSWORD)
    page.click("form button[type=submit]")
    page.wait_for_url("**/dashboard/")
    page.goto(f"{url}/dashboard/studies/new")
    page.select_option("select[name=kind]", "rating")
    page.fill("input[name=slug]", "pilot")
    page.fill("input[name=title]", "Hot, cold and heavy: rating pilot")
    page.fill("input[name=manifest]", str(manifest))
    page.fill("input[name=planned_n]", "20")
    # The default consent's blanks, which the form refuses to leave unfilled.
    for name, value in (("researcher", "Dr Jane Smith"), ("institution", "Example University"),
                        ("contact", "jane@example.org"), ("retention", "five years")):
        page.fill(f"[name={name}]", value)
    page.click("form.card button[type=submit]")
    page.wait_for_url("**/dashboard/studies/pilot")
    assert "is not a multiple of the design" in page.locator(".warning").inner_text()
    assert page.locator("#participant-link").inner_text() == f"{public}/s/pilot"
    assert page.locator("#prolific-link").inner_text() == (
        f"{public}/s/pilot?PROLIFIC_PID={{{{%PROLIFIC_PID%}}}}&STUDY_ID={{{{%STUDY_ID%}}}}"
        "&SESSION_ID={{%SESSION_ID%}}"
    )


def participants_at(api: Any, url: str, answered: tuple[int, ...]) -> list[str]:
    """Join one participant per count through the API, answer that many trials; return tokens."""
    tokens = []
    for answers in answered:
        reply = api.post(
            f"{url}/api/v1/studies/pilot/participants",
            data={"external_id": f"prolific-{answers:02d}"},
        )
        token = reply.json()["token"]
        tokens.append(token)
        base = f"{url}/api/v1/participants/{token}"
        api.post(f"{base}/consent", data={"agree": True})
        api.post(f"{base}/demographics", data={"age": 25 + answers, "gender": "male"})
        api.post(f"{base}/instructions", data={})
        for i in range(answers):
            shown = api.get(f"{base}/trials/next").json()
            time.sleep(shown["answerable_in_ms"] / 1000)  # the server counts the clip
            assert api.post(f"{base}/trials/{i}", data={"rating": i % 7 - 3}).status == 201
        if answers == 6:
            assert api.post(f"{base}/post", data={"comments": "ok"}).ok
    return tokens


def check_the_pilot_export(archive: zipfile.ZipFile) -> None:
    """Check the pilot's zip: its files, the ratings' columns and the participants."""
    assert sorted(archive.namelist()) == [
        "codebook.csv",
        "participants.csv",
        "ratings.csv",  # a rating study's export has no (empty) recognition.csv
        "stimuli.csv",
        "study.json",
    ]
    ratings = list(csv.DictReader(io.StringIO(archive.read("ratings.csv").decode())))
    assert list(ratings[0])[:11] == [
        "participant",
        "property",
        "element",
        "repetitions",
        "rating",
        "trial_index",
        "rt_ms",
        "watched_fraction",
        "replays",
        "clip_id",
        "answered_at",
    ]
    assert len(ratings) == 10 and {r["participant"] for r in ratings} == {"P0001", "P0002", "P0003"}
    people = list(csv.DictReader(io.StringIO(archive.read("participants.csv").decode())))
    assert [p["state"] for p in people] == ["done", "trials", "trials", "trials"]
    assert [p["answers"] for p in people] == ["6", "3", "1", "0"]
    assert [p["external_id"] for p in people] == [
        "prolific-06",
        "prolific-03",
        "prolific-01",
        "prolific-00",
    ]


#: The screens every participant page must work on: laptops from 1280x720 up, a phone.
SCREENS = {"1280x720": (1280, 720), "1280x800": (1280, 800), "390x844": (390, 844)}
#: The answer fieldsets of each study kind (the first holds the first answer).
FIELDSETS = {"rating": ["#rating-set"], "recognition": ["#chosen-set", "#plausible-set"],
             "element-recognition": ["#chosen-set"]}
#: Each text node's lines as shown: the characters of each line box, whitespace left out.
LINES = """
(element) => {
  const lines = new Map();
  const walker = document.createTreeWalker(element, NodeFilter.SHOW_TEXT);
  for (let node = walker.nextNode(); node; node = walker.nextNode()) {
    for (let i = 0; i < node.length; i++) {
      if (/\\s/.test(node.data[i])) continue;
      const range = document.createRange();
      range.setStart(node, i);
      range.setEnd(node, i + 1);
      const box = range.getClientRects()[0];
      if (!box || box.width === 0) continue;
      const top = Math.round(box.top);
      const line = [...lines.keys()].find((t) => Math.abs(t - top) < box.height / 2);
      lines.set(line ?? top, (lines.get(line ?? top) || "") + node.data[i]);
    }
  }
  return [...lines.values()];
}
"""


def device(browser: Any, size: str, probe: bool = True) -> Any:
    """Open a page on one of SCREENS (a phone as a phone: touch, mobile viewport rules)."""
    width, height = SCREENS[size]
    phone = width < 600
    context = browser.new_context(viewport={"width": width, "height": height},
                                  device_scale_factor=2 if phone else 1,
                                  is_mobile=phone, has_touch=phone)
    if probe:
        context.add_init_script(ENDED_PROBE)
    page = context.new_page()
    page.set_default_timeout(20000)
    page.errors = []  # type: ignore[attr-defined]
    page.on("console", lambda m: m.type == "error" and page.errors.append(m.text))
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    return page


def at_trials(page: Any, url: str, slug: str, language: str) -> str:
    """Join through the API, pass the steps before the trials; return the session page URL."""
    api = page.request
    token = api.post(f"{url}/api/v1/studies/{slug}/participants",
                     data={"language": language}).json()["token"]
    base = f"{url}/api/v1/participants/{token}"
    assert api.post(f"{base}/consent", data={"agree": True}).ok
    assert api.post(f"{base}/demographics", data={"age": 30, "gender": "male"}).ok
    assert api.post(f"{base}/instructions", data={}).ok
    return f"{url}/p/{token}?lang={language}"


def box_of(page: Any, selector: str) -> dict[str, float]:
    """Return an element's box in viewport coordinates."""
    return dict(page.eval_on_selector(
        selector, "e => { const r = e.getBoundingClientRect(); return {top: r.top, "
                  "bottom: r.bottom, left: r.left, right: r.right, height: r.height}; }"))


def check_in_view(page: Any, kind: str) -> float:
    """Check that clip, question(s) and Next are in the window together; return Next's bottom."""
    height = page.evaluate("window.innerHeight")
    width = page.evaluate("window.innerWidth")
    shown = {"#clip": box_of(page, "#clip"), "#submit-answer": box_of(page, "#submit-answer")}
    for fieldset in FIELDSETS[kind]:
        shown[fieldset] = box_of(page, fieldset)
    for selector, b in shown.items():
        assert b["height"] > 0, selector
        assert b["top"] >= 0 and b["bottom"] <= height, (selector, b, height)
        assert b["left"] >= 0 and b["right"] <= width, (selector, b, width)
    assert shown["#clip"]["height"] >= 150 or width < 600  # a clip still worth watching
    return float(shown["#submit-answer"]["bottom"])


@pytest.mark.parametrize("language", ["en", "ja"])
@pytest.mark.parametrize("size", list(SCREENS))
@pytest.mark.parametrize("kind", list(FIELDSETS))
def test_clip_question_and_next_fit_in_the_window(
    served, sqlite_url, browser, rating_set, recognition_set, kind, size, language
):
    # Recognition with the plausible ticks and an offered group is the tallest trial.
    settings = {"plausible": True, "offer_groups": True} if kind == "recognition" else {}
    manifest = recognition_set if kind == "recognition" else rating_set
    new_study(sqlite_url, kind, manifest, "fit", **settings)
    page = device(browser, size)
    page.goto(at_trials(page, served.url, "fit", language))
    wait_until_answerable(page, FIELDSETS[kind][0][1:])
    screenshot(page, f"fit-{kind}-{size}-{language}")
    bottom = check_in_view(page, kind)
    # An attention check's note makes the trial taller: the layout makes room for it too.
    page.evaluate("""() => { const note = document.getElementById('catch-instruction');
        const text = JSON.parse(document.getElementById('page-text').textContent);
        note.textContent = text.catch_choice.replace('%(answer)s', text.labels.smelly);
        note.hidden = false; }""")
    page.wait_for_timeout(100)  # the resize observer's turn
    check_in_view(page, kind)
    print(f"{kind} {size} {language}: Next's bottom at {bottom:.0f} px of "
          f"{SCREENS[size][1]}")
    assert page.errors == []
    page.context.close()


def check_focus(page: Any, selector: str) -> None:
    """Wait until the element the selector names has the keyboard focus."""
    page.wait_for_function(
        "(s) => document.activeElement === document.querySelector(s)", arg=selector)


def check_scale(page: Any) -> None:
    """Check the rating scale: one minus sign, seven equal columns, the anchors below them."""
    values = page.locator("#rating-set .value").all_inner_texts()
    assert values == ["\u22123", "\u22122", "\u22121", "0", "+1", "+2", "+3"]
    points = page.eval_on_selector_all(
        "#rating-set .scale-point", "ps => ps.map(p => p.getBoundingClientRect().width)")
    assert max(points) - min(points) < 1, points  # -3 and +3 as wide as the others
    bottom = max(box_of(page, f"#rating-set .scale-point:nth-child({i}) .value")["bottom"]
                 for i in range(1, 8))
    anchors = page.eval_on_selector_all(
        "#rating-set .anchor", "as => as.filter(a => a.textContent).map(a => { const r = "
        "a.getBoundingClientRect(); return [r.left, r.right, r.top]; })")
    assert len(anchors) == 3
    assert all(top >= bottom for _, _, top in anchors)  # below the scale
    assert anchors[0][1] <= anchors[1][0] + 1 and anchors[1][1] <= anchors[2][0] + 1


@pytest.mark.parametrize("language", ["en", "ja"])
@pytest.mark.parametrize("size", ["1280x800", "390x844"])
def test_focus_moves_to_each_step_and_to_the_answer_when_it_unlocks(
    served, sqlite_url, browser, tmp_path, scene, language, size
):
    clips = [entry(f"rating-hot-fan-r{r}", "rating", property="hot", element="fan",
                   repetitions=r) for r in (1, 2)]
    manifest = write_manifest(tmp_path / "focus", "rating", clips, scene)
    new_study(sqlite_url, "rating", manifest, "focus", catch_trials=1)
    page = device(browser, size)
    page.goto(f"{served.url}/s/focus?lang={language}")
    page.click("#start")
    check_focus(page, "#step-consent h1")
    page.keyboard.press("Tab")  # from the heading on: the consent box is the next stop
    page.keyboard.press("Space")
    assert page.is_checked("#agree")
    page.click("#consent-form button[type=submit]")
    check_focus(page, "#step-demographics h1")
    page.fill("#age", "30")
    page.select_option("#gender", "other")
    page.click("#demographics-form button[type=submit]")
    check_focus(page, "#step-instructions h1")
    instructions = page.locator("#step-instructions").inner_text()
    assert "\u22123" in instructions and not re.search(r"-\d", instructions)
    page.click("#begin")
    for number in (1, 2, 3):  # two clips and one attention check
        wait_for_trial(page, number)
        wait_until_answerable(page, "rating-set")
        check_focus(page, "#rating-set input[value='-3']")  # the first answer
        check_scale(page)
        note = page.locator("#catch-instruction")
        told = note.inner_text() if note.is_visible() else ""
        assert not re.search(r"-\d", told)
        answer = re.search(r"([\u2212+])(\d)", told)
        value = 0 if not answer else int(answer.group(2)) * (-1 if answer.group(1) != "+" else 1)
        # Keyboard only: the arrow keys move along the scale and pick a point; Tab goes
        # on past "Play again" to Next, and Enter sends the answer.
        page.keyboard.press("Space")
        for _ in range(value + 3):
            page.keyboard.press("ArrowRight")
        assert page.is_checked(f"#rating-set input[value='{value}']")
        page.keyboard.press("Tab")
        page.keyboard.press("Tab")
        check_focus(page, "#submit-answer")
        page.keyboard.press("Enter")
    page.locator("#step-post").wait_for(state="visible")
    check_focus(page, "#step-post h1")
    page.click("#post-form button[type=submit]")
    check_focus(page, "#step-done h1")
    done = page.locator("#step-done").inner_text()
    assert ("close this tab" in done) if language == "en" else ("このタブを閉じて" in done)
    [person] = participant_rows(sqlite_url)
    assert person.state == "done" and len(person.responses) == 3
    caught = [r for r in person.responses if r.catch_expected]
    assert caught and str(caught[0].rating) == str(int(caught[0].catch_expected))
    assert page.errors == []
    page.context.close()


#: 1,000 characters outside the Basic Multilingual Plane (two UTF-16 units each) and
#: 4,000 inside it: 5,000 characters as the server counts them, 6,000 units.
EMOJI_AND_KANA = "\U0001f916" * 1000 + "\u3042" * 4000


def check_counted_as_the_server_counts(page: Any, language: str) -> None:
    """At the post step: 5,000 code points go through, 5,001 are refused in words."""
    from study.schemas import MAX_TEXT

    assert len(EMOJI_AND_KANA) == MAX_TEXT
    page.locator("#step-post").wait_for(state="visible")
    page.fill("#comments", EMOJI_AND_KANA + "\u3042")
    page.click("#post-form button[type=submit]")
    note = page.locator("#comments-limit")
    note.wait_for(state="visible")
    over = "shorten it by 1 character" if language == "en" else "1文字短くしてください"
    assert over in note.inner_text()
    page.fill("#comments", EMOJI_AND_KANA)
    left = "0 characters left." if language == "en" else "残り0文字です。"
    assert note.inner_text() == left
    page.click("#post-form button[type=submit]")
    page.locator("#step-done").wait_for(state="visible")


@pytest.mark.parametrize("language", ["en", "ja"])
def test_an_answer_is_counted_in_characters_as_the_server_counts_them(
    served, sqlite_url, browser, rating_set, language
):
    new_study(sqlite_url, "rating", rating_set, "count")
    page = device(browser, "1280x800")
    page.goto(at_trials(page, served.url, "count", language))
    for index in range(len(RATING_CLIPS)):
        wait_until_answerable(page, "rating-set")
        page.check("#rating-set input[value='1']")
        page.click("#submit-answer")
        if index + 1 < len(RATING_CLIPS):
            page.wait_for_function(
                "(n) => document.getElementById('trial-progress').value === n", arg=index + 1)
    check_counted_as_the_server_counts(page, language)
    [person] = participant_rows(sqlite_url)
    assert person.comments == EMOJI_AND_KANA and person.state == "done"
    assert page.errors == []
    page.context.close()

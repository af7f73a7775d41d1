"""A participant on a 390x844 phone: clip and answer in view together, long answers kept."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from study.schemas import MAX_TEXT

from .test_browser import (
    ENDED_PROBE,
    SIZE,
    browser,  # noqa: F401 - fixture
    consent_and_demographics,
    new_study,
    participant_rows,
    rating_set,  # noqa: F401 - fixture
    recognition_set,  # noqa: F401 - fixture
    scene,  # noqa: F401 - fixture
    screenshot,
    served,  # noqa: F401 - fixture
    wait_for_trial,
    wait_until_answerable,
)

pytestmark = [pytest.mark.slow, pytest.mark.browser]

PHONE = {"width": 390, "height": 844}
#: A 3-byte character in UTF-8 (Japanese): the longest a typed script encodes to.
WIDE = "重"


@pytest.fixture
def phone(browser: Any) -> Iterator[Any]:  # noqa: F811 - the imported fixture
    """Open a page as a phone would: 390x844, touch, mobile viewport rules."""
    context = browser.new_context(
        viewport=PHONE, device_scale_factor=2, is_mobile=True, has_touch=True
    )
    context.add_init_script(ENDED_PROBE)
    page = context.new_page()
    page.set_default_timeout(20000)
    page.errors = []  # type: ignore[attr-defined]
    page.on("console", lambda m: m.type == "error" and page.errors.append(m.text))
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    yield page
    context.close()


def box(page: Any, selector: str) -> dict[str, float]:
    """Return an element's box in viewport coordinates."""
    return dict(page.eval_on_selector(
        selector,
        "e => { const r = e.getBoundingClientRect();"
        " return {top: r.top, bottom: r.bottom, left: r.left, right: r.right,"
        " width: r.width, height: r.height}; }",
    ))


def assert_in_view(page: Any, selector: str) -> dict[str, float]:
    """Check that an element lies wholly inside the phone's viewport; return its box."""
    b = box(page, selector)
    assert b["height"] > 0, f"{selector} is not shown"
    assert b["top"] >= 0 and b["bottom"] <= PHONE["height"], (selector, b)
    assert b["left"] >= 0 and b["right"] <= PHONE["width"], (selector, b)
    return b


@pytest.mark.parametrize("kind", ["rating", "recognition", "element-recognition"])
def test_a_whole_session_on_a_phone_keeps_clip_and_answer_in_view(
    kind, served, sqlite_url, phone, rating_set, recognition_set  # noqa: F811
):
    manifest = recognition_set if kind == "recognition" else rating_set
    # Recognition with the plausible ticks is the tallest trial page there is.
    settings = {"plausible": True} if kind == "recognition" else {}
    new_study(sqlite_url, kind, manifest, "phone", **settings)
    phone.goto(f"{served.url}/s/phone")
    phone.click("#start")
    consent_and_demographics(phone, "voluntary")
    fieldsets = {"rating": ["#rating-set"], "recognition": ["#chosen-set", "#plausible-set"],
                 "element-recognition": ["#chosen-set"]}[kind]
    trials = 4 if kind == "recognition" else 6
    for index in range(trials):
        wait_for_trial(phone, index + 1)
        wait_until_answerable(phone, fieldsets[0][1:])
        clip = assert_in_view(phone, "#clip")
        # Sized to the clip: the box has the picture's shape, so no black bars.
        assert clip["width"] / clip["height"] == pytest.approx(SIZE[0] / SIZE[1], rel=0.02)
        assert clip["width"] >= PHONE["width"] * 0.8  # and it uses the phone's width
        for fieldset in fieldsets:
            assert_in_view(phone, fieldset)
        if kind == "rating":
            phone.tap("#rating-set input[value='1']")
        else:
            phone.tap("#choices input[value='heavy']")
        if kind == "recognition":
            phone.tap("#plausible-choices input[value='light']")
        assert_in_view(phone, "#submit-answer")
        assert_in_view(phone, "#clip")  # still there with the answer given, beside Next
        if index == 1 and kind == "rating":
            screenshot(phone, "phone-trial")
        elif index == 1:
            screenshot(phone, f"phone-{kind}-trial")
        phone.tap("#submit-answer")
    phone.locator("#step-post").wait_for(state="visible")
    [person] = participant_rows(sqlite_url)
    assert len(person.responses) == trials
    assert all(r.watched_fraction == 1.0 for r in person.responses)
    assert phone.errors == []


def rate_every_trial(phone: Any, link: str) -> None:
    """Join a six-clip rating study at `link`, rate every clip 0 and reach the post-study step."""
    phone.goto(link)
    phone.click("#start")
    consent_and_demographics(phone, "voluntary")
    for index in range(6):
        wait_for_trial(phone, index + 1)
        wait_until_answerable(phone, "rating-set")
        phone.tap("#rating-set input[value='0']")
        phone.tap("#submit-answer")
    phone.locator("#step-post").wait_for(state="visible")


def test_post_study_answers_at_full_length_in_a_wide_script_are_kept(
    served, sqlite_url, phone, rating_set  # noqa: F811
):
    new_study(sqlite_url, "rating", rating_set, "long")
    rate_every_trial(phone, f"{served.url}/s/long")
    boxes = ["#prompt-0", "#prompt-1", "#comments"]
    assert phone.locator("textarea.prompt").count() == 2
    for i, selector in enumerate(boxes):
        phone.fill(selector, str(i) + WIDE * (MAX_TEXT - 1))
    # One character over: said in words, nothing sent, the text left as it was.
    phone.fill("#comments", "2" + WIDE * MAX_TEXT)
    phone.click("#post-form button[type=submit]")
    note = phone.locator("#comments-limit")
    note.wait_for(state="visible")
    assert f"limit is {MAX_TEXT:,}" in note.inner_text() and "shorten it by 1 " in note.inner_text()
    assert phone.locator("#step-post").is_visible()
    assert phone.eval_on_selector("#comments", "t => t.value.length") == MAX_TEXT + 1
    [person] = participant_rows(sqlite_url)
    assert person.comments is None and person.state == "post"
    # At the limit exactly: three answers of 5000 three-byte characters all arrive.
    phone.fill("#comments", "2" + WIDE * (MAX_TEXT - 1))
    assert note.is_hidden() or "characters left" in note.inner_text()
    phone.click("#post-form button[type=submit]")
    phone.locator("#step-done").wait_for(state="visible")
    [person] = participant_rows(sqlite_url)
    sent = [*person.post_answers, person.comments]
    assert sent == [str(i) + WIDE * (MAX_TEXT - 1) for i in range(3)]
    assert sum(len(text.encode()) for text in sent) > 3 * 14000  # well over the old 16 KiB
    assert phone.errors == []


def test_a_body_over_the_limit_is_refused_in_words_and_the_form_keeps_the_text(
    live_server, sqlite_url, phone, rating_set  # noqa: F811
):
    from .test_browser import serve

    # A deployment with a lower limit than the form allows: the server's 413 is shown as
    # a sentence, and the answers stay in the form to be shortened.
    small = serve(live_server, sqlite_url, POST_MAX_CONTENT_LENGTH=2048)
    new_study(sqlite_url, "rating", rating_set, "tight")
    rate_every_trial(phone, f"{small.url}/s/tight")
    # The page's own check knows the limit too; bypass it to see the server's reply.
    phone.eval_on_selector("#post-form", "f => { f.dataset.maxBytes = ''; }")
    phone.fill("#comments", WIDE * 1000)
    phone.click("#post-form button[type=submit]")
    phone.locator("#error").wait_for(state="visible")
    assert "too large to send" in phone.locator("#error").inner_text()
    assert phone.eval_on_selector("#comments", "t => t.value") == WIDE * 1000
    [person] = participant_rows(sqlite_url)
    assert person.comments is None

"""Whole sessions in Chromium in English and in Japanese: what is shown, sent and exported."""

from __future__ import annotations

import re
from typing import Any

import pytest

from study.design import PROPERTIES
from study.export import export_frames

from .test_browser import (
    LINES,
    RATING_CLIPS,
    browser,  # noqa: F401 - fixture
    check_focus,
    check_scale,
    consent_and_demographics,
    device,
    new_study,
    page_for,  # noqa: F401 - fixture
    participant_rows,
    post_questions,
    rating_set,  # noqa: F401 - fixture
    recognition_set,  # noqa: F401 - fixture
    scene,  # noqa: F401 - fixture
    screenshot,
    served,  # noqa: F401 - fixture
    wait_for_trial,
    wait_until_answerable,
)

pytestmark = [pytest.mark.slow, pytest.mark.browser]

#: The Japanese labels of the properties (the catalogue's choice; see the report of issue 13).
JAPANESE = {"hot": "熱い", "cold": "冷たい", "heavy": "重い", "light": "軽い",
            "slippery": "滑りやすい", "sticky": "べたべたする", "fragile": "壊れやすい",
            "smelly": "臭い"}
#: Kana or kanji: text a page shows in Japanese.
KANA_KANJI = re.compile(r"[\u3040-\u30ff\u4e00-\u9fff]")
CONSENT_JA = "この研究への参加は任意です。"


def language_of(page: Any) -> str:
    """Return the language the page declares."""
    return str(page.eval_on_selector("html", "h => h.lang"))


def check_language(page: Any, language: str) -> None:
    """Check that the page is declared and worded in the language (English has no kana)."""
    assert language_of(page) == language
    body = page.locator("main").inner_text()
    assert bool(KANA_KANJI.search(body)) == (language == "ja"), body[:200]


def exported_language(url: str, slug: str) -> list[str]:
    """Return the participants.csv language column of a study's export."""
    people = export_frames(url, slug)["participants"]
    return [str(v) for v in people["language"]]


@pytest.mark.parametrize(
    ("study_language", "link_lang", "shown"),
    [("en", None, "en"), ("ja", None, "ja"), ("en", "ja", "ja")],
    ids=["english-study", "japanese-study", "english-study-lang-ja"],
)
def test_a_rating_session_in_each_language(
    served, sqlite_url, page_for, rating_set, study_language, link_lang, shown  # noqa: F811
):
    slug = f"rate-{study_language}-{link_lang or 'none'}"
    consent = CONSENT_JA if study_language == "ja" else "We record ratings only."
    new_study(sqlite_url, "rating", rating_set, slug, language=study_language,
              consent_text=consent, catch_trials=1)
    page = page_for()
    page.goto(f"{served.url}/s/{slug}" + (f"?lang={link_lang}" if link_lang else ""))
    check_language(page, shown)
    shots = f"i18n-{slug}"
    screenshot(page, f"{shots}-0-join")
    page.click("#start")
    page.locator("#step-consent").wait_for(state="visible")
    check_language(page, shown)
    # The experimenter's consent text is theirs, shown as written; the heading is ours.
    assert page.locator("#step-consent h1").inner_text() == (
        "研究参加への同意" if shown == "ja" else "Consent")
    consent_and_demographics(page, consent, shots=shots)
    catch_seen = []
    for index in range(len(RATING_CLIPS) + 1):  # and one catch trial
        wait_for_trial(page, index + 1)
        wait_until_answerable(page, "rating-set")
        check_language(page, shown)
        label = page.locator("#property-name").inner_text()
        expected = set(JAPANESE.values()) if shown == "ja" else {p.upper() for p in PROPERTIES}
        assert label in expected
        anchors = [a for a in page.locator("#rating-set .anchor").all_inner_texts() if a]
        assert anchors == (["認識を妨げた", "どちらでもない", "認識に役立った"] if shown == "ja"
                           else ["hindered recognition", "neutral", "helped recognition"])
        value = "0"
        note = page.locator("#catch-instruction")
        if note.is_visible():
            text = note.inner_text()
            catch_seen.append(text)
            assert text.startswith("注意確認" if shown == "ja" else "Attention check")
            # One minus sign (U+2212) on the page; the answer's value is the number.
            told = re.search(r"([\u2212+])(\d)", text)
            value = str(int(told.group(2)) * (-1 if told.group(1) == "\u2212" else 1))
        page.check(f"#rating-set input[value='{value}']")
        if shown == "ja" and link_lang is None and index == 1:
            screenshot(page, "rating-trial-ja")
        page.click("#submit-answer")
    assert len(catch_seen) == 1
    post_questions(page)
    check_language(page, shown)
    [person] = participant_rows(sqlite_url)
    assert person.language == shown and person.state == "done"
    assert person.gender == "female"  # the stored code, whatever the label said
    caught = [r for r in person.responses if r.catch_expected]
    assert caught and str(caught[0].rating) == str(int(caught[0].catch_expected))
    assert exported_language(sqlite_url, slug) == [shown]
    assert page.errors == []


def test_a_recognition_session_in_japanese_on_an_english_study(
    served, sqlite_url, page_for, recognition_set  # noqa: F811
):
    new_study(sqlite_url, "recognition", recognition_set, "recog-ja", plausible=True,
              offer_groups=True)
    page = page_for()
    page.goto(f"{served.url}/s/recog-ja?lang=ja&PROLIFIC_PID=pp-ja")
    page.click("#start")
    page.wait_for_url("**/p/*?lang=ja")  # the link between the steps keeps ?lang=
    consent_and_demographics(page, "voluntary")
    picks = {}
    for index in range(4):
        wait_for_trial(page, index + 1)
        wait_until_answerable(page, "chosen-set")
        check_language(page, "ja")
        values = page.eval_on_selector_all("#choices input", "xs => xs.map(x => x.value)")
        labels = page.eval_on_selector_all(
            "#choices label", "ls => ls.map(l => l.textContent.trim())")
        # Sent by name (language-neutral), shown by the Japanese label.
        assert values == [*PROPERTIES, "temperature"]
        assert labels == [*(JAPANESE[p] for p in PROPERTIES), "熱いまたは冷たい"]
        chosen = PROPERTIES[index]
        page.check(f"#choices input[value='{chosen}']")
        page.check("#plausible-choices input[value='smelly']")
        picks[index] = chosen
        page.click("#submit-answer")
    post_questions(page)
    assert "完了コード" in page.locator("#step-done").inner_text()
    [person] = participant_rows(sqlite_url)
    assert person.language == "ja" and person.external_id == "pp-ja"
    assert [(r.chosen, r.plausible) for r in person.responses] == [
        (picks[i], sorted({"smelly"})) for i in range(4)]
    assert exported_language(sqlite_url, "recog-ja") == ["ja"]
    # The same participant back on the session page in English: recorded as what they saw.
    page.goto(page.url.replace("lang=ja", "lang=en"))
    page.locator("#step-done").wait_for(state="visible")
    check_language(page, "en")
    assert participant_rows(sqlite_url)[0].language == "en"
    assert page.errors == []


def test_a_post_answer_over_the_limit_is_said_in_japanese(
    served, sqlite_url, page_for, rating_set  # noqa: F811
):
    from study.schemas import MAX_TEXT

    new_study(sqlite_url, "rating", rating_set, "long-ja", language="ja", consent_text=CONSENT_JA)
    page = page_for()
    page.goto(f"{served.url}/s/long-ja")
    page.click("#start")
    consent_and_demographics(page, CONSENT_JA)
    for index in range(len(RATING_CLIPS)):
        wait_for_trial(page, index + 1)
        wait_until_answerable(page, "rating-set")
        page.check("#rating-set input[value='1']")
        page.click("#submit-answer")
    page.locator("#step-post").wait_for(state="visible")
    assert f"{MAX_TEXT:,}文字まで" in page.locator("#step-post .status").inner_text()
    page.fill("#comments", "重" * (MAX_TEXT + 2))
    page.click("#post-form button[type=submit]")
    note = page.locator("#comments-limit")
    note.wait_for(state="visible")
    assert note.inner_text() == (
        f"この回答は{MAX_TEXT + 2:,}文字あり、上限の{MAX_TEXT:,}文字を超えています。"
        "2文字短くしてください。まだ何も送信されていません。"
    )
    page.fill("#comments", "重" * (MAX_TEXT - 1))
    assert note.inner_text() == "残り1文字です。"
    assert participant_rows(sqlite_url)[0].comments is None
    assert page.errors == []


def test_a_join_without_a_connection_says_so_in_the_page_language(
    served, sqlite_url, page_for, rating_set  # noqa: F811
):
    new_study(sqlite_url, "rating", rating_set, "offline-ja", language="ja")
    page = page_for()
    page.goto(f"{served.url}/s/offline-ja")
    page.route("**/api/v1/studies/*/participants", lambda route: route.abort())
    page.click("#start")
    error = page.locator("#join-error")
    error.wait_for(state="visible")
    assert error.inner_text() == "サーバーに接続できません。もう一度お試しください。"
    assert page.locator("#start").is_enabled()
    page.errors.clear()  # the aborted request is the browser's console error, not the page's


#: What a consent's blanks are filled with in each language (a real study fills them).
DETAILS = {
    "en": {"researcher": "Dr Jane Smith", "institution": "the University of Example",
           "contact": "jane.smith@example.org", "retention": "five years"},
    "ja": {"researcher": "山田花子", "institution": "東京大学", "contact": "03-1234-5678",
           "retention": "5年間"},
}
#: Latin-script words a Japanese page may show: names, not English sentences.
LATIN_NAMES = {"Prolific"}
#: Punctuation that may end a line without counting as a word on it.
PUNCTUATION = "。、？！?!.,:：）)」』・"


def check_wording(page: Any, language: str, slug: str) -> None:
    """Check the shown step: all in the language (a Japanese page has no English words)."""
    main = page.locator("main").inner_text() + " " + page.title()
    if language == "en":
        assert not KANA_KANJI.search(main), main[:300]
        return
    # The slug (in the default title) and the completion code are names, not words.
    code = page.locator("#completion-code")
    if code.count() and code.is_visible():
        main = main.replace(code.inner_text(), " ")
    words = set(re.findall(r"[A-Za-z][A-Za-z'-]+", main.replace(slug, " ")))
    assert words <= LATIN_NAMES, (words, main[:300])


def check_japanese_lines(page: Any) -> None:
    """Check the shown step's Japanese lines: answers whole, no heading line of one character."""
    for selector in ("main h1:visible", "main h2:visible", "main legend:visible"):
        for heading in page.locator(selector).all():
            lines = heading.evaluate(LINES)
            for line in lines:
                assert len(line.strip(PUNCTUATION)) > 1 or not line.strip(PUNCTUATION), lines
    for label in page.locator(".choices label:visible").all():
        lines = label.evaluate(LINES)
        assert len(lines) == 1, lines  # 滑りやすい, べたべたする, 壊れやすい: never broken
    for anchor in page.locator(".scale-point .anchor:visible").all():
        text = anchor.inner_text()
        if text:
            assert all(word in "".join(anchor.evaluate(LINES)) for word in text.split())


def walk_a_default_study(page: Any, url: str, slug: str, language: str, kind: str) -> None:
    """Walk every step of a study made with the defaults, checking each step's wording."""
    page.goto(f"{url}/s/{slug}")
    check_wording(page, language, slug)
    if language == "ja":
        check_japanese_lines(page)
    page.click("#start")
    page.locator("#step-consent").wait_for(state="visible")
    check_focus(page, "#step-consent h1")
    for step in ("consent", "demographics", "instructions"):
        page.locator(f"#step-{step}").wait_for(state="visible")
        check_wording(page, language, slug)
        if language == "ja":
            check_japanese_lines(page)
        if step == "consent":
            assert DETAILS[language]["researcher"] in page.locator(".consent-text").inner_text()
            page.check("#agree")
            page.click("#consent-form button[type=submit]")
        elif step == "demographics":
            page.fill("#age", "30")
            page.select_option("#gender", "female")
            page.click("#demographics-form button[type=submit]")
        else:
            page.click("#begin")
    fieldset = "rating-set" if kind == "rating" else "chosen-set"
    for number in range(1, len(RATING_CLIPS) + 1):
        wait_for_trial(page, number)
        wait_until_answerable(page, fieldset)
        check_focus(page, f"#{fieldset} input")
        check_wording(page, language, slug)
        if language == "ja":
            check_japanese_lines(page)
        if kind == "rating":
            check_scale(page)
            page.check("#rating-set input[value='1']")
        else:
            page.check("#choices input[value='heavy']")
        page.click("#submit-answer")
    page.locator("#step-post").wait_for(state="visible")
    check_wording(page, language, slug)
    assert page.locator("textarea.prompt").count() == 2  # the language's closing questions
    page.click("#post-form button[type=submit]")
    page.locator("#step-done").wait_for(state="visible")
    check_focus(page, "#step-done h1")
    check_wording(page, language, slug)
    done = page.locator("#step-done").inner_text()
    assert ("close this tab" in done) if language == "en" else ("このタブを閉じて" in done)


@pytest.mark.parametrize("size", ["1280x800", "390x844"])
@pytest.mark.parametrize(("language", "kind"), [("en", "rating"), ("ja", "rating"),
                                                ("ja", "element-recognition")])
def test_a_study_made_with_the_defaults_speaks_only_its_language(
    served, sqlite_url, browser, rating_set, language, kind, size  # noqa: F811
):
    slug = f"defaults-{language}"
    new_study(sqlite_url, kind, rating_set, slug, language=language,
              consent_details=DETAILS[language])
    page = device(browser, size)
    walk_a_default_study(page, served.url, slug, language, kind)
    [person] = participant_rows(sqlite_url)
    assert person.state == "done" and person.language == language
    if language == "ja" and kind == "rating":
        screenshot(page, f"defaults-ja-{size}-done")
    assert page.errors == []
    page.context.close()


@pytest.mark.parametrize("size", ["1280x800", "390x844"])
def test_every_participant_page_switches_language_where_it_is(
    served, sqlite_url, browser, recognition_set, size  # noqa: F811
):
    new_study(sqlite_url, "recognition", recognition_set, "switch", plausible=True,
              offer_groups=True)
    page = device(browser, size)
    page.goto(f"{served.url}/s/switch")
    page.click("#start")
    page.locator("#step-consent").wait_for(state="visible")
    check_language(page, "en")
    page.click("#languages a[lang=ja]")  # the session page has the switch too
    page.locator("#step-consent").wait_for(state="visible")
    check_language(page, "ja")
    assert page.locator("#languages [aria-current]").inner_text() == "日本語"
    consent_and_demographics(page, "voluntary")
    wait_for_trial(page, 1)
    wait_until_answerable(page, "chosen-set")
    check_japanese_lines(page)  # nine answers and eight ticks, each on one line
    if size == "390x844":
        screenshot(page, "phone-recognition-trial-ja")
    page.click("#languages a[lang=en]")  # mid-trial: the same trial, in English
    wait_for_trial(page, 1)
    check_language(page, "en")
    [person] = participant_rows(sqlite_url)
    assert person.language == "en" and person.responses == []
    assert page.errors == []
    page.context.close()


def test_an_answer_is_counted_in_characters_on_a_japanese_phone(
    served, sqlite_url, browser, rating_set  # noqa: F811
):
    from .test_browser import at_trials, check_counted_as_the_server_counts

    new_study(sqlite_url, "rating", rating_set, "count-ja", language="ja",
              consent_details=DETAILS["ja"])
    page = device(browser, "390x844")
    page.goto(at_trials(page, served.url, "count-ja", "ja"))
    for index in range(len(RATING_CLIPS)):
        wait_until_answerable(page, "rating-set")
        page.tap("#rating-set input[value='0']")
        page.tap("#submit-answer")
        if index + 1 < len(RATING_CLIPS):
            page.wait_for_function(
                "(n) => document.getElementById('trial-progress').value === n", arg=index + 1)
    check_counted_as_the_server_counts(page, "ja")
    assert participant_rows(sqlite_url)[0].state == "done"
    assert page.errors == []
    page.context.close()

"""Blind stimuli: nothing a participant's browser receives names what a clip shows."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

from flask.testing import FlaskClient

from study.db import session_factory
from study.design import PROPERTIES
from study.models import Study
from study.stimuli import public_id, stimulus_map, study_stimulus_map

from .conftest import RATING_CLIPS
from .manifests import entry, recognition_entries, write_manifest

API = "/api/v1"
RATIOS = (1.0, 1.5, 2.5)


class Recorder:
    """A test client wrapper that keeps every reply the browser would receive."""

    def __init__(self, client: FlaskClient) -> None:
        self.client = client
        self.seen: list[tuple[str, int, dict[str, str], str]] = []

    def _keep(self, url: str, reply: Any) -> Any:
        body = "" if reply.mimetype.startswith(("video/", "image/")) else reply.get_data(True)
        self.seen.append((url, reply.status_code, dict(reply.headers), body))
        return reply

    def get(self, url: str, **kw: Any) -> Any:
        return self._keep(url, self.client.get(url, **kw))

    def post(self, url: str, **kw: Any) -> Any:
        return self._keep(url, self.client.post(url, **kw))


def with_posters(clips: list[dict[str, Any]], folder: Path) -> list[dict[str, Any]]:
    """Give every clip a poster file, so poster addresses and headers are checked too."""
    folder.mkdir(parents=True, exist_ok=True)
    for clip in clips:
        clip["poster"] = clip["path"].replace(".mp4", ".png")
        (folder / clip["poster"]).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 32)
    return clips


def walk_session(browser: Recorder, slug: str, answer: Any) -> list[dict[str, Any]]:
    """Walk one participant through pages and API as the page script does; return the trials."""
    browser.get(f"/s/{slug}")
    token = browser.post(f"{API}/studies/{slug}/participants", json={}).get_json()["token"]
    page = browser.get(f"/p/{token}").get_data(True)
    for src in re.findall(r'src="(/clips/[^"]+)"', page):
        assert browser.get(src).status_code == 200
    base = f"{API}/participants/{token}"
    browser.get(base)
    browser.post(f"{base}/consent", json={"agree": True})
    browser.post(f"{base}/demographics", json={"age": 40, "gender": "male"})
    browser.post(f"{base}/instructions", json={})
    trials = []
    while True:
        trial = browser.get(f"{base}/trials/next").get_json()
        if trial.get("done"):
            break
        trials.append(trial)
        for url in (trial["clip_url"], trial["poster_url"], trial["next_clip_url"]):
            if url:
                assert browser.get(url).status_code == 200, url
        browser.get(trial["clip_url"], headers={"Range": "bytes=0-99"})
        time.sleep(trial["answerable_in_ms"] / 1000)
        r = browser.post(f"{base}/trials/{trial['index']}", json=answer(trial))
        assert r.status_code == 201, r.get_json()
    browser.post(f"{base}/post", json={"comments": ""})
    browser.get(base)
    return trials


def words(text: str, names: list[str]) -> list[str]:
    """Return the names that occur in the text as whole words (any case)."""
    return [n for n in names if re.search(rf"(?<![a-z0-9]){re.escape(n)}(?![a-z0-9])", text, re.I)]


_PAGE_TEXT = re.compile(r'(<script type="application/json" id="page-text">)(.*?)(</script>)', re.S)


def _without_labels(body: str) -> str:
    """Take the page text's answer labels out of a page, once checked to name all eight."""

    def drop(match: re.Match[str]) -> str:
        text = json.loads(match.group(2))
        labels = text.pop("labels", {})
        # Every page of a study lists the same labels: all eight properties, whatever the
        # clips show, so they tell nothing about a trial.
        assert set(PROPERTIES) <= set(labels), labels
        return match.group(1) + json.dumps(text) + match.group(3)

    return _PAGE_TEXT.sub(drop, body)


def everything(browser: Recorder, drop_choices: bool) -> str:
    """Join every address, header and body the browser received into one text."""
    parts = []
    for url, _status, headers, body in browser.seen:
        if drop_choices:
            # The eight choices are offered alike on every trial; take them out once checked.
            body = body.replace(", ".join(f'"{p}"' for p in PROPERTIES), "")
            body = body.replace(",".join(f'"{p}"' for p in PROPERTIES), "")
            body = _without_labels(body)
        parts += [url, *(f"{k}: {v}" for k, v in headers.items()), body]
    return "\n".join(parts)


def test_a_recognition_session_never_names_the_shown_property(
    client, db_url, new_study, tmp_path, clip_source
):
    folder = tmp_path / "recog"
    clips = with_posters(recognition_entries(RATIOS, PROPERTIES), folder)
    clips.append(entry("familiarisation-default", "familiarisation"))
    slug = new_study("recognition", write_manifest(folder, "recognition", clips, clip_source),
                     slug="study-r", plausible=True)
    browser = Recorder(client)
    trials = walk_session(browser, slug, lambda t: {"chosen": "hot", "plausible": ["cold"]})
    assert len(trials) == len(RATIOS) * len(PROPERTIES)
    for trial in trials:
        assert trial["choices"] == list(PROPERTIES)  # all eight, always in one order
        assert re.fullmatch(r"s[0-9a-f]{20}", trial["clip_id"])
        assert not {"property", "element", "repetitions", "time_ratio"} & set(trial)
    text = everything(browser, drop_choices=True)
    # The choices in the compact JSON bodies really were removed before the search.
    assert "choices" in text and words(text, list(PROPERTIES)) == []
    readable = [c["id"] for c in clips]
    assert [c for c in readable if c in text] == []
    assert re.findall(r"\b[123]\.[05]\b", text) == []
    assert re.findall(r"time.?ratio|\bratios?\b", text, re.I) == []
    # A readable id in a clip address is not served.
    assert client.get(f"/clips/{slug}/{clips[0]['id']}").status_code == 404
    assert client.get(f"/clips/{slug}/{clips[0]['id']}/poster").status_code == 404


def test_a_rating_session_names_only_the_property_asked_about(
    client, db_url, new_study, rating_manifest
):
    slug = new_study("rating", rating_manifest, slug="study-a")
    browser = Recorder(client)
    trials = walk_session(browser, slug, lambda t: {"rating": 1})
    assert len(trials) == len(RATING_CLIPS)
    assert {t["property"] for t in trials} == {p for p, _e, _r in RATING_CLIPS}
    text = everything(browser, drop_choices=False)
    assert words(text, sorted({e for _p, e, _r in RATING_CLIPS})) == []
    with session_factory(db_url)() as s:
        study = s.query(Study).one()
        readable = [c["id"] for c in [*study.clips, *study.familiarisation]]
    assert [c for c in readable if c in text] == []
    assert "repetitions" not in text and "element" not in text


def test_public_names_are_keyed_per_study(db_url, new_study, rating_manifest):
    first = new_study("rating", rating_manifest, slug="one")
    second = new_study("rating", rating_manifest, slug="two")
    one, two = study_stimulus_map(db_url, first), study_stimulus_map(db_url, second)
    # Same clips, different names: one study's names say nothing about another's.
    assert sorted(one.values()) == sorted(two.values()) and not set(one) & set(two)
    with session_factory(db_url)() as s:
        study = s.query(Study).filter_by(slug=first).one()
        assert stimulus_map(study) == one
        assert all(public_id(study.stimulus_key, clip) == name for name, clip in one.items())
    assert public_id("k", "a") == public_id("k", "a") != public_id("k", "b")

"""Blind stimuli: nothing a participant's browser receives names what a clip shows."""

from __future__ import annotations

import json
import math
import os
import re
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
from flask.testing import FlaskClient

from analysis.bots import Call, Reply, Walker, run
from study.db import session_factory
from study.design import PROPERTIES, trial_list
from study.models import Study
from study.stimuli import copy_public_files, public_id, stimulus_map, study_stimulus_map
from study.trial_types import trial_type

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

    def send(self, call: Call) -> Reply:
        """Send a Walker's call as the page script would, and keep the reply."""
        reply = self._keep(call.path, self.client.open(
            call.path, method=call.method, json=call.body, headers=dict(call.headers)))
        body = reply.get_json(silent=True)
        return Reply(reply.status_code, body, dict(reply.headers))


def with_posters(clips: list[dict[str, Any]], folder: Path) -> list[dict[str, Any]]:
    """Give every clip a poster file, so poster addresses and headers are checked too."""
    folder.mkdir(parents=True, exist_ok=True)
    for clip in clips:
        clip["poster"] = clip["path"].replace(".mp4", ".png")
        (folder / clip["poster"]).write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 32)
    return clips


class Page:
    """What the session page does around each answer: fetch the clips, then answer."""

    def __init__(self, browser: Recorder, answer: Callable[[dict[str, Any]], dict[str, Any]]
                 ) -> None:
        self.browser, self.give = browser, answer
        self.trials: list[dict[str, Any]] = []

    def demographics(self) -> dict[str, Any]:
        return {"age": 40, "gender": "male"}

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        self.trials.append(dict(trial))
        for url in (trial["clip_url"], trial["poster_url"], trial["next_clip_url"]):
            if url:
                assert self.browser.get(url).status_code == 200, url
        self.browser.get(trial["clip_url"], headers={"Range": "bytes=0-99"})
        return self.give(dict(trial))

    def post(self) -> dict[str, Any]:
        return {"comments": ""}


def walk_session(browser: Recorder, slug: str, answer: Any) -> list[dict[str, Any]]:
    """Walk one participant through pages and API as the page script does; return the trials."""
    browser.get(f"/s/{slug}")
    page = Page(browser, answer)
    walker = run(Walker(slug, page, simulated=False), browser.send, until="joined")
    html = browser.get(f"/p/{walker.token}").get_data(True)
    for src in re.findall(r'src="(/clips/[^"]+)"', html):
        assert browser.get(src).status_code == 200
    run(walker, browser.send)
    assert walker.refusals == [] and walker.finished, walker.refusals
    browser.get(walker.base)
    return page.trials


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


# --- the attacker: the public code, and everything the server's replies and headers carry --

ATTACK_RATIOS = (1.0, 2.0)
#: Fixed stimulus keys, so the walk is deterministic; over keys the attacker's expected
#: accuracy is exactly chance (a keyed relabelling of a balanced square).
ATTACK_KEYS = [f"attack-key-{i}" for i in range(8)]
CHANCE = 1 / len(PROPERTIES)


def binomial_bound(n: int, p: float, alpha: float = 0.001) -> float:
    """Return the accuracy that n guesses at chance p reach with probability below alpha."""
    tail = 0.0
    for k in range(n, -1, -1):
        tail += math.comb(n, k) * p**k * (1 - p) ** (n - k)
        if tail > alpha:
            return (k + 1) / n
    return 0.0


def _replied_rows(browser: Recorder) -> set[int]:
    """Return every design row any JSON reply carried (none, when the server is blind)."""
    rows: set[int] = set()
    for _url, _status, _headers, body in browser.seen:
        for found in re.findall(r'"row":\s*(\d+)', body):
            rows.add(int(found))
    return rows


def _by_public_code(clips: list[dict[str, Any]], rows: set[int], n: int) -> list[str]:
    """Guess each trial's property with the public design (the published order, no key)."""
    candidates = sorted(rows) or range(trial_type("recognition").rows(clips))
    orders = [trial_list("recognition", clips, row) for row in candidates]
    return [Counter(order[i].property for order in orders).most_common(1)[0][0]
            for i in range(n)]


def _by_validators(browser: Recorder, trials: list[dict[str, Any]],
                   clips: list[dict[str, Any]], header: str) -> list[str]:
    """Guess by sorting the session's clips on a validator and reading them in manifest order."""
    tags = {url: headers.get(header, "") for url, _s, headers, _b in browser.seen}
    shown = sorted({t["clip_id"] for t in trials},
                   key=lambda c: next(v for u, v in tags.items() if f"/{c}." in u or
                                      u.endswith(f"/{c}")))
    rank = {clip_id: i for i, clip_id in enumerate(shown)}
    return [clips[rank[t["clip_id"]]]["property"] for t in trials]


@pytest.mark.slow
def test_an_attacker_with_the_code_and_every_reply_scores_at_chance(
    client, db_url, new_study, tmp_path, clip_source
):
    folder = tmp_path / "attack"
    clips = with_posters(recognition_entries(ATTACK_RATIOS, PROPERTIES), folder)
    manifest = write_manifest(folder, "recognition", clips, clip_source)
    records = [{k: c[k] for k in ("id", "kind", "property", "time_ratio")} for c in clips]
    hits: Counter[str] = Counter()
    total = 0
    for number, key in enumerate(ATTACK_KEYS):
        slug = new_study("recognition", manifest, slug=f"attack-{number}")
        with session_factory(db_url)() as s:
            s.query(Study).filter_by(slug=slug).update({"stimulus_key": key})
            s.commit()
        browser = Recorder(client)
        trials = walk_session(browser, slug, lambda t: {"chosen": "hot"})
        truth = {name: next(c["property"] for c in clips if c["id"] == clip_id)
                 for name, clip_id in study_stimulus_map(db_url, slug).items()}
        actual = [truth[t["clip_id"]] for t in trials]
        with session_factory(db_url)() as s:
            row = s.query(Study).filter_by(slug=slug).one().participants[0].row
        guesses = {
            "public code": _by_public_code(records, _replied_rows(browser), len(trials)),
            "ETag order": _by_validators(browser, trials, clips, "ETag"),
            "Last-Modified order": _by_validators(browser, trials, clips, "Last-Modified"),
        }
        # The same attack with the study's key and the participant's row is exact: only
        # the key (and the row, which no reply carries) stands between the code and the answers.
        keyed = [t.property for t in trial_list("recognition", records, row, key=key)]
        assert keyed == actual
        for name, guess in guesses.items():
            hits[name] += sum(g == a for g, a in zip(guess, actual, strict=True))
        total += len(trials)
    assert total == len(ATTACK_KEYS) * len(ATTACK_RATIOS) * len(PROPERTIES)
    bound = binomial_bound(total, CHANCE)
    scores = {name: hit / total for name, hit in hits.items()}
    assert all(score < bound for score in scores.values()), (scores, bound)


def test_clip_validators_come_from_a_keyed_hash_of_the_content(
    client, db_url, new_study, rating_manifest
):
    one = new_study("rating", rating_manifest, slug="tag-one")
    two = new_study("rating", rating_manifest, slug="tag-two")
    replies = {}
    for slug in (one, two):
        for name, clip_id in study_stimulus_map(db_url, slug).items():
            r = client.get(f"/clips/{slug}/{name}")
            assert r.status_code == 200, (slug, name)
            replies[slug, clip_id] = r
    for slug in (one, two):
        mine = [r for (s, _c), r in replies.items() if s == slug]
        # One time for every clip of a study, so no clip's time tells the render order.
        assert len({r.headers["Last-Modified"] for r in mine}) == 1
        # The test clips are copies of one file: one content, one tag within a study.
        assert len({r.headers["ETag"] for r in mine}) == 1
        assert all(re.fullmatch(r'"[0-9a-f]{20}"', r.headers["ETag"]) for r in mine)
    # The same content gets unrelated tags in two studies.
    assert {r.headers["ETag"] for (s, _c), r in replies.items() if s == one}.isdisjoint(
        {r.headers["ETag"] for (s, _c), r in replies.items() if s == two})
    # Touching a file (a copy, a restore) leaves its tag; a revalidation is a 304.
    some = next(iter(study_stimulus_map(db_url, one)))
    first = client.get(f"/clips/{one}/{some}")
    clip_path = Path(rating_manifest).parent / f"{study_stimulus_map(db_url, one)[some]}.mp4"
    os.utime(clip_path, (1_000_000_000, 1_000_000_000))
    again = client.get(f"/clips/{one}/{some}",
                       headers={"If-None-Match": first.headers["ETag"]})
    assert again.status_code == 304 and again.headers["ETag"] == first.headers["ETag"]


def test_study_stimuli_writes_shuffled_files_with_one_time(db_url, new_study, rating_manifest,
                                                            tmp_path):
    slug = new_study("rating", rating_manifest, slug="copied")
    written = copy_public_files(db_url, slug, tmp_path / "out")
    mapping = study_stimulus_map(db_url, slug)
    assert sorted(p.stem for p in written) == sorted(mapping)
    # Written in the order of the public names (a keyed hash), never the manifest's.
    assert [p.stem for p in written] == sorted(mapping)
    assert len({p.stat().st_mtime_ns for p in written}) == 1

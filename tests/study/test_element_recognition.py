"""Element-recognition studies: which property a rating clip's key element conveys, if any."""

from __future__ import annotations

import json
import time
from collections import Counter
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from flask.testing import FlaskClient
from sqlalchemy import func, select

from analysis.bots import (
    Bot,
    MustFail,
    Walker,
    database_readback,
    flask_transport,
    load_clips,
    run,
)
from analysis.simulate import ElementRecognitionModel, simulate_element_answers
from planner.utilities import TABLE2_PATH, load_utilities
from study.db import session_factory
from study.design import PROPERTIES, design_rows, trial_list
from study.export import CODEBOOK, export_frames
from study.models import Response, Study
from study.participant.credentials import issue_for
from study.stimuli import study_stimulus_map
from study.studies import StudyError
from study.trial_types import answer_text, trial_type
from study.trial_types import recognition as recognition_type
from study.trial_types.element_recognition import KIND as ELEMENT_RECOGNITION
from study.trial_types.element_recognition.design import choices as element_choices

from .conftest import RATING_CLIPS
from .manifests import entry, rating_entries, recognition_entries, write_manifest
from .test_blind import Recorder, everything, walk_session, words

# The Chromium fixtures of the page tests (imported, so pytest finds them here too).
from .test_browser import browser, page_for, scene  # noqa: F401
from .test_dashboard import anon, lab, url  # noqa: F401 - the logged-in dashboard client

API = "/api/v1"
CHOICES = [*PROPERTIES, "none"]
#: The element-recognition export's columns (docs/formats.md), in their relative order.
EXPORT_COLUMNS = ["participant", "trial_index", "property", "element", "repetitions", "chosen",
               "rt_ms", "watched_fraction", "replays", "clip_id", "answered_at",
               "playback_errors", "served_at", "catch_expected", "simulated"]


def _clips(database: str, slug: str) -> list[dict[str, Any]]:
    with session_factory(database)() as s:
        study = s.scalars(select(Study).where(Study.slug == slug)).one()
        return list(study.clips)


def _fixed_bot(manifest: Path, database: str, slug: str, number: int = 0) -> Any:
    """Make a bot over Table II with every trial type's response model at its default."""
    return Bot(slug, 7, number, load_clips(manifest), load_utilities(TABLE2_PATH),
               stimuli=study_stimulus_map(database, slug))


class Chooser:
    """Answers every trial with one choice."""

    def __init__(self, chosen: str) -> None:
        self.chosen = chosen

    def demographics(self) -> dict[str, Any]:
        return {"age": 30, "gender": "female"}

    def answer(self, trial: Any) -> dict[str, Any]:
        return {"chosen": self.chosen, "rt_ms": 900}

    def post(self) -> dict[str, Any]:
        return {"comments": ""}


def _ready(client: FlaskClient, slug: str) -> Walker:
    """Walk a participant to the first trial."""
    walker = run(Walker(slug, Chooser("none"), simulated=False), flask_transport(client),
                 until="ready")
    assert walker.refusals == [], walker.refusals
    return walker


def test_design_shows_every_rating_clip_once_in_balanced_orders(rating_manifest: Path) -> None:
    from study.manifest import clip_record, load_manifest

    clips = [clip_record(c) for c in load_manifest(rating_manifest).clips if c.kind == "rating"]
    rows = design_rows(ELEMENT_RECOGNITION, clips)
    assert rows == 2 * len(clips)
    orders = [trial_list(ELEMENT_RECOGNITION, clips, row) for row in range(rows)]
    for trials in orders:
        assert sorted(t.clip_id for t in trials) == sorted(c["id"] for c in clips)
        assert {t.kind for t in trials} == {ELEMENT_RECOGNITION}
    # Every clip stands at every position equally often over the whole design, and a row
    # and the next one (its reverse) give every clip the middle position on average.
    n = len(clips)
    for clip in clips:
        places = [next(t.index for t in trials if t.clip_id == clip["id"]) for trials in orders]
        assert sorted(places) == sorted(list(range(n)) * 2)
        assert (places[0] + places[1]) / 2 == pytest.approx((n - 1) / 2)
    # Row 2k + 1 is row 2k reversed, and the rows meet every ordered pair of neighbours
    # equally often (first-order carryover balance).
    for even, odd in zip(orders[::2], orders[1::2], strict=True):
        assert [t.clip_id for t in odd] == [t.clip_id for t in reversed(even)]
    pairs = Counter((a.clip_id, b.clip_id) for trials in orders for a, b in pairwise(trials))
    assert len(pairs) == n * (n - 1) and len(set(pairs.values())) == 1


def test_a_session_over_the_api_is_stored_and_exported_with_the_c11_columns(
    client: FlaskClient, db_url: str, new_study, rating_manifest: Path
) -> None:
    slug = new_study(ELEMENT_RECOGNITION, rating_manifest, slug="elements", catch_trials=1)
    n_clips = len(RATING_CLIPS)
    with session_factory(db_url)() as s:
        study = s.scalars(select(Study).where(Study.slug == slug)).one()
        assert (study.kind, study.trial_count, study.rows) == (ELEMENT_RECOGNITION,
                                                               n_clips + 1, 2 * n_clips)
    walkers = []
    for number in range(2):
        bot = _fixed_bot(rating_manifest, db_url, slug, number)
        walker = Walker(slug, bot, number=number,
                        bot_credential=issue_for(db_url, slug, "tests"))
        # Stop after two answers, then resume with the same token: the walk goes on there.
        walker.max_answers = 2
        run(walker, flask_transport(client))
        assert walker.refusals == [] and len(walker.acked) == 2 and not walker.finished
        walker.max_answers = None
        run(walker, flask_transport(client))
        assert walker.refusals == [] and walker.finished, walker.refusals
        walkers.append(walker)
    frames = export_frames(db_url, slug)
    table = frames["element_recognition"]
    # The issue's leading columns, in its order; the common trial columns follow.
    assert list(table.columns[:len(EXPORT_COLUMNS)]) == EXPORT_COLUMNS
    assert len(table) == 2 * (n_clips + 1)
    ordinary = table[table["catch_expected"].isna()]
    # Each clip's own condition is exported beside the answer.
    by_clip = {c["id"]: c for c in _clips(db_url, slug)}
    for row in ordinary.itertuples():
        clip = by_clip[row.clip_id]
        assert (row.property, row.element, row.repetitions) == (
            clip["property"], clip["element"], clip["repetitions"])
        assert row.chosen in CHOICES
    assert sorted(ordinary["clip_id"]) == sorted(list(by_clip) * 2)
    # The catch trial was answered as instructed.
    catch = table[table["catch_expected"].notna()]
    assert len(catch) == 2 and (catch["chosen"] == catch["catch_expected"]).all()
    # Stored answers are exactly the acknowledged ones.
    answers = {(w.number, i): body["chosen"] for w in walkers for i, body in w.acked.items()}
    people = sorted(table["participant"].unique())
    for number, person in enumerate(people):
        mine = table[table["participant"] == person]
        assert {(number, int(i)): c for i, c in zip(mine["trial_index"], mine["chosen"],
                                                    strict=True)} == {
            k: v for k, v in answers.items() if k[0] == number}
    documented = {c for f, c, _t, _d in CODEBOOK if f == "element_recognition.csv"}
    assert set(EXPORT_COLUMNS) <= documented
    assert frames["study"]["study_kind"] == ELEMENT_RECOGNITION
    assert set(table["simulated"]) == {1}


def _unoffered(choice: str) -> MustFail:
    """Declare an answer naming a choice the trial does not offer: refused, naming `chosen`."""
    return MustFail(f"choose {choice}", "answer", 422,
                    body=lambda a: {**a.body, "chosen": choice}, field="chosen")


def test_a_choice_outside_the_nine_is_refused_and_nothing_stored(
    client: FlaskClient, db_url: str, new_study, rating_manifest: Path
) -> None:
    slug = new_study(ELEMENT_RECOGNITION, rating_manifest, slug="elements-bad")
    refused = [_unoffered(bad) for bad in ("warm", "temperature", "rating")]
    # A rating body is no element-recognition answer.
    refused.append(MustFail("rating body", "answer", 422, body={"rating": 2}))
    walker = Walker(slug, Chooser("none"), simulated=False, must_fail=refused,
                    readback=database_readback(db_url), max_answers=1)
    run(walker, flask_transport(client))
    assert walker.refusals == [] and set(walker.checks) == {m.name for m in refused}
    assert all("answers read back" in c for c in walker.checks.values())
    with session_factory(db_url)() as s:
        [stored] = s.scalars(select(Response)).all()
        assert (stored.kind, stored.chosen, stored.rating) == (ELEMENT_RECOGNITION, "none", None)
        assert answer_text(stored) == "none of these"


def test_the_browser_never_learns_the_property_or_element(
    client: FlaskClient, db_url: str, new_study, rating_manifest: Path
) -> None:
    slug = new_study(ELEMENT_RECOGNITION, rating_manifest, slug="elements-blind")
    seen = Recorder(client)
    trials = walk_session(seen, slug, lambda t: {"chosen": "none"})
    assert len(trials) == len(RATING_CLIPS)
    for trial in trials:
        assert trial["choices"] == CHOICES
        assert not {"property", "element", "repetitions", "time_ratio"} & set(trial)
    text = everything(seen, drop_choices=True).replace(',"none"', "")
    assert "choices" in text and words(text, list(PROPERTIES)) == []
    elements = sorted({e for _p, e, _r in RATING_CLIPS})
    assert words(text, elements) == []
    assert words(text, [e.replace(" ", "_") for e in elements]) == []
    assert [c["id"] for c in _clips(db_url, slug) if c["id"] in text] == []


def test_a_study_needs_rating_clips_with_elements(
    db_url: str, new_study, tmp_path: Path, clip_source: Path
) -> None:
    recognition = write_manifest(tmp_path / "r", "recognition",
                                 recognition_entries((1.0,), ("hot", "cold")), clip_source)
    with pytest.raises(StudyError, match="no element-recognition clips"):
        new_study(ELEMENT_RECOGNITION, recognition, slug="no-rating-clips")
    doubled = [entry("rating-hot-fan-r1", "rating", property="hot", element="fan",
                     repetitions=1),
               entry("rating-hot-fan-r1-again", "rating", property="hot", element="fan",
                     repetitions=1)]
    with pytest.raises(StudyError, match="more than one clip for"):
        new_study(ELEMENT_RECOGNITION, write_manifest(tmp_path / "d", "rating", doubled,
                                                      clip_source), slug="doubled")
    with pytest.raises(StudyError, match="cannot offer property groups"):
        new_study(ELEMENT_RECOGNITION, write_manifest(tmp_path / "ok", "rating", doubled[:1],
                                                      clip_source), slug="groups",
                  offer_groups=True)
    with session_factory(db_url)() as s:
        assert s.scalar(select(func.count()).select_from(Study)) == 0


def test_bots_answer_by_the_stated_element_model() -> None:
    table = load_utilities(TABLE2_PATH)
    model = ElementRecognitionModel()
    probs = model.probabilities("fan", 2, table.rows, CHOICES)
    assert sum(probs.values()) == pytest.approx(1.0) and list(probs) == CHOICES
    # Every logit follows the stated formula: sharpness x utility, none fixed.
    for prop in PROPERTIES:
        row = table.rows.get(prop, {}).get("fan")
        utility = row[1] if row and row[1] is not None else 0.0
        assert np.log(probs[prop] / probs["none"]) == pytest.approx(
            model.sharpness * utility - model.none_logit)
    clips = [("hot", "fan", 2), ("cold", "rub", 1)]
    answers = simulate_element_answers(table.rows, clips, participants=4000, seed=1)
    for _prop, element, reps in clips:
        chosen = answers[(answers["element"] == element) & (answers["repetitions"] == reps)]
        expected = model.probabilities(element, reps, table.rows, CHOICES)
        shares = chosen["chosen"].value_counts(normalize=True)
        for choice, p in expected.items():
            # Four standard errors of a share from 4000 draws.
            assert abs(shares.get(choice, 0.0) - p) < 4 * np.sqrt(p * (1 - p) / 4000) + 1e-9


def test_the_trial_type_simulates_the_bot_seeded(rating_manifest: Path) -> None:
    bot = Bot("x", 3, 0, load_clips(rating_manifest), load_utilities(TABLE2_PATH))
    clip = load_clips(rating_manifest)["rating-hot-fan-r2"]
    trial = {"kind": ELEMENT_RECOGNITION, "choices": CHOICES}
    kind = trial_type(ELEMENT_RECOGNITION)
    draws = [kind.simulate(bot, trial, "rating-hot-fan-r2", clip, np.random.default_rng(5))
             for _ in range(2)]
    assert draws[0] == draws[1] and draws[0]["chosen"] in CHOICES and set(draws[0]) == {"chosen"}
    # A bot given another element model answers by it.
    sure = Bot("x", 3, 0, load_clips(rating_manifest), load_utilities(TABLE2_PATH),
               models={ELEMENT_RECOGNITION: ElementRecognitionModel(none_logit=50.0)})
    assert kind.simulate(sure, trial, "c", clip, np.random.default_rng(5)) == {"chosen": "none"}


def test_offer_groups_snapshots_the_catalogue_and_offers_the_group(
    client: FlaskClient, db_url: str, new_study, tmp_path: Path, clip_source: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    manifest = write_manifest(tmp_path / "g", "recognition",
                              recognition_entries((1.0, 2.0), ("hot", "cold")), clip_source)
    monkeypatch.setattr(recognition_type, "catalogue_groups",
                        lambda: {"temperature": ["hot", "cold"]})
    slug = new_study("recognition", manifest, slug="groups", offer_groups=True)
    plain = new_study("recognition", manifest, slug="no-groups")
    with session_factory(db_url)() as s:
        stored = {st.slug: st.offer_groups for st in s.scalars(select(Study))}
    assert stored == {"groups": {"temperature": ["hot", "cold"]}, "no-groups": None}
    bodies = {}
    for name in (slug, plain):
        base = _ready(client, name).base
        bodies[name] = (base, client.get(f"{base}/trials/next").get_json())
    base, trial = bodies[slug]
    assert trial["choices"] == [*PROPERTIES, "temperature"]
    assert trial["choice_labels"] == {"temperature": "hot or cold"}
    plain_base, plain_trial = bodies[plain]
    assert plain_trial["choices"] == list(PROPERTIES) and "choice_labels" not in plain_trial
    time.sleep(max(trial["answerable_in_ms"], plain_trial["answerable_in_ms"]) / 1000)
    # A study that offers no groups refuses a group answer, whatever the schema admits.
    r = client.post(f"{plain_base}/trials/0", json={"chosen": "temperature"})
    assert r.status_code in (400, 422) and "chosen" in json.dumps(r.get_json())
    r = client.post(f"{base}/trials/0", json={"chosen": "temperature"})
    assert r.status_code == 201, r.get_json()
    table = export_frames(db_url, slug)["recognition"]
    assert table["chosen_property"].tolist() == ["temperature"]


def test_offer_groups_is_refused_when_the_catalogue_has_none(
    db_url: str, new_study, tmp_path: Path, clip_source: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    manifest = write_manifest(tmp_path / "g", "recognition",
                              recognition_entries((1.0,), ("hot", "cold")), clip_source)
    monkeypatch.setattr(recognition_type, "catalogue_groups", dict)
    with pytest.raises(StudyError, match="declares no property groups"):
        new_study("recognition", manifest, slug="groups", offer_groups=True)
    codebook = {c: d for f, c, _t, d in CODEBOOK if f == "recognition.csv"}
    assert "group" in codebook["chosen_property"]


def test_choices_come_from_one_place() -> None:
    assert element_choices() == CHOICES
    schema = trial_type(ELEMENT_RECOGNITION).answer_schema()
    assert sorted(schema["properties"]["chosen"]["enum"]) == sorted(CHOICES)


def test_migration_0005_widens_the_kind_and_downgrades(db_url: str) -> None:
    from alembic import command
    from sqlalchemy import inspect

    from study.db import alembic_config, get_engine, upgrade

    engine = get_engine(db_url)
    columns = {c["name"]: c for c in inspect(engine).get_columns("studies")}
    assert "offer_groups" in columns
    if engine.dialect.name != "sqlite":  # SQLite keeps no VARCHAR length to check
        assert columns["kind"]["type"].length == 32
    command.downgrade(alembic_config(db_url), "0004")
    try:
        engine = get_engine(db_url)
        columns = {c["name"]: c for c in inspect(engine).get_columns("studies")}
        assert "offer_groups" not in columns
        if engine.dialect.name != "sqlite":
            assert columns["kind"]["type"].length == 16
    finally:
        upgrade(db_url)
    assert "offer_groups" in {c["name"] for c in inspect(get_engine(db_url)).get_columns("studies")}


@pytest.mark.slow
@pytest.mark.browser
def test_one_element_trial_in_chromium(
    sqlite_url: str, live_server: Any, tmp_path: Path,
    browser: Any, page_for: Any, scene: Path,  # noqa: F811 - the fixtures imported above
) -> None:
    from . import test_browser as b

    clips = rating_entries([("hot", "fan", 1)], b.entry)
    manifest = write_manifest(tmp_path / "one", "rating", clips, scene)
    b.new_study(sqlite_url, ELEMENT_RECOGNITION, manifest, "one-element")
    served = b.serve(live_server, sqlite_url)
    page = page_for()
    page.goto(f"{served.url}/s/one-element")
    page.click("#start")
    b.consent_and_demographics(page, "voluntary")
    b.wait_for_trial(page, 1)
    b.wait_until_answerable(page, "chosen-set")
    values = page.eval_on_selector_all("#choices input", "xs => xs.map(x => x.value)")
    assert values == CHOICES
    labels = page.locator("#choices label").all_inner_texts()
    assert [t.strip().lower() for t in labels] == [*PROPERTIES, "none of these"]
    assert page.locator("#submit-answer").is_disabled()  # a choice is required
    page.check("#choices input[value='none']")
    b.screenshot(page, "element-recognition-trial")
    page.click("#submit-answer")
    code = b.post_questions(page)
    # The choices were still locked when the clip ended (the page's probe saw it).
    ended = page.evaluate("window.__ended.filter(e => e.id === 'clip')")
    assert len(ended) == 1 and ended[0]["locked"] is True
    [person] = b.participant_rows(sqlite_url)
    assert person.completion_code == code and person.state == "done"
    [answer] = person.responses
    assert (answer.kind, answer.chosen, answer.element) == (ELEMENT_RECOGNITION, "none", "fan")
    assert answer.watched_fraction == 1.0
    assert page.errors == []


def test_the_dashboard_shows_and_exports_an_element_study(
    url: str, lab: FlaskClient, make_study, rating_manifest: Path,  # noqa: F811 - fixtures
) -> None:
    import csv
    import io
    import zipfile

    slug = make_study(url, ELEMENT_RECOGNITION, rating_manifest, slug="el-dash")
    walker = Walker(slug, _fixed_bot(rating_manifest, url, slug))
    run(walker, flask_transport(lab))
    assert walker.finished and not walker.refusals
    page = lab.get(f"/dashboard/studies/{slug}").get_data(as_text=True)
    assert f"/dashboard/studies/{slug}/export/element_recognition.csv" in page
    assert "export/ratings.csv" not in page and "export/recognition.csv" not in page
    r = lab.get(f"/dashboard/studies/{slug}/export/element_recognition.csv")
    assert r.status_code == 200
    rows = list(csv.DictReader(io.StringIO(r.get_data(as_text=True))))
    assert len(rows) == len(RATING_CLIPS)
    assert [row["chosen"] for row in sorted(rows, key=lambda x: int(x["trial_index"]))] == [
        walker.acked[i]["chosen"] for i in range(len(RATING_CLIPS))]
    # Another type's answer file is no table of this study.
    assert lab.get(f"/dashboard/studies/{slug}/export/ratings.csv").status_code == 404
    archive = zipfile.ZipFile(io.BytesIO(lab.get(f"/dashboard/studies/{slug}/export.zip").data))
    assert sorted(archive.namelist()) == ["codebook.csv", "element_recognition.csv",
                                          "participants.csv", "stimuli.csv", "study.json"]
    with session_factory(url)() as s:
        person = s.scalars(select(Study).where(Study.slug == slug)).one().participants[0]
        pid, first = person.id, answer_text(person.responses[0])
    shown = lab.get(f"/dashboard/studies/{slug}/participants/{pid}").get_data(as_text=True)
    assert first in shown


def test_study_create_on_the_command_line(tmp_path: Path, rating_manifest: Path) -> None:
    from click.testing import CliRunner

    from planner.common.cli import main

    database = f"sqlite:///{tmp_path / 'cli.db'}"
    runner = CliRunner()
    assert runner.invoke(main, ["db", "upgrade", "--database-url", database]).exit_code == 0
    result = runner.invoke(main, ["study", "create", "--kind", ELEMENT_RECOGNITION, "--slug",
                                  "el-cli", "--clips", str(rating_manifest), "--draft-consent",
                                  "--database-url", database])
    assert result.exit_code == 0, result.output
    assert "/s/el-cli" in result.output
    result = runner.invoke(main, ["study", "create", "--kind", "element-recogniton", "--slug",
                                  "el-typo", "--clips", str(rating_manifest),
                                  "--database-url", database])
    assert result.exit_code != 0 and "did you mean 'element-recognition'" in result.output

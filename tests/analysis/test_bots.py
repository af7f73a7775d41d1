"""Simulated participants and the session walker, over the real HTTP API of a served study."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from werkzeug.serving import make_server

from analysis.bots import (
    MUST_FAIL,
    Bot,
    Call,
    MustFail,
    Reply,
    Walker,
    database_readback,
    httpx_transport,
    run,
)
from analysis.inputs import load_vocabulary, study_frames
from analysis.orchestrate.commands import bots_command
from planner.common.cli import main
from planner.utilities import load_utilities
from study import create_app
from study.db import dispose_engine, upgrade
from study.trial_types import trial_type
from study.trial_types.rating.bots import RatingModel
from study.trial_types.recognition.bots import RecognitionModel, plan_evidence

#: Known true utilities of the bots' response model (made up, not Table II).
TRUE = {("light", "rotate", 1): 2.0, ("light", "rotate", 2): -1.0,
        ("heavy", "fail", 1): 1.0, ("heavy", "fail", 3): -2.0}
PLANS = {
    ("light", 3.0): [("grasp with one hand", 1), ("rotate", 1), ("move", 1)],
    ("heavy", 3.0): [("fail", 1), ("grasp from middle", 1), ("move", 1)],
    ("light", 1.0): [("grasp from middle", 1), ("move", 1)],
    ("heavy", 1.0): [("grasp from middle", 1), ("move", 1)],
}


def _clip(clip_id: str, kind: str, **fields: Any) -> dict[str, Any]:
    record = {"id": clip_id, "kind": kind, "property": None, "element": None,
              "repetitions": None, "time_ratio": None, "plan": None, "duration_s": 0.4,
              "width": 16, "height": 16, "fps": 5, "sha256": "0" * 64,
              "path": f"{clip_id}.mp4", "poster": None}
    return record | fields


def _rating_clips() -> list[dict[str, Any]]:
    """Return one rating clip for each clip of TRUE."""
    return [_clip(f"rating-{p}-{e}-r{r}", "rating", property=p, element=e, repetitions=r)
            for p, e, r in TRUE]


def _manifest(folder: Path, clip_set: str, clips: list[dict[str, Any]]) -> Path:
    from planner.common.files import sha256_file
    from sim.manifest import ClipRecord, write_manifest

    folder.mkdir(parents=True)
    for clip in clips:
        (folder / clip["path"]).write_bytes(b"\x00")
        clip["sha256"] = sha256_file(folder / clip["path"])
    return write_manifest(folder / "manifest.json", clip_set, [ClipRecord(**c) for c in clips])


def _plan(prop: str, ratio: float) -> dict[str, Any]:
    elements = [{"element": e, "motion": e.replace(" ", "_"), "stage": "handle",
                 "repetitions": r, "utility": 0.0, "duration_s": 1.0} for e, r in PLANS[prop,
                                                                                       ratio]]
    return {"schema_version": 1, "kind": "propcomm.plan", "property": prop,
            "time_ratio": ratio, "elements": elements}


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """Serve the study platform on a free local port; yield (base URL, database URL)."""
    url = f"sqlite:///{tmp_path / 'bots.db'}"
    upgrade(url)
    app = create_app({"TESTING": True, "SECRET_KEY": "bots", "DATABASE_URL": url,
                      "JOIN_RATE_LIMIT": "100000 per minute"})
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_port}", url
    server.shutdown()
    thread.join()
    dispose_engine(url)


@pytest.fixture
def true_table(tmp_path: Path) -> Path:
    path = tmp_path / "true.json"
    path.write_text(json.dumps({
        "schema_version": 1, "kind": "propcomm.utilities",
        "provenance": {"source": "test", "date": "2026-12-13", "n": 0, "method": "made up"},
        "utilities": [{"property": p, "element": e, "repetitions": r, "utility": u}
                      for (p, e, r), u in TRUE.items()]
        + [{"property": "heavy", "element": "grasp with one hand", "repetitions": 1,
            "utility": -1.5}],
    }))
    return path


def _create(db: str, kind: str, slug: str, manifest: Path, *extra: str) -> None:
    result = CliRunner().invoke(main, ["study", "create", "--kind", kind, "--slug", slug,
                                       "--clips", str(manifest), "--database-url", db,
                                       "--draft-consent", *extra])
    assert result.exit_code == 0, result.output


def _bots(base: str, db: str, slug: str, table: Path, n: int, seed: int, *extra: str) -> str:
    result = CliRunner().invoke(bots_command, ["--study", slug, "--n", str(n), "--url", base,
                                               "--utilities", str(table), "--seed", str(seed),
                                               "--database-url", db, *extra])
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.slow
def test_rating_bots_follow_the_response_model(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    clips = _rating_clips()
    manifest = _manifest(tmp_path / "rating", "rating", clips)
    for slug in ("r1", "r2"):
        _create(db, "rating", slug, manifest)
    output = _bots(base, db, "r1", true_table, n=12, seed=4)
    assert "12 simulated participants gave 48 answers" in output
    _bots(base, db, "r2", true_table, n=12, seed=4)

    first, second = (study_frames(db, s)["ratings"] for s in ("r1", "r2"))
    assert len(first) == 48 and first["rating"].between(-3, 3).all()
    # Same seed, same answers: compare per bot (join order) and clip.
    key = ["participant", "clip_id"]

    def by_bot(frame: pd.DataFrame) -> list[tuple[int, str, int]]:
        order = {p: i for i, p in enumerate(sorted(frame["participant"].unique()))}
        return sorted((order[p], c, int(r)) for p, c, r in
                      frame[[*key, "rating"]].itertuples(index=False))

    assert by_bot(first) == by_bot(second)
    means = first.groupby(["property", "element", "repetitions"])["rating"].mean()
    for clip, utility in TRUE.items():
        assert abs(means[clip] - utility) < 0.8, (clip, means[clip])

    out = tmp_path / "utilities"
    result = CliRunner().invoke(main, ["analyze", "utilities", "--study", "r1",
                                       "--database-url", db, "--out", str(out),
                                       "--n-boot", "300", "--no-base"])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out / "utilities.csv")
    assert len(table) == 4 and (table["n"] == 12).all()


def test_recognition_bots_choose_by_the_plans_evidence(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    clips = [_clip(f"recognition-{p}-t{ratio:g}", "recognition", property=p, time_ratio=ratio,
                   plan=_plan(p, ratio)) for p, ratio in PLANS]
    manifest = _manifest(tmp_path / "recognition", "recognition", clips)
    _create(db, "recognition", "rec", manifest, "--plausible")
    output = _bots(base, db, "rec", true_table, n=16, seed=1)
    assert "16 simulated participants gave 64 answers" in output
    answers = study_frames(db, "rec")["recognition"]
    assert len(answers) == 64
    properties = load_vocabulary().properties
    assert set(answers["chosen_property"]) <= set(properties)
    correct = answers["shown_property"] == answers["chosen_property"]
    table = load_utilities(true_table)
    model = RecognitionModel()
    for ratio in (1.0, 3.0):
        # Expected rate: the model's probability of the shown property, over both plans.
        expected = np.mean([
            model.probabilities(plan_evidence(PLANS[p, ratio], table.rows, properties))[p]
            for p in ("light", "heavy")])
        observed = correct[answers["time_ratio"] == ratio].mean()
        band = 4 * np.sqrt(expected * (1 - expected) / 32)
        assert abs(observed - expected) < band, (ratio, observed, expected)
    # At ratio 1 no property has evidence (chance, 1/8); at 3 the plans point to theirs.
    assert correct[answers["time_ratio"] == 3.0].mean() > correct[
        answers["time_ratio"] == 1.0].mean()
    assert answers["plausible"].str.len().gt(0).all()

    out = tmp_path / "recognition-results"
    result = CliRunner().invoke(main, ["analyze", "recognition", "--study", "rec",
                                       "--database-url", db, "--out", str(out)])
    assert result.exit_code == 0, result.output
    rates = pd.read_csv(out / "recognition_rates.csv")
    assert rates["n"].tolist() == [32, 32]


def test_a_manifest_whose_clip_changed_is_refused_by_name(tmp_path: Path) -> None:
    from analysis.bots import BotError, load_clips

    manifest = _manifest(tmp_path / "clips", "rating", [
        _clip("rating-light-rotate-r1", "rating", property="light", element="rotate",
              repetitions=1)])
    assert list(load_clips(manifest)) == ["rating-light-rotate-r1"]
    (tmp_path / "clips" / "rating-light-rotate-r1.mp4").write_bytes(b"changed")
    with pytest.raises(BotError, match=r"rating-light-rotate-r1.*'sha256'"):
        load_clips(manifest)


# --- the session walker -------------------------------------------------------------------

def _rating_study(tmp_path: Path, db: str, slug: str) -> Path:
    clips = _rating_clips()
    manifest = _manifest(tmp_path / slug, "rating", clips)
    _create(db, "rating", slug, manifest)
    return manifest


def _responses(db: str) -> list[tuple[str, int, int]]:
    from sqlalchemy import create_engine, text

    engine = create_engine(db)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(text(
                "SELECT p.token, r.trial_index, r.rating FROM responses r JOIN participants p "
                "ON p.id = r.participant_id ORDER BY p.token, r.trial_index")).all()]
    finally:
        engine.dispose()


def test_steps_that_must_fail_are_refused_and_store_nothing(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    manifest = _rating_study(tmp_path, db, "mf")
    import httpx

    from analysis.bots import load_clips, study_stimuli

    bot = Bot("mf", 0, 0, load_clips(manifest), load_utilities(true_table),
              stimuli=study_stimuli(db, "mf"))
    # Every declared request, and one of the test's own: a post before the last trial.
    early_post = MustFail("early post", "answer", 409,
                          path=lambda a: a.path.rsplit("/trials/", 1)[0] + "/post",
                          body={"comments": "too soon"})
    walker = Walker("mf", bot, must_fail=(*MUST_FAIL, early_post),
                    readback=database_readback(db))
    with httpx.Client(base_url=base, timeout=30) as client:
        run(walker, httpx_transport(client))
    assert walker.refusals == [] and walker.finished and walker.completion_code
    # Every step of the session was walked, the server-side instructions step included.
    assert {"join", "consent", "demographics", "instructions", "next", "answer",
            "post"} <= set(walker.timings)
    assert set(walker.checks) == {*MUST_FAIL, "early post"}
    # Each was checked by reading the answers back, not only through the next index.
    assert all(c.endswith("nothing stored (answers read back)") for c in walker.checks.values())
    # Too early is a conflict with the trial's state (409 "timing"), not an invalid body.
    assert walker.checks["early"].startswith("refused with 409")
    stored = _responses(db)
    assert [(i, r) for _, i, r in stored] == [(i, walker.acked[i]["rating"])
                                              for i in range(walker.trial_count)]


def test_a_must_fail_step_is_declared_as_data() -> None:
    with pytest.raises(ValueError, match="step must be one of"):
        MustFail("late", "afterwards", 409)
    declared = MUST_FAIL["replay"]
    assert (declared.step, declared.status) == ("answered", 409)
    assert MUST_FAIL["invalid"].step == "answer" and MUST_FAIL["early"].field == "timing"


def test_bots_join_flagged_and_refused_steps_show_in_the_summary(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    _rating_study(tmp_path, db, "flag")
    output = _bots(base, db, "flag", true_table, 3, 0, "--must-fail", "replay,wrong-token")
    assert "3 simulated participants gave 12 answers" in output
    assert "refused as they must be: replay, wrong-token" in output
    people = study_frames(db, "flag")["participants"]
    assert people["simulated"].astype(bool).all()


def test_a_rerun_with_the_same_seed_resumes_and_says_so(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    _rating_study(tmp_path, db, "again")
    first = _bots(base, db, "again", true_table, 3, 5)
    assert "resumed" not in first
    again = _bots(base, db, "again", true_table, 3, 5)
    # The same seeded bots prove who they are with their session id and resume (finished
    # sessions give no more answers), and the summary says so instead of counting anew.
    assert "3 simulated participants gave 0 answers (3 of them resumed" in again
    assert len(study_frames(db, "again")["participants"]) == 3


def test_an_unknown_must_fail_step_is_refused_by_name() -> None:
    result = CliRunner().invoke(bots_command, ["--study", "x", "--must-fail", "replay,late"])
    assert result.exit_code == 2 and "unknown 'late'" in result.output
    with pytest.raises(ValueError, match="late"):
        Walker("x", None, must_fail=("late",))  # type: ignore[arg-type]


class FakeStudy:
    """A scripted API v1 of one rating study; `lenient` accepts what it must refuse."""

    def __init__(self, trials: int = 3, answerable_ms: int = 300, lenient: bool = False,
                 catch: dict[int, dict[str, Any]] | None = None, late_ms: int = 0) -> None:
        self.trials, self.answerable_ms, self.lenient = trials, answerable_ms, lenient
        # How much later than the trial body says the server counts the clip as ended.
        self.late_ms = late_ms
        self.catch = catch or {}
        self.stored: dict[int, dict[str, Any]] = {}
        self.state = "consent"
        self.clock = 0.0
        self.served_at: float | None = None

    def sleep(self, seconds: float) -> None:
        self.clock += seconds

    def __call__(self, call: Call) -> Reply:
        parts = call.path.split("/")
        if call.path.endswith("/participants") and call.method == "POST":
            return Reply(201, {"token": "tok", "trial_count": self.trials})
        if "tok" not in parts:
            return Reply(404, {"error": "unknown participant token"})
        state = {"state": self.state, "next_index": len(self.stored), "trial_count":
                 self.trials, "completion_code": "C" if self.state == "done" else None}
        if parts[-1] == "tok":
            return Reply(200, state)
        if parts[-1] in ("consent", "demographics"):
            self.state = {"consent": "demographics", "demographics": "trials"}[parts[-1]]
            return Reply(200, {**state, "state": self.state})
        if parts[-1] == "next":
            index = len(self.stored)
            if index == self.trials:
                return Reply(200, {"done": True})
            self.served_at = self.clock
            return Reply(200, {"index": index, "kind": "rating", "clip_id": f"s{index}",
                               "property": "light", "answerable_in_ms": self.answerable_ms,
                               **self.catch.get(index, {})})
        if parts[-1] == "post":
            self.state = "done"
            return Reply(200, {"completion_code": "C"})
        index = int(parts[-1])
        if index in self.stored:
            same = self.stored[index] == call.body
            return Reply(200 if same or self.lenient else 409, {"error": "x"})
        ends = (self.served_at or 0) + (self.answerable_ms + self.late_ms) / 1000
        if self.clock < ends - 0.01 and not self.lenient:
            return Reply(409, {"error": "too early", "field": "timing",
                               "retry_after_ms": round((ends - self.clock) * 1000)})
        self.stored[index] = call.body
        if len(self.stored) == self.trials:
            self.state = "post"
        return Reply(201, {"index": index, **state})


class Rater:
    """Answers for the fake study: always rating 1."""

    def demographics(self) -> dict[str, Any]:
        return {"age": 30, "gender": "female"}

    def answer(self, trial: Any) -> dict[str, Any]:
        return {"rating": 1}

    def post(self) -> dict[str, Any]:
        return {"comments": ""}


def recorded_sleep(study: FakeStudy) -> tuple[list[float], Callable[[float], None]]:
    """Return a list of the waits asked for and a sleep that records them on the study."""
    waits: list[float] = []

    def sleep(seconds: float) -> None:
        waits.append(seconds)
        study.sleep(seconds)

    return waits, sleep


def test_the_walker_watches_each_clip_to_its_end_before_answering() -> None:
    study = FakeStudy(trials=3, answerable_ms=300)
    waits, sleep = recorded_sleep(study)
    walker = run(Walker("fake", Rater()), study, sleep=sleep)
    assert walker.refusals == [] and walker.finished
    assert len(study.stored) == 3 and len(waits) == 3
    assert all(w >= 0.29 for w in waits)
    assert walker.timings["answer"] and "early" not in walker.checks


def test_the_walker_waits_out_a_timing_refusal_and_sends_the_same_answer_again() -> None:
    study = FakeStudy(trials=2, answerable_ms=300, late_ms=200)
    waits, sleep = recorded_sleep(study)
    walker = run(Walker("fake", Rater()), study, sleep=sleep)
    assert walker.refusals == [] and walker.finished
    # Each trial: the advertised 0.3 s, then the 0.2 s the 409 "timing" asked for.
    assert len(waits) == 4 and all(0.29 <= waits[i] <= 0.3 for i in (0, 2))
    assert waits[1] == waits[3] == 0.2
    assert study.stored == {0: {"rating": 1}, 1: {"rating": 1}}
    assert len(walker.timings["answer"]) == 4 and walker.acked == study.stored


def test_a_server_that_accepts_a_must_fail_step_fails_the_walk() -> None:
    for step in ("replay", "early"):
        study = FakeStudy(lenient=True)
        walker = run(Walker("fake", Rater(), must_fail=(step,)), study, sleep=study.sleep)
        assert not walker.finished
        assert walker.refusals and "must fail with" in walker.refusals[0].detail, step
    strict = FakeStudy()
    walker = run(Walker("fake", Rater(), must_fail=("replay", "early", "wrong-token")), strict,
                 sleep=strict.sleep)
    assert walker.refusals == [] and walker.finished
    assert set(walker.checks) == {"replay", "early", "wrong-token"}


def test_a_lost_reply_leaves_the_answer_in_flight_not_refused() -> None:
    study = FakeStudy()

    def dropping(call: Call) -> Reply:
        if call.step == "answer" and call.path.endswith("/1"):
            study(call)  # stored, but the reply never arrives
            return Reply(0, error="ConnectError: reset")
        return study(call)

    walker = run(Walker("fake", Rater()), dropping, sleep=study.sleep)
    assert walker.refusals == [] and walker.interrupted and not walker.finished
    assert set(walker.acked) == {0} and set(walker.in_flight) == {1}
    # Walking again resumes where the server says, and finishes.
    run(walker, study, sleep=study.sleep)
    assert walker.finished and set(walker.acked) == {0, 2}


def test_catch_trials_are_answered_as_instructed() -> None:
    rating, recognition = trial_type("rating"), trial_type("recognition")
    assert rating.instructed({"kind": "rating"}) is None
    assert rating.instructed({"catch_expected": "-1"}) == {"rating": -1}
    with pytest.raises(ValueError, match="outside -3..3"):
        rating.instructed({"catch_expected": "5"})
    choices = ["hot", "cold", "heavy", "light"]
    assert recognition.instructed({"choices": choices, "catch_expected": "cold"}) == {
        "chosen": "cold"}
    assert recognition.instructed({"choices": choices, "catch_expected": "cold",
                                   "plausible": True}) == {"chosen": "cold",
                                                           "plausible": ["cold"]}
    with pytest.raises(ValueError, match="not offered"):
        recognition.instructed({"choices": choices, "catch_expected": "warm"})
    # In a walk, the instructed answer overrides the response model.
    study = FakeStudy(catch={1: {"catch_expected": "-2",
                                 "catch_instruction": "answer -2 for this clip"}})
    run(Walker("fake", Rater()), study, sleep=study.sleep)
    assert [study.stored[i]["rating"] for i in range(3)] == [1, -2, 1]


def test_bots_follow_the_catch_trials_of_a_real_study(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    clips = _rating_clips()
    _create(db, "rating", "catch", _manifest(tmp_path / "catch", "rating", clips),
            "--catch-trials", "1")
    _bots(base, db, "catch", true_table, 4, 0)
    ratings = study_frames(db, "catch")["ratings"]
    catch = ratings[ratings["catch_expected"].notna() & (ratings["catch_expected"] != "")]
    assert len(catch) == 4
    assert (catch["rating"].astype(int) == catch["catch_expected"].astype(int)).all()
    assert (catch["watched_fraction"] == 1.0).all()


def test_bots_map_opaque_stimulus_names_to_manifest_clips(true_table: Path) -> None:
    clips = {"rating-light-rotate-r1": _clip("rating-light-rotate-r1", "rating",
                                             property="light", element="rotate",
                                             repetitions=1)}
    table = load_utilities(true_table)
    bot = Bot("s", 0, 0, clips, table, {"rating": RatingModel(noise_sd=0, offset_sd=0)},
              stimuli={"s0123": "rating-light-rotate-r1"})
    answer = bot.answer({"kind": "rating", "clip_id": "s0123", "property": "light"})
    assert answer["rating"] == round(TRUE[("light", "rotate", 1)])
    blind = Bot("s", 0, 0, clips, table)
    with pytest.raises(Exception, match="no stimulus map"):
        blind.answer({"kind": "rating", "clip_id": "s0123", "property": "light"})

"""Simulated participants over the real HTTP API of a served study platform."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from werkzeug.serving import make_server

from analysis.inputs import load_vocabulary, study_frames
from analysis.simulate import RecognitionModel, plan_evidence
from planner.cli import main
from planner.utilities import load_utilities
from study import create_app
from study.db import dispose_engine, upgrade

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
              "repetitions": None, "time_ratio": None, "plan": None, "duration_s": 1.0,
              "width": 16, "height": 16, "fps": 5, "sha256": "0" * 64,
              "path": f"{clip_id}.mp4", "poster": None}
    return record | fields


def _manifest(folder: Path, clip_set: str, clips: list[dict[str, Any]]) -> Path:
    from sim.manifest import ClipRecord, write_manifest
    from sim.render import sha256_file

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
                                       "--clips", str(manifest), "--database-url", db, *extra])
    assert result.exit_code == 0, result.output


def _bots(base: str, db: str, slug: str, table: Path, n: int, seed: int) -> str:
    result = CliRunner().invoke(main, ["bots", "--study", slug, "--n", str(n), "--url", base,
                                       "--utilities", str(table), "--seed", str(seed),
                                       "--database-url", db])
    assert result.exit_code == 0, result.output
    return result.output


def test_rating_bots_follow_the_response_model(
    tmp_path: Path, served: tuple[str, str], true_table: Path
) -> None:
    base, db = served
    clips = [_clip(f"rating-{p}-{e}-r{r}", "rating", property=p, element=e, repetitions=r)
             for p, e, r in TRUE]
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

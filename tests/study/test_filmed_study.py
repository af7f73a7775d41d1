"""A study runs on a lab's filmed clips exactly as on rendered ones, and stays blind."""

from __future__ import annotations

from pathlib import Path

import pytest

from study.db import session_factory
from study.export import export_frames
from study.models import Study
from tests.sim.test_filmed import RATING, film, planned_s, write_map

from .test_blind import Recorder, everything, walk_session, words

pytestmark = [pytest.mark.slow, pytest.mark.render]


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return the manifest of two filmed rating clips imported at a tiny size."""
    from sim.filmed import import_clips

    folder = tmp_path_factory.mktemp("lab-videos")
    film(folder / "rotate-1.mp4", planned_s("rating", "light", "rotate", 1))
    film(folder / "fan-1.mp4", planned_s("rating", "hot", "fan", 1))
    rows = [{**RATING, "file": "rotate-1.mp4"},
            {"kind": "rating", "property": "hot", "element": "fan", "repetitions": 1,
             "file": "fan-1.mp4"}]
    return import_clips(write_map(folder, rows), folder / "clips", 96, 54, 10)


def test_a_rating_study_runs_on_imported_clips_blind_and_exports_their_source(
    client, db_url, new_study, imported
):
    slug = new_study("rating", imported, slug="lab-clips")
    browser = Recorder(client)
    trials = walk_session(browser, slug, lambda t: {"rating": 2})
    assert sorted(t["property"] for t in trials) == ["hot", "light"]
    text = everything(browser, drop_choices=False)
    # Opaque names only: neither readable ids, elements nor the lab's file names leak.
    assert words(text, ["rotate", "fan", "filmed"]) == []
    with session_factory(db_url)() as s:
        study = s.query(Study).filter_by(slug=slug).one()
        assert {c["source"] for c in study.clips} == {"filmed"}
        readable = [c["id"] for c in study.clips]
    assert [c for c in readable if c in text] == []
    assert "rotate-1" not in text and "fan-1" not in text
    frames = export_frames(db_url, slug)
    ratings, stimuli = frames["ratings"], frames["stimuli"]
    assert len(ratings) == 2 and set(ratings["rating"]) == {2}
    assert set(stimuli["source"]) == {"filmed"} and set(stimuli["clip_id"]) == set(readable)

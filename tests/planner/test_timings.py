"""Timings load, save, cover the catalogue and reject malformed files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from planner.catalogue import load_catalogue
from planner.timings import TIMINGS_PATH, Timings, TimingsError, load_timings, save_timings

from .helpers import edited


def test_packaged_timings_cover_the_catalogue() -> None:
    timings = load_timings()
    timings.check(load_catalogue())
    assert timings.status in ("provisional", "measured")
    assert timings.default_duration() == pytest.approx(
        timings.duration("grasp from middle") + timings.duration("move"))


def test_repeatable_elements_take_longer_with_more_repetitions() -> None:
    timings, cat = load_timings(), load_catalogue()
    for m in cat.motions:
        values = timings.motions[m.name]
        assert len(values) == m.max_repetitions
        assert list(values) == sorted(values), m.name


def test_round_trip(tmp_path: Path) -> None:
    original = load_timings()
    measured = Timings("measured", "2026-12-13T01:00:00+00:00", "ab" * 32,
                       dict(original.motions), dict(original.transitions))
    path = save_timings(measured, tmp_path / "t.json")
    again = load_timings(path)
    assert again == measured
    assert json.loads(path.read_text())["transitions"]["left->both_middle"] == \
        measured.transition("left", "both_middle")
    # Saving must not touch the packaged file when a path is given.
    assert load_timings(TIMINGS_PATH).status == original.status


def test_lookup_errors() -> None:
    timings = load_timings()
    with pytest.raises(TimingsError, match="Did you mean 'fan'"):
        timings.duration("fann")
    with pytest.raises(TimingsError, match="1..1 repetitions, not 2"):
        timings.duration("move", 2)
    with pytest.raises(TimingsError, match="No timing for transition none->left"):
        timings.transition("none", "left")


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d["motions"].__setitem__("fan", [1.0, -2.0, 3.0, 4.0]),
     r"motions\['fan'\]\[1\]: must be a positive number"),
    (lambda d: d["motions"].__setitem__("fan", [1.0, 2.0]), r"motions\['fan'\]: must be a list"),
    (lambda d: d.__setitem__("status", "guessed"), r"field 'status' must be one of"),
    (lambda d: d["transitions"].__setitem__("left-both_top", 1.0), r"key must be 'from->to'"),
])
def test_malformed_timings(tmp_path: Path, edit, expected) -> None:
    path = edited(tmp_path, "timings", edit)
    with pytest.raises(TimingsError, match=expected) as info:
        load_timings(path)
    assert str(path) in str(info.value)


def test_check_reports_missing_motion(tmp_path: Path) -> None:
    path = edited(tmp_path, "timings", lambda d: d["motions"].pop("rotate"))
    with pytest.raises(TimingsError, match="lack key element 'rotate'"):
        load_timings(path).check(load_catalogue())


def test_check_reports_names_the_catalogue_lacks(tmp_path: Path) -> None:
    def rename(d: dict) -> None:
        d["motions"]["raise and lowr"] = d["motions"]["raise and lower"]
    path = edited(tmp_path, "timings", rename)
    with pytest.raises(TimingsError, match=r"key element 'raise and lowr', which the catalogue"
                                           r" .* lacks\. Did you mean 'raise and lower'"):
        load_timings(path).check(load_catalogue())
    path = edited(tmp_path, "timings", lambda d: d["transitions"].__setitem__("left->none", 1.0))
    with pytest.raises(TimingsError, match=r"transition left->none, which the catalogue"):
        load_timings(path).check(load_catalogue())

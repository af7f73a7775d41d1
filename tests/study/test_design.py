"""Williams Latin squares and the trial lists built from them."""

from __future__ import annotations

import json
from collections import Counter
from itertools import groupby, pairwise
from pathlib import Path

import pytest

from study.design import PROPERTIES, design_rows, trial_list, williams
from study.manifest import Manifest, clip_record, load_manifest


@pytest.mark.parametrize("n", range(1, 12))
def test_williams_is_latin_and_carryover_balanced(n: int) -> None:
    square = williams(n)
    assert len(square) == (n if n % 2 == 0 else 2 * n)
    for row in square:
        assert sorted(row) == list(range(n))  # each item once per row
    for column in zip(*square, strict=True):
        # Each item equally often per column: once per n rows.
        assert Counter(column) == {i: len(square) // n for i in range(n)}
    carry = Counter(pair for row in square for pair in pairwise(row))
    expected = 1 if n % 2 == 0 else 2
    assert set(carry) == {(a, b) for a in range(n) for b in range(n) if a != b}
    assert set(carry.values()) <= {expected}


def test_williams_rejects_empty() -> None:
    with pytest.raises(ValueError, match="at least one"):
        williams(0)


def _clips(manifest: Path, kind: str) -> list[dict]:
    return [clip_record(c) for c in load_manifest(manifest).clips if c.kind == kind]


def test_rating_rows_are_property_blocks_from_squares(rating_manifest: Path) -> None:
    clips = _clips(rating_manifest, "rating")
    rows = design_rows("rating", clips)
    assert rows == 6  # three properties: odd, so square plus mirror
    block_orders = []
    for row in range(rows):
        trials = trial_list("rating", clips, row)
        assert sorted(t.clip_id for t in trials) == sorted(c["id"] for c in clips)
        assert [t.index for t in trials] == list(range(len(clips)))
        blocks = [p for p, _ in groupby(t.property for t in trials)]
        assert sorted(blocks) == sorted({"hot", "cold", "heavy"})  # each block contiguous once
        block_orders.append(tuple(blocks))
    # Block order follows the 3-property Williams square: all six orders appear once.
    assert len(set(block_orders)) == 6
    hot_orders = {
        tuple(t.clip_id for t in trial_list("rating", clips, r) if t.property == "hot")
        for r in range(rows)
    }
    assert len(hot_orders) == 6  # the 3-clip hot block walks its own square


def test_recognition_rows_balance_ratios_and_properties(recognition_manifest: Path) -> None:
    clips = _clips(recognition_manifest, "recognition")
    rows = design_rows("recognition", clips)
    assert rows == 40  # lcm(2*5 ratio rows, 8 property rows)
    first_ratio = Counter()
    first_property = Counter()
    for row in range(rows):
        trials = trial_list("recognition", clips, row)
        assert sorted(t.clip_id for t in trials) == sorted(c["id"] for c in clips)
        for block in range(5):
            chunk = trials[block * 8 : block * 8 + 8]
            assert len({t.time_ratio for t in chunk}) == 1
            assert sorted(t.property for t in chunk) == sorted(PROPERTIES)
        first_ratio[trials[0].time_ratio] += 1
        first_property[trials[0].property] += 1
    assert set(first_ratio.values()) == {8} and set(first_property.values()) == {5}


def test_trial_list_is_deterministic(recognition_manifest: Path) -> None:
    clips = _clips(recognition_manifest, "recognition")
    assert trial_list("recognition", clips, 7) == trial_list("recognition", clips, 7)
    assert trial_list("recognition", clips, 47) == trial_list("recognition", clips, 7)


def test_unknown_kind_is_named(rating_manifest: Path) -> None:
    with pytest.raises(ValueError, match="unknown study kind 'ratings'"):
        design_rows("ratings", _clips(rating_manifest, "rating"))


def load_manifest_path(folder: Path, data: dict) -> Manifest:
    """Write data as folder/manifest.json and load it."""
    (folder / "manifest.json").write_text(json.dumps(data))
    return load_manifest(folder / "manifest.json")


def test_manifest_errors_name_file_clip_and_field(tmp_path: Path, rating_manifest: Path) -> None:
    good = json.loads(rating_manifest.read_text())
    for clip in good["clips"]:
        (tmp_path / clip["path"]).write_bytes((rating_manifest.parent / clip["path"]).read_bytes())

    def broken(change, match: str) -> None:
        data = json.loads(json.dumps(good))
        change(data)
        path = tmp_path / "manifest.json"
        path.write_text(json.dumps(data))
        with pytest.raises(ValueError, match=match):
            load_manifest(path)

    assert len(load_manifest_path(tmp_path, good).clips) == len(good["clips"])
    broken(lambda d: d.update(kind="propcomm.plan"), "'kind' must be .*got 'propcomm.plan'")
    broken(lambda d: d.update(schema_version=2), "'schema_version' must be 1, got 2")
    broken(lambda d: d["clips"][0].update(property="hott"), r"clips\[0\] .*did you mean 'hot'")
    broken(lambda d: d["clips"][1].update(kind="ratin"), r"clips\[1\] .*did you mean 'rating'")
    broken(lambda d: d["clips"][0].update(path="../escape.mp4"), "must be a path relative to")
    broken(lambda d: d["clips"][0].update(path="missing.mp4"), "does not exist")
    broken(lambda d: d["clips"][0].update(sha256="0" * 64), "'sha256': .* the manifest says 0+")
    broken(lambda d: d["clips"][0].update(repetitions=5), "'repetitions': must be 1..4, got 5")
    broken(lambda d: d["clips"][0].update(id="a/b"), "field 'id'")
    broken(lambda d: d["clips"].append(dict(d["clips"][0])), "occurs more than once")
    broken(lambda d: d.update(clips=[]), "non-empty list")
    with pytest.raises(ValueError, match="no such clip manifest"):
        load_manifest(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_manifest(tmp_path / "bad.json")

"""Williams Latin squares and the trial lists built from them."""

from __future__ import annotations

import json
from collections import Counter
from itertools import groupby, pairwise
from pathlib import Path

import pytest

from planner.common.method import RATING_SCALE
from study.design import (
    PROPERTIES,
    Trial,
    design_rows,
    keyed_order,
    reversal_paired_williams,
    trial_list,
    williams,
)
from study.design_cli import arrival_rows, balance, catalogue_clips
from study.manifest import Manifest, clip_record, load_manifest
from study.models import new_stimulus_key
from study.trial_types import KINDS, trial_type

#: Stimulus keys of several studies made from one manifest (any key must balance alike).
KEYS = ["", "k1", new_stimulus_key(), new_stimulus_key()]
#: Test ids of KEYS: the fresh keys differ per process, and pytest-xdist's workers must
#: collect the same test names.
KEY_IDS = ["", "k1", "fresh-1", "fresh-2"]

#: The issue's bound on every clip's mean position within its block over 20 arrivals.
LOW, HIGH = 0.35, 0.65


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


@pytest.mark.parametrize("n", range(1, 12))
def test_reversal_paired_williams_balances_every_pair_of_rows(n: int) -> None:
    square = reversal_paired_williams(n)
    assert len(square) == 2 * n
    for row in square:
        assert sorted(row) == list(range(n))
    for column in zip(*square, strict=True):
        assert Counter(column) == {i: 2 for i in range(n)}  # each item twice per position
    # Row 2k+1 is row 2k reversed, so every even prefix averages to the middle.
    for k in range(n):
        assert square[2 * k + 1] == square[2 * k][::-1]
    carry = Counter(pair for row in square for pair in pairwise(row))
    if n > 1:
        assert carry == {(a, b): 2 for a in range(n) for b in range(n) if a != b}


def _clips(manifest: Path, kind: str) -> list[dict]:
    return [clip_record(c) for c in load_manifest(manifest).clips if c.kind == kind]


@pytest.fixture(scope="module")
def catalogue_rating() -> list[dict]:
    """Return the clips `render rating-set` would produce from the catalogue and utilities."""
    return catalogue_clips("rating")


def _first_twenty(clips: list[dict], key: str = "") -> list[list[Trial]]:
    return [trial_list("rating", clips, row, key=key)
            for row in arrival_rows(design_rows("rating", clips), 20)]


@pytest.mark.parametrize("key", KEYS[:2])
def test_first_twenty_arrivals_see_every_clip_mid_block(catalogue_rating: list[dict],
                                                        key: str) -> None:
    assert len(catalogue_rating) > 100 and len({c["property"] for c in catalogue_rating}) == 8
    orders = _first_twenty(catalogue_rating, key)
    assert len({row for row in arrival_rows(design_rows("rating", catalogue_rating), 20)}) == 20
    result = balance("rating", orders)
    assert set(result.clips) == {c["id"] for c in catalogue_rating}
    low, high = result.clip_range
    assert low >= LOW and high <= HIGH, result.worst_clip


@pytest.mark.parametrize("key", KEYS, ids=KEY_IDS)
@pytest.mark.parametrize("kind", KINDS)
def test_positions_are_exact_at_multiples_of_the_balance_unit(
    kind: str, key: str, catalogue_rating: list[dict], recognition_manifest: Path
) -> None:
    # Element-recognition studies show the rating clips.
    clips = catalogue_rating if kind != "recognition" else _clips(recognition_manifest, kind)
    unit, rows = trial_type(kind).balance_unit(clips), design_rows(kind, clips)
    assert rows % unit == 0
    arrivals = [trial_list(kind, clips, row, key=key)
                for row in arrival_rows(rows, 2 * unit + 1)]
    for n in (unit, 2 * unit):
        result = balance(kind, arrivals[:n])
        for pos in [*result.blocks.values(), *result.clips.values()]:
            assert pos == pytest.approx(0.5)
    # One arrival more tips some position off the middle: the measure can tell.
    result = balance(kind, arrivals)
    assert max(abs(p - 0.5) for p in [*result.blocks.values(), *result.clips.values()]) > 0.001


def test_the_same_row_differs_between_studies_of_one_manifest(
    catalogue_rating: list[dict], recognition_manifest: Path
) -> None:
    recognition = _clips(recognition_manifest, "recognition")
    for kind, clips in (("rating", catalogue_rating), ("recognition", recognition),
                        ("element-recognition", catalogue_rating)):
        for row in (0, 3):
            orders = {tuple(t.clip_id for t in trial_list(kind, clips, row, key=key))
                      for key in KEYS}
            assert len(orders) == len(KEYS), (kind, row)
    # Which property each square position stands for is keyed: the published order
    # tells nothing of a study's.
    firsts = Counter(keyed_order(new_stimulus_key(), "properties", PROPERTIES)[0]
                     for _ in range(400))
    assert set(firsts) == set(PROPERTIES)


@pytest.mark.parametrize("key", KEYS, ids=KEY_IDS)
def test_block_order_stays_a_property_williams_square(catalogue_rating: list[dict],
                                                      key: str) -> None:
    rows = design_rows("rating", catalogue_rating)
    square = williams(8)
    assert rows % len(square) == 0
    assert rows >= 2 * max(Counter(c["property"] for c in catalogue_rating).values())
    # The square permutes the study's keyed property order.
    props = keyed_order(key, "properties", PROPERTIES)
    for row in range(rows):
        trials = trial_list("rating", catalogue_rating, row, key=key)
        assert sorted(t.clip_id for t in trials) == sorted(c["id"] for c in catalogue_rating)
        blocks = [p for p, _ in groupby(t.property for t in trials)]
        assert blocks == [props[i] for i in square[row % len(square)]]


def test_repetition_orders_differ_between_participants(catalogue_rating: list[dict]) -> None:
    seen: dict[tuple[str, str], set[tuple[int, ...]]] = {}
    for trials in _first_twenty(catalogue_rating):
        runs: dict[tuple[str, str], list[int]] = {}
        for t in trials:
            runs.setdefault((t.property, str(t.element)), []).append(int(t.repetitions or 0))
        for key, reps in runs.items():
            seen.setdefault(key, set()).add(tuple(reps))
    repeated = {key: orders for key, orders in seen.items() if len(next(iter(orders))) > 1}
    assert repeated  # the catalogue has repeatable elements
    for key, orders in repeated.items():
        assert len(orders) > 1, f"{key} is shown in one repetition order to everybody"
    # Nor do most participants see an element's repetitions in a monotone run (1->4, 4->1).
    monotone = sum(
        1 for orders in repeated.values() for o in orders
        if list(o) in (sorted(o), sorted(o, reverse=True))
    )
    assert monotone < sum(len(o) for o in repeated.values()) / 2


def test_rating_list_is_a_pure_function_of_key_clips_and_row(
    catalogue_rating: list[dict]
) -> None:
    rows = design_rows("rating", catalogue_rating)
    shuffled = list(reversed(catalogue_rating))
    for row in (0, 5, rows - 1):
        trials = trial_list("rating", catalogue_rating, row, key="k1")
        # Input order does not matter, nor the process: it resumes alike on any worker.
        assert trial_list("rating", shuffled, row, key="k1") == trials
        assert trial_list("rating", catalogue_rating, row + rows, key="k1") == trials


def test_rating_rows_are_property_blocks_from_squares(rating_manifest: Path) -> None:
    clips = _clips(rating_manifest, "rating")
    rows = design_rows("rating", clips)
    assert rows == 6  # three properties: odd, so square plus its reversed rows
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


@pytest.mark.parametrize("key", KEYS, ids=KEY_IDS)
def test_recognition_rows_balance_ratios_and_properties(recognition_manifest: Path,
                                                        key: str) -> None:
    clips = _clips(recognition_manifest, "recognition")
    rows = design_rows("recognition", clips)
    assert rows == 40  # lcm(2*5 ratio rows, 8 property rows)
    first_ratio: Counter[float | None] = Counter()
    first_property: Counter[str] = Counter()
    position: Counter[tuple[str, int]] = Counter()
    for row in range(rows):
        trials = trial_list("recognition", clips, row, key=key)
        position.update((t.property, t.index % 8) for t in trials)
        assert sorted(t.clip_id for t in trials) == sorted(c["id"] for c in clips)
        for block in range(5):
            chunk = trials[block * 8 : block * 8 + 8]
            assert len({t.time_ratio for t in chunk}) == 1
            assert sorted(t.property for t in chunk) == sorted(PROPERTIES)
        first_ratio[trials[0].time_ratio] += 1
        first_property[trials[0].property] += 1
    assert set(first_ratio.values()) == {8} and set(first_property.values()) == {5}
    # Over a whole period every property sits at every place of a block equally often.
    assert set(position.values()) == {rows * 5 // 8}


def test_trial_list_is_deterministic(recognition_manifest: Path) -> None:
    clips = _clips(recognition_manifest, "recognition")
    assert trial_list("recognition", clips, 7) == trial_list("recognition", clips, 7)
    assert trial_list("recognition", clips, 47) == trial_list("recognition", clips, 7)


def test_recognition_needs_the_whole_grid(recognition_manifest: Path) -> None:
    clips = [c for c in _clips(recognition_manifest, "recognition")
             if not (c["property"] == "cold" and c["time_ratio"] == 2.0)]
    with pytest.raises(ValueError, match="missing: cold at ratio 2$"):
        trial_list("recognition", clips, 0)


def test_unknown_kind_is_named(rating_manifest: Path) -> None:
    with pytest.raises(ValueError, match="unknown study kind 'ratings'"):
        design_rows("ratings", _clips(rating_manifest, "rating"))
    with pytest.raises(ValueError, match="valid kinds: rating, recognition"):
        trial_list("ratings", _clips(rating_manifest, "rating"), 0)


def test_the_design_pieces_know_no_kind() -> None:
    assert set(KINDS) == {"rating", "recognition", "element-recognition"}
    source = Path(__file__).parents[2].joinpath("study", "design.py").read_text()
    assert "kind ==" not in source and "kind !=" not in source
    # Each kind's design lives in its trial type's folder, not here.
    assert [kind for kind in KINDS if f'"{kind}"' in source] == []


def _ordinary(trials: list[Trial]) -> list[Trial]:
    return [t for t in trials if t.catch_expected is None]


@pytest.mark.parametrize("kind", KINDS)
def test_catch_trials_are_spread_and_vary_by_row(
    kind: str, catalogue_rating: list[dict], recognition_manifest: Path
) -> None:
    # Element-recognition studies show the rating clips.
    clips = catalogue_rating if kind != "recognition" else _clips(recognition_manifest, kind)
    block = trial_type(kind).block
    k = 3
    positions, answers = set(), set()
    for row in range(design_rows(kind, clips)):
        plain = trial_list(kind, clips, row, key="k1")
        trials = trial_list(kind, clips, row, catch_trials=k, key="k1")
        assert len(trials) == len(plain) + k
        assert [t.index for t in trials] == list(range(len(trials)))
        # Without its catch trials the list is the ordinary one, in the same order.
        assert [t.clip_id for t in _ordinary(trials)] == [t.clip_id for t in plain]
        # Blocks stay contiguous: a catch trial shows a clip of the block it sits in.
        assert len([v for v, _ in groupby(getattr(t, block) for t in trials)]) == len(
            [v for v, _ in groupby(getattr(t, block) for t in plain)])
        catch = [t for t in trials if t.catch_expected is not None]
        assert len(catch) == k
        where = tuple(t.index for t in catch)
        assert 0 not in where and len(trials) - 1 not in where
        # Spread: the j-th catch trial falls in the j-th of k equal stretches of the
        # gaps between ordinary trials (counted by the ordinary trials before it).
        gaps = len(plain) - 1
        before = [i - j for j, i in enumerate(where)]
        assert all(j * gaps // k < b <= (j + 1) * gaps // k for j, b in enumerate(before))
        for t in catch:
            assert t.clip_id in {c["id"] for c in clips}
            assert t.catch_instruction and t.catch_instruction.strip()
            neighbours = {trials[t.index - 1].clip_id, trials[t.index + 1].clip_id}
            assert t.clip_id not in neighbours
            if kind == "rating":
                assert int(t.catch_expected or "") in set(RATING_SCALE) - {0}
                assert f"{int(t.catch_expected or ''):+d}" in t.catch_instruction
            elif kind == "recognition":
                assert t.catch_expected in PROPERTIES and t.catch_expected != t.property
                assert f'"{t.catch_expected}"' in t.catch_instruction
            else:  # element recognition also offers "none of these"
                assert t.catch_expected in [*PROPERTIES, "none"]
                assert t.catch_expected != t.property
                assert f'"{t.catch_expected}' in t.catch_instruction
        assert all(t.catch_instruction is None for t in _ordinary(trials))
        assert trial_list(kind, clips, row, catch_trials=k, key="k1") == trials
        positions.add(where)
        answers.add(tuple(t.catch_expected for t in catch))
    assert len(positions) > 1 and len(answers) > 1


@pytest.mark.parametrize("bad", [-1, 6, 1.5, True, "2"])
def test_catch_trial_count_is_checked(rating_manifest: Path, bad: object) -> None:
    clips = _clips(rating_manifest, "rating")  # 6 clips: 5 gaps between them
    with pytest.raises(ValueError, match="catch_trials must be"):
        trial_list("rating", clips, 0, catch_trials=bad)  # type: ignore[arg-type]
    assert len(trial_list("rating", clips, 0, catch_trials=5)) == 11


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
    broken(lambda d: d["clips"][0].update(property="hott"), r"(?i)clips\[0\] .*did you mean 'hot'")
    broken(lambda d: d["clips"][1].update(kind="ratin"), r"(?i)clips\[1\] .*did you mean 'rating'")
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

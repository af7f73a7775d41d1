"""The catalogue loads, covers Table II, and names file, row and field when malformed."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import pytest

from planner.catalogue import CatalogueError, load_catalogue
from planner.utilities import TABLE2_PATH

from .helpers import edited

TABLE2_CSV = Path("/work/shared/reference/key_elements_table2.csv")


def table2_csv_names() -> set[str]:
    """Return the element names of the reference Table II, defaults included."""
    with TABLE2_CSV.open(encoding="utf-8") as fh:
        return {row["element"] for row in csv.DictReader(fh)}


def test_catalogue_has_the_36_key_elements_plus_two_defaults() -> None:
    cat = load_catalogue()
    assert len(cat.motions) == 38
    assert [m.name for m in cat.motions if m.default] == ["grasp from middle", "move"]
    assert cat.default_sequence == ("grasp from middle", "move")
    assert {m.stage for m in cat.motions} == {"prepare", "grasp", "handle", "transport"}


@pytest.mark.skipif(not TABLE2_CSV.exists(), reason="reference data not on this machine")
def test_every_table2_element_is_a_motion() -> None:
    assert table2_csv_names() == set(load_catalogue().names)


def test_every_element_in_table2_json_resolves_to_a_motion() -> None:
    cat = load_catalogue()
    data = json.loads(TABLE2_PATH.read_text(encoding="utf-8"))
    for entry in data["utilities"]:
        motion = cat.motion(entry["element"])
        assert entry["repetitions"] <= motion.max_repetitions


def test_motion_lookup_by_name_and_id_and_did_you_mean() -> None:
    cat = load_catalogue()
    assert cat.motion("raise and lower") is cat.motion("raise_and_lower")
    with pytest.raises(CatalogueError, match=r"Did you mean 'raise and lower'"):
        cat.motion("raise and lowr")


def test_loaded_data_is_frozen() -> None:
    cat = load_catalogue()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cat.motions[0].name = "x"  # type: ignore[misc]
    with pytest.raises(TypeError):
        cat.hold_states["x"] = "y"  # type: ignore[index]


def test_transition_lookup() -> None:
    cat = load_catalogue()
    t = cat.transition("left", "both_middle")
    assert t.id == "regrasp_left_to_both_middle"
    with pytest.raises(CatalogueError, match="No transition none->left"):
        cat.transition("none", "left")


def test_subgoals_expand_cycles_per_repetition() -> None:
    fan = load_catalogue().motion("fan")
    poses = fan.subgoals.expand(3)
    cycle = [p for p in poses if p[1] == "cycle"]
    assert len(cycle) == 3 * len(fan.subgoals.cycle)
    assert [p[2] for p in cycle][-1] == 3
    assert poses[0][1] == "enter" and poses[-1][1] == "exit"


def test_hold_out_same_keeps_the_hold() -> None:
    move = load_catalogue().motion("move")
    assert move.leaves("both_top") == "both_top"


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d["motions"][5].__setitem__("stage", "prepar"),
     r"motions\[5\] \(wipe\), field 'stage': unknown stage 'prepar'\. Did you mean 'prepare'"),
    (lambda d: d["motions"][3]["hold_in"].append("bothmiddle"),
     r"motions\[3\] \(fan\), field 'hold_in': unknown name 'bothmiddle'"),
    (lambda d: d["motions"][2].pop("repeatable"),
     r"motions\[2\] \(touch and withdraw\), field 'repeatable': missing"),
    (lambda d: d["motions"][2].__setitem__("repeatable", "yes"),
     r"field 'repeatable': must be bool"),
    (lambda d: d["motions"][4].__setitem__("name", "fan"),
     r"motions\[4\], field 'name': duplicate 'fan'"),
    (lambda d: d["transitions"][1].__setitem__("to", "none"),
     r"transitions\[1\], field 'to': must be a held state"),
    (lambda d: d.__setitem__("schema_version", 2),
     r"schema_version 2 is not supported \(this propcomm reads 1\)"),
])
def test_malformed_catalogue_names_file_row_and_field(tmp_path: Path, edit, expected) -> None:
    path = edited(tmp_path, "catalogue", edit)
    with pytest.raises(CatalogueError, match=expected) as info:
        load_catalogue(path)
    assert str(path) in str(info.value)


def test_unreadable_catalogue(tmp_path: Path) -> None:
    bad = tmp_path / "c.json"
    bad.write_text("{not json", encoding="utf-8")
    with pytest.raises(CatalogueError, match=r"c\.json: not readable JSON"):
        load_catalogue(bad)
    with pytest.raises(CatalogueError, match="missing.json: no such file"):
        load_catalogue(tmp_path / "missing.json")


def test_the_packaged_catalogue_declares_the_temperature_group() -> None:
    cat = load_catalogue()
    assert cat.group("temperature") == ("hot", "cold")
    with pytest.raises(CatalogueError, match="Unknown property group 'temprature'.*temperature"):
        cat.group("temprature")


def test_a_catalogue_without_groups_still_loads(tmp_path: Path) -> None:
    path = edited(tmp_path, "catalogue", lambda d: d.pop("groups", None))
    cat = load_catalogue(path)
    assert dict(cat.groups) == {}
    with pytest.raises(CatalogueError, match="declares no groups"):
        cat.group("temperature")


@pytest.mark.parametrize(("groups", "message"), [
    (["hot", "cold"], "must be an object"),
    ({"temperature": ["hot", "warm"]}, "unknown property 'warm'"),
    ({"temperature": ["hot"]}, "at least two distinct"),
    ({"temperature": ["hot", "hot"]}, "at least two distinct"),
    ({"temperature": "hot"}, "list of property names"),
    ({"temperature": ["hot", "cold"], "feel": ["cold", "sticky"]},
     "'cold' is already in group 'temperature'"),
    ({"hot": ["hot", "cold"]}, "not a property"),
])
def test_malformed_groups_are_refused(tmp_path: Path, groups: object, message: str) -> None:
    path = edited(tmp_path, "catalogue", lambda d: d.update(groups=groups))
    with pytest.raises(CatalogueError, match=message) as info:
        load_catalogue(path)
    assert str(path) in str(info.value)

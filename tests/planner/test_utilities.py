"""Utility tables: Table II, defaults, malformed files, installing and the active table."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from planner.utilities import (
    TABLE2_PATH,
    UtilityError,
    active_utilities_path,
    install_utilities,
    installed_utilities,
    load_utilities,
    save_utilities,
)

from .helpers import edited

TABLE2_CSV = Path("/work/shared/reference/key_elements_table2.csv")


@pytest.mark.skipif(not TABLE2_CSV.exists(), reason="reference data not on this machine")
def test_table2_json_matches_the_reference_csv() -> None:
    table = load_utilities(TABLE2_PATH)
    with TABLE2_CSV.open(encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if r["property"] != "default"]
    for r in rows:
        for k in range(1, 5):
            if r[f"u{k}"]:
                assert table.utility(r["property"], r["element"], k) == float(r[f"u{k}"])
    assert len(table.properties) == 8
    assert table.provenance.source == "Table II of the published paper"
    assert (table.provenance.n, table.provenance.method) == (20, "mean rating")


def test_defaults_have_utility_zero_for_every_property() -> None:
    table = load_utilities()
    for prop in table.properties:
        assert table.utility(prop, "grasp from middle") == 0.0
        assert table.utility(prop, "move") == 0.0


def test_one_motion_different_utilities_per_property() -> None:
    table = load_utilities()
    assert table.utility("hot", "fan", 2) == 1.1
    assert table.utility("smelly", "fan", 2) == -0.1
    assert "fan" not in table.elements("light")


def test_lookup_errors_name_valid_choices() -> None:
    table = load_utilities()
    with pytest.raises(UtilityError, match="Did you mean 'smelly'"):
        table.elements("smely")
    with pytest.raises(UtilityError, match="No utility for element 'fan' and property 'light'"):
        table.utility("light", "fan")
    with pytest.raises(UtilityError, match=r"rated counts: \[1\]"):
        table.utility("hot", "grasp from top", 2)


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d["utilities"][16].__setitem__("element", "grasp form top"),
     r"utilities\[16\], field 'element': unknown key element 'grasp form top'\. "
     r"Did you mean 'grasp from top'"),
    (lambda d: d["utilities"][16].__setitem__("repetitions", 2),
     r"utilities\[16\], field 'repetitions': 'grasp from top' allows 1..1, got 2"),
    (lambda d: d["utilities"][0].__setitem__("utility", 7),
     r"utilities\[0\], field 'utility': must be a mean rating in \[-3.0, 3.0\]"),
    (lambda d: d["utilities"][1].__setitem__("utility", "high"),
     r"utilities\[1\], field 'utility'"),
    (lambda d: d["utilities"].append(dict(d["utilities"][0])), r"utilities\[117\]: duplicate"),
    (lambda d: d["provenance"].__setitem__("date", "13/12/2026"), r"provenance.date"),
    (lambda d: d.__setitem__("kind", "propcomm.plan"),
     r"kind must be 'propcomm.utilities', got 'propcomm.plan'"),
])
def test_malformed_table(tmp_path: Path, edit, expected) -> None:
    path = edited(tmp_path, "utilities", edit)
    with pytest.raises(UtilityError, match=expected) as info:
        load_utilities(path)
    assert str(path) in str(info.value)


def test_save_round_trip(tmp_path: Path) -> None:
    table = load_utilities()
    again = load_utilities(save_utilities(table, tmp_path / "u.json"))
    assert again.rows == table.rows
    assert again.provenance == table.provenance


def _analysis_table(tmp_path: Path, value: float) -> Path:
    """Write a table like the analysis does, with one changed utility."""
    def change(d: dict) -> None:
        d["provenance"] = {"source": "propcomm rating study", "date": "2026-12-13", "n": 12,
                           "method": "mixed model"}
        for e in d["utilities"]:
            if (e["property"], e["element"], e["repetitions"]) == ("light", "rotate", 1):
                e["utility"] = value
    return edited(tmp_path, "utilities", change)


def test_install_keeps_versions_and_moves_the_active_pointer(tmp_path: Path,
                                                             _isolated_instance: Path) -> None:
    assert active_utilities_path() is None
    assert load_utilities().source_label == "table2"
    first_dir, second_dir = tmp_path / "a", tmp_path / "b"
    first_dir.mkdir()
    second_dir.mkdir()
    first = install_utilities(_analysis_table(first_dir, 2.9))
    second = install_utilities(_analysis_table(second_dir, -2.9))
    assert first.name.startswith("0001-") and second.name.startswith("0002-")
    assert installed_utilities() == [first, second]
    assert active_utilities_path() == second
    assert first.parent == _isolated_instance / "utilities"
    active = load_utilities()
    assert active.utility("light", "rotate", 1) == -2.9
    assert active.provenance.extra["installed_from"] == str(second_dir / "utilities.json")
    assert active.provenance.extra["version"] == 2
    assert active.provenance.method == "mixed model"
    assert load_utilities(first).utility("light", "rotate", 1) == 2.9


def test_install_refuses_a_malformed_table_and_stores_nothing(tmp_path: Path) -> None:
    bad = edited(tmp_path, "utilities", lambda d: d["utilities"][0].__setitem__("element", "x"))
    with pytest.raises(UtilityError, match="unknown key element 'x'"):
        install_utilities(bad)
    assert installed_utilities() == []
    assert active_utilities_path() is None


def test_broken_active_pointer_is_reported(_isolated_instance: Path) -> None:
    folder = _isolated_instance / "utilities"
    folder.mkdir(parents=True)
    (folder / "active").write_text("0007-2026-01-01.json\n")
    with pytest.raises(UtilityError, match="not an installed table"):
        load_utilities()
    assert json.loads(TABLE2_PATH.read_text())["kind"] == "propcomm.utilities"


def _with_sources(d: dict) -> None:
    for i, e in enumerate(d["utilities"]):
        e["source"] = "carried_over" if i % 3 == 0 else "measured"


def test_entry_sources_are_read_and_saved(tmp_path: Path) -> None:
    table = load_utilities(edited(tmp_path, "utilities", _with_sources))
    raw = json.loads(TABLE2_PATH.read_text())["utilities"]
    for i, e in enumerate(raw):
        expected = "carried_over" if i % 3 == 0 else "measured"
        assert table.source(e["property"], e["element"], e["repetitions"]) == expected
    assert load_utilities().source("hot", "fan", 1) is None
    again = load_utilities(save_utilities(table, tmp_path / "again.json"))
    assert again.sources == table.sources


def test_unknown_entry_source_is_refused(tmp_path: Path) -> None:
    path = edited(tmp_path, "utilities",
                  lambda d: d["utilities"][3].__setitem__("source", "guessed"))
    with pytest.raises(UtilityError, match=r"utilities\[3\], field 'source': must be one of "
                                           r"\['measured', 'carried_over'\]"):
        load_utilities(path)


@pytest.mark.parametrize(("value", "field"), [
    ("yes", "simulated"), (-1, "simulated_participants"), (True, "simulated_participants")])
def test_malformed_simulated_provenance(tmp_path: Path, value, field) -> None:
    path = edited(tmp_path, "utilities", lambda d: d["provenance"].__setitem__(field, value))
    with pytest.raises(UtilityError, match=rf"provenance\.{field}"):
        load_utilities(path)


def test_install_refuses_simulated_tables_unless_allowed(tmp_path: Path) -> None:
    def simulated(d: dict) -> None:
        d["provenance"].update(simulated=True, simulated_participants=4)
        _with_sources(d)
    path = edited(tmp_path, "utilities", simulated)
    with pytest.raises(UtilityError, match=r"4 simulated participant\(s\).*--allow-simulated"):
        install_utilities(path)
    assert installed_utilities() == [] and active_utilities_path() is None
    target = install_utilities(path, allow_simulated=True)
    installed = load_utilities(target)
    assert installed.provenance.simulated and installed.provenance.simulated_participants == 4
    assert installed.sources == load_utilities(path).sources
    # A table that says it is not simulated installs without the flag.
    real = edited(tmp_path, "utilities",
                  lambda d: d["provenance"].update(simulated=False, simulated_participants=0))
    assert not load_utilities(install_utilities(real)).provenance.simulated

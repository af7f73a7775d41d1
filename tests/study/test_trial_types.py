"""Trial types declare everything the platform needs; nothing else branches on the kind."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from study import schemas
from study.design import DESIGNS
from study.export import ANSWER_COLUMNS, CODEBOOK
from study.trial_types import KINDS, TRIAL_TYPES, answer_text, trial_type

STUDY = Path(__file__).resolve().parents[2] / "study"
# The files that look trial types up (the trial-type modules themselves excepted).
LOOKERS = [
    "participant/api.py", "participant/service.py", "export.py", "studies.py", "manifest.py",
    "participant/pages.py", "participant/assignment.py", "schemas.py", "static/trial.js",
    "templates/participant/session.html",
    "templates/participant/join.html", "templates/participant/steps.html",
]


def test_every_type_declares_design_schema_columns_script_and_template():
    assert KINDS == tuple(TRIAL_TYPES) == ("rating", "recognition", "element-recognition")
    documented = {(f, c) for f, c, _t, _d in CODEBOOK}
    doc = schemas.openapi_document()["components"]["schemas"]
    for name, kind in TRIAL_TYPES.items():
        assert kind.design is DESIGNS[name]
        assert (STUDY / "static" / kind.script).is_file(), kind.script
        assert (STUDY / "templates" / kind.template).is_file(), kind.template
        assert doc[f"{name.capitalize()}Answer"] == kind.answer_schema() == schemas.ANSWERS[name]
        columns = ANSWER_COLUMNS[kind.export_name]
        lead = 1 + len(kind.leading_trial_columns)
        assert columns[1:lead] == list(kind.leading_trial_columns)
        assert [c.name for c in kind.columns] == columns[lead:lead + len(kind.columns)]
        assert {(f"{kind.export_name}.csv", c) for c in columns} <= documented
        # The script registers the renderer under the type's name.
        script = (STUDY / "static" / kind.script).read_text()
        assert f"types.{name} = " in script or f'types["{name}"] = ' in script


def test_unknown_kind_is_named():
    with pytest.raises(ValueError, match="valid kinds: rating, recognition"):
        trial_type("ranking")


def test_replay_rules_and_answer_text_come_from_the_type():
    rating, recognition = TRIAL_TYPES["rating"], TRIAL_TYPES["recognition"]
    stored = SimpleNamespace(kind="rating", rating=2, chosen=None, plausible=None)
    assert rating.same_answer(stored, {"rating": 2}) and not rating.same_answer(
        stored, {"rating": -2})
    assert answer_text(stored) == "+2"
    picked = SimpleNamespace(kind="recognition", rating=None, chosen="hot",
                             plausible=["cold", "sticky"])
    assert recognition.same_answer(picked, {"chosen": "hot", "plausible": ["sticky", "cold"]})
    assert not recognition.same_answer(picked, {"chosen": "hot", "plausible": ["cold"]})
    assert answer_text(picked) == "hot (cold, sticky)"
    assert rating.stored({"rating": 1}) == {"rating": 1, "chosen": None, "plausible": None}
    assert recognition.stored({"chosen": "hot", "plausible": ["z", "a"]})["plausible"] == [
        "a", "z"]


def test_nothing_outside_the_types_branches_on_the_kind():
    pattern = re.compile(r"kind\s*(==|!=)")
    found = [
        f"{name}:{n}" for name in LOOKERS
        for n, line in enumerate((STUDY / name).read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert found == []

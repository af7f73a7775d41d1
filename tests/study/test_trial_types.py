"""Trial types are folders that declare everything; nothing else branches on the kind."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from study import schemas
from study.export import ANSWER_COLUMNS, CODEBOOK
from study.trial_types import (
    KINDS,
    TRIAL_TYPES,
    TrialAnswer,
    answer_columns,
    answer_text,
    trial_type,
)

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "study"
# The files that look trial types up (the trial-type folders themselves excepted).
LOOKERS = [
    "study/participant/api.py", "study/participant/service.py", "study/export.py",
    "study/studies.py", "study/manifest.py", "study/design.py", "study/design_cli.py",
    "study/participant/pages.py", "study/participant/assignment.py", "study/schemas.py",
    "study/static/trial.js", "study/templates/participant/session.html",
    "study/templates/participant/join.html", "study/templates/participant/steps.html",
    "analysis/bots.py", "analysis/simulate.py",
]


def test_every_type_is_one_folder_that_declares_all_it_needs():
    assert KINDS == tuple(TRIAL_TYPES) == ("rating", "recognition", "element-recognition")
    documented = {(f, c) for f, c, _t, _d in CODEBOOK}
    doc = schemas.openapi_document()["components"]["schemas"]
    for name, kind in TRIAL_TYPES.items():
        assert kind.folder == STUDY / "trial_types" / name.replace("-", "_")
        assert (kind.folder / "template.html").is_file() and (kind.folder / "script.js").is_file()
        # The one declaration of the answer body: the folder's Answer Struct.
        assert kind.answer.__name__ == "Answer" and issubclass(kind.answer, TrialAnswer)
        assert doc[f"{name.capitalize()}Answer"] == kind.answer_schema()
        columns = ANSWER_COLUMNS[kind.export_name]
        lead = 1 + len(kind.leading_trial_columns)
        assert columns[1:lead] == list(kind.leading_trial_columns)
        assert [c.name for c in kind.columns] == columns[lead:lead + len(kind.columns)]
        assert {(f"{kind.export_name}.csv", c) for c in columns} <= documented
        # The script registers the renderer under the type's name.
        script = (kind.folder / "script.js").read_text()
        assert f"types.{name} = " in script or f'types["{name}"] = ' in script
    # Nothing of a type is left in the shared template and static folders.
    assert not (STUDY / "templates" / "participant" / "types").exists()
    assert not (STUDY / "static" / "types").exists()


def test_flask_serves_each_types_template_and_script(client, new_study, rating_manifest):
    for kind in KINDS:
        r = client.get(f"/trial-types/{kind}/script.js")
        assert r.status_code == 200 and r.mimetype == "text/javascript"
        assert r.get_data() == (trial_type(kind).folder / "script.js").read_bytes()
    assert client.get("/trial-types/ranking/script.js").status_code == 404
    assert client.get("/trial-types/rating/template.html").status_code == 404
    slug = new_study("rating", rating_manifest)
    token = client.post(f"/api/v1/studies/{slug}/participants", json={}).get_json()["token"]
    page = client.get(f"/p/{token}").get_data(True)
    assert 'src="/trial-types/rating/script.js"' in page
    assert 'id="rating-set"' in page  # the answer macro of the folder's template


def test_unknown_kind_is_named():
    with pytest.raises(ValueError, match="valid kinds: rating, recognition"):
        trial_type("ranking")


def test_a_type_stores_only_its_own_columns_and_the_shared_code_the_rest():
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
    assert rating.stored({"rating": 1}) == {"rating": 1}
    assert answer_columns("rating", {"rating": 1}) == {"rating": 1, "chosen": None,
                                                       "plausible": None}
    assert answer_columns("recognition", {"chosen": "hot", "plausible": ["z", "a"]}) == {
        "rating": None, "chosen": "hot", "plausible": ["a", "z"]}


def test_nothing_outside_the_types_branches_on_the_kind():
    # A comparison with a kind, or a kind's name spelled out (a table keyed by kinds).
    pattern = re.compile(r"kind\s*(==|!=)|[\"']element-recognition[\"']|_by_kind|DESIGNS")
    found = [
        f"{name}:{n}" for name in LOOKERS
        for n, line in enumerate((ROOT / name).read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert found == []


TOY = '''
"""A toy trial type: did the robot seem to carry something? Yes or no."""

from __future__ import annotations

from typing import Any, Literal

from study.design import keyed_order, reversal_paired_williams, with_catch_trials
from study.trial_types import Column, TrialAnswer, TrialType


class Answer(TrialAnswer, kw_only=True):
    chosen: Literal["yes", "no"]


def _catch(rng, clip):
    return "no", 'Attention check: choose "no" for this clip.'


class Toy(TrialType):
    name = "toy"
    export_name = "toy"
    answer = Answer
    block = "kind"
    columns = (Column("property", "string", "the clip's property"),
               Column("chosen", "string", "yes or no"))

    def rows(self, clips):
        return 2 * len(clips)

    def balance_unit(self, clips):
        return 2

    def trials(self, clips, row, catch_trials=0, key=""):
        base = keyed_order(key, "clips", list(clips), name=lambda c: c["id"])
        order = [base[i] for i in reversal_paired_williams(len(base))[row % (2 * len(base))]]
        return with_catch_trials(order, row, catch_trials, "kind", _catch, self.name, key)

    def shows(self, clip: Any) -> bool:
        return bool(clip.kind == "rating")

    def page_fields(self, study, trial):
        return {"choices": ["yes", "no"]}

    def stored(self, body):
        return {"chosen": body["chosen"]}

    def same_answer(self, stored, body):
        return bool(stored.chosen == body["chosen"])

    def export_row(self, response):
        return {"property": response.shown_property, "chosen": response.chosen}

    def answer_text(self, response):
        return str(response.chosen)

    def simulate(self, person, trial, clip_id, clip, rng):
        return {"chosen": "yes" if rng.random() < 0.5 else "no"}

    def instructed(self, trial):
        expected = trial.get("catch_expected")
        return None if expected in (None, "") else {"chosen": expected}

    def changed_answer(self, body, trial):
        return {**body, "chosen": "no" if body["chosen"] == "yes" else "yes"}

    def invalid_answer(self, trial):
        return {"chosen": "maybe"}, "chosen"


TRIAL_TYPE = Toy()
'''

WALK = '''
import json, sys
from analysis.bots import MUST_FAIL, Bot, Walker, database_readback, flask_transport, run
from planner.utilities import load_utilities
from study import create_app
from study.db import session_factory, upgrade
from study.export import export_frames
from study.stimuli import study_stimulus_map
from study.studies import StudySettings, create_study
from study.trial_types import KINDS

url, manifest = sys.argv[1], sys.argv[2]
upgrade(url)
with session_factory(url)() as session, session.begin():
    create_study(session, StudySettings(kind="toy", slug="toy", manifest=manifest,
                                        catch_trials=1))
app = create_app({"TESTING": True, "SECRET_KEY": "x", "DATABASE_URL": url})
client = app.test_client()
bot = Bot("toy", 0, 0, {}, load_utilities(), stimuli=study_stimulus_map(url, "toy"))
bot.clips = {c: {"id": c} for c in study_stimulus_map(url, "toy").values()}
walker = run(Walker("toy", bot, simulated=False, readback=database_readback(url),
                    must_fail=("invalid", "replay")), flask_transport(client))
page = client.get(f"/p/{walker.token}").get_data(True)
frames = export_frames(url, "toy")
print(json.dumps({
    "kinds": list(KINDS), "finished": walker.finished,
    "refusals": [str(r) for r in walker.refusals],
    "checks": walker.checks, "columns": list(frames["toy"].columns),
    "rows": len(frames["toy"]), "trial_count": walker.trial_count,
    "script": client.get("/trial-types/toy/script.js").get_data(True),
    "page": "toy-choice" in page and 'src="/trial-types/toy/script.js"' in page,
}))
'''


@pytest.mark.slow
def test_a_fourth_kind_is_one_new_folder(tmp_path: Path, rating_manifest: Path):
    folder = tmp_path / "toykinds" / "toy"
    folder.mkdir(parents=True)
    (tmp_path / "toykinds" / "__init__.py").write_text("")
    (folder / "__init__.py").write_text(TOY)
    (folder / "template.html").write_text(textwrap.dedent("""\
        {% macro instructions(study, lab=False) %}<p>Say yes or no.</p>{% endmacro %}
        {% macro answer(study, kind) %}<fieldset id="toy-choice"></fieldset>{% endmacro %}
        """))
    (folder / "script.js").write_text('window.propcommTrialTypes.toy = {};\n')
    # The same discovery as the built-in kinds, told of one more package of folders.
    env = {**os.environ, "PROPCOMM_TRIAL_TYPES": "toykinds",
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)]),
           "PROPCOMM_INSTANCE": str(tmp_path / "instance")}
    database = f"sqlite:///{tmp_path / 'toy.db'}"
    done = subprocess.run([sys.executable, "-c", WALK, database, str(rating_manifest)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["kinds"] == [*KINDS, "toy"]
    assert result["finished"] and result["refusals"] == [], result
    assert set(result["checks"]) == {"invalid", "replay"}
    assert result["rows"] == result["trial_count"] == 7  # six clips and a catch trial
    assert result["columns"][:3] == ["participant", "property", "chosen"]
    assert result["script"].startswith("window.propcommTrialTypes.toy") and result["page"]

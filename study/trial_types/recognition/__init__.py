"""Recognition trials: which one of the eight properties a demonstration conveyed best."""

from __future__ import annotations

import copy
import json
from collections import Counter
from collections.abc import Mapping
from typing import TYPE_CHECKING, Annotated, Any, Literal

from msgspec import UNSET, Meta, UnsetType

from planner.common.method import PROPERTIES
from study.design import Clip, Trial
from study.errors import InvalidAnswer
from study.trial_types import Column, TrialAnswer, TrialType
from study.trial_types.recognition import bots, design

if TYPE_CHECKING:
    from study.models import Response
    from study.trial_types import StudyView


def _raw_groups() -> Mapping[str, Any]:
    """Return the "groups" key of the catalogue file as written (unchecked)."""
    from planner.catalogue import CATALOGUE_PATH

    try:
        groups = json.loads(CATALOGUE_PATH.read_text(encoding="utf-8")).get("groups")
    except (OSError, ValueError, AttributeError):
        return {}
    return groups if isinstance(groups, dict) else {}


def catalogue_groups() -> dict[str, list[str]]:
    """Return the planner catalogue's property groups ({name: members})."""
    from planner.catalogue import load_catalogue

    # The catalogue's loader checks the groups (members among the eight, two or more, no
    # property in two groups).
    return {str(name): [str(m) for m in members]
            for name, members in load_catalogue().groups.items()}


def group_label(members: list[str]) -> str:
    """Return how the page words a group answer: its members joined by "or"."""
    return " or ".join(members)


def offered_choices(study: StudyView) -> list[str]:
    """Return a recognition study's answers: the eight properties, then any offered groups."""
    return [*design.choices(), *(study.offer_groups or {})]


# The answer schema is built once: it admits the group names in the catalogue file, and
# each answer is then checked against the groups its own study offers (check_answer). The
# file is read unchecked here so that a catalogue mid-edit cannot stop the study server.
SCHEMA_CHOICES = (*PROPERTIES, *(str(g) for g in _raw_groups() if g not in PROPERTIES))
Choice = Literal[SCHEMA_CHOICES]  # type: ignore[valid-type]


class Answer(TrialAnswer, kw_only=True):
    """A recognition answer: the best property (or offered group), and any plausible ones."""

    chosen: Choice
    # msgspec has no unique-items check: declared here, enforced by study.schemas.
    plausible: Annotated[list[Choice], Meta(max_length=len(SCHEMA_CHOICES),
                                            extra_json_schema={"uniqueItems": True})
                         ] | UnsetType = UNSET


class Recognition(TrialType):
    """One planned sequence per property and time ratio; the shown property is hidden."""

    name = design.KIND
    design_module = design
    bots_module = bots
    order = 2
    export_name = "recognition"
    answer = Answer
    block = "time_ratio"
    columns = (
        Column("time_ratio", "number", "allowed duration / default sequence duration"),
        Column("shown_property", "string", "property the plan was made for"),
        Column("chosen_property", "string",
               "property the participant chose as best; in a study that offered property "
               "groups (study.json offer_groups) it may instead be a group's name, e.g. "
               "temperature for the answer \"hot or cold\""),
        Column("plausible", "string",
               "properties (or offered group names) also judged plausible, joined by ';'"),
    )
    asks_plausible = True
    offers_groups = True

    def check_clips(self, clips: list[Clip], source: str) -> None:
        """Require exactly one clip per (time ratio, property) cell."""
        cells = Counter((c["time_ratio"], c["property"]) for c in clips)
        doubled = [cell for cell, n in cells.items() if n > 1]
        if doubled:
            raise ValueError(f"{source}: more than one clip for {doubled[0]}")
        ratios = sorted({c["time_ratio"] for c in clips})
        props = [p for p in PROPERTIES if any(c["property"] == p for c in clips)]
        missing = [(r, p) for r in ratios for p in props if (r, p) not in cells]
        if missing:
            raise ValueError(
                f"{source}: no recognition clip for time ratio {missing[0][0]} "
                f"and property {missing[0][1]!r} ({len(missing)} cells missing)"
            )

    def page_fields(self, study: StudyView, trial: Trial) -> dict[str, Any]:
        """Offer all eight properties alike; never say which one the clip was made for."""
        fields: dict[str, Any] = {"choices": offered_choices(study), "plausible": study.plausible}
        if study.offer_groups:
            fields["choice_labels"] = {
                name: group_label(members) for name, members in study.offer_groups.items()
            }
        return fields

    def study_answer_schema(self, study: StudyView, schema: dict[str, Any]) -> dict[str, Any]:
        """Return the answer schema with this study's choices, and plausible only if it asks."""
        narrowed = copy.deepcopy(schema)
        fields = narrowed["properties"]
        fields["chosen"] = {"enum": offered_choices(study)}
        if study.plausible:
            fields["plausible"]["items"] = {"enum": offered_choices(study)}
        else:
            del fields["plausible"]
        return narrowed

    def check_answer(self, study: StudyView, body: dict[str, Any]) -> None:
        """Refuse a choice outside the offered ones, and plausible ones the study did not ask."""
        choices = offered_choices(study)
        if body["chosen"] not in choices:
            raise InvalidAnswer(f"chosen must be one of: {', '.join(choices)}", field="chosen")
        plausible = body.get("plausible") or []
        if plausible and not study.plausible:
            raise InvalidAnswer(
                "this study does not ask for plausible properties", field="plausible"
            )
        if any(p not in choices for p in plausible):
            raise InvalidAnswer(
                f"plausible must be among: {', '.join(choices)}", field="plausible"
            )

    def stored(self, body: dict[str, Any]) -> dict[str, Any]:
        """Store the best choice and the plausible ones (sorted)."""
        return {"chosen": body["chosen"], "plausible": sorted(body.get("plausible") or [])}

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """Tell whether a replay carries the same choice and the same plausible set."""
        return stored.chosen == body["chosen"] and sorted(stored.plausible or []) == sorted(
            body.get("plausible") or []
        )

    def export_row(self, response: Response) -> dict[str, Any]:
        """Export the time ratio, the hidden property and the answers."""
        return {"time_ratio": response.time_ratio, "shown_property": response.shown_property,
                "chosen_property": response.chosen,
                "plausible": ";".join(response.plausible or [])}

    def answer_text(self, response: Response) -> str:
        """Show the choice, and the plausible ones in brackets."""
        extra = f" ({', '.join(response.plausible)})" if response.plausible else ""
        return f"{response.chosen}{extra}"


TRIAL_TYPE = RECOGNITION = Recognition()

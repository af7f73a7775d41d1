"""Rating trials: how much a clip helped recognise the property named in the question."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any

from flask_babel import lazy_gettext
from msgspec import Meta

from planner.common.method import RATING_MAX, RATING_MIN
from study.design import Trial
from study.trial_types import Column, TrialAnswer, TrialType
from study.trial_types.rating import bots, design

if TYPE_CHECKING:
    from study.models import Response
    from study.trial_types import StudyView


class Answer(TrialAnswer, kw_only=True):
    """A rating answer: -3 hindered recognition .. +3 helped."""

    rating: Annotated[int, Meta(ge=RATING_MIN, le=RATING_MAX)]


class Rating(TrialType):
    """One clip per key element and repetitions, rated -3..+3 for its property."""

    name = design.KIND
    design_module = design
    bots_module = bots
    order = 1
    export_name = "ratings"
    answer = Answer
    block = "property"
    #: A study may give each participant a chosen subset of the clips (planner.adaptive);
    #: the design's `trials(..., chosen=ids)` orders that subset.
    adaptive = True
    columns = (
        Column("property", "string", "property named in the question"),
        Column("element", "string", "key element shown (Table II name)"),
        Column("repetitions", "integer", "repetitions of the element, 1..4"),
        Column("rating", "integer", "-3 hindered recognition .. 0 neutral .. +3 helped"),
    )
    #: The words under the scale points (the rest stay bare numbers); each page shows them
    #: in its own language, and outside a request they read as the English here.
    anchors = {RATING_MIN: lazy_gettext("hindered recognition"), 0: lazy_gettext("neutral"),
               RATING_MAX: lazy_gettext("helped recognition")}

    def page_fields(self, study: StudyView, trial: Trial) -> dict[str, Any]:
        """Name the property the question asks about (the page shows it in the question)."""
        return {"property": trial.property}

    def stored(self, body: dict[str, Any]) -> dict[str, Any]:
        """Store the rating."""
        return {"rating": int(body["rating"])}

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """Tell whether a replay carries the same rating."""
        return stored.rating == int(body["rating"])

    def export_row(self, response: Response) -> dict[str, Any]:
        """Export the condition and the rating."""
        return {"property": response.shown_property, "element": response.element,
                "repetitions": response.repetitions, "rating": response.rating}

    def answer_text(self, response: Response) -> str:
        """Show a rating with its sign."""
        return f"{response.rating:+d}" if response.rating else "0"


TRIAL_TYPE = RATING = Rating()

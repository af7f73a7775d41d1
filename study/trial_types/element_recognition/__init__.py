"""Element-recognition trials: which property one rating clip's key element conveyed, if any."""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Any, Literal

from study.design import Clip, Trial
from study.errors import InvalidAnswer
from study.trial_types import Column, TrialAnswer, TrialType
from study.trial_types.element_recognition import bots, design
from study.trial_types.element_recognition.design import KIND, NONE_CHOICE, NONE_LABEL

if TYPE_CHECKING:
    from study.models import Response
    from study.trial_types import StudyView

__all__ = ["KIND", "NONE_CHOICE", "NONE_LABEL", "TRIAL_TYPE", "Answer"]


class Answer(TrialAnswer, kw_only=True):
    """An element-recognition answer: one of the eight properties, or none."""

    chosen: Literal[tuple(design.choices())]  # type: ignore[valid-type]


class ElementRecognition(TrialType):
    """Each rating clip once; the participant names its property or none."""

    name = KIND
    design_module = design
    bots_module = bots
    order = 3
    export_name = "element_recognition"
    # The column order: participant, trial_index, property, element, ...
    leading_trial_columns = ("trial_index",)
    answer = Answer
    block = "kind"
    columns = (
        Column("property", "string",
               "property the clip was made for (its rating clip's own property; never shown)"),
        Column("element", "string", "key element shown (Table II name)"),
        Column("repetitions", "integer", "repetitions of the element, 1..4"),
        Column("chosen", "string",
               "property the participant thought the robot conveyed, or none "
               "(the answer \"none of these\")"),
    )

    def shows(self, clip: Any) -> bool:
        """Show the rating clips of a manifest (one key element inside a pick-and-move)."""
        return bool(clip.kind == "rating")

    def check_clips(self, clips: list[Clip], source: str) -> None:
        """Require an element on every clip and at most one clip per condition."""
        bare = [c["id"] for c in clips if not c.get("element") or not c.get("repetitions")]
        if bare:
            raise ValueError(f"{source}: clip {bare[0]!r} names no key element and repetitions")
        cells = Counter((c["property"], c["element"], c["repetitions"]) for c in clips)
        doubled = [cell for cell, n in cells.items() if n > 1]
        if doubled:
            raise ValueError(f"{source}: more than one clip for {doubled[0]}")

    def page_fields(self, study: StudyView, trial: Trial) -> dict[str, Any]:
        """Offer the eight properties and none alike; never say what the clip shows."""
        return {"choices": design.choices(), "choice_labels": {NONE_CHOICE: NONE_LABEL}}

    def check_answer(self, study: StudyView, body: dict[str, Any]) -> None:
        """Refuse a choice outside the offered ones."""
        choices = design.choices()
        if body["chosen"] not in choices:
            raise InvalidAnswer(f"chosen must be one of: {', '.join(choices)}", field="chosen")

    def stored(self, body: dict[str, Any]) -> dict[str, Any]:
        """Store the choice."""
        return {"chosen": body["chosen"]}

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """Tell whether a replay carries the same choice."""
        return bool(stored.chosen == body["chosen"])

    def export_row(self, response: Response) -> dict[str, Any]:
        """Export the clip's condition and the choice."""
        return {"property": response.shown_property, "element": response.element,
                "repetitions": response.repetitions, "chosen": response.chosen}

    def answer_text(self, response: Response) -> str:
        """Show the choice, with none in words."""
        return NONE_LABEL if response.chosen == NONE_CHOICE else str(response.chosen)


TRIAL_TYPE = ELEMENT_RECOGNITION_TYPE = ElementRecognition()

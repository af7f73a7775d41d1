"""Recognition trials: which one of the eight properties a demonstration conveyed best."""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Any

from planner.method import PROPERTIES
from study.design import Trial, recognition_choices
from study.errors import InvalidAnswer
from study.trial_types import Column, TrialType, register

if TYPE_CHECKING:
    from study.models import Response, Study


class Recognition(TrialType):
    """One planned sequence per property and time ratio; the shown property is hidden."""

    name = "recognition"
    export_name = "recognition"
    answer_fields = {
        "chosen": {"type": "string", "enum": list(PROPERTIES)},
        "plausible": {
            "type": "array",
            "items": {"type": "string", "enum": list(PROPERTIES)},
            "uniqueItems": True,
            "maxItems": len(PROPERTIES),
        },
    }
    required_fields = ("chosen",)
    columns = (
        Column("time_ratio", "number", "allowed duration / default sequence duration"),
        Column("shown_property", "string", "property the plan was made for"),
        Column("chosen_property", "string", "property the participant chose as best"),
        Column("plausible", "string", "properties also judged plausible, joined by ';'"),
    )
    script = "types/recognition.js"
    template = "participant/types/recognition.html"
    asks_plausible = True

    def check_clips(self, clips: list[dict[str, Any]], source: str) -> None:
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

    def page_fields(self, study: Study, trial: Trial) -> dict[str, Any]:
        """Offer all eight properties alike; never say which one the clip was made for."""
        return {"choices": recognition_choices(), "plausible": study.plausible}

    def check_answer(self, study: Study, body: dict[str, Any]) -> None:
        """Refuse a choice outside the offered ones, and plausible ones the study did not ask."""
        choices = recognition_choices()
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
        return {"rating": None, "chosen": body["chosen"],
                "plausible": sorted(body.get("plausible") or [])}

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """A replay carries the same choice and the same plausible set."""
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


RECOGNITION = register(Recognition())

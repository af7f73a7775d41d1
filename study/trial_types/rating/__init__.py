"""Rating trials: how much a clip helped recognise the property named in the question."""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Annotated, Any

from flask_babel import lazy_gettext
from msgspec import Meta

from planner.common.method import RATING_MAX, RATING_MIN
from study.design import Clip, Trial
from study.trial_types import Column, Simulated, TrialAnswer, TrialType
from study.trial_types.rating import bots, design

if TYPE_CHECKING:
    import numpy as np

    from study.models import Response
    from study.trial_types import StudyView


class Answer(TrialAnswer, kw_only=True):
    """A rating answer: -3 hindered recognition .. +3 helped."""

    rating: Annotated[int, Meta(ge=RATING_MIN, le=RATING_MAX)]


class Rating(TrialType):
    """One clip per key element and repetitions, rated -3..+3 for its property."""

    name = design.KIND
    order = 1
    export_name = "ratings"
    answer = Answer
    block = "property"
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

    def rows(self, clips: Sequence[Clip]) -> int:
        """Return the rows: the property square times what covers the longest block."""
        return design.rows(clips)

    def trials(self, clips: Sequence[Clip], row: int, catch_trials: int = 0, key: str = ""
               ) -> list[Trial]:
        """Return one row's property blocks."""
        return design.trials(clips, row, catch_trials, key)

    def balance_unit(self, clips: Sequence[Clip]) -> int:
        """Return the property square's size."""
        return design.balance_unit(clips)

    def catch(self, rng: random.Random, clip: Clip) -> tuple[str, str]:
        """Instruct a rating other than neutral."""
        return design.catch(rng, clip)

    def render_set(self, ratios: Sequence[float] | None, utilities: str | None) -> list[Any]:
        """Return the rating set's jobs."""
        return design.render_set(ratios, utilities)

    def page_fields(self, study: StudyView, trial: Trial) -> dict[str, Any]:
        """Name the property the question asks about (the page shows it in the question)."""
        return {"property": trial.property}

    def stored(self, body: dict[str, Any]) -> dict[str, Any]:
        """Store the rating."""
        return {"rating": int(body["rating"])}

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """A replay carries the same rating."""
        return stored.rating == int(body["rating"])

    def export_row(self, response: Response) -> dict[str, Any]:
        """Export the condition and the rating."""
        return {"property": response.shown_property, "element": response.element,
                "repetitions": response.repetitions, "rating": response.rating}

    def answer_text(self, response: Response) -> str:
        """Show a rating with its sign."""
        return f"{response.rating:+d}" if response.rating else "0"

    def simulate(self, person: Simulated, trial: Mapping[str, Any], clip_id: str,
                 clip: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """Rate by the true utility, the participant's offset and noise."""
        return bots.simulate(self.name, person, trial, clip_id, clip, rng)

    def instructed(self, trial: Mapping[str, Any]) -> dict[str, Any] | None:
        """Give the instructed rating."""
        return bots.instructed(trial)

    def changed_answer(self, body: Mapping[str, Any], trial: Mapping[str, Any]
                       ) -> dict[str, Any]:
        """Move the rating one step."""
        return bots.changed_answer(body)

    def invalid_answer(self, trial: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
        """Rate off the scale."""
        return bots.invalid_answer()


TRIAL_TYPE = RATING = Rating()

"""Trial types declared once, as jsPsych plugins declare their parameters and data.

A trial type says, in one module, everything the platform needs to run and export its
trials: the design it orders them with (study.design), what the page receives, the
answer schema and its value checks, the columns it stores and exports with their
codebook text, the rule for an identical replay, and the script that renders it in the
browser. The service, API, export, studies and templates look the type up by the
study's kind and never branch on it; a new type is one module, its script and its tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from study.design import DESIGNS, KindDesign, Trial
from study.errors import InvalidAnswer

if TYPE_CHECKING:
    from study.models import Response, Study

__all__ = [
    "FAMILIARISATION", "answer_text", "is_familiarisation",
    "KINDS", "TRIAL_EXTRAS", "TRIAL_TYPES", "Column", "InvalidAnswer", "TrialType", "register",
    "trial_type",
]

#: The trial metrics every answer body may carry, whatever the type.
TRIAL_EXTRAS: dict[str, Any] = {
    "watched_fraction": {"type": "number", "minimum": 0, "maximum": 1},
    "rt_ms": {"type": "integer", "minimum": 0, "maximum": 86_400_000},
    "replays": {"type": "integer", "minimum": 0, "maximum": 1000},
    "playback_errors": {"type": "integer", "minimum": 0, "maximum": 1000},
}


@dataclass(frozen=True)
class Column:
    """One exported column of a trial type's answer file, with its codebook entry."""

    name: str
    type: str
    description: str


class TrialType:
    """What one kind of trial declares; subclasses fill in the class attributes and hooks."""

    #: The study kind this type runs (the `kind` of its studies and clips).
    name: ClassVar[str]
    #: The export file of its answers, without ".csv" (e.g. "ratings").
    export_name: ClassVar[str]
    #: The answer fields as JSON Schema (study.schemas builds a Struct with the trial metrics).
    answer_fields: ClassVar[dict[str, Any]]
    required_fields: ClassVar[tuple[str, ...]]
    #: The leading columns of the export file (after "participant", before the trial ones).
    columns: ClassVar[tuple[Column, ...]]
    #: The browser renderer: a static script registering this type with trial.js.
    script: ClassVar[str]
    #: The Jinja template with the macros `instructions(study, lab=False)`, `answer(study, kind)`.
    template: ClassVar[str]
    #: Whether studies of this type may also ask for every plausible property.
    asks_plausible: ClassVar[bool] = False
    #: Common trial columns this type's export puts right after "participant".
    leading_trial_columns: ClassVar[tuple[str, ...]] = ()

    @property
    def design(self) -> KindDesign:
        """Return the design (rows, trial order) the type's studies use."""
        return DESIGNS[self.name]

    def rows(self, clips: Sequence[dict[str, Any]]) -> int:
        """Return the number of design rows over these clips."""
        return self.design.rows(clips)

    def trials(self, clips: Sequence[dict[str, Any]], row: int, catch_trials: int = 0
               ) -> list[Trial]:
        """Return one design row's ordered trials."""
        return self.design.trials(clips, row, catch_trials)

    def shows(self, clip: Any) -> bool:
        """Tell whether a manifest clip record is one of this type's trial clips."""
        return bool(clip.kind == self.name)

    def check_clips(self, clips: list[dict[str, Any]], source: str) -> None:
        """Refuse a clip set this type cannot run (raise ValueError naming the problem)."""

    def page_fields(self, study: Study, trial: Trial) -> dict[str, Any]:
        """Return what the page receives for a trial beyond the common fields."""
        raise NotImplementedError

    def check_answer(self, study: Study, body: dict[str, Any]) -> None:
        """Check an answer's values against the study (raise InvalidAnswer naming the field)."""

    def stored(self, body: dict[str, Any]) -> dict[str, Any]:
        """Return the Response columns an answer fills."""
        raise NotImplementedError

    def same_answer(self, stored: Response, body: dict[str, Any]) -> bool:
        """Tell whether a replayed body carries the answer already stored."""
        raise NotImplementedError

    def export_row(self, response: Response) -> dict[str, Any]:
        """Return the type's own export columns of one stored answer."""
        raise NotImplementedError

    def answer_text(self, response: Response) -> str:
        """Return a stored answer as a person reads it (dashboard tables)."""
        raise NotImplementedError

    def answer_schema(self) -> dict[str, Any]:
        """Return the JSON Schema of an answer body, trial metrics included."""
        # study.schemas builds the answer's msgspec Struct from the fields declared here;
        # the schema is generated from that Struct, so what is checked is what is shown.
        from study.schemas import answer_component

        return answer_component(self.name)


TRIAL_TYPES: dict[str, TrialType] = {}
_T = TypeVar("_T", bound=TrialType)
#: The manifest kind of clips shown before the first trial, whatever the study's type.
FAMILIARISATION = "familiarisation"


def is_familiarisation(clip: Any) -> bool:
    """Tell whether a manifest clip record is a familiarisation clip."""
    return bool(clip.kind == FAMILIARISATION)


def register(kind: _T) -> _T:
    """Add a trial type to the registry (each module registers its one instance)."""
    try:
        kind.design  # noqa: B018 - a type either has an entry in DESIGNS or its own design
    except KeyError:
        raise ValueError(
            f"trial type {kind.name!r} has no design: add it to study.design.DESIGNS "
            "or override TrialType.design"
        ) from None
    TRIAL_TYPES[kind.name] = kind
    return kind


def trial_type(name: str) -> TrialType:
    """Return the trial type of a study kind, naming the valid kinds on a miss."""
    found = TRIAL_TYPES.get(name)
    if found is None:
        raise ValueError(f"unknown study kind {name!r}; valid kinds: {', '.join(TRIAL_TYPES)}")
    return found


def answer_text(response: Response) -> str:
    """Return a stored answer as a person reads it, whatever its type (dashboard tables)."""
    return trial_type(response.kind).answer_text(response)


# The built-in types register themselves on import; the order is the export's file order.
from study.trial_types import rating as _rating  # noqa: E402
from study.trial_types import recognition as _recognition  # noqa: E402

# isort: split
from study.trial_types import element_recognition as _element_recognition  # noqa: E402

KINDS: tuple[str, ...] = tuple(TRIAL_TYPES)
del _rating, _recognition, _element_recognition

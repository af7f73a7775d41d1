"""Errors of the study platform: domain errors the service raises, and the API's HTTP error.

The service, assignment and trial types raise the domain errors below, which say what
went wrong in the participant's progress and name the field or the expected step; they
know nothing of HTTP, so the CLI and the demo can call the same functions. Only the API
(study.participant.api) maps them to statuses; ApiError is what its own request checks raise.
"""

from __future__ import annotations

from typing import Any


class ApiError(Exception):
    """An HTTP error with a JSON body such as {"error": ..., "field": ...}."""

    def __init__(self, status: int, error: str, **extra: Any) -> None:
        super().__init__(error)
        self.status = status
        self.payload: dict[str, Any] = {"error": error, **extra}


class StudyFlowError(Exception):
    """A step the study or the participant's progress does not allow."""

    def __init__(self, error: str, **extra: Any) -> None:
        super().__init__(error)
        self.error = error
        self.extra = extra

    @property
    def payload(self) -> dict[str, Any]:
        """Return the error as a JSON-ready body: the message and what it names."""
        return {"error": self.error, **self.extra}


class NotFound(StudyFlowError):
    """No such study, participant or trial."""


class Refused(StudyFlowError):
    """A request the study does not admit from this sender (403)."""


class NotOpen(Refused):
    """The study does not admit new participants."""


class BadCredential(Refused):
    """A bot credential that is unknown, revoked or of another study; `header` names it."""

    def __init__(self, error: str, header: str) -> None:
        super().__init__(error, header=header)
        self.header = header


class OutOfOrder(StudyFlowError):
    """A step out of order, or one that conflicts with what is already stored."""


class AlreadyStarted(OutOfOrder):
    """A known external id sent without proof that the sender is that participant."""


class InvalidAnswer(StudyFlowError):
    """A value the study cannot accept; `field` names it."""

    def __init__(self, error: str, field: str, **extra: Any) -> None:
        super().__init__(error, field=field, **extra)
        self.field = field


class TooEarly(OutOfOrder):
    """An answer before the clip could have ended since its trial was served."""

    # The body may well be valid: what refuses it is the state of the trial, hence a
    # conflict (409) naming "timing" and the wait, not an invalid value (422).
    def __init__(self, error: str, retry_after_ms: int) -> None:
        super().__init__(error, field="timing", retry_after_ms=retry_after_ms)
        self.field = "timing"
        self.retry_after_ms = retry_after_ms

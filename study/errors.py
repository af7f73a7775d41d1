"""The error type API handlers raise; the app turns it into a JSON response."""

from __future__ import annotations

from typing import Any


class ApiError(Exception):
    """An HTTP error with a JSON body such as {"error": ..., "field": ...}."""

    def __init__(self, status: int, error: str, **extra: Any) -> None:
        super().__init__(error)
        self.status = status
        self.payload: dict[str, Any] = {"error": error, **extra}

"""Figures for reports and the experimenter dashboard."""

from __future__ import annotations


def dashboard_figures(database_url: str, slug: str) -> list[tuple[str, bytes]]:
    """Return (title, PNG bytes) figures for one study."""
    return []

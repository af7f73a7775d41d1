"""Participant-page languages through gettext (Flask-Babel)."""

from __future__ import annotations

from flask import Flask, request
from flask_babel import Babel

from study.languages import DEFAULT_LANGUAGE, LANGUAGES


def select_locale() -> str:
    """Return the language of this request: ?lang= when shipped, else the default."""
    asked = request.args.get("lang")
    return asked if asked in LANGUAGES else DEFAULT_LANGUAGE


def init_app(app: Flask) -> None:
    """Install gettext in the app and its templates (`_`, `ngettext` in Jinja)."""
    Babel(app, locale_selector=select_locale)

"""The languages participant pages ship in (gettext catalogues under study/translations)."""

from __future__ import annotations

#: Language codes with a shipped catalogue; the first is the default of a new study.
LANGUAGES = ("en", "ja")
#: Each language's name in itself, for the page's language links.
LANGUAGE_NAMES = {"en": "English", "ja": "日本語"}
DEFAULT_LANGUAGE = LANGUAGES[0]

"""The default texts of a new study in each shipped language (study/data/defaults.json)."""

from __future__ import annotations

import functools
import json
import re
from pathlib import Path
from typing import Any

from study.languages import DEFAULT_LANGUAGE

#: The default texts of every shipped language (consent, closing questions, title).
DEFAULTS_FILE = Path(__file__).with_name("data") / "defaults.json"
#: The consent's blanks ({name} in the text, filled by `study create --name TEXT`) and
#: what each asks for.
CONSENT_FIELD_HELP = {
    "researcher": "who runs the study",
    "institution": "the university or company",
    "contact": "an email address or phone number for questions",
    "retention": "how long the answers are kept, e.g. 'five years'",
}
CONSENT_FIELDS = tuple(CONSENT_FIELD_HELP)
#: Kana and CJK ideographs: text without any is not Japanese, text with some is not English.
_JAPANESE = re.compile(r"[\u3040-\u30ff\u3400-\u4dbf\u4e00-\u9fff\uff66-\uff9f]")


@functools.cache
def _all_defaults() -> dict[str, Any]:
    """Return the shipped default texts, by language."""
    data: dict[str, Any] = json.loads(DEFAULTS_FILE.read_text(encoding="utf-8"))
    return data


def default_texts(language: str) -> dict[str, Any]:
    """Return the default consent, closing questions and title pattern of a language."""
    defaults = _all_defaults()
    texts: dict[str, Any] = defaults.get(language, defaults[DEFAULT_LANGUAGE])
    return texts


def fill_consent(text: str, details: dict[str, str]) -> str:
    """Put the given researcher, institution, contact and retention into their blanks."""
    for name in CONSENT_FIELDS:
        value = (details.get(name) or "").strip()
        if value:
            text = text.replace("{" + name + "}", value)
    return text


def unfilled_blanks(text: str) -> list[str]:
    """Return the consent blanks a text still has, in CONSENT_FIELDS order."""
    return [name for name in CONSENT_FIELDS if "{" + name + "}" in text]


def looks_japanese(text: str) -> bool:
    """Tell whether a text has any kana or kanji."""
    return _JAPANESE.search(text) is not None

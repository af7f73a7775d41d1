"""Participant-page languages through gettext (Flask-Babel).

The catalogues ship as .po files under study/translations and are compiled in memory when
the app starts, so no generated .mo file is kept in the repository or the wheel.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path
from typing import Any

from babel import Locale
from babel.messages.mofile import write_mo
from babel.messages.pofile import PoFileError, read_po
from babel.support import Translations
from flask import Flask, Response, g, request
from flask_babel import Babel, Domain, get_locale, get_translations, gettext

from study.languages import DEFAULT_LANGUAGE, LANGUAGE_NAMES, LANGUAGES

#: Where the catalogues live: <lang>/LC_MESSAGES/messages.po, and messages.pot.
TRANSLATIONS = Path(__file__).resolve().parent / "translations"
DOMAIN = "messages"
#: The language of the API's own error texts: a page in another language shows its own.
API_LANGUAGE = "en"
#: Endpoints (or blueprints) for the experimenter, which stay in English whatever is asked.
EXPERIMENTER_BLUEPRINTS = frozenset({"dashboard", "auth"})
EXPERIMENTER_ENDPOINTS = frozenset({"lab.console"})


def catalogue_path(language: str) -> Path:
    """Return the .po file of one language."""
    return TRANSLATIONS / language / "LC_MESSAGES" / f"{DOMAIN}.po"


class CatalogueError(RuntimeError):
    """A shipped .po file that cannot be read or would fail a page that shows it."""


def compile_catalogue(path: Path) -> Translations:
    """Return the translations of a .po file, compiled in memory."""
    # Babel skips a line it cannot read with a warning, so a hand edit gone wrong would
    # silently show that message in English; a startup that stops names the file instead.
    try:
        with path.open("rb") as fh:
            catalogue = read_po(fh, domain=DOMAIN, abort_invalid=True)
    except PoFileError as error:
        # Babel counts lines from 0; an editor, from 1.
        raise CatalogueError(
            f"{path}:{error.lineno + 1}: not a .po line Babel can read: {error.line.strip()!r}"
        ) from error
    # A placeholder the msgid lacks (a typo in %(name)s) raises KeyError on every page
    # showing that message; the translator learns of it here, with the line to fix.
    problems = [f"{path}:{message.lineno}: {message.id!r}: {error}"
                for message, errors in catalogue.check() for error in errors]
    if problems:
        raise CatalogueError("; ".join(problems))
    buffer = io.BytesIO()
    write_mo(buffer, catalogue)
    buffer.seek(0)
    return Translations(buffer, domain=DOMAIN)


@functools.cache
def catalogues() -> dict[str, Translations]:
    """Return every shipped language's compiled catalogue (read once per process)."""
    found: dict[str, Translations] = {}
    for language in LANGUAGES:
        path = catalogue_path(language)
        if not path.is_file():
            # A wheel without its .po files would show every page in English unnoticed.
            raise CatalogueError(
                f"the {language!r} catalogue is missing: {path} (an install whose package "
                "data leaves out study/translations?)"
            )
        found[language] = compile_catalogue(path)
    return found


class CatalogueDomain(Domain):
    """Flask-Babel's domain, answered from the catalogues compiled at startup."""

    def get_translations(self) -> Translations:
        """Return the current request's catalogue (English when none is selected)."""
        locale = get_locale()
        shipped = catalogues()
        return shipped.get(str(locale), shipped[DEFAULT_LANGUAGE])


class _Babel(Babel):
    """Flask-Babel with the in-memory catalogues as its one domain."""

    @functools.cached_property
    def domain_instance(self) -> Domain:  # type: ignore[override]
        """Return the domain every gettext call of the app goes through."""
        return CatalogueDomain(domain=DOMAIN)


def shipped(code: str | None) -> str | None:
    """Return the shipped language a code names (ja, JA, ja-JP), or None."""
    if not code:
        return None
    code = code.strip().lower().replace("_", "-")
    if code in LANGUAGES:
        return code
    primary = code.split("-", 1)[0]
    return primary if primary in LANGUAGES else None


def asked_language() -> str | None:
    """Return the shipped language ?lang= asks for, or None (absent or unknown)."""
    # An unknown code is ignored rather than refused: a link with a mistyped or
    # unsupported ?lang= still leads the participant into the study.
    return shipped(request.args.get("lang"))


def use_language(participant: str | None = None, study: str | None = None) -> None:
    """Tell select_locale the participant's recorded language and the study's."""
    g.participant_language = participant
    g.study_language = study


def select_locale() -> str:
    """Return this request's language: ?lang=, the participant's, the study's, the browser's."""
    if request.blueprint in EXPERIMENTER_BLUEPRINTS or request.endpoint in EXPERIMENTER_ENDPOINTS:
        return DEFAULT_LANGUAGE
    for choice in (asked_language(), g.get("participant_language"), g.get("study_language")):
        if shipped(choice):
            return str(shipped(choice))
    # No study behind the page (the front page, a mistyped link): the browser's preference.
    g.language_from_browser = True
    best = request.accept_languages.best_match(LANGUAGES)
    return best or DEFAULT_LANGUAGE


def page_language() -> str:
    """Return the language this page is shown in."""
    return str(get_locale() or DEFAULT_LANGUAGE)


def lang_args() -> dict[str, str]:
    """Return the ?lang= to keep on links between participant pages (empty when none)."""
    asked = asked_language()
    return {"lang": asked} if asked else {}


def language_links() -> list[dict[str, Any]]:
    """Return a link per shipped language to this page, keeping the rest of its query."""
    here = page_language()
    links = []
    # Every value of a repeated key kept (to_dict would keep the first only); the page's
    # urlencode filter quotes each pair, so a crafted value cannot leave the href.
    rest = [(key, value) for key, value in request.args.items(multi=True) if key != "lang"]
    for code in LANGUAGES:
        links.append({"code": code, "name": LANGUAGE_NAMES[code], "current": code == here,
                      "query": [*rest, ("lang", code)]})
    return links


def property_labels() -> dict[str, str]:
    """Return how this page shows each of the eight properties, by name (the API's value)."""
    return {
        "hot": gettext("hot"),
        "cold": gettext("cold"),
        "heavy": gettext("heavy"),
        "light": gettext("light"),
        "slippery": gettext("slippery"),
        "sticky": gettext("sticky"),
        "fragile": gettext("fragile"),
        "smelly": gettext("smelly"),
    }


def property_label(name: str) -> str:
    """Return how this page shows one property (a name it does not know as it is)."""
    return property_labels().get(name, name)


def group_label(members: list[str], labels: dict[str, str] | None = None) -> str:
    """Return how a page shows a group answer: its members' labels joined by "or"."""
    labels = labels or property_labels()
    shown = [labels.get(m, m) for m in members]
    text = shown[0] if shown else ""
    for label in shown[1:]:
        text = gettext("%(first)s or %(second)s", first=text, second=label)
    return text


def plural_forms(singular: str, plural: str) -> dict[str, str]:
    """Return a plural message in each plural category of the page's language (CLDR tags)."""
    # The page's script picks the form with Intl.PluralRules, which follows the same CLDR
    # rules the catalogue's Plural-Forms come from.
    translations = get_translations()
    # Unformatted: the script fills %(num)s in with the count it has.
    return {tag: translations.ungettext(singular, plural, n)
            for tag, n in _plural_samples(page_language()).items()}


@functools.cache
def _plural_samples(language: str) -> dict[str, int]:
    """Return a count in each CLDR plural category of a language (e.g. one: 1, other: 0)."""
    locale = Locale.parse(language)
    samples: dict[str, int] = {}
    for n in range(200):
        samples.setdefault(locale.plural_form(n), n)
    return samples


def page_text(offer_groups: dict[str, list[str]] | None = None) -> dict[str, Any]:
    """Return every text the participant pages' scripts show, in the page's language."""
    from study.trial_types.element_recognition import NONE_CHOICE

    properties = property_labels()
    labels: dict[str, str] = {**properties, NONE_CHOICE: gettext("none of these")}
    for name, members in (offer_groups or {}).items():
        labels[name] = group_label(members, properties)
    return {
        "language": page_language(),
        "api_language": API_LANGUAGE,
        "labels": labels,
        "loading": gettext("Loading…"),
        "invalid_link": gettext("This link is not valid."),
        "no_connection": gettext("No connection to the server; please try again."),
        "no_questions": gettext(
            "This page could not load the questions for this study; please reload."
        ),
        "video_number": gettext("Video %(number)s"),
        "next_failed": gettext("Could not load the next video."),
        "answer_failed": gettext("Your answer could not be saved; please try again."),
        "consent_failed": gettext("Could not record consent."),
        "demographics_failed": gettext("Please check your answers."),
        "begin_failed": gettext("Could not start the videos; please try again."),
        "post_failed": gettext("Could not send your answers."),
        "join_failed": gettext("Could not join the study."),
        "catch_rating": gettext(
            "Attention check: whatever the video shows, answer %(answer)s for this clip."
        ),
        "catch_choice": gettext(
            'Attention check: whatever the video shows, choose "%(answer)s" for this clip.'
        ),
        "answer_too_long": gettext(
            "This answer has %(length)s; the limit is %(max)s. Please shorten it by "
            "%(over)s; nothing has been sent yet."
        ),
        "too_large": gettext(
            "What you wrote is too large to send. Your text is still in the form: please "
            "shorten it and send it again."
        ),
        "characters": plural_forms("%(num)s character", "%(num)s characters"),
        "characters_left": plural_forms("%(num)s character left.", "%(num)s characters left."),
        "answers_too_long": gettext(
            "Your answers are too long to send together (%(size)s, the limit is %(max)s). "
            "Please shorten them; nothing has been sent yet."
        ),
        "bytes": plural_forms("%(num)s byte", "%(num)s bytes"),
    }


def _template_globals() -> dict[str, Any]:
    """Give every template the page's language and the ?lang= its links keep."""
    if not request:
        return {}
    return {
        "page_language": page_language(),
        "lang_args": lang_args(),
        "language_links": language_links,
        "property_label": property_label,
    }


def _vary_by_browser_language(response: Response) -> Response:
    """Mark a page whose language came from Accept-Language as varying by it."""
    # Otherwise a shared cache could hand the Japanese front page to an English browser.
    if g.get("language_from_browser"):
        response.vary.add("Accept-Language")
    return response


def init_app(app: Flask) -> None:
    """Install gettext in the app and its templates (`_`, `ngettext` in Jinja)."""
    catalogues()  # a missing or broken catalogue stops the app here, not on a page
    _Babel(app, locale_selector=select_locale)
    app.context_processor(_template_globals)
    app.after_request(_vary_by_browser_language)

"""Participant texts all go through the catalogue, and the Japanese one translates them all."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

import pytest
from babel.messages.extract import DEFAULT_KEYWORDS, extract_from_dir
from babel.messages.pofile import read_po
from jinja2 import Environment, nodes

from study.i18n import TRANSLATIONS, CatalogueError, catalogue_path, compile_catalogue
from study.languages import LANGUAGES

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = ROOT / "study" / "templates"
STATIC = ROOT / "study" / "static"
#: The pages participants see; the lab's tablet and display when they exist.
PARTICIPANT_TEMPLATES = sorted(
    {
        TEMPLATES / "base.html",
        TEMPLATES / "landing.html",
        TEMPLATES / "errors" / "page.html",
        *(TEMPLATES / "participant").rglob("*.html"),
        *(ROOT / "study" / "trial_types").glob("*/template.html"),
        *(p for p in (TEMPLATES / "lab" / "tablet.html", TEMPLATES / "lab" / "display.html")
          if p.exists()),
    }
)
#: The scripts of the participant pages, whose texts come from the page-text block.
PARTICIPANT_SCRIPTS = ["trial.js", "post.js", "join.js", "player.js", "lab/tablet.js",
                       "lab/display.js",
                       *(f"../trial_types/{p.parent.name}/{p.name}"
                         for p in (STATIC.parent / "trial_types").glob("*/script.js"))]
#: Names that are the same in every language (the product's).
NAMES = {"propcomm"}
#: Attributes a person reads (or hears from a screen reader).
READ_ATTRIBUTES = {"aria-label", "title", "alt", "placeholder", "label"}
#: Stands for a Jinja expression or tag in the template's HTML skeleton (not a letter).
SLOT = "\ufffc"
LETTER = re.compile(r"[^\W\d_]")
#: The catalogue's keywords (as `make translations` extracts): Babel's, Flask-Babel's lazy
#: one and study.i18n.plural_forms.
KEYWORDS = {**DEFAULT_KEYWORDS, "lazy_gettext": None, "plural_forms": (1, 2)}
#: Where `make translations` extracts from: babel.cfg's sections, [method: pattern].
METHODS = [(pattern.strip(), method.strip()) for method, pattern in re.findall(
    r"^\[(\w+):([^\]]+)\]", (ROOT / "babel.cfg").read_text(), flags=re.MULTILINE)]


def _prose(text: str) -> bool:
    """Tell whether a piece of shown text has words in it (names excepted)."""
    words = text.replace(SLOT, " ").split()
    return any(LETTER.search(w) and w.strip(".,:;!?()") not in NAMES for w in words)


class _Skeleton(HTMLParser):
    """Collect the text and read attributes of a template's HTML outside Jinja."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.found: list[str] = []
        self._raw = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag in ("script", "style"):
            self._raw += 1
        for name, value in attrs:
            if name in READ_ATTRIBUTES and value and _prose(value):
                self.found.append(f'<{tag} {name}="{value}">')

    def handle_endtag(self, tag: str) -> None:
        if tag in ("script", "style"):
            self._raw = max(0, self._raw - 1)

    def handle_data(self, data: str) -> None:
        if not self._raw and _prose(data):
            self.found.append(" ".join(data.replace(SLOT, " ").split()))


def _shown_literals(node: nodes.Node) -> list[str]:
    """Return the string constants an output expression shows as they are."""
    if isinstance(node, nodes.Const):
        return [node.value] if isinstance(node.value, str) else []
    if isinstance(node, nodes.CondExpr):
        return _shown_literals(node.expr1) + (_shown_literals(node.expr2) if node.expr2 else [])
    if isinstance(node, nodes.Concat):
        return [s for n in node.nodes for s in _shown_literals(n)]
    if isinstance(node, (nodes.Add, nodes.Filter)):
        parts = [node.left, node.right] if isinstance(node, nodes.Add) else [node.node]
        return [s for n in parts if n is not None for s in _shown_literals(n)]
    return []  # a call (gettext, a macro), a variable: not literal prose


def prose_outside_catalogue(source: str) -> list[str]:
    """Return the texts a template shows that do not go through gettext."""
    env = Environment(extensions=["jinja2.ext.i18n"])
    # base.html puts the body_class block inside an attribute: class names, not text.
    source = re.sub(r"{%-?\s*block body_class\s*-?%}.*?{%-?\s*endblock[^%]*%}", "", source,
                    flags=re.S)
    skeleton = []
    in_jinja = False
    for _line, token, value in env.lex(source):
        if token == "data" and not in_jinja:
            skeleton.append(value)
        elif token in ("variable_begin", "block_begin", "comment_begin"):
            in_jinja = True
            skeleton.append(SLOT)
        elif token in ("variable_end", "block_end", "comment_end"):
            in_jinja = False
    parser = _Skeleton()
    parser.feed("".join(skeleton))
    parser.close()
    found = list(parser.found)
    for output in env.parse(source).find_all(nodes.Output):
        for child in output.nodes:
            if not isinstance(child, nodes.TemplateData):
                found += [s.strip() for s in _shown_literals(child) if _prose(s)]
    return found


@pytest.mark.parametrize(
    ("source", "flagged"),
    [
        ("<p>Hello there</p>", ["Hello there"]),
        ("<p>{{ _('Hello there') }}</p>", []),
        ('<video aria-label="Robot video"></video>', ['<video aria-label="Robot video">']),
        ("<video aria-label=\"{{ _('Robot video') }}\"></video>", []),
        ("<p>{{ n }} video{{ '' if n == 1 else 's' }}</p>", ["video", "s"]),
        ("<p>{{ ngettext('%(num)s video', '%(num)s videos', n) }}</p>", []),
        ('<a href="{{ url_for(\'x\') }}" id="login-link">→</a> · {{ status }}', []),
        ('<script type="application/json" id="page-text">{"a": "b c"}</script>', []),
        ("{% block title %}propcomm{% endblock %}", []),
        ("{% block body_class %}lab-display{% endblock %}<h1>Display</h1>", ["Display"]),
        ("{# a comment says why #}<span class=\"value\">{{ '%+d' % v if v else '0' }}</span>", []),
    ],
)
def test_the_prose_check_flags_text_outside_gettext(source, flagged):
    assert prose_outside_catalogue(source) == flagged


@pytest.mark.parametrize("path", PARTICIPANT_TEMPLATES,
                         ids=lambda p: str(p.relative_to(ROOT / "study")))
def test_a_participant_template_has_no_text_outside_the_catalogue(path):
    assert prose_outside_catalogue(path.read_text(encoding="utf-8")) == []


def test_the_lab_pages_are_checked_once_they_exist():
    names = {str(p.relative_to(TEMPLATES)) for p in PARTICIPANT_TEMPLATES
             if p.is_relative_to(TEMPLATES)}
    assert {"base.html", "participant/session.html", "participant/steps.html"} <= names
    for lab_page in ("lab/tablet.html", "lab/display.html"):
        assert ((TEMPLATES / lab_page).exists()) == (lab_page in names)


@pytest.mark.parametrize("name", PARTICIPANT_SCRIPTS)
def test_a_participant_script_shows_no_sentence_of_its_own(name):
    # A sentence in a script would be English whatever the page's language: the scripts
    # take their texts from the page-text block instead.
    source = (STATIC / name).read_text(encoding="utf-8")
    source = re.sub(r"^\s*//.*$", "", source, flags=re.M)  # comments may speak
    sentences = re.findall(r"""(["'])([A-Z][a-z]+(?: [\w,;.'’-]+)+)\1""", source)
    assert [text for _q, text in sentences] == []


def _catalogue(path: Path):
    """Read a .po or .pot file."""
    with path.open("rb") as fh:
        return read_po(fh)


def _ids(catalogue) -> set[str]:
    """Return a catalogue's message ids (a plural message by its singular)."""
    return {m.id if isinstance(m.id, str) else m.id[0] for m in catalogue if m.id}


def test_the_template_is_extracted_from_the_current_sources():
    # A text put in _() but not extracted again (make translations) would stay English.
    extracted = set()
    for _file, _line, message, _comments, _context in extract_from_dir(
        str(ROOT), METHODS, keywords=KEYWORDS
    ):
        extracted.add(message if isinstance(message, str) else message[0])
    pot = _ids(_catalogue(TRANSLATIONS / "messages.pot"))
    assert sorted(extracted - pot) == [] and sorted(pot - extracted) == []


@pytest.mark.parametrize("language", LANGUAGES)
def test_every_catalogue_holds_every_message(language):
    pot = _ids(_catalogue(TRANSLATIONS / "messages.pot"))
    assert pot and _ids(_catalogue(catalogue_path(language))) == pot


def test_every_message_has_a_japanese_translation():
    pot = _catalogue(TRANSLATIONS / "messages.pot")
    japanese = {m.id if isinstance(m.id, str) else m.id[0]: m for m in
                _catalogue(catalogue_path("ja")) if m.id}
    empty = []
    for message in pot:
        if not message.id:
            continue
        key = message.id if isinstance(message.id, str) else message.id[0]
        found = japanese[key]
        strings = [found.string] if isinstance(found.string, str) else list(found.string)
        if not strings or not all(s and s.strip() for s in strings) or found.fuzzy:
            empty.append(key)
    assert empty == []


def test_the_japanese_catalogue_keeps_every_placeholder():
    catalogue = _catalogue(catalogue_path("ja"))
    assert catalogue.plural_forms == "nplurals=1; plural=0;"
    # Babel's checks: each translation has the msgid's %(name)s placeholders, and a plural
    # message as many forms as Japanese has (one).
    problems = [(m.id, [str(e) for e in errors]) for m, errors in catalogue.check()]
    assert problems == []
    for message in catalogue:
        if message.id:
            source = message.id if isinstance(message.id, str) else message.id[-1]
            translated = message.string if isinstance(message.string, str) else message.string[0]
            assert set(re.findall(r"%\(\w+\)s", source)) == set(
                re.findall(r"%\(\w+\)s", translated)), message.id


def test_the_eight_properties_read_as_in_the_japanese_study():
    catalogue = _catalogue(catalogue_path("ja"))
    shown = {p: catalogue.get(p).string for p in
             ("hot", "cold", "heavy", "light", "slippery", "sticky", "fragile", "smelly")}
    assert shown == {"hot": "熱い", "cold": "冷たい", "heavy": "重い", "light": "軽い",
                     "slippery": "滑りやすい", "sticky": "べたべたする", "fragile": "壊れやすい",
                     "smelly": "臭い"}


def test_no_compiled_catalogue_is_kept():
    # The .po files are compiled in memory at startup (study.i18n); a stale .mo would not be.
    assert list(TRANSLATIONS.rglob("*.mo")) == []


def _edited_japanese(tmp_path: Path, old: str, new: str) -> Path:
    """Write the Japanese catalogue with one passage replaced, and return its path."""
    text = catalogue_path("ja").read_text(encoding="utf-8")
    assert old in text
    path = tmp_path / "messages.po"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


def test_the_shipped_catalogues_compile_and_translate():
    assert compile_catalogue(catalogue_path("ja")).gettext("Video %(number)s") == "動画 %(number)s"


def test_a_catalogue_line_babel_cannot_read_stops_the_compile_naming_the_file(tmp_path):
    path = _edited_japanese(tmp_path, 'msgid "Begin"\n', 'msgid "Begin"\nnot a po line\n')
    with pytest.raises(CatalogueError, match=re.escape(str(path))) as raised:
        compile_catalogue(path)
    line = path.read_text(encoding="utf-8").splitlines().index("not a po line") + 1
    assert f":{line}: " in str(raised.value) and "not a po line" in str(raised.value)


def test_a_mistyped_placeholder_stops_the_compile_naming_the_file_and_message(tmp_path):
    path = _edited_japanese(tmp_path, 'msgstr "動画 %(number)s"', 'msgstr "動画 %(nmber)s"')
    with pytest.raises(CatalogueError) as raised:
        compile_catalogue(path)
    assert str(path) in str(raised.value)
    assert "Video %(number)s" in str(raised.value) and "nmber" in str(raised.value)


#: One Japanese term for each English one, as the study's method texts use them.
GLOSSARY = {"demonstration": "デモンストレーション", "propert": "性質", "rate": "評価",
            "video": "動画", "consent": "同意", "attention check": "注意確認"}


def _english_and_japanese():
    """Yield each message's English text (placeholders taken out) and its Japanese one."""
    for message in _catalogue(catalogue_path("ja")):
        if not message.id:
            continue
        english = message.id if isinstance(message.id, str) else message.id[-1]
        japanese = message.string if isinstance(message.string, str) else message.string[0]
        yield re.sub(r"%\(\w+\)s", "", english).lower(), japanese


@pytest.mark.parametrize("english", sorted(GLOSSARY))
def test_the_japanese_catalogue_says_each_term_one_way(english):
    term = GLOSSARY[english]
    missing = [e for e, j in _english_and_japanese() if english in e and term not in j]
    assert missing == []


def test_the_japanese_catalogue_says_video_only_where_the_english_does():
    # 動画 for a demonstration the robot gives (or for "each one") blurs what a participant
    # judges: the robot's demonstration, shown in a video.
    extra = [e for e, j in _english_and_japanese()
             if j.count("動画") > len(re.findall(r"\bvideos?\b|\bclips?\b", e))]
    assert extra == []

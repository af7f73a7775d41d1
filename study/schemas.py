"""Request and reply bodies of API v1 declared once as msgspec Structs; the OpenAPI document."""

from __future__ import annotations

import copy
import re
import types
import typing
from functools import cache
from typing import Annotated, Any, Literal, Union

import msgspec
from msgspec import UNSET, Meta, Struct, UnsetType

from study.design import PROPERTIES
from study.languages import LANGUAGES
from study.progress import STATES
from study.trial_types import KINDS, TRIAL_TYPES, trial_type

GENDERS = ("female", "male", "non-binary", "other", "prefer not to say")
MAX_TEXT = 5000
_REF = "#/components/schemas/{name}"

#: Characters no free text may hold: the C0 controls but tab, newline and carriage return
#: (a pasted Windows line break), DEL and the C1 controls. NUL is what PostgreSQL cannot
#: store at all; the others are invisible in every export and page.
CONTROL_CHARACTERS = r"\x00-\x08\x0b\x0c\x0e-\x1f\x7f-\x9f"
_NO_CONTROL = re.compile(f"[{CONTROL_CHARACTERS}]")
IdString = Annotated[str, Meta(min_length=1, max_length=128, pattern=r"^[\x21-\x7e]+$")]
Count = Annotated[int, Meta(ge=0)]
Text = Annotated[str, Meta(max_length=MAX_TEXT, pattern=f"^[^{CONTROL_CHARACTERS}]*$")]


class Request(Struct, forbid_unknown_fields=True, kw_only=True):
    """A request body: strict types, unknown fields refused."""


class Join(Request):
    """Join a study, optionally naming the recruiting platform's ids."""

    external_id: IdString | UnsetType = UNSET
    study_id: IdString | UnsetType = UNSET
    session_id: IdString | UnsetType = UNSET
    # The token this browser stored at its first join: with a known external_id, the
    # proof that the sender is that participant (so is the same session_id).
    token: IdString | UnsetType = UNSET
    # The language the pages are shown in (?lang= on the join page); the study's otherwise.
    language: Literal[LANGUAGES] | UnsetType = UNSET  # type: ignore[valid-type]


class Consent(Request):
    """Agree to take part (only true is accepted)."""

    agree: Annotated[bool, Meta(extra_json_schema={"const": True})]


class Demographics(Request):
    """Give age and gender."""

    age: Annotated[int, Meta(ge=18, le=120)]
    gender: Literal[GENDERS]  # type: ignore[valid-type]


class Instructions(Request):
    """Confirm the instructions were read (an empty object)."""


class Post(Request):
    """Give the post-study comments and answers."""

    comments: Text
    answers: Annotated[list[Text], Meta(max_length=10)] | UnsetType = UNSET


def _answer_name(kind: str) -> str:
    """Return the OpenAPI component name of a trial type's answer."""
    return f"{kind.capitalize()}Answer"


def answer_struct(kind: str) -> type[Struct]:
    """Return the answer Struct a trial type declares (its folder's `Answer`)."""
    return trial_type(kind).answer


#: The answer Struct of each trial type, by study kind, as the trial types declare them.
ANSWER_STRUCTS: dict[str, type[Struct]] = {kind: t.answer for kind, t in TRIAL_TYPES.items()}


# Replies. They are not strict (clients must ignore fields they do not know), so their
# schemas leave additional properties open.
class StudyInfo(Struct, kw_only=True):
    """A study as its participants see it."""

    slug: str
    kind: Literal[KINDS]  # type: ignore[valid-type]
    title: str
    state: Literal["open", "closed"]
    trial_count: int
    rows: int


class Joined(Struct, kw_only=True):
    """The reply to a join: the participant's token and the study's trial count."""

    token: str
    trial_count: Annotated[int, Meta(ge=1)]


class ParticipantState(Struct, kw_only=True):
    """Where the participant stands in the session."""

    state: Literal[STATES]  # type: ignore[valid-type]
    next_index: Count
    trial_count: Annotated[int, Meta(ge=1)]
    completion_code: str | None
    row: Count | UnsetType = UNSET
    completion_url: str | None | UnsetType = UNSET


class TrialBody(Struct, kw_only=True):
    """One trial for the page, or {"done": true} after the last."""

    done: bool | UnsetType = UNSET
    index: Count | UnsetType = UNSET
    kind: Literal[KINDS] | UnsetType = UNSET  # type: ignore[valid-type]
    clip_id: str | UnsetType = UNSET
    clip_url: str | UnsetType = UNSET
    poster_url: str | None | UnsetType = UNSET
    next_clip_url: str | None | UnsetType = UNSET
    property: Literal[PROPERTIES] | UnsetType = UNSET  # type: ignore[valid-type]
    # Properties, and for some types "none" or the catalogue's property group names.
    choices: list[str] | UnsetType = UNSET
    choice_labels: dict[str, str] | UnsetType = UNSET
    plausible: bool | UnsetType = UNSET
    trial_count: int | UnsetType = UNSET
    duration_s: Annotated[float, Meta(ge=0)] | UnsetType = UNSET
    answerable_in_ms: Count | UnsetType = UNSET
    # Only on an instructed-response (catch) trial: what to answer, in words and as the
    # value itself.
    catch_instruction: str | UnsetType = UNSET
    catch_expected: str | UnsetType = UNSET


class AnswerStored(Struct, kw_only=True):
    """The reply to an answer: the participant's state and the next trial, already served."""

    index: int
    next_trial: TrialBody | None
    state: Literal[STATES] | UnsetType = UNSET  # type: ignore[valid-type]
    next_index: Count | UnsetType = UNSET
    trial_count: Annotated[int, Meta(ge=1)] | UnsetType = UNSET
    completion_code: str | None | UnsetType = UNSET
    row: Count | UnsetType = UNSET
    completion_url: str | None | UnsetType = UNSET


class Finished(Struct, kw_only=True):
    """The reply to the post-study answers: the completion code."""

    completion_code: str
    completion_url: str | None | UnsetType = UNSET


class Error(Struct, kw_only=True):
    """A refused request: what was wrong and, where one is at fault, which field."""

    error: str
    field: str | UnsetType = UNSET
    # A request header at fault (a bot credential), when it is not a body field.
    header: str | UnsetType = UNSET
    # With field "timing": how long to wait before sending the same answer again.
    retry_after_ms: Count | UnsetType = UNSET


class Conflict(Error, kw_only=True):
    """A request out of order: the index or step the participant is at, or the wait."""

    expected_index: int | UnsetType = UNSET
    state: Literal[STATES] | UnsetType = UNSET  # type: ignore[valid-type]


#: Every body the OpenAPI document declares, in its order.
REQUESTS: tuple[type[Struct], ...] = (Join, Consent, Demographics, Instructions, Post)
REPLIES: tuple[type[Struct], ...] = (StudyInfo, Joined, ParticipantState, TrialBody,
                                     AnswerStored, Finished, Error, Conflict)


def _untitled(schema: dict[str, Any]) -> dict[str, Any]:
    """Return a component without its title, which repeats the component's name."""
    return {k: v for k, v in schema.items() if k != "title"}


@cache
def components() -> dict[str, dict[str, Any]]:
    """Return the OpenAPI component schemas generated from the Structs."""
    _refs, found = msgspec.json.schema_components([*REQUESTS, *REPLIES], ref_template=_REF)
    named = {name: _untitled(schema) for name, schema in found.items()}
    for kind, struct in ANSWER_STRUCTS.items():
        # Every type names its Struct `Answer`; the document names each by its kind.
        _ref, own = msgspec.json.schema_components([struct], ref_template=_REF)
        for name, schema in own.items():
            named[_answer_name(kind) if name == struct.__name__ else name] = _untitled(schema)
    return named


def component_name(struct: type[Struct]) -> str:
    """Return the OpenAPI component name of a request or reply Struct."""
    for kind, answer in ANSWER_STRUCTS.items():
        if struct is answer:
            return _answer_name(kind)
    return struct.__name__


def answer_component(kind: str) -> dict[str, Any]:
    """Return the JSON Schema of a trial type's answer body (an OpenAPI component)."""
    return components()[_answer_name(kind)]


class SchemaError(ValueError):
    """A request body that breaks its schema, naming the top-level field at fault."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


class BodyNotJson(ValueError):
    """A request body that is not JSON at all (NaN and Infinity included)."""


@cache
def _decoder(struct: type[Struct]) -> msgspec.json.Decoder[Any]:
    """Return the one JSON decoder of a Struct."""
    return msgspec.json.Decoder(struct)


def _hint(struct: type[Struct], field: str) -> Any:
    """Return a Struct field's annotation as declared (Literal values in their order)."""
    return typing.get_type_hints(struct, include_extras=True).get(field)


def _choices(hint: Any) -> tuple[Any, ...]:
    """Return the Literal values inside an annotation, however wrapped."""
    origin = typing.get_origin(hint)
    if origin is Literal:
        return typing.get_args(hint)
    if origin in (Annotated, Union, list, types.UnionType):
        args = typing.get_args(hint)
        return next((c for c in map(_choices, args[:1] if origin is Annotated else args) if c),
                    ())
    return ()


_TYPE_WORDS = {"int": "integer", "float": "number", "str": "string", "bool": "boolean"}
_AT = re.compile(r" - at `\$(?:\.(?P<field>[^.\[`]+))?[^`]*`$")
_UNKNOWN = re.compile(r"Object contains unknown field `(.+)`")
_MISSING = re.compile(r"Object missing required field `(.+)`")
_WRONG_TYPE = re.compile(r"Expected `(\w+)`, got `\w+`")
_MESSAGES: list[tuple[re.Pattern[str], str]] = [
    (re.compile(r"Expected `\w+` >= (.+)"), "{name} must be at least {0}"),
    (re.compile(r"Expected `\w+` <= (.+)"), "{name} must be at most {0}"),
    (re.compile(r"Expected `str` of length >= (\d+)"), "{name} must have at least {0} characters"),
    (re.compile(r"Expected `str` of length <= (\d+)"), "{name} must have at most {0} characters"),
    (re.compile(r"Expected `array` of length >= (\d+)"), "{name} must have at least {0} items"),
    (re.compile(r"Expected `array` of length <= (\d+)"), "{name} must have at most {0} items"),
    (re.compile(r"Expected `str` matching regex '\^\[\^"),
     "{name} contains a control character (NUL or another one; only tab and newline are "
     "allowed in text)"),
    (re.compile(r"Expected `str` matching regex"),
     "{name} contains characters that are not allowed"),
    (re.compile(r"Number out of range"), "{name} is out of range"),
]


#: Request fields only the server sets, with what to do instead.
SERVER_SIDE = {
    "simulated": "simulated is not a field of the public join: the server marks a "
                 "participant as simulated only when the join carries a bot credential in "
                 "the X-Propcomm-Bot-Credential header (`propcomm bots` issues one)",
}


def control_character(text: str) -> str | None:
    """Return the first control character in a text that free text may not hold, if any."""
    found = _NO_CONTROL.search(text)
    return None if found is None else found.group()


def _schema_error(struct: type[Struct], error: msgspec.ValidationError) -> SchemaError:
    """Word a msgspec validation error as the API's 422 message, naming the field."""
    text = str(error)
    at = _AT.search(text)
    field = (at.group("field") or "") if at else ""
    what = text[: at.start()] if at else text
    unknown = _UNKNOWN.fullmatch(what)
    if unknown and not field and unknown[1] in SERVER_SIDE:
        return SchemaError(unknown[1], SERVER_SIDE[unknown[1]])
    if unknown and not field:
        valid = ", ".join(struct.__struct_fields__) or "none (send {})"
        return SchemaError(unknown[1], f"{unknown[1]} is not a field here; valid: {valid}")
    missing = _MISSING.fullmatch(what)
    if missing and not field:
        return SchemaError(missing[1], f"{missing[1]} is required")
    name = field or "body"
    if what.startswith("Invalid enum value"):
        choices = _choices(_hint(struct, field)) if field else ()
        return SchemaError(field, f"{name} must be one of: {', '.join(map(str, choices))}")
    expected = _WRONG_TYPE.fullmatch(what)
    if expected:
        word = _TYPE_WORDS.get(expected[1], expected[1])
        return SchemaError(field, f"{name} must be of type {word}")
    for pattern, message in _MESSAGES:
        found = pattern.match(what)
        if found:
            return SchemaError(field, message.format(*found.groups(), name=name))
    return SchemaError(field, f"{name}: {what}")


@cache
def _extra_checks(struct: type[Struct]) -> tuple[tuple[str, dict[str, Any]], ...]:
    """Return the fields of a Struct whose schema asks what msgspec does not check."""
    return tuple((field, schema)
                 for field, schema in components()[component_name(struct)]["properties"].items()
                 if "const" in schema or schema.get("uniqueItems"))


def _after_decode(struct: type[Struct], value: Struct) -> None:
    """Apply the declared checks msgspec does not make: const values and unique items."""
    for field, schema in _extra_checks(struct):
        given = getattr(value, field)
        if given is UNSET:
            continue
        if "const" in schema and given != schema["const"]:
            raise SchemaError(field, f"{field} must be {schema['const']!r}")
        if schema.get("uniqueItems") and len({repr(v) for v in given}) != len(given):
            raise SchemaError(field, f"{field} must not repeat an item")


def _integral(value: Any) -> Any:
    """Return a JSON value with every integral number written as a float (35.0) an int."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, list):
        return [_integral(v) for v in value]
    if isinstance(value, dict):
        return {k: _integral(v) for k, v in value.items()}
    return value


def _decode_integral(struct: type[Struct], raw: bytes) -> Struct:
    """Decode a body whose integers may be written as integral floats, as JSON Schema allows."""
    # Only after the strict decoder refused a float: the hot path never comes here. A
    # number field takes an int as msgspec decodes it, so turning 2.0 into 2 is harmless.
    try:
        return msgspec.convert(_integral(msgspec.json.decode(raw)), struct)
    except msgspec.ValidationError as exc:
        raise _schema_error(struct, exc) from exc


def decode(struct: type[Struct], raw: bytes) -> Struct:
    """Decode raw JSON into a request Struct; BodyNotJson or SchemaError if it is not one."""
    try:
        value = _decoder(struct).decode(raw or b"null")
    except msgspec.ValidationError as exc:
        if "Expected `int`, got `float`" not in str(exc):
            raise _schema_error(struct, exc) from exc
        value = _decode_integral(struct, raw)
    except msgspec.DecodeError as exc:
        raise BodyNotJson(str(exc)) from exc
    _after_decode(struct, value)
    return value


def validate(struct: type[Struct], raw: bytes) -> dict[str, Any]:
    """Return a request body as a dict of the fields it gave, else raise SchemaError."""
    return msgspec.to_builtins(decode(struct, raw))  # type: ignore[no-any-return]


#: The answer schema of each trial type, by study kind, as the document declares it.
ANSWERS: dict[str, dict[str, Any]] = {kind: answer_component(kind) for kind in TRIAL_TYPES}


_ERRORS = {
    403: "Study not open, or (header X-Propcomm-Bot-Credential) not a valid bot credential",
    404: "Unknown study, participant or trial",
    409: "Out of order, conflicting with a stored answer, (field timing, with "
         "retry_after_ms) an answer before the clip could have ended, or (join) an external "
         "id that has already started, sent without the participant's token or session id",
    413: "Body too large",
    415: "Body is not application/json",
    422: "Invalid value",
    429: "Too many joins",
}
#: The answer body of the study-wide document: any type's (a study takes its own kind's
#: only, which its own document, GET /api/v1/studies/{slug}/openapi.json, declares).
_ANSWER_BODY = "answer"
# One row per operation: path, method, operationId, path parameters, request body, success
# replies {status: (description, reply component)}, error statuses (400 always added).
_OPERATIONS: tuple[tuple[str, str, str, tuple[str, ...], Any, dict[str, tuple[str, str]],
                         tuple[int, ...]], ...] = (
    ("/api/v1/studies/{slug}", "get", "getStudy", ("slug",), None,
     {"200": ("The study", "StudyInfo")}, (404,)),
    ("/api/v1/studies/{slug}/participants", "post", "join", ("slug",), "Join",
     {"201": ("Joined", "Joined"), "200": ("Rejoined", "Joined")},
     (403, 404, 409, 413, 415, 422, 429)),
    ("/api/v1/participants/{token}", "get", "getParticipant", ("token",), None,
     {"200": ("Where the participant is", "ParticipantState")}, (404,)),
    ("/api/v1/participants/{token}/consent", "post", "consent", ("token",), "Consent",
     {"200": ("Consent recorded", "ParticipantState")}, (404, 413, 415, 422)),
    ("/api/v1/participants/{token}/demographics", "post", "demographics", ("token",),
     "Demographics", {"200": ("Demographics recorded", "ParticipantState")},
     (404, 409, 413, 415, 422)),
    ("/api/v1/participants/{token}/instructions", "post", "instructions", ("token",),
     "Instructions", {"200": ("Instructions read; the trials begin", "ParticipantState")},
     (404, 409, 413, 415, 422)),
    ("/api/v1/participants/{token}/trials/next", "get", "nextTrial", ("token",), None,
     {"200": ("The next trial, or done", "TrialBody")}, (404, 409)),
    ("/api/v1/participants/{token}/trials/{index}", "post", "answerTrial", ("token", "index"),
     _ANSWER_BODY,
     {"201": ("Answer stored", "AnswerStored"), "200": ("Same answer again", "AnswerStored")},
     (404, 409, 413, 415, 422)),
    ("/api/v1/participants/{token}/post", "post", "postStudy", ("token",), "Post",
     {"200": ("Finished", "Finished")}, (404, 409, 413, 415, 422)),
)
_PARAMETERS: dict[str, dict[str, Any]] = {
    "token": {"type": "string"},
    "slug": {"type": "string"},
    # The API reads at most nine digits, so say so rather than let clients find out.
    "index": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
}


def _json(schema: dict[str, Any] | str) -> dict[str, Any]:
    """Wrap a schema (or a component name) as an application/json content block."""
    ref = {"$ref": _REF.format(name=schema)} if isinstance(schema, str) else schema
    return {"content": {"application/json": {"schema": ref}}}


#: The optional header of the join that makes a participant simulated (study.participant.
#: credentials.HEADER; the credential is issued by `propcomm bots`).
_CREDENTIAL_HEADER = {
    "name": "X-Propcomm-Bot-Credential", "in": "header", "required": False,
    "description": "A bot credential of this study: the participant is marked simulated. "
                   "An invalid one is refused (403) and nothing is stored.",
    "schema": {"type": "string"},
}


def _answer_body(kind: str, study: Any | None) -> dict[str, Any]:
    """Return a study kind's answer body schema, narrowed to `study`'s rules when given."""
    if study is None:
        return {"$ref": _REF.format(name=_answer_name(kind))}
    return trial_type(kind).study_answer_schema(study, answer_component(kind))


def _parameters(params: tuple[str, ...], op_id: str, slug: str | None) -> list[dict[str, Any]]:
    """Return an operation's parameters; a study's own document names its slug only."""
    out = []
    for name in params:
        schema = dict(_PARAMETERS[name])
        if name == "slug" and slug is not None:
            schema["enum"] = [slug]
        out.append({"name": name, "in": "path", "required": True, "schema": schema})
    if op_id == "join":
        out.append(_CREDENTIAL_HEADER)
    return out


def openapi_document(kind: str | None = None, slug: str | None = None,
                     study: Any | None = None) -> dict[str, Any]:
    """Return the OpenAPI 3.1 description of the participant API.

    With a study's `kind` (and `slug`, and the `study` itself), the document of that study:
    its answer body is what that study accepts, and the study paths take its slug only.
    The study-wide document leaves the answer out: its body depends on the study's kind,
    and a schema that admitted every kind's would promise bodies a study refuses.
    """
    paths: dict[str, dict[str, Any]] = {}
    for path, method, op_id, params, body, ok, errors in _OPERATIONS:
        if body == _ANSWER_BODY and kind is None:
            continue
        responses: dict[str, Any] = {
            code: {"description": text, **_json(reply)} for code, (text, reply) in ok.items()
        }
        for code in errors:
            reply = "Conflict" if code == 409 else "Error"
            responses[str(code)] = {"description": _ERRORS[code], **_json(reply)}
        responses["400"] = {"description": "Body is not valid JSON", **_json("Error")}
        operation: dict[str, Any] = {
            "operationId": op_id,
            "parameters": _parameters(params, op_id, slug),
            "responses": responses,
        }
        if body is not None:
            schema = _answer_body(kind, study) if body == _ANSWER_BODY and kind else body
            operation["requestBody"] = {"required": True, **_json(schema)}
        paths.setdefault(path, {})[method] = operation
    return {
        "openapi": "3.1.0",
        "info": {"title": "propcomm study platform" + (f", study {slug}" if slug else ""),
                 "version": "1",
                 "description": "Each study's own document, GET /api/v1/studies/{slug}/"
                                "openapi.json, adds the answer operation with that study's "
                                "answer body."},
        "paths": paths,
        # A copy: the cached components also serve the answer schemas and must not change.
        "components": {"schemas": copy.deepcopy(components())},
    }

"""JSON request schemas of API v1, their validator, and the OpenAPI 3.1 document."""

from __future__ import annotations

from typing import Any

from study.design import PROPERTIES
from study.progress import STATES
from study.trial_types import KINDS, TRIAL_TYPES

PARTICIPANT_STATES = STATES

GENDERS = ("female", "male", "non-binary", "other", "prefer not to say")
MAX_TEXT = 5000
_ID_STRING = {"type": "string", "minLength": 1, "maxLength": 128, "pattern": r"^[\x21-\x7e]+$"}
JOIN: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "external_id": _ID_STRING, "study_id": _ID_STRING, "session_id": _ID_STRING,
        # Set by bots (analysis.bots) so simulated answers never pass as a person's.
        "simulated": {"type": "boolean"},
    },
}
INSTRUCTIONS: dict[str, Any] = {"type": "object", "additionalProperties": False, "properties": {}}
CONSENT: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "required": ["agree"],
    "properties": {"agree": {"type": "boolean", "const": True}},
}
DEMOGRAPHICS: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "required": ["age", "gender"],
    "properties": {
        "age": {"type": "integer", "minimum": 18, "maximum": 120},
        "gender": {"type": "string", "enum": list(GENDERS)},
    },
}
#: The answer schema of each trial type, by study kind (declared by the type).
ANSWERS: dict[str, dict[str, Any]] = {
    name: kind.answer_schema() for name, kind in TRIAL_TYPES.items()
}
# Kept for callers that name the two built-in types' schemas.
RATING_ANSWER = ANSWERS["rating"]
RECOGNITION_ANSWER = ANSWERS["recognition"]
POST: dict[str, Any] = {
    "type": "object",
    "additionalProperties": False,
    "required": ["comments"],
    "properties": {
        "comments": {"type": "string", "maxLength": MAX_TEXT},
        "answers": {
            "type": "array",
            "maxItems": 10,
            "items": {"type": "string", "maxLength": MAX_TEXT},
        },
    },
}


class SchemaError(ValueError):
    """A request body that breaks its schema, naming the top-level field at fault."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


_TYPES: dict[str, Any] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    # JSON Schema counts 2.0 as an integer; booleans are never numbers.
    "integer": lambda v: not isinstance(v, bool)
    and (isinstance(v, int) or (isinstance(v, float) and v.is_integer())),
    "number": lambda v: not isinstance(v, bool) and isinstance(v, int | float),
}


def _check(schema: dict[str, Any], value: Any, field: str) -> None:
    """Check one value against the subset of JSON Schema the API uses."""
    import re

    name = field or "body"
    expected = schema.get("type")
    if expected and not _TYPES[expected](value):
        raise SchemaError(field, f"{name} must be of type {expected}")
    if "const" in schema and value != schema["const"]:
        raise SchemaError(field, f"{name} must be {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        raise SchemaError(field, f"{name} must be one of: {', '.join(map(str, schema['enum']))}")
    if "minimum" in schema and value < schema["minimum"]:
        raise SchemaError(field, f"{name} must be at least {schema['minimum']}")
    if "maximum" in schema and value > schema["maximum"]:
        raise SchemaError(field, f"{name} must be at most {schema['maximum']}")
    if "minLength" in schema and len(value) < schema["minLength"]:
        raise SchemaError(field, f"{name} must have at least {schema['minLength']} characters")
    if "maxLength" in schema and len(value) > schema["maxLength"]:
        raise SchemaError(field, f"{name} must have at most {schema['maxLength']} characters")
    if "pattern" in schema and not re.search(schema["pattern"], value):
        raise SchemaError(field, f"{name} contains characters that are not allowed")
    if expected == "array":
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            raise SchemaError(field, f"{name} must have at most {schema['maxItems']} items")
        if schema.get("uniqueItems") and len({repr(v) for v in value}) != len(value):
            raise SchemaError(field, f"{name} must not repeat an item")
        for item in value:
            _check(schema.get("items", {}), item, field)
    if expected == "object":
        props = schema.get("properties", {})
        # Unknown fields first: a rating sent to a recognition trial names "rating".
        for key in value:
            if key not in props and schema.get("additionalProperties") is False:
                valid = ", ".join(props) or "none (send {})"
                raise SchemaError(key, f"{key} is not a field here; valid: {valid}")
        for key in schema.get("required", []):
            if key not in value:
                raise SchemaError(key, f"{key} is required")
        for key, item in value.items():
            if key not in props:
                continue
            _check(props[key], item, field or key)


def validate(schema: dict[str, Any], value: Any) -> dict[str, Any]:
    """Return the body if it satisfies the schema, else raise SchemaError."""
    _check(schema, value, "")
    return value


def _answer_name(kind: str) -> str:
    """Return the OpenAPI component name of a trial type's answer schema."""
    return f"{kind.capitalize()}Answer"


def _error_schema(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Return the schema of a JSON error body."""
    props: dict[str, Any] = {
        "error": {"type": "string"},
        "field": {"type": "string"},
        # With field "timing": how long to wait before sending the same answer again.
        "retry_after_ms": {"type": "integer", "minimum": 0},
    }
    props.update(extra or {})
    return {"type": "object", "required": ["error"], "properties": props}


def _json(schema: dict[str, Any] | str) -> dict[str, Any]:
    """Wrap a schema (or a component name) as an application/json content block."""
    ref = {"$ref": f"#/components/schemas/{schema}"} if isinstance(schema, str) else schema
    return {"content": {"application/json": {"schema": ref}}}


def _responses(ok: dict[str, tuple[str, dict[str, Any]]], *errors: int) -> dict[str, Any]:
    """Build an operation's responses from its success bodies and error codes."""
    out: dict[str, Any] = {code: {"description": d, **_json(s)} for code, (d, s) in ok.items()}
    names = {
        403: "Study not open",
        404: "Unknown study, participant or trial",
        409: "Out of order or conflicting with a stored answer",
        413: "Body too large",
        415: "Body is not application/json",
        422: "Invalid value, or (field timing) an answer before the clip could have ended",
        429: "Too many joins",
    }
    for code in errors:
        schema = "Conflict" if code == 409 else "Error"
        out[str(code)] = {"description": names[code], **_json(schema)}
    out["400"] = {"description": "Body is not valid JSON", **_json("Error")}
    return out


def openapi_document() -> dict[str, Any]:
    """Return the OpenAPI 3.1 description of the participant API."""
    token = {"name": "token", "in": "path", "required": True, "schema": {"type": "string"}}
    slug = {"name": "slug", "in": "path", "required": True, "schema": {"type": "string"}}
    index = {
        "name": "index",
        "in": "path",
        "required": True,
        # The API reads at most nine digits, so say so rather than let clients find out.
        "schema": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    }
    state_fields: dict[str, Any] = {
        "state": {"type": "string", "enum": list(PARTICIPANT_STATES)},
        "next_index": {"type": "integer", "minimum": 0},
        "trial_count": {"type": "integer", "minimum": 1},
        "completion_code": {"type": ["string", "null"]},
        "row": {"type": "integer", "minimum": 0},
        "completion_url": {"type": ["string", "null"]},
    }
    state = {
        "type": "object",
        "required": ["state", "next_index", "trial_count", "completion_code"],
        "properties": state_fields,
    }
    trial = {
        "type": "object",
        "properties": {
            "done": {"type": "boolean"},
            "index": {"type": "integer", "minimum": 0},
            "kind": {"type": "string", "enum": list(KINDS)},
            "clip_id": {"type": "string"},
            "clip_url": {"type": "string"},
            "poster_url": {"type": ["string", "null"]},
            "next_clip_url": {"type": ["string", "null"]},
            "property": {"type": "string", "enum": list(PROPERTIES)},
            # Properties, and for some types "none" or group names (C11, C12).
            "choices": {"type": "array", "items": {"type": "string"}},
            "plausible": {"type": "boolean"},
            "trial_count": {"type": "integer"},
            "duration_s": {"type": "number", "minimum": 0},
            "answerable_in_ms": {"type": "integer", "minimum": 0},
            # Only on an instructed-response (catch) trial: what to answer, in words and as
            # the value itself.
            "catch_instruction": {"type": "string"},
            "catch_expected": {"type": "string"},
        },
    }
    stored = {
        "type": "object",
        "required": ["index", "next_trial"],
        "properties": {
            "index": {"type": "integer"},
            **state_fields,
            # One round trip per trial: the next trial, already served (null after the last).
            "next_trial": {**trial, "type": ["object", "null"]},
        },
    }
    code = {
        "type": "object",
        "required": ["completion_code"],
        "properties": {
            "completion_code": {"type": "string"},
            "completion_url": {"type": ["string", "null"]},
        },
    }
    joined = {
        "type": "object",
        "required": ["token", "row", "trial_count"],
        "properties": {
            "token": {"type": "string"},
            "row": {"type": "integer", "minimum": 0},
            "trial_count": {"type": "integer", "minimum": 1},
        },
    }
    study_info = {
        "type": "object",
        "required": ["slug", "kind", "title", "state", "trial_count", "rows"],
        "properties": {
            "slug": {"type": "string"},
            "kind": {"type": "string", "enum": list(KINDS)},
            "title": {"type": "string"},
            "state": {"type": "string", "enum": ["open", "closed"]},
            "trial_count": {"type": "integer"},
            "rows": {"type": "integer"},
        },
    }

    def body(name: str) -> dict[str, Any]:
        return {"required": True, **_json(name)}

    return {
        "openapi": "3.1.0",
        "info": {"title": "propcomm study platform", "version": "1"},
        "paths": {
            "/api/v1/studies/{slug}": {
                "get": {
                    "operationId": "getStudy",
                    "parameters": [slug],
                    "responses": _responses({"200": ("The study", study_info)}, 404),
                }
            },
            "/api/v1/studies/{slug}/participants": {
                "post": {
                    "operationId": "join",
                    "parameters": [slug],
                    "requestBody": body("Join"),
                    "responses": _responses(
                        {"201": ("Joined", joined), "200": ("Rejoined", joined)},
                        403, 404, 413, 415, 422, 429,
                    ),
                }
            },
            "/api/v1/participants/{token}": {
                "get": {
                    "operationId": "getParticipant",
                    "parameters": [token],
                    "responses": _responses({"200": ("Where the participant is", state)}, 404),
                }
            },
            "/api/v1/participants/{token}/consent": {
                "post": {
                    "operationId": "consent",
                    "parameters": [token],
                    "requestBody": body("Consent"),
                    "responses": _responses(
                        {"200": ("Consent recorded", state)}, 404, 413, 415, 422
                    ),
                }
            },
            "/api/v1/participants/{token}/demographics": {
                "post": {
                    "operationId": "demographics",
                    "parameters": [token],
                    "requestBody": body("Demographics"),
                    "responses": _responses(
                        {"200": ("Demographics recorded", state)}, 404, 409, 413, 415, 422
                    ),
                }
            },
            "/api/v1/participants/{token}/instructions": {
                "post": {
                    "operationId": "instructions",
                    "parameters": [token],
                    "requestBody": body("Instructions"),
                    "responses": _responses(
                        {"200": ("Instructions read; the trials begin", state)},
                        404, 409, 413, 415, 422,
                    ),
                }
            },
            "/api/v1/participants/{token}/trials/next": {
                "get": {
                    "operationId": "nextTrial",
                    "parameters": [token],
                    "responses": _responses({"200": ("The next trial, or done", trial)}, 404, 409),
                }
            },
            "/api/v1/participants/{token}/trials/{index}": {
                "post": {
                    "operationId": "answerTrial",
                    "parameters": [token, index],
                    "requestBody": {
                        "required": True,
                        **_json({"oneOf": [
                            {"$ref": f"#/components/schemas/{_answer_name(kind)}"}
                            for kind in KINDS
                        ]}),
                    },
                    "responses": _responses(
                        {"201": ("Answer stored", stored), "200": ("Same answer again", stored)},
                        404, 409, 413, 415, 422,
                    ),
                }
            },
            "/api/v1/participants/{token}/post": {
                "post": {
                    "operationId": "postStudy",
                    "parameters": [token],
                    "requestBody": body("Post"),
                    "responses": _responses(
                        {"200": ("Finished", code)}, 404, 409, 413, 415, 422
                    ),
                }
            },
        },
        "components": {
            "schemas": {
                "Join": JOIN,
                "Consent": CONSENT,
                "Demographics": DEMOGRAPHICS,
                "Instructions": INSTRUCTIONS,
                **{_answer_name(kind): ANSWERS[kind] for kind in KINDS},
                "Post": POST,
                "Error": _error_schema(),
                "Conflict": _error_schema({
                    "expected_index": {"type": "integer"},
                    "state": {"type": "string", "enum": list(PARTICIPANT_STATES)},
                }),
            }
        },
    }

"""Time checking an answer body: the removed hand-written checker against the msgspec Structs.

study.schemas now builds each trial type's answer as a msgspec Struct from the type's
declared fields and words msgspec's errors as the API's 422 messages. This keeps a frozen
copy of the hand-written JSON-Schema checker it replaced (json.loads + _old_check) as the
baseline, checks that it, study.schemas.validate, a bare msgspec decoder and a pydantic
model built from the same declaration all refuse the same bad bodies, and prints the CPU
per body of each, in one run. Usage:

    .venv/bin/python bench/answer_schemas.py [--rounds 20000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path
from typing import Annotated, Any, Literal

ROOT = Path(__file__).resolve().parent.parent


def _msgspec_type(schema: dict[str, Any]) -> Any:
    """Return the msgspec annotation of one declared field."""
    import msgspec

    bounds = {k: schema[k] for k in ("minimum", "maximum") if k in schema}
    meta = msgspec.Meta(ge=bounds.get("minimum"), le=bounds.get("maximum"))
    kind = schema["type"]
    if kind == "integer":
        return Annotated[int, meta]
    if kind == "number":
        return Annotated[float, meta]
    if kind == "string":
        return Literal[tuple(schema["enum"])] if "enum" in schema else str
    if kind == "array":
        item = _msgspec_type(schema["items"])
        return Annotated[list[item], msgspec.Meta(max_length=schema.get("maxItems"))]  # type: ignore[valid-type]
    raise ValueError(f"no msgspec type for {schema}")


def msgspec_decoder(name: str, schema: dict[str, Any]) -> Any:
    """Return a msgspec decoder of raw JSON bytes into a Struct built from the schema."""
    import msgspec

    fields: list[Any] = []
    for key, field in schema["properties"].items():
        if key in schema.get("required", []):
            fields.append((key, _msgspec_type(field)))
        else:
            fields.append((key, _msgspec_type(field) | None, None))
    # Required fields first, as a Struct's positional order requires.
    fields.sort(key=lambda f: len(f) == 3)
    struct = msgspec.defstruct(name, fields, forbid_unknown_fields=True, kw_only=True)
    return msgspec.json.Decoder(struct)


def pydantic_model(name: str, schema: dict[str, Any]) -> Any:
    """Return a pydantic model built from the schema (unknown fields forbidden)."""
    from pydantic import ConfigDict, Field, create_model

    def annotation(field: dict[str, Any]) -> Any:
        kind = field["type"]
        low, high = field.get("minimum"), field.get("maximum")
        if kind == "integer":
            return Annotated[int, Field(strict=True, ge=low, le=high)]
        if kind == "number":
            return Annotated[float, Field(ge=low, le=high)]
        if kind == "string":
            return Literal[tuple(field["enum"])] if "enum" in field else str
        item = annotation(field["items"])
        return Annotated[list[item], Field(max_length=field.get("maxItems"))]  # type: ignore[valid-type]

    fields: dict[str, Any] = {}
    for key, field in schema["properties"].items():
        required = key in schema.get("required", [])
        fields[key] = (annotation(field), ...) if required else (annotation(field) | None, None)
    return create_model(name, __config__=ConfigDict(extra="forbid"), **fields)


class _OldError(ValueError):
    """A body the old checker refused."""


_OLD_TYPES: dict[str, Any] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: not isinstance(v, bool)
    and (isinstance(v, int) or (isinstance(v, float) and v.is_integer())),
    "number": lambda v: not isinstance(v, bool) and isinstance(v, int | float),
}


def _old_check(schema: dict[str, Any], value: Any) -> None:
    """Check a value as the removed study.schemas._check did (the baseline's cost)."""
    expected = schema.get("type")
    if expected and not _OLD_TYPES[expected](value):
        raise _OldError(f"must be of type {expected}")
    if "enum" in schema and value not in schema["enum"]:
        raise _OldError("not one of the choices")
    if "minimum" in schema and value < schema["minimum"]:
        raise _OldError(f"must be at least {schema['minimum']}")
    if "maximum" in schema and value > schema["maximum"]:
        raise _OldError(f"must be at most {schema['maximum']}")
    if expected == "array":
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            raise _OldError("too many items")
        for item in value:
            _old_check(schema.get("items", {}), item)
    if expected == "object":
        props = schema.get("properties", {})
        for key in value:
            if key not in props and schema.get("additionalProperties") is False:
                raise _OldError(f"{key} is not a field here")
        for key in schema.get("required", []):
            if key not in value:
                raise _OldError(f"{key} is required")
        for key, item in value.items():
            if key in props:
                _old_check(props[key], item)


def _timed(rounds: int, work: Any) -> float:
    """Return the CPU microseconds per call of work()."""
    started = time.process_time()
    for _ in range(rounds):
        work()
    return 1e6 * (time.process_time() - started) / rounds


def main() -> None:
    """Check the four validators agree, then time them on good and bad bodies."""
    import importlib.util

    if importlib.util.find_spec("pydantic") is None:
        # `make bench` runs every script here; pydantic is not a dependency.
        print("answer_schemas: skipped, not installed: pydantic")
        return
    import msgspec

    from study import schemas
    from study.trial_types import TRIAL_EXTRAS, TRIAL_TYPES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20000)
    args = parser.parse_args()
    declared = TRIAL_TYPES["rating"]
    # The JSON Schema the old checker read, assembled from the type's declaration as before.
    schema = {"type": "object", "additionalProperties": False,
              "required": list(declared.required_fields),
              "properties": {**declared.answer_fields, **TRIAL_EXTRAS}}
    struct = schemas.answer_struct("rating")
    decoder = msgspec_decoder("RatingAnswer", schema)
    model = pydantic_model("RatingAnswer", schema)
    good = json.dumps({"rating": 2, "rt_ms": 812, "watched_fraction": 1.0, "replays": 0,
                       "playback_errors": 0}).encode()
    bad = [b'{"rating": 4}', b'{"rt_ms": 5}', b'{"rating": 1, "chosen": "hot"}',
           b'{"rating": "1"}']

    def old(raw: bytes) -> Any:
        value = json.loads(raw)
        _old_check(schema, value)
        return value

    def new(raw: bytes) -> Any:
        return schemas.validate(struct, raw)

    validators = (
        ("old: json + hand checker", old, _OldError),
        ("new: study.schemas (msgspec)", new, schemas.SchemaError),
        ("bare msgspec decode", decoder.decode, msgspec.ValidationError),
        ("pydantic model", model.model_validate_json, ValueError),
    )
    if old(good) != new(good):
        raise SystemExit(f"old and new read the good body differently: {new(good)}")
    for raw in bad:
        outcomes = []
        for _label, check, error in validators:
            try:
                check(raw)
                outcomes.append("accepted")
            except error as exc:
                outcomes.append(str(exc).splitlines()[0][:40])
        print(f"{raw.decode():32} -> " + " | ".join(outcomes))
        if "accepted" in outcomes:
            raise SystemExit(f"a validator accepted {raw!r}")
    print(f"{'validator':30} {'good body us':>13} {'bad body us':>12}")
    for label, check, error in validators:
        def refuse(check: Any = check, error: Any = error) -> None:
            with contextlib.suppress(error):
                check(bad[0])

        print(f"{label:30} {_timed(args.rounds, lambda c=check: c(good)):13.2f} "
              f"{_timed(args.rounds, refuse):12.2f}")


if __name__ == "__main__":
    main()

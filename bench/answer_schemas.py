"""Time decoding and validating an answer body three ways, built from one declaration.

The trial types declare their answer fields as JSON Schema (study.trial_types); this
builds a msgspec Struct and a pydantic model from those declarations without editing the
type modules, checks that all three accept and refuse the same bodies, and prints the
CPU per body of each beside the API's present checker (json.loads + study.schemas), in
one run. Usage:

    .venv/bin/python bench/answer_schemas.py [--rounds 20000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

ROOT = Path(__file__).resolve().parent.parent
# Run as a script, this folder comes first on sys.path; its planner.py shadows the package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]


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


def _timed(rounds: int, work: Any) -> float:
    """Return the CPU microseconds per call of work()."""
    started = time.process_time()
    for _ in range(rounds):
        work()
    return 1e6 * (time.process_time() - started) / rounds


def main() -> None:
    """Check the three validators agree, then time them on good and bad bodies."""
    import importlib.util

    missing = [m for m in ("msgspec", "pydantic") if importlib.util.find_spec(m) is None]
    if missing:
        # `make bench` runs every script here; these two are not dependencies (yet).
        print(f"answer_schemas: skipped, not installed: {', '.join(missing)}")
        return
    import msgspec

    from study import schemas

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20000)
    args = parser.parse_args()
    schema = schemas.ANSWERS["rating"]
    decoder = msgspec_decoder("RatingAnswer", schema)
    model = pydantic_model("RatingAnswer", schema)
    good = json.dumps({"rating": 2, "rt_ms": 812, "watched_fraction": 1.0, "replays": 0,
                       "playback_errors": 0}).encode()
    bad = [b'{"rating": 4}', b'{"rt_ms": 5}', b'{"rating": 1, "chosen": "hot"}',
           b'{"rating": "1"}']

    def present(raw: bytes) -> Any:
        return schemas.validate(schema, json.loads(raw))

    for raw in bad:
        outcomes = []
        for check, error in ((present, schemas.SchemaError),
                             (decoder.decode, msgspec.ValidationError),
                             (model.model_validate_json, ValueError)):
            try:
                check(raw)
                outcomes.append("accepted")
            except error as exc:
                outcomes.append(str(exc).splitlines()[0][:60])
        print(f"{raw.decode():34} -> " + " | ".join(outcomes))
        if "accepted" in outcomes:
            raise SystemExit(f"a validator accepted {raw!r}")
    print(f"{'validator':28} {'good body us':>13} {'bad body us':>12}")
    for label, check, error in (
        ("json + study.schemas", present, schemas.SchemaError),
        ("msgspec Struct", decoder.decode, msgspec.ValidationError),
        ("pydantic model", model.model_validate_json, ValueError),
    ):
        def refuse(check: Any = check, error: Any = error) -> None:
            with contextlib.suppress(error):
                check(bad[0])

        print(f"{label:28} {_timed(args.rounds, lambda c=check: c(good)):13.2f} "
              f"{_timed(args.rounds, refuse):12.2f}")


if __name__ == "__main__":
    main()

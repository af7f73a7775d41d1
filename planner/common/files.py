"""One reader and writer for the project's versioned JSON files, and name hints."""

from __future__ import annotations

import difflib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def sha256_file(path: Path | str) -> str:
    """Return a file's sha256 as hex."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


class FileFormatError(ValueError):
    """A versioned file is unreadable, or of another kind or schema version."""


def did_you_mean(name: str, valid: Iterable[str], *, list_valid: bool = True) -> str:
    """Return a hint naming the closest valid names (and all of them when asked)."""
    names = sorted(set(valid))
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    return f"{hint} Valid: {', '.join(names)}." if list_valid else hint


def atomic_write_bytes(path: Path | str, data: bytes, *, mode: int | None = None) -> Path:
    """Write `data` to `path` so a reader sees the old file or the new one, never half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        # mkstemp creates 0600; follow the umask like an ordinary file unless told.
        if mode is None:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: Path | str, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_json(path: Path | str, data: Any) -> Path:
    """Write JSON atomically (indented, UTF-8 without escapes, newline at the end)."""
    return atomic_write_text(path, json.dumps(data, indent=2, ensure_ascii=False) + "\n")


def check_header(data: Any, kind: str, schema_version: int, source: str) -> dict[str, Any]:
    """Return `data` if it is an object of this kind and schema version; else raise."""
    if not isinstance(data, dict):
        raise FileFormatError(f"{source}: expected a JSON object, got {type(data).__name__}")
    if data.get("kind") != kind:
        raise FileFormatError(f"{source}: kind must be {kind!r}, got {data.get('kind')!r}")
    if data.get("schema_version") != schema_version:
        raise FileFormatError(
            f"{source}: schema_version {data.get('schema_version')!r} is not supported "
            f"(this propcomm reads {schema_version})"
        )
    return data


def read_json(path: Path | str, kind: str | None = None,
              schema_version: int | None = None) -> Any:
    """Read a JSON file; with `kind`, also check its kind and schema version."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileFormatError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise FileFormatError(f"{path}: not readable JSON ({exc})") from exc
    if kind is not None:
        check_header(data, kind, schema_version if schema_version is not None else 1, str(path))
    return data

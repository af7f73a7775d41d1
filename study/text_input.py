"""Text a client sends that no page, export or database should hold: control characters.

Bodies are checked field by field (study.schemas: free text refuses them, naming the
field). Paths are checked here, once for every route: a token, slug, key or clip name
never holds a control character, and PostgreSQL cannot even compare a NUL, so such a
path is answered 404 before any handler looks it up.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from study.schemas import CONTROL_CHARACTERS

_CONTROL = re.compile(f"[{CONTROL_CHARACTERS}]")


def has_control_character(text: str) -> bool:
    """Tell whether a text holds a control character free text may not hold."""
    return _CONTROL.search(text) is not None


class NoControlPaths:
    """WSGI middleware answering 404 to a request whose path holds a control character."""

    def __init__(self, app: Callable[..., Iterable[bytes]], config: Mapping[str, Any],
                 headers: Callable[[Mapping[str, Any], bool], list[tuple[str, str]]]) -> None:
        self.app, self.config, self.headers = app, config, headers

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]
                 ) -> Iterable[bytes]:
        """Refuse the request with 404 if its path holds a control character, else pass it on."""
        # WSGI hands the path's bytes over as latin-1; as UTF-8 a byte such as 0x81 is
        # part of a letter (あ), not a C1 control.
        path = environ.get("PATH_INFO", "").encode("latin-1", "replace").decode(
            "utf-8", "replace")
        if not has_control_character(path):
            return self.app(environ, start_response)
        body = json.dumps({"error": "no such page: the address holds a control character",
                           "field": "path"}).encode()
        secure = environ.get("wsgi.url_scheme") == "https"
        start_response("404 NOT FOUND", [
            ("Content-Type", "application/json"), ("Content-Length", str(len(body))),
            *self.headers(self.config, secure)])
        return [body]

"""The request bench's participant client, frozen: it walks the v1 API of any tree it measures.

bench/study_requests.py loads this file by path into an interpreter whose study package
comes from a baseline commit, so it needs only the standard library and it speaks every
version of the participant API the bench compares: a state after the demographics of
"instructions" (later trees) or "trials" (earlier ones), and an answer's reply with the
next trial under `next_trial` (later trees) or without it (earlier ones, which need
`GET trials/next` for every trial). The walker of analysis.bots follows the current API
only; this file stays as it is so the baseline's figures stay comparable.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

API = "/api/v1"
#: Give up on a trial refused for timing this many times in a row.
MAX_RETRIES = 20


@dataclass(frozen=True)
class Call:
    """One request: which step it is (the bench's figures are per step), and what to send."""

    step: str
    method: str
    path: str
    body: Any = None


Send = Callable[[Call], tuple[int, Any]]


def flask_transport(client: Any) -> Send:
    """Return a sender over a Flask test client: (status, decoded JSON body or None)."""

    def send(call: Call) -> tuple[int, Any]:
        data = None if call.body is None else json.dumps(call.body)
        reply = client.open(call.path, method=call.method, data=data,
                            content_type="application/json" if data is not None else None)
        return reply.status_code, reply.get_json(silent=True)

    return send


class SessionFailed(RuntimeError):
    """The server refused a step of the walk; the message names the step and the reply."""


def _ok(step: str, reply: tuple[int, Any], allowed: tuple[int, ...] = (200, 201)) -> Any:
    """Return a reply's body, or raise SessionFailed if its status is not allowed."""
    status, body = reply
    if status not in allowed:
        raise SessionFailed(f"{step}: {status} {body}")
    return body


def _answer(send: Send, base: str, trial: dict[str, Any], rating: int) -> dict[str, Any]:
    """Answer one trial, waiting out a timing refusal; return the reply body."""
    call = Call("answer", "POST", f"{base}/trials/{trial['index']}",
                {"rating": rating, "rt_ms": 900})
    for _ in range(MAX_RETRIES):
        status, body = send(call)
        if status in (200, 201):
            return dict(body)
        if status != 409 or body.get("field") != "timing":
            raise SessionFailed(f"answer: {status} {body}")
        time.sleep(int(body.get("retry_after_ms", 100)) / 1000)
    raise SessionFailed(f"answer: still too early after {MAX_RETRIES} tries")


def walk(send: Send, slug: str, number: int) -> int:
    """Walk one participant through a whole rating session; return the answers stored."""
    joined = _ok("join", send(Call("join", "POST", f"{API}/studies/{slug}/participants",
                                   {"external_id": f"bench-{number}"})))
    base = f"{API}/participants/{joined['token']}"
    _ok("consent", send(Call("consent", "POST", f"{base}/consent", {"agree": True})))
    state = _ok("demographics", send(Call("demographics", "POST", f"{base}/demographics",
                                          {"age": 30, "gender": "female"})))
    if state.get("state") == "instructions":
        _ok("instructions", send(Call("instructions", "POST", f"{base}/instructions", {})))
    answered = 0
    trial = _ok("next", send(Call("next", "GET", f"{base}/trials/next")))
    while not trial.get("done"):
        reply = _answer(send, base, trial, rating=1)
        answered += 1
        if "next_trial" in reply:
            trial = reply["next_trial"] or {"done": True}
        else:
            trial = _ok("next", send(Call("next", "GET", f"{base}/trials/next")))
    _ok("post", send(Call("post", "POST", f"{base}/post", {"comments": "bench"})))
    return answered

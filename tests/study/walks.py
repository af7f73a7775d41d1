"""Session walks of the study tests, all through analysis.bots' Walker."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from analysis.bots import API, Transport, Walker, flask_transport, run


@dataclass(frozen=True)
class Person:
    """A participant who answers alike every time: set demographics, answers and comments."""

    age: int = 30
    gender: str = "female"
    rating: int = 1
    comments: str = ""
    closing: Sequence[str] = ()

    def demographics(self) -> dict[str, Any]:
        """Return the demographics body."""
        return {"age": self.age, "gender": self.gender}

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        """Return the set rating, or the first choice a choosing trial offers."""
        if trial["kind"] == "rating":
            return {"rating": self.rating}
        return {"chosen": trial["choices"][0]}

    def post(self) -> dict[str, Any]:
        """Return the post-study body: the comments and the closing answers."""
        return {"comments": self.comments, "answers": list(self.closing)}


def walk(client: Any, slug: str = "", person: Person | None = None, until: str = "done",
         token: str = "", transport: Transport | None = None, answers: int | None = None,
         **join: Any) -> Walker:
    """Walk a new participant (or `token`'s) to `until`, after `answers` answers at most."""
    send = transport or flask_transport(client)
    walker = Walker(slug, person or Person(), simulated=False, token=token,
                    external_id=join.pop("external_id", None), max_answers=answers)
    if join:
        # The Walker's join sends only an external id; any other field (a language) is
        # joined with here, and the walk goes on from that token.
        reply = client.post(f"{API}/studies/{slug}/participants",
                            json={**join, **({"external_id": walker.external_id}
                                             if walker.external_id else {})})
        assert reply.status_code == 201, reply.get_json()
        walker.token = reply.get_json()["token"]
        walker.trial_count = reply.get_json()["trial_count"]
    run(walker, send, until=until)
    assert walker.refusals == [], walker.refusals
    if answers is not None:
        assert len(walker.acked) == answers, walker.acked
    elif until == "done":
        assert walker.finished, walker.state
    return walker


def to_post_step(client: Any, slug: str, person: Person | None = None, **join: Any) -> Walker:
    """Answer every trial of a new participant and stop before the post-study step."""
    joined = walk(client, slug, person, until="joined", **join)
    walker = walk(client, slug, person, token=joined.token, answers=joined.trial_count)
    assert client.get(walker.base).get_json()["state"] == "post"
    return walker

"""The one client that walks a study session over the HTTP API v1.

A `Walker` is one participant: join (with a bot credential, when it has one) -> consent
-> demographics -> instructions -> trials -> post-study. The walk is written once, as a
generator of `Call`s and `Wait`s that a driver sends over a transport (`run` over httpx
or Flask's test client, `arun` over an asyncio httpx client), so the bots, the tests,
the benchmarks and the loop all share it. What each kind of trial is answered with (a
catch trial's instructed answer, a changed or an invalid one) comes from its trial type
(study.trial_types). Requests that must fail are declared as data (`MustFail`, as oTree's
SubmissionMustFail): sent at their step, checked to be refused as declared, and checked
to have stored nothing, by the participant's state and by reading the answers back.
"""

from __future__ import annotations

import asyncio
import time
import zlib
from collections.abc import Callable, Collection, Generator, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import httpx
import numpy as np

from study.trial_types import ANSWER_COLUMNS, answer_columns, trial_type

if TYPE_CHECKING:
    from planner.utilities import UtilityTable

API = "/api/v1"
#: Give up on a step refused for rate or timing this many times in a row.
_MAX_RETRIES = 20
#: What each pre-trial state of a participant posts to move on (path suffix).
_PRE_TRIAL_STEPS = ("consent", "demographics", "instructions")
#: Where a walk may stop: after joining, after a pre-trial step, before the first trial
#: ("ready"), or at the end.
UNTIL = ("joined", *_PRE_TRIAL_STEPS, "ready", "done")
#: Where a must-fail request is sent: just before a pre-trial step's own request, just
#: before a trial's answer ("answer"), just after it is acknowledged ("answered"), or
#: just before the post-study answers ("post").
MUST_FAIL_STEPS = (*_PRE_TRIAL_STEPS, "answer", "answered", "post")


class BotError(RuntimeError):
    """The study refused a simulated participant; the message has the server's reply."""


#: The join header carrying a bot credential (study.participant.credentials.HEADER).
BOT_CREDENTIAL_HEADER = "X-Propcomm-Bot-Credential"


@dataclass(frozen=True)
class Call:
    """One request of a walk: which step it is, and what to send."""

    step: str
    method: str
    path: str
    body: Any = None
    headers: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Wait:
    """A pause the walk asks for (watching a clip, a rate limit, thinking)."""

    seconds: float
    reason: str


@dataclass(frozen=True)
class Reply:
    """What came back for a call; status 0 means no reply arrived (`error` says why)."""

    status: int
    body: Any = None
    headers: Mapping[str, str] = field(default_factory=dict)
    elapsed_ms: float = 0.0
    error: str | None = None

    @property
    def lost(self) -> bool:
        """Return whether the reply never arrived (connection refused, reset, timed out)."""
        return self.status == 0

    def field(self, name: str, default: Any = None) -> Any:
        """Return a field of a JSON object body, else `default`."""
        return self.body.get(name, default) if isinstance(self.body, dict) else default

    def text(self) -> str:
        """Return the body (or the transport error) for a message."""
        return self.error or str(self.body)


@dataclass(frozen=True)
class Refusal:
    """A step the server refused (or never answered) that the walk did not expect."""

    step: str
    status: int
    detail: str

    def __str__(self) -> str:
        return f"{self.step} {self.status} {self.detail}"


class Answers(Protocol):
    """What a participant says at each step that asks something."""

    def demographics(self) -> dict[str, Any]:
        """Return the demographics body."""

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        """Return the answer body to one (ordinary) trial."""

    def post(self) -> dict[str, Any]:
        """Return the post-study body."""


@dataclass(frozen=True)
class Attempt:
    """Where a must-fail request is sent from: the participant, and the step's own request."""

    token: str
    #: The step's own path and body (at "answered": the answer just acknowledged).
    path: str
    body: Any
    #: At the answer steps: the trial and its index.
    trial: Mapping[str, Any] | None = None
    index: int | None = None


#: What a must-fail field is given as: a value, or a function of the Attempt.
Given = Callable[[Attempt], Any]


@dataclass(frozen=True)
class MustFail:
    """A request the server must refuse, declared as data (as oTree's SubmissionMustFail).

    It is sent once per walk, at the first `step` (MUST_FAIL_STEPS) where `applies`
    holds: `body` and `path` are values or functions of the Attempt (by default the
    step's own). The server must answer `status`, naming `field` when one is declared;
    then the participant must stand where it stood, and what the server stored (read
    back through the walker's `readback`) must be exactly the answers acknowledged.
    """

    name: str
    step: str
    status: int
    body: Any | Given = None
    field: str | Given | None = None
    path: str | Given | None = None
    applies: Callable[[Attempt], bool] | None = None

    def __post_init__(self) -> None:
        if self.step not in MUST_FAIL_STEPS:
            raise ValueError(f"must-fail {self.name!r}: step must be one of "
                             f"{', '.join(MUST_FAIL_STEPS)}, got {self.step!r}")

    def given(self, value: Any, attempt: Attempt, default: Any) -> Any:
        """Return a declared value for this attempt (the step's own when none is declared)."""
        if value is None:
            return default
        return value(attempt) if callable(value) else value


def _wrong(token: str) -> str:
    """Return a token that differs from `token` in its last character."""
    return token[:-1] + ("A" if token[-1:] != "A" else "B")


def _kind(attempt: Attempt) -> str:
    """Return the trial type's name of an answer step's trial."""
    return str((attempt.trial or {}).get("kind"))


def _changed(attempt: Attempt) -> dict[str, Any]:
    """Return the acknowledged answer changed, as its trial type changes it."""
    return trial_type(_kind(attempt)).changed_answer(attempt.body, attempt.trial or {})


def _invalid(attempt: Attempt) -> dict[str, Any]:
    """Return the answer with the fields its trial type declares invalid."""
    fields, _name = trial_type(_kind(attempt)).invalid_answer(attempt.trial or {})
    return {**attempt.body, **fields}


def _invalid_field(attempt: Attempt) -> str:
    """Return the field the server must name when refusing the invalid answer."""
    return trial_type(_kind(attempt)).invalid_answer(attempt.trial or {})[1]


def _next_with_wrong_token(attempt: Attempt) -> str:
    """Return the next trial's answer path under a token one character off."""
    return f"{API}/participants/{_wrong(attempt.token)}/trials/{(attempt.index or 0) + 1}"


#: The must-fail requests the bots and the loop know by name (`--must-fail`).
MUST_FAIL: dict[str, MustFail] = {m.name: m for m in (
    # Before the clip can have ended: refused, naming the viewing rule.
    MustFail("early", "answer", 409, field="timing",
             applies=lambda a: int((a.trial or {}).get("answerable_in_ms") or 0) > 0),
    MustFail("invalid", "answer", 422, body=_invalid, field=_invalid_field),
    # A different answer to a trial already answered.
    MustFail("replay", "answered", 409, body=_changed),
    MustFail("wrong-token", "answered", 404, path=_next_with_wrong_token),
    MustFail("no-consent", "consent", 422, body={"agree": False}, field="agree"),
    MustFail("underage", "demographics", 422, body={"age": 17, "gender": "female"},
             field="age"),
)}


def _must_fail_of(declared: Collection[str | MustFail]) -> tuple[MustFail, ...]:
    """Return must-fail declarations, looking names up in MUST_FAIL."""
    unknown = sorted(str(d) for d in declared if isinstance(d, str) and d not in MUST_FAIL)
    if unknown:
        raise ValueError(f"unknown must-fail step(s) {unknown}; known: {', '.join(MUST_FAIL)}")
    return tuple(MUST_FAIL[d] if isinstance(d, str) else d for d in declared)


#: Reads back what the server stored for a participant token: {trial index: answer
#: columns} (`database_readback` reads the study database).
Readback = Callable[[str], Mapping[int, Mapping[str, Any]]]


@dataclass
class Walker:
    """One participant's walk through a session, and what the server acknowledged."""

    slug: str
    answers: Answers
    number: int = 0
    external_id: str | None = None
    simulated: bool = True
    headers: Mapping[str, str] = field(default_factory=dict)
    #: The bot credential (`propcomm bots` issues one) the join sends so the server marks
    #: this participant simulated; without one a simulated walker joins unflagged.
    bot_credential: str | None = None
    #: Seconds a trial takes at least (thinking, or a load test's pace); watching the clip
    #: to its end (`answerable_in_ms`) is always waited for.
    pace_s: Callable[[], float] | float = 0.0
    #: Requests the server must refuse: MustFail declarations, or names in MUST_FAIL.
    must_fail: Collection[str | MustFail] = ()
    #: How to read back the stored answers, so a refused request is checked to have
    #: stored nothing; without it only the participant's state is checked.
    readback: Readback | None = None
    stop: Callable[[], bool] | None = None
    max_answers: int | None = None
    token: str = ""
    trial_count: int = 0
    state: str = ""
    acked: dict[int, dict[str, Any]] = field(default_factory=dict)
    #: The trial type of each acknowledged answer.
    kinds: dict[int, str] = field(default_factory=dict)
    in_flight: dict[int, dict[str, Any]] = field(default_factory=dict)
    finished: bool = False
    completion_code: str | None = None
    refusals: list[Refusal] = field(default_factory=list)
    checks: dict[str, str] = field(default_factory=dict)
    timings: dict[str, list[float]] = field(default_factory=dict)
    requests: int = 0
    #: Whether the server marks this participant as it is: a simulated walker joined with
    #: a bot credential, or a walker standing for a person (run_bots counts the others).
    flagged: bool = True
    #: Whether the join created the participant (201), not found a known one (200).
    created: bool | None = None
    #: Why the last walk stopped without a reply (server gone, timed out), else None.
    interrupted: str | None = None
    #: The next trial the last answer's reply carried, and when it arrived (monotonic).
    handed: tuple[dict[str, Any], float] | None = None

    def __post_init__(self) -> None:
        self.must_fail = _must_fail_of(self.must_fail)

    @property
    def base(self) -> str:
        """Return the participant's API path."""
        return f"{API}/participants/{self.token}"

    # --- the walk -----------------------------------------------------------------------

    def steps(self, until: str = "done") -> Generator[Call | Wait, Reply | None, None]:
        """Walk the session to `until`: a step of UNTIL (stop once it is passed) or "done"."""
        if until not in UNTIL:
            raise ValueError(f"until must be one of {', '.join(UNTIL)}, got {until!r}")
        self.interrupted = None
        if not self.token and not (yield from self._join()):
            return
        if until == "joined":
            return
        state = yield from self._call(Call("state", "GET", self.base))
        if state is None:
            return
        self.state = str(state.field("state", ""))
        while self.state in _PRE_TRIAL_STEPS:
            step = self.state
            reply = yield from self._pre_trial(step)
            if reply is None:
                return
            self.state = str(reply.field("state", ""))
            if until == step:
                return
        if until != "done" or self.state == "":
            return
        if self.state == "trials" and not (yield from self._trials()):
            return
        yield from self._post()

    def _pre_trial(self, state: str) -> Generator[Call | Wait, Reply | None, Reply | None]:
        """Post the body that moves the participant past one pre-trial step."""
        fixed: dict[str, dict[str, Any]] = {"consent": {"agree": True}, "instructions": {}}
        body = fixed[state] if state in fixed else self.answers.demographics()
        path = f"{self.base}/{state}"
        if not (yield from self._refused_at(state, Attempt(self.token, path, body))):
            return None
        return (yield from self._call(Call(state, "POST", path, body)))

    def _join(self) -> Generator[Call | Wait, Reply | None, bool]:
        """Join the study; return whether it worked."""
        # The external id doubles as the recruiter session id: the proof that lets a rerun
        # with the same seed resume its earlier sessions instead of being refused (409).
        body: dict[str, Any] = ({"external_id": self.external_id, "session_id": self.external_id}
                                if self.external_id else {})
        headers = ({BOT_CREDENTIAL_HEADER: self.bot_credential}
                   if self.simulated and self.bot_credential else {})
        self.flagged = bool(headers) or not self.simulated
        path = f"{API}/studies/{self.slug}/participants"
        reply = yield from self._call(Call("join", "POST", path, body, headers=headers))
        if reply is None:
            return False
        self.created = reply.status == 201
        self.token = str(reply.field("token"))
        self.trial_count = int(reply.field("trial_count", 0))
        return True

    def _shown(self) -> Generator[Call | Wait, Reply | None, tuple[dict[str, Any], float] | None]:
        """Return the next trial and when it was served: handed by the last answer, or GET."""
        handed, self.handed = self.handed, None
        if handed is not None:
            return handed
        shown = yield from self._call(Call("next", "GET", f"{self.base}/trials/next"))
        return None if shown is None else (shown.body, time.monotonic())

    def _body(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        """Return the answer to a trial: the participant's, or what a catch trial instructs."""
        body = self.answers.answer(trial)
        instructed = trial_type(str(trial.get("kind"))).instructed(trial)
        # A catch trial: give the instructed answer, watched and timed as any other.
        return body if instructed is None else {**body, **instructed}

    def _trials(self) -> Generator[Call | Wait, Reply | None, bool]:
        """Answer trials until none is left; return whether the walk may go on."""
        self.handed = None
        while True:
            if self.stop is not None and self.stop():
                return False
            if self.max_answers is not None and len(self.acked) >= self.max_answers:
                return False
            shown = yield from self._shown()
            if shown is None:
                return False
            trial, served = shown
            if trial.get("done"):
                return True
            index = int(trial["index"])
            body = self._body(trial)
            path = f"{self.base}/trials/{index}"
            attempt = Attempt(self.token, path, body, trial, index)
            if not (yield from self._refused_at("answer", attempt)):
                return False
            viewing = max(0, int(trial.get("answerable_in_ms") or 0)) / 1000
            pace = self.pace_s() if callable(self.pace_s) else float(self.pace_s)
            left = max(viewing, pace) - (time.monotonic() - served)
            if left > 0:
                yield Wait(left, "watch the clip" if viewing >= pace else "pace")
            if not (yield from self._answer(index, body, str(trial.get("kind")))):
                return False
            if not (yield from self._refused_at("answered", attempt)):
                return False

    def _answer(self, index: int, body: dict[str, Any], kind: str,
                ) -> Generator[Call | Wait, Reply | None, bool]:
        """Submit one answer, waiting out a timing refusal; record what was acknowledged."""
        call = Call("answer", "POST", f"{self.base}/trials/{index}", body)
        for _ in range(_MAX_RETRIES):
            reply = yield from self._call(call, ok=(200, 201, 409))
            if reply is None:
                if self.interrupted:
                    # No reply: the answer may or may not be stored.
                    self.in_flight[index] = body
                return False
            if reply.status != 409:
                self.acked[index], self.kinds[index] = body, kind
                self._take_next(reply)
                return True
            if reply.field("field") != "timing":
                self._refuse("answer", reply)
                return False
            # Answered before the server's clock saw the clip end (409 "timing"): nothing
            # was stored, so wait as it says and send the same answer again.
            yield Wait(int(reply.field("retry_after_ms", 100)) / 1000, "viewing rule")
        self._refuse("answer", Reply(409, f"still too early after {_MAX_RETRIES} tries"))
        return False

    def _take_next(self, reply: Reply) -> None:
        """Keep the next trial an answer's reply carries, so no GET trials/next is needed."""
        if "next_trial" not in (reply.body if isinstance(reply.body, dict) else {}):
            return  # nothing handed: the walk asks with GET trials/next
        handed = reply.field("next_trial")
        # None: that was the last trial; the session moves on to its post-study step.
        self.handed = (handed if handed is not None else {"done": True}, time.monotonic())

    def _post(self) -> Generator[Call | Wait, Reply | None, None]:
        """Answer the post-study questions (once) and keep the completion code."""
        if self.state != "done":
            body = self.answers.post()
            path = f"{self.base}/post"
            if not (yield from self._refused_at("post", Attempt(self.token, path, body))):
                return
            reply = yield from self._call(Call("post", "POST", path, body))
            if reply is None:
                return
            self.completion_code = reply.field("completion_code")
        else:
            state = yield from self._call(Call("state", "GET", self.base))
            if state is None:
                return
            self.completion_code = state.field("completion_code")
        self.state = "done"
        self.finished = True

    # --- requests that must fail ----------------------------------------------------------

    def _refused_at(self, step: str, attempt: Attempt
                    ) -> Generator[Call | Wait, Reply | None, bool]:
        """Send the must-fail requests due at this step; return whether all were refused."""
        for declared in self.must_fail:
            assert isinstance(declared, MustFail)
            if declared.step != step or declared.name in self.checks:
                continue
            if declared.applies is not None and not declared.applies(attempt):
                continue
            if not (yield from self._must_fail(declared, attempt)):
                return False
        return True

    def _must_fail(self, declared: MustFail, attempt: Attempt
                   ) -> Generator[Call | Wait, Reply | None, bool]:
        """Send one request the server must refuse; check it did and that nothing moved."""
        step = f"must-fail {declared.name}"
        call = Call(step, "POST", declared.given(declared.path, attempt, attempt.path),
                    declared.given(declared.body, attempt, attempt.body))
        reply = yield from self._send(call)
        if reply.lost:
            self.interrupted = reply.error
            return False
        wanted = declared.given(declared.field, attempt, None)
        if reply.status != declared.status or (wanted and reply.field("field") != wanted):
            named = f" naming field {wanted!r}" if wanted else ""
            self._refuse(step, reply, f"must fail with {declared.status}{named}: {reply.text()}")
            return False
        state = yield from self._call(Call("state", "GET", self.base))
        if state is None:
            return False
        moved = self._moved(declared.step, attempt, state)
        if moved is None:
            moved = self._stored_otherwise()
        if moved is not None:
            self._refuse(step, state, f"a refused {declared.name} {moved}")
            return False
        read = "answers read back" if self.readback else "state"
        self.checks[declared.name] = f"refused with {reply.status}, nothing stored ({read})"
        return True

    def _moved(self, step: str, attempt: Attempt, state: Reply) -> str | None:
        """Say how the participant moved from where the step left it, else None."""
        if step in _PRE_TRIAL_STEPS or step == "post":
            if state.field("state") != step:
                return f"moved the participant to step {state.field('state')!r}, not {step!r}"
            return None
        expected = (attempt.index or 0) + (1 if step == "answered" else 0)
        if state.field("next_index") != expected:
            return f"moved the participant to {state.field('next_index')}, not {expected}"
        return None

    def _stored_otherwise(self) -> str | None:
        """Say how the stored answers differ from the acknowledged ones, else None."""
        if self.readback is None:
            return None
        stored = {int(i): {c: row.get(c) for c in ANSWER_COLUMNS}
                  for i, row in self.readback(self.token).items()}
        sent = {i: answer_columns(self.kinds[i], body) for i, body in self.acked.items()}
        if stored == sent:
            return None
        extra = sorted(set(stored) - set(sent))
        changed = sorted(i for i in set(stored) & set(sent) if stored[i] != sent[i])
        return f"left answers stored that were never acknowledged: {extra}, changed: {changed}"

    # --- sending --------------------------------------------------------------------------

    def _send(self, call: Call) -> Generator[Call | Wait, Reply | None, Reply]:
        """Send one call as it is and return the reply."""
        if self.headers:
            call = Call(call.step, call.method, call.path, call.body,
                        {**self.headers, **call.headers})
        reply = yield call
        assert reply is not None, "the driver must send a Reply for every Call"
        self.requests += 1
        self.timings.setdefault(call.step, []).append(reply.elapsed_ms)
        return reply

    def _call(self, call: Call, ok: Collection[int] = (200, 201),
              ) -> Generator[Call | Wait, Reply | None, Reply | None]:
        """Send a call, waiting out rate limits; return the reply, or None if refused."""
        for _ in range(_MAX_RETRIES):
            reply = yield from self._send(call)
            if reply.lost:
                self.interrupted = reply.error
                return None
            if reply.status == 429:
                retry = reply.headers.get("Retry-After") or reply.headers.get("retry-after")
                yield Wait(float(retry or 1), "rate limit")
                continue
            if reply.status in ok:
                return reply
            self._refuse(call.step, reply)
            return None
        self._refuse(call.step, Reply(429, f"still rate limited after {_MAX_RETRIES} tries"))
        return None

    def _refuse(self, step: str, reply: Reply, detail: str | None = None) -> None:
        """Record an unexpected refusal (or a lost reply)."""
        self.refusals.append(Refusal(step, reply.status, detail or reply.text()))


# --- drivers ------------------------------------------------------------------------------

Transport = Callable[[Call], Reply]


def httpx_transport(client: httpx.Client) -> Transport:
    """Return a transport over a (thread-local) httpx client."""

    def send(call: Call) -> Reply:
        started = time.perf_counter()
        try:
            response = client.request(call.method, call.path, json=call.body,
                                      headers=dict(call.headers))
        except httpx.TransportError as exc:
            return Reply(0, error=f"{type(exc).__name__}: {exc}")
        return _reply(response.status_code, response.content, response.headers, started)

    return send


def flask_transport(client: Any) -> Transport:
    """Return a transport over a Flask test client (no network)."""

    def send(call: Call) -> Reply:
        started = time.perf_counter()
        response = client.open(call.path, method=call.method, json=call.body,
                               headers=dict(call.headers))
        return _reply(response.status_code, response.get_data(), response.headers, started)

    return send


def _reply(status: int, content: bytes, headers: Mapping[str, str], started: float) -> Reply:
    """Build a Reply, decoding a JSON body when there is one."""
    import json

    elapsed = (time.perf_counter() - started) * 1000
    try:
        body = json.loads(content) if content else None
    except ValueError:
        body = content.decode("utf-8", "replace")
    return Reply(status, body, dict(headers), elapsed)


def run(walker: Walker, transport: Transport, until: str = "done",
        sleep: Callable[[float], None] = time.sleep) -> Walker:
    """Walk a participant over a blocking transport; return it with what happened."""
    walk = walker.steps(until)
    try:
        item = next(walk)
        while True:
            if isinstance(item, Wait):
                sleep(item.seconds)
                item = walk.send(None)
            else:
                item = walk.send(transport(item))
    except StopIteration:
        pass
    return walker


async def arun(walker: Walker, client: httpx.AsyncClient, until: str = "done") -> Walker:
    """Walk a participant over an asyncio httpx client; return it with what happened."""
    walk = walker.steps(until)
    try:
        item = next(walk)
        while True:
            if isinstance(item, Wait):
                await asyncio.sleep(item.seconds)
                item = walk.send(None)
                continue
            started = time.perf_counter()
            try:
                response = await client.request(item.method, item.path, json=item.body,
                                                headers=dict(item.headers))
            except httpx.TransportError as exc:
                reply = Reply(0, error=f"{type(exc).__name__}: {exc}")
            else:
                reply = _reply(response.status_code, response.content, response.headers,
                               started)
            item = walk.send(reply)
    except StopIteration:
        pass
    return walker


# --- simulated participants with a response model ------------------------------------------

@dataclass(frozen=True)
class BotSummary:
    """What a run of simulated participants did."""

    participants: int
    answers: int
    completion_codes: tuple[str, ...]
    unknown_utilities: tuple[str, ...] = field(default_factory=tuple)
    checks: tuple[str, ...] = field(default_factory=tuple)
    unflagged: int = 0
    #: Participants whose join found the session an earlier run (same seed) had started.
    resumed: int = 0

    def message(self) -> str:
        """Return one line for the CLI."""
        text = f"{self.participants} simulated participants gave {self.answers} answers"
        if self.resumed:
            text += (f" ({self.resumed} of them resumed the sessions an earlier run with the "
                     "same seed had started, so only their remaining answers count)")
        if self.unknown_utilities:
            text += (f"; {len(self.unknown_utilities)} clips had no true utility and were "
                     "rated as neutral (0)")
        if self.checks:
            text += f"; refused as they must be: {', '.join(self.checks)}"
        if self.unflagged:
            text += (f"; {self.unflagged} of them joined UNFLAGGED, as people (no bot "
                     "credential was given)")
        return text


def load_clips(manifest: Path) -> dict[str, dict[str, Any]]:
    """Return a clip manifest's clips by id, with their plans (docs/formats.md)."""
    from sim.manifest import ManifestError, load_manifest

    try:
        loaded = load_manifest(manifest)
    except ManifestError as exc:
        raise BotError(f"cannot read the clip manifest: {exc}") from exc
    return {c.id: c.to_dict() for c in loaded.clips}


def study_stimuli(database_url: str, slug: str) -> dict[str, str]:
    """Return a study's opaque stimulus names -> clip ids."""
    from study.stimuli import study_stimulus_map

    return dict(study_stimulus_map(database_url, slug))


def database_readback(database_url: str) -> Readback:
    """Return a Readback of the answers a study database holds for a participant token."""
    from sqlalchemy import select

    from study.db import session_factory
    from study.models import Participant, Response

    factory = session_factory(database_url, write=False)

    def read(token: str) -> dict[int, dict[str, Any]]:
        columns = [getattr(Response, c) for c in ANSWER_COLUMNS]
        with factory() as session:
            rows = session.execute(
                select(Response.trial_index, *columns).join(Participant)
                .where(Participant.token == token)
            ).all()
        return {int(r[0]): dict(zip(ANSWER_COLUMNS, r[1:], strict=True)) for r in rows}

    return read


class Bot:
    """One simulated participant's answers, drawn from each trial type's response model."""

    def __init__(
        self, slug: str, seed: int, number: int, clips: Mapping[str, Mapping[str, Any]],
        utilities: UtilityTable, models: Mapping[str, Any] | None = None,
        stimuli: Mapping[str, str] | None = None,
    ) -> None:
        self.slug, self.seed, self.number = slug, seed, number
        self.clips, self.utilities = clips, utilities
        self.stimuli = dict(stimuli or {})
        #: Response models by study kind; a trial type uses its default where none is given.
        self.models: Mapping[str, Any] = dict(models or {})
        rng = np.random.default_rng([seed, number])
        # One lenient/strict offset per participant, drawn as the rating model draws it.
        from study.trial_types.rating.bots import RatingModel

        self.offset = (self.models.get("rating") or RatingModel()).participant_offset(rng)
        self.age = int(rng.integers(18, 69))
        self.gender = ("female", "male")[number % 2]
        self.unknown: list[str] = []

    def _rng(self, clip_id: str) -> np.random.Generator:
        """Return randomness tied to this bot and clip, so answers ignore trial order."""
        return np.random.default_rng([self.seed, self.number, zlib.crc32(clip_id.encode())])

    def demographics(self) -> dict[str, Any]:
        """Return this bot's age and gender."""
        return {"age": self.age, "gender": self.gender}

    def post(self) -> dict[str, Any]:
        """Return the post-study comment."""
        return {"comments": "simulated participant"}

    def clip_of(self, trial: Mapping[str, Any]) -> tuple[str, Mapping[str, Any]]:
        """Return the manifest id and record of the clip a trial shows (opaque ids mapped)."""
        shown = str(trial["clip_id"])
        clip_id = self.stimuli.get(shown, shown)
        clip = self.clips.get(clip_id)
        if clip is None:
            raise BotError(f"clip {shown!r} of study {self.slug!r} is not in the manifest"
                           + ("" if self.stimuli else " (and no stimulus map was given)"))
        return clip_id, clip

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        """Return the answer the trial type's response model gives to one trial."""
        clip_id, clip = self.clip_of(trial)
        rng = self._rng(clip_id)
        extras = {"watched_fraction": 1.0, "rt_ms": int(rng.lognormal(7.3, 0.4)),
                  "replays": 0, "playback_errors": 0}
        try:
            declared = trial_type(str(trial.get("kind")))
        except ValueError as exc:
            raise BotError(f"bots cannot answer this trial: {exc}") from None
        return {**declared.simulate(self, trial, clip_id, clip, rng), **extras}


def check_refusals(walker: Walker) -> None:
    """Raise BotError if the server refused this participant anything or did not answer."""
    if walker.refusals:
        raise BotError(f"participant {walker.number} of {walker.slug!r}: {walker.refusals[0]}")
    if walker.interrupted:
        raise BotError(f"participant {walker.number} of {walker.slug!r}: no reply from the "
                       f"server ({walker.interrupted})")


def check_walkers(walkers: Collection[Walker]) -> None:
    """Raise BotError naming the first participant the server refused unexpectedly."""
    for walker in walkers:
        check_refusals(walker)
        if not walker.finished:
            raise BotError(f"participant {walker.number} of {walker.slug!r} did not finish")


def _walk_all(base: str, walkers: list[Walker], concurrency: int, progress: bool) -> None:
    """Join the walkers one after another, then walk them `concurrency` at a time."""
    from tqdm import tqdm

    with httpx.Client(base_url=base, timeout=60.0) as client:
        for walker in walkers:
            run(walker, httpx_transport(client), until="ready")
            check_refusals(walker)
    slug = walkers[0].slug if walkers else ""
    with tqdm(total=len(walkers), desc=f"bots {slug}", unit="participant",
              disable=not progress) as bar:

        def walk(walker: Walker) -> Walker:
            # httpx clients are not shared across threads here: one per walk.
            with httpx.Client(base_url=base, timeout=60.0) as client:
                run(walker, httpx_transport(client))
            bar.update(1)
            return walker

        with ThreadPoolExecutor(max_workers=max(1, min(concurrency, len(walkers)))) as pool:
            list(pool.map(walk, walkers))


def run_bots(
    url: str, slug: str, n: int, clips: Mapping[str, Mapping[str, Any]],
    utilities: UtilityTable, seed: int = 0, models: Mapping[str, Any] | None = None,
    progress: bool = True, stimuli: Mapping[str, str] | None = None,
    database_url: str | None = None, concurrency: int = 8,
    must_fail: Collection[str | MustFail] = (), must_fail_participants: int | None = None,
    bot_credential: str | None = None,
) -> BotSummary:
    """Run `n` simulated participants through a study, `concurrency` at a time.

    They join one after another (so rows follow bot numbers and a seed gives the same
    answers), then walk concurrently, each watching every clip to its end. Opaque clip
    names are mapped through `stimuli`, else the study's map read from `database_url`,
    which also reads the answers back after every must-fail request. The first
    `must_fail_participants` (default: all) also send the `must_fail` requests.
    """
    if stimuli is None and database_url:
        stimuli = study_stimuli(database_url, slug)
    readback = database_readback(database_url) if database_url else None
    bots = [Bot(slug, seed, number, clips, utilities, models, stimuli) for number in range(n)]
    checked = n if must_fail_participants is None else must_fail_participants
    walkers = [Walker(slug, bot, number=number, external_id=f"bot-{seed}-{number}",
                      must_fail=must_fail if number < checked else (), readback=readback,
                      bot_credential=bot_credential)
               for number, bot in enumerate(bots)]
    _walk_all(url.rstrip("/"), walkers, concurrency, progress)
    check_walkers(walkers)
    return BotSummary(
        participants=n, answers=sum(len(w.acked) for w in walkers),
        completion_codes=tuple(w.completion_code for w in walkers if w.completion_code),
        unknown_utilities=tuple(sorted({c for b in bots for c in b.unknown})),
        checks=tuple(sorted({name for w in walkers for name in w.checks})),
        unflagged=sum(not w.flagged for w in walkers),
        resumed=sum(w.created is False for w in walkers))

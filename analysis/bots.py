"""The one client that walks a study session over the HTTP API v1.

A `Walker` is one participant: join (flagged as simulated) -> consent -> demographics ->
instructions (when the API has that step) -> trials -> post-study. The walk is written
once, as a generator of `Call`s and `Wait`s that a driver sends over a transport
(`run` over httpx or Flask's test client, `arun` over an asyncio httpx client), so the
bots, the operations tests, the benchmarks and the loop all share it. Steps that must
fail (a changed replay, an early answer, a wrong token) are sent when asked for and
checked to be refused with nothing stored, as oTree's SubmissionMustFail.
"""

from __future__ import annotations

import asyncio
import re
import time
import zlib
from collections.abc import Callable, Collection, Generator, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import httpx
import numpy as np

if TYPE_CHECKING:
    from analysis.simulate import RatingModel, RecognitionModel
    from planner.utilities import UtilityTable

# The walker itself needs only the standard library and httpx, so the request benchmark
# can load this file by path into an interpreter whose packages come from an older tree;
# the response model and the method's constants are imported where the bots use them.

API = "/api/v1"
#: Give up on a step refused for rate or timing this many times in a row.
_MAX_RETRIES = 20
#: Steps that must fail, with the status the server must refuse them with.
MUST_FAIL: dict[str, int] = {"replay": 409, "early": 422, "wrong-token": 404}
#: What each pre-trial state of a participant posts to move on (path suffix).
_PRE_TRIAL_STEPS = ("consent", "demographics", "instructions")
#: Where a walk may stop: after joining, after a pre-trial step, before the first trial
#: ("ready"), or at the end.
UNTIL = ("joined", *_PRE_TRIAL_STEPS, "ready", "done")


class BotError(RuntimeError):
    """The study refused a simulated participant; the message has the server's reply."""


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


def catch_answer(trial: Mapping[str, Any]) -> dict[str, Any] | None:
    """Return the instructed answer to a catch trial, or None for an ordinary trial.

    Uses `catch_expected` when the server sends it, else reads the instruction: a rating
    trial names the rating to give, a recognition trial names one of its choices.
    """
    expected = trial.get("catch_expected")
    instruction = str(trial.get("catch_instruction") or "")
    if expected in (None, "") and not instruction:
        return None
    choices = [str(c) for c in trial.get("choices") or []]
    if choices:
        if expected not in (None, "") and str(expected) in choices:
            return {"chosen": str(expected)}
        named = [c for c in choices if re.search(rf"\b{re.escape(c)}\b", instruction, re.I)]
        if len(named) != 1:
            raise BotError(f"cannot tell which choice the catch instruction asks for: "
                           f"{instruction!r}")
        return {"chosen": named[0]}
    source = str(expected) if expected not in (None, "") else instruction
    # Allow the typographic minus the page may print.
    found = re.search(r"([+\-\u2212]?)\s*(\d)", source)
    if found is None:
        raise BotError(f"cannot read the instructed rating from {source!r}")
    value = int(found.group(2)) * (-1 if found.group(1) in ("-", "\u2212") else 1)
    from planner.common.method import RATING_MAX, RATING_MIN

    if not RATING_MIN <= value <= RATING_MAX:
        raise BotError(f"the instructed rating {value} is outside {RATING_MIN}..{RATING_MAX}")
    return {"rating": value}


def _other_answer(body: Mapping[str, Any], trial: Mapping[str, Any]) -> dict[str, Any]:
    """Return an answer to the same trial that differs from `body` (for a replay check)."""
    if "rating" in body:
        from planner.common.method import RATING_MIN

        rating = int(body["rating"])
        return {**body, "rating": rating - 1 if rating > RATING_MIN else rating + 1}
    choices = [str(c) for c in trial.get("choices") or []]
    other = next(c for c in choices if c != body.get("chosen"))
    changed = {**body, "chosen": other}
    if "plausible" in changed:
        changed["plausible"] = [other]
    return changed


def _wrong(token: str) -> str:
    """Return a token that differs from `token` in its last character."""
    return token[:-1] + ("A" if token[-1:] != "A" else "B")


@dataclass
class Walker:
    """One participant's walk through a session, and what the server acknowledged."""

    slug: str
    answers: Answers
    number: int = 0
    external_id: str | None = None
    simulated: bool = True
    headers: Mapping[str, str] = field(default_factory=dict)
    #: Seconds a trial takes at least (thinking, or a load test's pace); watching the clip
    #: to its end (`answerable_in_ms`) is always waited for.
    pace_s: Callable[[], float] | float = 0.0
    must_fail: Collection[str] = ()
    stop: Callable[[], bool] | None = None
    max_answers: int | None = None
    token: str = ""
    row: int = -1
    trial_count: int = 0
    state: str = ""
    acked: dict[int, dict[str, Any]] = field(default_factory=dict)
    in_flight: dict[int, dict[str, Any]] = field(default_factory=dict)
    finished: bool = False
    completion_code: str | None = None
    refusals: list[Refusal] = field(default_factory=list)
    checks: dict[str, str] = field(default_factory=dict)
    timings: dict[str, list[float]] = field(default_factory=dict)
    requests: int = 0
    flagged: bool = True
    #: Whether the join created the participant (201), not found a known one (200).
    created: bool | None = None
    #: Why the last walk stopped without a reply (server gone, timed out), else None.
    interrupted: str | None = None
    #: The next trial the last answer's reply carried, and when it arrived (monotonic).
    handed: tuple[dict[str, Any], float] | None = None

    def __post_init__(self) -> None:
        unknown = set(self.must_fail) - set(MUST_FAIL)
        if unknown:
            raise ValueError(f"unknown must-fail step(s) {sorted(unknown)}; "
                             f"known: {', '.join(MUST_FAIL)}")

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
        return (yield from self._call(Call(state, "POST", f"{self.base}/{state}", body)))

    def _join(self) -> Generator[Call | Wait, Reply | None, bool]:
        """Join the study; return whether it worked."""
        body: dict[str, Any] = {"external_id": self.external_id} if self.external_id else {}
        if self.simulated:
            body["simulated"] = True
        path = f"{API}/studies/{self.slug}/participants"
        reply = yield from self._call(Call("join", "POST", path, body), ok=(200, 201, 422))
        if reply is not None and reply.status == 422:
            if reply.field("field") != "simulated":
                self._refuse("join", reply)
                return False
            # A server from before the simulated flag (CONTRACTS C1) cannot store it.
            self.flagged = False
            body.pop("simulated")
            reply = yield from self._call(Call("join", "POST", path, body))
        if reply is None:
            return False
        self.created = reply.status == 201
        self.token = str(reply.field("token"))
        self.row = int(reply.field("row", -1))
        self.trial_count = int(reply.field("trial_count", 0))
        return True

    def _trials(self) -> Generator[Call | Wait, Reply | None, bool]:
        """Answer trials until none is left; return whether the walk may go on."""
        self.handed = None
        while True:
            if self.stop is not None and self.stop():
                return False
            if self.max_answers is not None and len(self.acked) >= self.max_answers:
                return False
            handed, self.handed = self.handed, None
            if handed is not None:
                # The answer's reply carried the next trial: no GET trials/next needed.
                trial, served = handed
            else:
                shown = yield from self._call(Call("next", "GET", f"{self.base}/trials/next"))
                if shown is None:
                    return False
                trial, served = shown.body, time.monotonic()
            if trial.get("done"):
                return True
            index = int(trial["index"])
            body = self.answers.answer(trial)
            instructed = catch_answer(trial)
            if instructed is not None:
                # A catch trial: give the instructed answer, watched and timed as any other.
                body = {**body, **instructed}
                if "plausible" in body:
                    body["plausible"] = [body["chosen"]]
            if self._wants("early") and not (yield from self._early(trial, index, body)):
                return False
            viewing = max(0, int(trial.get("answerable_in_ms") or 0)) / 1000
            pace = self.pace_s() if callable(self.pace_s) else float(self.pace_s)
            left = max(viewing, pace) - (time.monotonic() - served)
            if left > 0:
                yield Wait(left, "watch the clip" if viewing >= pace else "pace")
            if not (yield from self._answer(index, body)):
                return False
            if self._wants("replay") and not (yield from self._replay(trial, index, body)):
                return False
            if self._wants("wrong-token") and not (yield from self._wrong_token(index + 1,
                                                                                  body)):
                return False

    def _answer(self, index: int, body: dict[str, Any]) -> Generator[Call | Wait, Reply | None,
                                                                      bool]:
        """Submit one answer, waiting out a timing refusal; record what was acknowledged."""
        call = Call("answer", "POST", f"{self.base}/trials/{index}", body)
        for _ in range(_MAX_RETRIES):
            reply = yield from self._call(call, ok=(200, 201, 422))
            if reply is None:
                if self.interrupted:
                    # No reply: the answer may or may not be stored.
                    self.in_flight[index] = body
                return False
            if reply.status != 422:
                self.acked[index] = body
                self._take_next(reply)
                return True
            if reply.field("field") != "timing":
                self._refuse("answer", reply)
                return False
            # Answered before the server's clock saw the clip end: wait as it says.
            yield Wait(int(reply.field("retry_after_ms", 100)) / 1000, "viewing rule")
        self._refuse("answer", Reply(422, f"still too early after {_MAX_RETRIES} tries"))
        return False

    def _take_next(self, reply: Reply) -> None:
        """Keep the next trial an answer's reply carries (a server from before sends none)."""
        if "next_trial" not in (reply.body if isinstance(reply.body, dict) else {}):
            return
        handed = reply.field("next_trial")
        # None: that was the last trial; the session moves on to its post-study step.
        self.handed = (handed if handed is not None else {"done": True}, time.monotonic())

    def _post(self) -> Generator[Call | Wait, Reply | None, None]:
        """Answer the post-study questions (once) and keep the completion code."""
        if self.state != "done":
            reply = yield from self._call(Call("post", "POST", f"{self.base}/post",
                                               self.answers.post()))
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

    # --- steps that must fail -------------------------------------------------------------

    def _wants(self, name: str) -> bool:
        """Return whether this walk still has to send the must-fail step `name`."""
        return name in self.must_fail and name not in self.checks

    def _must_fail(self, name: str, call: Call, next_index: int,
                   ) -> Generator[Call | Wait, Reply | None, bool]:
        """Send a call the server must refuse; check it did and that nothing moved."""
        reply = yield from self._send(call)
        if reply.lost:
            self.interrupted = reply.error
            return False
        expected = MUST_FAIL[name]
        wrong_field = name == "early" and reply.field("field") != "timing"
        if reply.status != expected or wrong_field:
            self._refuse(call.step, reply, f"must fail with {expected}: {reply.text()}")
            return False
        state = yield from self._call(Call("state", "GET", self.base))
        if state is None:
            return False
        if state.field("next_index") != next_index:
            self._refuse(call.step, state, f"a refused {name} moved the participant to "
                                           f"{state.field('next_index')}, not {next_index}")
            return False
        self.checks[name] = f"refused with {reply.status}, nothing stored"
        return True

    def _early(self, trial: Mapping[str, Any], index: int, body: dict[str, Any],
               ) -> Generator[Call | Wait, Reply | None, bool]:
        """Answer before the clip can have ended: must be refused (422, field timing)."""
        if int(trial.get("answerable_in_ms") or 0) <= 0:
            # Nothing to test: the server has no viewing rule, or this clip is too short.
            return True
        call = Call("must-fail early", "POST", f"{self.base}/trials/{index}", body)
        ok = yield from self._must_fail("early", call, index)
        return ok

    def _replay(self, trial: Mapping[str, Any], index: int, body: dict[str, Any],
                ) -> Generator[Call | Wait, Reply | None, bool]:
        """Replay the same answer (accepted, 200) and a changed one (refused, 409)."""
        same = yield from self._call(Call("replay", "POST", f"{self.base}/trials/{index}",
                                          body), ok=(200,))
        if same is None:
            return False
        handed = self.handed
        self._take_next(same)
        if handed is not None and self.handed is not None:
            # The replay hands out the same next trial, served when the answer was.
            self.handed = (self.handed[0], handed[1])
        call = Call("must-fail replay", "POST", f"{self.base}/trials/{index}",
                    _other_answer(body, trial))
        ok = yield from self._must_fail("replay", call, index + 1)
        return ok

    def _wrong_token(self, next_index: int, body: dict[str, Any],
                     ) -> Generator[Call | Wait, Reply | None, bool]:
        """Answer with a token one character off: must be unknown (404)."""
        call = Call("must-fail wrong-token", "POST",
                    f"{API}/participants/{_wrong(self.token)}/trials/{next_index}", body)
        ok = yield from self._must_fail("wrong-token", call, next_index)
        return ok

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

    def message(self) -> str:
        """Return one line for the CLI."""
        text = f"{self.participants} simulated participants gave {self.answers} answers"
        if self.unknown_utilities:
            text += (f"; {len(self.unknown_utilities)} clips had no true utility and were "
                     "rated as neutral (0)")
        if self.checks:
            text += f"; refused as they must be: {', '.join(self.checks)}"
        if self.unflagged:
            text += (f"; the server could not flag {self.unflagged} of them as simulated "
                     "(it predates the flag)")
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
    """Return a study's opaque stimulus names -> clip ids (empty if the study has none)."""
    try:
        from study.stimuli import study_stimulus_map  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return {}  # a study package from before blind stimuli names clips by their ids
    return dict(study_stimulus_map(database_url, slug))


def _get(clip: Any, key: str) -> Any:
    """Read a field of a record, dict or dataclass."""
    return clip[key] if isinstance(clip, Mapping) else getattr(clip, key)


def _plan_elements(plan: Any) -> list[tuple[str, int]]:
    """Return (element, repetitions) of a plan's key elements, transitions left out."""
    if plan is None:
        return []
    elements = plan["elements"] if isinstance(plan, Mapping) else plan.elements
    out = []
    for item in elements:
        stage = _get(item, "stage")
        if stage != "transition":
            out.append((str(_get(item, "element")), int(_get(item, "repetitions"))))
    return out


class Bot:
    """One simulated participant's answers, drawn from the stated response model."""

    def __init__(
        self, slug: str, seed: int, number: int, clips: Mapping[str, Mapping[str, Any]],
        utilities: UtilityTable, rating_model: RatingModel,
        recognition_model: RecognitionModel, stimuli: Mapping[str, str] | None = None,
    ) -> None:
        self.slug, self.seed, self.number = slug, seed, number
        self.clips, self.utilities = clips, utilities
        self.stimuli = dict(stimuli or {})
        self.rating_model, self.recognition_model = rating_model, recognition_model
        rng = np.random.default_rng([seed, number])
        self.offset = rating_model.participant_offset(rng)
        self.age = int(rng.integers(18, 69))
        self.gender = ("female", "male")[number % 2]
        self.unknown: list[str] = []
        # One answerer per trial type; the trial body names its type.
        self._by_kind: dict[str, Callable[[Mapping[str, Any], str, Mapping[str, Any],
                                           np.random.Generator], dict[str, Any]]] = {
            "rating": self._rate, "recognition": self._recognise,
            "element-recognition": self._recognise_element}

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
        """Return the answer the response model gives to one trial."""
        clip_id, clip = self.clip_of(trial)
        rng = self._rng(clip_id)
        extras = {"watched_fraction": 1.0, "rt_ms": int(rng.lognormal(7.3, 0.4)),
                  "replays": 0, "playback_errors": 0}
        kind = str(trial.get("kind"))
        if kind not in self._by_kind:
            raise BotError(f"bots cannot answer a {kind!r} trial; they know "
                           f"{', '.join(self._by_kind)}")
        return {**self._by_kind[kind](trial, clip_id, clip, rng), **extras}

    def _rate(self, trial: Mapping[str, Any], clip_id: str, clip: Mapping[str, Any],
              rng: np.random.Generator) -> dict[str, Any]:
        """Rate a clip: its true utility + this bot's offset + noise."""
        from planner.utilities import UtilityError

        prop = str(trial.get("property") or clip["property"])
        try:
            utility = self.utilities.utility(prop, str(clip["element"]),
                                             int(clip["repetitions"]))
        except UtilityError:
            self.unknown.append(clip_id)
            utility = 0.0
        return {"rating": self.rating_model.rate(utility, self.offset, rng)}

    def _recognise(self, trial: Mapping[str, Any], clip_id: str, clip: Mapping[str, Any],
                   rng: np.random.Generator) -> dict[str, Any]:
        """Choose a property by the evidence the clip's plan gives each choice."""
        from analysis.simulate import plan_evidence

        choices = [str(c) for c in trial["choices"]]
        evidence = plan_evidence(_plan_elements(clip.get("plan")), self.utilities.rows, choices)
        chosen, plausible = self.recognition_model.choose(evidence, rng)
        body: dict[str, Any] = {"chosen": chosen}
        if trial.get("plausible"):
            body["plausible"] = sorted(plausible)
        return body

    def _recognise_element(self, trial: Mapping[str, Any], clip_id: str,
                           clip: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """Name the property one key element conveys, or none (analysis.simulate's model)."""
        # Imported here: the walker half of this file loads without the packages.
        from analysis.simulate import element_recognition_answer

        return element_recognition_answer(self, trial, clip_id, clip, rng)


def check_walkers(walkers: Collection[Walker]) -> None:
    """Raise BotError naming the first participant the server refused unexpectedly."""
    for walker in walkers:
        if walker.refusals:
            raise BotError(f"participant {walker.number} of {walker.slug!r}: "
                           f"{walker.refusals[0]}")
        if walker.interrupted:
            raise BotError(f"participant {walker.number} of {walker.slug!r}: no reply from "
                           f"the server ({walker.interrupted})")
        if not walker.finished:
            raise BotError(f"participant {walker.number} of {walker.slug!r} did not finish")


def run_bots(
    url: str, slug: str, n: int, clips: Mapping[str, Mapping[str, Any]],
    utilities: UtilityTable, seed: int = 0, rating_model: RatingModel | None = None,
    recognition_model: RecognitionModel | None = None, progress: bool = True,
    stimuli: Mapping[str, str] | None = None, database_url: str | None = None,
    concurrency: int = 8, must_fail: Collection[str] = (),
    must_fail_participants: int | None = None,
) -> BotSummary:
    """Run `n` simulated participants through a study, `concurrency` at a time.

    They join one after another (so rows follow bot numbers and a seed gives the same
    answers), then walk concurrently, each watching every clip to its end. Opaque clip
    names are mapped through `stimuli`, else the study's map read from `database_url`.
    The first `must_fail_participants` (default: all) also send the `must_fail` steps.
    """
    from tqdm import tqdm

    from analysis.simulate import RatingModel, RecognitionModel

    rating_model = rating_model or RatingModel()
    recognition_model = recognition_model or RecognitionModel()
    if stimuli is None and database_url:
        stimuli = study_stimuli(database_url, slug)
    bots = [Bot(slug, seed, number, clips, utilities, rating_model, recognition_model,
                stimuli) for number in range(n)]
    checked = n if must_fail_participants is None else must_fail_participants
    walkers = [Walker(slug, bot, number=number, external_id=f"bot-{seed}-{number}",
                      must_fail=must_fail if number < checked else ())
               for number, bot in enumerate(bots)]
    base = url.rstrip("/")
    with httpx.Client(base_url=base, timeout=60.0) as client:
        for walker in walkers:
            run(walker, httpx_transport(client), until="ready")
            check_refusals(walker)
    with tqdm(total=n, desc=f"bots {slug}", unit="participant", disable=not progress) as bar:

        def walk(walker: Walker) -> Walker:
            # httpx clients are not shared across threads here: one per walk.
            with httpx.Client(base_url=base, timeout=60.0) as client:
                run(walker, httpx_transport(client))
            bar.update(1)
            return walker

        with ThreadPoolExecutor(max_workers=max(1, min(concurrency, n))) as pool:
            list(pool.map(walk, walkers))
    check_walkers(walkers)
    checks = sorted({name for w in walkers for name in w.checks})
    return BotSummary(
        participants=n, answers=sum(len(w.acked) for w in walkers),
        completion_codes=tuple(w.completion_code for w in walkers if w.completion_code),
        unknown_utilities=tuple(sorted({c for b in bots for c in b.unknown})),
        checks=tuple(checks), unflagged=sum(not w.flagged for w in walkers))


def check_refusals(walker: Walker) -> None:
    """Raise BotError if the server refused this participant anything or did not answer."""
    if walker.refusals:
        raise BotError(f"participant {walker.number} of {walker.slug!r}: {walker.refusals[0]}")
    if walker.interrupted:
        raise BotError(f"participant {walker.number} of {walker.slug!r}: no reply from the "
                       f"server ({walker.interrupted})")

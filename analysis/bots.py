"""Simulated participants that take a study over the real HTTP API (v1)."""

from __future__ import annotations

import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from tqdm import tqdm

from analysis.simulate import RatingModel, RecognitionModel, plan_evidence
from planner.utilities import UtilityError, UtilityTable

#: Give up on a rate-limited join after this many waits.
_MAX_RETRIES = 20


class BotError(RuntimeError):
    """The study refused a simulated participant; the message has the server's reply."""


@dataclass(frozen=True)
class BotSummary:
    """What a run of simulated participants did."""

    participants: int
    answers: int
    completion_codes: tuple[str, ...]
    unknown_utilities: tuple[str, ...] = field(default_factory=tuple)

    def message(self) -> str:
        """Return one line for the CLI."""
        text = f"{self.participants} simulated participants gave {self.answers} answers"
        if self.unknown_utilities:
            text += (f"; {len(self.unknown_utilities)} clips had no true utility and were "
                     "rated as neutral (0)")
        return text


def load_clips(manifest: Path) -> dict[str, dict[str, Any]]:
    """Return a clip manifest's clips by id, with their plans (docs/formats.md)."""
    from sim.manifest import ManifestError, load_manifest

    try:
        loaded = load_manifest(manifest)
    except ManifestError as exc:
        raise BotError(f"cannot read the clip manifest: {exc}") from exc
    return {c.id: c.to_dict() for c in loaded.clips}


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
    """One simulated participant with its own seeded randomness."""

    def __init__(
        self, client: httpx.Client, slug: str, seed: int, number: int,
        clips: Mapping[str, Mapping[str, Any]], utilities: UtilityTable,
        rating_model: RatingModel, recognition_model: RecognitionModel,
    ) -> None:
        self.client, self.slug, self.seed, self.number = client, slug, seed, number
        self.clips, self.utilities = clips, utilities
        self.rating_model, self.recognition_model = rating_model, recognition_model
        rng = np.random.default_rng([seed, number])
        self.offset = rating_model.participant_offset(rng)
        self.age = int(rng.integers(18, 69))
        self.gender = ("female", "male")[number % 2]
        self.unknown: list[str] = []

    def _rng(self, clip_id: str) -> np.random.Generator:
        """Return randomness tied to this bot and clip, so answers ignore trial order."""
        return np.random.default_rng([self.seed, self.number, zlib.crc32(clip_id.encode())])

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        """Send one request, waiting out rate limits, and return the JSON reply."""
        for _ in range(_MAX_RETRIES):
            response = self.client.request(method, path, json=body)
            if response.status_code == 429:
                time.sleep(float(response.headers.get("Retry-After", "1") or 1))
                continue
            if response.status_code >= 400:
                raise BotError(f"{method} {path} -> {response.status_code}: {response.text}")
            return response.json()
        raise BotError(f"{method} {path}: still rate limited after {_MAX_RETRIES} tries")

    def run(self) -> tuple[int, str | None]:
        """Take the whole study; return the number of answers and the completion code."""
        joined = self._call("POST", f"/api/v1/studies/{self.slug}/participants",
                            {"external_id": f"bot-{self.seed}-{self.number}"})
        base = f"/api/v1/participants/{joined['token']}"
        state = self._call("GET", base)["state"]
        if state == "consent":
            self._call("POST", f"{base}/consent", {"agree": True})
            state = "demographics"
        if state == "demographics":
            self._call("POST", f"{base}/demographics", {"age": self.age, "gender": self.gender})
        answers = 0
        while True:
            trial = self._call("GET", f"{base}/trials/next")
            if trial.get("done"):
                break
            self._call("POST", f"{base}/trials/{trial['index']}", self.answer(trial))
            answers += 1
        if self._call("GET", base)["state"] == "done":
            return answers, None
        reply = self._call("POST", f"{base}/post", {"comments": "simulated participant"})
        return answers, reply.get("completion_code")

    def answer(self, trial: Mapping[str, Any]) -> dict[str, Any]:
        """Return the answer the response model gives to one trial."""
        clip_id = str(trial["clip_id"])
        rng = self._rng(clip_id)
        clip = self.clips.get(clip_id)
        if clip is None:
            raise BotError(f"clip {clip_id!r} of study {self.slug!r} is not in the manifest")
        extras = {"watched_fraction": 1.0, "rt_ms": int(rng.lognormal(7.3, 0.4)),
                  "replays": 0}
        if trial["kind"] == "rating":
            prop = str(trial.get("property") or clip["property"])
            try:
                utility = self.utilities.utility(prop, str(clip["element"]),
                                                 int(clip["repetitions"]))
            except UtilityError:
                self.unknown.append(clip_id)
                utility = 0.0
            return {"rating": self.rating_model.rate(utility, self.offset, rng), **extras}
        choices = [str(c) for c in trial["choices"]]
        evidence = plan_evidence(_plan_elements(clip.get("plan")), self.utilities.rows, choices)
        chosen, plausible = self.recognition_model.choose(evidence, rng)
        body: dict[str, Any] = {"chosen": chosen, **extras}
        if trial.get("plausible"):
            body["plausible"] = sorted(plausible)
        return body


def run_bots(
    url: str, slug: str, n: int, clips: Mapping[str, Mapping[str, Any]],
    utilities: UtilityTable, seed: int = 0, rating_model: RatingModel | None = None,
    recognition_model: RecognitionModel | None = None, progress: bool = True,
) -> BotSummary:
    """Run `n` simulated participants through a study, one after another."""
    rating_model = rating_model or RatingModel()
    recognition_model = recognition_model or RecognitionModel()
    codes: list[str] = []
    unknown: set[str] = set()
    total = 0
    with httpx.Client(base_url=url.rstrip("/"), timeout=60.0) as client:
        for number in tqdm(range(n), desc=f"bots {slug}", unit="participant",
                           disable=not progress):
            bot = Bot(client, slug, seed, number, clips, utilities, rating_model,
                      recognition_model)
            answers, code = bot.run()
            total += answers
            if code:
                codes.append(code)
            unknown.update(bot.unknown)
    return BotSummary(participants=n, answers=total, completion_codes=tuple(codes),
                      unknown_utilities=tuple(sorted(unknown)))

"""Dashboard figures computed once per study and set of answers, off the request path."""

from __future__ import annotations

import base64
import contextlib
import fcntl
import io
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from planner.common.files import FileFormatError, atomic_write_text, check_header
from study.models import Participant, Response, Study

# (title, base64 PNG or None, error message or None), as the study page shows them.
Figure = tuple[str, str | None, str | None]
Compute = Callable[[str, str], list[Figure]]

log = logging.getLogger(__name__)
KIND, SCHEMA_VERSION = "propcomm.dashboard-figures", 1


@dataclass(frozen=True)
class Stamp:
    """Which answers a study has: figures computed for one stamp fit only that stamp."""

    study_id: int
    created: str
    answers: int
    last_id: int
    last_answered: str

    @property
    def key(self) -> str:
        """Return the stamp as one comparable string."""
        # The newest answer time tells a delete-then-answer apart from no change, even on
        # SQLite, which may hand a deleted row's id to the next answer.
        return f"{self.study_id}/{self.created}/{self.answers}/{self.last_id}/{self.last_answered}"


def answer_summary(session: Session, study: Study) -> tuple[Stamp, dict[int, int]]:
    """Return the stamp of a study's answers and each participant's count, in one query."""
    per_person = session.execute(
        select(
            Response.participant_id,
            func.count(Response.id),
            func.max(Response.id),
            func.max(Response.answered_at),
        )
        .join(Participant, Participant.id == Response.participant_id)
        .where(Participant.study_id == study.id)
        .group_by(Response.participant_id)
    ).all()
    stamp = Stamp(
        study_id=study.id,
        created=study.created_at.isoformat() if study.created_at else "",
        answers=sum(int(n) for _, n, _, _ in per_person),
        last_id=max((int(i) for _, _, i, _ in per_person), default=0),
        last_answered=str(max((a for _, _, _, a in per_person), default="")),
    )
    return stamp, {int(pid): int(n) for pid, n, _, _ in per_person}


def answer_stamp(session: Session, study: Study) -> Stamp:
    """Return the stamp of a study's answers."""
    return answer_summary(session, study)[0]


def stability_figure(database_url: str, slug: str) -> Figure | None:
    """Return an adaptive study's plan-stability figure (None for any other study).

    Its title is the stopping rule's verdict: the study-wide chance that any plan changes
    with more participants, and "stable" below planner.adaptive.STABLE_BELOW.
    """
    from study.db import session_factory

    with session_factory(database_url)() as session:
        study = session.scalars(select(Study).where(Study.slug == slug)).one_or_none()
        if study is None or study.adaptive is None:
            return None
        clips = list(study.clips)
        rated = session.execute(
            select(Response.participant_id, Response.clip_id, Response.rating)
            .join(Participant, Participant.id == Response.participant_id)
            .where(Participant.study_id == study.id, Response.catch_expected.is_(None),
                   Response.rating.is_not(None))
        ).all()
    from planner.adaptive import Answer, plan_stability

    result = plan_stability(clips, [Answer(str(p), c, float(r)) for p, c, r in rated
                                    if r is not None])
    title = f"Plan stability from {len(rated)} ratings: {result.summary()}"
    return title, base64.b64encode(_stability_png(result)).decode("ascii"), None


def _stability_png(result: Any) -> bytes:
    """Draw each property x ratio's chance that its plan changes as a heat map (PNG)."""
    from matplotlib.figure import Figure as Canvas

    canvas = Canvas(figsize=(5.0, 0.4 * len(result.properties) + 1.2), dpi=100)
    ax = canvas.subplots()
    shown = ax.imshow(result.change, vmin=0, vmax=1, cmap="Reds", aspect="auto")
    ax.set_xticks(range(len(result.ratios)), [f"{r:g}" for r in result.ratios])
    ax.set_yticks(range(len(result.properties)), list(result.properties))
    ax.set_xlabel("time ratio")
    canvas.colorbar(shown, ax=ax, label="chance the plan changes")
    canvas.tight_layout()
    out = io.BytesIO()
    canvas.savefig(out, format="png")
    return out.getvalue()


@dataclass(frozen=True)
class FigureSet:
    """The figures last computed for a study, and for which answers."""

    key: str
    answers: int
    computed_at: str
    figures: list[Figure]

    def to_json(self) -> dict[str, Any]:
        """Return the JSON form stored on disk and sent to the page."""
        return {
            "kind": KIND,
            "schema_version": SCHEMA_VERSION,
            "key": self.key,
            "answers": self.answers,
            "computed_at": self.computed_at,
            "figures": [{"title": t, "png": p, "error": e} for t, p, e in self.figures],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> FigureSet:
        """Read the stored JSON form back."""
        check_header(data, KIND, SCHEMA_VERSION, "dashboard figure cache")
        figures = [(str(f["title"]), f.get("png"), f.get("error")) for f in data["figures"]]
        return cls(str(data["key"]), int(data["answers"]), str(data["computed_at"]), figures)


class FigureCache:
    """Figure sets in the instance folder, shared by every worker process of the server.

    A page asks for the figures of the current stamp. A hit is a file read. A miss hands
    back the last set (if any) at once and computes the new one in a background thread;
    a file lock per study makes the workers of one server compute it once between them.
    """

    def __init__(
        self, folder: Path, compute: Compute, background: bool = True, min_interval_s: float = 0.0
    ) -> None:
        self.folder = folder
        self.compute = compute
        self.background = background
        # While answers stream in, every view would start a computation (seconds of CPU,
        # taken from participants' requests); between two, the last figures are shown.
        self.min_interval_s = min_interval_s
        self.computed = 0  # figure sets this process computed (the tests read it)
        self._running: dict[int, threading.Thread] = {}
        self._lock = threading.Lock()

    def _path(self, study_id: int) -> Path:
        """Return the file of a study's figure set."""
        return self.folder / f"study-{study_id}.json"

    def stored(self, study_id: int) -> FigureSet | None:
        """Return the stored figure set of a study, or None (an unreadable file counts as none)."""
        try:
            return FigureSet.from_json(json.loads(self._path(study_id).read_text("utf-8")))
        except FileNotFoundError:
            return None
        except (FileFormatError, ValueError, KeyError, TypeError) as exc:
            # Written by another propcomm version, or damaged: compute it again.
            log.warning("ignoring the unreadable figure cache %s: %s", self._path(study_id), exc)
            return None

    def get(self, database_url: str, slug: str, stamp: Stamp) -> tuple[FigureSet | None, bool]:
        """Return the newest figure set and whether it fits the stamp; start work if not."""
        found = self.stored(stamp.study_id)
        if found is not None and found.key == stamp.key:
            return found, True
        if not self.background:
            return self.refresh(database_url, slug, stamp), True
        if found is None or self._age_s(stamp.study_id) >= self.min_interval_s:
            self._start(database_url, slug, stamp)
        return found, False

    def _age_s(self, study_id: int) -> float:
        """Return how long ago the study's figures were stored (by any worker)."""
        try:
            return time.time() - self._path(study_id).stat().st_mtime
        except FileNotFoundError:
            return float("inf")

    def _start(self, database_url: str, slug: str, stamp: Stamp) -> None:
        """Compute a study's figures in a thread unless this process already is."""
        with self._lock:
            running = self._running.get(stamp.study_id)
            if running is not None and running.is_alive():
                return  # a page view after it ends starts the next one if answers came in
            thread = threading.Thread(
                target=self._refresh_in_background, args=(database_url, slug, stamp),
                name=f"figures-{slug}", daemon=True,
            )
            self._running[stamp.study_id] = thread
            thread.start()

    def _refresh_in_background(self, database_url: str, slug: str, stamp: Stamp) -> None:
        """Refresh, logging instead of raising: nobody waits on this thread's result."""
        try:
            self.refresh(database_url, slug, stamp)
        except Exception:  # a failure must not kill the worker; the next page view retries
            log.exception("computing the dashboard figures of %r failed", slug)

    @contextlib.contextmanager
    def _locked(self, study_id: int) -> Iterator[None]:
        """Hold a study's lock file, so one process computes while the others wait."""
        self.folder.mkdir(parents=True, exist_ok=True)
        with (self.folder / f"study-{study_id}.lock").open("a") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def refresh(self, database_url: str, slug: str, stamp: Stamp) -> FigureSet:
        """Compute and store the figures of a stamp, unless another process just did."""
        with self._locked(stamp.study_id):
            found = self.stored(stamp.study_id)
            if found is not None and found.key == stamp.key:
                return found
            figures = self.compute(database_url, slug)
            made = FigureSet(
                stamp.key, stamp.answers, datetime.now(UTC).isoformat(timespec="seconds"), figures
            )
            atomic_write_text(self._path(stamp.study_id), json.dumps(made.to_json()))
            self.computed += 1
            return made

    def wait(self, timeout: float | None = None) -> None:
        """Wait for this process's background computations to end."""
        with self._lock:
            threads = list(self._running.values())
        for thread in threads:
            thread.join(timeout)

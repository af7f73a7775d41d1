"""The one per-process cache of each study's fixed part: settings, clips, trial orders.

A study's settings, clips and design never change after it is created; only its state
(open or closed), its owner and its consent text are left out, and are read afresh
wherever they matter. (id, created_at) names one study for good: a deleted study's
reused id comes with a new created_at, so a snapshot is never stale.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import Table, bindparam, select

from study.design import Trial, trial_list
from study.models import Study

#: Studies kept per process; a worker serves a handful, so this only bounds a long run.
MAX_STUDIES = 64
#: Adaptive participants' trial lists kept per study (each participant has their own).
MAX_CHOSEN = 4096
#: Clip page fields kept per study (clips × script roots × clip prefixes).
MAX_CLIP_FIELDS = 50_000
_STUDIES: Table = Study.__table__  # type: ignore[assignment]
#: The columns that may change after creation, so a snapshot leaves them out.
MUTABLE = frozenset({"state", "owner_id", "consent_text"})
FIXED = tuple(column.name for column in _STUDIES.c if column.name not in MUTABLE)
_FIXED_BY_ID = select(*(_STUDIES.c[name] for name in FIXED)).where(
    _STUDIES.c.id == bindparam("sid"))


class StudySnapshot:
    """A study's fixed columns, its clips by id and its trial list per design row."""

    id: int
    slug: str
    kind: str
    title: str
    manifest_path: str
    clips: list[dict[str, Any]]
    familiarisation: list[dict[str, Any]]
    rows: int
    trial_count: int
    planned_n: int | None
    lease_minutes: int
    plausible: bool
    completion_url: str | None
    post_prompts: list[str]
    stimulus_key: str
    exclusion_policy: dict[str, Any] | None
    catch_trials: int
    offer_groups: dict[str, list[str]] | None
    language: str
    interview_questions: list[str]
    adaptive: dict[str, Any] | None
    created_at: datetime

    def __init__(self, values: dict[str, Any]) -> None:
        """Keep a study's fixed column values and index its clips."""
        self.__dict__.update(values)
        self.clips = list(self.clips)
        self.familiarisation = list(self.familiarisation or [])
        self.catch_trials = self.catch_trials or 0
        self.by_id = {clip["id"]: clip for clip in [*self.familiarisation, *self.clips]}
        # Trial clips win over a familiarisation clip of the same id.
        self.by_id.update({clip["id"]: clip for clip in self.clips})
        self._trials: dict[int, tuple[Trial, ...]] = {}
        self._chosen: dict[tuple[int, tuple[str, ...]], tuple[Trial, ...]] = {}
        self._page_fields: dict[tuple[Any, ...], dict[str, Any]] = {}

    def trials(self, row: int, clip_ids: Sequence[str] | None = None) -> tuple[Trial, ...]:
        """Return the ordered trials of one design row (an adaptive participant: their clips)."""
        if clip_ids is not None:
            return self._chosen_trials(row, tuple(clip_ids))
        trials = self._trials.get(row)
        if trials is None:
            trials = self._trials[row] = tuple(trial_list(
                self.kind, self.clips, row, self.catch_trials, key=self.stimulus_key or ""))
        return trials

    def _chosen_trials(self, row: int, clip_ids: tuple[str, ...]) -> tuple[Trial, ...]:
        """Return the trials of a design row over the clips chosen for one participant."""
        from study.trial_types import trial_type

        key = (row, clip_ids)
        trials = self._chosen.get(key)
        if trials is None:
            if len(self._chosen) >= MAX_CHOSEN:
                self._chosen.clear()
            trials = self._chosen[key] = tuple(trial_type(self.kind).design_module.trials(
                self.clips, row, self.catch_trials, self.stimulus_key or "", chosen=clip_ids))
        return trials

    def clip(self, clip_id: str) -> dict[str, Any] | None:
        """Return a trial or familiarisation clip record by id."""
        return self.by_id.get(clip_id)

    def page_fields(self, key: tuple[Any, ...],
                    build: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """Return what a trial body says of a clip (built once per key: clip, URL root)."""
        fields = self._page_fields.get(key)
        if fields is None:
            if len(self._page_fields) >= MAX_CLIP_FIELDS:
                self._page_fields.clear()
            fields = self._page_fields[key] = build()
        return fields


_cache: dict[tuple[int, datetime], StudySnapshot] = {}
_lock = threading.Lock()


def _kept(key: tuple[int, datetime], snapshot: StudySnapshot) -> StudySnapshot:
    """Store a new snapshot, unless another thread stored one first; return the kept one."""
    with _lock:
        if len(_cache) >= MAX_STUDIES:
            _cache.clear()
        return _cache.setdefault(key, snapshot)


def snapshot_of(study: Study | StudySnapshot) -> StudySnapshot:
    """Return the snapshot of a loaded study (reading its clip columns on the first call)."""
    if isinstance(study, StudySnapshot):
        return study
    key = (study.id, study.created_at)
    snapshot = _cache.get(key)
    if snapshot is None:
        snapshot = _kept(key, StudySnapshot({name: getattr(study, name) for name in FIXED}))
    return snapshot


def load_snapshot(connection: Any, study_id: int, created_at: datetime) -> StudySnapshot:
    """Return the snapshot of a study by id, read with one SELECT on its first request."""
    key = (study_id, created_at)
    snapshot = _cache.get(key)
    if snapshot is None:
        values = connection.execute(_FIXED_BY_ID, {"sid": study_id}).one()._asdict()
        snapshot = _kept(key, StudySnapshot(values))
    return snapshot


def clear() -> None:
    """Forget every snapshot (tests and tools that rebuild databases)."""
    with _lock:
        _cache.clear()

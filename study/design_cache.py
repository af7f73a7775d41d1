"""Per-process cache of each study's clip records and per-row trial lists."""

from __future__ import annotations

import threading
from datetime import datetime
from typing import Any

from study.design import Trial, trial_list
from study.models import Study

#: Studies kept per process; a worker serves a handful, so this only bounds a long run.
MAX_STUDIES = 64


class StudyDesign:
    """A study's immutable clips by id and its trial list per design row, built lazily."""

    def __init__(self, kind: str, clips: list[dict[str, Any]], familiar: list[dict[str, Any]],
                 catch_trials: int = 0):
        """Index the clips of one study."""
        self.kind = kind
        self.clips = clips
        self.catch_trials = catch_trials
        self.by_id = {clip["id"]: clip for clip in [*familiar, *clips]}
        # Trial clips win over a familiarisation clip of the same id, as in a linear search
        # over trial clips first.
        self.by_id.update({clip["id"]: clip for clip in clips})
        self._rows: dict[int, tuple[Trial, ...]] = {}

    def trials(self, row: int) -> tuple[Trial, ...]:
        """Return the ordered trials of one design row."""
        trials = self._rows.get(row)
        if trials is None:
            trials = self._rows[row] = tuple(
                trial_list(self.kind, self.clips, row, self.catch_trials)
            )
        return trials

    def clip(self, clip_id: str) -> dict[str, Any] | None:
        """Return a trial or familiarisation clip record by id."""
        return self.by_id.get(clip_id)


# A study's clips and design never change after creation, so (id, slug, created_at)
# names one design for good: a deleted study's reused id comes with a new created_at.
_cache: dict[tuple[int, str, datetime], StudyDesign] = {}
_lock = threading.Lock()


def design_of(study: Study) -> StudyDesign:
    """Return the cached design of a study, loading its clips on the first request."""
    key = (study.id, study.slug, study.created_at)
    design = _cache.get(key)
    if design is None:
        # Reading the (possibly deferred) clip columns may query the study's session.
        # A study stored before catch trials existed has none.
        catch_trials = getattr(study, "catch_trials", None) or 0
        design = StudyDesign(study.kind, list(study.clips), list(study.familiarisation),
                             catch_trials)
        with _lock:
            if len(_cache) >= MAX_STUDIES:
                _cache.clear()
            design = _cache.setdefault(key, design)
    return design


def clear() -> None:
    """Forget every cached design (tests and tools that rebuild databases)."""
    with _lock:
        _cache.clear()

"""Participant progress: consent, demographics, trials and the post-study questions.

Each step takes a participant read by study.participant.store and the request's
connection, checks the step against the progress index, and stores what it changes with
one statement guarded by that index (store.Conflict if another request moved it on).
The domain errors it raises (study.errors) know nothing of HTTP.
"""

from __future__ import annotations

import math
from datetime import datetime, timedelta
from typing import Any

from study import progress as steps
from study.design import Trial
from study.errors import OutOfOrder, TooEarly
from study.models import Participant, Study, utcnow
from study.participant import store
from study.participant.store import Db, ParticipantRow
from study.snapshot import StudySnapshot, snapshot_of
from study.trial_types import answer_columns, trial_type

#: How much earlier than the clip's end (since its trial was served) an answer may arrive:
#: covers the request's own travel and the browser's clock, not a skipped clip.
VIEWING_TOLERANCE_S = 0.25


def _lease(participant: ParticipantRow, now: datetime) -> dict[str, Any]:
    """Return the lease extension of a participant who is still working (else nothing)."""
    if participant.trials_completed_at is not None:
        return {}
    return {"lease_expires_at": now + timedelta(minutes=participant.study.lease_minutes)}


def trials_of(participant: Participant | ParticipantRow) -> tuple[Trial, ...]:
    """Return the participant's ordered trial list (fixed by their design row and clips)."""
    return snapshot_of(participant.study).trials(participant.row, participant.clip_ids)


def completion_url(participant: ParticipantRow) -> str | None:
    """Return the recruiter's completion URL, with {code} replaced by the participant's code."""
    url = participant.study.completion_url
    return url.replace("{code}", participant.completion_code) if url else None


def state_body(participant: ParticipantRow) -> dict[str, Any]:
    """Return the participant's state as the API reports it (nothing of the design row)."""
    done = participant.state == "done"
    return {
        "state": participant.state,
        "next_index": participant.answered,
        "trial_count": participant.study.trial_count,
        "completion_code": participant.completion_code if done else None,
        "completion_url": completion_url(participant) if done else None,
    }


def give_consent(db: Db, participant: ParticipantRow) -> None:
    """Record consent (a repeat is a no-op)."""
    if participant.state == "consent":
        now = utcnow()
        store.write(db, participant, {
            "progress": steps.PRE_TRIAL.index("demographics"), "consented_at": now,
            **_lease(participant, now)})


def give_demographics(db: Db, participant: ParticipantRow, age: int, gender: str) -> None:
    """Record demographics once; the same values again are a no-op."""
    if participant.state == "consent":
        raise OutOfOrder("consent comes before demographics", state=participant.state)
    if participant.state != "demographics":
        if (participant.age, participant.gender) != (age, gender):
            raise OutOfOrder("demographics were already recorded", state=participant.state)
        return
    now = utcnow()
    store.write(db, participant, {
        "age": age, "gender": gender, "demographics_at": now,
        "progress": steps.PRE_TRIAL.index("instructions"), **_lease(participant, now)})


def begin_trials(db: Db, participant: ParticipantRow) -> None:
    """Record that the instructions were read and the trials begin (a repeat is a no-op)."""
    if steps.before("instructions", participant.progress, participant.study.trial_count):
        raise OutOfOrder(f"finish the {participant.state} step first", state=participant.state)
    if participant.state == "instructions":
        store.write(db, participant, {"progress": steps.FIRST_TRIAL,
                                      **_lease(participant, utcnow())})


def study_clip(study: Study | StudySnapshot, clip_id: str) -> dict[str, Any] | None:
    """Return a study clip (trial or familiarisation) by id."""
    return snapshot_of(study).clip(clip_id)


def next_trial(participant: ParticipantRow) -> tuple[Trial | None, Trial | None]:
    """Return the next unanswered trial and the one after it."""
    if participant.state in steps.PRE_TRIAL:
        raise OutOfOrder(f"finish the {participant.state} step first", state=participant.state)
    trials = trials_of(participant)
    index = participant.answered
    if index >= len(trials):
        return None, None
    after = trials[index + 1] if index + 1 < len(trials) else None
    return trials[index], after


def release(session: Any, participant_id: int, index: int,
            now: datetime | None = None) -> None:
    """Serve trial `index` of a lab participant: the demonstration is over (study.lab.pages)."""
    store.mark_served(store.Db.of(session), participant_id, index, now or utcnow())


def clip_duration(study: Study | StudySnapshot, trial: Trial) -> float:
    """Return the duration in seconds of the clip a trial shows."""
    clip = snapshot_of(study).clip(trial.clip_id)
    return float(clip["duration_s"]) if clip else 0.0


def served_at(participant: Participant | ParticipantRow, index: int) -> datetime | None:
    """Return when trial `index` was first served to the participant, if it was."""
    return participant.served_at if participant.served_index == index else None


def viewing_wait_s(study: Study | StudySnapshot, trial: Trial, since: datetime | None,
                   now: datetime) -> float:
    """Return how long from `now` until an answer to the trial is accepted (0 if it is)."""
    # An answer is accepted once the clip could have played to its end since the trial
    # was served, less VIEWING_TOLERANCE_S; a trial never served waits its whole clip.
    needed = max(0.0, clip_duration(study, trial) - VIEWING_TOLERANCE_S)
    if since is None:
        return needed
    return max(0.0, needed - (now - since).total_seconds())


def answerable_in_ms(study: Study | StudySnapshot, trial: Trial, since: datetime | None,
                     now: datetime) -> int:
    """Return the whole milliseconds a client waits before answering (rounded up)."""
    return math.ceil(viewing_wait_s(study, trial, since, now) * 1000)


def _replayed(db: Db, participant: ParticipantRow, index: int,
              body: dict[str, Any], next_index: int) -> bool:
    """Tell whether the answer replays the stored one; refuse a different one."""
    # Only an index behind the count can have a stored answer (they form a prefix).
    if index >= next_index:
        return False
    stored = store.stored_answer(db, participant.id, index)
    if stored is None:
        return False
    # The trial types read its columns by name, which a Record has as a Response does.
    if trial_type(participant.study.kind).same_answer(stored, body):  # type: ignore[arg-type]
        return True
    raise OutOfOrder(
        f"trial {index} already has a different answer",
        expected_index=next_index, state=participant.state,
    )


def _next_to_answer(participant: ParticipantRow, index: int, next_index: int) -> Trial:
    """Return trial `index` if it is the one to answer now; refuse any other."""
    if participant.state in steps.PRE_TRIAL:
        raise OutOfOrder(
            f"finish the {participant.state} step first",
            expected_index=next_index, state=participant.state,
        )
    trials = trials_of(participant)
    if next_index >= len(trials):
        # Every trial is answered, so there is no next index to name: name the step instead.
        raise OutOfOrder(
            f"all {len(trials)} trials are answered; the next step is {participant.state!r}",
            state=participant.state,
        )
    if index != next_index:
        raise OutOfOrder(
            f"trial {index} is not the next one; answer trial {next_index}",
            expected_index=next_index, state=participant.state,
        )
    return trials[index]


def _check_viewing(participant: ParticipantRow, trial: Trial, body: dict[str, Any],
                   since: datetime | None, now: datetime) -> None:
    """Refuse an answer that comes before its clip could have ended (or its release)."""
    if participant.lab:
        # In the lab the experimenter's release (performed on the robot, or the clip
        # ended on the display) serves a trial: that is its viewing rule.
        if since is None:
            raise TooEarly(
                f"trial {trial.index} was not released yet: the experimenter releases it "
                "once the demonstration is over", retry_after_ms=1000,
            )
        return
    # A page that reported a playback error may answer early: the clip could not play,
    # and the stored playback_errors let the analysis exclude the answer.
    if int(body.get("playback_errors", 0)) >= 1:
        return
    wait_ms = answerable_in_ms(participant.study, trial, since, now)
    if wait_ms > 0:
        reason = (
            f"trial {trial.index} was not served yet: fetch it with GET trials/next and "
            "answer after its clip has played" if since is None else
            f"trial {trial.index} is answered before its clip could have ended; "
            f"send the answer again in {wait_ms} ms"
        )
        raise TooEarly(reason, retry_after_ms=wait_ms)


#: The responses columns that copy the trial's design: (column, Trial attribute).
_TRIAL_COLUMNS = (("trial_index", "index"), ("clip_id", "clip_id"), ("kind", "kind"),
                  ("shown_property", "property"), ("element", "element"),
                  ("repetitions", "repetitions"), ("time_ratio", "time_ratio"),
                  ("catch_expected", "catch_expected"))


def _answer_row(participant: ParticipantRow, trial: Trial, body: dict[str, Any],
                since: datetime | None, now: datetime) -> dict[str, Any]:
    """Return the responses row of an accepted answer."""
    row = {column: getattr(trial, name) for column, name in _TRIAL_COLUMNS}
    row.update(answer_columns(participant.study.kind, body))
    row.update(
        participant_id=participant.id,
        rt_ms=int(body["rt_ms"]) if "rt_ms" in body else None,
        watched_fraction=body.get("watched_fraction"),
        replays=int(body.get("replays", 0)),
        playback_errors=int(body.get("playback_errors", 0)),
        served_at=since,
        answered_at=now,
    )
    return row


def answer(db: Db, participant: ParticipantRow, index: int,
           body: dict[str, Any]) -> bool:
    """Store the answer to trial `index`; return False when it replays the stored one.

    The next trial is recorded as served at the answer's time: the reply hands it out.
    """
    study = participant.study
    trial_type(study.kind).check_answer(study, body)
    next_index = participant.answered
    if _replayed(db, participant, index, body, next_index):
        return False
    trial = _next_to_answer(participant, index, next_index)
    now = utcnow()
    since = served_at(participant, index)
    _check_viewing(participant, trial, body, since, now)
    values: dict[str, Any] = {"progress": steps.trial_step(index + 1), **_lease(participant, now)}
    if index + 1 == study.trial_count:
        values["trials_completed_at"] = now  # progress is now the post-study step
    elif not participant.lab:
        # The reply carries the next trial, so it is served now: stamping it in the same
        # UPDATE saves the conditional one GET trials/next would send.
        values["served_index"], values["served_at"] = index + 1, now
    store.store_answer(db, participant, _answer_row(participant, trial, body, since, now), values)
    return True


def finish(db: Db, participant: ParticipantRow, comments: str,
           answers: list[str] | None) -> bool:
    """Record the post-study answers; return False when they were already recorded."""
    if steps.before("post", participant.progress, participant.study.trial_count):
        raise OutOfOrder("answer every trial first", state=participant.state)
    if participant.state == "done":
        if participant.comments != comments or (participant.post_answers or []) != (answers or []):
            raise OutOfOrder("the post-study answers were already recorded", state="done")
        return False
    store.write(db, participant, {
        "comments": comments, "post_answers": answers or [],
        "progress": steps.done_step(participant.study.trial_count), "finished_at": utcnow()})
    return True

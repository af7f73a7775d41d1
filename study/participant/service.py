"""Participant progress: consent, demographics, trials and the post-study questions."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import Select, Table, bindparam, insert, select, update
from sqlalchemy.dialects import postgresql
from sqlalchemy.orm import Session, joinedload
from sqlalchemy.orm.attributes import set_committed_value

from study import progress as steps
from study.design import Trial
from study.design_cache import design_of
from study.errors import NotFound, OutOfOrder, TooEarly
from study.models import Participant, Response, Study, utcnow
from study.schemas import PARTICIPANT_STATES
from study.trial_types import trial_type

STATES = PARTICIPANT_STATES

#: How much earlier than the clip's end (since its trial was served) an answer may arrive:
#: covers the request's own travel and the browser's clock, not a skipped clip.
VIEWING_TOLERANCE_S = 0.25


# A participant by token with the study columns its requests read, not the clip lists,
# which are the bulk of a study row and never change (design_of caches them). Built
# once: constructing the statement per request cost about a tenth of an answer's CPU.
_BY_TOKEN: Select[Participant] = (
    select(Participant)
    .where(Participant.token == bindparam("token"))
    .options(
        # Only what participant requests read; anything else loads lazily if ever needed.
        joinedload(Participant.study, innerjoin=True).load_only(
            Study.slug, Study.kind, Study.created_at, Study.trial_count, Study.lease_minutes,
            Study.plausible, Study.completion_url, Study.stimulus_key, Study.catch_trials,
            Study.offer_groups,
        )
    )
)
_LOCK_BY_TOKEN = _BY_TOKEN.with_for_update(of=Participant)
_PARTICIPANTS: Table = Participant.__table__  # type: ignore[assignment]
_RESPONSES: Table = Response.__table__  # type: ignore[assignment]
# Prebuilt writes: the parameters name the columns. Building .values(...) per request
# cost as much CPU as executing the statement.
_INSERT_RESPONSE = insert(_RESPONSES)
_UPDATE_PARTICIPANT = update(_PARTICIPANTS).where(_PARTICIPANTS.c.id == bindparam("pid"))
_MARK_SERVED = (
    update(_PARTICIPANTS)
    .where(
        _PARTICIPANTS.c.id == bindparam("pid"),
        _PARTICIPANTS.c.progress == bindparam("at_step"),
        _PARTICIPANTS.c.served_index.is_distinct_from(bindparam("at_index")),
    )
    .values(served_index=bindparam("at_index"), served_at=bindparam("now"))
)


_STUDIES: Table = Study.__table__  # type: ignore[assignment]
#: What a cached study leaves out: the long consent text, and its open/closed state,
#: which can change (every other column is fixed when the study is created).
_UNCACHED = frozenset({"consent_text", "state"})
_STUDY_FIELDS = tuple(c.name for c in _STUDIES.c if c.name not in _UNCACHED)
#: The participant columns the Core request paths read (every step but the join).
_PARTICIPANT_FIELDS = ("id", "token", "row", "progress", "served_index", "served_at",
                       "trials_completed_at", "finished_at", "completion_code",
                       "lease_expires_at", "lab", "age", "gender", "comments", "post_answers")


class StudyRow:
    """A study's fixed columns, read once per process with Core (clip lists included).

    A study's settings never change after creation (only its state, left out here), so
    the answer path reads only the participant row and the study's id and creation time.
    """

    id: int
    trial_count: int

    def __init__(self, values: dict[str, Any]) -> None:
        self.__dict__.update(values)


_study_rows: dict[tuple[int, datetime], StudyRow] = {}
_MAX_STUDY_ROWS = 64


def _study_row(connection: Any, study_id: int, created_at: datetime) -> StudyRow:
    """Return a study's fixed columns, read on the first request of this process."""
    key = (study_id, created_at)
    study = _study_rows.get(key)
    if study is None:
        row = connection.execute(
            select(*(_STUDIES.c[name] for name in _STUDY_FIELDS))
            .where(_STUDIES.c.id == study_id)
        ).one()
        study = StudyRow(row._asdict())
        if len(_study_rows) >= _MAX_STUDY_ROWS:
            _study_rows.clear()
        _study_rows[key] = study
    return study


class ParticipantRow:
    """A participant read with SQLAlchemy Core for the answer path, its study attached.

    `state` and `answered` follow the same progress index as the model's properties.
    """

    progress: int
    finished_at: datetime | None

    def __init__(self, values: dict[str, Any], study: StudyRow) -> None:
        self.__dict__.update(values)
        self.study = study

    @property
    def state(self) -> str:
        """Return the step the participant is at, from the progress index."""
        # Read several times per request: kept until the progress changes.
        if self.__dict__.get("_state_at") != self.progress:
            self._state_at = self.progress
            self._state = steps.state_of(self.progress, self.study.trial_count)
        return self._state

    @property
    def answered(self) -> int:
        """Return how many trials are answered (the index of the next trial)."""
        return steps.answered_count(self.progress, self.finished_at is not None)


_CORE_READ_BY_TOKEN = (
    select(*(_PARTICIPANTS.c[name] for name in _PARTICIPANT_FIELDS),
           _STUDIES.c.id.label("study_id"), _STUDIES.c.created_at.label("study_created_at"))
    .select_from(_PARTICIPANTS.join(_STUDIES, _STUDIES.c.id == _PARTICIPANTS.c.study_id))
    .where(_PARTICIPANTS.c.token == bindparam("token"))
)
_CORE_BY_TOKEN = _CORE_READ_BY_TOKEN.with_for_update(of=_PARTICIPANTS)
_STORED_ANSWER = select(_RESPONSES).where(
    _RESPONSES.c.participant_id == bindparam("pid"),
    _RESPONSES.c.trial_index == bindparam("index"),
)


_PG_DIALECT = postgresql.psycopg.dialect()
#: The participant reads as SQL text for psycopg, compiled once (locking, and not).
_PG_BY_TOKEN = {lock: str(statement.compile(dialect=_PG_DIALECT))
                for lock, statement in ((True, _CORE_BY_TOKEN), (False, _CORE_READ_BY_TOKEN))}
_PG_COLUMNS = (*_PARTICIPANT_FIELDS, "study_id", "study_created_at")
#: The timestamp columns of that read, handed back in UTC as UTCDateTime does.
_PG_TIMES = ("served_at", "trials_completed_at", "finished_at", "lease_expires_at",
             "study_created_at")


def _read_participant_pg(connection: Any, token: str, lock: bool) -> dict[str, Any] | None:
    """Read a participant's row with psycopg's cursor in the connection's transaction.

    The hottest statement of every request: executing it through SQLAlchemy's execution
    context and result processing cost about as much CPU as psycopg's own work. Every
    column type here comes back from psycopg as the model's type would hand it (integers,
    text, booleans, JSON parsed); timestamps are turned to UTC as UTCDateTime does.
    """
    cursor = connection.connection.dbapi_connection.cursor()
    try:
        cursor.execute(_PG_BY_TOKEN[lock], {"token": token})
        row = cursor.fetchone()
    finally:
        cursor.close()
    if row is None:
        return None
    values = dict(zip(_PG_COLUMNS, row, strict=True))
    for name in _PG_TIMES:
        if values[name] is not None:
            values[name] = values[name].astimezone(UTC)
    return values


def lock_participant_row(connection: Any, token: str, lock: bool = True) -> ParticipantRow:
    """Read a participant by token with Core and hold its row lock for the transaction.

    With `lock=False` the row is only read (GET requests, no write to follow).
    """
    if connection.dialect.name == "postgresql":
        values = _read_participant_pg(connection, token, lock)
    else:
        statement = _CORE_BY_TOKEN if lock else _CORE_READ_BY_TOKEN
        row = connection.execute(statement, {"token": token}).first()
        values = None if row is None else row._asdict()
    if values is None:
        raise NotFound("unknown participant token")
    # A deleted study's reused id comes with a new created_at, so the key is never stale.
    study = _study_row(connection, values.pop("study_id"), values.pop("study_created_at"))
    return ParticipantRow(values, study)


def mirror(participant: Any, key: str, value: Any) -> None:
    """Set a column value on a loaded participant as committed (ORM object or Core row)."""
    if isinstance(participant, ParticipantRow):
        setattr(participant, key, value)
    else:
        set_committed_value(participant, key, value)


def lock_participant(session: Session, token: str) -> Participant:
    """Load a participant by token and hold its row lock for the transaction."""
    participant = session.scalars(_LOCK_BY_TOKEN, {"token": token}).first()
    if participant is None:
        raise NotFound("unknown participant token")
    return participant


def find_participant(session: Session, token: str) -> Participant:
    """Load a participant by token without locking, for read-only requests."""
    participant = session.scalars(_BY_TOKEN, {"token": token}).first()
    if participant is None:
        raise NotFound("unknown participant token")
    return participant


def _apply(connection: Any | None, participant: Any, values: dict[str, Any]) -> None:
    """Store a step's column values: on the ORM object, or with one Core UPDATE."""
    if connection is None:
        for key, value in values.items():
            setattr(participant, key, value)  # the session flushes them on commit
    else:
        _write(connection, participant, **values)


def _lease(participant: Any, now: datetime) -> dict[str, Any]:
    """Return the lease extension of a participant who is still working (else nothing)."""
    if participant.trials_completed_at is not None:
        return {}
    return {"lease_expires_at": now + timedelta(minutes=participant.study.lease_minutes)}


def _write(session: Any, participant: Any, **values: Any) -> None:
    """Update a participant's columns with one UPDATE and mirror them on the loaded object."""
    # A core UPDATE skips the unit of work, which cost a third of an answer's CPU; the
    # object gets the same values as committed ones, so nothing is flushed again.
    session.execute(_UPDATE_PARTICIPANT, {"pid": participant.id, **values})
    for key, value in values.items():
        mirror(participant, key, value)


def trials_of(participant: Participant) -> tuple[Trial, ...]:
    """Return the participant's ordered trial list (fixed by their design row)."""
    return design_of(participant.study).trials(participant.row)


def answered(participant: Participant) -> int:
    """Return how many trials the participant has answered (always a prefix)."""
    return participant.answered


def completion_url(participant: Participant) -> str | None:
    """Return the recruiter's completion URL, with {code} replaced by the participant's code."""
    url = participant.study.completion_url
    return url.replace("{code}", participant.completion_code) if url else None


def state_body(participant: Participant) -> dict[str, Any]:
    """Return the participant's state as the API reports it."""
    done = participant.state == "done"
    return {
        "state": participant.state,
        "next_index": answered(participant),
        "trial_count": participant.study.trial_count,
        "completion_code": participant.completion_code if done else None,
        "row": participant.row,
        "completion_url": completion_url(participant) if done else None,
    }


# The steps below take an ORM Participant (then the session flushes what they set) or,
# with `connection`, a ParticipantRow under its row lock (then one Core UPDATE stores it).


def give_consent(participant: Participant, connection: Any | None = None) -> None:
    """Record consent (a repeat is a no-op)."""
    if participant.state == "consent":
        now = utcnow()
        _apply(connection, participant, {
            "progress": steps.PRE_TRIAL.index("demographics"), "consented_at": now,
            **_lease(participant, now)})


def give_demographics(
    participant: Participant, age: int, gender: str, connection: Any | None = None
) -> None:
    """Record demographics once; the same values again are a no-op."""
    if participant.state == "consent":
        raise OutOfOrder("consent comes before demographics", state=participant.state)
    if participant.state != "demographics":
        if (participant.age, participant.gender) != (age, gender):
            raise OutOfOrder("demographics were already recorded", state=participant.state)
        return
    now = utcnow()
    _apply(connection, participant, {
        "age": age, "gender": gender, "demographics_at": now,
        "progress": steps.PRE_TRIAL.index("instructions"), **_lease(participant, now)})


def begin_trials(participant: Participant, connection: Any | None = None) -> None:
    """Record that the instructions were read and the trials begin (a repeat is a no-op)."""
    if steps.before("instructions", participant.progress, participant.study.trial_count):
        raise OutOfOrder(f"finish the {participant.state} step first", state=participant.state)
    if participant.state == "instructions":
        _apply(connection, participant, {"progress": steps.FIRST_TRIAL,
                                         **_lease(participant, utcnow())})


def study_clip(study: Study, clip_id: str) -> dict[str, Any] | None:
    """Return a study clip (trial or familiarisation) by id."""
    return design_of(study).clip(clip_id)


def next_trial(participant: Participant) -> tuple[Trial | None, Trial | None]:
    """Return the next unanswered trial and the one after it."""
    if participant.state in steps.PRE_TRIAL:
        raise OutOfOrder(f"finish the {participant.state} step first", state=participant.state)
    trials = trials_of(participant)
    index = answered(participant)
    if index >= len(trials):
        return None, None
    after = trials[index + 1] if index + 1 < len(trials) else None
    return trials[index], after


def mark_served(
    session: Any, participant_id: int, index: int, now: datetime | None = None
) -> None:
    """Record when trial `index` was first served, unless it was answered meanwhile."""
    # One conditional UPDATE: it takes the row lock itself, and the WHERE clause is
    # checked again under it, so a concurrent answer is never stamped with a stale index.
    session.execute(_MARK_SERVED, {
        "pid": participant_id, "at_index": index, "at_step": steps.trial_step(index),
        "now": now or utcnow(),
    })


def clip_duration(study: Study, trial: Trial) -> float:
    """Return the duration in seconds of the clip a trial shows."""
    clip = design_of(study).clip(trial.clip_id)
    return float(clip["duration_s"]) if clip else 0.0


def release(session: Any, participant_id: int, index: int, now: datetime | None = None) -> None:
    """Serve trial `index` of a lab participant: the demonstration is over (study.lab.pages)."""
    mark_served(session, participant_id, index, now)


def served_at(participant: Participant, index: int) -> datetime | None:
    """Return when trial `index` was first served to the participant, if it was."""
    return participant.served_at if participant.served_index == index else None


def viewing_wait_s(study: Study, trial: Trial, since: datetime | None, now: datetime) -> float:
    """Return how long from `now` until an answer to the trial is accepted (0 if it is)."""
    # An answer is accepted once the clip could have played to its end since the trial
    # was served, less VIEWING_TOLERANCE_S; a trial never served waits its whole clip.
    needed = max(0.0, clip_duration(study, trial) - VIEWING_TOLERANCE_S)
    if since is None:
        return needed
    return max(0.0, needed - (now - since).total_seconds())


def answerable_in_ms(study: Study, trial: Trial, since: datetime | None, now: datetime) -> int:
    """Return the whole milliseconds a client waits before answering (rounded up)."""
    return math.ceil(viewing_wait_s(study, trial, since, now) * 1000)


def _replayed(session: Any, participant: Any, index: int, body: dict[str, Any],
              next_index: int) -> bool:
    """Tell whether the answer replays the stored one; refuse a different one."""
    # Only an index behind the count can have a stored answer (they form a prefix).
    # A Core row: the trial types read its columns by name, as on a Response.
    if index >= next_index:
        return False
    stored = session.execute(_STORED_ANSWER, {"pid": participant.id, "index": index}).first()
    if stored is None:
        return False
    if trial_type(participant.study.kind).same_answer(stored, body):
        return True
    raise OutOfOrder(
        f"trial {index} already has a different answer",
        expected_index=next_index, state=participant.state,
    )


def _next_to_answer(participant: Any, index: int, next_index: int) -> Trial:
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


def _check_viewing(participant: Any, trial: Trial, body: dict[str, Any],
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


def _answer_row(participant: Any, trial: Trial, body: dict[str, Any],
                since: datetime | None, now: datetime) -> dict[str, Any]:
    """Return the responses row of an accepted answer."""
    return dict(
        participant_id=participant.id,
        trial_index=trial.index,
        clip_id=trial.clip_id,
        kind=trial.kind,
        shown_property=trial.property,
        element=trial.element,
        repetitions=trial.repetitions,
        time_ratio=trial.time_ratio,
        catch_expected=trial.catch_expected,
        **trial_type(participant.study.kind).stored(body),
        rt_ms=int(body["rt_ms"]) if "rt_ms" in body else None,
        watched_fraction=body.get("watched_fraction"),
        replays=int(body.get("replays", 0)),
        playback_errors=int(body.get("playback_errors", 0)),
        served_at=since,
        answered_at=now,
    )


def answer(
    session: Any, participant: Any, index: int, body: dict[str, Any],
    *, serve_next: bool = False,
) -> bool:
    """Store the answer to trial `index`; return False when it replays the stored one.

    With `serve_next`, the next trial is recorded as served at the answer's time (the
    caller hands it out in the same reply).
    """
    study = participant.study
    trial_type(study.kind).check_answer(study, body)
    next_index = answered(participant)
    if _replayed(session, participant, index, body, next_index):
        return False
    trial = _next_to_answer(participant, index, next_index)
    now = utcnow()
    since = served_at(participant, index)
    _check_viewing(participant, trial, body, since, now)
    stored_row = _answer_row(participant, trial, body, since, now)
    values: dict[str, Any] = {"progress": steps.trial_step(index + 1), **_lease(participant, now)}
    if index + 1 == study.trial_count:
        values["trials_completed_at"] = now  # progress is now the post-study step
    elif serve_next and not participant.lab:
        # The reply carries the next trial, so it is served now: stamping it in the same
        # UPDATE saves the conditional one GET trials/next would send.
        values["served_index"], values["served_at"] = index + 1, now
    if _dialect(session) == "postgresql":
        # One statement stores the answer and the progress: a round trip and a statement
        # execution fewer (PostgreSQL runs a data-modifying WITH once, to completion).
        params = {f"r_{key}": value for key, value in stored_row.items()}
        params.update({f"p_{key}": value for key, value in values.items()}, pid=participant.id)
        session.execute(_store_answer(tuple(stored_row), tuple(values)), params)
        for key, value in values.items():
            mirror(participant, key, value)
    else:
        session.execute(_INSERT_RESPONSE, stored_row)
        _write(session, participant, **values)
    return True


def _dialect(executor: Any) -> str:
    """Return the database dialect's name of a Connection or a Session."""
    dialect = getattr(executor, "dialect", None) or executor.get_bind().dialect
    return str(dialect.name)


_STORE_ANSWER: dict[tuple[tuple[str, ...], tuple[str, ...]], Any] = {}


def _store_answer(stored: tuple[str, ...], progress: tuple[str, ...]) -> Any:
    """Return the INSERT of an answer inside the UPDATE of its participant (PostgreSQL).

    Built once per set of columns (a handful: the last trial, a lab participant).
    """
    statement = _STORE_ANSWER.get((stored, progress))
    if statement is None:
        insert_answer = insert(_RESPONSES).values(
            {key: bindparam(f"r_{key}", type_=_RESPONSES.c[key].type) for key in stored}
        ).cte("stored_answer")
        statement = _STORE_ANSWER[(stored, progress)] = (
            update(_PARTICIPANTS)
            .where(_PARTICIPANTS.c.id == bindparam("pid"))
            .values({key: bindparam(f"p_{key}", type_=_PARTICIPANTS.c[key].type)
                     for key in progress})
            .add_cte(insert_answer)
        )
    return statement


def finish(
    participant: Participant, comments: str, answers: list[str] | None,
    connection: Any | None = None,
) -> bool:
    """Record the post-study answers; return False when they were already recorded."""
    if steps.before("post", participant.progress, participant.study.trial_count):
        raise OutOfOrder("answer every trial first", state=participant.state)
    if participant.state == "done":
        if participant.comments != comments or (participant.post_answers or []) != (answers or []):
            raise OutOfOrder("the post-study answers were already recorded", state="done")
        return False
    _apply(connection, participant, {
        "comments": comments, "post_answers": answers or [],
        "progress": steps.done_step(participant.study.trial_count), "finished_at": utcnow()})
    return True

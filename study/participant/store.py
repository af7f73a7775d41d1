"""The participants table as the request path reads and writes it: one typed row, one read.

Every participant request reads its participant by token with one statement, compiled
once per database from the table's own columns and run on the driver's cursor inside
the request's transaction: SQLAlchemy's execution context and result objects cost as
much CPU as the driver's own work for this, the hottest statement. Each value goes
through its column type's result processor for that database (UTC timestamps, JSON,
booleans), so the row holds what the ORM would hand back. Writes are prebuilt Core
statements, and the row is updated with what they stored.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Column, Table, bindparam, insert, select, update

from study import progress as steps
from study.errors import NotFound
from study.models import Participant, Response, Study
from study.snapshot import StudySnapshot, load_snapshot

PARTICIPANTS: Table = Participant.__table__  # type: ignore[assignment]
RESPONSES: Table = Response.__table__  # type: ignore[assignment]
_STUDIES: Table = Study.__table__  # type: ignore[assignment]
#: The columns no participant request reads after the join: who the participant is to
#: the recruiter, how they joined and when they passed the early steps. (psycopg turns
#: every value of a row into a Python object, so each column read costs CPU.)
UNREAD = frozenset({"external_id", "recruiter_study_id", "recruiter_session_id", "simulated",
                    "bot_credential_id", "language", "joined_at", "consented_at",
                    "demographics_at"})
#: What a read selects: the participant's other columns, then the study's creation time.
_COLUMNS = tuple(column.name for column in PARTICIPANTS.c if column.name not in UNREAD)
_SELECTED: tuple[Column[Any], ...] = (*(PARTICIPANTS.c[name] for name in _COLUMNS),
                                      _STUDIES.c.created_at)
_STUDY_ID = _COLUMNS.index("study_id")
_READ = (
    select(*_SELECTED)
    .select_from(PARTICIPANTS.join(_STUDIES, _STUDIES.c.id == PARTICIPANTS.c.study_id))
    .where(PARTICIPANTS.c.token == bindparam("token"))
)
_LOCKED_READ = _READ.with_for_update(of=PARTICIPANTS)


class ParticipantRow:
    """A participant's columns (all but UNREAD) under the request's transaction, with its study.

    `state` and `answered` are read off the progress index, as on the model (once per
    change: a request reads them several times).
    """

    id: int
    study_id: int
    token: str
    row: int
    progress: int
    age: int | None
    gender: str | None
    completion_code: str
    comments: str | None
    post_answers: list[str] | None
    clip_ids: list[str] | None
    lab: bool
    served_index: int | None
    served_at: datetime | None
    trials_completed_at: datetime | None
    finished_at: datetime | None
    lease_expires_at: datetime
    #: The step the participant is at (consent .. done).
    state: str
    #: How many trials are answered: the index of the next trial.
    answered: int

    def __init__(self, values: dict[str, Any], study: StudySnapshot) -> None:
        """Hold a participant's column values and its study's snapshot."""
        self.study = study
        self.stored(values)

    def stored(self, values: dict[str, Any]) -> None:
        """Take on column values that were just written to (or read from) the database."""
        self.__dict__.update(values)
        self.state = steps.state_of(self.progress, self.study.trial_count)
        self.answered = steps.answered_count(self.progress, self.finished_at is not None)


@dataclass(frozen=True)
class _Read:
    """The participant read compiled for one database: SQL, parameter style, processors."""

    sql: str
    positional: bool
    processors: tuple[Callable[[Any], Any] | None, ...]


_reads: dict[tuple[str, bool], _Read] = {}


def _compiled(dialect: Any, lock: bool) -> _Read:
    """Return the participant read for a dialect, compiled on first use."""
    read = _reads.get((dialect.name, lock))
    if read is None:
        compiled = (_LOCKED_READ if lock else _READ).compile(dialect=dialect)
        processors = tuple(column.type.dialect_impl(dialect).result_processor(dialect, None)
                           for column in _SELECTED)
        read = _reads[(dialect.name, lock)] = _Read(
            str(compiled), bool(compiled.positional), processors)
    return read


def read(connection: Any, token: str, lock: bool = True) -> ParticipantRow:
    """Read a participant by token; with `lock`, hold its row lock for the transaction."""
    statement = _compiled(connection.dialect, lock)
    cursor = connection.connection.dbapi_connection.cursor()
    try:
        cursor.execute(statement.sql, (token,) if statement.positional else {"token": token})
        values = cursor.fetchone()
    finally:
        cursor.close()
    if values is None:
        raise NotFound("unknown participant token")
    row = [value if process is None or value is None else process(value)
           for process, value in zip(statement.processors, values, strict=True)]
    study = load_snapshot(connection, row[_STUDY_ID], row[-1])
    return ParticipantRow(dict(zip(_COLUMNS, row[:-1], strict=True)), study)


# Prebuilt writes: the parameters name the columns. Building .values(...) per request
# cost as much CPU as executing the statement.
_UPDATE = update(PARTICIPANTS).where(PARTICIPANTS.c.id == bindparam("pid"))
_INSERT_RESPONSE = insert(RESPONSES)
_MARK_SERVED = (
    update(PARTICIPANTS)
    .where(
        PARTICIPANTS.c.id == bindparam("pid"),
        PARTICIPANTS.c.progress == bindparam("at_step"),
        PARTICIPANTS.c.served_index.is_distinct_from(bindparam("at_index")),
    )
    .values(served_index=bindparam("at_index"), served_at=bindparam("now"))
)
STORED_ANSWER = select(RESPONSES).where(
    RESPONSES.c.participant_id == bindparam("pid"),
    RESPONSES.c.trial_index == bindparam("index"),
)


def write(connection: Any, participant: ParticipantRow, values: dict[str, Any]) -> None:
    """Update a participant's columns with one UPDATE; the row takes the values on."""
    connection.execute(_UPDATE, {"pid": participant.id, **values})
    participant.stored(values)


def mark_served(connection: Any, participant_id: int, index: int, now: datetime) -> None:
    """Record when trial `index` was first served, unless it was answered meanwhile."""
    # One conditional UPDATE: it takes the row lock itself, and the WHERE clause is
    # checked again under it, so a concurrent answer is never stamped with a stale index.
    connection.execute(_MARK_SERVED, {
        "pid": participant_id, "at_index": index, "at_step": steps.trial_step(index),
        "now": now,
    })


def store_answer(connection: Any, participant: ParticipantRow, answer: dict[str, Any],
                 values: dict[str, Any]) -> None:
    """Insert an answer's responses row and update the participant's columns with it."""
    if connection.dialect.name == "postgresql":
        # One statement stores the answer and the progress: a round trip and a statement
        # execution fewer (PostgreSQL runs a data-modifying WITH once, to completion).
        params = {f"r_{key}": value for key, value in answer.items()}
        params.update({f"p_{key}": value for key, value in values.items()}, pid=participant.id)
        connection.execute(_answer_in_update(tuple(answer), tuple(values)), params)
        participant.stored(values)
    else:
        connection.execute(_INSERT_RESPONSE, answer)
        write(connection, participant, values)


_ANSWER_IN_UPDATE: dict[tuple[tuple[str, ...], tuple[str, ...]], Any] = {}


def _answer_in_update(answer: tuple[str, ...], values: tuple[str, ...]) -> Any:
    """Return the INSERT of an answer inside the UPDATE of its participant (PostgreSQL).

    Built once per set of columns (a handful: the last trial, a lab participant).
    """
    statement = _ANSWER_IN_UPDATE.get((answer, values))
    if statement is None:
        insert_answer = insert(RESPONSES).values(
            {key: bindparam(f"r_{key}", type_=RESPONSES.c[key].type) for key in answer}
        ).cte("stored_answer")
        statement = _ANSWER_IN_UPDATE[(answer, values)] = (
            update(PARTICIPANTS)
            .where(PARTICIPANTS.c.id == bindparam("pid"))
            .values({key: bindparam(f"p_{key}", type_=PARTICIPANTS.c[key].type)
                     for key in values})
            .add_cte(insert_answer)
        )
    return statement
